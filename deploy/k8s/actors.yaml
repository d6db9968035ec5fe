# Actor hosts: each pod runs N actors and the bridge that connects them to the learner host's
# Service over mutual TLS. A StatefulSet, so each pod has a stable name (pointseek-actors-0, -1,
# …): its host name in `replay stats`, its user name, and the name of its certificate and password
# in the Secret deploy/k8s/secrets.sh makes. Scale with `kubectl scale
# statefulset/pointseek-actors --replicas=K` (K at most the --actors the secrets were made for).
apiVersion: v1
kind: Service
metadata:
  name: pointseek-actors
  labels: {app.kubernetes.io/name: pointseek, app.kubernetes.io/component: actors}
spec:
  clusterIP: None                        # headless: the StatefulSet's pod names, no ports served
  selector: {app.kubernetes.io/name: pointseek, app.kubernetes.io/component: actors}
---
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: pointseek-actors
  labels: {app.kubernetes.io/name: pointseek, app.kubernetes.io/component: actors}
spec:
  serviceName: pointseek-actors
  podManagementPolicy: Parallel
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
            - transport.connect=["tls/pointseek-learner:7447"]
          resources:
            requests: {cpu: "8", memory: 8Gi}
          volumeMounts:
            - {name: config, mountPath: /etc/pointseek}
            - {name: auth, mountPath: /etc/pointseek-auth, readOnly: true}
            - {name: shm, mountPath: /dev/shm}
            - {name: run, mountPath: /var/lib/pointseek}
      volumes:
        - name: config
          configMap: {name: pointseek-config}
        - name: auth                     # deploy/k8s/secrets.sh; 0400: secrets are refused if others may read them
          secret: {secretName: pointseek-actor-secrets, defaultMode: 0400}
        - name: shm
          emptyDir: {medium: Memory, sizeLimit: 2Gi}
        - name: run
          emptyDir: {}
