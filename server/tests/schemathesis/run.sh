#!/usr/bin/env bash
# schemathesis against a live `pthink serve` on a tiny random model, as a new user would run
# it: every check, every phase, bounded to about two minutes. Usage (from the repository
# root, after `cargo build --release`): bash server/tests/schemathesis/run.sh
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
bin="${PTHINK_BIN:-target/release/pthink}"
port="${PTHINK_PORT:-18080}"
work="$(mktemp -d)"
trap 'kill "$server" 2>/dev/null || true; rm -rf "$work"' EXIT
# Its own virtual environment under target/ (Debian's Python refuses a system-wide pip).
venv="$(pwd)/target/schemathesis-venv"
if [ ! -x "$venv/bin/schemathesis" ]; then
  python3 -m venv "$venv"
  "$venv/bin/pip" install -q "schemathesis==4.32.5"
fi
"$bin" init --preset tiny --out "$work/model" >/dev/null
"$bin" serve --model "$work/model" --addr "127.0.0.1:$port" >"$work/serve.log" 2>&1 &
server=$!
cd "$work"
SCHEMATHESIS_HOOKS=hooks PYTHONPATH="$here" timeout 180 "$venv/bin/schemathesis" run \
  "http://127.0.0.1:$port/openapi.json" --wait-for-schema 30 \
  --checks all --max-examples 50 --max-time 120 --seed 1
