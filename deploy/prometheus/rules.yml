# Recording and alerting rules for IMLE-VLA servers. Thresholds are starting points: set them
# from your robots' control rate (a 10 Hz arm replans every 100 ms, so p99 must stay well below).
groups:
  - name: imle-vla-recording
    rules:
      - record: imle_vla:request_duration_seconds:p99_1m
        expr: histogram_quantile(0.99, sum by (job, model, head, le) (rate(imle_vla_request_duration_seconds_bucket[1m])))
      # Admission to batch start, per head: time lost before the model even starts.
      - record: imle_vla:queue_duration_seconds:p99_1m
        expr: histogram_quantile(0.99, sum by (job, model, head, le) (rate(imle_vla_queue_duration_seconds_bucket[1m])))
      # Share of finished requests whose deadline passed (any stage), per head.
      - record: imle_vla:deadline_misses:ratio_5m
        expr: |
          sum by (job, model, head) (rate(imle_vla_deadline_misses_total[5m]))
            / sum by (job, model, head) (rate(imle_vla_requests_total[5m]))
      # Resident memory now over an hour ago, once the process has run for 90 minutes (loading and
      # warm-up page the weights in: the first half hour is not a baseline).
      - record: imle_vla:resident_memory:growth_1h
        expr: |
          (process_resident_memory_bytes{job=~"imle-vla.*"} / process_resident_memory_bytes{job=~"imle-vla.*"} offset 1h)
            and on (job, instance) (time() - process_start_time_seconds{job=~"imle-vla.*"} > 5400)
      # The same for the allocator's live heap: growth here is data kept, not pages kept.
      - record: imle_vla:heap_in_use:growth_1h
        expr: |
          (imle_vla_heap_in_use_bytes / imle_vla_heap_in_use_bytes offset 1h)
            and on (job, instance) (time() - process_start_time_seconds{job=~"imle-vla.*"} > 5400)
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
      - alert: ImleVlaDeadlineMisses
        # Robots that set a deadline get nothing useful past it: queue, preprocessing or the model
        # is too slow for their control rate.
        expr: imle_vla:deadline_misses:ratio_5m > 0.01
        for: 5m
        labels:
          severity: warning
        annotations:
          summary: "{{ $labels.job }} head {{ $labels.head }}: {{ $value | humanizePercentage }} of requests miss their deadline"
      - alert: ImleVlaHighQueueTime
        expr: imle_vla:queue_duration_seconds:p99_1m > 0.05
        for: 5m
        labels:
          severity: warning
        annotations:
          summary: "{{ $labels.job }} head {{ $labels.head }}: p99 queue time {{ $value | humanizeDuration }} (scale out, or lower --max-batch-size)"
      - alert: ImleVlaMemoryGrowth
        # Set RSS against imle_vla_heap_in_use_bytes on the dashboard: heap growth is data kept,
        # RSS growth without it is pages the allocator or the mappings keep.
        expr: imle_vla:resident_memory:growth_1h > 1.2
        for: 15m
        labels:
          severity: warning
        annotations:
          summary: '{{ $labels.instance }}: resident memory grew {{ printf "%.2f" $value }}x in an hour'
      - alert: ImleVlaHeapGrowth
        expr: imle_vla:heap_in_use:growth_1h > 1.2
        for: 15m
        labels:
          severity: warning
        annotations:
          summary: '{{ $labels.instance }}: live heap grew {{ printf "%.2f" $value }}x in an hour'
      - alert: ImleVlaFileDescriptorsNearLimit
        expr: process_open_fds{job=~"imle-vla.*"} / process_max_fds{job=~"imle-vla.*"} > 0.8
        for: 5m
        labels:
          severity: warning
        annotations:
          summary: "{{ $labels.instance }}: {{ $value | humanizePercentage }} of the file descriptor limit in use"
      - alert: ImleVlaRecordingDropping
        # The recording writer fell behind (slow disk) or failed: requests are served but not kept.
        expr: sum by (job, instance, reason) (rate(imle_vla_record_dropped_total[5m])) > 0
        for: 10m
        labels:
          severity: warning
        annotations:
          summary: "{{ $labels.instance }}: the recording drops entries ({{ $labels.reason }})"
