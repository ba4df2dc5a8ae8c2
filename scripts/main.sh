#!/usr/bin/env bash
# The main job on a fresh machine: make a model bundle, generate a drive,
# replay it through the vehicle runtime (CAN RX path, control core, guard,
# CAN TX path into a candump log: the file backend), show the summary.
#
# Outputs go to $OUT (default ./out): bundle/ (seed 0), episode/ (a drive
# of $FRAMES frames, default 200, in the driving world: Town01, ClearNoon,
# regular traffic, the expert at the wheel, written as a CARLA100 episode
# at 800x600), replay/ (can.log, telemetry.jsonl, summary.txt).
set -euo pipefail
root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$root"
cache=${STATEDRIVE_CACHE:-$HOME/.cache/statedrive}
export CARGO_TARGET_DIR=${CARGO_TARGET_DIR:-$cache/target}
out=${OUT:-$root/out}
frames=${FRAMES:-200}

venv=$(scripts/setup-python.sh)
export PATH=$venv/bin:$PATH
echo "== building the runtime (cargo build --release, with the driving world)"
cargo build --release --quiet -p statedrive --features world
statedrive=$CARGO_TARGET_DIR/release/statedrive
export STATEDRIVE_BIN=$statedrive

mkdir -p "$out"
echo "== making a bundle, and a drive in the world (statedrive-export synth)"
statedrive-export init --seed 0 --out "$out/bundle"
rm -rf "$out/episode" "$out/replay"
statedrive-export synth --out "$out/episode" --frames "$frames" --seed 0
echo "== replaying the drive through the runtime (file CAN backend)"
"$statedrive" replay --bundle "$out/bundle" --episode "$out/episode" --out "$out/replay"
