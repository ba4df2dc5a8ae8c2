"""Tests of the HIL verdict (verdict.py): bounds from the DBC, the config and
the scenario list; each scenario's checks pass on good figures and fail,
naming the problem, on bad ones."""

import json
from pathlib import Path

import cantools
import pytest
import verdict

HERE = Path(__file__).parent
DBC = HERE.parent.parent / "can-dbc" / "statedrive.dbc"


@pytest.fixture(scope="module")
def db():
    return cantools.database.load_file(DBC)


@pytest.fixture(scope="module")
def plan():
    return verdict.load_plan(HERE / "scenarios.txt")


def drive_line(db, t: float, engaged: int, throttle: float, brake: float = 0.0, fd: bool = False) -> str:
    msg = db.get_message_by_name("DRIVE_COMMAND")
    data = msg.encode(
        {
            "CHECKSUM": 0,
            "COUNTER": 0,
            "ENGAGED": engaged,
            "STOP_TRAFFIC_LIGHT": 0,
            "STOP_PEDESTRIAN": 0,
            "STOP_VEHICLE": 0,
            "STEER": 0.0,
            "THROTTLE": throttle,
            "BRAKE": brake,
        }
    )
    sep = "##1" if fd else "#"
    return f"({t:.6f}) vcan0 {msg.frame_id:03X}{sep}{data.hex().upper()}"


def speed_line(db, t: float, fd: bool) -> str:
    msg = db.get_message_by_name("VEHICLE_SPEED")
    data = msg.encode({"CHECKSUM": 0, "COUNTER": 0, "SPEED": 5.0})
    sep = "##1" if fd else "#"
    return f"({t:.6f}) vcan0 {msg.frame_id:03X}{sep}{data.hex().upper()}"


def good_report(name: str) -> dict:
    r = {
        "bad_checksums": 0,
        "counter_errors": 0,
        "drive_frames": 290,
        "drive_period_ms": {"median": 50.4, "worst": 70.0, "best": 40.0, "jitter": 19.6},
        "guard_state": 1,
        "throttle_after_brake": 0,
        "engaged_before_watch": True,
        "first_brake_after_s": None,
        "first_steer_change_after_s": None,
        "heartbeat_lost_at_s": None,
        "last_status_s": 9.9,
    }
    if name == "speed_lost":
        r["first_brake_after_s"] = 6.3
    if name == "override":
        r["first_brake_after_s"] = 6.1
        r["guard_state"] = 0
    if name == "corrupted":
        r["guard_state"] = 3
    if name == "nav_change":
        r["first_steer_change_after_s"] = 6.15
    if name == "killed":
        r["heartbeat_lost_at_s"], r["last_status_s"] = 6.5, 6.0
    if name == "buttons":
        r["first_engaged_s"], r["first_disengaged_after_engaged_s"] = 3.2, 9.15
        r["guard_state"] = 0
    if name == "world":
        score = {"distance_m": 61.0, "time_s": 16.0, "outcome": "timeout", "collision": None, "sidewalk_invasions": 0}
        r["world"] = {"episode": "training-empty-r00-w1", "ended": False, "score": score}
    return r


BARS = [[191, 191, 191], [191, 191, 0], [0, 191, 191], [0, 191, 0], [191, 0, 191], [191, 0, 0], [0, 0, 191], [0, 0, 0]]


def good_probe(fmt: str) -> dict:
    """`statedrive camera probe` of vivid's bars at 640x360, 10 fps."""
    shift = 0 if fmt == "rgb24" else 2
    return {
        "camera": f"v4l:/dev/video0:640x360@10:{fmt}",
        "width": 640,
        "height": 360,
        "frames": 20,
        "dropped": 0,
        "interval_ms": {"median": 100.2, "max": 130.0, "n": 19},
        "age_ms": {"median": 1.5, "max": 9.0, "n": 20},
        "bands": [[min(255, v + shift) if v else v for v in bar] for bar in BARS],
    }


def write_run(out: Path, db, plan, edit=None) -> None:
    """Good figures for every scenario of the list, then `edit(name, report,
    capture_lines, probes)` to break some (probes: the v4l scenario's, by
    format, else empty)."""
    for s in plan.scenarios:
        r = good_report(s.name)
        engaged = 0 if s.name == "silent_start" else 1
        fd = s.name == "fd"
        lines = [drive_line(db, 1.0 + 0.05 * i, engaged, 0.3 * engaged, fd=fd) for i in range(5)]
        if fd:
            lines += [speed_line(db, 1.0 + 0.01 * i, True) for i in range(5)]
        probes = {f: good_probe(f) for f in ("rgb24", "bgr24", "yuyv", "uyvy")} if s.name == "v4l" else {}
        if edit:
            edit(s.name, r, lines, probes)
        if probes:
            (out / f"{s.name}.probes").write_text("".join(f"{f} {json.dumps(p)}\n" for f, p in probes.items()))
        if r is not None:
            (out / f"{s.name}.json").write_text(json.dumps(r))
        (out / f"{s.name}.log").write_text("\n".join(lines) + "\n")


GUEST = {"mode": "guest"}
_DB = cantools.database.load_file(DBC)


def drive_line_engaged() -> str:
    """An engaged, throttling drive command (for a capture a check must catch)."""
    return drive_line(_DB, 2.0, 1, 0.3)


def test_the_list_is_read_once_with_its_camera_rate_and_watch_times(plan):
    assert plan.fps == 10
    names = [s.name for s in plan.scenarios]
    assert names == [
        "nominal",
        "speed_lost",
        "silent_start",
        "override",
        "corrupted",
        "nav_change",
        "killed",
        "fd",
        "buttons",
        "world",
        "v4l",
    ]
    by = {s.name: s for s in plan.scenarios}
    assert by["speed_lost"].watch_s == 6.0
    assert by["nominal"].watch_s is None
    assert by["killed"].frames == 300


def test_bad_lists_name_the_line(tmp_path):
    p = tmp_path / "s.txt"
    p.write_text("camera 10\nscenaro x 1\n")
    with pytest.raises(ValueError, match="s.txt:2"):
        verdict.load_plan(p)


def test_bounds_come_from_the_dbc_the_config_and_the_camera_rate(db):
    guest = verdict.bounds(db, {"timeouts": {"stale_periods": 30}}, 10, "guest")
    # 30 cycle times of the 10 ms VEHICLE_SPEED, a 100 ms tick, a 50 ms slot.
    assert guest.design("speed_lost") == 300 + 100 + 50
    assert guest.design("override") == 20 + 100 + 50
    assert guest.design("nav_change") == 100 + 100 + 50
    assert guest.design("nominal") is None
    assert guest.allowance_ms == 250
    native = verdict.bounds(db, {}, 20, "native")
    assert native.design("speed_lost") == 100 + 50 + 50
    assert native.allowance_ms == 50
    assert verdict.bounds(db, {"timeouts": {"speed_ms": 70}}, 10, "native").speed_timeout_ms == 70


def test_good_figures_pass_and_the_report_has_them(tmp_path, db, plan):
    write_run(tmp_path, db, plan)
    report, problems, lines = verdict.judge(tmp_path, db, {"timeouts": {"stale_periods": 30}}, plan, GUEST)
    assert problems == []
    assert report["design_bounds_ms"] == {"speed_lost": 450, "override": 170, "nav_change": 250}
    assert report["scenarios"]["speed_lost"]["last_speed_to_first_brake_ms"] == 300.0
    assert report["scenarios"]["nominal"]["capture_by_message"] == {"DRIVE_COMMAND": 5}
    assert any("override: disengaged on the bus 100.0 ms" in line for line in lines)


@pytest.mark.parametrize(
    "breaks, expect",
    [
        (
            lambda n, r, c, p: n == "speed_lost" and r.update(first_brake_after_s=6.8),
            "last_speed_to_first_brake_ms: 800.0 ms (> 450 + 250)",
        ),
        (lambda n, r, c, p: n == "world" and r.pop("world"), "world: the simulator's report has no world score"),
        (lambda n, r, c, p: n == "world" and r["world"]["score"].update(distance_m=1.0), "world: the ego car moved 1.0 m"),
        (lambda n, r, c, p: n == "override" and r.update(engaged_before_watch=False), "override: not engaged before the change at 6.0 s"),
        (lambda n, r, c, p: n == "nav_change" and r.update(first_steer_change_after_s=None), "never showed"),
        (
            lambda n, r, c, p: n == "speed_lost" and r.update(throttle_after_brake=2),
            "throttle sent after the first braking command (2 frames)",
        ),
        (lambda n, r, c, p: n == "corrupted" and r.update(guard_state=1), "did not move the guard"),
        (lambda n, r, c, p: n == "nominal" and r["drive_period_ms"].update(median=60.0), "drive period median 60.0 ms, configured 50"),
        (lambda n, r, c, p: n == "killed" and r.update(heartbeat_lost_at_s=None), "never saw the heartbeat stop"),
        (lambda n, r, c, p: n == "silent_start" and c.append(drive_line_engaged()), "silent_start: the runtime engaged (1 frames)"),
        (lambda n, r, c, p: n == "nominal" and r.update(counter_errors=3), "nominal: 0 bad checksums, 3 counter errors"),
        (lambda n, r, c, p: n == "buttons" and r.update(first_engaged_s=None), "buttons: the engage button never engaged the runtime"),
        (
            lambda n, r, c, p: n == "buttons" and r.update(first_engaged_s=2.0),
            "buttons: engaged at 2.0 s, before the button was pressed at 3.0 s",
        ),
        (lambda n, r, c, p: n == "buttons" and r.update(first_engaged_s=3.9), "buttons: engaged 900 ms after the press (> 420 ms)"),
        (
            lambda n, r, c, p: n == "buttons" and r.update(first_disengaged_after_engaged_s=None),
            "buttons: the cancel button never disengaged the runtime",
        ),
        (lambda n, r, c, p: n == "buttons" and r.update(guard_state=1), "buttons: final guard state 1, expected 0"),
        (
            lambda n, r, c, p: n == "fd" and c.append(drive_line(_DB, 2.0, 1, 0.3)),
            "fd: 5 of 6 DRIVE_COMMAND frames were CAN FD, expected all",
        ),
        (
            lambda n, r, c, p: n == "fd" and c.__setitem__(slice(5, None), []),
            "fd: 0 of 0 VEHICLE_SPEED frames were CAN FD, expected all",
        ),
        (lambda n, r, c, p: n == "v4l" and p.pop("uyvy"), "v4l: no probe of uyvy"),
        (lambda n, r, c, p: n == "v4l" and p["yuyv"].update(age_ms=None), "v4l yuyv: no driver timestamps"),
        (lambda n, r, c, p: n == "v4l" and p["yuyv"]["age_ms"].update(median=900.0), "v4l yuyv: frames 900.0 ms old on arrival (> 350 ms)"),
        (lambda n, r, c, p: n == "v4l" and p["bgr24"].update(width=320), "v4l bgr24: 320x360 frames, asked for 640x360"),
        (
            lambda n, r, c, p: n == "v4l" and p["rgb24"]["interval_ms"].update(median=200.0),
            "v4l rgb24: median interval 200.0 ms, the camera's period is 100 ms",
        ),
        # Red and blue swapped (a BGR frame read as RGB): the magenta bar
        # still reads right, the red one does not.
        (
            lambda n, r, c, p: n == "v4l" and p["bgr24"]["bands"].__setitem__(5, [0, 0, 193]),
            "v4l bgr24: bar 5 reads [0, 0, 193], expected channels lit as (1, 0, 0)",
        ),
        (
            lambda n, r, c, p: n == "v4l" and p["uyvy"]["bands"].__setitem__(0, [180, 180, 180]),
            "v4l uyvy: bars differ from rgb24's by 11 (> 6)",
        ),
        (lambda n, r, c, p: n == "v4l" and c.clear(), "v4l: the runtime never engaged on the V4L2 camera"),
    ],
)
def test_each_check_fails_naming_the_problem(tmp_path, db, plan, breaks, expect):
    write_run(tmp_path, db, plan, breaks)
    _, problems, _ = verdict.judge(tmp_path, db, {"timeouts": {"stale_periods": 30}}, plan, GUEST)
    assert any(expect in p for p in problems), problems
    assert len(problems) == 1, problems


def test_throttle_while_disengaged_and_missing_reports_are_problems(tmp_path, db, plan):
    def edit(name, r, lines, probes):
        if name == "override":
            lines.append(drive_line(db, 3.0, 0, 0.2))
        if name == "corrupted":
            (tmp_path / "corrupted.json").unlink(missing_ok=True)
            r.clear()

    write_run(tmp_path, db, plan, edit)
    (tmp_path / "corrupted.json").write_text("not json")
    _, problems, _ = verdict.judge(tmp_path, db, {}, plan, {"mode": "native"})
    assert "override: throttle while disengaged at 3.0" in problems
    assert "corrupted: no report" in problems


def test_main_writes_the_report_and_fails_on_a_problem(tmp_path, db, plan):
    write_run(tmp_path, db, plan, lambda n, r, c, p: n == "override" and r.update(guard_state=2))
    cfg = tmp_path / "cfg.toml"
    cfg.write_text("[timeouts]\nstale_periods = 10\n")
    args = ["verdict.py", str(tmp_path), str(DBC), str(cfg), str(HERE / "scenarios.txt"), json.dumps({"mode": "native"})]
    assert verdict.main(args) == 1
    report = json.loads((tmp_path / "hil-report.json").read_text())
    assert report["design_bounds_ms"]["speed_lost"] == 100 + 100 + 50
    assert report["scheduling_allowance_ms"] == 50
    write_run(tmp_path, db, plan)
    assert verdict.main(args) == 0


def test_a_camera_scenario_may_be_skipped_natively_but_not_in_the_guest(tmp_path, db, plan):
    def skip(name, r, lines, probes):
        if name == "v4l":
            r.clear()
            r["skipped"] = "no vivid capture device"
            probes.clear()

    write_run(tmp_path, db, plan, skip)
    _, problems, lines = verdict.judge(tmp_path, db, {}, plan, {"mode": "native"})
    assert problems == []
    assert "hil v4l: skipped (no vivid capture device)" in lines
    _, problems, _ = verdict.judge(tmp_path, db, {"timeouts": {"stale_periods": 30}}, plan, GUEST)
    assert problems == ["v4l: skipped in the guest (no vivid capture device)"]
