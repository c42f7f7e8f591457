#!/usr/bin/env bash
# Rebuilds the chain of base models that ends in models/base14 (stage 0, issue 16's caption
# targets: category 80.7%, inverse dynamics 98.2% on 1,000 val_unseen-house samples a task)
# from random weights, with the settings each committed base's run.json records:
#
#   base8   8,000 steps from random weights (lr 1e-3)
#   base9   5,000 more at lr 5e-4
#   base11  14,000 more at lr 5e-4
#   base12  14,000 more
#   base13  14,000 more, each 8-pixel patch named (semantic_regions=patch)
#   base14  20,000 more, with 48 / 12 / 8 captions / dynamics / texts a step
#
# 75,000 steps in all: about 11 to 13 hours alone on a 2-core VM (0.5-0.7 s a step). Each run
# is created, continued with --resume, or skipped once finished, so the script can be stopped
# at any time and started again; a run that a session cut off can be kept with
# scripts/keep.sh and is restored here when DIR is runs (scripts/lib.sh, `run_with`).
#
#   bash scripts/bases.sh [DIR]     # DIR/base8 ... DIR/base14 (default runs/chain)
#
# The committed bases were made this way one run a session (docs/RESULTS.md, sessions 31 to
# 39) on the sim of their day; the chain has not been re-run from scratch in one go.
set -euo pipefail
cd "$(dirname "$0")/.."
out="${1:-runs/chain}"
source scripts/lib.sh
build

# pre NAME INIT ARGS...: `run_with pretrain` for DIR/NAME, from DIR/INIT's model (or from
# random weights when INIT is -).
pre() {
  local name="$1" init="$2"
  shift 2
  [[ "$init" == - ]] || set -- --init "$out/$init" "$@"
  run_with pretrain "$out/$name" --preset small --seed 0 "$@"
}

later=(--set schedule.lr=5e-4 --set eval_every=1000)
pre base8 - --set schedule.steps=8000
pre base9 base8 --set schedule.steps=5000 --set schedule.lr=5e-4
pre base11 base9 --set schedule.steps=14000 "${later[@]}"
pre base12 base11 --set schedule.steps=14000 "${later[@]}"
pre base13 base12 --set schedule.steps=14000 "${later[@]}" --set semantic_regions=patch
pre base14 base13 --set schedule.steps=20000 "${later[@]}" --set semantic_regions=patch \
  --set captions=48 --set dynamics=12 --set texts=8
nice -n 5 "$pthink" report --base "$out/base14" --base-samples 1000 --out "$out/base14_report"
