# Grafana datasource provisioning: the Prometheus that scrapes the learner and Ray
# (deploy/prometheus/prometheus.yml). The uid is the one the GP2E dashboards reference; the name is the
# one Ray's generated dashboards pick by default. Change the url when Prometheus runs elsewhere.
apiVersion: 1
datasources:
  - name: Prometheus
    uid: gp2e-prometheus
    type: prometheus
    access: proxy
    url: http://127.0.0.1:9090
    isDefault: true
    editable: false
