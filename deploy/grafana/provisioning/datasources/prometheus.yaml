# Grafana datasource provisioning: the compose Prometheus. The uid is what the
# dashboard's panels reference (deploy/grafana/dashboards/lipstream.json).
apiVersion: 1
datasources:
  - name: Prometheus
    uid: lipstream-prometheus
    type: prometheus
    access: proxy
    url: http://prometheus:9090
    isDefault: true
    editable: false
    jsonData:
      timeInterval: 15s
