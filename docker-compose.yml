# ReflectVLM services under Docker Compose: the same processes `reflectvlm up` starts
# locally, one container each (DESIGN.md 2, 9).
#
#   docker compose up --build                      # or: docker-compose up --build
#   docker compose up --scale sim_worker=4         # more sim workers (no host ports: any number)
#   docker compose -f docker-compose.yml -f docker-compose.gpu.yml up   # model servers on a GPU
#
# Settings: every REFLECTVLM_<SERVICE>_* setting of services/common/settings.py is passed
# below as `${NAME:-default}`, so the value comes from your shell or a `.env` file beside
# this file, and the default is the code's (tests/deploy/test_compose.py checks both).
# Not taken from the shell, on purpose: each service's HOST (0.0.0.0 inside its
# container, the only place where it is not loopback), its PORT, and the URLs that
# wire the services together (compose service names).
# Compose-only knobs are REFLECTVLM_DEPLOY_* (docs/deployment.md).

x-image: &image
  build:
    context: .
    dockerfile: docker/Dockerfile
  image: ${REFLECTVLM_DEPLOY_IMAGE:-reflectvlm:cpu}
  init: true  # reaps the children the orchestrator starts (`reflectvlm dagger` runs)
  user: ${REFLECTVLM_DEPLOY_USER:-1000:1000}
  restart: unless-stopped

x-common-env: &common-env
  MUJOCO_GL: egl

# The DAgger job queue: read by the workers, and by the orchestrator when
# POST /v1/dagger/runs enqueues (both must name the same Redis and queue).
x-worker-env: &worker-env
  REFLECTVLM_WORKER_REDIS_URL: redis://redis:6379/0
  REFLECTVLM_WORKER_QUEUE: ${REFLECTVLM_WORKER_QUEUE:-reflectvlm-dagger}
  REFLECTVLM_WORKER_REDIS_TIMEOUT_S: ${REFLECTVLM_WORKER_REDIS_TIMEOUT_S:-5.0}
  REFLECTVLM_WORKER_JOB_TIMEOUT_S: ${REFLECTVLM_WORKER_JOB_TIMEOUT_S:-1800}
  REFLECTVLM_WORKER_JOB_RETRIES: ${REFLECTVLM_WORKER_JOB_RETRIES:-3}
  REFLECTVLM_WORKER_RETRY_BACKOFF_S: ${REFLECTVLM_WORKER_RETRY_BACKOFF_S:-5}
  REFLECTVLM_WORKER_RESULT_TTL_S: ${REFLECTVLM_WORKER_RESULT_TTL_S:-604800}
  REFLECTVLM_WORKER_FAILURE_TTL_S: ${REFLECTVLM_WORKER_FAILURE_TTL_S:-2592000}
  REFLECTVLM_WORKER_HEARTBEAT_TTL_S: ${REFLECTVLM_WORKER_HEARTBEAT_TTL_S:-30}
  REFLECTVLM_WORKER_MAINTENANCE_INTERVAL_S: ${REFLECTVLM_WORKER_MAINTENANCE_INTERVAL_S:-5.0}
  REFLECTVLM_WORKER_RECONNECT_MAX_S: ${REFLECTVLM_WORKER_RECONNECT_MAX_S:-30.0}
  REFLECTVLM_WORKER_REDIS_GIVE_UP_S: ${REFLECTVLM_WORKER_REDIS_GIVE_UP_S:-0.0}
  REFLECTVLM_WORKER_WORKER_TTL_S: ${REFLECTVLM_WORKER_WORKER_TTL_S:-60}
  # rollouts step on the sim_worker replicas; the learner is each job's checkpoint in
  # process unless REFLECTVLM_WORKER_VLM_URL names a vlm_server (http://vlm_server:8002)
  REFLECTVLM_WORKER_SIM_URLS: http://sim_worker:8001
  REFLECTVLM_WORKER_VLM_URL: ${REFLECTVLM_WORKER_VLM_URL:-}
  REFLECTVLM_WORKER_SERVICE_TIMEOUT_S: ${REFLECTVLM_WORKER_SERVICE_TIMEOUT_S:-60.0}
  REFLECTVLM_WORKER_SERVICE_RETRIES: ${REFLECTVLM_WORKER_SERVICE_RETRIES:-4}
  # the sim and VLM services' token (set it to the same value as their *_AUTH_TOKEN)
  REFLECTVLM_WORKER_SERVICE_AUTH_TOKEN: ${REFLECTVLM_WORKER_SERVICE_AUTH_TOKEN:-}
  REFLECTVLM_WORKER_TORCH_THREADS: ${REFLECTVLM_WORKER_TORCH_THREADS:-1}
  REFLECTVLM_WORKER_SIM_CACHE_SIZE: ${REFLECTVLM_WORKER_SIM_CACHE_SIZE:-4}
  REFLECTVLM_WORKER_LOG_LEVEL: ${REFLECTVLM_WORKER_LOG_LEVEL:-info}
  REFLECTVLM_WORKER_STEP_DELAY_S: ${REFLECTVLM_WORKER_STEP_DELAY_S:-0.0}

# Checkpoints from outside the image (a LLaVA-1.5 or InstructPix2Pix directory) are
# read from /checkpoints; DAgger iterations write theirs under /app/runs, which the
# VLM server reads when it is told to reload one.
x-checkpoints: &checkpoints ${REFLECTVLM_DEPLOY_CHECKPOINTS:-./models}:/checkpoints:ro
x-runs: &runs ${REFLECTVLM_DEPLOY_RUNS:-./runs}:/app/runs
x-data: &data ${REFLECTVLM_DEPLOY_DATA:-./data}:/app/data

services:
  redis:
    image: ${REFLECTVLM_DEPLOY_REDIS_IMAGE:-redis:7-alpine}
    command: ["redis-server", "--port", "6379", "--appendonly", "yes", "--save", ""]
    volumes:
      - redis-data:/data
    healthcheck:
      test: ["CMD", "redis-cli", "-p", "6379", "ping"]
      interval: 5s
      timeout: 3s
      retries: 10
    restart: unless-stopped

  sim_worker:
    <<: *image
    command: ["reflectvlm", "serve", "sim-worker"]
    environment:
      <<: *common-env
      REFLECTVLM_SIM_HOST: 0.0.0.0
      REFLECTVLM_SIM_PORT: "8001"
      REFLECTVLM_SIM_LOG_LEVEL: ${REFLECTVLM_SIM_LOG_LEVEL:-info}
      REFLECTVLM_SIM_WORKERS: ${REFLECTVLM_SIM_WORKERS:-1}
      REFLECTVLM_SIM_MAX_BODY_BYTES: ${REFLECTVLM_SIM_MAX_BODY_BYTES:-33554432}
      REFLECTVLM_SIM_AUTH_TOKEN: ${REFLECTVLM_SIM_AUTH_TOKEN:-}
      REFLECTVLM_SIM_MODEL_CACHE_SIZE: ${REFLECTVLM_SIM_MODEL_CACHE_SIZE:-16}
      REFLECTVLM_SIM_DEFAULT_IMAGE_SIZE: ${REFLECTVLM_SIM_DEFAULT_IMAGE_SIZE:-224}
      REFLECTVLM_SIM_MAX_IMAGE_SIZE: ${REFLECTVLM_SIM_MAX_IMAGE_SIZE:-1024}
      REFLECTVLM_SIM_STATE_KEY: ${REFLECTVLM_SIM_STATE_KEY:-}
    # no host ports: replicas are reached as http://sim_worker:8001 inside the network
    expose: ["8001"]
    deploy:
      replicas: ${REFLECTVLM_DEPLOY_SIM_REPLICAS:-2}
    healthcheck:
      test: ["CMD", "python", "/app/docker/healthcheck.py", "http://127.0.0.1:8001/readyz"]
      interval: 5s
      timeout: 5s
      retries: 5
      start_period: 60s

  vlm_server:
    <<: *image
    command: ["reflectvlm", "serve", "vlm-server"]
    environment:
      <<: *common-env
      REFLECTVLM_VLM_HOST: 0.0.0.0
      REFLECTVLM_VLM_PORT: "8002"
      REFLECTVLM_VLM_LOG_LEVEL: ${REFLECTVLM_VLM_LOG_LEVEL:-info}
      REFLECTVLM_VLM_WORKERS: ${REFLECTVLM_VLM_WORKERS:-1}
      REFLECTVLM_VLM_MAX_BODY_BYTES: ${REFLECTVLM_VLM_MAX_BODY_BYTES:-33554432}
      REFLECTVLM_VLM_AUTH_TOKEN: ${REFLECTVLM_VLM_AUTH_TOKEN:-}
      # relative: to /app (the shipped default in the image); a real LLaVA-1.5: /checkpoints/<dir>
      REFLECTVLM_VLM_CHECKPOINT: ${REFLECTVLM_VLM_CHECKPOINT:-models/vlm-default}
      REFLECTVLM_VLM_MAX_BATCH_SIZE: ${REFLECTVLM_VLM_MAX_BATCH_SIZE:-16}
      REFLECTVLM_VLM_MAX_WAIT_MS: ${REFLECTVLM_VLM_MAX_WAIT_MS:-0}
      REFLECTVLM_VLM_MAX_QUEUE: ${REFLECTVLM_VLM_MAX_QUEUE:-256}
      REFLECTVLM_VLM_TORCH_THREADS: ${REFLECTVLM_VLM_TORCH_THREADS:-2}
      REFLECTVLM_VLM_IMAGE_MAX_SIDE: ${REFLECTVLM_VLM_IMAGE_MAX_SIDE:-1024}
      REFLECTVLM_VLM_DEVICE: ${REFLECTVLM_VLM_DEVICE:-cpu}
      REFLECTVLM_VLM_DTYPE: ${REFLECTVLM_VLM_DTYPE:-float32}
      REFLECTVLM_VLM_RELOAD_ROOTS: ${REFLECTVLM_VLM_RELOAD_ROOTS:-models,runs}
      REFLECTVLM_VLM_ALLOW_UNAUTHENTICATED_RELOAD: ${REFLECTVLM_VLM_ALLOW_UNAUTHENTICATED_RELOAD:-false}
      REFLECTVLM_VLM_MAX_PROMPT_CHARS: ${REFLECTVLM_VLM_MAX_PROMPT_CHARS:-8192}
    volumes:
      - *checkpoints
      - *runs
    ports:
      - "${REFLECTVLM_DEPLOY_BIND:-127.0.0.1}:${REFLECTVLM_DEPLOY_VLM_PORT:-8002}:8002"
    healthcheck:
      test: ["CMD", "python", "/app/docker/healthcheck.py", "http://127.0.0.1:8002/readyz"]
      interval: 5s
      timeout: 5s
      retries: 5
      start_period: ${REFLECTVLM_DEPLOY_MODEL_START_PERIOD:-300s}

  dynamics_server:
    <<: *image
    command: ["reflectvlm", "serve", "dynamics-server"]
    environment:
      <<: *common-env
      REFLECTVLM_DYN_HOST: 0.0.0.0
      REFLECTVLM_DYN_PORT: "8003"
      REFLECTVLM_DYN_LOG_LEVEL: ${REFLECTVLM_DYN_LOG_LEVEL:-info}
      REFLECTVLM_DYN_WORKERS: ${REFLECTVLM_DYN_WORKERS:-1}
      REFLECTVLM_DYN_MAX_BODY_BYTES: ${REFLECTVLM_DYN_MAX_BODY_BYTES:-33554432}
      REFLECTVLM_DYN_AUTH_TOKEN: ${REFLECTVLM_DYN_AUTH_TOKEN:-}
      # relative: to /app (the shipped default); a real InstructPix2Pix: /checkpoints/<dir>
      REFLECTVLM_DYN_CHECKPOINT: ${REFLECTVLM_DYN_CHECKPOINT:-models/dynamics-default}
      REFLECTVLM_DYN_MAX_BATCH_SIZE: ${REFLECTVLM_DYN_MAX_BATCH_SIZE:-8}
      REFLECTVLM_DYN_MAX_WAIT_MS: ${REFLECTVLM_DYN_MAX_WAIT_MS:-0}
      REFLECTVLM_DYN_MAX_QUEUE: ${REFLECTVLM_DYN_MAX_QUEUE:-64}
      REFLECTVLM_DYN_TORCH_THREADS: ${REFLECTVLM_DYN_TORCH_THREADS:-2}
      REFLECTVLM_DYN_IMAGE_MAX_SIDE: ${REFLECTVLM_DYN_IMAGE_MAX_SIDE:-1024}
      REFLECTVLM_DYN_MAX_ACTIONS: ${REFLECTVLM_DYN_MAX_ACTIONS:-10}
      REFLECTVLM_DYN_MAX_INFERENCE_STEPS: ${REFLECTVLM_DYN_MAX_INFERENCE_STEPS:-100}
      REFLECTVLM_DYN_DEFAULT_INFERENCE_STEPS: ${REFLECTVLM_DYN_DEFAULT_INFERENCE_STEPS:-}
      REFLECTVLM_DYN_DEVICE: ${REFLECTVLM_DYN_DEVICE:-cpu}
      REFLECTVLM_DYN_RELOAD_ROOTS: ${REFLECTVLM_DYN_RELOAD_ROOTS:-models,runs}
      REFLECTVLM_DYN_ALLOW_UNAUTHENTICATED_RELOAD: ${REFLECTVLM_DYN_ALLOW_UNAUTHENTICATED_RELOAD:-false}
    volumes:
      - *checkpoints
      - *runs
    ports:
      - "${REFLECTVLM_DEPLOY_BIND:-127.0.0.1}:${REFLECTVLM_DEPLOY_DYN_PORT:-8003}:8003"
    healthcheck:
      test: ["CMD", "python", "/app/docker/healthcheck.py", "http://127.0.0.1:8003/readyz"]
      interval: 5s
      timeout: 5s
      retries: 5
      start_period: ${REFLECTVLM_DEPLOY_MODEL_START_PERIOD:-300s}

  orchestrator:
    <<: *image
    command: ["reflectvlm", "serve", "orchestrator"]
    environment:
      <<: [*common-env, *worker-env]
      REFLECTVLM_ORCH_HOST: 0.0.0.0
      REFLECTVLM_ORCH_PORT: "8000"
      REFLECTVLM_ORCH_LOG_LEVEL: ${REFLECTVLM_ORCH_LOG_LEVEL:-info}
      REFLECTVLM_ORCH_WORKERS: ${REFLECTVLM_ORCH_WORKERS:-1}
      REFLECTVLM_ORCH_MAX_BODY_BYTES: ${REFLECTVLM_ORCH_MAX_BODY_BYTES:-33554432}
      REFLECTVLM_ORCH_AUTH_TOKEN: ${REFLECTVLM_ORCH_AUTH_TOKEN:-}
      REFLECTVLM_ORCH_REDIS_URL: redis://redis:6379/0
      REFLECTVLM_ORCH_REDIS_PREFIX: ${REFLECTVLM_ORCH_REDIS_PREFIX:-reflectvlm}
      REFLECTVLM_ORCH_REDIS_TIMEOUT_S: ${REFLECTVLM_ORCH_REDIS_TIMEOUT_S:-2.0}
      REFLECTVLM_ORCH_SIM_URLS: http://sim_worker:8001
      REFLECTVLM_ORCH_VLM_URL: http://vlm_server:8002
      REFLECTVLM_ORCH_DYNAMICS_URL: http://dynamics_server:8003
      # empty: REFLECTVLM_ZERO_SHOT_BASE_URL is not passed, so zero-shot goes to <vlm_url>/v1
      REFLECTVLM_ORCH_ZERO_SHOT_URL: ${REFLECTVLM_ORCH_ZERO_SHOT_URL:-}
      REFLECTVLM_ORCH_ZERO_SHOT_MODEL: ${REFLECTVLM_ORCH_ZERO_SHOT_MODEL:-}
      REFLECTVLM_ORCH_SERVICE_TIMEOUT_S: ${REFLECTVLM_ORCH_SERVICE_TIMEOUT_S:-60.0}
      REFLECTVLM_ORCH_SERVICE_RETRIES: ${REFLECTVLM_ORCH_SERVICE_RETRIES:-4}
      REFLECTVLM_ORCH_SERVICE_AUTH_TOKEN: ${REFLECTVLM_ORCH_SERVICE_AUTH_TOKEN:-}
      REFLECTVLM_ORCH_EPISODE_WORKERS: ${REFLECTVLM_ORCH_EPISODE_WORKERS:-2}
      REFLECTVLM_ORCH_MAX_PENDING_EPISODES: ${REFLECTVLM_ORCH_MAX_PENDING_EPISODES:-256}
      REFLECTVLM_ORCH_EVALUATION_WORKERS: ${REFLECTVLM_ORCH_EVALUATION_WORKERS:-1}
      REFLECTVLM_ORCH_MAX_STEPS_LIMIT: ${REFLECTVLM_ORCH_MAX_STEPS_LIMIT:-500}
      REFLECTVLM_ORCH_MAX_EVALUATION_EPISODES: ${REFLECTVLM_ORCH_MAX_EVALUATION_EPISODES:-5000}
      REFLECTVLM_ORCH_RECORD_TTL_S: ${REFLECTVLM_ORCH_RECORD_TTL_S:-604800}
      REFLECTVLM_ORCH_FRAME_TTL_S: ${REFLECTVLM_ORCH_FRAME_TTL_S:-86400}
      REFLECTVLM_ORCH_RUNS_DIR: ${REFLECTVLM_ORCH_RUNS_DIR:-runs/api}
      REFLECTVLM_ORCH_REPLICA_LEASE_S: ${REFLECTVLM_ORCH_REPLICA_LEASE_S:-30.0}
      REFLECTVLM_ORCH_FINAL_WRITE_RETRY_S: ${REFLECTVLM_ORCH_FINAL_WRITE_RETRY_S:-30.0}
      REFLECTVLM_ZERO_SHOT_MODEL: ${REFLECTVLM_ZERO_SHOT_MODEL:-reflectvlm}
      REFLECTVLM_ZERO_SHOT_API_KEY: ${REFLECTVLM_ZERO_SHOT_API_KEY:-}
      REFLECTVLM_ZERO_SHOT_TIMEOUT_S: ${REFLECTVLM_ZERO_SHOT_TIMEOUT_S:-120.0}
      REFLECTVLM_ZERO_SHOT_IMAGE_SIDE: ${REFLECTVLM_ZERO_SHOT_IMAGE_SIDE:-336}
      REFLECTVLM_ZERO_SHOT_MAX_TOKENS: ${REFLECTVLM_ZERO_SHOT_MAX_TOKENS:-16}
      REFLECTVLM_ZERO_SHOT_TEMPERATURE: ${REFLECTVLM_ZERO_SHOT_TEMPERATURE:-0.0}
      REFLECTVLM_ZERO_SHOT_RETRIES: ${REFLECTVLM_ZERO_SHOT_RETRIES:-4}
      REFLECTVLM_ZERO_SHOT_BACKOFF_S: ${REFLECTVLM_ZERO_SHOT_BACKOFF_S:-0.5}
    volumes:
      - *checkpoints
      - *runs
      - *data
    ports:
      - "${REFLECTVLM_DEPLOY_BIND:-127.0.0.1}:${REFLECTVLM_DEPLOY_API_PORT:-8000}:8000"
    depends_on:
      redis:
        condition: service_healthy
      sim_worker:
        condition: service_healthy
      vlm_server:
        condition: service_healthy
      dynamics_server:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "python", "/app/docker/healthcheck.py", "http://127.0.0.1:8000/readyz"]
      interval: 5s
      timeout: 5s
      retries: 5
      start_period: 30s
    stop_grace_period: 30s  # running episodes are recorded failed, not dropped

  dagger_worker:
    <<: *image
    command: ["reflectvlm", "worker"]
    environment:
      <<: [*common-env, *worker-env]
    volumes:
      - *checkpoints
      - *runs
      - *data
    deploy:
      replicas: ${REFLECTVLM_DEPLOY_WORKER_REPLICAS:-1}
    depends_on:
      redis:
        condition: service_healthy
      sim_worker:
        condition: service_healthy
    stop_grace_period: 30s

volumes:
  redis-data:
