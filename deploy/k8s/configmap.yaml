# The run's config, shared by the learner host and every actor host (a TOML overlay on the preset;
# any field of `common::config`). Edit, then `kubectl apply -f deploy/k8s/`.
apiVersion: v1
kind: ConfigMap
metadata:
  name: pointseek-config
  labels: {app.kubernetes.io/name: pointseek}
data:
  config.toml: |
    [transport]
    kind = "zenoh"
    namespace = "pointseek-k8s"
    # Access control: uncomment, and mount a Secret with the users file at this path on the
    # learner (see the README, "Several hosts"); actor hosts then need transport.user/password.
    # dictionary_file = "/etc/pointseek-auth/users.txt"
