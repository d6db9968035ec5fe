# Only the actor pods reach the learner's Zenoh port; nothing else reaches the learner pod at all
# (its replay server's stats endpoint listens on its own loopback). Needs a network plugin that
# enforces NetworkPolicy (Calico, Cilium, …): without one this is silently ignored, and the TLS and
# password authentication of the config are what keep others out.
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: pointseek-learner
  labels: {app.kubernetes.io/name: pointseek}
spec:
  podSelector:
    matchLabels: {app.kubernetes.io/name: pointseek, app.kubernetes.io/component: learner}
  policyTypes: [Ingress]
  ingress:
    - from:
        - podSelector:
            matchLabels: {app.kubernetes.io/name: pointseek, app.kubernetes.io/component: actors}
      ports:
        - {port: 7447, protocol: TCP}
