# DAgger workers (`reflectvlm worker`): pull rollout jobs from the one Redis, step on the
# sim workers, write samples under /app/runs (shared with the orchestrator: a
# ReadWriteMany volume). compose: the dagger_worker service. No port, so no Service;
# scale with `kubectl scale deployment/dagger-worker --replicas=8`.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: dagger-worker
  labels: {app.kubernetes.io/name: dagger-worker, app.kubernetes.io/part-of: reflectvlm}
spec:
  replicas: 1  # compose's default REFLECTVLM_DEPLOY_WORKER_REPLICAS
  selector:
    matchLabels: {app.kubernetes.io/name: dagger-worker, app.kubernetes.io/part-of: reflectvlm}
  template:
    metadata:
      labels: {app.kubernetes.io/name: dagger-worker, app.kubernetes.io/part-of: reflectvlm}
    spec:
      enableServiceLinks: false
      shareProcessNamespace: true
      securityContext: {runAsNonRoot: true, runAsUser: 1000, runAsGroup: 1000, fsGroup: 1000}
      terminationGracePeriodSeconds: 30
      containers:
        - name: dagger-worker
          image: reflectvlm:cpu
          args: ["reflectvlm", "worker"]
          env:
            - {name: REFLECTVLM_WORKER_REDIS_URL, value: "redis://redis:6379/0"}
            - {name: REFLECTVLM_WORKER_SIM_URLS, value: "http://sim-worker:8001"}
            - name: REFLECTVLM_WORKER_SERVICE_AUTH_TOKEN
              valueFrom: {secretKeyRef: {name: reflectvlm-auth, key: token}}
          envFrom:
            - configMapRef: {name: reflectvlm-common}
            - configMapRef: {name: reflectvlm-worker}
          # no HTTP probes: a worker serves nothing; it reconnects to Redis by itself
          # (REFLECTVLM_WORKER_RECONNECT_MAX_S) and a dead one is restarted
          resources:
            requests: {cpu: 500m, memory: 1Gi}  # the learner runs in process (one torch thread)
            limits: {memory: 4Gi}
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
