# One actor host: a pod that runs N actors and the bridge that connects them to the learner host's
# Service over mutual TLS. Each actor host is a one-replica StatefulSet of its own, so that each
# mounts only its own Secret (its certificate, key and password: no pod holds another's). This
# file is host 0 (pod `pointseek-actor-0-0`: its host name in `replay stats`, its user name, the
# name of its certificate and password); `deploy/k8s/actors.sh --actors K` prints hosts 0…K-1 from
# it, for the K whose secrets deploy/k8s/secrets.sh made.
#
# Unprivileged (Pod Security "restricted", checked by deploy/check-manifests.sh): a fixed non-root
# uid, no privilege escalation, every capability dropped, a read-only root file system (the run
# directory, /tmp and /dev/shm are volumes), no service-account token, CPU and memory limits.
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: pointseek-actor-0
  labels: {app.kubernetes.io/name: pointseek, app.kubernetes.io/component: actors}
spec:
  serviceName: pointseek-actors
  replicas: 1
  selector:
    matchLabels: {app.kubernetes.io/name: pointseek, app.kubernetes.io/component: actors, pointseek/host: pointseek-actor-0}
  template:
    metadata:
      labels: {app.kubernetes.io/name: pointseek, app.kubernetes.io/component: actors, pointseek/host: pointseek-actor-0}
    spec:
      terminationGracePeriodSeconds: 60
      automountServiceAccountToken: false
      enableServiceLinks: false
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001                   # the Secret's files: root-owned, group 10001, 0440
        seccompProfile: {type: RuntimeDefault}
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
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities: {drop: [ALL]}
          resources:
            requests: {cpu: "8", memory: 8Gi}
            limits: {cpu: "8", memory: 12Gi}
          volumeMounts:
            - {name: config, mountPath: /etc/pointseek, readOnly: true}
            - {name: auth, mountPath: /etc/pointseek-auth, readOnly: true}
            - {name: shm, mountPath: /dev/shm}
            - {name: tmp, mountPath: /tmp}
            - {name: run, mountPath: /var/lib/pointseek}
      volumes:
        - name: config
          configMap: {name: pointseek-config}
        - name: auth                     # this host's Secret only (deploy/k8s/secrets.sh)
          secret: {secretName: pointseek-actor-0, defaultMode: 0440}
        - name: shm
          emptyDir: {medium: Memory, sizeLimit: 2Gi}
        - name: tmp                      # iceoryx2's per-user root (/tmp/iceoryx2-10001)
          emptyDir: {sizeLimit: 256Mi}
        - name: run
          emptyDir: {}
