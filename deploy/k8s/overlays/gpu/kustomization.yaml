# The model servers on NVIDIA GPUs, one each, as docker-compose.gpu.yml does: the GPU
# image (docker/Dockerfile.gpu, compose's reflectvlm:gpu), `nvidia.com/gpu: 1`, and
# REFLECTVLM_VLM_DEVICE=cuda, REFLECTVLM_VLM_DTYPE=float16, REFLECTVLM_DYN_DEVICE=cuda.
# The rest (sim workers, orchestrator, DAgger workers, Redis) stays on the CPU image.
# The cluster needs GPU nodes with NVIDIA's device plugin (or GPU operator).
#
#   kubectl kustomize deploy/k8s/overlays/gpu        # render
#   kubectl apply -k deploy/k8s/overlays/gpu         # apply
#
# No `images:` here: it would retag the GPU image too. Old-kustomize fields only, as in
# overlays/cpu.
bases:
  - ../../base
patchesStrategicMerge:
  - model-servers.yaml
configMapGenerator:
  - name: reflectvlm-vlm
    behavior: merge
    literals:
      - REFLECTVLM_VLM_DEVICE=cuda
      - REFLECTVLM_VLM_DTYPE=float16  # a 7B LLaVA-1.5 in about 14 GB of GPU memory
  - name: reflectvlm-dynamics
    behavior: merge
    literals:
      - REFLECTVLM_DYN_DEVICE=cuda
