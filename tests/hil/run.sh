#!/usr/bin/env bash
# Hardware-in-the-loop over vcan: the runtime (`statedrive run`) and the
# vehicle simulator (`statedrive sim`) exchange real CAN frames through the
# kernel's vcan driver, in the scenarios of scenarios.sh. Natively where
# `vcan0` exists or can be created (`ip link add dev vcan0 type vcan`),
# otherwise inside a small Linux guest under qemu (guest.sh: this machine's
# kernel has no CAN). HIL_MODE=native or HIL_MODE=guest forces one; a forced
# mode that cannot set up its bus fails and says what is missing.
#
# Prints the output folder ($HIL_OUT, default out/hil): hil-report.json, one
# candump capture per scenario (`candump -L`, decoded on the host with
# cantools), the console log of the run. `--install` installs missing apt
# packages (can-utils natively; the guest's set otherwise).
#
# Scenarios (scenarios.txt): nominal, speed lost, silent start, override,
# corrupted checksums and frozen counters, navigation change, killed, the
# engage and cancel buttons (the runtime started without --engage), the
# world's ego car as the vehicle (the closed loop's live mode), a V4L2
# camera (the kernel's vivid test driver, in the guest) instead of the
# simulator's frames, with
# the scripted policy (emulation cannot run the model at camera rate; see
# docs/hil.md). The run's end is read from HIL-RESULT lines, never from
# qemu's exit code; the verdict is verdict.py's.
set -euo pipefail
root=$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)
cache=${STATEDRIVE_CACHE:-$HOME/.cache/statedrive}
export CARGO_TARGET_DIR=${CARGO_TARGET_DIR:-$cache/target}
out=${HIL_OUT:-$root/out/hil}
mode=${HIL_MODE:-auto}
install=${1:-}

# vcan0 on this kernel: present, or created now (then removed at exit).
created_vcan=
native_bus() {
  if ip link show vcan0 >/dev/null 2>&1; then
    ip link set vcan0 up 2>/dev/null || true
    ip link show vcan0 | grep -q UP
    return
  fi
  modprobe vcan 2>/dev/null || true
  ip link add dev vcan0 type vcan 2>/dev/null || return 1
  created_vcan=1
  ip link set vcan0 mtu 72
  ip link set vcan0 up
}
case $mode in
  auto) if native_bus; then mode=native; else mode=guest; fi ;;
  native)
    native_bus || {
      echo "hil: HIL_MODE=native but vcan0 does not exist and cannot be created: 'ip link add dev vcan0 type vcan' failed (this kernel needs the vcan module, CONFIG_CAN_VCAN, and the command needs root or CAP_NET_ADMIN); or use HIL_MODE=guest" >&2
      exit 1
    } ;;
  guest) ;;
  *) echo "hil: HIL_MODE=$mode: expected auto, native or guest" >&2; exit 1 ;;
esac

# The simulator and the world are test tools: the vehicle binary is built
# without them.
cargo build --release -q -p statedrive --features sim,world --manifest-path "$root/Cargo.toml"
bin=$CARGO_TARGET_DIR/release/statedrive
rm -rf "$out"; mkdir -p "$out"
work=$(mktemp -d)
trap 'rm -rf "$work"; [ -z "$created_vcan" ] || ip link del vcan0 2>/dev/null || true' EXIT
# The runtime's config for the scenarios. In the guest, TCG stalls the
# whole guest for up to ~180 ms at times (drive periods that long were
# measured), longer than the 100 ms speed timeout, which then soft-disables
# the runtime in any scenario: there the CAN timeouts are 30 cycle times
# (speed 300 ms) instead of 10 and the tick deadline 300 ms instead of 100,
# and the checks below use those timeouts.
if [ "$mode" = guest ]; then stale_periods=30 deadline_ms=300; else stale_periods=10 deadline_ms=100; fi
cfg_file=$work/cfg.toml
printf '[memory]\nheap_mb = 32\n[timeouts]\ncamera_ms = 1500\nstale_periods = %s\ndeadline_ms = %s\n' \
  "$stale_periods" "$deadline_ms" > "$cfg_file"

if [ "$mode" = native ]; then
  if ! command -v candump >/dev/null 2>&1; then
    if [ "$install" = --install ]; then
      apt-get update -qq
      DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends can-utils >&2
    else
      echo "hil: missing candump: run tests/hil/run.sh --install (apt: can-utils)" >&2
      exit 1
    fi
  fi
  echo "hil: native, on this kernel's vcan0" >&2
  SD=$bin W=$work CFG=$cfg_file IF=vcan0 LIST=$root/tests/hil/scenarios.txt FILES=$root/can-dbc \
    timeout 300 sh "$root/tests/hil/scenarios.sh" > "$out/console.log" 2>&1 || true
  where="{\"mode\": \"native\", \"stale_periods\": $stale_periods, \"deadline_ms\": $deadline_ms}"
else
  guest=$("$root/tests/hil/guest.sh" $install)
  echo "hil: in a qemu guest (TCG), kernel $(cat "$guest/kernel-version")" >&2
  r=$work/root
  mkdir -p "$r"/{bin,modules,dev,proc,sys,tmp,lib64,lib/x86_64-linux-gnu,out}
  cp "$(command -v busybox)" "$r/bin/"
  for a in sh mount insmod ip sleep cat echo poweroff mkdir ls mkfifo kill wc tail rm grep sed tr; do ln -sf busybox "$r/bin/$a"; done
  strip -o "$r/bin/statedrive" "$bin"
  cp "$(command -v candump)" "$r/bin/"
  # The dynamic libraries the two binaries need (no static rebuild of tract).
  for lib in $(ldd "$bin" "$(command -v candump)" | awk '$3 ~ /^\// {print $3} $1 ~ /^\/lib/ {print $1}' | sort -u); do
    mkdir -p "$r$(dirname "$lib")"; cp -L "$lib" "$r$lib"
  done
  cp "$guest"/modules/*.ko "$guest/modules/order" "$r/modules/"
  cp "$cfg_file" "$r/cfg.toml"
  cp "$root/tests/hil/scenarios.sh" "$root/tests/hil/scenarios.txt" "$r/"
  # The DBCs and mappings scenarios name (`--dbc`, `--mapping`).
  mkdir -p "$r/files/mappings"
  cp "$root"/can-dbc/*.dbc "$r/files/"
  cp "$root"/can-dbc/mappings/*.toml "$r/files/mappings/"
  cat > "$r/init" <<'INIT'
#!/bin/sh
mount -t devtmpfs dev /dev
exec </dev/console >/dev/console 2>&1
mount -t proc proc /proc; mount -t sysfs sys /sys; mount -t tmpfs tmp /tmp
# vivid: one driver instance with only a video capture node and one
# webcam input (75 % colour bars), no injected errors.
for m in $(cat /modules/order); do
  case $m in vivid) args="n_devs=1 node_types=0x1 num_inputs=1 input_types=0x0 no_error_inj=1" ;; *) args= ;; esac
  insmod /modules/$m.ko $args || echo "HIL-RESULT fail insmod $m"
done
if ip link add dev vcan0 type vcan && ip link set vcan0 mtu 72 && ip link set vcan0 up; then
  W=/tmp CFG=/cfg.toml LIST=/scenarios.txt FILES=/files sh /scenarios.sh
else
  echo "HIL-RESULT fail vcan0"
fi
poweroff -f
INIT
  chmod +x "$r/init"
  (cd "$r" && find . | cpio -o -H newc 2>/dev/null | gzip -1 > "$work/initrd.gz")
  timeout 300 qemu-system-x86_64 -accel tcg -cpu max -m 1024 -smp 2 -nodefaults -no-user-config \
    -display none -serial stdio -no-reboot -kernel "$guest/vmlinux" -initrd "$work/initrd.gz" \
    -append "console=ttyS0 quiet panic=-1" > "$out/console.log" 2>&1 || true
  where="{\"mode\": \"guest\", \"accel\": \"tcg\", \"cpu\": \"max\", \"vcpus\": 2, \"stale_periods\": $stale_periods, \"deadline_ms\": $deadline_ms}"
fi
grep -q "^HIL-RESULT done" "$out/console.log" || { echo "hil: the $mode run gave no result line (see $out/console.log)" >&2; exit 1; }
if grep -q "^HIL-RESULT fail" "$out/console.log"; then grep "^HIL-RESULT fail" "$out/console.log" >&2; exit 1; fi
# One capture and one simulator report per scenario of the list.
for name in $(awk '$1 == "scenario" {print $2}' "$root/tests/hil/scenarios.txt"); do
  sed -n "/^HIL-CAPTURE-BEGIN $name/,/^HIL-CAPTURE-END $name/p" "$out/console.log" | sed '1d;$d' | tr -d '\r' > "$out/$name.log"
  grep "^HIL-REPORT $name " "$out/console.log" | sed "s/^HIL-REPORT $name //" | tr -d '\r' > "$out/$name.json"
  # A camera scenario's probes (`FORMAT JSON` per line) and runtime lines.
  grep "^HIL-PROBE $name " "$out/console.log" | sed "s/^HIL-PROBE $name //" | tr -d '\r' > "$out/$name.probes" || true
  grep "^HIL-RUNLINE $name " "$out/console.log" | sed "s/^HIL-RUNLINE $name //" | tr -d '\r' > "$out/$name.run" || true
done
# The verdict (tests/hil/verdict.py, tested by test_verdict.py): each
# scenario's figures against bounds from the DBC, the config and the list.
py=$("$root/scripts/setup-python.sh")/bin/python
cp "$cfg_file" "$out/runtime-config.toml"
"$py" "$root/tests/hil/verdict.py" "$out" "$root/can-dbc/statedrive.dbc" "$out/runtime-config.toml" \
  "$root/tests/hil/scenarios.txt" "$where"
echo "$out"
