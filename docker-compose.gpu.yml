# GPU override for the model servers: the CUDA image (docker/Dockerfile.gpu) and one
# NVIDIA GPU reserved for each (needs the NVIDIA container toolkit on the host).
#
#   docker compose -f docker-compose.yml -f docker-compose.gpu.yml up --build
#
# The dynamics server runs on the GPU with REFLECTVLM_DYN_DEVICE=cuda (the default
# here). The VLM server gets the GPU and the CUDA build of torch, but its code has no
# device setting yet: services/vlm_server/model.py loads the model on the CPU.

x-gpu: &gpu
  build:
    context: .
    dockerfile: docker/Dockerfile.gpu
  image: ${REFLECTVLM_DEPLOY_GPU_IMAGE:-reflectvlm:gpu}
  deploy:
    resources:
      reservations:
        devices:
          - driver: nvidia
            count: 1  # or all; not interpolated: docker-compose v1 takes only an integer or "all" here
            capabilities: [gpu]

services:
  vlm_server:
    <<: *gpu

  dynamics_server:
    <<: *gpu
    environment:
      REFLECTVLM_DYN_DEVICE: ${REFLECTVLM_DYN_DEVICE:-cuda}
