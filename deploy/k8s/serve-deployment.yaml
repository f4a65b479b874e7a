# The serving replicas: `lognn serve` in the replica role, each pod one server process that
# reads the shared store and follows its active pointer (docs/DEPLOY.md, "Kubernetes").
apiVersion: apps/v1
kind: Deployment
metadata:
  name: lognn
  # Checks of checkov (checkov -d deploy) that do not apply here, each with its reason.
  annotations:
    checkov.io/skip1: CKV_K8S_21=namespace-agnostic on purpose; set it in kustomization.yaml or with -n (docs/DEPLOY.md)
    checkov.io/skip2: CKV_K8S_14=the tag is set by kustomization.yaml's images (kustomize edit set image)
    checkov.io/skip3: CKV_K8S_43=the digest of an image you build is known only after the push; set it with kustomize edit set image, naming REGISTRY/lognn@sha256:DIGEST (docs/DEPLOY.md)
    checkov.io/skip4: CKV_K8S_15=IfNotPresent suits an immutable tag or digest; Always adds a registry round trip to every start and fails when the registry is down
    checkov.io/skip5: CKV_K8S_35=the service reads its tokens from LOGNN_API_TOKEN and LOGNN_ADMIN_TOKEN only; the pod shows them to no other process
  labels:
    app.kubernetes.io/name: lognn
    app.kubernetes.io/component: serve
spec:
  # No replicas field: serve-hpa.yaml owns the count (a fixed one here would reset it at
  # every apply).
  revisionHistoryLimit: 5
  selector:
    matchLabels:
      app.kubernetes.io/name: lognn
      app.kubernetes.io/component: serve
  strategy:
    type: RollingUpdate
    rollingUpdate:
      # A new pod must pass /readyz (model loaded and warmed up) before an old one goes.
      maxSurge: 1
      maxUnavailable: 0
  template:
    metadata:
      labels:
        app.kubernetes.io/name: lognn
        app.kubernetes.io/component: serve
      # For annotation-driven Prometheus scrapes. /metrics needs the API token unless
      # LOGNN_PUBLIC_ROUTES names metrics, and such a scrape sends none: set one of the two, or
      # use deploy/monitoring/servicemonitor.yaml, which sends the token.
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "8000"
        prometheus.io/path: /metrics
    spec:
      # Kubernetes would otherwise set LOGNN_PORT=tcp://<ip>:80 and other LOGNN_* variables
      # for the Service named lognn, which the settings would read as theirs.
      enableServiceLinks: false
      # The service calls no Kubernetes API, so the pod gets no token to leak.
      automountServiceAccountToken: false
      # One serving pod per node while nodes allow it, so that the PodDisruptionBudget keeps a
      # pod serving through a node drain (two pods on one node would leave together); across
      # zones where the nodes name one. pod-template-hash: a rolling update's new pods are
      # spread among themselves, not counted against the old ones'.
      topologySpreadConstraints:
        - maxSkew: 1
          topologyKey: kubernetes.io/hostname
          whenUnsatisfiable: DoNotSchedule
          labelSelector:
            matchLabels:
              app.kubernetes.io/name: lognn
              app.kubernetes.io/component: serve
          matchLabelKeys: ["pod-template-hash"]
        - maxSkew: 1
          topologyKey: topology.kubernetes.io/zone
          whenUnsatisfiable: ScheduleAnyway
          labelSelector:
            matchLabels:
              app.kubernetes.io/name: lognn
              app.kubernetes.io/component: serve
          matchLabelKeys: ["pod-template-hash"]
      # uvicorn drains in-flight requests for up to 15 s after SIGTERM; preStop adds 5 s first.
      terminationGracePeriodSeconds: 30
      securityContext:
        # The image's user (Dockerfile: useradd --uid 10001 lognn).
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        # Makes the store claim writable by that user on volumes that honour fsGroup.
        fsGroup: 10001
        fsGroupChangePolicy: OnRootMismatch
        seccompProfile:
          type: RuntimeDefault
      initContainers:
        # An empty claim gets the image's shipped model; a store with a pointer or a version
        # is left as it is (model_store/seed.py).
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
        - name: lognn
          image: lognn
          imagePullPolicy: IfNotPresent
          # The image's entrypoint (tini) stays; this is its CMD, spelled out.
          args: ["lognn", "serve"]
          ports:
            - name: http
              containerPort: 8000
              protocol: TCP
          envFrom:
            - configMapRef:
                name: lognn-settings
          env:
            - name: LOGNN_HOST
              value: 0.0.0.0
            - name: LOGNN_PORT
              value: "8000"
            - name: LOGNN_ROLE
              value: replica
            # One server process per pod: scale with pods (the HPA), not with workers.
            - name: LOGNN_WORKERS
              value: "1"
            - name: LOGNN_REPLICA_ID
              valueFrom:
                fieldRef:
                  fieldPath: metadata.name
            - name: LOGNN_API_TOKEN
              valueFrom:
                secretKeyRef:
                  name: lognn-tokens
                  key: api-token
            - name: LOGNN_ADMIN_TOKEN
              valueFrom:
                secretKeyRef:
                  name: lognn-tokens
                  key: admin-token
            # numba caches its compiled move rounds on disk; the root filesystem is read-only
            # and without a writable cache directory the import fails. `lognn serve` fills it
            # at start from the kernels compiled into the image (LOGNN_NUMBA_CACHE_SEED, set by
            # the image), so a fresh pod loads them rather than compiling them.
            - name: NUMBA_CACHE_DIR
              value: /tmp/numba
          # /healthz answers once uvicorn listens (about 2.5 s after start on the 2-core VM);
          # the allowance is 3 minutes for slower nodes.
          startupProbe:
            httpGet:
              path: /healthz
              port: http
            periodSeconds: 2
            timeoutSeconds: 2
            failureThreshold: 90
          # Ready once the active version is loaded and warmed up (about 4 s on that VM with the
          # image's kernel seed, 33-76 s where the kernels compile: a CPU unlike the build host's); until
          # then /allocate would answer with local-search only, so no traffic comes here.
          # Overload is shed by admission (429), not by leaving the Service: a pod whose CPU is
          # saturated may answer a probe late, and removing it would move its load onto the
          # others, which then fail in turn. So a probe waits 5 s, and a pod leaves only after
          # 6 misses in a row (a minute); becoming ready still takes one success.
          readinessProbe:
            httpGet:
              path: /readyz
              port: http
            periodSeconds: 10
            timeoutSeconds: 5
            failureThreshold: 6
            successThreshold: 1
          livenessProbe:
            httpGet:
              path: /healthz
              port: http
            periodSeconds: 10
            timeoutSeconds: 3
            failureThreshold: 3
          lifecycle:
            # Leave the Service's endpoints before uvicorn stops accepting connections.
            preStop:
              exec:
                command: ["sleep", "5"]
          # Sized from `lognn bench startup` (docs/DEPLOY.md, "Resources"): the server and the
          # five processes it starts (four iterative solvers and multiprocessing's tracker) hold
          # about 1.0 GB PSS once ready; the server grew to 0.49 GB RSS serving a 48 000-link
          # cell (docs/BENCHMARKS.md). One CPU per pod at the request; bursts to two.
          resources:
            requests:
              cpu: "1"
              memory: 1536Mi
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
        # The only writable path besides the store: numba's cache and Python's temporaries.
        - name: tmp
          emptyDir:
            sizeLimit: 256Mi
