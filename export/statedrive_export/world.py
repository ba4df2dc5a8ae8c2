"""The driving world from the training side: ``statedrive-export world``.

The world itself is Rust (``statedrive world``, the ``statedrive`` binary
built with the ``world`` feature), so that the frames the model trains on and
the frames the runtime drives on come from one renderer. This module finds
that binary (``$STATEDRIVE_BIN``, else ``statedrive`` on ``PATH``), forwards
``collect`` and ``show`` to it, and writes the paper's second format:

**CoRL2017** (the imitation-learning dataset): ``data_NNNNN.h5`` files of
`SAMPLES_PER_FILE` samples each, written with h5py, holding ``rgb``
``(200, 88, 200, 3)`` uint8 (the central camera, preprocessed to 200 × 88 by
the runtime's own preprocessing: the world's compact form) and ``targets``
``(200, 28)`` float32, one row per sample in the dataset's documented column
order (`COLUMNS`). Units as the released files have them: speed in km/h
(the maintainers: "Km/h"), positions in centimetres and times in
milliseconds (as the released rows read), collisions in kg·m/s (CARLA
0.8's), the command as CARLA's planner codes it (2 follow, 3 left, 4 right,
5 straight; a goal's 0 is written as 2), noise 1 when any noise was applied,
camera 1 (the central one) and angle 0. Episodes are packed in order, frame
by frame; the samples left over after the last full file are not written
(every file holds exactly 200, as every released one does) and are counted.
With ``--shard I/N`` the files are numbered ``k · N + I``, so shards never
collide.

`read_corl2017` is the reader's check: a file that is not HDF5, lacks
``rgb`` or ``targets``, or has other shapes or types is refused with an
error naming the file.
"""

from __future__ import annotations

import os
import shutil
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from . import child
from .episode import Episode, load_rgb
from .errors import EpisodeError, InputError, one_line

#: The ``targets`` columns of CoRL2017's HDF5 files, in order (the dataset's README).
COLUMNS = (
    "steer",
    "gas",
    "brake",
    "hand_brake",
    "reverse_gear",
    "steer_noise",
    "gas_noise",
    "brake_noise",
    "position_x",
    "position_y",
    "speed",
    "collision_other",
    "collision_pedestrian",
    "collision_car",
    "opposite_lane_inter",
    "sidewalk_intersect",
    "acceleration_x",
    "acceleration_y",
    "acceleration_z",
    "platform_time",
    "game_time",
    "orientation_x",
    "orientation_y",
    "orientation_z",
    "high_level_command",
    "noise",
    "camera",
    "angle",
)
#: Samples in every file.
SAMPLES_PER_FILE = 200
#: The most samples a file read may declare (its images are 52 800 bytes each).
MAX_SAMPLES_PER_FILE = 10_000
#: The image every sample holds: rows, columns, channels.
IMAGE_SHAPE = (88, 200, 3)


def binary() -> Path:
    """The ``statedrive`` binary with the world in it."""
    env = os.environ.get("STATEDRIVE_BIN")
    found = Path(env) if env else (Path(p) if (p := shutil.which("statedrive")) else None)
    if found is None or not found.is_file():
        raise InputError(
            "statedrive-export world needs the statedrive binary built with the world feature "
            "(cargo build --release -p statedrive --features world): put it on PATH or set STATEDRIVE_BIN"
            + (f" (STATEDRIVE_BIN={env} is not a file)" if env else "")
        )
    return found


def run_world(args: Sequence[str]) -> int:
    """Run ``statedrive world ARGS``, its stderr (progress) passed through;
    0, or a `ChildError` naming how it failed (a usage error: refused)."""
    exe = binary()
    argv = [str(exe), "world", *args]
    done = child.run(argv, capture=False)
    if done.returncode == 2 and "--help" not in args:
        raise InputError(f"{exe} world {' '.join(args)}: refused (see the line above)")
    if done.returncode != 0:
        raise child.ChildError(child.failure(argv, done))
    return 0


def targets_row(m: dict[str, Any], noise: bool) -> np.ndarray:
    """One sample's 28 targets from a world measurement."""
    p = m.get("playerMeasurements", {})
    t = p.get("transform", {})
    loc, ori = t.get("location", {}), t.get("orientation", {})
    acc = p.get("acceleration", {})
    command = float(m["directions"]) or 2.0
    row = [
        m["steer"],
        m["throttle"],
        m["brake"],
        float(m.get("hand_brake", False)),
        float(m.get("reverse", False)),
        m.get("steer_noise", m["steer"]),
        m.get("throttle_noise", m["throttle"]),
        m.get("brake_noise", m["brake"]),
        100.0 * loc.get("x", 0.0),
        100.0 * loc.get("y", 0.0),
        3.6 * p.get("forwardSpeed", 0.0),
        p.get("collisionOther", 0.0),
        p.get("collisionPedestrians", 0.0),
        p.get("collisionVehicles", 0.0),
        p.get("intersectionOtherlane", 0.0),
        p.get("intersectionOffroad", 0.0),
        acc.get("x", 0.0),
        acc.get("y", 0.0),
        acc.get("z", 0.0),
        float(m.get("platformTimestamp", 0)),
        float(m.get("gameTimestamp", 0)),
        ori.get("x", 0.0),
        ori.get("y", 0.0),
        ori.get("z", 0.0),
        command,
        1.0 if noise else 0.0,
        1.0,
        0.0,
    ]
    return np.asarray(row, dtype=np.float32)


def _write(path: Path, rgb: np.ndarray, targets: np.ndarray) -> None:
    import h5py

    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    with h5py.File(tmp, "w") as f:
        f.create_dataset("rgb", data=rgb, dtype=np.uint8)
        f.create_dataset("targets", data=targets, dtype=np.float32)
    tmp.replace(path)


def pack_corl2017(episodes: Sequence[Path], out: Path, shard: tuple[int, int] = (0, 1)) -> dict[str, int]:
    """Pack compact world episodes into CoRL2017 files in ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    index, count = shard
    rgb = np.zeros((SAMPLES_PER_FILE, *IMAGE_SHAPE), np.uint8)
    targets = np.zeros((SAMPLES_PER_FILE, len(COLUMNS)), np.float32)
    fill = written = samples = 0
    for root in episodes:
        ep = Episode(root)
        if not ep.metadata.get("compact"):
            raise EpisodeError(f"{root / 'metadata.json'}: not the compact form (collect with --compact)")
        noise = bool(ep.metadata.get("lateral_noise") or ep.metadata.get("longitudinal_noise"))
        for frame in ep:
            image = load_rgb(frame.image_path)
            if image.shape != IMAGE_SHAPE:
                raise EpisodeError(f"{frame.image_path}: {image.shape[1]}x{image.shape[0]}, expected 200x88 (the compact form)")
            rgb[fill] = image
            targets[fill] = targets_row(frame.measurement.raw, noise)
            fill += 1
            samples += 1
            if fill == SAMPLES_PER_FILE:
                _write(out / f"data_{written * count + index:05d}.h5", rgb, targets)
                written += 1
                fill = 0
    return {"files": written, "samples": written * SAMPLES_PER_FILE, "left_over": fill, "read": samples}


def read_corl2017(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """A CoRL2017 file's ``rgb`` and ``targets``, checked: each a dataset of
    this file (no group, no link out of it), of the shapes the format has,
    and no more samples than `MAX_SAMPLES_PER_FILE` (an uncompressed dataset
    must hold the bytes its shape declares) before anything is read."""
    import h5py

    path = Path(path)
    try:
        f = h5py.File(path, "r")
    except (OSError, ValueError) as e:
        raise EpisodeError(f"{path}: not a readable HDF5 file ({one_line(e)})") from None
    with f:
        try:
            got = {}
            for key in ("rgb", "targets"):
                link = f.get(key, getlink=True)
                if link is None:
                    raise EpisodeError(f"{path}: no dataset {key!r} (has {sorted(f.keys())})")
                if not isinstance(link, h5py.HardLink):
                    raise EpisodeError(f"{path}: {key!r} is a {type(link).__name__}, expected a dataset stored in this file")
                obj = f[key]
                if not isinstance(obj, h5py.Dataset):
                    raise EpisodeError(f"{path}: {key!r} is a {type(obj).__name__}, expected a dataset")
                got[key] = obj
            rgb, targets = got["rgb"], got["targets"]
            n = rgb.shape[0] if rgb.ndim else 0
            if rgb.shape != (n, *IMAGE_SHAPE) or rgb.dtype != np.uint8:
                raise EpisodeError(f"{path}: 'rgb' is {rgb.shape} {rgb.dtype}, expected (N, 88, 200, 3) uint8")
            if targets.shape != (n, len(COLUMNS)) or targets.dtype != np.float32:
                raise EpisodeError(f"{path}: 'targets' is {targets.shape} {targets.dtype}, expected ({n}, 28) float32")
            if n > MAX_SAMPLES_PER_FILE:
                raise EpisodeError(
                    f"{path}: declares {n} samples, more than the {MAX_SAMPLES_PER_FILE} a file may hold (the format's files hold {SAMPLES_PER_FILE})"
                )
            for key, d in got.items():
                declared = int(np.prod(d.shape)) * d.dtype.itemsize
                if d.compression is None and d.id.get_storage_size() < declared:
                    raise EpisodeError(f"{path}: {key!r} declares {declared} bytes but stores {d.id.get_storage_size()}")
            return rgb[()], targets[()]
        except EpisodeError:
            raise
        except (OSError, ValueError, KeyError, RuntimeError, TypeError) as e:
            raise EpisodeError(f"{path}: cannot read its data ({type(e).__name__}: {one_line(e)})") from None
