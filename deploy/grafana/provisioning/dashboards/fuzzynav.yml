# Loads every dashboard JSON under /etc/grafana/dashboards (deploy/grafana/dashboards).
apiVersion: 1
providers:
  - name: fuzzynav
    folder: fuzzynav
    type: file
    allowUiUpdates: false
    options:
      path: /etc/grafana/dashboards
