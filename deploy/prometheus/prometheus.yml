# Prometheus for the compose stack (deploy/docker-compose.yml).
global:
  scrape_interval: 5s      # the server's rate gauges use a 10 s window; 5 s keeps panels live
  evaluation_interval: 15s

rule_files:
  - rules.yml   # relative to this file (in the container: /etc/prometheus/rules.yml)

scrape_configs:
  - job_name: imle-vla
    metrics_path: /metrics
    static_configs:
      - targets: ["server:8080"]
        labels:
          device: cpu

  # The CUDA server exists only under `--profile gpu`. DNS discovery yields no target while the
  # service is absent (a static target would show as down and fire ImleVlaDown).
  - job_name: imle-vla-gpu
    metrics_path: /metrics
    dns_sd_configs:
      - names: ["server-gpu"]
        type: A
        port: 8080
        refresh_interval: 30s
    relabel_configs:
      - target_label: device
        replacement: gpu

  - job_name: prometheus
    static_configs:
      - targets: ["localhost:9090"]
