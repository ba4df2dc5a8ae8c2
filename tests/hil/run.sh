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
# Scenarios: nominal, speed lost, silent start, override, corrupted
# checksums and frozen counters, navigation change, killed, with the
# scripted policy (emulation cannot run the model at camera rate; see
# README.md). The verdict is read from HIL-RESULT lines, never from qemu's
# exit code.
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

# The simulator is a test tool: the vehicle binary is built without it.
cargo build --release -q -p statedrive --features sim --manifest-path "$root/Cargo.toml"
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
cfg="[memory]\\nheap_mb = 32\\n[timeouts]\\ncamera_ms = 1500\\nstale_periods = $stale_periods\\ndeadline_ms = $deadline_ms\\n"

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
  printf "$cfg" > "$work/cfg.toml"
  SD=$bin W=$work CFG=$work/cfg.toml IF=vcan0 timeout 300 sh "$root/tests/hil/scenarios.sh" > "$out/console.log" 2>&1 || true
  where="{\"mode\": \"native\", \"stale_periods\": $stale_periods, \"deadline_ms\": $deadline_ms}"
else
  guest=$("$root/tests/hil/guest.sh" $install)
  echo "hil: in a qemu guest (TCG), kernel $(cat "$guest/kernel-version")" >&2
  r=$work/root
  mkdir -p "$r"/{bin,modules,dev,proc,sys,tmp,lib64,lib/x86_64-linux-gnu,out}
  cp "$(command -v busybox)" "$r/bin/"
  for a in sh mount insmod ip sleep cat echo poweroff mkdir ls mkfifo kill wc tail rm; do ln -sf busybox "$r/bin/$a"; done
  strip -o "$r/bin/statedrive" "$bin"
  cp "$(command -v candump)" "$r/bin/"
  # The dynamic libraries the two binaries need (no static rebuild of tract).
  for lib in $(ldd "$bin" "$(command -v candump)" | awk '$3 ~ /^\// {print $3} $1 ~ /^\/lib/ {print $1}' | sort -u); do
    mkdir -p "$r$(dirname "$lib")"; cp -L "$lib" "$r$lib"
  done
  cp "$guest"/modules/*.ko "$guest/modules/order" "$r/modules/"
  printf "$cfg" > "$r/cfg.toml"
  cp "$root/tests/hil/scenarios.sh" "$r/scenarios.sh"
  cat > "$r/init" <<'INIT'
#!/bin/sh
mount -t devtmpfs dev /dev
exec </dev/console >/dev/console 2>&1
mount -t proc proc /proc; mount -t sysfs sys /sys; mount -t tmpfs tmp /tmp
for m in $(cat /modules/order); do insmod /modules/$m.ko || echo "HIL-RESULT fail insmod $m"; done
if ip link add dev vcan0 type vcan && ip link set vcan0 up; then
  W=/tmp CFG=/cfg.toml sh /scenarios.sh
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
for name in nominal speed_lost silent_start override corrupted nav_change killed; do
  sed -n "/^HIL-CAPTURE-BEGIN $name/,/^HIL-CAPTURE-END $name/p" "$out/console.log" | sed '1d;$d' | tr -d '\r' > "$out/$name.log"
  grep "^HIL-REPORT $name " "$out/console.log" | sed "s/^HIL-REPORT $name //" | tr -d '\r' > "$out/$name.json"
done
# The figures each scenario must show, and the captures decoded on the host
# with cantools (an independent decoder).
py=$("$root/scripts/setup-python.sh")/bin/python
"$py" - "$out" "$root/can-dbc/statedrive.dbc" "$where" <<'PY'
import collections, json, sys
import cantools
out, dbc, where = sys.argv[1], sys.argv[2], json.loads(sys.argv[3])
db = cantools.database.load_file(dbc)

def capture(name):
    counts, drives = collections.Counter(), []
    for line in open(f"{out}/{name}.log"):
        stamp, _, frame = line.split()
        ident, data = frame.split("#")
        msg = db.get_message_by_frame_id(int(ident, 16))
        v = msg.decode(bytes.fromhex(data))
        counts[msg.name] += 1
        if msg.name == "DRIVE_COMMAND":
            drives.append((float(stamp.strip("()")), v))
    return counts, drives

problems, report = [], {}
WATCH_S = 6.0  # the watched scenarios change their input at 6 s
# The design's delays, from the DBC cycle times and the config: a message is
# stale after stale_periods cycle times; a tick every 100 ms (10 fps); the
# next drive-command slot within 50 ms.
SPEED_TIMEOUT_MS = 10 * where["stale_periods"]  # VEHICLE_SPEED every 10 ms
TICK_MS, TX_MS = 100, 50
# Scheduling allowance on top of the design's delay. In the guest: TCG stalls
# of up to ~160 ms past a TX slot were measured (drive periods up to 208 ms),
# and an override answered 249 ms after the change against 170 by design;
# 250 ms covers the worst stall seen with margin. Natively: 50 ms.
TCG_MS = 250 if where["mode"] == "guest" else 50
BOUNDS = {
    # speed timeout, then the next tick, then the next TX slot
    "speed_lost": SPEED_TIMEOUT_MS + TICK_MS + TX_MS,
    # the next DRIVER_OVERRIDES frame (20 ms), the next tick, the next slot
    "override": 20 + TICK_MS + TX_MS,
    # the next NAV_COMMAND frame (100 ms), the next tick, the next slot
    "nav_change": 100 + TICK_MS + TX_MS,
}


def delay_ms(r, scenario, key, name, missing):
    """Delay from the change at WATCH_S to the simulator's `key` event,
    checked against the scenario's design bound plus the TCG allowance. A
    watched scenario must have been engaged before the change."""
    if r.get("engaged_before_watch") is not True:
        problems.append(f"{scenario}: not engaged before the change at {WATCH_S} s (engaged_before_watch = {r.get('engaged_before_watch')})")
    if r[key] is None:
        problems.append(missing)
        return None
    ms = r[name] = round((r[key] - WATCH_S) * 1e3, 1)
    bound = BOUNDS[scenario] + TCG_MS
    if ms > bound:
        problems.append(f"{name}: {ms} ms (> {BOUNDS[scenario]} + {TCG_MS})")
    return ms

for name in ("nominal", "speed_lost", "silent_start", "override", "corrupted", "nav_change", "killed"):
    try:
        r = json.load(open(f"{out}/{name}.json"))
    except (OSError, json.JSONDecodeError):
        problems.append(f"{name}: no report")
        continue
    counts, drives = capture(name)
    for t, v in drives:
        if not (-1 <= v["STEER"] <= 1 and 0 <= v["THROTTLE"] <= 1 and 0 <= v["BRAKE"] <= 1):
            problems.append(f"{name}: drive command out of limits at {t}")
        if v["ENGAGED"] == 0 and v["THROTTLE"] > 0:
            problems.append(f"{name}: throttle while disengaged at {t}")
    if r["bad_checksums"] or r["counter_errors"]:
        problems.append(f"{name}: {r['bad_checksums']} bad checksums, {r['counter_errors']} counter errors")
    r["capture_by_message"] = dict(counts)
    report[name] = r
    engaged = [t for t, v in drives if v["ENGAGED"] == 1]
    if name == "nominal":
        p = r["drive_period_ms"]
        if p["median"] is None or not 45 <= p["median"] <= 55:
            problems.append(f"nominal: drive period median {p['median']} ms, configured 50")
        print(f"hil nominal: {r['drive_frames']} drive commands, period median {p['median']:.1f} ms, worst {p['worst']:.1f} ms, jitter {p['jitter']:.1f} ms")
    elif name == "speed_lost":
        ms = delay_ms(r, name, "first_brake_after_s", "last_speed_to_first_brake_ms", "speed_lost: no braking command after the speed stopped")
        if ms is not None:
            print(f"hil speed_lost: first braking command {ms} ms after the last speed frame (speed timeout {SPEED_TIMEOUT_MS} ms, bound {BOUNDS[name]} + {TCG_MS} ms)")
        if r["throttle_after_brake"]:
            problems.append(f"speed_lost: throttle sent after the first braking command ({r['throttle_after_brake']} frames)")
        print(f"hil speed_lost: {r['throttle_after_brake']} throttle commands after the first braking command")
    elif name == "silent_start":
        if engaged:
            problems.append(f"silent_start: the runtime engaged ({len(engaged)} frames)")
        print(f"hil silent_start: never engaged over {len(drives)} drive commands")
    elif name == "override":
        ms = delay_ms(r, name, "first_brake_after_s", "override_to_disengaged_ms", "override: no disengaged command after the override")
        if ms is not None:
            print(f"hil override: disengaged on the bus {ms} ms after the override (bound {BOUNDS[name]} + {TCG_MS} ms); final guard state {r['guard_state']} (0 = disengaged)")
        if r["guard_state"] != 0:
            problems.append(f"override: guard state {r['guard_state']} after the override, expected 0 (disengaged)")
    elif name == "corrupted":
        print(f"hil corrupted: final guard state {r['guard_state']} (2 soft disable, 3 fault): rejected frames moved the guard")
        if r["guard_state"] not in (2, 3):
            problems.append(f"corrupted: guard state {r['guard_state']}: bad checksums and frozen counters did not move the guard")
    elif name == "nav_change":
        ms = delay_ms(r, name, "first_steer_change_after_s", "nav_change_to_new_branch_ms", "nav_change: the left branch's steer never showed after the navigation change")
        if ms is not None:
            print(f"hil nav_change: the new branch's steer on the bus {ms} ms after the change (bound {BOUNDS[name]} + {TCG_MS} ms)")
    elif name == "killed":
        lost, last = r["heartbeat_lost_at_s"], r["last_status_s"]
        if lost is None:
            problems.append("killed: the simulator never saw the heartbeat stop")
        else:
            print(f"hil killed: heartbeat lost {1e3 * (lost - last):.0f} ms after the last one (timeout 500 ms)")
report_file = {
    "where": where,
    "camera_fps": 10,
    "design_bounds_ms": BOUNDS,
    "scheduling_allowance_ms": TCG_MS,
    "policy": "scripted:0.3 (emulation cannot run the model at camera rate)",
    "scenarios": report,
}
json.dump(report_file, open(f"{out}/hil-report.json", "w"), indent=2)
if problems:
    sys.exit("hil: " + "; ".join(problems))
PY
echo "$out"
