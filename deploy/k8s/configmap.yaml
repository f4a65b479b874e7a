# Settings shared by the serving pods and the trainer (docs/OPERATIONS.md lists every LOGNN_
# variable). A ConfigMap change reaches running pods only when they restart:
# `kubectl rollout restart deployment/lognn deployment/lognn-trainer`.
apiVersion: v1
kind: ConfigMap
metadata:
  name: lognn-settings
  # Checks of checkov (checkov -d deploy) that do not apply here, each with its reason.
  annotations:
    checkov.io/skip1: CKV_K8S_21=namespace-agnostic on purpose; set it in kustomization.yaml or with -n (docs/DEPLOY.md)
  labels:
    app.kubernetes.io/name: lognn
data:
  # Where store-claim.yaml is mounted in every pod.
  LOGNN_MODEL_STORE: /store
  LOGNN_LOG_LEVEL: info
  LOGNN_WATCH_INTERVAL_S: "1.0"
  LOGNN_TRAFFIC_SAMPLE: "0.1"
  LOGNN_TRAFFIC_FILE_CELLS: "64"
  LOGNN_TRAFFIC_MAX_FILES: "16"
  LOGNN_WRITER_WAIT_S: "10"
  # One torch thread per solver thread; a pod scales by replicas, not by threads.
  LOGNN_TORCH_THREADS: "1"
  LOGNN_FINETUNE_THREADS: "1"
