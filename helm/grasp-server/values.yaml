# Default values for grasp-server. Every key is documented in README.md and checked by
# values.schema.json (unknown keys are refused).

# -- Pods when autoscaling is off (ignored when autoscaling.enabled).
replicaCount: 2

image:
  # -- Image built from the repository's Dockerfile.
  repository: grasp-server
  # -- Tag; empty means the chart's appVersion.
  tag: ""
  pullPolicy: IfNotPresent

imagePullSecrets: []
nameOverride: ""
fullnameOverride: ""

serviceAccount:
  # -- Create a ServiceAccount for the pods (the server uses no Kubernetes API).
  create: true
  # -- Name; empty means the full name (or `default` when create is false).
  name: ""
  annotations: {}

podAnnotations: {}
podLabels: {}

# The server's flags, passed as GRASP_* environment variables (see server/src/config.rs).
server:
  # -- gRPC port (planner, grpc.health.v1, reflection): GRASP_LISTEN.
  grpcPort: 50051
  # -- Admin HTTP port (/metrics, /live, /ready): GRASP_METRICS_LISTEN.
  adminPort: 9090
  # -- Address both ports bind to; "::" for IPv6 or dual-stack clusters.
  bindAddress: "0.0.0.0"
  # -- Largest request message, bytes (a 1M-point cloud with normals is 24 MB): GRASP_MAX_MESSAGE_BYTES.
  maxMessageBytes: 67108864
  # -- Most points in one cloud: GRASP_MAX_POINTS.
  maxPoints: 2000000
  # -- Plans running at once; 0 = one per CPU the container may use (its CPU limit, else the node's cores): GRASP_MAX_CONCURRENT_PLANS.
  maxConcurrentPlans: 0
  # -- Plans that may wait for a slot; beyond, calls are shed with RESOURCE_EXHAUSTED: GRASP_MAX_QUEUED_PLANS.
  maxQueuedPlans: 8
  # -- Most bytes of planning-request bodies held at once by admitted calls; a call whose body would go over is shed with RESOURCE_EXHAUSTED. At least maxMessageBytes: GRASP_MAX_INFLIGHT_BYTES.
  maxInflightBytes: 268435456
  # -- Longest plan when the client sets no deadline or a longer one, seconds: GRASP_MAX_PLAN_TIME_S.
  maxPlanTimeS: 10
  # -- After SIGTERM, seconds of health NOT_SERVING (new plans UNAVAILABLE) before the listener closes: GRASP_DRAIN_DELAY_S.
  drainDelayS: 5
  # -- After the drain delay, seconds in-flight calls get to finish: GRASP_SHUTDOWN_GRACE_S.
  shutdownGraceS: 10
  # -- Seconds between looks at the models directory for new or replaced models: GRASP_MODELS_POLL_S.
  modelsPollS: 2
  # -- `json` or `text`: GRASP_LOG_FORMAT.
  logFormat: json
  # -- Log filter, e.g. `info` or `warn,grasp_server=debug`: GRASP_LOG.
  log: info
  tls:
    # -- A kubernetes.io/tls Secret (`tls.crt`, `tls.key`, and `ca.crt` for mutual TLS) in the release's namespace; set, gRPC is served over TLS only (GRASP_TLS_CERT, GRASP_TLS_KEY) and the readiness probe moves to GET /ready on the admin port (the kubelet's gRPC probe speaks plaintext). "" = plain HTTP/2.
    secretName: ""
    # -- With secretName: require client certificates signed by the Secret's `ca.crt` (mutual TLS): GRASP_TLS_CLIENT_CA.
    requireClientCert: false
  # -- Extra environment variables for the container (list of EnvVar).
  extraEnv: []

# -- Seconds of preStop sleep before SIGTERM (the kubelet's native sleep action, Kubernetes
# 1.30+); the pod keeps serving normally while endpoints drop it. 0 = none.
preStopSleepSeconds: 0
# -- Pod termination grace period, seconds; null = preStopSleepSeconds + drainDelayS +
# shutdownGraceS + 5, rounded up. A value not above that sum is refused.
terminationGracePeriodSeconds: null

# -- Gripper TOML files added to the built-in catalogue (`default`, `flat`): file name
# (without `.toml`) → the file's text, in the format documented on GripperSpec in
# planner/src/gripper.rs. Mounted at /etc/grasp/grippers (GRASP_GRIPPERS_DIR). A bad
# file stops the server at start-up, so a broken catalogue never becomes ready.
# examples/grippers.yaml holds a working example.
grippers: {}

# -- Learned-explorer models: a ConfigMap in the release's namespace whose `binaryData` keys
# are `GRIPPER.onnx` files (from `grasp-train`), mounted at /etc/grasp/models
# (GRASP_MODELS_DIR) in place of the models shipped in the image. Updating the ConfigMap
# updates the models without a restart (the kubelet swaps the files atomically); a file that
# does not load is refused and the previous model keeps serving. "" = the image's models.
modelsConfigMap: ""

resources:
  requests:
    cpu: "2"
    memory: 1Gi
  limits:
    memory: 4Gi

probes:
  # -- gRPC health check (grpc.health.v1) on the gRPC port: NOT_SERVING once draining.
  readiness:
    enabled: true
    periodSeconds: 5
    timeoutSeconds: 2
    failureThreshold: 2
  # -- GET /live on the admin port.
  liveness:
    enabled: true
    periodSeconds: 10
    timeoutSeconds: 2
    failureThreshold: 3

service:
  # -- The ClusterIP Service (kube-proxy balances connections, not calls).
  type: ClusterIP
  annotations: {}
  # -- Also a headless Service (`<fullname>-headless`) whose DNS name lists every pod, for
  # client-side balancing across replicas.
  headless: true

autoscaling:
  enabled: false
  minReplicas: 2
  maxReplicas: 10
  # -- Average CPU utilisation (of requests) to aim for, percent; null = not used.
  targetCPUUtilizationPercentage: 70
  # -- Average memory utilisation (of requests), percent; null = not used.
  targetMemoryUtilizationPercentage: null
  # -- HorizontalPodAutoscaler `behavior`, as is.
  behavior: {}

podDisruptionBudget:
  enabled: true
  # -- Exactly one of minAvailable and maxUnavailable (integer or percentage).
  maxUnavailable: 1
  minAvailable: null

# -- Spread replicas over nodes (soft: ScheduleAnyway), so that a node loss leaves others.
spreadAcrossNodes: true
topologySpreadConstraints: []
nodeSelector: {}
tolerations: []
affinity: {}
priorityClassName: ""

podSecurityContext:
  runAsNonRoot: true
  runAsUser: 65532
  runAsGroup: 65532
  fsGroup: 65532
  seccompProfile:
    type: RuntimeDefault

securityContext:
  runAsNonRoot: true
  readOnlyRootFilesystem: true
  allowPrivilegeEscalation: false
  capabilities:
    drop:
      - ALL
  seccompProfile:
    type: RuntimeDefault

networkPolicy:
  enabled: false
  # -- Peers (NetworkPolicyPeer) allowed to call the gRPC port; empty = any.
  grpcFrom: []
  # -- Peers allowed on the admin port (Prometheus); empty = any.
  adminFrom: []

metrics:
  serviceMonitor:
    # -- A ServiceMonitor (monitoring.coreos.com/v1, Prometheus Operator) for /metrics.
    enabled: false
    interval: 30s
    scrapeTimeout: 10s
    # -- Extra labels, e.g. the `release` label your Prometheus selects on.
    labels: {}
  prometheusRule:
    # -- A PrometheusRule with the alerts below.
    enabled: false
    labels: {}
    # -- Extra labels on every alert.
    alertLabels: {}
    shedRatio:
      # -- Alert when more than this fraction of plan calls is shed as overloaded.
      threshold: 0.05
      for: 10m
      severity: warning
    planLatencyP99:
      # -- Alert when the p99 latency of PlanGrasps/StreamGrasps exceeds this, seconds.
      thresholdSeconds: 8
      for: 10m
      severity: warning
    errorRatio:
      # -- Alert when more than this fraction of planner calls ends in one of `codes`.
      threshold: 0.01
      # -- Status codes that count as server errors (a regular expression).
      codes: "UNKNOWN|INTERNAL|DATA_LOSS|UNIMPLEMENTED"
      for: 5m
      severity: critical

dashboard:
  # -- A ConfigMap holding the Grafana dashboard, labelled for the Grafana sidecar.
  enabled: false
  labels:
    grafana_dashboard: "1"
  # -- e.g. `grafana_folder: Robotics` for the sidecar's folder annotation.
  annotations: {}
