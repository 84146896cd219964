# taco-server replicas. They are stateless (the model is read once at start), so any replica can
# answer any request: spread the clients over them with the headless Service (client-side
# balancing, service-headless.yaml) or put an L7 gRPC balancer in front (docs/deploy.md).
#
# Image: the repository's Dockerfile (`docker build -t taco-server .`), which runs as uid/gid
# 10001, serves gRPC on 0.0.0.0:50051 (TACO_LISTEN) and Prometheus on 0.0.0.0:9464
# (TACO_METRICS_LISTEN) and loads /opt/taco/models/full.json (TACO_MODEL). Push it to your
# registry and set the name in kustomization.yaml (`images:`).
apiVersion: apps/v1
kind: Deployment
metadata:
  name: taco-server
  labels:
    app.kubernetes.io/name: taco-server
    app.kubernetes.io/component: server
    app.kubernetes.io/part-of: taco
spec:
  # The HorizontalPodAutoscaler (hpa.yaml) owns the replica count once it runs; this is the
  # count before it does. Two, so that one can drain (PodDisruptionBudget, pdb.yaml).
  replicas: 2
  revisionHistoryLimit: 5
  selector:
    matchLabels:
      app.kubernetes.io/name: taco-server
  strategy:
    type: RollingUpdate
    rollingUpdate:
      maxUnavailable: 0
      maxSurge: 1
  template:
    metadata:
      labels:
        app.kubernetes.io/name: taco-server
        app.kubernetes.io/component: server
        app.kubernetes.io/part-of: taco
      annotations:
        # Read by the scrape configuration in prometheus-config.yaml.
        prometheus.io/scrape: "true"
        prometheus.io/port: "9464"
        prometheus.io/path: /metrics
    spec:
      # After SIGTERM the server reports NOT_SERVING, stops accepting and drains in-flight
      # requests for at most --shutdown-grace-s (default 10 s); then it exits 0. The preStop
      # pause first lets endpoint removal reach the clients and balancers.
      terminationGracePeriodSeconds: 30
      automountServiceAccountToken: false
      enableServiceLinks: false
      securityContext:
        # The Dockerfile's `USER 10001:10001` (user and group `taco`).
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      # One replica per node where possible: a node failure then takes one replica.
      topologySpreadConstraints:
        - maxSkew: 1
          topologyKey: kubernetes.io/hostname
          whenUnsatisfiable: ScheduleAnyway
          labelSelector:
            matchLabels:
              app.kubernetes.io/name: taco-server
      containers:
        - name: taco-server
          image: taco-server:latest
          # A locally built or side-loaded image (kind, minikube, k3s); use Always with a
          # registry tag that moves.
          imagePullPolicy: IfNotPresent
          # The image's ENTRYPOINT is taco-server; flags go here (every flag also has the env
          # variable below or the defaults of server/taco-server/README.md).
          args: []
          env:
            # ONNX Runtime threads = the CPU limit below (2). Explicit, so that it does not
            # depend on how the runtime reads the cgroup quota.
            - name: TACO_THREADS
              value: "2"
            # The image's defaults, spelled out (TACO_LISTEN 0.0.0.0:50051, metrics :9464).
            - name: TACO_LISTEN
              value: 0.0.0.0:50051
            - name: TACO_METRICS_LISTEN
              value: 0.0.0.0:9464
            # The model: by default the one in the image, /opt/taco/models/full.json (also
            # notraj.json there). For a model from a volume see the commented variant below.
            - name: TACO_MODEL
              value: /opt/taco/models/full.json
            #   value: /models/full.json        # with the `models` volume below
            - name: RUST_LOG
              value: info
            # Bearer token (GainTuner calls only; health and reflection stay open): mount a
            # Secret and point TACO_AUTH_TOKEN_FILE at it, e.g.
            #   kubectl -n taco create secret generic taco-auth --from-file=token=./token
            # - name: TACO_AUTH_TOKEN_FILE
            #   value: /etc/taco/auth/token
          ports:
            - name: grpc
              containerPort: 50051
              protocol: TCP
            - name: metrics
              containerPort: 9464
              protocol: TCP
          # Native gRPC probes (grpc.health.v1.Health/Check, Kubernetes >= 1.27 GA). The server
          # reports SERVING for "" (the whole server) and for "taco.v1.GainTuner" once the model
          # is loaded and it listens, NOT_SERVING for both after SIGTERM
          # (server/taco-server/src/server.rs). These probes speak plaintext gRPC: with TLS on
          # (TACO_TLS_CERT / TACO_TLS_KEY) replace them with the server's own client,
          #   exec: {command: [taco-server, health, --addr, "localhost:50051",
          #                    --tls-ca, /etc/taco/tls/ca.crt, --service, taco.v1.GainTuner]}
          # (the certificate must then name localhost: the name in --addr is the one verified).
          startupProbe:
            grpc:
              port: 50051
            periodSeconds: 2
            failureThreshold: 30
          readinessProbe:
            grpc:
              port: 50051
              service: taco.v1.GainTuner
            periodSeconds: 5
            timeoutSeconds: 2
            failureThreshold: 2
          livenessProbe:
            grpc:
              port: 50051
            periodSeconds: 10
            # Health is answered on the tokio runtime, not by the engine thread, so a long
            # batch does not delay it; the timeout is lenient for a saturated node all the same.
            timeoutSeconds: 5
            failureThreshold: 3
          lifecycle:
            preStop:
              # /bin/sleep of the debian:bookworm-slim runtime image.
              exec:
                command: ["sleep", "5"]
          # CPU, from the benchmarks in server/taco-server/README.md ("Benchmarks"): the search is
          # FLOP-bound and scales to 2 cores (OptimizeGains p50 16.5 ms on 2 cores vs 30.1 ms on
          # 1, default budget; about 60 answers/s per 2-core server = 30 vehicles at 2 Hz).
          # Memory: peak RSS (VmHWM) of the release server with models/full.json, measured for
          # this file (docs/deploy.md, "Capacity per replica"): 52 MiB under a 100-vehicle
          # overload at the default budget; 830 MiB for search rounds of about 65 536 rows, the
          # largest forward pass (bigger rounds run in chunks of that size; one OptimizeGains of
          # 128 vehicles at the default budget is such a round), after which ONNX Runtime keeps
          # its arena. 1 GiB covers that with about 20 % headroom; with trusted clients on the
          # default budget 256Mi is plenty. requests = limits: Guaranteed QoS, and with the
          # kubelet's static CPU manager two whole cores.
          resources:
            requests:
              cpu: "2"
              memory: 1Gi
            limits:
              cpu: "2"
              memory: 1Gi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            runAsNonRoot: true
            runAsUser: 10001
            runAsGroup: 10001
            capabilities:
              drop: ["ALL"]
            seccompProfile:
              type: RuntimeDefault
          volumeMounts:
            # The root filesystem is read-only; a small scratch /tmp for libraries that want one.
            - name: tmp
              mountPath: /tmp
            # - name: models                    # model from a volume (see below)
            #   mountPath: /models
            #   readOnly: true
            # - name: auth                      # bearer token (see TACO_AUTH_TOKEN_FILE)
            #   mountPath: /etc/taco/auth
            #   readOnly: true
      volumes:
        - name: tmp
          emptyDir:
            sizeLimit: 64Mi
        # Model from a volume instead of the image: a PersistentVolumeClaim (or any volume)
        # holding X.json next to X.onnx (and full_grad.onnx for AdaptTrajectory), e.g.
        #   kubectl -n taco cp models/full.json <pod>:/models/ …  or a PVC filled by a Job.
        # A ConfigMap also works for small models (binaryData, 1 MiB limit per ConfigMap:
        # models/full.onnx is larger, so use a PVC or an image volume for the shipped ones).
        # Then set TACO_MODEL=/models/full.json above and mount it at /models.
        # - name: models
        #   persistentVolumeClaim:
        #     claimName: taco-models
        #     readOnly: true
        # - name: auth
        #   secret:
        #     secretName: taco-auth
        #     defaultMode: 0440
