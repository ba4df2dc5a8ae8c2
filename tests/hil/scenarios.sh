#!/bin/sh
# The HIL scenarios on one CAN interface, run natively (tests/hil/run.sh on a
# host with vcan0) or inside the guest's init: POSIX sh with busybox tools.
#
# Environment: SD (the statedrive binary, default `statedrive`), CANDUMP
# (default `candump`), IF (default vcan0), W (a scratch folder), CFG (the
# runtime's config file), LIST (the scenario list, default scenarios.txt
# beside this script), FILES (where a scenario's `--dbc` and `--mapping`
# files are, default can-dbc/ of the checkout). Prints, per scenario, the simulator's report, the
# tail of the runtime's log and the candump capture between marker lines,
# `HIL-RESULT fail …` lines for what went wrong, and `HIL-RESULT done` last.
# The verdicts are made by run.sh from these lines.
SD=${SD:-statedrive}
CANDUMP=${CANDUMP:-candump}
IF=${IF:-vcan0}
W=${W:-/tmp}
LIST=${LIST:-$(dirname "$0")/scenarios.txt}
FILES=${FILES:-$(dirname "$0")/../../can-dbc}

# scenario NAME FRAMES SIM-ARGS...: the simulator and the runtime on $IF
# with a candump capture; the runtime runs FRAMES camera frames at $FPS.
scenario() {
  name=$1; frames=$2; shift 2
  # `--dbc F` and `--mapping F` (under $FILES) go to both programs; the
  # rest to the simulator.
  iface=; sim_args=
  while [ $# -gt 0 ]; do
    case $1 in
      --dbc|--mapping) iface="$iface $1 $FILES/$2"; shift 2 ;;
      *) sim_args="$sim_args $1"; shift ;;
    esac
  done
  # Unquoted on purpose below: the words of $iface and $sim_args.
  set -- $iface $sim_args
  rm -f "$W/cam"; mkfifo "$W/cam"
  "$CANDUMP" -L "$IF" > "$W/$name.log" &
  DUMP=$!
  "$SD" sim --can "$IF" --camera-out "$W/cam" --camera-size 320x240 --fps "$FPS" --report "$W/$name.json" "$@" > "$W/$name.sim" 2>&1 &
  SIM=$!
  # The engage button engages the runtime where the simulator presses it.
  engage=--engage
  case " $* " in *" --press-engage "*) engage= ;; esac
  # $engage unquoted on purpose: no argument at all when empty.
  "$SD" run --policy scripted:0.3 --camera "raw:$W/cam:320x240@$FPS" --can "$IF" $engage $iface --config "$CFG" --max-frames "$frames" > "$W/$name.run" 2>&1 &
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
# The list: scenarios.txt beside this script (or $LIST).
FPS=10
while read -r kind a b rest; do
  case $kind in
    camera) FPS=$a ;;
    # $rest unquoted on purpose: the simulator's arguments, split on spaces.
    scenario) scenario "$a" "$b" $rest </dev/null ;;
  esac
done < "$LIST"
echo "HIL-RESULT done"
