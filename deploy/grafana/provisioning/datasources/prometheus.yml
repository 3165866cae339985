# Grafana datasource for the compose stack; the dashboard refers to it by uid.
apiVersion: 1
datasources:
  - name: Prometheus
    uid: prometheus
    type: prometheus
    access: proxy
    url: http://prometheus:9090
    isDefault: true
    editable: false
    jsonData:
      timeInterval: 5s   # the scrape interval, so $__rate_interval covers at least 4 scrapes
