{{- if .Values.podDisruptionBudget.enabled }}
{{- $p := .Values.podDisruptionBudget }}
{{- if eq (kindIs "invalid" $p.minAvailable) (kindIs "invalid" $p.maxUnavailable) }}
{{- fail "podDisruptionBudget needs exactly one of minAvailable and maxUnavailable" }}
{{- end }}
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: {{ include "grasp-server.fullname" . }}
  labels:
    {{- include "grasp-server.labels" . | nindent 4 }}
spec:
  {{- if not (kindIs "invalid" $p.minAvailable) }}
  minAvailable: {{ $p.minAvailable }}
  {{- else }}
  maxUnavailable: {{ $p.maxUnavailable }}
  {{- end }}
  selector:
    matchLabels:
      {{- include "grasp-server.selectorLabels" . | nindent 6 }}
{{- end }}
