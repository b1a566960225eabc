# The lipstream server. One worker process per pod: scale with pods (hpa.yaml), not
# with --workers. Session state lives in the WebSocket connection, so any pod can take
# any connection and no session affinity is needed (see deploy/README.md).
apiVersion: apps/v1
kind: Deployment
metadata:
  name: lipstream
  labels:
    app.kubernetes.io/name: lipstream
    app.kubernetes.io/component: server
    app.kubernetes.io/part-of: lipstream
spec:
  replicas: 2
  revisionHistoryLimit: 5
  selector:
    matchLabels:
      app.kubernetes.io/name: lipstream
      app.kubernetes.io/component: server
  strategy:
    type: RollingUpdate
    rollingUpdate:
      maxSurge: 1
      maxUnavailable: 0
  template:
    metadata:
      labels:
        app.kubernetes.io/name: lipstream
        app.kubernetes.io/component: server
        app.kubernetes.io/part-of: lipstream
      annotations:
        # For Prometheus setups that discover pods by annotation.
        prometheus.io/scrape: "true"
        prometheus.io/port: "8765"
        prometheus.io/path: /metrics
    spec:
      # Longer than the preStop sleep (5 s) + LIPSTREAM_SERVER_DRAIN_TIMEOUT_S (20 s,
      # configmap.yaml) + a margin, so the kubelet's SIGKILL never cuts a drain short.
      terminationGracePeriodSeconds: 40
      automountServiceAccountToken: false
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      topologySpreadConstraints:
        - maxSkew: 1
          topologyKey: kubernetes.io/hostname
          whenUnsatisfiable: ScheduleAnyway
          labelSelector:
            matchLabels:
              app.kubernetes.io/name: lipstream
              app.kubernetes.io/component: server
      containers:
        - name: lipstream
          image: lipstream:0.1.0 # push to your registry and put its name here
          imagePullPolicy: IfNotPresent
          args: ["serve"]
          envFrom:
            - configMapRef:
                name: lipstream
          ports:
            - name: http # WebSockets, /metrics, /healthz, /readyz, /v1/analyze
              containerPort: 8765
              protocol: TCP
          # /readyz answers 503 from the moment SIGTERM starts the drain, so the pod
          # leaves the Service's endpoints; a Redis outage does not fail it.
          readinessProbe:
            httpGet:
              path: /readyz
              port: http
            periodSeconds: 5
            timeoutSeconds: 3
            failureThreshold: 2
          # /healthz answers while the process runs; failing it restarts the container.
          livenessProbe:
            httpGet:
              path: /healthz
              port: http
            periodSeconds: 10
            timeoutSeconds: 3
            failureThreshold: 3
          startupProbe:
            httpGet:
              path: /healthz
              port: http
            periodSeconds: 2
            failureThreshold: 30
          lifecycle:
            # Give endpoint removal time to reach every proxy before the drain closes
            # the listener (SIGTERM comes after this hook).
            preStop:
              exec:
                command: ["sleep", "5"]
          resources:
            requests:
              cpu: 500m
              memory: 256Mi
            limits:
              memory: 1Gi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: tmp
              mountPath: /tmp
      volumes:
        - name: tmp
          emptyDir:
            sizeLimit: 64Mi
