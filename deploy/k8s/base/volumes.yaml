# The files the services share (compose's bind mounts): checkpoints from outside the image
# at /checkpoints (read-only; compose: ./models), evaluations, DAgger runs and their
# checkpoints at /app/runs (compose: ./runs), collected data sets at /app/data (./data).
# Pods on several nodes share them, hence ReadWriteMany: it needs a storage class that
# offers it (NFS, CephFS, EFS, Filestore, Azure Files, ...). On a one-node cluster
# ReadWriteOnce works too (docs/deployment.md, "Kubernetes").
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: reflectvlm-checkpoints
  labels: {app.kubernetes.io/part-of: reflectvlm}
spec:
  accessModes: [ReadWriteMany]  # filled once by hand (a 7B LLaVA-1.5 is about 14 GB in float16)
  resources:
    requests: {storage: 50Gi}
---
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: reflectvlm-runs
  labels: {app.kubernetes.io/part-of: reflectvlm}
spec:
  accessModes: [ReadWriteMany]
  resources:
    requests: {storage: 50Gi}
---
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: reflectvlm-data
  labels: {app.kubernetes.io/part-of: reflectvlm}
spec:
  accessModes: [ReadWriteMany]
  resources:
    requests: {storage: 20Gi}
