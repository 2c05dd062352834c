#!/usr/bin/env bash
# The peers benchmark in one command: makes benches/peers/.venv from requirements.txt (pinned)
# when it is missing or the requirements changed, then runs bench.py with the arguments given.
#   benches/peers/run.sh                       # the full table: both sizes, 1 and 2 threads
#   benches/peers/run.sh --help
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
venv="$here/.venv"
python="${PYTHON:-python3}"
stamp="$venv/.requirements.sha256"
want="$(sha256sum "$here/requirements.txt" | cut -d' ' -f1)"
if [[ ! -x "$venv/bin/python" || "$(cat "$stamp" 2>/dev/null)" != "$want" ]]; then
    echo "creating $venv from requirements.txt (torch is a large download) ..." >&2
    "$python" -m venv "$venv"
    "$venv/bin/python" -m pip install --disable-pip-version-check -q -r "$here/requirements.txt"
    echo "$want" > "$stamp"
fi
cd "$here"
exec "$venv/bin/python" bench.py "$@"
