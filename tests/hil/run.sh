#!/usr/bin/env bash
# Hardware-in-the-loop over vcan: the runtime (`statedrive run`) and the
# vehicle simulator (`statedrive sim`) on a real vcan bus inside a small
# Linux guest (this kernel has no CAN; see guest.sh). Prints the output
# folder ($HIL_OUT, default out/hil): hil-report.json, one candump capture
# per scenario (`candump -L`, decoded on the host with cantools), the
# guest's console log. Arguments go to guest.sh (`--install`).
#
# Scenarios: nominal, speed lost, silent start, override, corrupted
# checksums and frozen counters, navigation change, killed,
# with the scripted policy (emulation cannot run the model at camera rate; see README.md).
# The guest's verdict is read from its HIL-RESULT line, never from qemu's
# exit code.
set -euo pipefail
root=$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)
cache=${STATEDRIVE_CACHE:-$HOME/.cache/statedrive}
export CARGO_TARGET_DIR=${CARGO_TARGET_DIR:-$cache/target}
out=${HIL_OUT:-$root/out/hil}
guest=$("$root/tests/hil/guest.sh" "$@")
cargo build --release -q -p statedrive --manifest-path "$root/Cargo.toml"
bin=$CARGO_TARGET_DIR/release/statedrive

rm -rf "$out"; mkdir -p "$out"
work=$(mktemp -d); trap 'rm -rf "$work"' EXIT
r=$work/root
mkdir -p "$r"/{bin,modules,dev,proc,sys,tmp,lib64,lib/x86_64-linux-gnu,out}
cp "$(command -v busybox)" "$r/bin/"
for a in sh mount insmod ip sleep cat echo poweroff mkdir ls mkfifo kill wc; do ln -sf busybox "$r/bin/$a"; done
strip -o "$r/bin/statedrive" "$bin"
cp "$(command -v candump)" "$r/bin/"
# The dynamic libraries the two binaries need (no static rebuild of tract).
for lib in $(ldd "$bin" "$(command -v candump)" | awk '$3 ~ /^\// {print $3} $1 ~ /^\/lib/ {print $1}' | sort -u); do
  mkdir -p "$r$(dirname "$lib")"; cp -L "$lib" "$r$lib"
done
cp "$guest"/modules/*.ko "$guest/modules/order" "$r/modules/"
printf '[memory]\nheap_mb = 32\n[timeouts]\ncamera_ms = 1500\n' > "$r/cfg.toml"
cat > "$r/init" <<'INIT'
#!/bin/sh
mount -t devtmpfs dev /dev
exec </dev/console >/dev/console 2>&1
mount -t proc proc /proc; mount -t sysfs sys /sys; mount -t tmpfs tmp /tmp
for m in $(cat /modules/order); do insmod /modules/$m.ko || echo "HIL-RESULT fail insmod $m"; done
ip link add dev vcan0 type vcan && ip link set vcan0 up || { echo "HIL-RESULT fail vcan0"; poweroff -f; }
# scenario NAME FRAMES SIM-ARGS...: the simulator and the runtime on vcan0
# with a candump capture; the runtime runs FRAMES camera frames (10 fps).
scenario() {
  name=$1; frames=$2; shift 2
  rm -f /tmp/cam; mkfifo /tmp/cam
  candump -L vcan0 > /tmp/$name.log &
  DUMP=$!
  statedrive sim --can vcan0 --camera-out /tmp/cam --camera-size 320x240 --fps 10 --report /tmp/$name.json "$@" > /dev/null 2>&1 &
  SIM=$!
  statedrive run --policy scripted:0.3 --camera raw:/tmp/cam:320x240@10 --can vcan0 --engage --config /cfg.toml --max-frames $frames > /tmp/$name.run 2>&1 &
  RUN=$!
  if [ "$name" = killed ]; then sleep 6; kill -9 $RUN; fi
  wait $RUN
  wait $SIM || echo "HIL-RESULT fail $name: statedrive sim exited non-zero"
  kill $DUMP
  [ -s /tmp/$name.json ] || echo "HIL-RESULT fail $name: no simulator report"
  echo "HIL-REPORT $name $(cat /tmp/$name.json)"
  echo "HIL-RUNLOG-BEGIN $name"; tail -4 /tmp/$name.run; echo "HIL-RUNLOG-END $name"
  echo "HIL-CAPTURE-BEGIN $name"; cat /tmp/$name.log; echo "HIL-CAPTURE-END $name"
}
scenario nominal 150 --duration 16
scenario speed_lost 120 --duration 14 --drop speed:6-30 --watch 6
scenario silent_start 60 --duration 8 --silence 0-30
scenario override 120 --duration 14 --override 6-7
scenario corrupted 120 --duration 14 --corrupt speed:6-7 --freeze nav:6-7
scenario nav_change 120 --duration 14 --nav 6:3 --watch 6
scenario killed 300 --duration 10
echo "HIL-RESULT done"
poweroff -f
INIT
chmod +x "$r/init"
(cd "$r" && find . | cpio -o -H newc 2>/dev/null | gzip -1 > "$work/initrd.gz")
timeout 300 qemu-system-x86_64 -accel tcg -cpu max -m 1024 -smp 2 -nodefaults -no-user-config \
  -display none -serial stdio -no-reboot -kernel "$guest/vmlinux" -initrd "$work/initrd.gz" \
  -append "console=ttyS0 quiet panic=-1" > "$out/console.log" 2>&1 || true
grep -q "^HIL-RESULT done" "$out/console.log" || { echo "hil: the guest gave no result line (see $out/console.log)" >&2; exit 1; }
if grep -q "^HIL-RESULT fail" "$out/console.log"; then grep "^HIL-RESULT fail" "$out/console.log" >&2; exit 1; fi
for name in nominal speed_lost silent_start override corrupted nav_change killed; do
  sed -n "/^HIL-CAPTURE-BEGIN $name/,/^HIL-CAPTURE-END $name/p" "$out/console.log" | sed '1d;$d' | tr -d '\r' > "$out/$name.log"
  grep "^HIL-REPORT $name " "$out/console.log" | sed "s/^HIL-REPORT $name //" | tr -d '\r' > "$out/$name.json"
done
# The figures each scenario must show, and the captures decoded on the host
# with cantools (an independent decoder).
py=$("$root/scripts/setup-python.sh")/bin/python
"$py" - "$out" "$root/can-dbc/statedrive.dbc" <<'PY'
import collections, json, sys
import cantools
out, dbc = sys.argv[1], sys.argv[2]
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
WATCH_S = 6.0  # both timed scenarios change their input at 6 s


def delay_ms(r, key, name, missing):
    """Delay from the change at WATCH_S to the simulator's `key` event.

    Bound: the input's next effect on the runtime (the 100 ms speed timeout,
    or the next 100 ms NAV_COMMAND frame), the next tick (100 ms at 10 fps),
    the next drive-command slot (50 ms): 250 ms, plus 150 ms for TCG
    scheduling (drive periods up to 201 ms were measured).
    """
    if r[key] is None:
        problems.append(missing)
        return None
    ms = r[name] = round((r[key] - WATCH_S) * 1e3, 1)
    if ms > 400:
        problems.append(f"{name}: {ms} ms (> 250 + 150)")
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
        ms = delay_ms(r, "first_brake_after_s", "last_speed_to_first_brake_ms", "speed_lost: no braking command after the speed stopped")
        if ms is not None:
            print(f"hil speed_lost: first braking command {ms} ms after the last speed frame (timeout 100 ms, ticks 100 ms)")
        late = [t for t, v in drives if v["THROTTLE"] > 0 and drives and t > drives[0][0] + 6.3]
        if late:
            problems.append(f"speed_lost: throttle sent after the soft disable ({len(late)} frames)")
    elif name == "silent_start":
        if engaged:
            problems.append(f"silent_start: the runtime engaged ({len(engaged)} frames)")
        print(f"hil silent_start: never engaged over {len(drives)} drive commands")
    elif name == "override":
        print(f"hil override: final guard state {r['guard_state']} (0 = disengaged)")
        if r["guard_state"] not in (0, None):
            problems.append(f"override: guard state {r['guard_state']} after the override")
    elif name == "corrupted":
        print(f"hil corrupted: final guard state {r['guard_state']} (2 soft disable, 3 fault): rejected frames moved the guard")
        if r["guard_state"] not in (2, 3):
            problems.append(f"corrupted: guard state {r['guard_state']}: bad checksums and frozen counters did not move the guard")
    elif name == "nav_change":
        ms = delay_ms(r, "first_steer_change_after_s", "nav_change_to_new_branch_ms", "nav_change: the left branch's steer never showed after the navigation change")
        if ms is not None:
            print(f"hil nav_change: the new branch's steer on the bus {ms} ms after the change")
    elif name == "killed":
        lost, last = r["heartbeat_lost_at_s"], r["last_status_s"]
        if lost is None:
            problems.append("killed: the simulator never saw the heartbeat stop")
        else:
            print(f"hil killed: heartbeat lost {1e3 * (lost - last):.0f} ms after the last one (timeout 500 ms)")
report_file = {
    "guest": {"accel": "tcg", "cpu": "max", "vcpus": 2},
    "camera_fps_in_guest": 10,
    "policy": "scripted:0.3 (emulation cannot run the model at camera rate)",
    "scenarios": report,
}
json.dump(report_file, open(f"{out}/hil-report.json", "w"), indent=2)
if problems:
    sys.exit("hil: " + "; ".join(problems))
PY
echo "$out"
