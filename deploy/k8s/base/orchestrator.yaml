# The orchestrator API (DESIGN.md 3.4): stateless in process, episode records in Redis.
# compose: the orchestrator service. Reach it from outside the cluster with
# `kubectl port-forward svc/orchestrator 8000:8000` or an Ingress of your own.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: orchestrator
  labels: {app.kubernetes.io/name: orchestrator, app.kubernetes.io/part-of: reflectvlm}
spec:
  replicas: 1
  selector:
    matchLabels: {app.kubernetes.io/name: orchestrator, app.kubernetes.io/part-of: reflectvlm}
  template:
    metadata:
      labels: {app.kubernetes.io/name: orchestrator, app.kubernetes.io/part-of: reflectvlm}
    spec:
      enableServiceLinks: false
      shareProcessNamespace: true  # it starts `reflectvlm dagger` children (POST /v1/dagger/runs)
      securityContext: {runAsNonRoot: true, runAsUser: 1000, runAsGroup: 1000, fsGroup: 1000}
      terminationGracePeriodSeconds: 30  # running episodes are recorded failed, not dropped
      containers:
        - name: orchestrator
          image: reflectvlm:cpu
          args: ["reflectvlm", "serve", "orchestrator"]
          ports:
            - {name: http, containerPort: 8000}
          # Kubernetes starts nothing in order (compose's depends_on): /readyz is 503
          # until Redis answers, and calls to the services are retried with backoff
          env:
            - {name: REFLECTVLM_ORCH_HOST, value: "0.0.0.0"}
            - {name: REFLECTVLM_ORCH_PORT, value: "8000"}
            - {name: REFLECTVLM_ORCH_REDIS_URL, value: "redis://redis:6379/0"}
            - {name: REFLECTVLM_ORCH_SIM_URLS, value: "http://sim-worker:8001"}
            - {name: REFLECTVLM_ORCH_VLM_URL, value: "http://vlm-server:8002"}
            - {name: REFLECTVLM_ORCH_DYNAMICS_URL, value: "http://dynamics-server:8003"}
            # the DAgger queue, the same as the workers' (POST /v1/dagger/runs enqueues)
            - {name: REFLECTVLM_WORKER_REDIS_URL, value: "redis://redis:6379/0"}
            - {name: REFLECTVLM_WORKER_SIM_URLS, value: "http://sim-worker:8001"}
            - name: REFLECTVLM_ORCH_AUTH_TOKEN  # what API clients send
              valueFrom: {secretKeyRef: {name: reflectvlm-auth, key: api-token}}
            - name: REFLECTVLM_ORCH_SERVICE_AUTH_TOKEN  # what it sends to the services
              valueFrom: {secretKeyRef: {name: reflectvlm-auth, key: token}}
            - name: REFLECTVLM_WORKER_SERVICE_AUTH_TOKEN
              valueFrom: {secretKeyRef: {name: reflectvlm-auth, key: token}}
            - name: REFLECTVLM_ZERO_SHOT_API_KEY  # zero-shot calls the vlm-server by default
              valueFrom: {secretKeyRef: {name: reflectvlm-auth, key: token}}
          envFrom:
            - configMapRef: {name: reflectvlm-common}
            - configMapRef: {name: reflectvlm-worker}
            - configMapRef: {name: reflectvlm-orchestrator}
          startupProbe:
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
            requests: {cpu: 500m, memory: 1Gi}
            limits: {memory: 4Gi}  # a `reflectvlm dagger` run trains in this container
          volumeMounts:
            - {name: checkpoints, mountPath: /checkpoints, readOnly: true}
            - {name: runs, mountPath: /app/runs}
            - {name: data, mountPath: /app/data}
      volumes:
        - name: checkpoints
          persistentVolumeClaim: {claimName: reflectvlm-checkpoints, readOnly: true}
        - name: runs
          persistentVolumeClaim: {claimName: reflectvlm-runs}
        - name: data
          persistentVolumeClaim: {claimName: reflectvlm-data}
---
apiVersion: v1
kind: Service
metadata:
  name: orchestrator
  labels: {app.kubernetes.io/name: orchestrator, app.kubernetes.io/part-of: reflectvlm}
spec:
  selector: {app.kubernetes.io/name: orchestrator, app.kubernetes.io/part-of: reflectvlm}
  ports:
    - {name: http, port: 8000, targetPort: http}
