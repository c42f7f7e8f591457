#!/usr/bin/env bash
# The rows of the paper's Tables 4 and 5 (issue 17) that scripts/agents.sh does not make, for
# one seed, from the same base and at the same budget as its `no-progress` (Table 5's first row)
# and `full` (both tables' last row): each row its own run, then its report (int8, first 100
# val_unseen and rxr_val_unseen episodes, alignment and probe on 30).
#
#   bash scripts/tables.sh ROW SEED
#
# ROW (runs/ names; each run branches from the stages it shares with `full`, as the paper's
# ablation rows do):
#   sapp-prefix            SAPP without L_mono (models/sapp-prefix-w32, else runs/sapp_prefix_w32;
#                          one PRM for both seeds, as models/sapp-w32 is `full`'s), then stage 2:
#                          runs/sappP_w32sSEED
#   sapp-prefix-mono       `full`'s stages 1 and 2 exactly: runs/slot_w32sSEED/after_pgpp
#   ppcf-ar-fr             stage 3 without r_len from that model: runs/arfr_w32sSEED
#   numeric-progress       a scalar-head PRM (models/numeric-w32, else runs/numeric_w32), then
#                          stage 2: runs/numeric_sSEED
#   instruction-reasoning  stage 2 with the instruction-reconstruction loss: runs/ireason_b3sSEED
#
# Like agents.sh, each run is created, continued (--resume) or skipped when finished, and a
# run kept by scripts/keep.sh is restored first. Alone on a 2-core machine a row with its own
# stage 2 takes about 2 to 2.5 h; ppcf-ar-fr a few minutes (plus its report).
set -euo pipefail
cd "$(dirname "$0")/.."
row="${1:?usage: scripts/tables.sh ROW SEED}"
seed="${2:?usage: scripts/tables.sh ROW SEED}"
source scripts/lib.sh
build
recipe_for small "$seed"
base=models/base3
full="runs/slot_w32s$seed"
others=(runs/slot_w32s*/checkpoint runs/np_b3s*/checkpoint runs/*_w32s*/checkpoint runs/numeric_s*/checkpoint)
# `full`'s stage 1 (models/sapp-w32's recipe, scripts/lib.sh); a row's own stage 1 changes only
# what the row names.
sapp_for small "$base"

# `full` of this seed (runs/slot_w32sSEED, or kept in models/ckpt), which two rows branch from.
need_full() {
  run "$full" --refuse && [[ -d "$full/after_pgpp" ]] ||
    { echo "$full has no after_pgpp/: run bash scripts/agents.sh $seed first" >&2; exit 1; }
}

# own_prm_row VARIANT COMMITTED_PRM SAPP_RUN PREFIX: a row with a stage 1 of its own, then
# stage 2 from it into PREFIX$seed: the committed PRM where there is one, else its SAPP run
# (made here). The other seed's run (PREFIX*) is read first for expert data: its stage-2 labels
# come too (the same PRM).
own_prm_row() {
  local variant="$1" prm="$2" sapp_run="$3" prefix="$4"
  out="$prefix$seed"
  if [[ ! -d "$prm" ]]; then
    run "$sapp_run" --variant "$variant" "${sapp[@]}"
    prm="$sapp_run/model"
  fi
  mapfile -t from < <(experts_from "$out" "$prefix"*/checkpoint "${others[@]}")
  run "$out" --variant "$variant" --init "$prm" --stages 2 "${policy[@]}" "${from[@]}" \
    "${recipe[@]}"
}

case "$row" in
  sapp-prefix)
    own_prm_row sapp-prefix models/sapp-prefix-w32 runs/sapp_prefix_w32 runs/sappP_w32s ;;
  sapp-prefix-mono)
    need_full
    out="$full/after_pgpp" ;;
  ppcf-ar-fr)
    need_full
    out="runs/arfr_w32s$seed"
    mapfile -t from < <(experts_from "$out" "${others[@]}")
    run "$out" --variant ppcf-ar-fr --init "$full/after_pgpp" --stages 3 "${policy[@]}" \
      "${from[@]}" "${recipe[@]}" ;;
  numeric-progress)
    own_prm_row numeric-progress models/numeric-w32 runs/numeric_w32 runs/numeric_s ;;
  instruction-reasoning)
    out="runs/ireason_b3s$seed"
    mapfile -t from < <(experts_from "$out" "${others[@]}")
    run "$out" --variant instruction-reasoning --base "$base" "${from[@]}" "${recipe[@]}" ;;
  *) echo "row $row: expected sapp-prefix, sapp-prefix-mono, ppcf-ar-fr, numeric-progress or instruction-reasoning" >&2
    exit 1 ;;
esac
nice -n 5 "$pthink" report --run "$row=$out" --episodes 100 --rxr-episodes 100 \
  --alignment-episodes 30 --out "out/table_${row}_s$seed"
