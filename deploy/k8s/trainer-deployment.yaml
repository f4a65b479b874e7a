# The one writer: `lognn trainer` runs the cluster's fine-tunes and publishes and activates
# versions in the shared store; the serving pods pick them up by watching the active pointer
# (docs/DEPLOY.md, "The trainer"). One replica, and Recreate so that an update stops the old
# trainer before it starts the new one.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: lognn-trainer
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
