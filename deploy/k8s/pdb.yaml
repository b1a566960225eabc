# Voluntary disruptions (node drains, cluster upgrades) take one pod at a time, so
# only that pod's sessions are drained and reconnect.
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: lipstream
  labels:
    app.kubernetes.io/name: lipstream
    app.kubernetes.io/part-of: lipstream
spec:
  maxUnavailable: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: lipstream
      app.kubernetes.io/component: server
