apiVersion: 1
providers:
  - name: cts-moe
    folder: CTS-MoE
    type: file
    options:
      path: /var/lib/grafana/dashboards
