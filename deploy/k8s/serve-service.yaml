# The serving pods behind one ClusterIP: port 80 in the cluster, the pods' port 8000.
# Put an Ingress or a LoadBalancer Service in front for callers outside the cluster.
apiVersion: v1
kind: Service
metadata:
  name: lognn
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
