# One NVIDIA GPU for each model server (extended resources: request = limit), the GPU
# image, a toleration for the usual taint of GPU node pools, and a rollout that frees
# the GPU before the new pod needs it (no surge: on a cluster with exactly one GPU a
# server, a surge pod would wait forever).
apiVersion: apps/v1
kind: Deployment
metadata:
  name: vlm-server
spec:
  strategy:
    type: RollingUpdate
    rollingUpdate: {maxSurge: 0, maxUnavailable: 1}
  template:
    spec:
      tolerations:
        - {key: nvidia.com/gpu, operator: Exists, effect: NoSchedule}
      containers:
        - name: vlm-server
          image: reflectvlm:gpu
          resources:
            requests: {cpu: "1", memory: 4Gi, nvidia.com/gpu: 1}
            limits: {memory: 24Gi, nvidia.com/gpu: 1}  # a 7B checkpoint passes through host memory
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: dynamics-server
spec:
  strategy:
    type: RollingUpdate
    rollingUpdate: {maxSurge: 0, maxUnavailable: 1}
  template:
    spec:
      tolerations:
        - {key: nvidia.com/gpu, operator: Exists, effect: NoSchedule}
      containers:
        - name: dynamics-server
          image: reflectvlm:gpu
          resources:
            requests: {cpu: "1", memory: 2Gi, nvidia.com/gpu: 1}
            limits: {memory: 12Gi, nvidia.com/gpu: 1}
