# The LOGNN service on Kubernetes: `kubectl apply -k deploy/k8s` (docs/DEPLOY.md, "Kubernetes").
# Namespace-agnostic: add `namespace: <yours>` here or pass `-n`. The token Secret is not listed:
# create it first (secret.example.yaml shows its shape), so that a forgotten step fails closed
# (the pods do not start) instead of serving with example tokens.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - configmap.yaml
  - store-claim.yaml
  - serve-deployment.yaml
  - serve-service.yaml
  - serve-hpa.yaml
  - serve-pdb.yaml
  - trainer-deployment.yaml
  - network-policy.yaml
# The image built from the repository's Dockerfile; point newName at your registry.
images:
  - name: lognn
    newName: lognn
    newTag: 0.1.0
