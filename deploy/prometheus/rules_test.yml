# `promtool test rules rules_test.yml`: the alerts fire on the series that should fire them and
# stay quiet on healthy ones.
rule_files:
  - rules.yml
evaluation_interval: 15s

tests:
  - name: a queue backlog fires, a drained queue does not
    interval: 15s
    input_series:
      - series: 'imle_vla_queue_depth{job="imle-vla",instance="a:8080"}'
        values: '30x20'
      - series: 'imle_vla_queue_depth{job="imle-vla",instance="b:8080"}'
        values: '10x20'
      - series: 'imle_vla_queue_depth{job="imle-vla-gpu",instance="c:8080"}'
        values: '0x20'
    promql_expr_test:
      - expr: imle_vla:queue_depth:avg
        eval_time: 1m
        exp_samples:
          - labels: 'imle_vla:queue_depth:avg{job="imle-vla"}'
            value: 20
          - labels: 'imle_vla:queue_depth:avg{job="imle-vla-gpu"}'
            value: 0
    alert_rule_test:
      - eval_time: 1m
        alertname: ImleVlaQueueBacklog
        exp_alerts: []
      - eval_time: 3m
        alertname: ImleVlaQueueBacklog
        exp_alerts:
          - exp_labels: {severity: warning, job: imle-vla}
            exp_annotations:
              summary: "imle-vla: 20 requests queued per server on average"

  - name: queue-full rejections and the error ratio
    interval: 15s
    input_series:
      # 10 requests/s succeed, 1 request/s is turned away with RESOURCE_EXHAUSTED.
      - series: 'imle_vla_requests_total{job="imle-vla",instance="a:8080",head="flow",transport="grpc",status="OK"}'
        values: '0+150x60'
      - series: 'imle_vla_requests_total{job="imle-vla",instance="a:8080",head="flow",transport="grpc",status="RESOURCE_EXHAUSTED"}'
        values: '0+15x60'
    promql_expr_test:
      - expr: round(imle_vla:requests:error_ratio_5m, 0.001)
        eval_time: 10m
        exp_samples:
          - labels: '{job="imle-vla"}'
            value: 0.091
    alert_rule_test:
      - eval_time: 10m
        alertname: ImleVlaRejectingRequests
        exp_alerts:
          - exp_labels: {severity: warning, job: imle-vla, instance: "a:8080"}
            exp_annotations:
              summary: "a:8080 rejects requests: queue full (scale out or raise --queue-capacity)"
      - eval_time: 10m
        alertname: ImleVlaHighErrorRatio
        exp_alerts:
          - exp_labels: {severity: warning, job: imle-vla}
            exp_annotations:
              summary: "imle-vla: 9.091% of requests fail"

  - name: latency p99 from the histogram, healthy traffic raises nothing
    interval: 15s
    input_series:
      # 10 requests/s, all within 50 ms: p99 lies in the (0.025, 0.05] bucket.
      - series: 'imle_vla_request_duration_seconds_bucket{job="imle-vla",instance="a:8080",head="cimle",transport="grpc",le="0.025"}'
        values: '0x40'
      - series: 'imle_vla_request_duration_seconds_bucket{job="imle-vla",instance="a:8080",head="cimle",transport="grpc",le="0.05"}'
        values: '0+150x40'
      - series: 'imle_vla_request_duration_seconds_bucket{job="imle-vla",instance="a:8080",head="cimle",transport="grpc",le="+Inf"}'
        values: '0+150x40'
      - series: 'imle_vla_requests_total{job="imle-vla",instance="a:8080",head="cimle",transport="grpc",status="OK"}'
        values: '0+150x40'
      - series: 'up{job="imle-vla",instance="a:8080"}'
        values: '1x40'
    promql_expr_test:
      - expr: round(imle_vla:request_duration_seconds:p99_1m, 0.0001)
        eval_time: 5m
        exp_samples:
          - labels: '{job="imle-vla",head="cimle"}'
            value: 0.0498
    alert_rule_test:
      - eval_time: 10m
        alertname: ImleVlaHighLatency
        exp_alerts: []
      - eval_time: 10m
        alertname: ImleVlaHighErrorRatio
        exp_alerts: []
      - eval_time: 10m
        alertname: ImleVlaDown
        exp_alerts: []

  - name: a server that stops answering
    interval: 15s
    input_series:
      - series: 'up{job="imle-vla",instance="a:8080"}'
        values: '1 1 1 1 0x10'
    alert_rule_test:
      - eval_time: 30s
        alertname: ImleVlaDown
        exp_alerts: []
      - eval_time: 2m30s
        alertname: ImleVlaDown
        exp_alerts:
          - exp_labels: {severity: critical, job: imle-vla, instance: "a:8080"}
            exp_annotations:
              summary: "IMLE-VLA server a:8080 is not answering /metrics"
