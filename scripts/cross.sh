#!/usr/bin/env bash
# The vehicle binary, cross-compiled, and its tests under qemu-user.
#
#   scripts/cross.sh [build|test] [--target aarch64|armv7] [--no-install]
#
# build (the default): installs the cross toolchain when it is missing, then
#   builds the release `statedrive` for the target and writes a stripped copy
#   to out/cross/<triple>/statedrive (its size is printed).
# test: build, then run the runtime's and can-dbc's test suites for the
#   target under qemu-user (parity against onnxruntime included: the Python
#   exporter and onnxruntime run on the host, the runtime under emulation),
#   then write the tract kernels the binary selects to
#   out/cross/<triple>/kernels.txt.
#
# The toolchain (docs/environment.md): rustup cannot add targets here, so the
# compiler is Debian bookworm's rustc-web 1.96.0 with the target's standard
# library (libstd-rust-web-dev:<arch>), all pinned to one Debian version
# ($RUST_DEB, below; a mismatch gives E0514), linked into rustup as the
# toolchain `debian-web`; the linker is Debian's cross gcc; the runner is
# qemu-user-static with a Cortex-A72 CPU (-cpu cortex-a72: the NEON kernels a
# vehicle computer runs; qemu's default CPU makes tract pick SVE). Never pass
# qemu `-L /usr/<triple>`: the cross loader then mixes with the multiarch
# libc and threads hang. Every step checks before it acts, so a rerun does
# nothing it does not need to. --no-install turns a missing package into an
# error that names it and the command that installs it.
#
# The cargo target folder is $STATEDRIVE_CACHE/target-cross, outside the
# checkout (and apart from the host's: another compiler), so reruns are warm.
set -euo pipefail
root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$root"
cache=${STATEDRIVE_CACHE:-$HOME/.cache/statedrive}

# The pinned Rust toolchain: Debian's rustc-web, cargo-web and standard
# libraries. A security update of the same 1.96.0 (a newer "~deb12uN") is
# accepted with a note when the pinned revision has left the archive;
# another upstream version is refused.
RUST_UPSTREAM=1.96.0
RUST_DEB=${STATEDRIVE_RUST_DEB:-1.96.0+dfsg1-1~deb12u2}

action=build
target=aarch64
install=1
while [ $# -gt 0 ]; do
  case $1 in
    build|test) action=$1 ;;
    --target) target=${2:?--target needs aarch64 or armv7}; shift ;;
    --target=*) target=${1#--target=} ;;
    --no-install) install= ;;
    -h|--help) sed -n '2,13p' "$0"; exit 0 ;;
    *) echo "cross: unknown argument '$1' (expected build, test, --target aarch64|armv7, --no-install)" >&2; exit 2 ;;
  esac
  shift
done

case $target in
  aarch64)
    triple=aarch64-unknown-linux-gnu; debarch=arm64; gnu=aarch64-linux-gnu
    qemu=qemu-aarch64-static; cpu=cortex-a72 ;;
  armv7)
    triple=armv7-unknown-linux-gnueabihf; debarch=armhf; gnu=arm-linux-gnueabihf
    qemu=qemu-arm-static; cpu=cortex-a15
    # tract's NEON kernels on armv7 are opt-in (docs/environment.md).
    export TRACT_CPU_ARM32_NEON=true ;;
  *) echo "cross: unknown target '$target' (expected aarch64 or armv7)" >&2; exit 2 ;;
esac
cross_pkgs=("gcc-$gnu" "libc6-dev-$debarch-cross" qemu-user-static)
rust_pkgs=(rustc-web cargo-web libstd-rust-web-dev "libstd-rust-web-dev:$debarch")

say() { echo "cross: $*" >&2; }
die() { echo "cross: $*" >&2; exit 1; }
installed() { dpkg-query -W -f='${Version}' "$1" 2>/dev/null || true; }

# Which Debian version of the Rust packages to use: the pinned one if it is
# installed or installable, else a security revision of the same upstream.
rust_version() {
  local have
  have=$(installed rustc-web)
  if [ -n "$have" ] && [ "${have%%+*}" = "$RUST_UPSTREAM" ]; then echo "$have"; return; fi
  local avail
  avail=$(apt-cache madison rustc-web 2>/dev/null | awk '{print $3}')
  if grep -qxF "$RUST_DEB" <<<"$avail"; then echo "$RUST_DEB"; return; fi
  local same
  same=$(grep "^$RUST_UPSTREAM+" <<<"$avail" | head -1 || true)
  if [ -n "$same" ]; then
    say "note: rustc-web $RUST_DEB is no longer in the archive; using $same (the same Rust $RUST_UPSTREAM)"
    echo "$same"; return
  fi
  die "rustc-web $RUST_UPSTREAM is not available from apt (found: ${avail:-nothing}; is bookworm-security in the sources, and apt-get update run?)"
}

missing_pkgs() {
  local ver=$1 p
  # With two architectures installed, a bare name lists both versions:
  # always ask for one architecture.
  for p in "${rust_pkgs[@]}"; do
    [[ $p == *:* ]] || p=$p:$(dpkg --print-architecture)
    [ "$(installed "$p")" = "$ver" ] || echo "$p=$ver"
  done
  for p in "${cross_pkgs[@]}"; do
    [ -n "$(installed "$p")" ] || echo "$p"
  done
}

ensure_toolchain() {
  command -v dpkg-query >/dev/null || die "this script needs a Debian (bookworm) machine: dpkg-query not found"
  local foreign=
  dpkg --print-foreign-architectures | grep -qx "$debarch" || foreign=1
  local ver missing
  if [ -n "$foreign" ]; then
    [ -n "$install" ] && [ "$(id -u)" = 0 ] || die "the $debarch architecture is not enabled: run 'dpkg --add-architecture $debarch && apt-get update' as root, or rerun this script as root without --no-install"
    say "enabling the $debarch architecture for its standard library"
    dpkg --add-architecture "$debarch"
    apt-get update -qq
  fi
  ver=$(rust_version)
  mapfile -t missing < <(missing_pkgs "$ver")
  if [ "${#missing[@]}" -gt 0 ]; then
    if [ -z "$install" ] || [ "$(id -u)" != 0 ]; then
      die "missing ${missing[*]}: install them with 'apt-get install --no-install-recommends ${missing[*]}' as root (or rerun this script as root without --no-install)"
    fi
    say "installing ${missing[*]} (apt log: $cache/cross-apt.log)"
    mkdir -p "$cache"
    { apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "${missing[@]}"; } \
      > "$cache/cross-apt.log" 2>&1 || { tail -15 "$cache/cross-apt.log" >&2; die "apt-get could not install ${missing[*]} (see $cache/cross-apt.log)"; }
  fi
  command -v rustup >/dev/null || die "rustup not found: the toolchain is linked into rustup as 'debian-web'"
  if ! rustup toolchain list | grep -q '^debian-web'; then
    say "linking Debian's compiler into rustup as 'debian-web'"
    rustup toolchain link debian-web /usr
  fi
  local rv
  rv=$(rustc +debian-web --version 2>/dev/null) || die "'rustc +debian-web' does not run: relink with 'rustup toolchain uninstall debian-web && rustup toolchain link debian-web /usr'"
  [[ $rv == "rustc $RUST_UPSTREAM"* ]] || die "'rustc +debian-web' is '$rv', expected $RUST_UPSTREAM"
  for t in "$gnu-gcc" "$gnu-strip" "$gnu-objdump" "$qemu"; do
    command -v "$t" >/dev/null || die "$t not found after installing ${cross_pkgs[*]}"
  done
  say "toolchain: $rv (Debian $ver), $("$gnu-gcc" --version | head -1), $("$qemu" --version | head -1)"
}

ensure_toolchain

export CARGO_TARGET_DIR=$cache/target-cross
tvar=$(tr 'a-z-' 'A-Z_' <<<"$triple")
export "CC_${triple//-/_}=$gnu-gcc"
export "CARGO_TARGET_${tvar}_LINKER=$gnu-gcc"
export "CARGO_TARGET_${tvar}_RUNNER=$qemu -cpu $cpu"
outdir=$root/out/cross/$triple
mkdir -p "$outdir"

t0=$(date +%s)
bin=$CARGO_TARGET_DIR/$triple/release/statedrive
# The vehicle binary: default features (no simulator, no test features).
say "building statedrive for $triple (release; target folder $CARGO_TARGET_DIR)"
cargo +debian-web build --release --locked --target "$triple" -p statedrive
"$gnu-strip" -o "$outdir/statedrive" "$bin"
if [ "$action" = test ]; then
  # The tests build the crate again with the simulator and the exporter
  # tests (tract and the other dependencies are shared); cargo puts that
  # binary in place for the tests that start it.
  say "building the tests for $triple"
  cargo +debian-web test --release --locked --target "$triple" --no-run \
    -p statedrive -p statedrive-can --features statedrive/exporter-tests,statedrive/sim
fi
glibc=$("$gnu-objdump" -T "$outdir/statedrive" | grep -o 'GLIBC_[0-9.]*' | sort -uV | tail -1)
say "built in $(( $(date +%s) - t0 )) s: $outdir/statedrive, $(stat -c %s "$outdir/statedrive") bytes stripped, needs ${glibc/_/ } or later on the target"

if [ "$action" = test ]; then
  venv=$(scripts/setup-python.sh)
  export STATEDRIVE_EXPORT=$venv/bin/statedrive-export
  export STATEDRIVE_PYTHON=$venv/bin/python
  # Tests that start the binary start it through the same emulator.
  export STATEDRIVE_TEST_RUNNER="$qemu -cpu $cpu"
  t1=$(date +%s)
  say "testing statedrive and statedrive-can for $triple under $qemu -cpu $cpu"
  # --show-output: the figures the tests print (parity, allocations, heap).
  cargo +debian-web test --release --locked --target "$triple" \
    -p statedrive -p statedrive-can --features statedrive/exporter-tests,statedrive/sim -- --show-output
  say "tests for $triple passed in $(( $(date +%s) - t1 )) s"
  # The vehicle binary carries only what drives a vehicle.
  if $qemu -cpu $cpu "$outdir/statedrive" sim --help >/dev/null 2>&1; then
    echo "cross: $outdir/statedrive has the simulator (the sim feature leaked into the vehicle build)" >&2
    exit 1
  fi
  say "the vehicle binary has no simulator: 'statedrive sim' is refused"
  bundle=$outdir/bundle
  [ -f "$bundle/manifest.json" ] || "$STATEDRIVE_EXPORT" init --seed 0 --out "$bundle" >/dev/null
  # Under qemu-user tract reads the host's /proc/cpuinfo, so it cannot tell
  # the core: the report is given as detected, then per core kind forced
  # with tract's knob (aarch64: which cores have tuned kernels).
  kinds=(detected)
  [ "$target" = aarch64 ] && kinds+=(a53 a55 a72 neoverse)
  : > "$outdir/kernels.txt"
  for kind in "${kinds[@]}"; do
    echo "== CPU kind: $kind" >> "$outdir/kernels.txt"
    if [ "$kind" = detected ]; then
      $qemu -cpu $cpu "$outdir/statedrive" check-bundle "$bundle" --kernels >> "$outdir/kernels.txt" 2>&1
    else
      TRACT_CPU_AARCH64_KIND=$kind $qemu -cpu $cpu "$outdir/statedrive" check-bundle "$bundle" --kernels >> "$outdir/kernels.txt" 2>&1
    fi
  done
  grep -E "^== CPU kind|^tract kernels|matmul" "$outdir/kernels.txt" >&2
fi
