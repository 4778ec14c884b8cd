# Redis: the DAgger job queue and the episode records, with its append-only file on a
# PersistentVolumeClaim. compose: the redis service and its redis-data volume. One
# replica (the one broker); Recreate, so the old pod lets go of the volume first.
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: redis-data
  labels: {app.kubernetes.io/name: redis, app.kubernetes.io/part-of: reflectvlm}
spec:
  accessModes: [ReadWriteOnce]
  resources:
    requests: {storage: 5Gi}
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: redis
  labels: {app.kubernetes.io/name: redis, app.kubernetes.io/part-of: reflectvlm}
spec:
  replicas: 1
  strategy: {type: Recreate}
  selector:
    matchLabels: {app.kubernetes.io/name: redis, app.kubernetes.io/part-of: reflectvlm}
  template:
    metadata:
      labels: {app.kubernetes.io/name: redis, app.kubernetes.io/part-of: reflectvlm}
    spec:
      enableServiceLinks: false
      containers:
        - name: redis
          image: redis:7-alpine
          args: ["redis-server", "--port", "6379", "--appendonly", "yes", "--save", ""]
          ports:
            - {name: redis, containerPort: 6379}
          readinessProbe:
            exec: {command: ["redis-cli", "-p", "6379", "ping"]}
            periodSeconds: 5
            timeoutSeconds: 3
            failureThreshold: 10
          livenessProbe:
            exec: {command: ["redis-cli", "-p", "6379", "ping"]}
            initialDelaySeconds: 10
            periodSeconds: 10
            timeoutSeconds: 3
            failureThreshold: 6
          resources:
            requests: {cpu: 100m, memory: 256Mi}
            limits: {memory: 2Gi}
          volumeMounts:
            - {name: data, mountPath: /data}
      volumes:
        - name: data
          persistentVolumeClaim: {claimName: redis-data}
---
apiVersion: v1
kind: Service
metadata:
  name: redis  # redis://redis:6379/0 (REFLECTVLM_ORCH_REDIS_URL, REFLECTVLM_WORKER_REDIS_URL)
  labels: {app.kubernetes.io/name: redis, app.kubernetes.io/part-of: reflectvlm}
spec:
  selector: {app.kubernetes.io/name: redis, app.kubernetes.io/part-of: reflectvlm}
  ports:
    - {name: redis, port: 6379, targetPort: redis}
