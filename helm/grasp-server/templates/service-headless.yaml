{{- if .Values.service.headless }}
# One DNS A/AAAA record per ready pod, for clients that balance calls themselves (kube-proxy
# balances connections, and a gRPC client keeps one HTTP/2 connection).
apiVersion: v1
kind: Service
metadata:
  name: {{ include "grasp-server.headlessName" . }}
  labels:
    {{- include "grasp-server.labels" . | nindent 4 }}
    grasp-server/service: headless
spec:
  clusterIP: None
  selector:
    {{- include "grasp-server.selectorLabels" . | nindent 4 }}
  ports:
    - name: grpc
      port: {{ .Values.server.grpcPort }}
      targetPort: grpc
      protocol: TCP
      appProtocol: kubernetes.io/h2c
{{- end }}
