# Grafana dashboard provisioning: load the JSON dashboards mounted at this path
# (deploy/compose.yaml mounts deploy/grafana/dashboards there).
apiVersion: 1
providers:
  - name: lipstream
    folder: lipstream
    type: file
    disableDeletion: true
    allowUiUpdates: false
    updateIntervalSeconds: 30
    options:
      path: /var/lib/grafana/dashboards
      foldersFromFilesStructure: false
