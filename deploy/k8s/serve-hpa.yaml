# Adds serving pods when their CPU use passes 70 % of the 1 CPU each requests. A new pod is
# ready 30-80 s after it starts (model load and warm-up; docs/DEPLOY.md, "Scaling"), so the
# target leaves headroom for that delay; scale-down waits 5 minutes to avoid flapping.
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: lognn
  labels:
    app.kubernetes.io/name: lognn
    app.kubernetes.io/component: serve
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: lognn
  minReplicas: 2
  maxReplicas: 10
  metrics:
    - type: Resource
      resource:
        name: cpu
        target:
          type: Utilization
          averageUtilization: 70
  behavior:
    scaleDown:
      stabilizationWindowSeconds: 300
