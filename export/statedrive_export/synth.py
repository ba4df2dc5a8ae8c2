"""``statedrive-export synth``: one generated CARLA100 episode, from the world.

A thin front of the driving world (``statedrive world collect``, `world`): one
episode of ``frames`` frames in Town01 (the training town), ClearNoon,
regular traffic (NoCrash's 20 vehicles and 50 pedestrians), the expert
driving a route drawn from ``seed``, without noise, written as CARLA100 writes
one (800 × 600 ``CentralRGB_*.png``, ``SegCentral_*.png``,
``measurements_*.json``, ``metadata.json``). It is the main job's drive and
the golden replay's input: the same seed gives the same episode, byte for
byte. An episode ends early at its goal; ``frames`` is the most it holds.

Counts and seeds are bounded: 1 to `MAX_FRAMES` frames, seeds 0 to
`config.MAX_SEED`. The episode is collected into a temporary folder beside
``out`` and moved into place at the end, so a failed run leaves nothing at
``out``; an ``out`` that exists is refused.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

from . import child
from .config import MAX_SEED
from .errors import EpisodeError, one_line

#: The longest episode generated (about 3 hours at 10 frames a second).
MAX_FRAMES = 100_000
#: The scene every synth episode is collected in.
SCENE = ("--town", "Town01", "--weather", "ClearNoon", "--density", "regular")


def synthesize(out: Path, frames: int, seed: int) -> int:
    """Write a generated episode of at most ``frames`` frames into ``out``; returns the count."""
    from .episode import Episode
    from .world import binary

    if not 1 <= frames <= MAX_FRAMES:
        raise EpisodeError(f"--frames: {frames} is outside 1..{MAX_FRAMES}")
    if not 0 <= seed <= MAX_SEED:
        raise EpisodeError(f"--seed: {seed} is outside 0..{MAX_SEED}")
    out = Path(out)
    if out.exists():
        raise EpisodeError(f"{out}: exists; refusing to overwrite an episode")
    tmp = out.parent / f".{out.name}.tmp-{os.getpid()}"
    try:
        shutil.rmtree(tmp, ignore_errors=True)
        out.parent.mkdir(parents=True, exist_ok=True)
        exe = binary()
        args = ["world", "collect", *SCENE, "--episodes", "1", "--frames", str(frames), "--seed", str(seed), "--out", str(tmp)]
        done = child.run([exe, *args], capture=True)
        if done.returncode != 0:
            raise EpisodeError(f"{out}: {child.failure([exe, *args], done)}")
        if out.exists():
            raise EpisodeError(f"{out}: exists; refusing to overwrite an episode")
        (tmp / "episode_00000").rename(out)
    except OSError as e:
        raise EpisodeError(f"{out}: cannot write the episode ({one_line(e)})") from None
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return len(Episode(out))
