# The learner host: replay server, learner, its own actors and the bridge remote actor hosts
# connect to, as a one-replica StatefulSet with a persistent run directory (a restarted pod
# resumes it), and the Service actor hosts reach it by. Unprivileged as the actor hosts are
# (deploy/k8s/actors.yaml; Pod Security "restricted", checked by deploy/check-manifests.sh).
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
      automountServiceAccountToken: false
      enableServiceLinks: false
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001                     # the Secret's files (root, group 10001, 0440) and /data
        seccompProfile: {type: RuntimeDefault}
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
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities: {drop: [ALL]}
          resources:
            requests: {cpu: "4", memory: 16Gi}
            limits: {cpu: "4", memory: 24Gi}
          volumeMounts:
            - {name: data, mountPath: /data}
            - {name: config, mountPath: /etc/pointseek, readOnly: true}
            - {name: auth, mountPath: /etc/pointseek-auth, readOnly: true}
            - {name: shm, mountPath: /dev/shm}
            - {name: tmp, mountPath: /tmp}
      volumes:
        - name: config
          configMap: {name: pointseek-config}
        - name: auth                         # deploy/k8s/secrets.sh; 0440 with fsGroup: root-owned, only this pod's group reads
          secret: {secretName: pointseek-learner-secrets, defaultMode: 0440}
        - name: shm                          # iceoryx2 shared memory (the default 64 MiB is too small)
          emptyDir: {medium: Memory, sizeLimit: 8Gi}
        - name: tmp                          # iceoryx2's per-user root (/tmp/iceoryx2-10001)
          emptyDir: {sizeLimit: 256Mi}
  volumeClaimTemplates:
    - metadata:
        name: data
      spec:
        accessModes: ["ReadWriteOnce"]
        resources:
          requests: {storage: 50Gi}
