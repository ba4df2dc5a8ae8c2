#!/usr/bin/env bash
# The reference model: the world's training data, the shipped recipe on this
# machine's CPU, exported to a bundle. The shipped model (runtime/reference)
# and docs/driving.md's runs come from this script; with no variables set it
# reproduces the shipped one (then `cp -r out/reference/bundle
# runtime/reference`).
#
# Data: Town01 (the training town), the four training weathers (1, 3, 6, 8),
# the three NoCrash densities, the data collector's noise injection on
# ($NOISE_SHARE of the episodes each, default 1: every episode, which keeps
# the car in its lane where CARLA100's 20 in 102 did not), the
# expert's controls reaching the car as the runtime's guard shapes a
# policy's ($ACTUATION, default runtime); $EPISODES episodes (default 20) of
# at most $FRAMES frames (default 600: a minute, so that starts from rest are
# many) per weather and density, compact (200 x 88). Each (weather, density)
# has its own seed, 101 to 112. Then `statedrive-export train`
# with $CONFIG (default export/configs/driving.toml, the shipped recipe;
# export/configs/reference.toml is the paper's) on $PROCS processes
# (default 1), and
# `export` of the best checkpoint. Outputs under $OUT (default
# ./out/reference): data/, run/, bundle/. COLLECT_ONLY=1 stops after the data;
# a rerun reuses collected data and resumes an unfinished run.
set -euo pipefail
root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$root"
cache=${STATEDRIVE_CACHE:-$HOME/.cache/statedrive}
export CARGO_TARGET_DIR=${CARGO_TARGET_DIR:-$cache/target}
out=${OUT:-$root/out/reference}
episodes=${EPISODES:-20}
frames=${FRAMES:-600}
actuation=${ACTUATION:-runtime}
noise_share=${NOISE_SHARE:-1}
procs=${PROCS:-1}
config=${CONFIG:-export/configs/driving.toml}
venv=$(scripts/setup-python.sh)
export PATH=$venv/bin:$PATH
if [ -z "${STATEDRIVE_BIN:-}" ]; then
  cargo build --release --quiet -p statedrive --features world
  export STATEDRIVE_BIN=$CARGO_TARGET_DIR/release/statedrive
fi

seed=100
for weather in 1 3 6 8; do
  for density in empty regular dense; do
    dir=$out/data/w$weather-$density
    seed=$((seed + 1))
    want="episodes=$episodes frames=$frames seed=$seed actuation=$actuation noise_share=$noise_share seeds=sequence"
    if [ ! -f "$dir/.complete" ] || [ "$(cat "$dir/.complete")" != "$want" ]; then
      rm -rf "$dir"
      statedrive-export world collect --town Town01 --weather "$weather" --density "$density" \
        --episodes "$episodes" --frames "$frames" --seed "$seed" --format carla100 --compact --noise \
        --noise-share "$noise_share" --actuation "$actuation" --jobs "$(nproc)" --out "$dir"
      echo "$want" > "$dir/.complete"
    fi
  done
done

if [ "${COLLECT_ONLY:-}" = 1 ]; then
  echo "train-reference: data collected in $out/data (COLLECT_ONLY=1)"
  exit 0
fi
resume=()
[ -f "$out/run/last.pt" ] && resume=(--resume)
start=$(date +%s)
if [ "$procs" = 1 ]; then
  statedrive-export train --config "$config" --data "$out"/data/w* --out "$out/run" "${resume[@]}"
else
  python -m torch.distributed.run --standalone --nproc-per-node "$procs" -m statedrive_export.cli \
    train --config "$config" --data "$out"/data/w* --out "$out/run" "${resume[@]}"
fi
echo "train-reference: trained in $(( $(date +%s) - start )) s"
rm -rf "$out/bundle"
statedrive-export export --checkpoint "$out/run/best.pt" --out "$out/bundle"
"$STATEDRIVE_BIN" check-bundle "$out/bundle"
