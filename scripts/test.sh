#!/usr/bin/env bash
# Every test of statedrive, on a fresh machine or a warm one: the README's test command.
#
# Installs what the tests need (the Python environment, see setup-python.sh),
# builds the runtime, then runs the training side's pytest suite (with
# Debian's chromium, installed with apt when missing, for the explanation
# report's browser test) and a tiny
# training run end to end (scripts/train-tiny.sh) and a tiny closed-loop
# benchmark on its bundle (scripts/benchmark.sh), the
# cross-checks of the CAN codec against cantools (tests/test_cantools.py)
# and against real vehicles' DBCs, checksums and logs from opendbc and
# python-can (tests/test_opendbc.py),
# the Rust workspace's tests, including those that call the exporter, and
# the hardware-in-the-loop scenarios on vcan in a qemu guest (tests/hil/,
# installing qemu and the guest's packages with apt when missing), and the
# runtime's and can-dbc's suites cross-compiled for aarch64 and run under
# qemu-user (scripts/cross.sh test, installing the pinned cross toolchain
# with apt when missing; STATEDRIVE_SKIP_CROSS=1 leaves it out). Cargo's target
# folder defaults to $STATEDRIVE_CACHE/target, outside the checkout, so reruns
# and fresh clones on the same machine build warm.
set -euo pipefail
root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$root"
cache=${STATEDRIVE_CACHE:-$HOME/.cache/statedrive}
export CARGO_TARGET_DIR=${CARGO_TARGET_DIR:-$cache/target}

venv=$(scripts/setup-python.sh)
export STATEDRIVE_EXPORT=$venv/bin/statedrive-export
export STATEDRIVE_PYTHON=$venv/bin/python

# The features every suite below uses, so that cargo test reuses this build;
# the training side's tests drive the world through this binary (synth).
features=statedrive/exporter-tests,statedrive/sim,statedrive/world
echo "== building the runtime (cargo build --release, with the simulator and the world: the training side's tests use it)"
cargo build --release --workspace --features "$features"
# A copy, so that the later builds with other features (the bench's, the
# HIL's) do not replace the binary the exporter's synth calls.
mkdir -p "$cache/bin"
cp "$CARGO_TARGET_DIR/release/statedrive" "$cache/bin/statedrive"
export STATEDRIVE_BIN=$cache/bin/statedrive

# The explanation report's test opens its page in a real browser: Debian's
# chromium, installed with apt when missing (as root; else the test fails
# with what to install).
if ! command -v chromium > /dev/null 2>&1 && [ "$(id -u)" = 0 ]; then
  echo "== installing Debian's chromium (the explanation report's browser test)"
  { apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends chromium; } \
    > "$cache/chromium-apt.log" 2>&1 || { tail -15 "$cache/chromium-apt.log" >&2; echo "test: apt-get could not install chromium" >&2; exit 1; }
fi
export STATEDRIVE_REQUIRE_BROWSER=1

echo "== training side and cross-language checks: pytest (export/tests, tests/)"
"$venv/bin/python" -m pytest -q export/tests tests

echo "== training end to end, tiny (scripts/train-tiny.sh: world data, two epochs on 1 and 2 processes, export, check-bundle, replay)"
OUT=$root/out/train-tiny scripts/train-tiny.sh

echo "== closed loop, tiny (scripts/benchmark.sh: the expert, a car that never moves and the tiny bundle on one route for 20 s, the tables, the plots)"
rm -rf "$root/out/closed-loop-tiny"
OUT=$root/out/closed-loop-tiny BUNDLE=$root/out/train-tiny/bundle-1 NAME=tiny ONLY=training-empty-r00 TIME_LIMIT=20 \
  scripts/benchmark.sh > /dev/null

echo "== DAgger, tiny (scripts/dagger.sh: the tiny bundle drives one route for 3 s with --record-data, a fine-tune from its checkpoint on the data and the drive)"
rm -rf "$root/out/dagger-tiny"
BUNDLE=$root/out/train-tiny/bundle-1 INIT=$root/out/train-tiny/run-1/best.pt DATA=$root/out/train-tiny/data \
  OUT=$root/out/dagger-tiny SEEDS=101 ONLY=training-empty-r00 TIME_LIMIT=3 CONFIG=export/configs/tiny.toml \
  scripts/dagger.sh

echo "== vehicle side: cargo test (workspace, release, with the exporter tests, the simulator and the world)"
cargo test --release --workspace --features "$features"

echo "== latency benchmark, tiny (scripts/bench.sh with 5 frames, 1 round, no criterion: the full one is a command, not a CI step)"
FRAMES=5 ROUNDS=1 NO_CRITERION=1 scripts/bench.sh

echo "== hardware in the loop: the runtime and the vehicle simulator on vcan (native vcan0, else a qemu guest)"
HIL_OUT=${HIL_OUT:-$root/out/hil} bash tests/hil/run.sh --install

if [ "${STATEDRIVE_SKIP_CROSS:-}" = 1 ]; then
  echo "== aarch64: skipped (STATEDRIVE_SKIP_CROSS=1)"
else
  echo "== aarch64: the vehicle binary cross-compiled, its suites under qemu-user (scripts/cross.sh test)"
  scripts/cross.sh test
fi
