{{- $s := .Values.server }}
{{- if eq ($s.grpcPort | int) ($s.adminPort | int) }}
{{- fail (printf "server.grpcPort and server.adminPort must differ (both %v)" $s.grpcPort) }}
{{- end }}
{{- if lt ($s.maxInflightBytes | int64) ($s.maxMessageBytes | int64) }}
{{- fail (printf "server.maxInflightBytes (%v) must be at least server.maxMessageBytes (%v)" $s.maxInflightBytes $s.maxMessageBytes) }}
{{- end }}
{{- if and $s.tls.requireClientCert (not $s.tls.secretName) }}
{{- fail "server.tls.requireClientCert needs server.tls.secretName: mutual TLS is TLS with client certificates" }}
{{- end }}
apiVersion: apps/v1
kind: Deployment
metadata:
  name: {{ include "grasp-server.fullname" . }}
  labels:
    {{- include "grasp-server.labels" . | nindent 4 }}
spec:
  {{- if not .Values.autoscaling.enabled }}
  replicas: {{ .Values.replicaCount }}
  {{- end }}
  selector:
    matchLabels:
      {{- include "grasp-server.selectorLabels" . | nindent 6 }}
  template:
    metadata:
      {{- if or .Values.grippers .Values.podAnnotations }}
      annotations:
        {{- if .Values.grippers }}
        # Roll the pods when the catalogue changes: the server reads it once, at start-up.
        checksum/grippers: {{ include (print $.Template.BasePath "/configmap-grippers.yaml") . | sha256sum }}
        {{- end }}
        {{- with .Values.podAnnotations }}
        {{- toYaml . | nindent 8 }}
        {{- end }}
      {{- end }}
      labels:
        {{- include "grasp-server.labels" . | nindent 8 }}
        {{- with .Values.podLabels }}
        {{- toYaml . | nindent 8 }}
        {{- end }}
    spec:
      {{- with .Values.imagePullSecrets }}
      imagePullSecrets:
        {{- toYaml . | nindent 8 }}
      {{- end }}
      serviceAccountName: {{ include "grasp-server.serviceAccountName" . }}
      # The server never calls the Kubernetes API.
      automountServiceAccountToken: false
      {{- with .Values.priorityClassName }}
      priorityClassName: {{ . }}
      {{- end }}
      securityContext:
        {{- toYaml .Values.podSecurityContext | nindent 8 }}
      # SIGTERM starts the server's drain: health NOT_SERVING for drainDelayS, then
      # shutdownGraceS for in-flight calls; the period covers both and the preStop sleep.
      terminationGracePeriodSeconds: {{ include "grasp-server.terminationGracePeriodSeconds" . }}
      containers:
        - name: grasp-server
          image: "{{ .Values.image.repository }}:{{ .Values.image.tag | default .Chart.AppVersion }}"
          imagePullPolicy: {{ .Values.image.pullPolicy }}
          securityContext:
            {{- toYaml .Values.securityContext | nindent 12 }}
          env:
            - name: GRASP_LISTEN
              value: {{ include "grasp-server.listen" (list $s.bindAddress $s.grpcPort) | quote }}
            - name: GRASP_METRICS_LISTEN
              value: {{ include "grasp-server.listen" (list $s.bindAddress $s.adminPort) | quote }}
            - name: GRASP_MAX_MESSAGE_BYTES
              value: {{ $s.maxMessageBytes | int64 | quote }}
            - name: GRASP_MAX_POINTS
              value: {{ $s.maxPoints | int64 | quote }}
            - name: GRASP_MAX_CONCURRENT_PLANS
              value: {{ $s.maxConcurrentPlans | int64 | quote }}
            - name: GRASP_MAX_QUEUED_PLANS
              value: {{ $s.maxQueuedPlans | int64 | quote }}
            - name: GRASP_MAX_INFLIGHT_BYTES
              value: {{ $s.maxInflightBytes | int64 | quote }}
            - name: GRASP_MAX_PLAN_TIME_S
              value: {{ $s.maxPlanTimeS | toString | quote }}
            - name: GRASP_DRAIN_DELAY_S
              value: {{ $s.drainDelayS | toString | quote }}
            - name: GRASP_SHUTDOWN_GRACE_S
              value: {{ $s.shutdownGraceS | toString | quote }}
            - name: GRASP_MODELS_POLL_S
              value: {{ $s.modelsPollS | toString | quote }}
            {{- if .Values.modelsConfigMap }}
            - name: GRASP_MODELS_DIR
              value: {{ include "grasp-server.modelsDir" . | quote }}
            {{- end }}
            - name: GRASP_LOG_FORMAT
              value: {{ $s.logFormat | quote }}
            - name: GRASP_LOG
              value: {{ $s.log | quote }}
            {{- if .Values.grippers }}
            - name: GRASP_GRIPPERS_DIR
              value: {{ include "grasp-server.grippersDir" . | quote }}
            {{- end }}
            {{- if $s.tls.secretName }}
            - name: GRASP_TLS_CERT
              value: {{ printf "%s/tls.crt" (include "grasp-server.tlsDir" .) | quote }}
            - name: GRASP_TLS_KEY
              value: {{ printf "%s/tls.key" (include "grasp-server.tlsDir" .) | quote }}
            {{- if $s.tls.requireClientCert }}
            - name: GRASP_TLS_CLIENT_CA
              value: {{ printf "%s/ca.crt" (include "grasp-server.tlsDir" .) | quote }}
            {{- end }}
            {{- end }}
            {{- with $s.extraEnv }}
            {{- toYaml . | nindent 12 }}
            {{- end }}
          ports:
            - name: grpc
              containerPort: {{ $s.grpcPort }}
              protocol: TCP
            - name: admin
              containerPort: {{ $s.adminPort }}
              protocol: TCP
          {{- if .Values.probes.readiness.enabled }}
          readinessProbe:
            {{- if $s.tls.secretName }}
            # The kubelet's gRPC probe speaks plaintext only; /ready turns 503 on drain too.
            httpGet:
              path: /ready
              port: admin
            {{- else }}
            grpc:
              port: {{ $s.grpcPort }}
              service: grasp.v1.GraspPlanner
            {{- end }}
            periodSeconds: {{ .Values.probes.readiness.periodSeconds }}
            timeoutSeconds: {{ .Values.probes.readiness.timeoutSeconds }}
            failureThreshold: {{ .Values.probes.readiness.failureThreshold }}
          {{- end }}
          {{- if .Values.probes.liveness.enabled }}
          livenessProbe:
            httpGet:
              path: /live
              port: admin
            periodSeconds: {{ .Values.probes.liveness.periodSeconds }}
            timeoutSeconds: {{ .Values.probes.liveness.timeoutSeconds }}
            failureThreshold: {{ .Values.probes.liveness.failureThreshold }}
          {{- end }}
          {{- if gt (.Values.preStopSleepSeconds | int) 0 }}
          lifecycle:
            preStop:
              sleep:
                seconds: {{ .Values.preStopSleepSeconds | int }}
          {{- end }}
          resources:
            {{- toYaml .Values.resources | nindent 12 }}
          {{- if or .Values.grippers $s.tls.secretName .Values.modelsConfigMap }}
          volumeMounts:
            {{- if .Values.grippers }}
            - name: grippers
              mountPath: {{ include "grasp-server.grippersDir" . }}
              readOnly: true
            {{- end }}
            {{- if .Values.modelsConfigMap }}
            - name: models
              mountPath: {{ include "grasp-server.modelsDir" . }}
              readOnly: true
            {{- end }}
            {{- if $s.tls.secretName }}
            - name: tls
              mountPath: {{ include "grasp-server.tlsDir" . }}
              readOnly: true
            {{- end }}
          {{- end }}
      {{- if or .Values.grippers $s.tls.secretName .Values.modelsConfigMap }}
      volumes:
        {{- if .Values.grippers }}
        - name: grippers
          configMap:
            name: {{ include "grasp-server.fullname" . }}-grippers
        {{- end }}
        {{- if .Values.modelsConfigMap }}
        - name: models
          configMap:
            name: {{ .Values.modelsConfigMap }}
        {{- end }}
        {{- if $s.tls.secretName }}
        - name: tls
          secret:
            secretName: {{ $s.tls.secretName }}
        {{- end }}
      {{- end }}
      {{- if or .Values.spreadAcrossNodes .Values.topologySpreadConstraints }}
      topologySpreadConstraints:
        {{- if .Values.spreadAcrossNodes }}
        - maxSkew: 1
          topologyKey: kubernetes.io/hostname
          whenUnsatisfiable: ScheduleAnyway
          labelSelector:
            matchLabels:
              {{- include "grasp-server.selectorLabels" . | nindent 14 }}
        {{- end }}
        {{- with .Values.topologySpreadConstraints }}
        {{- toYaml . | nindent 8 }}
        {{- end }}
      {{- end }}
      {{- with .Values.nodeSelector }}
      nodeSelector:
        {{- toYaml . | nindent 8 }}
      {{- end }}
      {{- with .Values.affinity }}
      affinity:
        {{- toYaml . | nindent 8 }}
      {{- end }}
      {{- with .Values.tolerations }}
      tolerations:
        {{- toYaml . | nindent 8 }}
      {{- end }}
