#!/usr/bin/env bash
# Keeps a training run that a session cut off, so that a later machine can finish it: runs/ is
# scratch (a new machine starts without it), while models/ is committed.
#
#   bash scripts/keep.sh runs/RUN            # -> models/ckpt/RUN (git add it)
#   bash scripts/keep.sh --restore RUN       # models/ckpt/RUN -> runs/RUN, then:
#   pthink train --resume --out runs/RUN    # pretrain --resume for a base run
#
# Everything of the run but its expert data (checkpoint/experts.bin, gigabytes) is kept: the
# weights, the optimiser state, the stage-2 labels, the DAgger pool's records and the log. A
# resumed run without the expert data rolls the expert out again (minutes) and checks the
# labels' fingerprint before it reads them.
set -euo pipefail
cd "$(dirname "$0")/.."

if [[ "${1:-}" == "--restore" ]]; then
  name="${2:?usage: scripts/keep.sh --restore RUN}"
  src="models/ckpt/$name"
  [[ -f "$src/run.json" ]] || { echo "no kept run at $src" >&2; exit 1; }
  [[ ! -e "runs/$name" ]] || { echo "runs/$name exists; remove it first" >&2; exit 1; }
  mkdir -p runs
  cp -r "$src" "runs/$name"
  rm -f "runs/$name/.lock"
  # A base run (stage 0) records its caption mix; an agent run does not.
  cmd=train
  grep -q '"captions"' "runs/$name/run.json" && cmd=pretrain
  echo "restored runs/$name; continue it with: pthink $cmd --resume --out runs/$name"
  exit 0
fi

run="${1:?usage: scripts/keep.sh runs/RUN | --restore RUN}"
run="${run%/}"
[[ -f "$run/run.json" ]] || { echo "$run is not a run directory (no run.json)" >&2; exit 1; }
dest="models/ckpt/$(basename "$run")"
# A running trainer rewrites its checkpoint every few dozen steps (weights first, state.json
# last) and appends to its log at every step: copy until no checkpoint file changed during the
# copy, so the kept files are one checkpoint's, and the log after them (a resume cuts the log
# back to the length its checkpoint recorded).
files() { find "$run" -type f ! -name experts.bin ! -name .lock ! -name log.jsonl \
  ! -path "$run/model/*" -printf '%P\0'; }
stamp() { files | xargs -0 -I{} stat -c '%n %y %s' "$run/{}"; }
for try in 1 2 3 4 5; do
  before="$(stamp)"
  rm -rf "$dest"
  mkdir -p "$dest"
  files | (cd "$run" && xargs -0 cp --parents -t "$OLDPWD/$dest/")
  if [[ "$(stamp)" == "$before" ]]; then
    [[ ! -f "$run/log.jsonl" ]] || cp "$run/log.jsonl" "$dest/"
    break
  fi
  [[ $try -lt 5 ]] || { echo "could not copy a consistent checkpoint of $run" >&2; exit 1; }
  echo "the run wrote its checkpoint during the copy; again ($try)" >&2
  sleep 2
done
if [[ -d "$run/model" ]]; then
  echo "note: $run has finished; its model/ is not copied (export it under models/ instead)" >&2
fi
du -sh "$dest"
