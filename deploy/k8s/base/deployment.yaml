apiVersion: apps/v1
kind: Deployment
metadata:
  name: imle-vla
  labels:
    app.kubernetes.io/name: imle-vla
spec:
  replicas: 2
  revisionHistoryLimit: 3
  selector:
    matchLabels:
      app.kubernetes.io/name: imle-vla
  strategy:
    type: RollingUpdate
    rollingUpdate:
      maxUnavailable: 0   # a new pod must be ready (model loaded, warmed) before an old one goes
      maxSurge: 1
  template:
    metadata:
      labels:
        app.kubernetes.io/name: imle-vla
      annotations:
        # For Prometheus setups that discover pods by annotation (the prometheus-adapter HPA
        # example needs the pod's metrics in Prometheus with namespace and pod labels).
        prometheus.io/scrape: "true"
        prometheus.io/port: "8080"
        prometheus.io/path: /metrics
    spec:
      # Long enough for the server's drain: readiness 503, in-flight requests finish, exit.
      terminationGracePeriodSeconds: 30
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: server
          image: imle-vla
          imagePullPolicy: IfNotPresent
          args: ["serve"]
          envFrom:
            - configMapRef:
                name: imle-vla-config
          env:
            - name: IMLE_VLA_API_KEY
              valueFrom:
                secretKeyRef:
                  name: imle-vla-api-key
                  key: api-key
                  optional: true   # no Secret: no API key required
          ports:
            - name: grpc
              containerPort: 50051
              protocol: TCP
            - name: http
              containerPort: 8080
              protocol: TCP
            - name: ws
              containerPort: 8000
              protocol: TCP
          # Loading a full pi0.5 checkpoint takes a while; liveness waits for this to pass.
          startupProbe:
            httpGet:
              path: /healthz
              port: http
            periodSeconds: 5
            failureThreshold: 60
          livenessProbe:
            httpGet:
              path: /healthz
              port: http
            periodSeconds: 10
            timeoutSeconds: 2
            failureThreshold: 3
          # 200 only when loaded, warmed and not draining: traffic goes to ready pods only.
          readinessProbe:
            httpGet:
              path: /readyz
              port: http
            periodSeconds: 5
            timeoutSeconds: 2
            failureThreshold: 2
          lifecycle:
            # Endpoints are removed asynchronously; a short pause before SIGTERM keeps new
            # requests from reaching a pod that already drains.
            preStop:
              exec:
                command: ["sleep", "5"]
          # Sized for the built-in model. A full pi0.5 checkpoint (about 3.35 B parameters) runs
          # in f32 on CPU: about 14 GiB of weights, so raise memory to ~16Gi and CPU to what the
          # robots' control rate needs.
          resources:
            requests:
              cpu: "2"
              memory: 2Gi
            limits:
              memory: 4Gi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: checkpoints
              mountPath: /checkpoints
              readOnly: true
            - name: tmp
              mountPath: /tmp
      volumes:
        # Replace with the volume holding your checkpoints (a PersistentVolumeClaim with
        # ReadOnlyMany, an image volume, or an init container that downloads them), then set
        # IMLE_VLA_CHECKPOINT=/checkpoints/<dir> in the ConfigMap.
        - name: checkpoints
          emptyDir: {}
        - name: tmp
          emptyDir: {}
