# Default deny for every pod of the namespace, in and out; then only what a run needs: actor pods
# reach the learner's Zenoh port (and DNS, to find its Service), the learner pod takes that port
# from actor pods only (its replay server's stats endpoint listens on its own loopback) and
# reaches DNS; nothing else goes in or out. Needs a network plugin that enforces NetworkPolicy
# (Calico, Cilium, …): without one this is silently ignored, and the TLS and password
# authentication of the config are what keep others out.
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: pointseek-default-deny
  labels: {app.kubernetes.io/name: pointseek}
spec:
  podSelector: {}
  policyTypes: [Ingress, Egress]
---
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: pointseek-learner
  labels: {app.kubernetes.io/name: pointseek}
spec:
  podSelector:
    matchLabels: {app.kubernetes.io/name: pointseek, app.kubernetes.io/component: learner}
  policyTypes: [Ingress, Egress]
  ingress:
    - from:
        - podSelector:
            matchLabels: {app.kubernetes.io/name: pointseek, app.kubernetes.io/component: actors}
      ports:
        - {port: 7447, protocol: TCP}
  egress:
    - to:
        - namespaceSelector: {}
          podSelector:
            matchLabels: {k8s-app: kube-dns}
      ports:
        - {port: 53, protocol: UDP}
        - {port: 53, protocol: TCP}
---
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: pointseek-actors
  labels: {app.kubernetes.io/name: pointseek}
spec:
  podSelector:
    matchLabels: {app.kubernetes.io/name: pointseek, app.kubernetes.io/component: actors}
  policyTypes: [Ingress, Egress]
  egress:
    - to:
        - podSelector:
            matchLabels: {app.kubernetes.io/name: pointseek, app.kubernetes.io/component: learner}
      ports:
        - {port: 7447, protocol: TCP}
    - to:
        - namespaceSelector: {}
          podSelector:
            matchLabels: {k8s-app: kube-dns}
      ports:
        - {port: 53, protocol: UDP}
        - {port: 53, protocol: TCP}
