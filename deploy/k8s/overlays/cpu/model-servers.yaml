# The model servers on CPUs (REFLECTVLM_*_DEVICE=cpu, the ConfigMaps' default). Sized
# for the shipped default checkpoints; a real 7B LLaVA-1.5 in float32 needs about 28 GB
# (REFLECTVLM_VLM_DTYPE=bfloat16 halves that): raise the VLM server's memory with it.
# No CPU limits: REFLECTVLM_*_TORCH_THREADS bound the threads, a limit would throttle.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: vlm-server
spec:
  template:
    spec:
      containers:
        - name: vlm-server
          resources:
            requests: {cpu: "2", memory: 2Gi}  # REFLECTVLM_VLM_TORCH_THREADS=2
            limits: {memory: 8Gi}
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: dynamics-server
spec:
  template:
    spec:
      containers:
        - name: dynamics-server
          resources:
            requests: {cpu: "2", memory: 2Gi}  # REFLECTVLM_DYN_TORCH_THREADS=2
            limits: {memory: 8Gi}
