# Recording and alerting rules for IMLE-VLA servers. Thresholds are starting points: set them
# from your robots' control rate (a 10 Hz arm replans every 100 ms, so p99 must stay well below).
groups:
  - name: imle-vla-recording
    rules:
      - record: imle_vla:request_duration_seconds:p99_1m
        expr: histogram_quantile(0.99, sum by (job, head, le) (rate(imle_vla_request_duration_seconds_bucket[1m])))
      - record: imle_vla:queue_duration_seconds:p99_1m
        expr: histogram_quantile(0.99, sum by (job, le) (rate(imle_vla_queue_duration_seconds_bucket[1m])))
      - record: imle_vla:batch_size:mean_1m
        expr: sum by (job) (rate(imle_vla_batch_size_sum[1m])) / sum by (job) (rate(imle_vla_batch_size_count[1m]))
      - record: imle_vla:requests:error_ratio_5m
        expr: |
          sum by (job) (rate(imle_vla_requests_total{status!="OK"}[5m]))
            / sum by (job) (rate(imle_vla_requests_total[5m]))
      # Per-pod queue depth averaged over the job: the signal a scale-out decision should follow.
      - record: imle_vla:queue_depth:avg
        expr: avg by (job) (imle_vla_queue_depth)

  - name: imle-vla-alerts
    rules:
      - alert: ImleVlaDown
        expr: up{job=~"imle-vla.*"} == 0
        for: 1m
        labels:
          severity: critical
        annotations:
          summary: "IMLE-VLA server {{ $labels.instance }} is not answering /metrics"
      - alert: ImleVlaRejectingRequests
        # A full queue answers RESOURCE_EXHAUSTED at once: robots are being turned away.
        expr: sum by (job, instance) (rate(imle_vla_requests_total{status="RESOURCE_EXHAUSTED"}[5m])) > 0
        for: 2m
        labels:
          severity: warning
        annotations:
          summary: "{{ $labels.instance }} rejects requests: queue full (scale out or raise --queue-capacity)"
      - alert: ImleVlaHighErrorRatio
        expr: imle_vla:requests:error_ratio_5m > 0.05
        for: 5m
        labels:
          severity: warning
        annotations:
          summary: "{{ $labels.job }}: {{ $value | humanizePercentage }} of requests fail"
      - alert: ImleVlaHighLatency
        expr: imle_vla:request_duration_seconds:p99_1m > 0.25
        for: 5m
        labels:
          severity: warning
        annotations:
          summary: "{{ $labels.job }} head {{ $labels.head }}: p99 latency {{ $value | humanizeDuration }}"
      - alert: ImleVlaQueueBacklog
        expr: imle_vla:queue_depth:avg > 16
        for: 2m
        labels:
          severity: warning
        annotations:
          summary: "{{ $labels.job }}: {{ $value }} requests queued per server on average"
