#!/usr/bin/env bash
# The closed-loop benchmark: the sanity rows (the expert, the upper bound;
# a car that never moves, the lower bound) and a bundle on one suite, then
# the tables (OUT/report.md) and, per agent, the plot of one episode of each
# outcome (success, collision, time-out: OUT/AGENT/EPISODE/plot.png).
#
#   BUNDLE      the bundle to drive (default out/reference/bundle; skipped
#               with a note when absent)
#   NAME        its name in the tables (default reference)
#   SUITE       nocrash-small (default) or nocrash
#   OUT         output folder (default out/closed-loop/$SUITE)
#   JOBS        threads (default: the CPUs)
#   ONLY        only the episodes whose name contains this
#   TIME_LIMIT  end each episode by this many seconds (quick checks only)
#
# Episodes already in OUT are not driven again: a stopped run resumes.
set -euo pipefail
root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$root"
cache=${STATEDRIVE_CACHE:-$HOME/.cache/statedrive}
export CARGO_TARGET_DIR=${CARGO_TARGET_DIR:-$cache/target}
bundle=${BUNDLE:-$root/out/reference/bundle}
name=${NAME:-reference}
suite=${SUITE:-nocrash-small}
out=${OUT:-$root/out/closed-loop/$suite}
jobs=${JOBS:-$(nproc)}
venv=$(scripts/setup-python.sh)
if [ -z "${STATEDRIVE_BIN:-}" ]; then
  cargo build --release --quiet -p statedrive --features world
  STATEDRIVE_BIN=$CARGO_TARGET_DIR/release/statedrive
fi
export STATEDRIVE_BIN
args=(--suite "$suite" --jobs "$jobs" --out "$out")
[ -z "${ONLY:-}" ] || args+=(--only "$ONLY")
[ -z "${TIME_LIMIT:-}" ] || args+=(--time-limit "$TIME_LIMIT")

start=$(date +%s)
"$STATEDRIVE_BIN" world benchmark --oracle expert "${args[@]}" > /dev/null
"$STATEDRIVE_BIN" world benchmark --oracle still "${args[@]}" > /dev/null
if [ -d "$bundle" ]; then
  "$STATEDRIVE_BIN" world benchmark --bundle "$bundle" --name "$name" "${args[@]}" > /dev/null
else
  echo "benchmark: no bundle at $bundle (BUNDLE=...): the sanity rows only" >&2
fi
"$STATEDRIVE_BIN" world report --out "$out"

# One episode of each outcome per agent, plotted.
"$venv/bin/python" - "$out" <<'EOF' | while read -r episode; do "$venv/bin/statedrive-export" world plot "$episode" > /dev/null; echo "benchmark: plotted $episode/plot.png" >&2; done
import json, sys
from pathlib import Path
for agent in sorted(p for p in Path(sys.argv[1]).iterdir() if p.is_dir()):
    seen = set()
    for f in sorted(agent.glob("*/score.json")):
        outcome = json.loads(f.read_text())["score"]["outcome"]
        if outcome not in seen:
            seen.add(outcome)
            print(f.parent)
EOF
echo "benchmark: $suite in $(( $(date +%s) - start )) s: $out/report.md" >&2
