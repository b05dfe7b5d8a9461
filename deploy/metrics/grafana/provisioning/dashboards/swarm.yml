apiVersion: 1
providers:
  - name: swarm
    folder: Swarm
    type: file
    allowUiUpdates: false
    options:
      path: /var/lib/grafana/dashboards
