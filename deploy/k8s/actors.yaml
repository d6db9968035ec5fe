# Actor hosts: each pod runs N actors and the bridge that connects them to the learner host's
# Service. Scale with `kubectl scale deployment/pointseek-actors --replicas=K`; each pod is one
# host in `replay stats` (named after the pod).
apiVersion: apps/v1
kind: Deployment
metadata:
  name: pointseek-actors
  labels: {app.kubernetes.io/name: pointseek, app.kubernetes.io/component: actors}
spec:
  replicas: 2
  selector:
    matchLabels: {app.kubernetes.io/name: pointseek, app.kubernetes.io/component: actors}
  template:
    metadata:
      labels: {app.kubernetes.io/name: pointseek, app.kubernetes.io/component: actors}
    spec:
      terminationGracePeriodSeconds: 60
      containers:
        - name: actors
          image: pointseek:latest
          command: ["supervise"]
          args:
            - --config
            - /etc/pointseek/config.toml
            - --actors
            - "8"
            - --run-dir
            - /var/lib/pointseek/run
            - --no-progress
            - --set
            - transport.connect=["tcp/pointseek-learner:7447"]
          resources:
            requests: {cpu: "8", memory: 8Gi}
          volumeMounts:
            - {name: config, mountPath: /etc/pointseek}
            - {name: shm, mountPath: /dev/shm}
            - {name: run, mountPath: /var/lib/pointseek}
      volumes:
        - name: config
          configMap: {name: pointseek-config}
        - name: shm
          emptyDir: {medium: Memory, sizeLimit: 2Gi}
        - name: run
          emptyDir: {}
