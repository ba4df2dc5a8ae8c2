"""The HIL verdict: what each scenario of scenarios.txt must show, judged
from the simulator's reports and the candump captures (decoded with
cantools, an independent decoder), with every bound derived from the DBC's
cycle times, the runtime's config and the scenario list, never from
literals of their own.

run.sh splits the console log into OUT/NAME.json (the simulator's report)
and OUT/NAME.log (`candump -L`) per scenario, then calls

    python verdict.py OUT DBC CONFIG SCENARIOS WHERE_JSON

which prints one line per figure, writes OUT/hil-report.json and exits 1
naming every problem. `where` says native or guest: the scheduling allowance
on top of each design bound depends on it (see ALLOWANCE_MS).
"""

from __future__ import annotations

import collections
import json
import sys
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import cantools

# Scheduling allowance on top of a scenario's design delay, ms. In the qemu
# guest (TCG) the whole guest stalls at times: stalls of up to ~160 ms past a
# TX slot were measured (drive periods up to 208 ms), and an override was
# answered 249 ms after the change against 170 by design; 250 ms covers the
# worst stall seen with margin. Natively: 50 ms.
ALLOWANCE_MS = {"guest": 250, "native": 50}
# The nominal drive-command period may differ from the DBC's cycle by this
# much (median over the run), ms.
PERIOD_TOLERANCE_MS = 5
# vivid's default test pattern, 75 % colour bars left to right: which of
# R, G, B is lit in each of the eight bars (white, yellow, cyan, green,
# magenta, red, blue, black). A lit channel reads above LIT, an unlit one
# below DARK, in every pixel format.
COLOUR_BARS = [(1, 1, 1), (1, 1, 0), (0, 1, 1), (0, 1, 0), (1, 0, 1), (1, 0, 0), (0, 0, 1), (0, 0, 0)]
LIT, DARK = 128, 64
# The same bar read in two formats (RGB24 and a converted one) may differ by
# this much per channel (rounding and chroma subsampling at the bar edges,
# which the probe's bands stay away from).
FORMAT_TOLERANCE = 6
# The median interval between a camera's frames may differ from its period
# by this fraction.
CAMERA_PERIOD_TOLERANCE = 0.2
# The runtime's defaults where the config file leaves a field out
# (runtime/vehicle.toml documents them).
DEFAULT_STALE_PERIODS = 10


@dataclass
class Scenario:
    """One line of scenarios.txt."""

    name: str
    frames: int
    args: list[str]

    @property
    def watch_s(self) -> float | None:
        """The time of the watched change (`--watch T`), if any."""
        if "--watch" in self.args:
            return float(self.args[self.args.index("--watch") + 1])
        return None


@dataclass
class Plan:
    """The scenario list: the camera rate and the scenarios in order."""

    fps: float
    scenarios: list[Scenario] = field(default_factory=list)


def load_plan(path: Path) -> Plan:
    """Parse scenarios.txt (`camera FPS`, `scenario NAME FRAMES ARGS...`)."""
    plan = Plan(fps=10.0)
    for n, line in enumerate(path.read_text().splitlines(), 1):
        words = line.split()
        if not words or words[0].startswith("#"):
            continue
        if words[0] == "camera" and len(words) == 2:
            plan.fps = float(words[1])
        elif words[0] == "scenario" and len(words) >= 3:
            plan.scenarios.append(Scenario(words[1], int(words[2]), words[3:]))
        else:
            raise ValueError(f"{path}:{n}: expected `camera FPS` or `scenario NAME FRAMES ARGS...`: {line!r}")
    return plan


@dataclass
class Bounds:
    """Design delays (ms) from the DBC, the config and the camera rate."""

    speed_timeout_ms: float
    tick_ms: float
    drive_ms: float
    overrides_ms: float
    nav_ms: float
    allowance_ms: float

    def design(self, scenario: str) -> float | None:
        """A watched scenario's design delay: the input's timeout or its next
        frame, then the next tick, then the next drive-command slot."""
        first = {
            "speed_lost": self.speed_timeout_ms,
            "override": self.overrides_ms,
            "nav_change": self.nav_ms,
        }.get(scenario)
        return None if first is None else first + self.tick_ms + self.drive_ms


def cycle_ms(db: cantools.database.Database, name: str) -> float:
    """A message's cycle time (GenMsgCycleTime), which the runtime and the
    simulator schedule by."""
    cycle = db.get_message_by_name(name).cycle_time
    if not cycle:
        raise ValueError(f"the DBC gives {name} no cycle time")
    return float(cycle)


def bounds(db: cantools.database.Database, config: dict, fps: float, mode: str) -> Bounds:
    """The bounds for this interface (statedrive.dbc's message names), config
    and camera rate, in this mode (native or guest)."""
    timeouts = config.get("timeouts", {})
    stale = timeouts.get("stale_periods", DEFAULT_STALE_PERIODS)
    speed = timeouts.get("speed_ms") or stale * cycle_ms(db, "VEHICLE_SPEED")
    return Bounds(
        speed_timeout_ms=speed,
        tick_ms=1000.0 / fps,
        drive_ms=cycle_ms(db, "DRIVE_COMMAND"),
        overrides_ms=cycle_ms(db, "DRIVER_OVERRIDES"),
        nav_ms=cycle_ms(db, "NAV_COMMAND"),
        allowance_ms=ALLOWANCE_MS[mode],
    )


def capture(db: cantools.database.Database, path: Path):
    """Frames per message (CAN FD ones, `ID##F…` lines, also counted as
    `NAME (fd)`) and the decoded drive commands of a `candump -L` log."""
    counts, drives = collections.Counter(), []
    for line in path.read_text().splitlines():
        if not line.strip():
            continue
        stamp, _, frame = line.split()
        ident, _, data = frame.partition("#")
        fd = data.startswith("#")
        if fd:
            data = data[2:]
        msg = db.get_message_by_frame_id(int(ident, 16))
        values = msg.decode(bytes.fromhex(data))
        counts[msg.name] += 1
        if fd:
            counts[f"{msg.name} (fd)"] += 1
        if msg.name == "DRIVE_COMMAND":
            drives.append((float(stamp.strip("()")), values))
    return counts, drives


def off_period(name: str, period: dict, drive_ms: float) -> str | None:
    """The problem with a run's drive-command period (the simulator's
    `drive_period_ms`), if its median is missing or off the DBC's cycle by
    more than the tolerance."""
    median = period["median"]
    if median is None or abs(median - drive_ms) > PERIOD_TOLERANCE_MS:
        return f"{name}: drive period median {median} ms, configured {drive_ms:g}"
    return None


def judge(out: Path, db: cantools.database.Database, config: dict, plan: Plan, where: dict):
    """Every scenario's figures and problems: (report, problems, lines)."""
    b = bounds(db, config, plan.fps, where["mode"])
    problems: list[str] = []
    lines: list[str] = []
    report: dict = {}

    def delay_ms(r: dict, s: Scenario, key: str, name: str, missing: str) -> float | None:
        """Delay from the watched change to the simulator's `key` event,
        checked against the design bound plus the allowance. A watched
        scenario must have been engaged before the change."""
        watch = s.watch_s
        if r.get("engaged_before_watch") is not True:
            problems.append(
                f"{s.name}: not engaged before the change at {watch} s (engaged_before_watch = {r.get('engaged_before_watch')})"
            )
        if r.get(key) is None:
            problems.append(missing)
            return None
        ms = r[name] = round((r[key] - watch) * 1e3, 1)
        design = b.design(s.name)
        if ms > design + b.allowance_ms:
            problems.append(f"{name}: {ms} ms (> {design:g} + {b.allowance_ms:g})")
        return ms

    for s in plan.scenarios:
        try:
            r = json.loads((out / f"{s.name}.json").read_text())
        except (OSError, json.JSONDecodeError):
            problems.append(f"{s.name}: no report")
            continue
        if "skipped" in r:
            # Only natively, where the host may not have the vivid driver.
            if where["mode"] == "guest":
                problems.append(f"{s.name}: skipped in the guest ({r['skipped']})")
            else:
                lines.append(f"hil {s.name}: skipped ({r['skipped']})")
            report[s.name] = r
            continue
        counts, drives = capture(db, out / f"{s.name}.log")
        for t, v in drives:
            if not (-1 <= v["STEER"] <= 1 and 0 <= v["THROTTLE"] <= 1 and 0 <= v["BRAKE"] <= 1):
                problems.append(f"{s.name}: drive command out of limits at {t}")
            if v["ENGAGED"] == 0 and v["THROTTLE"] > 0:
                problems.append(f"{s.name}: throttle while disengaged at {t}")
        if r["bad_checksums"] or r["counter_errors"]:
            problems.append(f"{s.name}: {r['bad_checksums']} bad checksums, {r['counter_errors']} counter errors")
        r["capture_by_message"] = dict(counts)
        report[s.name] = r
        engaged = [t for t, v in drives if v["ENGAGED"] == 1]
        design = b.design(s.name)
        if s.name == "nominal":
            p = r["drive_period_ms"]
            if period := off_period(s.name, p, b.drive_ms):
                problems.append(period)
            else:
                lines.append(
                    f"hil nominal: {r['drive_frames']} drive commands, period median {p['median']:.1f} ms, "
                    f"worst {p['worst']:.1f} ms, jitter {p['jitter']:.1f} ms"
                )
        elif s.name == "speed_lost":
            ms = delay_ms(
                r, s, "first_brake_after_s", "last_speed_to_first_brake_ms", "speed_lost: no braking command after the speed stopped"
            )
            if ms is not None:
                lines.append(
                    f"hil speed_lost: first braking command {ms} ms after the last speed frame "
                    f"(speed timeout {b.speed_timeout_ms:g} ms, bound {design:g} + {b.allowance_ms:g} ms)"
                )
            if r["throttle_after_brake"]:
                problems.append(f"speed_lost: throttle sent after the first braking command ({r['throttle_after_brake']} frames)")
            lines.append(f"hil speed_lost: {r['throttle_after_brake']} throttle commands after the first braking command")
        elif s.name == "silent_start":
            if engaged:
                problems.append(f"silent_start: the runtime engaged ({len(engaged)} frames)")
            lines.append(f"hil silent_start: never engaged over {len(drives)} drive commands")
        elif s.name == "override":
            ms = delay_ms(r, s, "first_brake_after_s", "override_to_disengaged_ms", "override: no disengaged command after the override")
            if ms is not None:
                lines.append(
                    f"hil override: disengaged on the bus {ms} ms after the override "
                    f"(bound {design:g} + {b.allowance_ms:g} ms); final guard state {r['guard_state']} (0 = disengaged)"
                )
            if r["guard_state"] != 0:
                problems.append(f"override: guard state {r['guard_state']} after the override, expected 0 (disengaged)")
        elif s.name == "corrupted":
            lines.append(f"hil corrupted: final guard state {r['guard_state']} (2 soft disable, 3 fault): rejected frames moved the guard")
            if r["guard_state"] not in (2, 3):
                problems.append(f"corrupted: guard state {r['guard_state']}: bad checksums and frozen counters did not move the guard")
        elif s.name == "nav_change":
            ms = delay_ms(
                r,
                s,
                "first_steer_change_after_s",
                "nav_change_to_new_branch_ms",
                "nav_change: the left branch's steer never showed after the navigation change",
            )
            if ms is not None:
                lines.append(
                    f"hil nav_change: the new branch's steer on the bus {ms} ms after the change (bound {design:g} + {b.allowance_ms:g} ms)"
                )
        elif s.name == "killed":
            lost, last = r["heartbeat_lost_at_s"], r["last_status_s"]
            if lost is None:
                problems.append("killed: the simulator never saw the heartbeat stop")
            else:
                lines.append(f"hil killed: heartbeat lost {1e3 * (lost - last):.0f} ms after the last one")
        elif s.name == "fd":
            # statedrive_fd.dbc: VEHICLE_SPEED and DRIVE_COMMAND as CAN FD
            # frames, the rest classic, on one FD bus (MTU 72).
            fd_names = ("VEHICLE_SPEED", "DRIVE_COMMAND")
            for name in fd_names:
                if counts[f"{name} (fd)"] == 0 or counts[f"{name} (fd)"] != counts[name]:
                    problems.append(f"fd: {counts[f'{name} (fd)']} of {counts[name]} {name} frames were CAN FD, expected all")
            for name in ("DRIVER_OVERRIDES", "NAV_COMMAND", "RUNTIME_STATUS"):
                if counts[f"{name} (fd)"]:
                    problems.append(f"fd: {counts[f'{name} (fd)']} {name} frames were CAN FD, expected classic")
            if not engaged:
                problems.append("fd: the runtime never engaged")
            p = r["drive_period_ms"]
            if period := off_period(s.name, p, b.drive_ms):
                problems.append(period)
            lines.append(
                f"hil fd: {counts['DRIVE_COMMAND (fd)']} CAN FD drive commands and {counts['VEHICLE_SPEED (fd)']} FD speed "
                f"frames beside {counts['DRIVER_OVERRIDES']} classic override frames on one bus, engaged, "
                f"period median {p['median']} ms"
            )
        elif s.name == "buttons":
            # The runtime starts without --engage: the engage button engages
            # it, the cancel button hands control back, each within the
            # override message's cycle, a tick and a drive slot.
            press = float(s.args[s.args.index("--press-engage") + 1].split("-")[0])
            cancel = float(s.args[s.args.index("--press-cancel") + 1].split("-")[0])
            bound = b.overrides_ms + b.tick_ms + b.drive_ms + b.allowance_ms
            on, off = r.get("first_engaged_s"), r.get("first_disengaged_after_engaged_s")
            if on is None:
                problems.append("buttons: the engage button never engaged the runtime")
            elif on < press:
                problems.append(f"buttons: engaged at {on} s, before the button was pressed at {press} s")
            elif (on - press) * 1e3 > bound:
                problems.append(f"buttons: engaged {1e3 * (on - press):.0f} ms after the press (> {bound:g} ms)")
            if off is None:
                problems.append("buttons: the cancel button never disengaged the runtime")
            elif off < cancel:
                problems.append(f"buttons: disengaged at {off} s, before the cancel press at {cancel} s")
            elif (off - cancel) * 1e3 > bound:
                problems.append(f"buttons: disengaged {1e3 * (off - cancel):.0f} ms after the cancel press (> {bound:g} ms)")
            if r["guard_state"] != 0:
                problems.append(f"buttons: final guard state {r['guard_state']}, expected 0 (disengaged)")
            if on is not None and off is not None:
                lines.append(
                    f"hil buttons: engaged on the bus {1e3 * (on - press):.0f} ms after the engage press, disengaged "
                    f"{1e3 * (off - cancel):.0f} ms after the cancel press (bound {bound:g} ms each)"
                )
        elif s.name == "world":
            w = r.get("world")
            if not w:
                problems.append("world: the simulator's report has no world score (built without the world feature?)")
            else:
                sc = w["score"]
                if not engaged:
                    problems.append("world: the runtime never engaged")
                if sc["distance_m"] < 5.0:
                    problems.append(f"world: the ego car moved {sc['distance_m']:.1f} m under the runtime's commands")
                how = sc["outcome"] + (f" ({sc['collision']})" if sc.get("collision") else "") if w["ended"] else "still driving"
                lines.append(
                    f"hil world: {w['episode']} live on the bus with the scripted policy: {sc['distance_m']:.0f} m "
                    f"in {sc['time_s']:.1f} s of world time, {how}, {sc['sidewalk_invasions']} sidewalk invasion(s)"
                )
        elif s.name == "v4l":
            if not engaged:
                problems.append("v4l: the runtime never engaged on the V4L2 camera")
            p = r["drive_period_ms"]
            if period := off_period(s.name, p, b.drive_ms):
                problems.append(period)
            r["probes"] = judge_probes(out / f"{s.name}.probes", s, plan.fps, b.allowance_ms, problems, lines)
            run_lines = out / f"{s.name}.run"
            r["runtime_lines"] = run_lines.read_text().splitlines() if run_lines.exists() else []
            lines.append(f"hil v4l: engaged on the V4L2 camera, {r['drive_frames']} drive commands, period median {p['median']} ms")
            lines += [f"hil v4l runtime: {line}" for line in r["runtime_lines"]]
        else:
            problems.append(f"{s.name}: no verdict is defined for this scenario")
    full = {
        "where": where,
        "camera_fps": plan.fps,
        "design_bounds_ms": {s.name: b.design(s.name) for s in plan.scenarios if b.design(s.name) is not None},
        "scheduling_allowance_ms": b.allowance_ms,
        "policy": "scripted:0.3 (emulation cannot run the model at camera rate)",
        "scenarios": report,
    }
    return full, problems, lines


def ms(v: float | None, digits: int = 1) -> str:
    """A figure in ms, or `none`."""
    return "none" if v is None else f"{v:.{digits}f} ms"


def judge_probes(path: Path, s: Scenario, fps: float, allowance_ms: float, problems: list[str], lines: list[str]) -> dict:
    """A camera scenario's probes (`FORMAT JSON` lines from `statedrive
    camera probe`): each format asked for (`--probe`) was read at the
    camera's size and rate, with driver timestamps, and shows the test
    pattern's colour bars, the same in every format."""
    want = s.args[s.args.index("--probe") + 1].split(",")
    size = s.args[s.args.index("--camera") + 1].split(":")[2].split("@")[0]
    width, height = (int(v) for v in size.split("x"))
    probes = {}
    if path.exists():
        for line in path.read_text().splitlines():
            if line.strip():
                fmt, _, text = line.partition(" ")
                probes[fmt] = json.loads(text)
    period = 1000.0 / fps
    for fmt in want:
        p = probes.get(fmt)
        if p is None:
            problems.append(f"{s.name}: no probe of {fmt}")
            continue
        if (p["width"], p["height"]) != (width, height):
            problems.append(f"{s.name} {fmt}: {p['width']}x{p['height']} frames, asked for {size}")
        interval = (p["interval_ms"] or {}).get("median")
        if interval is None or abs(interval - period) > CAMERA_PERIOD_TOLERANCE * period:
            problems.append(f"{s.name} {fmt}: median interval {interval} ms, the camera's period is {period:g} ms")
        age = (p["age_ms"] or {}).get("median")
        if age is None:
            problems.append(f"{s.name} {fmt}: no driver timestamps")
        elif not 0 <= age <= period + allowance_ms:
            problems.append(f"{s.name} {fmt}: frames {age:.1f} ms old on arrival (> {period + allowance_ms:g} ms)")
        bars_ok = True
        for i, (bar, lit) in enumerate(zip(p["bands"], COLOUR_BARS, strict=True)):
            if any((v <= LIT) if on else (v >= DARK) for v, on in zip(bar, lit, strict=True)):
                problems.append(f"{s.name} {fmt}: bar {i} reads {bar}, expected channels lit as {lit}")
                bars_ok = False
                break
        # Bars that read right, compared with RGB24's (which needs no conversion).
        ref = probes.get("rgb24")
        if bars_ok and ref is not None and fmt != "rgb24":
            worst = max(abs(a - c) for x, y in zip(p["bands"], ref["bands"], strict=True) for a, c in zip(x, y, strict=True))
            p["worst_vs_rgb24"] = worst
            if worst > FORMAT_TOLERANCE:
                problems.append(f"{s.name} {fmt}: bars differ from rgb24's by {worst} (> {FORMAT_TOLERANCE})")
        lines.append(
            f"hil {s.name} probe {fmt}: {p['frames']} frames {p['width']}x{p['height']}, {p['dropped']} dropped, "
            f"interval median {ms(interval)}, age on arrival median {ms(age, 2)}"
            + (f", bars within {p['worst_vs_rgb24']} of rgb24's" if "worst_vs_rgb24" in p else f", bars {p['bands']}")
        )
    return probes


def main(argv: list[str]) -> int:
    if len(argv) != 6:
        print("usage: verdict.py OUT DBC CONFIG SCENARIOS WHERE_JSON", file=sys.stderr)
        return 2
    out, dbc, cfg, scenarios, where = Path(argv[1]), argv[2], Path(argv[3]), Path(argv[4]), json.loads(argv[5])
    db = cantools.database.load_file(dbc)
    config = tomllib.loads(cfg.read_text())
    report, problems, lines = judge(out, db, config, load_plan(scenarios), where)
    for line in lines:
        print(line)
    (out / "hil-report.json").write_text(json.dumps(report, indent=2))
    if problems:
        print("hil: " + "; ".join(problems), file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
