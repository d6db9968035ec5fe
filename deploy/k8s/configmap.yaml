# The run's config, shared by the learner host and every actor host (a TOML overlay on the preset;
# any field of `common::config`). Edit, then `kubectl apply -f deploy/k8s/`.
#
# Secure by default: mutual TLS with per-host certificates and a password per actor host, all
# from the Secrets `deploy/k8s/secrets.sh` makes (mounted read-only at /etc/pointseek-auth; `{host}`
# is each pod's name). Nothing secret is in this ConfigMap.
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
    tls_ca = "/etc/pointseek-auth/ca.pem"
    tls_cert = "/etc/pointseek-auth/{host}.pem"
    tls_key = "/etc/pointseek-auth/{host}.key"
    # the learner host: one `pod-name:password` line per actor pod
    dictionary_file = "/etc/pointseek-auth/users.txt"
    # an actor host: its own password
    password_file = "/etc/pointseek-auth/{host}.password"
