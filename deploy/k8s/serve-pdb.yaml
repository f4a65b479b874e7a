# Voluntary disruptions (node drains, cluster upgrades) evict at most one serving pod at a
# time, so the others keep answering while it is replaced.
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: lognn
  labels:
    app.kubernetes.io/name: lognn
    app.kubernetes.io/component: serve
spec:
  maxUnavailable: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: lognn
      app.kubernetes.io/component: serve
