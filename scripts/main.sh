#!/usr/bin/env bash
# The main job on a fresh machine: make a model bundle, generate a drive,
# check the bundle with the vehicle runtime and run one frame of the drive.
#
# Outputs go to $OUT (default ./out): out/bundle (a seed-0 bundle) and
# out/episode (a generated 800x600 CARLA100-format drive). Later issues
# replace the last step with a replay of the whole drive.
set -euo pipefail
root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$root"
cache=${STATEDRIVE_CACHE:-$HOME/.cache/statedrive}
export CARGO_TARGET_DIR=${CARGO_TARGET_DIR:-$cache/target}
out=${OUT:-$root/out}
frames=${FRAMES:-200}

venv=$(scripts/setup-python.sh)
export PATH=$venv/bin:$PATH
echo "== building the runtime (cargo build --release)"
cargo build --release --quiet -p statedrive
statedrive=$CARGO_TARGET_DIR/release/statedrive

mkdir -p "$out"
echo "== making a bundle and a drive"
statedrive-export init --seed 0 --out "$out/bundle"
rm -rf "$out/episode"
statedrive-export synth --out "$out/episode" --frames "$frames" --seed 0
echo "== checking the bundle with the runtime"
"$statedrive" check-bundle "$out/bundle"
echo "== one frame of the drive through the runtime (frame 100, its recorded state and command)"
python3 - "$out/episode" <<'PY' > "$out/frame100.args"
import json, sys
m = json.load(open(f"{sys.argv[1]}/measurements_00100.json"))
prev = json.load(open(f"{sys.argv[1]}/measurements_00099.json"))
names = {2: "follow_lane", 3: "left", 4: "right", 5: "straight"}
speed = m.get("playerMeasurements", {}).get("forwardSpeed", 0.0)
print(names[int(m["directions"])], speed, prev["steer"], prev["throttle"], prev["brake"])
PY
read -r command speed steer throttle brake < "$out/frame100.args"
"$statedrive" infer --bundle "$out/bundle" --image "$out/episode/CentralRGB_00100.png" \
  --command "$command" --speed "$speed" --steer "$steer" --throttle "$throttle" --brake "$brake" \
  | python3 -c 'import json,sys; r=json.load(sys.stdin); print({k: r[k] for k in ("command","stop","steer","throttle","brake","ccm_next_speed","timings_us")})'
