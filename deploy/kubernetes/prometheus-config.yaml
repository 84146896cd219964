# Scrape configuration for a Prometheus of your own: mount this ConfigMap at
# /etc/prometheus/ and start it with --config.file=/etc/prometheus/prometheus.yml. It finds
# the taco-server pods through the Kubernetes API (pod role) and scrapes those annotated
# `prometheus.io/scrape: "true"` on the port and path of their `prometheus.io/port` and
# `prometheus.io/path` annotations (deployment.yaml sets 9464 and /metrics). Its service
# account needs get/list/watch on pods in the namespace. With the Prometheus Operator, a
# PodMonitor selecting app.kubernetes.io/name=taco-server on port `metrics` does the same.
# The dashboard for these metrics: deploy/grafana/taco-server.json.
apiVersion: v1
kind: ConfigMap
metadata:
  name: prometheus-taco
  labels:
    app.kubernetes.io/name: prometheus
    app.kubernetes.io/part-of: taco
data:
  prometheus.yml: |
    global:
      scrape_interval: 15s
      evaluation_interval: 15s
    scrape_configs:
      - job_name: taco-server
        kubernetes_sd_configs:
          - role: pod
        relabel_configs:
          # Only taco-server pods that ask to be scraped.
          - source_labels: [__meta_kubernetes_pod_label_app_kubernetes_io_name]
            action: keep
            regex: taco-server
          - source_labels: [__meta_kubernetes_pod_annotation_prometheus_io_scrape]
            action: keep
            regex: "true"
          # Only running pods (a pod that finished keeps its IP for a while).
          - source_labels: [__meta_kubernetes_pod_phase]
            action: keep
            regex: Running
          # Path and port from the annotations (one target per pod: the targets of the grpc
          # and metrics ports become identical here and Prometheus keeps one).
          - source_labels: [__meta_kubernetes_pod_annotation_prometheus_io_path]
            action: replace
            target_label: __metrics_path__
            regex: (.+)
          - source_labels: [__address__, __meta_kubernetes_pod_annotation_prometheus_io_port]
            action: replace
            regex: ([^:]+)(?::\d+)?;(\d+)
            replacement: $1:$2
            target_label: __address__
          # Labels the dashboard can group by.
          - source_labels: [__meta_kubernetes_namespace]
            target_label: namespace
          - source_labels: [__meta_kubernetes_pod_name]
            target_label: pod
          - source_labels: [__meta_kubernetes_pod_node_name]
            target_label: node
