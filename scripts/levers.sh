#!/usr/bin/env bash
# The remedies for copying the previous controls, each measured in the
# closed loop, as fine-tunes of the shipped model: export/configs/levers/
# (the shipped recipe, and one change each) from BUNDLE's weights
# (`import-bundle`, then `train --init`), trained alike on 8 episodes per
# weather and density of the reference data, each exported and driven on
# nocrash-small seeds 2 and 1 through the runtime beside BUNDLE itself,
# then the tables: the offline and evaluation-drive figures per run
# (`statedrive-export runs`) and the benchmark's per seed (one folder per
# seed, one agent per lever).
#
#   DATA     the reference data (default $STATEDRIVE_CACHE/runs/ref-data/data:
#            scripts/train-reference.sh's COLLECT_ONLY=1)
#   BUNDLE   the model the levers start from (default runtime/reference)
#   OUT      runs (default $STATEDRIVE_CACHE/runs/levers)
#   ONLY     only the configs whose name contains this (no docs written)
#   EPISODES episodes per data folder (default 8)
#   SEEDS    the benchmark's suite seeds (default "2 1")
#   JOBS     threads (default: the CPUs)
#   TABLES   1: put the tables into docs/driving.md (blocks levers,
#            levers-seedS)
#
# A rerun resumes every run where it stopped and skips what is done.
set -euo pipefail
root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$root"
cache=${STATEDRIVE_CACHE:-$HOME/.cache/statedrive}
export CARGO_TARGET_DIR=${CARGO_TARGET_DIR:-$cache/target}
data=${DATA:-$cache/runs/ref-data/data}
bundle=${BUNDLE:-$root/runtime/reference}
out=${OUT:-$cache/runs/levers}
episodes=${EPISODES:-8}
read -r -a seeds <<< "${SEEDS:-2 1}"
jobs=${JOBS:-$(nproc)}
venv=$(scripts/setup-python.sh)
export PATH=$venv/bin:$PATH
if [ -z "${STATEDRIVE_BIN:-}" ]; then
  cargo build --release --quiet -p statedrive --features world
  export STATEDRIVE_BIN=$CARGO_TARGET_DIR/release/statedrive
fi
mkdir -p "$out"
subset=()
for d in "$data"/*/; do
  mapfile -t -O "${#subset[@]}" subset < <(find "$d" -mindepth 1 -maxdepth 1 -type d -name 'episode_*' | sort | head -n "$episodes")
done
[ "${#subset[@]}" -gt 0 ] || { echo "levers: no episode_* folders under $data/*/" >&2; exit 1; }
init=$out/init.pt
[ -f "$init" ] || statedrive-export import-bundle --bundle "$bundle" --out "$init"

bench() { # NAME BUNDLE
  for seed in "${seeds[@]}"; do
    "$STATEDRIVE_BIN" world benchmark --bundle "$2" --name "$1" --suite nocrash-small --seed "$seed" \
      --jobs "$jobs" --out "$out/bench-seed$seed" > /dev/null
  done
}

bench shipped "$bundle"
runs=()
for config in export/configs/levers/*.toml; do
  name=$(basename "$config" .toml)
  [ -z "${ONLY:-}" ] || [[ $name == *"$ONLY"* ]] || continue
  run=$out/$name
  if [ ! -f "$run/bundle/manifest.json" ]; then
    start=(--init "$init")
    [ -f "$run/last.pt" ] && start=(--resume)
    echo "levers: $name ($config, ${#subset[@]} episodes)"
    statedrive-export train --config "$config" --data "${subset[@]}" --out "$run" "${start[@]}" > "$out/$name.json"
    rm -rf "$run/bundle.tmp"
    statedrive-export export --checkpoint "$run/best.pt" --out "$run/bundle.tmp"
    "$STATEDRIVE_BIN" check-bundle "$run/bundle.tmp" > /dev/null
    mv "$run/bundle.tmp" "$run/bundle"
  fi
  bench "$name" "$run/bundle"
  runs+=("$run")
done

note="\`scripts/levers.sh\`, $(date -u +%F), $(nproc) cores: each a fine-tune of the shipped model (export/configs/levers/, one epoch on $episodes episodes per weather and density of the reference data, ${#subset[@]} in all)"
block=()
[ "${TABLES:-}" = 1 ] && [ -z "${ONLY:-}" ] && block=(--into docs/driving.md --block levers --note "$note; its evaluation drives (suite seed 3) after the epoch.")
statedrive-export runs "${runs[@]}" "${block[@]}" | tee "$out/levers.md"
for seed in "${seeds[@]}"; do
  "$STATEDRIVE_BIN" world report --out "$out/bench-seed$seed" > /dev/null
  if [ "${#block[@]}" -gt 0 ]; then
    statedrive-export world tables "$out/bench-seed$seed" --into docs/driving.md --block "levers-seed$seed" \
      --note "$note; nocrash-small, suite seed $seed, lockstep through the runtime; \`shipped\` is the model they start from."
  fi
done
echo "levers: $out/levers.md, $out/bench-seed*/report.md" >&2
