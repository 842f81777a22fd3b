{{/* Chart name, truncated to the 63 characters a DNS label allows. */}}
{{- define "grasp-server.name" -}}
{{- default .Chart.Name .Values.nameOverride | trunc 63 | trimSuffix "-" }}
{{- end }}

{{/* Full name: the release name, with the chart name unless the release already holds it. */}}
{{- define "grasp-server.fullname" -}}
{{- if .Values.fullnameOverride }}
{{- .Values.fullnameOverride | trunc 63 | trimSuffix "-" }}
{{- else }}
{{- $name := default .Chart.Name .Values.nameOverride }}
{{- if contains $name .Release.Name }}
{{- .Release.Name | trunc 63 | trimSuffix "-" }}
{{- else }}
{{- printf "%s-%s" .Release.Name $name | trunc 63 | trimSuffix "-" }}
{{- end }}
{{- end }}
{{- end }}

{{/* The headless Service's name (`-headless` fits: the full name is cut to 54). */}}
{{- define "grasp-server.headlessName" -}}
{{- printf "%s-headless" (include "grasp-server.fullname" . | trunc 54 | trimSuffix "-") }}
{{- end }}

{{- define "grasp-server.chart" -}}
{{- printf "%s-%s" .Chart.Name .Chart.Version | replace "+" "_" | trunc 63 | trimSuffix "-" }}
{{- end }}

{{- define "grasp-server.labels" -}}
helm.sh/chart: {{ include "grasp-server.chart" . }}
{{ include "grasp-server.selectorLabels" . }}
app.kubernetes.io/version: {{ .Values.image.tag | default .Chart.AppVersion | quote }}
app.kubernetes.io/managed-by: {{ .Release.Service }}
{{- end }}

{{- define "grasp-server.selectorLabels" -}}
app.kubernetes.io/name: {{ include "grasp-server.name" . }}
app.kubernetes.io/instance: {{ .Release.Name }}
{{- end }}

{{- define "grasp-server.serviceAccountName" -}}
{{- if .Values.serviceAccount.create }}
{{- default (include "grasp-server.fullname" .) .Values.serviceAccount.name }}
{{- else }}
{{- default "default" .Values.serviceAccount.name }}
{{- end }}
{{- end }}

{{/* `host:port` for a listen flag; IPv6 hosts are bracketed. */}}
{{- define "grasp-server.listen" -}}
{{- $host := index . 0 }}
{{- $port := index . 1 | int }}
{{- if contains ":" $host }}
{{- printf "[%s]:%d" $host $port }}
{{- else }}
{{- printf "%s:%d" $host $port }}
{{- end }}
{{- end }}

{{/*
Termination grace period: the preStop sleep, the server's drain delay and its shutdown grace
must all fit, or the kubelet's SIGKILL cuts in-flight plans short.
*/}}
{{- define "grasp-server.terminationGracePeriodSeconds" -}}
{{- $s := .Values.server }}
{{- $needed := addf .Values.preStopSleepSeconds $s.drainDelayS $s.shutdownGraceS }}
{{- $given := .Values.terminationGracePeriodSeconds }}
{{- if kindIs "invalid" $given }}
{{- addf $needed 5 | ceil | int }}
{{- else if le (float64 $given) $needed }}
{{- fail (printf "terminationGracePeriodSeconds (%v) must exceed preStopSleepSeconds + server.drainDelayS + server.shutdownGraceS (%v)" $given $needed) }}
{{- else }}
{{- $given | int }}
{{- end }}
{{- end }}

{{/* Where the gripper ConfigMap is mounted (GRASP_GRIPPERS_DIR). */}}
{{- define "grasp-server.grippersDir" -}}/etc/grasp/grippers{{- end }}

{{/* Where a models ConfigMap is mounted (GRASP_MODELS_DIR; the image's own models live there too). */}}
{{- define "grasp-server.modelsDir" -}}/etc/grasp/models{{- end }}

{{/* Where the TLS Secret is mounted (GRASP_TLS_CERT, GRASP_TLS_KEY, GRASP_TLS_CLIENT_CA). */}}
{{- define "grasp-server.tlsDir" -}}/etc/grasp/tls{{- end }}
