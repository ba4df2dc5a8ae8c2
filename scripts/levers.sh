#!/usr/bin/env bash
# The remedies for copying the previous controls, each measured in the
# closed loop: export/configs/levers/*.toml (the paper's recipe, and one
# change each) trained alike on a sixth of the reference data, each driven
# at its last epoch on nocrash-small's training conditions, then one table.
# The data lever (the expert's controls reaching the car as they are,
# instead of shaped as the runtime shapes them) trains base.toml on the same
# episodes collected with --actuation direct.
#
#   DATA     the reference data (default $STATEDRIVE_CACHE/runs/v1/data:
#            scripts/train-reference.sh's COLLECT_ONLY=1)
#   OUT      runs (default $STATEDRIVE_CACHE/runs/levers)
#   ONLY     only the configs whose name contains this
#
# A rerun resumes every run where it stopped and skips the finished ones.
set -euo pipefail
root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$root"
cache=${STATEDRIVE_CACHE:-$HOME/.cache/statedrive}
export CARGO_TARGET_DIR=${CARGO_TARGET_DIR:-$cache/target}
data=${DATA:-$cache/runs/v1/data}
out=${OUT:-$cache/runs/levers}
venv=$(scripts/setup-python.sh)
export PATH=$venv/bin:$PATH
if [ -z "${STATEDRIVE_BIN:-}" ]; then
  cargo build --release --quiet -p statedrive --features world
  export STATEDRIVE_BIN=$CARGO_TARGET_DIR/release/statedrive
fi
mkdir -p "$out"
subset() { for d in "$1"/w*; do ls -d "$d"/episode_0000[0-5]; done; }

train_one() { # NAME CONFIG DATA...
  local name=$1 config=$2
  shift 2
  local run=$out/$name
  local epochs
  epochs=$(python -c "import sys; from statedrive_export.train_config import load; print(load(sys.argv[1]).optim.epochs)" "$config")
  if [ -f "$run/metrics.jsonl" ] && [ "$(wc -l < "$run/metrics.jsonl")" -ge "$epochs" ]; then
    echo "levers: $name done"
    return
  fi
  local resume=()
  [ -f "$run/last.pt" ] && resume=(--resume)
  echo "levers: $name ($config)"
  statedrive-export train --config "$config" --data "$@" --out "$run" "${resume[@]}" > "$out/$name.json"
}

runs=()
for config in export/configs/levers/*.toml; do
  name=$(basename "$config" .toml)
  [ -z "${ONLY:-}" ] || [[ $name == *"$ONLY"* ]] || continue
  # shellcheck disable=SC2046
  train_one "$name" "$config" $(subset "$data")
  runs+=("$out/$name")
done
if [ -z "${ONLY:-}" ] || [[ direct-actuation == *"$ONLY"* ]]; then
  direct=$out/data-direct
  if [ ! -f "$direct/.complete" ]; then
    OUT=$direct EPISODES=6 ACTUATION=direct COLLECT_ONLY=1 scripts/train-reference.sh
    touch "$direct/.complete"
  fi
  # shellcheck disable=SC2046
  train_one direct-actuation export/configs/levers/base.toml $(subset "$direct/data")
  runs+=("$out/direct-actuation")
fi
note="\`scripts/levers.sh\`, $(date -u +%F), $(nproc) cores: each run trained alike (export/configs/levers/, 6 episodes per weather and density of the reference data), driven at its last epoch on nocrash-small's 9 training-condition episodes cut at 150 s."
if [ -z "${ONLY:-}" ]; then
  statedrive-export runs "${runs[@]}" --into docs/driving.md --block levers --note "$note" | tee "$out/levers.md"
else
  statedrive-export runs "${runs[@]}" | tee "$out/levers.md"
fi
