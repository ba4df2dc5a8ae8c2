"""Plots of closed-loop episodes: what ``statedrive world benchmark`` wrote.

Owns `plot_episode`, which reads an episode folder (``score.json`` and
``trace.jsonl``, one line per runtime tick) and draws, over the episode's
time, the speed, the steer, throttle and brake (the policy's raw outputs,
what the guard sent and, dotted, the shadow expert's labels for the same
state), the three stop intentions (dotted: the expert's), and the guard's mode
with the ticks where it intervened, titled with the episode's outcome.
Reads files and writes one PNG (matplotlib, Agg); never drives anything.

Also `examples` (one episode of each outcome per agent, the ones
``scripts/benchmark.sh`` plots) and `splice` / `tables` (a benchmark's
tables put between a document's markers, so that the
docs' tables come from the benchmark's files, never typed).
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any

from . import files
from .errors import InputError, one_line

MODES = ("disengaged", "engaged", "soft_disable", "fault")


#: The largest score.json and trace.jsonl read (the longest suite episode's trace is a few MB).
SCORE_LIMIT = 16 * files.MIB
TRACE_LIMIT = 256 * files.MIB
TRACE_LINE_LIMIT = 64 * files.KIB
#: Trace fields drawn, and how many numbers each holds (None: a number).
_TRACE_NUMBERS = {"time": None, "speed": None, "raw": 3, "guarded": 3, "stop": 3, "expert": 3, "expert_stop": 3}


def _finite(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _check_row(row: Any) -> str | None:
    """Why a trace row cannot be drawn, or None."""
    if not isinstance(row, dict):
        return "not an object"
    for key, n in _TRACE_NUMBERS.items():
        v = row.get(key)
        if v is None and key not in ("time", "speed"):
            continue
        if n is None:
            if not _finite(v):
                return f"field {key!r} is not a finite number"
        elif not (isinstance(v, list) and len(v) == n and all(_finite(x) for x in v)):
            return f"field {key!r} is not {n} finite numbers"
    if not isinstance(row.get("mode", ""), str):
        return "field 'mode' is not a string"
    return None


def _read(episode: Path) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    score_path, trace_path = episode / "score.json", episode / "trace.jsonl"
    for p in (score_path, trace_path):
        if not p.exists():
            raise InputError(f"{p}: missing (not an episode folder of `statedrive world benchmark`)")
    score = files.read_json(score_path, SCORE_LIMIT)
    rows = []
    for n, line in files.read_lines(trace_path, TRACE_LIMIT, TRACE_LINE_LIMIT):
        if not line.strip():
            continue
        row = files.loads(line, f"{trace_path}:{n}")
        why = _check_row(row)
        if why:
            raise InputError(f"{trace_path}:{n}: not a trace row: {why}")
        rows.append(row)
    if not rows:
        raise InputError(f"{trace_path}: no ticks")
    if not isinstance(score, dict) or not isinstance(score.get("score"), dict):
        raise InputError(f"{score_path}: no `score` object")
    return score, rows


def plot_episode(episode: Path, out: Path | None = None) -> Path:
    """Draw `episode`'s plot into `out` (default ``EPISODE/plot.png``); returns the path."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    doc, rows = _read(episode)
    out = out or episode / "plot.png"
    s = doc["score"]
    t = [r["time"] for r in rows]

    def col(key: str, i: int) -> list[float]:
        return [r[key][i] if r.get(key) is not None else math.nan for r in rows]

    fig, ax = plt.subplots(5, 1, figsize=(10, 9), sharex=True)
    ax[0].plot(t, [r["speed"] * 3.6 for r in rows], color="k")
    ax[0].set_ylabel("speed, km/h")
    ax[1].plot(t, col("raw", 0), color="tab:gray", lw=0.8, label="policy")
    ax[1].plot(t, col("guarded", 0), color="tab:blue", label="sent")
    if any(r.get("expert") for r in rows):
        ax[1].plot(t, col("expert", 0), color="k", lw=0.8, ls=":", label="shadow expert")
    ax[1].set_ylabel("steer")
    ax[1].set_ylim(-1.05, 1.05)
    ax[1].legend(fontsize=7, loc="upper right")
    for i, (name, c) in enumerate((("throttle", "tab:green"), ("brake", "tab:red")), start=1):
        ax[2].plot(t, col("raw", i), color=c, lw=0.8, alpha=0.5, label=f"{name} (policy)")
        ax[2].plot(t, col("guarded", i), color=c, label=f"{name} (sent)")
        if any(r.get("expert") for r in rows):
            ax[2].plot(t, col("expert", i), color=c, lw=0.8, ls=":", label=f"{name} (shadow expert)")
    ax[2].set_ylabel("pedals")
    ax[2].set_ylim(-0.05, 1.05)
    ax[2].legend(fontsize=7, loc="upper right", ncol=2)
    for i, (name, c) in enumerate((("traffic light", "tab:blue"), ("pedestrian", "tab:orange"), ("vehicle", "tab:green"))):
        ax[3].plot(t, col("stop", i), color=c, label=name)
        if any(r.get("expert_stop") for r in rows):
            ax[3].plot(t, col("expert_stop", i), color=c, lw=0.8, ls=":")
    ax[3].set_ylabel("stop intention")
    ax[3].set_ylim(-0.05, 1.05)
    ax[3].legend(fontsize=7, loc="upper right", ncol=3)
    ax[4].step(t, [MODES.index(r["mode"]) if r["mode"] in MODES else math.nan for r in rows], where="post", color="k")
    hit = [(r["time"], MODES.index(r["mode"]) if r["mode"] in MODES else 0) for r in rows if r.get("interventions")]
    if hit:
        ax[4].scatter(*zip(*hit, strict=True), s=4, color="tab:orange", label="guard intervened")
        ax[4].legend(fontsize=7, loc="upper right")
    ax[4].set_yticks(range(len(MODES)), MODES)
    ax[4].set_ylabel("guard")
    ax[4].set_xlabel("time, s")
    if s.get("inertia_at_s") is not None:
        for a in ax:
            a.axvline(s["inertia_at_s"], color="tab:purple", ls="--", lw=0.8)
    outcome = s.get("outcome", "?") + (f" ({s['collision']})" if s.get("collision") else "") + (", inertia" if s.get("inertia") else "")
    fig.suptitle(
        f"{doc.get('agent', '?')} · {doc.get('episode', episode.name)}: {outcome}; "
        f"{100 * s.get('completion', 0):.0f} % of {s.get('route_m', 0):.0f} m, {s.get('red_lights', 0)} red light(s)",
        fontsize=10,
    )
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    files.check_target(out)
    tmp = out.with_name(f".{out.name}.tmp-{os.getpid()}.png")
    fig.savefig(tmp, dpi=80)
    plt.close(fig)
    files.replace(tmp, out)
    return out


def examples(out: Path) -> list[Path]:
    """One episode of each outcome (success, collision, time-out) per agent
    under a benchmark's folder ``out``, the first in name order of each."""
    found: list[Path] = []
    for agent in sorted(p for p in Path(out).iterdir() if p.is_dir() and not p.name.startswith(".")):
        seen: set[str] = set()
        for f in sorted(agent.glob("*/score.json")):
            try:
                outcome = json.loads(f.read_text())["score"]["outcome"]
            except (OSError, ValueError, KeyError, TypeError) as e:
                raise InputError(f"{f}: not a benchmark score: {one_line(e)}") from e
            if outcome not in seen:
                seen.add(outcome)
                found.append(f.parent)
    return found


def begin_marker(block: str) -> str:
    return f"<!-- tables:{block} -->"


def end_marker(block: str) -> str:
    return f"<!-- /tables:{block} -->"


def splice(document: str, block: str, text: str) -> str:
    """``document`` with what lies between its markers for ``block``
    (``<!-- tables:BLOCK -->`` … ``<!-- /tables:BLOCK -->``) replaced by
    ``text``; an error when the markers are not there once each, in order."""
    begin, end = begin_marker(block), end_marker(block)
    if document.count(begin) != 1 or document.count(end) != 1 or document.index(begin) > document.index(end):
        raise InputError(f"the document has no single {begin} … {end} pair to put the tables between")
    head, rest = document.split(begin, 1)
    _, tail = rest.split(end, 1)
    return f"{head}{begin}\n{text.strip()}\n{end}{tail}"


def tables(report: Path, note: str = "") -> str:
    """The tables of a benchmark's ``report.md`` (its title and count lines
    left out), with ``note`` first."""
    lines = Path(report).read_text().splitlines()
    if not lines or not lines[0].startswith("# Closed-loop benchmark"):
        raise InputError(f"{report}: not a report of `statedrive world report`")
    body = "\n".join(lines[1:]).strip()
    if body.split("\n", 1)[0].endswith("episode(s)."):
        body = body.split("\n", 1)[1].strip()
    return f"{note.strip()}\n\n{body}" if note.strip() else body


def splice_files(paths: list[Path], block: str, text: str) -> None:
    """`splice` into each file of ``paths``, all or none: every file is read
    and spliced before any is written (a file without the markers leaves
    every file as it was), each written atomically."""
    done: list[tuple[Path, str]] = []
    for path in map(Path, paths):
        if not path.is_file() or path.is_symlink():
            raise InputError(f"{path}: not a regular file to put tables into")
        try:
            done.append((path, splice(files.read_text(path, 16 * files.MIB), block, text)))
        except InputError as e:
            raise InputError(f"{path}: {e}") from None
    for path, new in done:
        tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
        tmp.write_text(new)
        files.replace(tmp, path)


def splice_file(path: Path, block: str, text: str) -> None:
    """`splice` into the file ``path``, written atomically."""
    splice_files([path], block, text)


def summary(episode: Path) -> str:
    """A closed-loop episode's score in a few lines: how it ended, how far,
    what happened on the way, the runtime's part, the shadow expert."""
    doc, rows = _read(Path(episode))
    s = doc["score"]
    outcome = s.get("outcome", "?") + (f" ({s['collision']})" if s.get("collision") else "") + (", inertia" if s.get("inertia") else "")
    lines = [
        f"{doc.get('agent', '?')} · {doc.get('episode', Path(episode).name)} ({doc.get('town', '?')}, {doc.get('weather_name', '?')}, {doc.get('task', '?')}): {outcome}",
        f"   {100 * float(s.get('completion', 0)):.0f} % of {float(s.get('route_m', 0)):.0f} m in {float(s.get('time_s', 0)):.1f} s "
        f"(time-out {float(s.get('timeout_s', 0)):.0f} s), {float(s.get('distance_m', 0)):.0f} m driven, "
        f"{s.get('red_lights', 0)} red light(s) of {s.get('lights_crossed', 0)} crossed, "
        f"{s.get('lane_invasions', 0)} lane / {s.get('sidewalk_invasions', 0)} sidewalk invasion(s)",
        f"   runtime: {s.get('ticks', 0)} ticks ({s.get('engaged_ticks', 0)} engaged), {s.get('drive_frames', 0)} drive commands read, "
        f"{s.get('bad_runtime_frames', 0)} bad, {s.get('rx_rejects', 0)} frames rejected; {len(rows)} trace rows",
    ]
    shadow = s.get("shadow") or {}
    if shadow.get("ticks"):
        mae = shadow.get("mae", [math.nan] * 3)
        left = shadow.get("diverged_at_s")
        lines.append(
            f"   against the shadow expert: MAE steer {mae[0]:.3f}, throttle {mae[1]:.3f}, brake {mae[2]:.3f}; "
            + (f"left it at {left:.1f} s" if left is not None else "never left it")
        )
    return "\n".join(lines)
