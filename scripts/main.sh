#!/usr/bin/env bash
# The main job on a fresh machine: the shipped model (runtime/reference)
# driving through the vehicle runtime.
#
# 1. One closed-loop episode of the driving world (Town01, ClearNoon, empty
#    traffic, route r00 of nocrash-small seed 1), in lockstep: the world's
#    camera into the runtime, the speed over CAN, the runtime's guarded
#    drive commands over CAN back into the car (the file backend: can.log).
#    Prints the score; writes the trace, the contact sheet and the plot.
# 2. A generated drive (the expert at the wheel, $FRAMES frames, default
#    200, written as a CARLA100 episode at 800x600) replayed through the
#    runtime: CAN RX path, control core, guard, CAN TX path into a candump
#    log; prints the replay's summary.
#
# Outputs go to $OUT (default ./out): closed-loop/reference/EPISODE/
# (score.json, trace.jsonl, can.log, sheet.png, explain.png, plot.png), episode/,
# replay/ (can.log, telemetry.jsonl, summary.txt). BUNDLE=DIR drives
# another bundle.
set -euo pipefail
root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$root"
cache=${STATEDRIVE_CACHE:-$HOME/.cache/statedrive}
export CARGO_TARGET_DIR=${CARGO_TARGET_DIR:-$cache/target}
out=${OUT:-$root/out}
frames=${FRAMES:-200}
bundle=${BUNDLE:-$root/runtime/reference}
route=training-empty-r00-w1

venv=$(scripts/setup-python.sh)
export PATH=$venv/bin:$PATH
echo "== building the runtime (cargo build --release, with the driving world)"
cargo build --release --quiet -p statedrive --features world
statedrive=$CARGO_TARGET_DIR/release/statedrive
export STATEDRIVE_BIN=$statedrive
"$statedrive" check-bundle "$bundle" > /dev/null

mkdir -p "$out"
rm -rf "$out/closed-loop" "$out/episode" "$out/replay"
echo "== the model drives one episode of the world through the runtime (statedrive world benchmark, lockstep)"
"$statedrive" world benchmark --bundle "$bundle" --name reference --only "$route" \
  --out "$out/closed-loop" > /dev/null
episode=$out/closed-loop/reference/$route
statedrive-export world plot "$episode" > /dev/null
statedrive-export world score "$episode"
echo "   trace, CAN log, contact sheet, attention maps, plot: $episode/{trace.jsonl,can.log,sheet.png,explain.png,plot.png}"

echo "== a generated drive (statedrive-export synth), replayed through the runtime (file CAN backend)"
statedrive-export synth --out "$out/episode" --frames "$frames" --seed 0
"$statedrive" replay --bundle "$bundle" --episode "$out/episode" --out "$out/replay"
