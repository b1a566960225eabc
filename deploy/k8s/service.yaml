# One port for WebSockets and HTTP. No sessionAffinity: a session is one connection,
# and a subscriber reaches its room's publishers on any pod through Redis.
apiVersion: v1
kind: Service
metadata:
  name: lipstream
  labels:
    app.kubernetes.io/name: lipstream
    app.kubernetes.io/component: server
    app.kubernetes.io/part-of: lipstream
spec:
  type: ClusterIP
  sessionAffinity: None
  selector:
    app.kubernetes.io/name: lipstream
    app.kubernetes.io/component: server
  ports:
    - name: http
      port: 8765
      targetPort: http
      protocol: TCP
