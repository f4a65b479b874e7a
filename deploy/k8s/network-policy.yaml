# What may reach the pods, and what they may reach. The serving pods take HTTP on their port
# 8000 (callers through the Service, an ingress controller, Prometheus) and open no connection
# themselves; the trainer takes none and opens none: both kinds meet only through the store,
# a volume the kubelet mounts, not a connection of the pod. Kubelet probes come from the node
# and are not subject to these policies on the common network plugins. Narrow the serving
# pods' `from` to the namespaces of your callers where you know them.
# Needs a network plugin that enforces NetworkPolicy (Calico, Cilium, ...); others ignore it.
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: lognn
  labels:
    app.kubernetes.io/name: lognn
    app.kubernetes.io/component: serve
spec:
  podSelector:
    matchLabels:
      app.kubernetes.io/name: lognn
      app.kubernetes.io/component: serve
  policyTypes: ["Ingress", "Egress"]
  ingress:
    - ports:
        - port: http
          protocol: TCP
  # No egress rule: nothing leaves the pod, DNS included (the service resolves no names).
  egress: []
---
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: lognn-trainer
  labels:
    app.kubernetes.io/name: lognn
    app.kubernetes.io/component: trainer
spec:
  podSelector:
    matchLabels:
      app.kubernetes.io/name: lognn
      app.kubernetes.io/component: trainer
  policyTypes: ["Ingress", "Egress"]
  ingress: []
  egress: []
