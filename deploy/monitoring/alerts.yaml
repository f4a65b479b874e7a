# Prometheus alerting rules for the LOGNN service (a rule file: list it under rule_files, or
# put its groups under the spec of a PrometheusRule for the Prometheus Operator). Every
# series is one of docs/OPERATIONS.md, "Metrics"; tests/deploy/test_monitoring.py checks them
# against the service's metric definitions.
groups:
  - name: lognn
    rules:
      # Nothing answers /allocate well: no pod has a warm model, or none is scraped at all.
      - alert: LognnNoPodReady
        expr: sum(lognn_ready) == 0 or absent(lognn_ready)
        for: 5m
        labels:
          severity: critical
        annotations:
          summary: No LOGNN pod is ready
          description: No serving pod has its model loaded and warmed up. Check the pods' logs and the store's active version (lognn models).
      # A pod is ready 30-80 s after it starts (docs/DEPLOY.md, "Scaling"); ten minutes is a
      # pod stuck, e.g. on a store with no loadable version.
      - alert: LognnPodNotReady
        expr: lognn_ready == 0
        for: 10m
        labels:
          severity: warning
        annotations:
          summary: "LOGNN pod {{ $labels.instance }} has not been ready for 10 minutes"
          description: The pod is alive but its model is not loaded; it takes no traffic.
      - alert: LognnServerErrors
        expr: sum(rate(lognn_http_errors_total{status=~"5.."}[5m])) / sum(rate(lognn_http_request_duration_seconds_count[5m])) > 0.01
        for: 10m
        labels:
          severity: warning
        annotations:
          summary: "More than 1 % of LOGNN answers are server errors"
          description: "Errors by code: sum by (code) (rate(lognn_http_errors_total{status=~\"5..\"}[5m])). A dead solver process is replaced; repeated ones point at memory limits."
      # Overload is shed by admission (429) by design; a lasting share of it means too few pods.
      - alert: LognnOverloaded
        expr: sum(rate(lognn_http_errors_total{code="overloaded"}[5m])) / sum(rate(lognn_http_request_duration_seconds_count{route=~"/allocate.*"}[5m])) > 0.05
        for: 10m
        labels:
          severity: warning
        annotations:
          summary: "More than 5 % of /allocate calls are refused as overloaded (429)"
          description: Raise the HorizontalPodAutoscaler's maxReplicas or the nodes' capacity.
      - alert: LognnAllocateSlow
        expr: histogram_quantile(0.99, sum by (le) (rate(lognn_http_request_duration_seconds_bucket{route="/allocate"}[5m]))) > 1
        for: 15m
        labels:
          severity: warning
        annotations:
          summary: "/allocate p99 latency above 1 s for 15 minutes"
          description: "Solver time by solver: histogram_quantile(0.99, sum by (le, solver) (rate(lognn_inference_seconds_bucket[5m])))."
      # The cue to fine-tune (docs/OPERATIONS.md, "The quality signal"); needs LOGNN_QUALITY_SAMPLE > 0.
      - alert: LognnQualityGapHigh
        expr: max by (solver) (lognn_quality_gap_mean_ratio) > 0.05
        for: 30m
        labels:
          severity: warning
        annotations:
          summary: "{{ $labels.solver }} answers are more than 5 % worse than local-search"
          description: The traffic has drifted from what the model was trained on; run lognn finetune.
      - alert: LognnFinetuneFailed
        expr: sum(increase(lognn_finetune_jobs_total{outcome="failed"}[1h])) > 0
        labels:
          severity: warning
        annotations:
          summary: A fine-tune job failed in the last hour
          description: GET /finetune/{id} gives its error; the serving model is unchanged.
      - alert: LognnInfeasibleFallbacks
        expr: sum(rate(lognn_solver_fallbacks_total{reason="infeasible"}[15m])) / sum(rate(lognn_inference_seconds_count[15m])) > 0.01
        for: 15m
        labels:
          severity: warning
        annotations:
          summary: "More than 1 % of answers fall back because the solver's answer was infeasible"
          description: The fallback answers them, more slowly; the cells may lie outside what the model was trained on.
