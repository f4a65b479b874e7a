# The one writer: `lognn trainer` runs the cluster's fine-tunes and publishes and activates
# versions in the shared store; the serving pods pick them up by watching the active pointer
# (docs/DEPLOY.md, "The trainer"). One replica, and Recreate so that an update stops the old
# trainer before it starts the new one.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: lognn-trainer
  # Checks of checkov (checkov -d deploy) that do not apply here, each with its reason.
  annotations:
    checkov.io/skip1: CKV_K8S_21=namespace-agnostic on purpose; set it in kustomization.yaml or with -n (docs/DEPLOY.md)
    checkov.io/skip2: CKV_K8S_14=the tag is set by kustomization.yaml's images (kustomize edit set image)
    checkov.io/skip3: CKV_K8S_43=the digest of an image you build is known only after the push; set it with kustomize edit set image, naming REGISTRY/lognn@sha256:DIGEST (docs/DEPLOY.md)
    checkov.io/skip4: CKV_K8S_15=IfNotPresent suits an immutable tag or digest; Always adds a registry round trip to every start and fails when the registry is down
    checkov.io/skip5: CKV_K8S_9=the trainer takes no traffic (no Service selects it), so readiness means nothing; liveness restarts a hung one
  labels:
    app.kubernetes.io/name: lognn
    app.kubernetes.io/component: trainer
spec:
  replicas: 1
  revisionHistoryLimit: 5
  selector:
    matchLabels:
      app.kubernetes.io/name: lognn
      app.kubernetes.io/component: trainer
  strategy:
    type: Recreate
  template:
    metadata:
      labels:
        app.kubernetes.io/name: lognn
        app.kubernetes.io/component: trainer
    spec:
      # As in serve-deployment.yaml: no LOGNN_* variables injected for the Service named lognn.
      enableServiceLinks: false
      # As in serve-deployment.yaml: no Kubernetes API calls, so no token.
      automountServiceAccountToken: false
      # A fine-tune stopped by SIGTERM leaves only staging files, which the next writer removes.
      terminationGracePeriodSeconds: 30
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        fsGroupChangePolicy: OnRootMismatch
        seccompProfile:
          type: RuntimeDefault
      initContainers:
        # Whichever pod starts first on an empty claim seeds it (model_store/seed.py).
        - name: seed-store
          image: lognn
          imagePullPolicy: IfNotPresent
          command: ["python", "-m", "model_store.seed", "/app/model_store", "/store"]
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          resources:
            requests:
              cpu: 100m
              memory: 256Mi
            limits:
              cpu: "1"
              memory: 512Mi
          volumeMounts:
            - name: store
              mountPath: /store
            - name: tmp
              mountPath: /tmp
      containers:
        - name: trainer
          image: lognn
          imagePullPolicy: IfNotPresent
          args: ["lognn", "trainer"]
          envFrom:
            - configMapRef:
                name: lognn-settings
          env:
            - name: NUMBA_CACHE_DIR
              value: /tmp/numba
          # `lognn trainer --probe` exits 0 while the trainer's heartbeat in the store is
          # fresh. It starts a Python process, so the timeouts are seconds, not milliseconds.
          startupProbe:
            exec:
              command: ["lognn", "trainer", "--probe"]
            periodSeconds: 10
            timeoutSeconds: 20
            failureThreshold: 18
          livenessProbe:
            exec:
              command: ["lognn", "trainer", "--probe"]
            periodSeconds: 30
            timeoutSeconds: 20
            failureThreshold: 3
          # A fine-tune trains in one process with LOGNN_FINETUNE_THREADS torch threads; the
          # limit leaves room for a larger fine-tune (docs/DEPLOY.md, "Resources").
          resources:
            requests:
              cpu: "1"
              memory: 1Gi
            limits:
              cpu: "2"
              memory: 3Gi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: store
              mountPath: /store
            - name: tmp
              mountPath: /tmp
      volumes:
        - name: store
          persistentVolumeClaim:
            claimName: lognn-store
        - name: tmp
          emptyDir:
            sizeLimit: 256Mi
