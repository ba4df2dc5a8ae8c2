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
  # `--camera SPEC` is the runtime's camera instead of the simulator's
  # frames (VIVID in it: the vivid test driver's capture node), and
  # `--probe F,F` the formats `statedrive camera probe` reads from that
  # device first.
  iface=; sim_args=; camera=; probes=
  while [ $# -gt 0 ]; do
    case $1 in
      --dbc|--mapping) iface="$iface $1 $FILES/$2"; shift 2 ;;
      --camera) camera=$2; shift 2 ;;
      --probe) probes=$2; shift 2 ;;
      *) sim_args="$sim_args $1"; shift ;;
    esac
  done
  case $camera in
    *VIVID*)
      dev=$(vivid_dev)
      if [ -z "$dev" ]; then
        echo "HIL-REPORT $name {\"skipped\": \"no vivid capture device\"}"
        echo "HIL-CAPTURE-BEGIN $name"; echo "HIL-CAPTURE-END $name"
        return
      fi
      spec=$(echo "$camera" | sed "s|VIVID|$dev|")
      size=${spec#v4l:"$dev":}; size=${size%%@*}
      for f in $(echo "$probes" | tr ',' ' '); do
        if out=$("$SD" camera probe --camera "v4l:$dev:$size@$FPS:$f" --frames 20 2> "$W/$name.probe"); then
          echo "HIL-PROBE $name $f $out"
        else
          echo "HIL-RESULT fail $name: camera probe $f: $(tail -1 "$W/$name.probe")"
        fi
      done
      ;;
    *) spec= ;;
  esac
  # Unquoted on purpose below: the words of $iface and $sim_args.
  set -- $iface $sim_args
  "$CANDUMP" -L "$IF" > "$W/$name.log" &
  DUMP=$!
  if [ -n "$spec" ]; then
    "$SD" sim --can "$IF" --report "$W/$name.json" "$@" > "$W/$name.sim" 2>&1 &
  else
    spec="raw:$W/cam:320x240@$FPS"
    rm -f "$W/cam"; mkfifo "$W/cam"
    "$SD" sim --can "$IF" --camera-out "$W/cam" --camera-size 320x240 --fps "$FPS" --report "$W/$name.json" "$@" > "$W/$name.sim" 2>&1 &
  fi
  SIM=$!
  # The engage button engages the runtime where the simulator presses it.
  engage=--engage
  case " $* " in *" --press-engage "*) engage= ;; esac
  # $engage unquoted on purpose: no argument at all when empty.
  "$SD" run --policy scripted:0.3 --camera "$spec" --can "$IF" $engage $iface --config "$CFG" --max-frames "$frames" > "$W/$name.run" 2>&1 &
  RUN=$!
  if [ "$name" = killed ]; then sleep 6; kill -9 $RUN; fi
  wait $RUN
  wait $SIM || { echo "HIL-RESULT fail $name: statedrive sim exited non-zero:"; tail -3 "$W/$name.sim"; }
  kill $DUMP
  wait $DUMP 2>/dev/null
  [ -s "$W/$name.json" ] || echo "HIL-RESULT fail $name: no simulator report"
  echo "HIL-REPORT $name $(cat "$W/$name.json")"
  echo "HIL-RUNLOG-BEGIN $name"; tail -4 "$W/$name.run"; echo "HIL-RUNLOG-END $name"
  grep "camera .*timestamps\|stopped after" "$W/$name.run" | sed "s/^/HIL-RUNLINE $name /"
  echo "HIL-CAPTURE-BEGIN $name"; cat "$W/$name.log"; echo "HIL-CAPTURE-END $name"
}
# The vivid test driver's video capture node, if it is loaded.
vivid_dev() {
  for n in /sys/class/video4linux/video*; do
    [ -e "$n/name" ] || continue
    case $(cat "$n/name") in vivid-*-vid-cap) echo "/dev/${n##*/}"; return ;; esac
  done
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
