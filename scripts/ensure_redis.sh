#!/usr/bin/env bash
# Make sure a Redis answers on HOST:PORT (default 127.0.0.1:6379); start one if not.
set -euo pipefail
host="${REDIS_HOST:-127.0.0.1}"
port="${REDIS_PORT:-6379}"

answers() {
    if command -v redis-cli >/dev/null 2>&1; then
        [ "$(redis-cli -h "$host" -p "$port" ping 2>/dev/null)" = "PONG" ]
    else
        (exec 3<>"/dev/tcp/$host/$port" && printf 'PING\r\n' >&3 && read -r -t 2 reply <&3 && [[ "$reply" == +PONG* ]]) 2>/dev/null
    fi
}

if answers; then
    exit 0
fi
if ! command -v redis-server >/dev/null 2>&1; then
    echo "ensure_redis: nothing answers on $host:$port and redis-server is not installed (run 'make setup')" >&2
    exit 1
fi
dir="${TMPDIR:-/tmp}/reflectvlm-redis-$port"
mkdir -p "$dir"
redis-server --bind "$host" --port "$port" --daemonize yes --save '' --appendonly no \
    --dir "$dir" --logfile "$dir/redis.log" --pidfile "$dir/redis.pid"
for _ in $(seq 1 50); do
    if answers; then
        echo "ensure_redis: started redis-server on $host:$port (log: $dir/redis.log)" >&2
        exit 0
    fi
    sleep 0.1
done
echo "ensure_redis: redis-server did not answer on $host:$port; see $dir/redis.log" >&2
exit 1
