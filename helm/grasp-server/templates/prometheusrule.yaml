{{- if .Values.metrics.prometheusRule.enabled }}
{{- $r := .Values.metrics.prometheusRule }}
{{- /* The ServiceMonitor's job label is the ClusterIP Service's name. */}}
{{- $sel := printf "job=%q,namespace=%q" (include "grasp-server.fullname" .) .Release.Namespace }}
{{- $planner := printf "%s,grpc_service=\"grasp.v1.GraspPlanner\"" $sel }}
{{- $plans := printf "%s,grpc_method=~\"PlanGrasps|StreamGrasps\"" $planner }}
apiVersion: monitoring.coreos.com/v1
kind: PrometheusRule
metadata:
  name: {{ include "grasp-server.fullname" . }}
  labels:
    {{- include "grasp-server.labels" . | nindent 4 }}
    {{- with $r.labels }}
    {{- toYaml . | nindent 4 }}
    {{- end }}
spec:
  groups:
    - name: grasp-server
      rules:
        - alert: GraspServerShedding
          expr: |-
            sum by (namespace, job) (rate(grasp_plans_shed_total{ {{- $sel }},reason="overloaded"}[5m]))
              /
            sum by (namespace, job) (rate(grpc_server_handled_total{ {{- $plans }}}[5m]))
              > {{ $r.shedRatio.threshold }}
          for: {{ $r.shedRatio.for }}
          labels:
            severity: {{ $r.shedRatio.severity }}
            {{- with $r.alertLabels }}
            {{- toYaml . | nindent 12 }}
            {{- end }}
          annotations:
            summary: grasp-server is shedding plans for lack of capacity
            description: >-
              {{`{{ $value | humanizePercentage }}`}} of plan calls to {{`{{ $labels.namespace }}/{{ $labels.job }}`}}
              were refused with RESOURCE_EXHAUSTED over 5 minutes: every plan slot and queue place
              was taken. Add replicas (or raise autoscaling.maxReplicas) or CPU per replica.
        - alert: GraspServerPlanLatencyHigh
          expr: |-
            histogram_quantile(0.99,
              sum by (namespace, job, le) (rate(grpc_server_handling_seconds_bucket{ {{- $plans }}}[5m])))
              > {{ $r.planLatencyP99.thresholdSeconds }}
          for: {{ $r.planLatencyP99.for }}
          labels:
            severity: {{ $r.planLatencyP99.severity }}
            {{- with $r.alertLabels }}
            {{- toYaml . | nindent 12 }}
            {{- end }}
          annotations:
            summary: grasp-server p99 plan latency is high
            description: >-
              The p99 latency of PlanGrasps/StreamGrasps at {{`{{ $labels.namespace }}/{{ $labels.job }}`}}
              is {{`{{ $value | humanizeDuration }}`}} (threshold {{ $r.planLatencyP99.thresholdSeconds }} s):
              plans queue for slots, clouds are large, or the pods are CPU-throttled.
        - alert: GraspServerErrorRatio
          expr: |-
            sum by (namespace, job) (rate(grpc_server_handled_total{ {{- $planner }},grpc_code=~{{ $r.errorRatio.codes | quote }}}[5m]))
              /
            sum by (namespace, job) (rate(grpc_server_handled_total{ {{- $planner }}}[5m]))
              > {{ $r.errorRatio.threshold }}
          for: {{ $r.errorRatio.for }}
          labels:
            severity: {{ $r.errorRatio.severity }}
            {{- with $r.alertLabels }}
            {{- toYaml . | nindent 12 }}
            {{- end }}
          annotations:
            summary: grasp-server calls are failing
            description: >-
              {{`{{ $value | humanizePercentage }}`}} of grasp.v1.GraspPlanner calls to
              {{`{{ $labels.namespace }}/{{ $labels.job }}`}} ended in {{ $r.errorRatio.codes }} over
              5 minutes. The server's logs (GRASP_LOG) name the cause.
{{- end }}
