#!/usr/bin/env bash
# The training side end to end, tiny, as CI runs it: a few dozen frames from
# the world, two epochs on one process and on two (torchrun, gloo), each
# exported to a bundle that the runtime checks and replays.
#
# Needs the statedrive binary built with the world feature ($STATEDRIVE_BIN)
# and the Python environment (setup-python.sh). Outputs under $OUT (default
# ./out/train-tiny).
set -euo pipefail
root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$root"
out=${OUT:-$root/out/train-tiny}
venv=$(scripts/setup-python.sh)
export PATH=$venv/bin:$PATH
statedrive=${STATEDRIVE_BIN:?set STATEDRIVE_BIN to a statedrive binary built with --features world}
rm -rf "$out"
mkdir -p "$out"

echo "== train-tiny: 4 episodes x 12 frames from the world (Town01, ClearNoon, regular, noise on)"
statedrive-export world collect --town Town01 --weather ClearNoon --density regular \
  --episodes 4 --frames 12 --seed 5 --format carla100 --compact --noise --out "$out/data"

for procs in 1 2; do
  run=$out/run-$procs
  echo "== train-tiny: two epochs on $procs process(es)"
  if [ "$procs" = 1 ]; then
    statedrive-export train --config export/configs/tiny.toml --data "$out/data" --out "$run" --device cpu >"$run.json"
  else
    python -m torch.distributed.run --standalone --nproc-per-node 2 -m statedrive_export.cli \
      train --config export/configs/tiny.toml --data "$out/data" --out "$run" --device cpu >"$run.json"
  fi
  statedrive-export export --checkpoint "$run/best.pt" --out "$out/bundle-$procs"
  "$statedrive" check-bundle "$out/bundle-$procs"
  "$statedrive" replay --bundle "$out/bundle-$procs" --episode "$out/data/episode_00000" --out "$out/replay-$procs"
done
echo "== train-tiny: ok"
