# The compose cluster's Prometheus, with the uid the fuzzynav dashboard refers to.
apiVersion: 1
datasources:
  - name: Prometheus
    uid: fuzzynav-prometheus
    type: prometheus
    access: proxy
    url: http://prometheus:9090
    isDefault: true
    jsonData:
      timeInterval: 5s
