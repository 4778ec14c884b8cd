# The dynamics server (DESIGN.md 3.3). compose: the dynamics_server service. Its CPU or GPU
# resources (and the GPU image) come from the overlays (overlays/cpu, overlays/gpu).
apiVersion: apps/v1
kind: Deployment
metadata:
  name: dynamics-server
  labels: {app.kubernetes.io/name: dynamics-server, app.kubernetes.io/part-of: reflectvlm}
spec:
  replicas: 1
  selector:
    matchLabels: {app.kubernetes.io/name: dynamics-server, app.kubernetes.io/part-of: reflectvlm}
  template:
    metadata:
      labels: {app.kubernetes.io/name: dynamics-server, app.kubernetes.io/part-of: reflectvlm}
    spec:
      enableServiceLinks: false
      shareProcessNamespace: true
      securityContext: {runAsNonRoot: true, runAsUser: 1000, runAsGroup: 1000, fsGroup: 1000}
      containers:
        - name: dynamics-server
          image: reflectvlm:cpu
          args: ["reflectvlm", "serve", "dynamics-server"]
          ports:
            - {name: http, containerPort: 8003}
          env:
            - {name: REFLECTVLM_DYN_HOST, value: "0.0.0.0"}
            - {name: REFLECTVLM_DYN_PORT, value: "8003"}
            - name: REFLECTVLM_DYN_AUTH_TOKEN  # also guards POST /admin/reload
              valueFrom: {secretKeyRef: {name: reflectvlm-auth, key: token}}
          envFrom:
            - configMapRef: {name: reflectvlm-common}
            - configMapRef: {name: reflectvlm-dynamics}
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
  name: dynamics-server  # http://dynamics-server:8003 (REFLECTVLM_ORCH_DYNAMICS_URL)
  labels: {app.kubernetes.io/name: dynamics-server, app.kubernetes.io/part-of: reflectvlm}
spec:
  selector: {app.kubernetes.io/name: dynamics-server, app.kubernetes.io/part-of: reflectvlm}
  ports:
    - {name: http, port: 8003, targetPort: http}
