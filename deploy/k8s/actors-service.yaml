# The headless Service the actor-host StatefulSets (deploy/k8s/actors.yaml, actors.sh) name as
# their serviceName: stable DNS names for the pods, no ports served.
apiVersion: v1
kind: Service
metadata:
  name: pointseek-actors
  labels: {app.kubernetes.io/name: pointseek, app.kubernetes.io/component: actors}
spec:
  clusterIP: None
  selector: {app.kubernetes.io/name: pointseek, app.kubernetes.io/component: actors}
