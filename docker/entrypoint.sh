#!/bin/sh
# Entry point of the ReflectVLM images: check the writable volumes, then run the
# command (e.g. `reflectvlm serve sim-worker`; settings come from REFLECTVLM_* env).
set -eu

for dir in /app/runs /app/data; do
    if [ -d "$dir" ] && ! [ -w "$dir" ]; then
        echo "entrypoint: $dir is not writable by uid $(id -u) (gid $(id -g)); runs, samples and" \
             "checkpoints written there will fail. Run the containers as the owner of the mounted" \
             "directory: REFLECTVLM_DEPLOY_USER=\"\$(id -u):\$(id -g)\" docker compose up" >&2
    fi
done

if [ "$#" -eq 0 ]; then
    set -- reflectvlm --help
elif [ "${1#-}" != "$1" ]; then
    set -- reflectvlm "$@"  # only options given: they are reflectvlm's
fi
exec "$@"
