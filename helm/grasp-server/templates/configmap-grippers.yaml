{{- if .Values.grippers }}
apiVersion: v1
kind: ConfigMap
metadata:
  name: {{ include "grasp-server.fullname" . }}-grippers
  labels:
    {{- include "grasp-server.labels" . | nindent 4 }}
data:
  {{- range $name, $toml := .Values.grippers }}
  {{ printf "%s.toml" $name }}: |
    {{- $toml | trim | nindent 4 }}
  {{- end }}
{{- end }}
