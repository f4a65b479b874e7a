# The one model store of the cluster: versions, the active pointer, job records and the
# replicas' traffic files. Every serving pod and the trainer mount it at once, so it must be
# ReadWriteMany (NFS or a cloud file store; docs/DEPLOY.md, "The store claim"). Set
# storageClassName to such a class if the cluster's default class is ReadWriteOnce.
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: lognn-store
  labels:
    app.kubernetes.io/name: lognn
spec:
  accessModes:
    - ReadWriteMany
  resources:
    requests:
      # A version is about 55 kB and the reference set 1.5 MB; traffic files are bounded
      # (LOGNN_TRAFFIC_MAX_FILES per replica). 1 GiB leaves room for a long history.
      storage: 1Gi
