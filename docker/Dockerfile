# The CPU image of every ReflectVLM service (sim_worker, vlm_server, dynamics_server,
# orchestrator, dagger workers): python 3.11, Mesa's EGL for headless MuJoCo, the CPU
# build of torch, the project installed in editable mode at /app (so relative paths
# such as models/vlm-default resolve against /app, the repository root).
#
#   docker build -f docker/Dockerfile -t reflectvlm:cpu .
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    MUJOCO_GL=egl \
    HF_HUB_OFFLINE=1 \
    TRANSFORMERS_OFFLINE=1 \
    HF_HOME=/tmp/hf \
    XDG_CACHE_HOME=/tmp/cache \
    HOME=/tmp

# Headless rendering (EGL; Mesa's software renderer where there is no GPU).
RUN apt-get update \
    && apt-get install -y --no-install-recommends libegl1 libgl1-mesa-dri libegl-mesa0 \
    && rm -rf /var/lib/apt/lists/*

# torch first, from the CPU index: the default index would pull a multi-GB CUDA build.
ARG TORCH_VERSION=2.13.0
ARG TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu
RUN pip install "torch==${TORCH_VERSION}" --index-url "${TORCH_INDEX_URL}"

WORKDIR /app
# The dependencies alone (a layer that changes only with pyproject.toml), then the code.
COPY pyproject.toml README.md ./
# (reflectvlm-client is the tree's own clients/python, installed below with the code)
RUN python -c "import subprocess, sys, tomllib; \
deps = tomllib.load(open('pyproject.toml', 'rb'))['project']['dependencies']; \
deps = [d for d in deps if not d.startswith('reflectvlm-client')]; \
subprocess.check_call([sys.executable, '-m', 'pip', 'install', *deps])"
COPY clients/python ./clients/python
COPY services ./services
COPY orchestrator ./orchestrator
COPY models ./models
COPY docker ./docker
RUN pip install --no-deps ./clients/python \
    && pip install --no-deps -e . \
    && useradd --uid 1000 --user-group --no-create-home --home-dir /tmp reflectvlm \
    && mkdir -p /app/runs /app/data /checkpoints \
    && chown reflectvlm:reflectvlm /app/runs /app/data \
    && chmod 0755 /app/docker/entrypoint.sh

USER reflectvlm
ENTRYPOINT ["/app/docker/entrypoint.sh"]
CMD ["reflectvlm", "--help"]
