#!/usr/bin/env bash
# The main job on a fresh machine: make a model bundle, generate a drive,
# replay it through the vehicle runtime (CAN RX path, control core, guard,
# CAN TX path into a candump log: the file backend), show the summary.
#
# Outputs go to $OUT (default ./out): bundle/ (seed 0), episode/ (a
# generated 800x600 CARLA100-format drive of $FRAMES frames, default 200),
# replay/ (can.log, telemetry.jsonl, summary.txt).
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
rm -rf "$out/episode" "$out/replay"
statedrive-export synth --out "$out/episode" --frames "$frames" --seed 0
echo "== replaying the drive through the runtime (file CAN backend)"
"$statedrive" replay --bundle "$out/bundle" --episode "$out/episode" --out "$out/replay"
