#!/bin/sh
# The HIL scenarios on one CAN interface, run natively (tests/hil/run.sh on a
# host with vcan0) or inside the guest's init: POSIX sh with busybox tools.
#
# Environment: SD (the statedrive binary, default `statedrive`), CANDUMP
# (default `candump`), IF (default vcan0), W (a scratch folder), CFG (the
# runtime's config file). Prints, per scenario, the simulator's report, the
# tail of the runtime's log and the candump capture between marker lines,
# `HIL-RESULT fail …` lines for what went wrong, and `HIL-RESULT done` last.
# The verdicts are made by run.sh from these lines.
SD=${SD:-statedrive}
CANDUMP=${CANDUMP:-candump}
IF=${IF:-vcan0}
W=${W:-/tmp}

# scenario NAME FRAMES SIM-ARGS...: the simulator and the runtime on $IF
# with a candump capture; the runtime runs FRAMES camera frames (10 fps).
scenario() {
  name=$1; frames=$2; shift 2
  rm -f "$W/cam"; mkfifo "$W/cam"
  "$CANDUMP" -L "$IF" > "$W/$name.log" &
  DUMP=$!
  "$SD" sim --can "$IF" --camera-out "$W/cam" --camera-size 320x240 --fps 10 --report "$W/$name.json" "$@" > "$W/$name.sim" 2>&1 &
  SIM=$!
  "$SD" run --policy scripted:0.3 --camera "raw:$W/cam:320x240@10" --can "$IF" --engage --config "$CFG" --max-frames "$frames" > "$W/$name.run" 2>&1 &
  RUN=$!
  if [ "$name" = killed ]; then sleep 6; kill -9 $RUN; fi
  wait $RUN
  wait $SIM || { echo "HIL-RESULT fail $name: statedrive sim exited non-zero:"; tail -3 "$W/$name.sim"; }
  kill $DUMP
  wait $DUMP 2>/dev/null
  [ -s "$W/$name.json" ] || echo "HIL-RESULT fail $name: no simulator report"
  echo "HIL-REPORT $name $(cat "$W/$name.json")"
  echo "HIL-RUNLOG-BEGIN $name"; tail -4 "$W/$name.run"; echo "HIL-RUNLOG-END $name"
  echo "HIL-CAPTURE-BEGIN $name"; cat "$W/$name.log"; echo "HIL-CAPTURE-END $name"
}
scenario nominal 150 --duration 16
scenario speed_lost 120 --duration 14 --drop speed:6-30 --watch 6
scenario silent_start 60 --duration 8 --silence 0-30
scenario override 120 --duration 14 --override 6-7 --watch 6
scenario corrupted 120 --duration 14 --corrupt speed:6-7 --freeze nav:6-7
scenario nav_change 120 --duration 14 --nav 6:3 --watch 6
scenario killed 300 --duration 10
echo "HIL-RESULT done"
