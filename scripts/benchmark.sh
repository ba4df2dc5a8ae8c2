#!/usr/bin/env bash
# The closed-loop benchmark: the sanity rows (the expert, the upper bound;
# a car that never moves, the lower bound) and a bundle on one suite, then
# the tables (OUT/report.md) and, per agent, the plot of one episode of each
# outcome (success, collision, time-out: OUT/AGENT/EPISODE/plot.png).
#
#   BUNDLE      the bundle to drive (default runtime/reference, the shipped
#               model; skipped with a note when absent)
#   NAME        its name in the tables (default reference)
#   SUITE       nocrash-small (default) or nocrash
#   SEED        the suite's seed (default 1)
#   ORACLES     the sanity rows (default "expert still"; "" for none)
#   OUT         output folder (default out/closed-loop/$SUITE-seed$SEED)
#   JOBS        threads (default: the CPUs)
#   ONLY        only the episodes whose name contains this
#   TIME_LIMIT  end each episode by this many seconds (quick checks only)
#   TABLES      a block name: put the tables between the <!-- tables:NAME -->
#               markers of docs/closed-loop.md (the published
#               tables are made this way, never typed)
#
# Episodes already in OUT are not driven again: a stopped run resumes.
set -euo pipefail
root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$root"
cache=${STATEDRIVE_CACHE:-$HOME/.cache/statedrive}
export CARGO_TARGET_DIR=${CARGO_TARGET_DIR:-$cache/target}
bundle=${BUNDLE:-$root/runtime/reference}
name=${NAME:-reference}
suite=${SUITE:-nocrash-small}
seed=${SEED:-1}
oracles=${ORACLES-expert still}
out=${OUT:-$root/out/closed-loop/$suite-seed$seed}
jobs=${JOBS:-$(nproc)}
venv=$(scripts/setup-python.sh)
if [ -z "${STATEDRIVE_BIN:-}" ]; then
  cargo build --release --quiet -p statedrive --features world
  STATEDRIVE_BIN=$CARGO_TARGET_DIR/release/statedrive
fi
export STATEDRIVE_BIN
args=(--suite "$suite" --seed "$seed" --jobs "$jobs" --out "$out")
[ -z "${ONLY:-}" ] || args+=(--only "$ONLY")
[ -z "${TIME_LIMIT:-}" ] || args+=(--time-limit "$TIME_LIMIT")

start=$(date +%s)
for oracle in $oracles; do
  "$STATEDRIVE_BIN" world benchmark --oracle "$oracle" "${args[@]}" > /dev/null
done
if [ -d "$bundle" ]; then
  "$STATEDRIVE_BIN" world benchmark --bundle "$bundle" --name "$name" "${args[@]}" > /dev/null
else
  echo "benchmark: no bundle at $bundle (BUNDLE=...): the sanity rows only" >&2
fi
"$STATEDRIVE_BIN" world report --out "$out"
"$venv/bin/statedrive-export" world plot-examples "$out" > /dev/null
wall=$(( $(date +%s) - start ))
echo "benchmark: $suite seed $seed in $wall s: $out/report.md" >&2
if [ -n "${TABLES:-}" ]; then
  note="\`SUITE=$suite SEED=$seed scripts/benchmark.sh\`, $(date -u +%F), $(nproc) cores ($(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2 | xargs)), lockstep through the runtime; wall time per agent in the last table (this run: $wall s for the episodes it drove)."
  "$venv/bin/statedrive-export" world tables "$out" --into docs/closed-loop.md --block "$TABLES" --note "$note"
fi
