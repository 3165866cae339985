# Loads every dashboard JSON from /etc/grafana/dashboards (deploy/grafana/dashboards, mounted).
apiVersion: 1
providers:
  - name: imle-vla
    folder: IMLE-VLA
    type: file
    disableDeletion: true
    allowUiUpdates: false
    updateIntervalSeconds: 30
    options:
      path: /etc/grafana/dashboards
      foldersFromFilesStructure: false
