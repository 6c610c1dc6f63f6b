# Grafana dashboard providers. Grafana expands the environment variables when it starts:
#   GP2E_DASHBOARDS_DIR  this repository's deploy/grafana/dashboards (absolute path)
#   RAY_TEMP_DIR         Ray's temp dir on the head node (Ray's default is /tmp/ray)
# Ray's own dashboards are not copied here: Ray writes them for its version into every session folder,
# and the second provider reads them from there (session_latest follows the newest session).
apiVersion: 1
providers:
  - name: gp2e
    folder: GP2E
    type: file
    disableDeletion: true
    allowUiUpdates: false
    updateIntervalSeconds: 30
    options:
      path: ${GP2E_DASHBOARDS_DIR}
  - name: ray
    folder: Ray
    type: file
    disableDeletion: true
    updateIntervalSeconds: 30
    options:
      path: ${RAY_TEMP_DIR}/session_latest/metrics/grafana/dashboards
