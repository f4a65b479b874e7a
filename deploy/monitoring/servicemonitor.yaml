# Scrapes the serving pods through the Service for the Prometheus Operator:
# `kubectl apply -f deploy/monitoring/servicemonitor.yaml` in the namespace of deploy/k8s.
# Not in deploy/k8s's kustomization, which must apply on clusters without the Operator's
# CRDs. /metrics needs a token (docs/API.md), so the scrape sends the API token from the
# Secret the pods read.
apiVersion: monitoring.coreos.com/v1
kind: ServiceMonitor
metadata:
  name: lognn
  labels:
    app.kubernetes.io/name: lognn
    app.kubernetes.io/component: serve
spec:
  selector:
    matchLabels:
      app.kubernetes.io/name: lognn
      app.kubernetes.io/component: serve
  endpoints:
    - port: http
      path: /metrics
      interval: 30s
      authorization:
        type: Bearer
        credentials:
          name: lognn-tokens
          key: api-token
