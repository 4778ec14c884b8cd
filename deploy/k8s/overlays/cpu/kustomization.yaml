# Everything on CPUs: the CPU image (docker/Dockerfile, compose's reflectvlm:cpu) for
# every service, CPU and memory for the model servers.
#
#   kubectl kustomize deploy/k8s/overlays/cpu        # render
#   kubectl apply -k deploy/k8s/overlays/cpu         # apply
#
# `bases` and `patchesStrategicMerge`, not `resources` and `patches`: kubectl 1.20
# (Debian's kubernetes-client, kustomize v2.0.3) reads only these; newer ones warn
# that they are deprecated and render the same.
bases:
  - ../../base
images:
  - name: reflectvlm  # set newName here (no newTag) to pull from your registry
    newTag: cpu
patchesStrategicMerge:
  - model-servers.yaml
