# The learner host: replay server, learner, its own actors and the bridge remote actor hosts
# connect to, as a one-replica StatefulSet with a persistent run directory (a restarted pod
# resumes it), and the Service actor hosts reach it by.
apiVersion: v1
kind: Service
metadata:
  name: pointseek-learner
  labels: {app.kubernetes.io/name: pointseek, app.kubernetes.io/component: learner}
spec:
  selector: {app.kubernetes.io/name: pointseek, app.kubernetes.io/component: learner}
  ports:
    - {name: zenoh, port: 7447, targetPort: 7447, protocol: TCP}
---
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: pointseek-learner
  labels: {app.kubernetes.io/name: pointseek, app.kubernetes.io/component: learner}
spec:
  serviceName: pointseek-learner
  replicas: 1
  selector:
    matchLabels: {app.kubernetes.io/name: pointseek, app.kubernetes.io/component: learner}
  template:
    metadata:
      labels: {app.kubernetes.io/name: pointseek, app.kubernetes.io/component: learner}
    spec:
      terminationGracePeriodSeconds: 180   # final checkpoint and replay snapshot
      containers:
        - name: learner
          image: pointseek:latest          # built with deploy/k8s/Dockerfile
          command: ["/bin/sh", "-c"]
          args:
            - |
              if [ -f /data/run/config.toml ]; then
                exec supervise --resume /data/run --actors 2 --no-progress
              fi
              exec supervise --config /etc/pointseek/config.toml --actors 2 --run-dir /data/run --no-progress \
                --set 'transport.listen=["tls/0.0.0.0:7447"]' --set transport.host=learner
          ports:
            - {name: zenoh, containerPort: 7447, protocol: TCP}
          resources:
            requests: {cpu: "4", memory: 16Gi}
          volumeMounts:
            - {name: data, mountPath: /data}
            - {name: config, mountPath: /etc/pointseek}
            - {name: auth, mountPath: /etc/pointseek-auth, readOnly: true}
            - {name: shm, mountPath: /dev/shm}
      volumes:
        - name: config
          configMap: {name: pointseek-config}
        - name: auth                         # deploy/k8s/secrets.sh; 0400: secrets are refused if others may read them
          secret: {secretName: pointseek-learner-secrets, defaultMode: 0400}
        - name: shm                          # iceoryx2 shared memory (the default 64 MiB is too small)
          emptyDir: {medium: Memory, sizeLimit: 8Gi}
  volumeClaimTemplates:
    - metadata:
        name: data
      spec:
        accessModes: ["ReadWriteOnce"]
        resources:
          requests: {storage: 50Gi}
