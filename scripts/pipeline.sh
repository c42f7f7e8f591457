#!/usr/bin/env bash
# The whole chain behind a shipped `full` agent, from random weights to the exported model, each
# stage timed (issue 16's pipeline-speed measure; run it alone on the machine):
#
#   bash scripts/pipeline.sh DIR [SEED] [PRESET]   # DIR/base, DIR/sapp, DIR/full, DIR/model;
#                                                  # DIR/times.tsv
#
# PRESET: small (the default), small128 or small128w. Stage 0 (`pthink pretrain`, the preset's
# default: models/base5's recipe), stage 1 (SAPP, models/sapp-w32's recipe), stages 2 and 3
# (`full` at issue 16's budget, scripts/lib.sh), the export (f16 + int8, with its
# int8-against-f32 check). A stage that is done is skipped and one that was stopped continues
# (--resume), so the script can be started again; times.tsv gets one line per stage this
# invocation ran (stage, seconds, whether it resumed), so the chain's time alone is the sum of
# the lines of an uninterrupted invocation.
set -euo pipefail
cd "$(dirname "$0")/.."
dir="${1:?usage: scripts/pipeline.sh DIR [SEED] [PRESET]}"
seed="${2:-0}"
preset="${3:-small}"
source scripts/lib.sh
build
# The tables' 7,700 stage-2 steps gave 986,532 to 999,382 decision points (DAgger states
# included), just short of issue 16's million: a new shipped agent takes 7,800.
recipe_for "$preset" "$seed" 7800
sapp_for "$preset" "$dir/base"
mkdir -p "$dir"
times="$dir/times.tsv"
[[ -f "$times" ]] || printf 'stage\tseconds\tresumed\tfinished_at\n' > "$times"

# timed NAME DONE COMMAND...: runs COMMAND unless DONE (what it makes last) exists, and logs its
# time; it resumed where DONE's directory already holds a run.json.
timed() {
  local name="$1" done="$2" resumed=no start
  shift 2
  if [[ -e "$done" ]]; then
    echo "$done: done"
    return
  fi
  [[ -f "$(dirname "$done")/run.json" ]] && resumed=yes
  start=$SECONDS
  "$@"
  printf '%s\t%d\t%s\t%s\n' "$name" $((SECONDS - start)) "$resumed" "$(date -u +%FT%TZ)" >> "$times"
}

base_run() {
  if [[ -f "$dir/base/run.json" ]]; then
    nice -n 5 "$pthink" pretrain --resume --out "$dir/base"
  else
    nice -n 5 "$pthink" pretrain --preset "$preset" --seed "$seed" --out "$dir/base"
  fi
}
timed base "$dir/base/model" base_run
timed sapp "$dir/sapp/model" run "$dir/sapp" --variant full "${sapp[@]}" --seed "$seed"
timed full "$dir/full/model" run "$dir/full" --variant full --init "$dir/sapp/model" --stages 2,3 \
  "${policy[@]}" "${recipe[@]}"
timed export "$dir/model/config.json" nice -n 5 "$pthink" export --run "$dir/full" --out "$dir/model"
echo "per-stage seconds: $times"
column -t -s $'\t' "$times"
