# Prometheus Operator scrape configs for the GP2E RayCluster (same namespace as the cluster).
# Ray's metrics agents answer 401 without the cluster's token: the ray PodMonitor sends it from the
# gp2e-ray-auth-token secret. The learner's endpoint (metrics.host=0.0.0.0 in rayjob.yaml, port 9400 on
# the head pod) needs none. Grafana: provision deploy/grafana/ (see deploy/README.md).
# Pods are selected by app.kubernetes.io/part-of=gp2e, which raycluster.yaml and rayjob.yaml put on every
# pod (a RayJob's cluster has a generated name). The release label is what a default kube-prometheus-stack
# install (helm release kube-prometheus-stack) selects monitors by; set it to your release's name.
apiVersion: monitoring.coreos.com/v1
kind: PodMonitor
metadata:
  name: gp2e-ray
  labels:
    app.kubernetes.io/name: gp2e
    release: kube-prometheus-stack
spec:
  selector:
    matchLabels:
      app.kubernetes.io/part-of: gp2e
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
    release: kube-prometheus-stack
spec:
  selector:
    matchLabels:
      app.kubernetes.io/part-of: gp2e
      ray.io/node-type: head
  podMetricsEndpoints:
    - port: learner-metrics
      interval: 15s
