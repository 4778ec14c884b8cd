#!/usr/bin/env bash
# Run every benchmark script in bench/ (or the ones named), each printing JSON and a table.
# Usage: scripts/run_bench.sh PYTHON [NAME...]
set -euo pipefail
python="$1"
shift
if [ "$#" -gt 0 ]; then
    scripts=()
    for name in "$@"; do scripts+=("bench/${name%.py}.py"); done
else
    shopt -s nullglob
    scripts=()
    for f in bench/*.py; do
        case "$(basename "$f")" in _*|common.py|conftest.py) ;; *) scripts+=("$f") ;; esac
    done
fi
if [ "${#scripts[@]}" -eq 0 ]; then
    echo "run_bench: no benchmarks in bench/ yet" >&2
    exit 0
fi
for f in "${scripts[@]}"; do
    echo "== $f" >&2
    "$python" "$f"
done
