# The sim workers (DESIGN.md 3.1): stateless, so any replica serves any step and a plain
# Service in front of them is the load balancer; a HorizontalPodAutoscaler sizes them by
# CPU. compose: the sim_worker service (`deploy.replicas` there, the autoscaler here).
apiVersion: apps/v1
kind: Deployment
metadata:
  name: sim-worker
  labels: {app.kubernetes.io/name: sim-worker, app.kubernetes.io/part-of: reflectvlm}
spec:
  # no `replicas`: the HorizontalPodAutoscaler below owns it (2 to 16), and `kubectl apply`
  # does not reset what it chose
  selector:
    matchLabels: {app.kubernetes.io/name: sim-worker, app.kubernetes.io/part-of: reflectvlm}
  template:
    metadata:
      labels: {app.kubernetes.io/name: sim-worker, app.kubernetes.io/part-of: reflectvlm}
    spec:
      enableServiceLinks: false  # no injected *_PORT=tcp://... variables beside the settings
      shareProcessNamespace: true  # the pause process reaps children, as compose's `init: true`
      securityContext: {runAsNonRoot: true, runAsUser: 1000, runAsGroup: 1000, fsGroup: 1000}
      containers:
        - name: sim-worker
          image: reflectvlm:cpu
          # `args`, not `command`: the image's entrypoint (docker/entrypoint.sh) still runs
          args: ["reflectvlm", "serve", "sim-worker"]
          ports:
            - {name: http, containerPort: 8001}
          env:
            - {name: REFLECTVLM_SIM_HOST, value: "0.0.0.0"}
            - {name: REFLECTVLM_SIM_PORT, value: "8001"}
            - name: REFLECTVLM_SIM_AUTH_TOKEN
              valueFrom: {secretKeyRef: {name: reflectvlm-auth, key: token}}
            - name: REFLECTVLM_SIM_STATE_KEY  # one key for every replica (empty: states unsigned)
              valueFrom: {secretKeyRef: {name: reflectvlm-auth, key: state-key}}
          envFrom:
            - configMapRef: {name: reflectvlm-common}
            - configMapRef: {name: reflectvlm-sim}
          startupProbe:  # up to 60 s to start (compose: start_period 60s)
            httpGet: {path: /healthz, port: http}
            periodSeconds: 5
            failureThreshold: 12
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
          resources:
            requests: {cpu: "1", memory: 1Gi}  # the autoscaler's utilisation is of this request
            limits: {cpu: "2", memory: 2Gi}
---
apiVersion: v1
kind: Service
metadata:
  name: sim-worker  # http://sim-worker:8001 (REFLECTVLM_ORCH_SIM_URLS, REFLECTVLM_WORKER_SIM_URLS)
  labels: {app.kubernetes.io/name: sim-worker, app.kubernetes.io/part-of: reflectvlm}
spec:
  selector: {app.kubernetes.io/name: sim-worker, app.kubernetes.io/part-of: reflectvlm}
  ports:
    - {name: http, port: 8001, targetPort: http}
---
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: sim-worker
  labels: {app.kubernetes.io/name: sim-worker, app.kubernetes.io/part-of: reflectvlm}
spec:
  scaleTargetRef: {apiVersion: apps/v1, kind: Deployment, name: sim-worker}
  minReplicas: 2  # compose's default REFLECTVLM_DEPLOY_SIM_REPLICAS
  maxReplicas: 16
  metrics:
    - type: Resource
      resource:
        name: cpu
        target: {type: Utilization, averageUtilization: 70}
