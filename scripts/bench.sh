#!/usr/bin/env bash
# Latency benchmarks, side by side in one run:
#
#   1. the same bundle timed under onnxruntime (1 thread, all graph
#      optimisations) and under the runtime (tract), alternating in rounds,
#      with p50, p99 and the ratio per part; then the runtime again with
#      each of statedrive's own ops alone (`statedrive bench --ops`: none,
#      elu, softmax, conv, linear, attention; the default plan has all), in the same rounds; then
#      both engines at THREADS intra-op threads (tract's `--threads`, not
#      pinned; onnxruntime's intra_op_num_threads), in the same rounds;
#      Before the rounds, the core's peak (`statedrive bench --peak`), and
#      after the table where each part sits against it (GFLOP/s);
#   2. the profile: every part's slowest nodes of tract's optimised plan,
#      with the shares of matmul, packing and the rest (`statedrive bench
#      --profile`), then onnxruntime's (`statedrive-export bench --profile`);
#   3. the criterion benches per stage of the tick (skip with NO_CRITERION=1).
#
# Both engines' runs are one process each; tract's runs on the fixed heap
# `statedrive run` uses (256 MiB, `--heap-mb`).
#
# FRAMES (default 300) frames per engine per round, ROUNDS (default 3);
# OPS (default "none elu softmax conv linear attention") the op variants, "" for none; THREADS
# (default 2) the thread count compared with one, "" to skip.
set -euo pipefail
root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$root"
cache=${STATEDRIVE_CACHE:-$HOME/.cache/statedrive}
export CARGO_TARGET_DIR=${CARGO_TARGET_DIR:-$cache/target}
frames=${FRAMES:-300}
rounds=${ROUNDS:-3}
ops=${OPS-none elu softmax conv linear attention}
threads=${THREADS-2}

venv=$(scripts/setup-python.sh)
export STATEDRIVE_EXPORT=$venv/bin/statedrive-export
# With the world, which renders the input frame (statedrive-export synth);
# the policy's path is the vehicle binary's.
cargo build --release --quiet -p statedrive --features world
statedrive=$CARGO_TARGET_DIR/release/statedrive
export STATEDRIVE_BIN=$statedrive

work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
"$STATEDRIVE_EXPORT" init --seed 0 --out "$work/bundle" >/dev/null
"$STATEDRIVE_EXPORT" synth --out "$work/episode" --frames 2 --seed 0 >/dev/null
image=$work/episode/CentralRGB_00001.png

"$statedrive" bench --peak > "$work/peak.json"
for r in $(seq 1 "$rounds"); do
  "$STATEDRIVE_EXPORT" bench --bundle "$work/bundle" --image "$image" --frames "$frames" > "$work/ort-$r.json"
  "$statedrive" bench --bundle "$work/bundle" --image "$image" --frames "$frames" > "$work/tract-$r.json"
  for o in $ops; do
    "$statedrive" bench --bundle "$work/bundle" --image "$image" --frames "$frames" --ops "$o" > "$work/tract-ops-$o-$r.json"
  done
  [ -z "$ops" ] || cp "$work/tract-$r.json" "$work/tract-ops-all-$r.json"
  if [ -n "$threads" ]; then
    "$STATEDRIVE_EXPORT" bench --bundle "$work/bundle" --image "$image" --frames "$frames" --threads "$threads" > "$work/ort-t$threads-$r.json"
    "$statedrive" bench --bundle "$work/bundle" --image "$image" --frames "$frames" --threads "$threads" > "$work/tract-t$threads-$r.json"
  fi
done

echo "== one command's pipeline, batch 1, one thread; $rounds rounds x $frames frames per engine, alternating"
# shellcheck disable=SC2086 # one argument per variant
"$venv/bin/python" -m statedrive_export.benchtable "$work" "$rounds" $ops ${ops:+all} ${threads:+--threads "$threads"} --peak "$work/peak.json"

echo "== where tract's time goes: statedrive bench --profile (median per node over $frames frames, the 8 slowest of each part)"
"$statedrive" bench --bundle "$work/bundle" --image "$image" --frames "$frames" --profile --top 8

echo "== and onnxruntime's: statedrive-export bench --profile (its own per-node profiler, which adds a few µs per node)"
"$STATEDRIVE_EXPORT" bench --bundle "$work/bundle" --image "$image" --frames "$frames" --profile --top 8

if [ -z "${NO_CRITERION:-}" ]; then
  echo "== criterion benches (benches/policy.rs)"
  STATEDRIVE_BUNDLE=$work/bundle cargo bench -p statedrive --bench policy -- --noplot
fi
