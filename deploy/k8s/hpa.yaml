# Scale on CPU: analysis is the per-session cost, so CPU tracks live speakers.
# Scale-down is slow on purpose: removing a pod drains its sessions (clients see
# `ended` with reason "shutdown" and close 1001, and must reconnect).
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: lipstream
  labels:
    app.kubernetes.io/name: lipstream
    app.kubernetes.io/part-of: lipstream
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: lipstream
  minReplicas: 2
  maxReplicas: 20
  metrics:
    - type: Resource
      resource:
        name: cpu
        target:
          type: Utilization
          averageUtilization: 60
  behavior:
    scaleUp:
      stabilizationWindowSeconds: 0
      policies:
        - type: Percent
          value: 100
          periodSeconds: 30
    scaleDown:
      stabilizationWindowSeconds: 600
      policies:
        - type: Pods
          value: 1
          periodSeconds: 120
