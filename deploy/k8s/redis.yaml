# Redis for rooms across pods (pub/sub only: nothing is stored, so no volume).
# One replica: while it is down each pod still serves its own rooms and the brokers
# reconnect on their own. Use a managed or replicated Redis for production.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: lipstream-redis
  labels:
    app.kubernetes.io/name: lipstream
    app.kubernetes.io/component: redis
    app.kubernetes.io/part-of: lipstream
spec:
  replicas: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: lipstream
      app.kubernetes.io/component: redis
  template:
    metadata:
      labels:
        app.kubernetes.io/name: lipstream
        app.kubernetes.io/component: redis
        app.kubernetes.io/part-of: lipstream
    spec:
      automountServiceAccountToken: false
      securityContext:
        runAsNonRoot: true
        runAsUser: 999
        runAsGroup: 999
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: redis
          image: redis:7-alpine
          args: ["redis-server", "--save", "", "--appendonly", "no"]
          ports:
            - name: redis
              containerPort: 6379
              protocol: TCP
          readinessProbe:
            exec:
              command: ["redis-cli", "ping"]
            periodSeconds: 5
          livenessProbe:
            tcpSocket:
              port: redis
            periodSeconds: 10
          resources:
            requests:
              cpu: 100m
              memory: 64Mi
            limits:
              memory: 256Mi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: data
              mountPath: /data
      volumes:
        - name: data
          emptyDir: {}
---
apiVersion: v1
kind: Service
metadata:
  name: lipstream-redis
  labels:
    app.kubernetes.io/name: lipstream
    app.kubernetes.io/component: redis
    app.kubernetes.io/part-of: lipstream
spec:
  type: ClusterIP
  selector:
    app.kubernetes.io/name: lipstream
    app.kubernetes.io/component: redis
  ports:
    - name: redis
      port: 6379
      targetPort: redis
      protocol: TCP
