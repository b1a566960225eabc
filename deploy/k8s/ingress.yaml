# Example Ingress for ingress-nginx (it proxies WebSockets without extra settings, but
# its default 60 s read/send timeouts would cut a quiet subscriber or a long session).
# The host name is a placeholder. See deploy/README.md for other ingress controllers.
apiVersion: networking.k8s.io/v1
kind: Ingress
metadata:
  name: lipstream
  labels:
    app.kubernetes.io/name: lipstream
    app.kubernetes.io/part-of: lipstream
  annotations:
    # Idle time allowed on an open connection, in seconds. The server pings every 20 s,
    # so these are an upper bound for a dead peer, not a session length.
    nginx.ingress.kubernetes.io/proxy-read-timeout: "3600"
    nginx.ingress.kubernetes.io/proxy-send-timeout: "3600"
    # POST /v1/analyze bodies up to limits.max_analyze_bytes (64 MiB by default).
    nginx.ingress.kubernetes.io/proxy-body-size: "64m"
spec:
  ingressClassName: nginx
  rules:
    - host: lipstream.example.com
      http:
        paths:
          - path: /
            pathType: Prefix
            backend:
              service:
                name: lipstream
                port:
                  name: http
