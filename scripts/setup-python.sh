#!/usr/bin/env bash
# Make (or reuse) the training side's Python environment; print its folder.
#
# The environment lives outside the checkout, in $STATEDRIVE_CACHE (default
# ~/.cache/statedrive), keyed by the hash of export/constraints.txt, so that
# reruns and fresh clones on the same machine reuse the 5 GB torch install.
# The package itself is (re)installed editable from *this* checkout each time.
set -euo pipefail
root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cache=${STATEDRIVE_CACHE:-$HOME/.cache/statedrive}
lock=$root/export/constraints.txt
key=$(sha256sum "$lock" | cut -c1-12)
venv=$cache/venv-$key

if ! command -v python3 >/dev/null 2>&1; then
  echo "setup-python: python3 not found; install it (apt-get install python3 python3-venv)" >&2
  exit 1
fi
if [ ! -f "$venv/.complete" ]; then
  echo "setup-python: creating $venv (torch and friends, a few minutes the first time)" >&2
  rm -rf "$venv"
  mkdir -p "$cache"
  python3 -m venv "$venv" >&2
  "$venv/bin/pip" install -q --disable-pip-version-check -r "$lock" >&2
  touch "$venv/.complete"
fi
# Test-only layers on top, each keyed by its own file's hash, so that adding
# one does not rebuild the torch install: export/constraints-can.txt (the CAN
# reference tools, opendbc), export/constraints-schema.txt (jsonschema).
for layer in "$root"/export/constraints-*.txt; do
  name=$(basename "$layer" .txt)
  key=$(sha256sum "$layer" | cut -c1-12)
  if [ ! -f "$venv/.complete-${name#constraints-}-$key" ]; then
    echo "setup-python: installing $(basename "$layer") into $venv" >&2
    "$venv/bin/pip" install -q --disable-pip-version-check -c "$lock" -r "$layer" >&2
    touch "$venv/.complete-${name#constraints-}-$key"
  fi
done
"$venv/bin/pip" install -q --disable-pip-version-check --no-deps --no-build-isolation -e "$root/export" >&2
echo "$venv"
