# EXAMPLE ONLY: the shape of the token Secret the pods read. Do not apply these values.
# kustomization.yaml does not list this file; create the real Secret first, e.g.
#   kubectl create secret generic lognn-tokens \
#     --from-literal=api-token="$(openssl rand -hex 32)" \
#     --from-literal=admin-token="$(openssl rand -hex 32)"
# api-token guards /allocate; admin-token guards /finetune* and model activation
# (docs/OPERATIONS.md, "Tokens").
apiVersion: v1
kind: Secret
metadata:
  name: lognn-tokens
  # Checks of checkov (checkov -d deploy) that do not apply here, each with its reason.
  annotations:
    checkov.io/skip1: CKV_K8S_21=namespace-agnostic on purpose; set it in kustomization.yaml or with -n (docs/DEPLOY.md)
  labels:
    app.kubernetes.io/name: lognn
type: Opaque
stringData:
  api-token: EXAMPLE-ONLY-replace-with-a-random-api-token
  admin-token: EXAMPLE-ONLY-replace-with-a-random-admin-token
