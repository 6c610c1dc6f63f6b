# Prometheus Operator scrape configs for the GP2E RayCluster (same namespace as the cluster).
# Ray's metrics agents answer 401 without the cluster's token: the ray PodMonitor sends it from the
# gp2e-ray-auth-token secret. The learner's endpoint (metrics.host=0.0.0.0 in rayjob.yaml, port 9400 on
# the head pod) needs none. Grafana: provision deploy/grafana/ (see deploy/README.md).
apiVersion: monitoring.coreos.com/v1
kind: PodMonitor
metadata:
  name: gp2e-ray
  labels:
    app.kubernetes.io/name: gp2e
spec:
  selector:
    matchLabels:
      ray.io/cluster: gp2e
  podMetricsEndpoints:
    - port: metrics
      interval: 15s
      authorization:
        type: Bearer
        credentials:
          name: gp2e-ray-auth-token
          key: auth_token
      relabelings:
        - sourceLabels: [__meta_kubernetes_pod_ip]
          targetLabel: instance
---
apiVersion: monitoring.coreos.com/v1
kind: PodMonitor
metadata:
  name: gp2e-learner
  labels:
    app.kubernetes.io/name: gp2e
spec:
  selector:
    matchLabels:
      ray.io/cluster: gp2e
      ray.io/node-type: head
  podMetricsEndpoints:
    - port: learner-metrics
      interval: 15s
