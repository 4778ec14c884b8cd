# GPU override for the model servers: the CUDA image (docker/Dockerfile.gpu) and one
# NVIDIA GPU reserved for each (needs the NVIDIA container toolkit on the host).
#
#   docker compose -f docker-compose.yml -f docker-compose.gpu.yml up --build
#
# Both model servers run on their GPU: REFLECTVLM_VLM_DEVICE=cuda with
# REFLECTVLM_VLM_DTYPE=float16 (a real LLaVA-1.5-7B needs about 14 GB so) and
# REFLECTVLM_DYN_DEVICE=cuda are the defaults here.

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
    environment:
      REFLECTVLM_VLM_DEVICE: ${REFLECTVLM_VLM_DEVICE:-cuda}
      REFLECTVLM_VLM_DTYPE: ${REFLECTVLM_VLM_DTYPE:-float16}

  dynamics_server:
    <<: *gpu
    environment:
      REFLECTVLM_DYN_DEVICE: ${REFLECTVLM_DYN_DEVICE:-cuda}
