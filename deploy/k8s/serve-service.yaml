# The serving pods behind one ClusterIP: port 80 in the cluster, the pods' port 8000.
# Put an Ingress or a LoadBalancer Service in front for callers outside the cluster.
apiVersion: v1
kind: Service
metadata:
  name: lognn
  # Checks of checkov (checkov -d deploy) that do not apply here, each with its reason.
  annotations:
    checkov.io/skip1: CKV_K8S_21=namespace-agnostic on purpose; set it in kustomization.yaml or with -n (docs/DEPLOY.md)
  labels:
    app.kubernetes.io/name: lognn
    app.kubernetes.io/component: serve
spec:
  type: ClusterIP
  selector:
    app.kubernetes.io/name: lognn
    app.kubernetes.io/component: serve
  ports:
    - name: http
      port: 80
      targetPort: http
      protocol: TCP
