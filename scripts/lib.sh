# Shared by scripts/agents.sh and scripts/tables.sh (source it from the repository root).
# PTHINK=/path/to/pthink runs that binary (a copy, so that rebuilding during a long run does
# not change the binary its later stages run); else the script builds target/release/pthink.
pthink="${PTHINK:-target/release/pthink}"
build() { [[ -n "${PTHINK:-}" ]] || cargo build --release --bin pthink; }

# recipe_for PRESET SEED [STEPS]: `recipe`, the budget of issue 16's agents (the np2 recipe):
# STEPS stage-2 steps (7,700 by default, the tables'), 8 DAgger rounds of 1,000 episodes,
# 40,000 train episodes in 2,000 houses, 50 val_seen episodes checked per stage.
recipe_for() {
  recipe=(--preset "$1" --seed "$2" --set "pgpp.steps=${3:-7700}" --set dagger_rounds=8
    --set dagger_episodes=1000 --set eval_episodes=50 --set train_episodes=40000
    --set train_houses=2000)
}

# sapp_for PRESET BASE: `sapp`, the arguments of `full`'s stage 1 (models/sapp-w32's recipe:
# SAPP from the base with the time prior, prefix decoding and a 32-frame PRM window, 3,000 steps
# on 10,000 episodes of 480 houses); the caller adds the variant and the output.
sapp_for() {
  sapp=(--preset "$1" --base "$2" --time-prior 8.0 --prefix-progress --set sapp.steps=3000
    --set train_episodes=10000 --set train_houses=480 --set eval_episodes=0 --set prm_window=32
    --stages 1)
}

# `full`'s stage 2 and 3 settings (prefix progress from that PRM, in the policy's fixed slot).
policy=(--prefix-progress --time-prior 8.0 --set prm_window=32 --set progress_slot=true)

# run DIR ARGS...: create the run, continue it, or leave it when it is done. A run that
# runs/ lacks but models/ckpt keeps (scripts/keep.sh) is restored first. `run DIR --refuse`
# continues or restores a run but never creates one (it fails instead).
run() { run_with train "$@"; }

# run_with SUBCOMMAND DIR ARGS...: `run` for `pthink SUBCOMMAND` (train, or pretrain for a
# base run).
run_with() {
  local sub="$1" dir="$2"
  shift 2
  if [[ ! -e "$dir" && "$dir" == "runs/$(basename "$dir")" &&
    -f "models/ckpt/$(basename "$dir")/run.json" ]]; then
    bash scripts/keep.sh --restore "$(basename "$dir")"
  fi
  if [[ -d "$dir/model" ]]; then
    echo "$dir: finished"
  elif [[ -f "$dir/run.json" ]]; then
    nice -n 5 "$pthink" "$sub" --resume --out "$dir"
  elif [[ "${1:-}" == "--refuse" ]]; then
    echo "$dir: no such run here or in models/ckpt" >&2
    return 1
  else
    nice -n 5 "$pthink" "$sub" --out "$dir" "$@"
  fi
}

# experts_from OWN_RUN CHECKPOINT...: `--experts-from=` the first other run's expert data on
# disk (the trainer checks its fingerprint and rolls the expert out where it differs).
experts_from() {
  local own="$1/checkpoint" ck
  shift
  for ck in "$@"; do
    if [[ "$ck" != "$own" && -f "$ck/experts.bin" ]]; then
      echo "--experts-from=$ck/experts.bin"
      return
    fi
  done
}
