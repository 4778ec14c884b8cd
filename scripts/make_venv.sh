#!/usr/bin/env bash
# Create the virtual environment with Python >= 3.11 unless it exists already.
# Usage: scripts/make_venv.sh VENV_DIR
set -euo pipefail
venv="${1:-.venv}"

is_311() { "$1" -c 'import sys; sys.exit(0 if sys.version_info >= (3, 11) else 1)' >/dev/null 2>&1; }

if [ -x "$venv/bin/python" ] && is_311 "$venv/bin/python"; then
    exit 0
fi

python=""
for candidate in "${PYTHON:-}" python3.11 python3; do
    [ -n "$candidate" ] || continue
    if command -v "$candidate" >/dev/null 2>&1 && is_311 "$candidate"; then
        python="$candidate"
        break
    fi
done
if [ -z "$python" ]; then
    echo "make_venv: need Python >= 3.11 (tried \$PYTHON, python3.11, python3)" >&2
    exit 1
fi
echo "make_venv: creating $venv with $("$python" --version 2>&1)" >&2
"$python" -m venv "$venv"
"$venv/bin/python" -m pip install --quiet --upgrade pip
