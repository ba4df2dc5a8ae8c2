#!/usr/bin/env bash
# Hardware-in-the-loop over vcan: the runtime (`statedrive run`) and the
# vehicle simulator (`statedrive sim`) on a real vcan bus inside a small
# Linux guest (this kernel has no CAN; see guest.sh). Prints the output
# folder ($HIL_OUT, default out/hil): hil-report.json, one candump capture
# per scenario (`candump -L`, decoded on the host with cantools), the
# guest's console log. Arguments go to guest.sh (`--install`).
#
# In progress (issue 7): the nominal scenario only, with the scripted
# policy (emulation cannot run the model at camera rate; see README.md).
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
mkfifo /tmp/cam
candump -L vcan0 > /tmp/nominal.log &
DUMP=$!
statedrive sim --can vcan0 --duration 16 --camera-out /tmp/cam --camera-size 320x240 --fps 10 --report /tmp/nominal.json > /dev/null &
SIM=$!
statedrive run --policy scripted:0.3 --camera raw:/tmp/cam:320x240@10 --can vcan0 --engage --config /cfg.toml --max-frames 150 > /tmp/run.log 2>&1 || echo "HIL-RESULT fail nominal: statedrive run exited non-zero"
tail -3 /tmp/run.log
wait $SIM || echo "HIL-RESULT fail nominal: statedrive sim exited non-zero"
kill $DUMP
[ -s /tmp/nominal.json ] || echo "HIL-RESULT fail nominal: no simulator report"
echo "HIL-REPORT nominal $(cat /tmp/nominal.json)"
echo "HIL-CAPTURE-BEGIN nominal"; cat /tmp/nominal.log; echo "HIL-CAPTURE-END nominal"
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
sed -n '/^HIL-CAPTURE-BEGIN nominal/,/^HIL-CAPTURE-END nominal/p' "$out/console.log" | sed '1d;$d' | tr -d '\r' > "$out/nominal.log"
grep '^HIL-REPORT nominal ' "$out/console.log" | sed 's/^HIL-REPORT nominal //' | tr -d '\r' > "$out/nominal.json"
# The figures the nominal scenario must show, and the capture decoded on the
# host with cantools (an independent decoder).
py=$("$root/scripts/setup-python.sh")/bin/python
"$py" - "$out/nominal.json" "$out/nominal.log" "$root/can-dbc/statedrive.dbc" <<'PY'
import collections, json, sys
import cantools
r = json.load(open(sys.argv[1]))
db = cantools.database.load_file(sys.argv[3])
counts = collections.Counter()
bad = []
for line in open(sys.argv[2]):
    _, _, frame = line.split()
    ident, data = frame.split("#")
    msg = db.get_message_by_frame_id(int(ident, 16))
    v = msg.decode(bytes.fromhex(data))
    counts[msg.name] += 1
    if msg.name == "DRIVE_COMMAND":
        if not (-1 <= v["STEER"] <= 1 and 0 <= v["THROTTLE"] <= 1 and 0 <= v["BRAKE"] <= 1):
            bad.append(f"out of limits: {line.strip()}")
        if v["ENGAGED"] == 0 and v["THROTTLE"] > 0:
            bad.append(f"throttle while disengaged: {line.strip()}")
        if v["THROTTLE"] > 0.05 and v["BRAKE"] > 0.05:
            bad.append(f"both pedals: {line.strip()}")
p = r["drive_period_ms"]
problems = []
if r["drive_frames"] < 100: problems.append(f"only {r['drive_frames']} drive commands")
if r["bad_checksums"] or r["counter_errors"]: problems.append(f"{r['bad_checksums']} bad checksums, {r['counter_errors']} counter errors")
if r["throttle_while_disengaged"]: problems.append("throttle while disengaged")
if p["median"] is None or not 45 <= p["median"] <= 55: problems.append(f"drive period median {p['median']} ms, configured 50")
problems += bad[:5]
if counts["DRIVE_COMMAND"] < 100: problems.append(f"capture holds {counts['DRIVE_COMMAND']} drive commands")
if problems:
    sys.exit("hil nominal: " + "; ".join(problems))
print("hil nominal capture (cantools): " + ", ".join(f"{k} {n}" for k, n in sorted(counts.items())))
report = {
    "guest": {"accel": "tcg", "cpu": "max", "vcpus": 2},
    "camera_fps_in_guest": 10,
    "policy": "scripted:0.3 (emulation cannot run the model at camera rate)",
    "scenarios": {"nominal": {**r, "capture_by_message": dict(counts)}},
}
out_dir = sys.argv[1].rsplit("/", 1)[0]
json.dump(report, open(f"{out_dir}/hil-report.json", "w"), indent=2)
print(f"hil nominal: {r['drive_frames']} drive commands, period median {p['median']:.1f} ms, worst {p['worst']:.1f} ms, jitter {p['jitter']:.1f} ms; {r['status_frames']} heartbeats")
PY
echo "$out"
