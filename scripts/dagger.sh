#!/usr/bin/env bash
# One DAgger round (Ross et al. 2011): the policy drives, the expert labels.
# BUNDLE drives nocrash-small's training conditions (Town01, the training
# weathers, empty, regular and dense) on suite seeds it is never evaluated
# on, with `world benchmark --record-data`: every camera frame it saw, with
# the shadow expert's labels there (the states the collected data lacks:
# the drifts it does not correct, the curves it enters too fast). Then a
# fine-tune from INIT (`train --init`: its weights, a fresh optimizer) on
# DATA, the drives of earlier rounds (PRIOR) and this round's, exported to
# OUT/bundle and checked.
#
#   BUNDLE      the policy to drive (a round's OUT/bundle, or a run's bundle)
#   INIT        its checkpoint (the run's best.pt, or a round's OUT/run/best.pt)
#   DATA        the data it was trained on (folders, space-separated)
#   OUT         this round's folder: drives/, run/, bundle/
#   PRIOR       earlier rounds' OUT folders, space-separated (their drives
#               train this round too; default none)
#   SEEDS       suite seeds to drive (default "101 102 103 104"; never the
#               evaluation's 1 or 2)
#   ONLY        which episodes of each seed (default training-: the nine of
#               the training conditions)
#   TIME_LIMIT  seconds per episode (default 90)
#   CONFIG      the training config (default export/configs/driving.toml);
#               its optim.epochs is the fine-tune's
#   JOBS        benchmark threads (default: the CPUs)
#
# Reruns resume: drives already recorded are not driven again, and an
# unfinished fine-tune resumes. CI runs it tiny (scripts/test.sh).
set -euo pipefail
root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$root"
cache=${STATEDRIVE_CACHE:-$HOME/.cache/statedrive}
export CARGO_TARGET_DIR=${CARGO_TARGET_DIR:-$cache/target}
bundle=${BUNDLE:?BUNDLE: the bundle to drive}
init=${INIT:?INIT: its checkpoint}
read -r -a data <<< "${DATA:?DATA: the data it was trained on}"
out=${OUT:?OUT: the folder of this round}
read -r -a prior <<< "${PRIOR:-}"
read -r -a seeds <<< "${SEEDS:-101 102 103 104}"
only=${ONLY:-training-}
limit=${TIME_LIMIT:-90}
config=${CONFIG:-export/configs/driving.toml}
jobs=${JOBS:-$(nproc)}
venv=$(scripts/setup-python.sh)
export PATH=$venv/bin:$PATH
if [ -z "${STATEDRIVE_BIN:-}" ]; then
  cargo build --release --quiet -p statedrive --features world
  export STATEDRIVE_BIN=$CARGO_TARGET_DIR/release/statedrive
fi
for seed in "${seeds[@]}"; do
  case $seed in 1 | 2) echo "dagger: SEEDS: $seed is an evaluation seed" >&2; exit 1 ;; esac
  "$STATEDRIVE_BIN" world benchmark --bundle "$bundle" --name policy --suite nocrash-small --seed "$seed" \
    --only "$only" --time-limit "$limit" --jobs "$jobs" --record-data --out "$out/drives/seed$seed" > /dev/null
done
recorded=()
for round in "${prior[@]}" "$out"; do
  for d in "$round"/drives/seed*/policy/*/carla100; do
    [ -d "$d" ] && recorded+=("$d")
  done
done
echo "dagger: ${#recorded[@]} recorded drives beside ${data[*]}"
start=(--init "$init")
[ -f "$out/run/last.pt" ] && start=(--resume)
statedrive-export train --config "$config" --data "${data[@]}" "${recorded[@]}" --out "$out/run" "${start[@]}" > "$out/train.json"
rm -rf "$out/bundle"
statedrive-export export --checkpoint "$out/run/best.pt" --out "$out/bundle"
"$STATEDRIVE_BIN" check-bundle "$out/bundle"
echo "dagger: round in $out: $(cat "$out/train.json")"
