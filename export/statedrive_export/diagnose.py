"""What the state token holds: in a closed-loop episode and in training data, side by side.

Owns the instruments behind the inertia diagnosis:

- `episode_start` — the first ticks of a closed-loop episode (a
  ``statedrive world benchmark`` folder): the guard's mode, the state token
  the policy was fed (speed, previous steer, throttle, brake), the policy's
  raw controls, what the guard sent and the shadow expert's label for the
  same state;
- `online_error` — the policy against the shadow expert over the episodes'
  engaged ticks: MAE per control, and per regime (the car still or moving,
  the expert going or braking), with where each episode first left the
  expert (the score's ``shadow.diverged_at_s``);
- `data_starts` and `data_move_offs` — what the training data's state token
  holds on the first frames of its episodes and on the frames where the
  expert moves off after a stop (a light turning green, a leader moving
  off), as means over the episodes and over the move-offs;
- `stationary` — how much of the data stands still, and how much of that
  is the expert moving off (the frames a copycat never learns from);
- `coherency` — how often the guard's CCM check would fire on an agent's
  ticks under each candidate rule (threshold and persistence): the data
  the guard's defaults were chosen from;
- `copycat` — a trained model on the data's frames, by what the state
  token tells it: where the expert starts braking while moving (the
  previous brake off) against where it already brakes, and where it moves
  off after a stop against where it already throttles. A model that reads
  its pedals off the state token brakes only once it braked, and moves off
  only once it throttled.

``statedrive-export diagnose`` prints them as Markdown. Reads files, writes
nothing.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from .closed_loop import _read
from .config import COMMANDS
from .config import STILL_SPEED as STILL
from .data import Samples

#: Moving, for the braking regimes: above this speed (m/s), a brake is a slow-down, not a hold.
MOVING = 2.0
#: A pedal "on" in the labels and the state token.
PEDAL_ON = 0.5
#: A pedal "off" in the state token (the guard's pedal epsilon).
PEDAL_OFF = 0.05
#: Steering, for the steering regimes: the label's magnitude above this
#: (the expert's steer changes by at most about 0.05 a tick, so an onset is
#: the tick that crosses it).
STEERING = 0.15


def _f(v: Any, k: int | None = None) -> float:
    if v is None:
        return float("nan")
    return float(v[k]) if k is not None else float(v)


def episode_start(episode: Path, ticks: int = 12) -> str:
    """The first ``ticks`` ticks of a closed-loop episode, as a Markdown table."""
    _, rows = _read(Path(episode))
    head = "| t s | mode | state: speed, steer, throttle, brake | raw: steer, throttle, brake | sent | shadow expert |"
    lines = [head, "|---:|---|---|---|---|---|"]
    for r in rows[:ticks]:
        state = r.get("state")
        lines.append(
            f"| {r['time']:.2f} | {r['mode']} | "
            + (", ".join(f"{v:.2f}" for v in state) if state else "–")
            + " | "
            + (", ".join(f"{v:.2f}" for v in r["raw"]) if r.get("raw") else "–")
            + " | "
            + ", ".join(f"{v:.2f}" for v in r["guarded"])
            + " | "
            + (", ".join(f"{v:.2f}" for v in r["expert"]) if r.get("expert") else "–")
            + " |"
        )
    return "\n".join(lines)


def online_error(episodes: Sequence[Path]) -> str:
    """The policy against the shadow expert on engaged ticks, by regime."""
    regimes = {
        "all": lambda r: True,
        "car still, expert goes": lambda r: r["speed"] < STILL and r["expert"][1] > 0.0,
        "car still, expert brakes": lambda r: r["speed"] < STILL and r["expert"][2] > 0.0,
        "car moving": lambda r: r["speed"] >= STILL,
    }
    sums = {k: [np.zeros(3), 0] for k in regimes}
    diverged = []
    for ep in episodes:
        doc, rows = _read(Path(ep))
        shadow = doc["score"].get("shadow", {})
        diverged.append(shadow.get("diverged_at_s"))
        for r in rows:
            if r.get("mode") != "engaged" or not r.get("raw") or not r.get("expert"):
                continue
            err = np.abs(np.asarray(r["raw"], float) - np.asarray(r["expert"], float))
            for k, keep in regimes.items():
                if keep(r):
                    sums[k][0] += err
                    sums[k][1] += 1
    lines = ["| engaged ticks | n | MAE steer | MAE throttle | MAE brake |", "|---|---:|---:|---:|---:|"]
    for k, (s, n) in sums.items():
        m = s / max(n, 1)
        lines.append(f"| {k} | {n} | {m[0]:.3f} | {m[1]:.3f} | {m[2]:.3f} |")
    left = [d for d in diverged if d is not None]
    lines.append("")
    lines.append(
        f"{len(left)} of {len(diverged)} episode(s) left the expert (pedals more than 0.5 apart for 1 s)"
        + (f"; first at {min(left):.1f} s, median {float(np.median(left)):.1f} s" if left else "")
    )
    return "\n".join(lines)


#: The coherency rules `coherency` tries: (stop threshold, ticks in a row).
RULES = ((0.5, 1), (0.5, 3), (0.5, 10), (0.7, 1), (0.7, 3), (0.7, 5), (0.9, 1), (0.9, 3))


def coherency(episodes: Sequence[Path], margin: float = 0.0, rules: Sequence[tuple[float, int]] = RULES) -> str:
    """How often the guard's CCM check would fire on the engaged ticks of
    ``episodes`` under each rule: a stop intention at or above the
    threshold, the car moving, the CCM's next speed (from the trace) at
    least ``speed − margin``, on that many ticks in a row."""
    counts = dict.fromkeys(rules, 0)
    total = 0
    for ep in episodes:
        _, rows = _read(Path(ep))
        runs = dict.fromkeys(rules, 0)
        for r in rows:
            if r.get("mode") != "engaged" or r.get("stop") is None or r.get("ccm") is None:
                runs = dict.fromkeys(rules, 0)
                continue
            total += 1
            moving_on = r["speed"] >= STILL and r["ccm"] >= r["speed"] - margin
            for rule in rules:
                tau, ticks = rule
                runs[rule] = runs[rule] + 1 if moving_on and max(r["stop"]) >= tau else 0
                counts[rule] += runs[rule] >= ticks
    lines = [f"| stop threshold | ticks in a row | fires on (of {total} engaged ticks) |", "|---:|---:|---:|"]
    for (tau, ticks), n in counts.items():
        lines.append(f"| {tau:.1f} | {ticks} | {100 * n / max(total, 1):.2f} % |")
    return "\n".join(lines)


def _starts(s: Samples) -> np.ndarray:
    """The first row of every episode."""
    return np.flatnonzero(np.r_[True, s.episode[1:] != s.episode[:-1]])


def move_offs(s: Samples) -> np.ndarray:
    """Rows where the expert moves off after a stop within an episode: the
    car still, the previous applied brake on, the label throttling."""
    first = np.zeros(len(s), bool)
    first[_starts(s)] = True
    return np.flatnonzero(~first & (s.speed < STILL) & (s.previous[:, 2] > 0.5) & (s.controls[:, 1] > 0.0))


def _frames_table(s: Samples, anchors: np.ndarray, frames: int, title: str) -> str:
    lines = [
        f"{title}: {len(anchors)} anchor(s), means over them",
        "",
        "| frame | speed m/s | prev steer | prev throttle | prev brake | label throttle | label brake |",
        "|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for k in range(frames):
        inside = anchors[anchors + k < len(s)]
        rows = (inside + k)[s.episode[inside + k] == s.episode[inside]]
        if not len(rows):
            break
        p = s.previous[rows].mean(axis=0)
        c = s.controls[rows].mean(axis=0)
        lines.append(f"| {k} | {s.speed[rows].mean():.2f} | {p[0]:.2f} | {p[1]:.2f} | {p[2]:.2f} | {c[1]:.2f} | {c[2]:.2f} |")
    return "\n".join(lines)


def data_starts(s: Samples, frames: int = 12) -> str:
    """The state token on the first ``frames`` frames of the episodes."""
    return _frames_table(s, _starts(s), frames, "episode starts")


def data_move_offs(s: Samples, frames: int = 12) -> str:
    """The state token from each move-off after a stop on."""
    return _frames_table(s, move_offs(s), frames, "move-offs after a stop (the car still, previous brake on, the expert throttling)")


def stationary(s: Samples) -> str:
    """How the still frames split: held by the expert, moving off, starts."""
    still = s.speed < STILL
    n = len(s)
    held = still & (s.controls[:, 2] > 0.0)
    going = still & (s.controls[:, 1] > 0.0)
    offs = len(move_offs(s))
    starts = len(_starts(s))
    return "\n".join(
        [
            "| frames | n | share |",
            "|---|---:|---:|",
            f"| all | {n} | 100 % |",
            f"| still (< {STILL} m/s) | {int(still.sum())} | {100 * still.mean():.1f} % |",
            f"| still, the expert braking | {int(held.sum())} | {100 * held.mean():.1f} % |",
            f"| still, the expert throttling | {int(going.sum())} | {100 * going.mean():.1f} % |",
            f"| episode starts | {starts} | {100 * starts / max(n, 1):.2f} % |",
            f"| move-offs after a stop | {offs} | {100 * offs / max(n, 1):.2f} % |",
        ]
    )


def copycat_regimes(s: Samples) -> list[tuple[str, int, np.ndarray]]:
    """The rows of each regime: (what, which control, rows)."""
    moving = s.speed > MOVING
    brake_label = s.controls[:, 2] > PEDAL_ON
    first = np.zeros(len(s), bool)
    first[_starts(s)] = True
    still_go = (s.speed < STILL) & (s.controls[:, 1] > 0.0) & ~first
    return [
        (
            "the expert starts braking, moving (previous brake off)",
            2,
            np.flatnonzero(moving & brake_label & (s.previous[:, 2] < PEDAL_OFF)),
        ),
        ("the expert brakes on, moving (previous brake on)", 2, np.flatnonzero(moving & brake_label & (s.previous[:, 2] > PEDAL_ON))),
        ("the expert moves off, still (previous brake on)", 1, move_offs(s)),
        ("the expert throttles on, still (previous throttle on)", 1, np.flatnonzero(still_go & (s.previous[:, 1] > PEDAL_ON))),
        (
            "the expert starts steering, moving (previous steer under the threshold)",
            0,
            np.flatnonzero(moving & (np.abs(s.controls[:, 0]) > STEERING) & (np.abs(s.previous[:, 0]) <= STEERING)),
        ),
        (
            "the expert steers on, moving (previous steer over the threshold)",
            0,
            np.flatnonzero(moving & (np.abs(s.controls[:, 0]) > STEERING) & (np.abs(s.previous[:, 0]) > STEERING)),
        ),
    ]


def copycat(s: Samples, agent: Any, batch: int = 64) -> str:
    """The model's pedal against the label in each `copycat_regimes` regime.

    ``agent`` is a trained `Agent` (or any module with its forward:
    image [B, 3, 88, 200] in 0–1, state [B, 4], command index [B] →
    ``{"controls": [B, 3]}``), run on the regimes' rows only, as training
    feeds it (the recorded state token, no noise)."""
    import torch

    names = list(agent.cfg.commands)
    code = {c: names.index(n) for n, c in COMMANDS if n in names}
    control = ("steer", "throttle", "brake")
    lines = [
        "| regime | frames | pedal | label mean | model mean | MAE |",
        "|---|---:|---|---:|---:|---:|",
    ]
    for what, k, rows in copycat_regimes(s):
        rows = rows[np.isin(s.command[rows], list(code))]
        if not len(rows):
            lines.append(f"| {what} | 0 | {control[k]} | – | – | – |")
            continue
        got = np.zeros(len(rows), np.float64)
        with torch.no_grad():
            for i in range(0, len(rows), batch):
                r = rows[i : i + batch]
                image = torch.from_numpy(np.ascontiguousarray(s.images[r])).permute(0, 3, 1, 2).float().div_(255.0)
                state = torch.from_numpy(np.concatenate([s.speed[r, None], s.previous[r]], axis=1).astype(np.float32))
                index = torch.tensor([code[int(c)] for c in s.command[r]], dtype=torch.long)
                got[i : i + len(r)] = agent(image, state, index)["controls"][:, k].double().numpy()
        want = s.controls[rows, k].astype(np.float64)
        # Steer is signed: its means are of the magnitude, and the model's along the label's sign.
        shown = (np.abs(want), got * np.sign(want)) if k == 0 else (want, got)
        label = f"|{control[k]}|" if k == 0 else control[k]
        lines.append(
            f"| {what} | {len(rows)} | {label} | {shown[0].mean():.3f} | {shown[1].mean():.3f} | {np.abs(got - want).mean():.3f} |"
        )
    return "\n".join(lines)


#: The speed a still frame is given in the stop probe (m/s; the state token's speed input).
PROBE_SPEED = 5.0


def _stop_of(s: Samples, agent: Any, rows: np.ndarray, speed: float | None, batch: int = 64) -> np.ndarray:
    """The model's stop intentions on ``rows``, with the state token as
    recorded (``speed`` None) or its speed replaced by ``speed``."""
    import torch

    names = list(agent.cfg.commands)
    code = {c: names.index(n) for n, c in COMMANDS if n in names}
    out = np.zeros((len(rows), 3), np.float64)
    with torch.no_grad():
        for i in range(0, len(rows), batch):
            r = rows[i : i + batch]
            image = torch.from_numpy(np.ascontiguousarray(s.images[r])).permute(0, 3, 1, 2).float().div_(255.0)
            v = s.speed[r, None] if speed is None else np.full((len(r), 1), speed, np.float32)
            state = torch.from_numpy(np.concatenate([v, s.previous[r]], axis=1).astype(np.float32))
            index = torch.tensor([code[int(c)] for c in s.command[r]], dtype=torch.long)
            out[i : i + len(r)] = agent(image, state, index)["stop"].double().numpy()
    return out


def stop_speed(s: Samples, agent: Any) -> str:
    """The stop/go stage against the state token's speed: on the frames
    where the car stands and the expert goes, and on the frames where it
    moves (those the labels stop for, and the others), the share of each
    stop intention above 0.5, as recorded and with the speed replaced
    (still frames given `PROBE_SPEED`, moving ones 0). A stage that reads
    the image changes little; one that reads "still" as "stop" follows the
    speed."""
    if s.stop is None:
        return "(the data holds no stop labels)"
    names = list(agent.cfg.commands)
    known = np.isin(s.command, [c for n, c in COMMANDS if n in names])
    label = s.stop > 0.5
    still = (s.speed < STILL) & known
    moving = (s.speed > MOVING) & known
    regimes = [
        ("still, the expert goes", np.flatnonzero(still & (s.controls[:, 1] > 0.0) & (s.controls[:, 2] < PEDAL_OFF)), PROBE_SPEED),
        ("still, the expert brakes", np.flatnonzero(still & (s.controls[:, 2] > PEDAL_ON)), PROBE_SPEED),
        ("moving, the labels stop for a light", np.flatnonzero(moving & label[:, 0]), 0.0),
        ("moving, the labels stop for nothing", np.flatnonzero(moving & ~label.any(axis=1)), 0.0),
    ]
    lines = [
        "| frames | n | labels say stop: light / pedestrian / vehicle % | model, as recorded % | model, the speed replaced % |",
        "|---|---:|---|---|---|",
    ]
    for what, rows, speed in regimes:
        if not len(rows):
            lines.append(f"| {what} | 0 | – | – | – |")
            continue
        rows = rows[:: max(1, len(rows) // 2000)]

        def pct(a: np.ndarray) -> str:
            return " / ".join(f"{100 * v:.0f}" for v in a.mean(axis=0))

        rec, swapped = _stop_of(s, agent, rows, None) > 0.5, _stop_of(s, agent, rows, speed) > 0.5
        lines.append(f"| {what} (speed replaced by {speed:g} m/s) | {len(rows)} | {pct(label[rows])} | {pct(rec)} | {pct(swapped)} |")
    return "\n".join(lines)


def report(episodes: Sequence[Path], samples: Samples | None, ticks: int = 12, agent: Any = None) -> str:
    """Every table the inputs allow, as one Markdown text."""
    parts: list[str] = []
    if episodes:
        parts += ["## The closed loop: the first ticks of " + str(episodes[0]), "", episode_start(episodes[0], ticks), ""]
        parts += [f"## The policy against the shadow expert ({len(episodes)} episode(s))", "", online_error(episodes), ""]
        parts += ["## The guard's CCM check under other rules", "", coherency(episodes), ""]
    if samples is not None:
        parts += ["## The training data's state token", "", data_starts(samples, ticks), "", data_move_offs(samples, ticks), ""]
        parts += ["## Still frames", "", stationary(samples), ""]
        if agent is not None:
            parts += ["## The model's pedals by what the state token tells it", "", copycat(samples, agent), ""]
            parts += ["## The stop/go stage against the speed", "", stop_speed(samples, agent), ""]
    return "\n".join(parts)


def scores(out: Path) -> list[Path]:
    """Every episode folder (with a score) under a benchmark's agent folder."""
    return sorted(p.parent for p in Path(out).glob("*/score.json") if json.loads(p.read_text()).get("score"))
