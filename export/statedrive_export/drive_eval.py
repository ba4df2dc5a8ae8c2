"""Checkpoints judged by driving: a small closed-loop evaluation during training.

Owns `evaluate`: the agent as it is now, exported to a bundle, driven by
``statedrive world benchmark`` (lockstep, through the runtime: camera, CAN,
guard) on a few fixed episodes of ``nocrash-small`` (``[drive]`` in the
training config: which episodes, their time limit, the suite's seed), and
the figures that come of it, for ``metrics.jsonl``:

- ``drive_success``: the share of episodes that reached the goal;
- ``drive_completion``: the mean route completion (1 for a success), the
  measure ``drive.select = "driving"`` keeps the best checkpoint by;
- ``drive_inertia``: the share of episodes with an inertia event;
- ``drive_collisions``, ``drive_red_lights``: counts;
- ``drive_online_mae_*``: the policy against the shadow expert (the online
  error per control), over the engaged ticks of every episode;
- ``drive_episodes``, ``drive_seconds`` (wall).

These are also the online figures the paper's offline/online correlation
needs (Pearson, over checkpoints). Writes the bundle and the benchmark's
folders under the run (``RUN/drive/epoch-NNN/bundle`` and
``RUN/drive/epoch-NNN/closed-loop``); runs the ``statedrive`` binary
(`world.binary`), and fails with its message if that fails.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

from . import child
from .bundle import write_bundle
from .errors import TrainError, one_line
from .model import Agent
from .train_config import DriveConfig

#: The agent's name under the evaluation's folder.
NAME = "model"
#: The benchmark's folder under the evaluation's (``RUN/drive/epoch-NNN/closed-loop/model/EPISODE``).
DRIVEN = "closed-loop"


def command(cfg: DriveConfig, bundle: Path, out: Path, exe: Path) -> list[str]:
    """The benchmark's command line."""
    only = [a for part in cfg.episodes.split(",") for a in ("--only", part)]
    return [
        str(exe),
        "world",
        "benchmark",
        "--bundle",
        str(bundle),
        "--name",
        NAME,
        "--suite",
        "nocrash-small",
        "--seed",
        str(cfg.suite_seed),
        *only,
        "--time-limit",
        f"{cfg.time_limit:g}",
        "--jobs",
        str(cfg.jobs),
        "--out",
        str(out),
    ]


def summarise(folder: Path) -> dict[str, float]:
    """The figures of every episode under ``folder`` (a benchmark's agent folder)."""
    scores = []
    for p in sorted(Path(folder).glob("*/score.json")):
        try:
            scores.append(json.loads(p.read_text())["score"])
        except (OSError, ValueError, KeyError) as e:
            raise TrainError(f"{p}: not a benchmark score ({one_line(e)})") from None
    n = len(scores)
    if n == 0:
        raise TrainError(f"{folder}: the closed-loop evaluation drove no episode")
    out: dict[str, float] = {
        "drive_episodes": float(n),
        "drive_success": sum(s["outcome"] == "success" for s in scores) / n,
        "drive_completion": sum(1.0 if s["outcome"] == "success" else float(s["completion"]) for s in scores) / n,
        "drive_inertia": sum(bool(s["inertia"]) for s in scores) / n,
        "drive_collisions": float(sum(s["outcome"] == "collision" for s in scores)),
        "drive_red_lights": float(sum(int(s["red_lights"]) for s in scores)),
    }
    ticks = sum(int(s.get("shadow", {}).get("ticks", 0)) for s in scores)
    if ticks:
        for i, name in enumerate(("steer", "throttle", "brake")):
            out[f"drive_online_mae_{name}"] = sum(s["shadow"]["mae"][i] * s["shadow"]["ticks"] for s in scores) / ticks
    return out


def evaluate(agent: Agent, cfg: DriveConfig, folder: Path, exe: Path, provenance: dict[str, Any]) -> dict[str, float]:
    """Drive ``agent`` on ``cfg``'s episodes into ``folder``; its figures."""
    folder = Path(folder)
    bundle = folder / "bundle"
    was_training = agent.training
    t0 = time.perf_counter()
    try:
        write_bundle(agent, bundle, provenance)
    finally:
        agent.train(was_training)
    # The benchmark's folder holds agents only: beside it, the bundle's
    # branch folders would be read as an agent's unfinished episodes.
    driven = folder / DRIVEN
    argv = command(cfg, bundle, driven, exe)
    done = child.run(argv, capture=True)
    if done.returncode != 0:
        raise TrainError(f"the closed-loop evaluation in {folder} failed: {child.failure(argv, done)}")
    out = summarise(driven / NAME)
    out["drive_seconds"] = time.perf_counter() - t0
    return out


def last_metrics(run: Path) -> dict[str, Any]:
    """The last epoch's row of a run's ``metrics.jsonl`` that was driven
    (the last row when none was)."""
    path = Path(run) / "metrics.jsonl"
    try:
        rows = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    except (OSError, ValueError) as e:
        raise TrainError(f"{path}: not a run's metrics ({one_line(e)})") from None
    if not rows:
        raise TrainError(f"{path}: no epoch yet")
    driven = [r for r in rows if "drive_completion" in r]
    return driven[-1] if driven else rows[-1]


def _run_name(run: Path) -> str:
    """A run folder's name in tables: its own, or its parent's when it is called ``run``."""
    return run.parent.name if run.name == "run" and run.parent.name else run.name


def runs_table(runs: list[Path]) -> str:
    """One row per run: its offline and its closed-loop figures, side by side."""
    head = (
        "| run | epoch | val MAE steer / throttle / brake | episodes | success % | completion % | inertia % | "
        "collisions | red lights | online MAE steer / throttle / brake |"
    )
    lines = [head, "|---|---:|---|---:|---:|---:|---:|---:|---:|---|"]
    for run in runs:
        m = last_metrics(run)

        def f(key: str, scale: float = 1.0, digits: int = 3, m: dict[str, Any] = m) -> str:
            v = m.get(key)
            return "–" if v is None else f"{scale * float(v):.{digits}f}"

        lines.append(
            f"| {_run_name(Path(run))} | {m.get('epoch', '–')} | "
            f"{f('val_mae_steer')} / {f('val_mae_throttle')} / {f('val_mae_brake')} | {f('drive_episodes', digits=0)} | "
            f"{f('drive_success', 100, 0)} | {f('drive_completion', 100, 0)} | {f('drive_inertia', 100, 0)} | "
            f"{f('drive_collisions', digits=0)} | {f('drive_red_lights', digits=0)} | "
            f"{f('drive_online_mae_steer')} / {f('drive_online_mae_throttle')} / {f('drive_online_mae_brake')} |"
        )
    return "\n".join(lines)
