{{- if .Values.dashboard.enabled }}
apiVersion: v1
kind: ConfigMap
metadata:
  name: {{ include "grasp-server.fullname" . }}-dashboard
  labels:
    {{- include "grasp-server.labels" . | nindent 4 }}
    {{- with .Values.dashboard.labels }}
    {{- toYaml . | nindent 4 }}
    {{- end }}
  {{- with .Values.dashboard.annotations }}
  annotations:
    {{- toYaml . | nindent 4 }}
  {{- end }}
data:
  grasp-server.json: |-
    {{- .Files.Get "dashboards/grasp-server.json" | nindent 4 }}
{{- end }}
