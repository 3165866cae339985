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

  - name: deadline misses over 1% of a head's requests fire, a head without misses stays quiet
    interval: 15s
    input_series:
      # cimle: 10 requests/s, 0.5/s of them miss in the queue; flow: 10/s, none miss.
      - series: 'imle_vla_requests_total{job="imle-vla",instance="a:8080",model="m",head="cimle",transport="grpc",status="OK"}'
        values: '0+142.5x60'
      - series: 'imle_vla_requests_total{job="imle-vla",instance="a:8080",model="m",head="cimle",transport="grpc",status="DEADLINE_EXCEEDED"}'
        values: '0+7.5x60'
      - series: 'imle_vla_deadline_misses_total{job="imle-vla",instance="a:8080",model="m",head="cimle",stage="queue"}'
        values: '0+7.5x60'
      - series: 'imle_vla_deadline_misses_total{job="imle-vla",instance="a:8080",model="m",head="cimle",stage="late"}'
        values: '0x60'
      - series: 'imle_vla_requests_total{job="imle-vla",instance="a:8080",model="m",head="flow",transport="grpc",status="OK"}'
        values: '0+150x60'
      - series: 'imle_vla_deadline_misses_total{job="imle-vla",instance="a:8080",model="m",head="flow",stage="queue"}'
        values: '0x60'
    promql_expr_test:
      - expr: round(imle_vla:deadline_misses:ratio_5m, 0.001)
        eval_time: 10m
        exp_samples:
          - labels: '{job="imle-vla",model="m",head="cimle"}'
            value: 0.05
          - labels: '{job="imle-vla",model="m",head="flow"}'
            value: 0
    alert_rule_test:
      - eval_time: 3m
        alertname: ImleVlaDeadlineMisses
        exp_alerts: []
      - eval_time: 12m
        alertname: ImleVlaDeadlineMisses
        exp_alerts:
          - exp_labels: {severity: warning, job: imle-vla, model: m, head: cimle}
            exp_annotations:
              summary: "imle-vla head cimle: 5% of requests miss their deadline"

  - name: queue time p99 per head
    interval: 15s
    input_series:
      # cimle waits 50-100 ms in the queue; flow under 10 ms.
      - series: 'imle_vla_queue_duration_seconds_bucket{job="imle-vla",instance="a:8080",model="m",head="cimle",le="0.05"}'
        values: '0x60'
      - series: 'imle_vla_queue_duration_seconds_bucket{job="imle-vla",instance="a:8080",model="m",head="cimle",le="0.1"}'
        values: '0+150x60'
      - series: 'imle_vla_queue_duration_seconds_bucket{job="imle-vla",instance="a:8080",model="m",head="cimle",le="+Inf"}'
        values: '0+150x60'
      - series: 'imle_vla_queue_duration_seconds_bucket{job="imle-vla",instance="a:8080",model="m",head="flow",le="0.01"}'
        values: '0+150x60'
      - series: 'imle_vla_queue_duration_seconds_bucket{job="imle-vla",instance="a:8080",model="m",head="flow",le="+Inf"}'
        values: '0+150x60'
    alert_rule_test:
      - eval_time: 10m
        alertname: ImleVlaHighQueueTime
        exp_alerts:
          - exp_labels: {severity: warning, job: imle-vla, model: m, head: cimle}
            exp_annotations:
              summary: "imle-vla head cimle: p99 queue time 99.5ms (scale out, or lower --max-batch-size)"

  - name: memory growth after the first hour and a half, not during start-up
    interval: 1m
    input_series:
      # a: up since t=0, RSS +5 MB a minute (+23% an hour at 2 h), its live heap flat.
      - series: 'process_resident_memory_bytes{job="imle-vla",instance="a:8080"}'
        values: '1000000000+5000000x180'
      - series: 'imle_vla_heap_in_use_bytes{job="imle-vla",instance="a:8080"}'
        values: '200000000x180'
      - series: 'process_start_time_seconds{job="imle-vla",instance="a:8080"}'
        values: '0x180'
      # b: the same growth, but started at 1 h: still within its start-up allowance at 2 h.
      - series: 'process_resident_memory_bytes{job="imle-vla",instance="b:8080"}'
        values: '1000000000+5000000x180'
      - series: 'process_start_time_seconds{job="imle-vla",instance="b:8080"}'
        values: '3600x180'
      # c: the live heap grows too (+23% an hour at 2 h), and RSS with it.
      - series: 'process_resident_memory_bytes{job="imle-vla",instance="c:8080"}'
        values: '1000000000+5000000x180'
      - series: 'imle_vla_heap_in_use_bytes{job="imle-vla",instance="c:8080"}'
        values: '200000000+1000000x180'
      - series: 'process_start_time_seconds{job="imle-vla",instance="c:8080"}'
        values: '0x180'
    alert_rule_test:
      - eval_time: 80m
        alertname: ImleVlaMemoryGrowth
        exp_alerts: []
      - eval_time: 2h
        alertname: ImleVlaMemoryGrowth
        exp_alerts:
          - exp_labels: {severity: warning, job: imle-vla, instance: "a:8080"}
            exp_annotations:
              summary: "a:8080: resident memory grew 1.23x in an hour"
          - exp_labels: {severity: warning, job: imle-vla, instance: "c:8080"}
            exp_annotations:
              summary: "c:8080: resident memory grew 1.23x in an hour"
      - eval_time: 2h
        alertname: ImleVlaHeapGrowth
        exp_alerts:
          - exp_labels: {severity: warning, job: imle-vla, instance: "c:8080"}
            exp_annotations:
              summary: "c:8080: live heap grew 1.23x in an hour"

  - name: file descriptors near the limit, recording drops
    interval: 15s
    input_series:
      - series: 'process_open_fds{job="imle-vla",instance="a:8080"}'
        values: '900x60'
      - series: 'process_max_fds{job="imle-vla",instance="a:8080"}'
        values: '1000x60'
      - series: 'process_open_fds{job="imle-vla",instance="b:8080"}'
        values: '100x60'
      - series: 'process_max_fds{job="imle-vla",instance="b:8080"}'
        values: '1000x60'
      # a's recording writer falls behind: 2 entries/s dropped; b drops none.
      - series: 'imle_vla_record_dropped_total{job="imle-vla",instance="a:8080",reason="queue_full"}'
        values: '0+30x60'
      - series: 'imle_vla_record_dropped_total{job="imle-vla",instance="b:8080",reason="queue_full"}'
        values: '0x60'
    alert_rule_test:
      - eval_time: 10m
        alertname: ImleVlaFileDescriptorsNearLimit
        exp_alerts:
          - exp_labels: {severity: warning, job: imle-vla, instance: "a:8080"}
            exp_annotations:
              summary: "a:8080: 90% of the file descriptor limit in use"
      - eval_time: 5m
        alertname: ImleVlaRecordingDropping
        exp_alerts: []
      - eval_time: 15m
        alertname: ImleVlaRecordingDropping
        exp_alerts:
          - exp_labels: {severity: warning, job: imle-vla, instance: "a:8080", reason: queue_full}
            exp_annotations:
              summary: "a:8080: the recording drops entries (queue_full)"
