# Service settings as LIPSTREAM_<GROUP>_<FIELD> environment variables (config.py reads
# them; an unknown LIPSTREAM_ name stops the server at start, so typos cannot pass).
# The auth secret belongs in a Secret, not here: add
#   envFrom: [{secretRef: {name: lipstream-auth}}]   # LIPSTREAM_AUTH_SECRET
# to the Deployment's container if you turn auth on.
apiVersion: v1
kind: ConfigMap
metadata:
  name: lipstream
  labels:
    app.kubernetes.io/name: lipstream
    app.kubernetes.io/part-of: lipstream
data:
  LIPSTREAM_SERVER_HOST: "0.0.0.0"
  LIPSTREAM_SERVER_PORT: "8765"
  # SIGTERM drain. deployment.yaml's terminationGracePeriodSeconds must exceed the
  # preStop sleep plus this (tests/deploy/test_manifests.py checks it).
  LIPSTREAM_SERVER_DRAIN_TIMEOUT_S: "20"
  LIPSTREAM_SERVER_LOG_LEVEL: "info"
  # Rooms across pods go through Redis (redis.yaml).
  LIPSTREAM_BROKER_URL: "redis://lipstream-redis:6379/0"
  # Per pod: the HPA adds pods before this is reached.
  LIPSTREAM_LIMITS_MAX_SESSIONS: "256"
