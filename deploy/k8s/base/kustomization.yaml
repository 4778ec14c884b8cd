# ReflectVLM under Kubernetes: the base that overlays/cpu and overlays/gpu build on
# (apply an overlay, not this). The same images, commands, ports, probes and settings as
# docker-compose.yml; tests/deploy/test_k8s.py checks that they agree.
#
# Only what old kustomize versions read too (kubectl 1.20's kustomize v2.0.3 included):
# plain resources, generators, and in the overlays `bases`, `patchesStrategicMerge`.
resources:
  - volumes.yaml
  - redis.yaml
  - sim-worker.yaml
  - vlm-server.yaml
  - dynamics-server.yaml
  - orchestrator.yaml
  - dagger-worker.yaml

# The settings: the code's defaults, one ConfigMap a settings class (config/*.env).
# Generated with a hash in the name, so changing one rolls the pods that read it.
configMapGenerator:
  - name: reflectvlm-common
    env: config/common.env
  - name: reflectvlm-sim
    env: config/sim.env
  - name: reflectvlm-vlm
    env: config/vlm.env
  - name: reflectvlm-dynamics
    env: config/dynamics.env
  - name: reflectvlm-worker
    env: config/worker.env
  - name: reflectvlm-orchestrator
    env: config/orchestrator.env

# The tokens, empty here (empty: unset, every route open, as compose's default). Set
# them in an overlay of your own (docs/deployment.md, "Kubernetes"):
#   token      every service's bearer token (REFLECTVLM_{SIM,VLM,DYN}_AUTH_TOKEN) and the
#              one their callers send (REFLECTVLM_{ORCH,WORKER}_SERVICE_AUTH_TOKEN,
#              REFLECTVLM_ZERO_SHOT_API_KEY)
#   api-token  the orchestrator API's (REFLECTVLM_ORCH_AUTH_TOKEN)
#   state-key  the sim workers' state-token signing key (REFLECTVLM_SIM_STATE_KEY)
secretGenerator:
  - name: reflectvlm-auth
    literals:
      - token=
      - api-token=
      - state-key=
