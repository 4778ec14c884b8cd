# The VLM server (DESIGN.md 3.2). compose: the vlm_server service. Its CPU or GPU
# resources (and the GPU image) come from the overlays (overlays/cpu, overlays/gpu).
apiVersion: apps/v1
kind: Deployment
metadata:
  name: vlm-server
  labels: {app.kubernetes.io/name: vlm-server, app.kubernetes.io/part-of: reflectvlm}
spec:
  replicas: 1
  selector:
    matchLabels: {app.kubernetes.io/name: vlm-server, app.kubernetes.io/part-of: reflectvlm}
  template:
    metadata:
      labels: {app.kubernetes.io/name: vlm-server, app.kubernetes.io/part-of: reflectvlm}
    spec:
      enableServiceLinks: false
      shareProcessNamespace: true
      securityContext: {runAsNonRoot: true, runAsUser: 1000, runAsGroup: 1000, fsGroup: 1000}
      containers:
        - name: vlm-server
          image: reflectvlm:cpu
          args: ["reflectvlm", "serve", "vlm-server"]
          ports:
            - {name: http, containerPort: 8002}
          env:
            - {name: REFLECTVLM_VLM_HOST, value: "0.0.0.0"}
            - {name: REFLECTVLM_VLM_PORT, value: "8002"}
            - name: REFLECTVLM_VLM_AUTH_TOKEN  # also guards POST /admin/reload
              valueFrom: {secretKeyRef: {name: reflectvlm-auth, key: token}}
          envFrom:
            - configMapRef: {name: reflectvlm-common}
            - configMapRef: {name: reflectvlm-vlm}
          # /healthz answers while the checkpoint loads; /readyz is 503 until it is loaded
          # and warmed up, so a slow load holds readiness back, not liveness
          startupProbe:
            httpGet: {path: /healthz, port: http}
            periodSeconds: 5
            failureThreshold: 24
          livenessProbe:
            httpGet: {path: /healthz, port: http}
            periodSeconds: 10
            timeoutSeconds: 5
            failureThreshold: 3
          readinessProbe:
            httpGet: {path: /readyz, port: http}
            periodSeconds: 5
            timeoutSeconds: 5
            failureThreshold: 3
          volumeMounts:
            - {name: checkpoints, mountPath: /checkpoints, readOnly: true}
            - {name: runs, mountPath: /app/runs}  # DAgger's iter_k/checkpoint, for /admin/reload
      volumes:
        - name: checkpoints
          persistentVolumeClaim: {claimName: reflectvlm-checkpoints, readOnly: true}
        - name: runs
          persistentVolumeClaim: {claimName: reflectvlm-runs}
---
apiVersion: v1
kind: Service
metadata:
  name: vlm-server  # http://vlm-server:8002 (REFLECTVLM_ORCH_VLM_URL)
  labels: {app.kubernetes.io/name: vlm-server, app.kubernetes.io/part-of: reflectvlm}
spec:
  selector: {app.kubernetes.io/name: vlm-server, app.kubernetes.io/part-of: reflectvlm}
  ports:
    - {name: http, port: 8002, targetPort: http}
