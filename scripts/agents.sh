#!/usr/bin/env bash
# The two agents of issue 16 for one seed, from a committed base: `no-progress` and `full`
# (whose PRM is SAPP from the same base with a 32-frame PRM window; the policy keeps 8 frames
# and reads the progress in a fixed slot, `progress_slot`), at the np2 recipe (7,700 stage-2
# steps, 8 DAgger rounds of 1,000 episodes, 40,000 train episodes in 2,000 houses), then the
# report of both (int8, first 100 val_unseen and rxr_val_unseen episodes, alignment and probe
# on 30).
#
#   bash scripts/agents.sh SEED            # 64-pixel frames (small): models/base3, models/sapp-w32;
#                                          # runs/np_b3sSEED, runs/slot_w32sSEED
#   bash scripts/agents.sh SEED small128   # 128-pixel frames: models/base4, then its PRM
#                                          # (models/sapp128-w32, else SAPP into runs/sapp_small128_w32);
#                                          # runs/np128_sSEED, runs/full128_sSEED
#   bash scripts/agents.sh SEED baseN      # 64-pixel frames from a committed base models/baseN
#                                          # (base5, base8, base9, base11, ...), then its PRM
#                                          # (models/sapp-bN-w32, else SAPP into
#                                          # runs/sapp_baseN_w32); runs/np_bNsSEED, runs/full_bNsSEED
#
# Each run is created, or continued with --resume when its directory holds one, or skipped
# when it has finished, so the script can be stopped at any time and started again. The
# second run reads the first's expert data (--experts-from) instead of rolling out again (so
# does a first run where another seed's or an earlier run's is on disk), and
# a second seed's `full` the first seed's stage-2 labels too (the same PRM).
# Alone on a 2-core machine: `no-progress` about 75-100 min, `full` about 2.5 h, SAPP about
# 10 min. runs/ is scratch: keep a run that a session cut off with scripts/keep.sh; this script
# restores a kept run that runs/ lacks and continues it.
set -euo pipefail
cd "$(dirname "$0")/.."
seed="${1:?usage: scripts/agents.sh SEED [small|small128|baseN]}"
which="${2:-small}"
source scripts/lib.sh
build

case "$which" in
  small)
    preset=small base=models/base3 prm=models/sapp-w32 np="runs/np_b3s$seed"
    full="runs/slot_w32s$seed" fulls=(runs/slot_w32s*/checkpoint) ;;
  small128)
    preset=small128 base=models/base4 prm=models/sapp128-w32 np="runs/np128_s$seed"
    full="runs/full128_s$seed" fulls=(runs/full128_s*/checkpoint) ;;
  base[0-9]*)
    n="${which#base}"
    [[ "$n" =~ ^[0-9]+$ && -d "models/$which" ]] || { echo "$which: no committed base models/$which" >&2; exit 1; }
    preset=small base="models/$which" prm="models/sapp-b$n-w32" np="runs/np_b${n}s$seed"
    full="runs/full_b${n}s$seed" fulls=(runs/full_b"${n}"s*/checkpoint) ;;
  *) echo "$which: expected small, small128 or baseN (a committed models/baseN)" >&2; exit 1 ;;
esac

recipe_for "$preset" "$seed"
sapp_for "$preset" "$base"

# The PRM: stage 1 from the base (models/sapp-w32's recipe) where it is not committed.
if [[ ! -d "$prm" ]]; then
  sapp_run="runs/sapp_${which}_w32"
  run "$sapp_run" --variant full "${sapp[@]}"
  prm="$sapp_run/model"
fi

# Expert data (and, from another seed's `full`, stage-2 labels of the same PRM) to start from:
# any other run's, whichever of the two runs goes first; the expert data does not depend on
# the base, so any run's on disk does (the trainer checks its fingerprint).
mapfile -t from < <(experts_from "$np" "${fulls[@]}" "$np/checkpoint" runs/*/checkpoint)
run "$np" --variant no-progress --base "$base" "${from[@]}" "${recipe[@]}"
mapfile -t from < <(experts_from "$full" "${fulls[@]}" "$np/checkpoint" runs/*/checkpoint)
run "$full" --variant full --init "$prm" --stages 2,3 "${policy[@]}" "${from[@]}" "${recipe[@]}"
nice -n 5 "$pthink" report --run "np_s$seed=$np" --run "full_s$seed=$full" --episodes 100 \
  --rxr-episodes 100 --alignment-episodes 30 --out "out/report_${which}_s$seed"
