"""Training data: CARLA100 episodes and CoRL2017 HDF5 files as per-sample arrays.

Owns `Samples` (everything a training step reads, one row per frame),
`load_carla100` and `load_corl2017` (the two formats into `Samples`), the
image cache, `split_by_episode` and `subsample`.

**Images** are the model's 200 × 88 RGB input as uint8 ``[N, 88, 200, 3]``,
channels in RGB order (the order the runtime feeds: `COLOUR_ORDER`). A
CARLA100 frame of any size goes through `preprocess.Preprocessing` exactly
as the runtime's preprocessing does, then is rounded to 8 bits, as the
world's compact form is; a frame already 200 × 88 in an episode whose
``metadata.json`` says ``"compact": true`` is taken as it is. Decoded once
per dataset into a cache folder (``$STATEDRIVE_CACHE/data/KEY``, the key a
SHA-256 of the name, size and modification time of every file in each
episode folder, the preprocessing, ``skip_bad`` and this format's version)
and memory-mapped from then on, so that epochs never decode a PNG; the
measurements are parsed once into ``rows.npz`` beside it, so that a warm
load reads no JSON.

**Per sample**:
- ``speed``: m/s (CARLA100's ``forwardSpeed``; CoRL2017's column 10 is km/h);
- ``previous``: the controls at t − 1 for the state token, (steer, throttle,
  brake), zero on an episode's first frame: ``applied`` (default) takes the
  controls the car received (CARLA100's ``*_noise``, CoRL2017's columns
  5–7), which is what the vehicle's state token holds at run time (the
  runtime's own previous command); ``expert`` takes the expert's labels;
- ``applied``: the controls the car received at t (CARLA100's ``*_noise``,
  CoRL2017's columns 5–7): the CCM's input;
- ``controls``: the expert's (steer, throttle, brake), the labels;
- ``stop``: the stop targets ``1 − stop_*`` in the model's order (traffic
  light, pedestrian, vehicle); CARLA100's ``stop_*`` are speed factors, 1
  free. CoRL2017 has no stop labels: ``stop`` is ``None``, never invented;
- ``next_speed`` and ``has_next``: the speed at t + 1 for the CCM, where the
  next frame is in the same episode (CoRL2017: in the same file);
- ``command``: CARLA's code, 2–5, and 0 where the route has ended (no
  branch loss: `Samples.branch_mask`);
- ``episode``: which episode (CoRL2017: which file) it came from, for the
  split.

Every error names the file and what is wrong (`errors.EpisodeError`).
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from .episode import LABEL_RANGES, SPEED_RANGE, Episode, load_rgb
from .errors import EpisodeError
from .preprocess import Preprocessing

#: The channel order of every cached image (the runtime feeds RGB).
COLOUR_ORDER = "RGB"
#: The model input's rows, columns and channels.
IMAGE_SHAPE = (88, 200, 3)
#: Bumped whenever the cache's layout or contents change.
CACHE_VERSION = 2
#: Where the state token's previous controls come from.
Previous = Literal["applied", "expert"]


@dataclass
class Samples:
    """One row per frame; see the module doc for each field."""

    images: np.ndarray
    speed: np.ndarray
    previous: np.ndarray
    applied: np.ndarray
    controls: np.ndarray
    stop: np.ndarray | None
    next_speed: np.ndarray
    has_next: np.ndarray
    command: np.ndarray
    episode: np.ndarray
    #: What ``skip_bad`` left out: one ``"FILE: reason"`` line per file.
    skipped: tuple[str, ...] = ()

    def __len__(self) -> int:
        return len(self.speed)

    @property
    def branch_mask(self) -> np.ndarray:
        """Which samples train a branch (command 2–5; 0 has none)."""
        return self.command != 0

    def take(self, index: np.ndarray) -> Samples:
        """The rows ``index`` (images stay memory-mapped until read)."""
        return Samples(
            images=self.images[index],
            speed=self.speed[index],
            previous=self.previous[index],
            applied=self.applied[index],
            controls=self.controls[index],
            stop=None if self.stop is None else self.stop[index],
            next_speed=self.next_speed[index],
            has_next=self.has_next[index],
            command=self.command[index],
            episode=self.episode[index],
            skipped=self.skipped,
        )


def cache_root() -> Path:
    """``$STATEDRIVE_CACHE/data`` (default ``~/.cache/statedrive/data``)."""
    base = os.environ.get("STATEDRIVE_CACHE") or os.path.join(os.path.expanduser("~"), ".cache", "statedrive")
    return Path(base) / "data"


def _key(episodes: Sequence[Path], pre: Preprocessing, skip_bad: bool) -> str:
    """The cache key of a CARLA100 dataset: every file's name, size and
    modification time in each episode folder (a listing, so that a warm
    cache reads no measurement), the preprocessing, ``skip_bad`` and the
    cache's version."""
    h = hashlib.sha256(f"statedrive-data-v{CACHE_VERSION}\n".encode())
    h.update(json.dumps(pre.to_dict(), sort_keys=True).encode())
    h.update(b"skip-bad\n" if skip_bad else b"strict\n")
    for root in episodes:
        root = Path(root)
        h.update(f"{root.resolve()}\n".encode())
        try:
            entries = sorted(os.scandir(root), key=lambda e: e.name)
        except OSError:
            h.update(b"unreadable\n")
            continue
        for ent in entries:
            st = ent.stat()
            h.update(f"{ent.name}\0{st.st_size}\0{st.st_mtime_ns}\n".encode())
    return h.hexdigest()[:24]


_ROWS = "rows.npz"


def _read_rows(folder: Path | None) -> dict[str, np.ndarray] | None:
    if folder is None or not (folder / _ROWS).is_file():
        return None
    try:
        with np.load(folder / _ROWS, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except (OSError, ValueError):
        return None


def _write_rows(folder: Path, rows: dict[str, np.ndarray]) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    tmp = folder / f".rows.tmp-{os.getpid()}.npz"
    try:
        np.savez(tmp, **rows)
        tmp.replace(folder / _ROWS)
    finally:
        if tmp.exists():
            tmp.unlink()


def _decode_all(out: np.ndarray, n: int, decode, skip_bad: bool) -> list[list]:
    bad: list[list] = []
    for i in range(n):
        try:
            out[i] = decode(i)
        except EpisodeError as e:
            if not skip_bad:
                raise
            out[i] = 0
            bad.append([i, str(e)])
    return bad


def _images(paths: list[Path], cache: Path | None, decode, skip_bad: bool = False) -> tuple[np.ndarray, list[list]]:
    """The images of ``paths`` (one per sample) through the cache: decoded
    by ``decode(i)`` into ``images.npy`` once, memory-mapped after. With
    ``skip_bad``, a frame that does not decode is left black and returned
    as ``[row, reason]`` (kept in ``cache.json``)."""
    if cache is None:
        out = np.empty((len(paths), *IMAGE_SHAPE), np.uint8)
        return out, _decode_all(out, len(paths), decode, skip_bad)
    done = cache / "images.npy"
    if done.is_file():
        images = np.load(done, mmap_mode="r")
        meta = json.loads((cache / "cache.json").read_text())
        if images.shape == (len(paths), *IMAGE_SHAPE) and meta.get("colour_order") == COLOUR_ORDER:
            return images, meta.get("bad", [])
    cache.mkdir(parents=True, exist_ok=True)
    tmp = cache / f".images.npy.tmp-{os.getpid()}"
    try:
        out = np.lib.format.open_memmap(tmp, mode="w+", dtype=np.uint8, shape=(len(paths), *IMAGE_SHAPE))
        bad = _decode_all(out, len(paths), decode, skip_bad)
        out.flush()
        del out
        (cache / "cache.json").write_text(
            json.dumps({"colour_order": COLOUR_ORDER, "samples": len(paths), "version": CACHE_VERSION, "bad": bad}) + "\n"
        )
        tmp.replace(done)
    finally:
        if tmp.exists():
            tmp.unlink()
    return np.load(done, mmap_mode="r"), bad


def _model_image(path: Path, compact: bool, pre: Preprocessing) -> np.ndarray:
    rgb = load_rgb(path)
    if compact:
        if rgb.shape != IMAGE_SHAPE:
            raise EpisodeError(f"{path}: {rgb.shape[1]}x{rgb.shape[0]}, but metadata.json says compact (frames of 200x88)")
        return rgb
    # float32 [3, 88, 200] scaled by 1/255; back to bytes rounding half up,
    # as the world's compact form rounds.
    x = pre.apply(rgb).transpose(1, 2, 0)
    return np.clip(np.floor(x * 255.0 + 0.5), 0, 255).astype(np.uint8)


def _previous(current: np.ndarray, first: np.ndarray) -> np.ndarray:
    """Row t − 1 of ``current``, zero where ``first`` (an episode's first frame)."""
    prev = np.zeros_like(current)
    prev[1:] = current[:-1]
    prev[first] = 0.0
    return prev


def load_carla100(
    episodes: Sequence[Path],
    previous: Previous = "applied",
    pre: Preprocessing | None = None,
    cache: bool = True,
    skip_bad: bool = False,
) -> Samples:
    """The frames of CARLA100 ``episodes`` (folders), in order.

    With ``skip_bad``, an episode with a missing or corrupt measurement or
    metadata file is left out, and one with a frame that does not decode
    keeps its rows with command 0 and no next frame (so nothing trains on
    it); each is listed in ``Samples.skipped``. Episode ids stay the
    index into ``episodes``."""
    if previous not in ("applied", "expert"):
        raise ValueError(f"previous: {previous!r}; expected 'applied' or 'expert'")
    pre = pre or Preprocessing()
    if not episodes:
        raise EpisodeError("no episodes given")
    folder = cache_root() / _key(episodes, pre, skip_bad) if cache else None
    parsed = _read_rows(folder)
    if parsed is None:
        parsed = _parse_carla100(episodes, skip_bad)
        if folder is not None:
            _write_rows(folder, parsed)
    table = parsed["table"]
    command = parsed["command"].astype(np.int8)
    episode = parsed["episode"].astype(np.int32)
    image_paths = [Path(p) for p in parsed["image_path"].tolist()]
    compact = parsed["compact"]
    skipped = [str(x) for x in parsed["skipped"].tolist()]
    first = np.r_[True, episode[1:] != episode[:-1]]
    last = np.r_[episode[1:] != episode[:-1], True]
    speed = table[:, 0].astype(np.float32)
    applied = table[:, 1:4].astype(np.float32)
    controls = table[:, 4:7].astype(np.float32)
    source = applied if previous == "applied" else controls
    imgs, bad = _images(
        image_paths,
        folder,
        lambda i: _model_image(image_paths[i], bool(compact[i]), pre),
        skip_bad,
    )
    next_speed = np.r_[speed[1:], np.float32(0.0)]
    next_speed[last] = 0.0
    has_next = ~last
    for row, reason in bad:
        dead = episode == episode[row]
        command[dead] = 0
        has_next[dead] = False
        skipped.append(reason)
    return Samples(
        images=imgs,
        speed=speed,
        previous=_previous(source, first),
        applied=applied,
        controls=controls,
        stop=table[:, 7:10].astype(np.float32),
        next_speed=next_speed.astype(np.float32),
        has_next=has_next,
        command=command,
        episode=episode,
        skipped=tuple(skipped),
    )


def _parse_carla100(episodes: Sequence[Path], skip_bad: bool) -> dict[str, np.ndarray]:
    """Every episode's measurements as arrays (what the rows cache holds)."""
    rows: list[tuple[float, ...]] = []
    images: list[tuple[Path, bool]] = []
    skipped: list[str] = []
    for e, root in enumerate(episodes):
        try:
            got_rows, got_images = _episode_rows(Path(root), e)
        except EpisodeError as err:
            if not skip_bad:
                raise
            skipped.append(str(err))
            continue
        rows += got_rows
        images += got_images
    if not rows:
        raise EpisodeError(f"no frames: every one of the {len(episodes)} episodes was skipped")
    return {
        "table": np.asarray([r[:10] for r in rows], np.float64),
        "command": np.asarray([r[10] for r in rows], np.int8),
        "episode": np.asarray([r[11] for r in rows], np.int32),
        "image_path": np.asarray([str(p) for p, _ in images]),
        "compact": np.asarray([c for _, c in images], bool),
        "skipped": np.asarray(skipped, dtype=str) if skipped else np.zeros(0, dtype="<U1"),
    }


def _episode_rows(root: Path, e: int) -> tuple[list[tuple[float, ...]], list[tuple[Path, bool]]]:
    rows: list[tuple[float, ...]] = []
    images: list[tuple[Path, bool]] = []
    ep = Episode(root)
    compact = ep.metadata.get("compact") is True
    for frame in ep:
        m = frame.measurement
        where = str(frame.image_path.parent / f"measurements_{frame.index:05d}.json")
        applied = []
        for key, label in (("steer_noise", m.steer), ("throttle_noise", m.throttle), ("brake_noise", m.brake)):
            v = m.raw.get(key, label)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v):
                raise EpisodeError(f"{where}: field {key!r} is not a finite number")
            applied.append(float(v))
        rows.append((m.speed, *applied, m.steer, m.throttle, m.brake, *m.stop, m.directions, e))
        images.append((frame.image_path, compact))
    return rows, images


def load_corl2017(paths: Sequence[Path], previous: Previous = "applied", colour_order: str = "RGB", skip_bad: bool = False) -> Samples:
    """The samples of CoRL2017 ``data_NNNNN.h5`` files, in order: no stop
    labels. ``colour_order`` says how the files store their pixels (ours
    write RGB); ``BGR`` files are turned to RGB. With ``skip_bad`` a file
    that cannot be read or checked is left out and listed in ``skipped``."""
    if previous not in ("applied", "expert"):
        raise ValueError(f"previous: {previous!r}; expected 'applied' or 'expert'")
    if colour_order not in ("RGB", "BGR"):
        raise ValueError(f"colour_order: {colour_order!r}; expected 'RGB' or 'BGR'")
    if not paths:
        raise EpisodeError("no HDF5 files given")
    rgbs, targets, episode = [], [], []
    skipped: list[str] = []
    for k, path in enumerate(paths):
        try:
            rgb, t = _corl2017_file(Path(path))
        except EpisodeError as err:
            if not skip_bad:
                raise
            skipped.append(str(err))
            continue
        rgbs.append(rgb if colour_order == "RGB" else rgb[..., ::-1])
        targets.append(t)
        episode.append(np.full(len(t), k, np.int32))
    if not targets:
        raise EpisodeError(f"no samples: every one of the {len(paths)} HDF5 files was skipped")
    t = np.concatenate(targets)
    ep = np.concatenate(episode)
    first = np.r_[True, ep[1:] != ep[:-1]]
    last = np.r_[ep[1:] != ep[:-1], True]
    speed = (t[:, 10] / 3.6).astype(np.float32)
    controls = t[:, 0:3].astype(np.float32)
    applied = t[:, 5:8].astype(np.float32)
    next_speed = np.r_[speed[1:], np.float32(0.0)]
    next_speed[last] = 0.0
    return Samples(
        images=np.concatenate(rgbs),
        speed=speed,
        previous=_previous(applied if previous == "applied" else controls, first),
        applied=applied,
        controls=controls,
        stop=None,
        next_speed=next_speed.astype(np.float32),
        has_next=~last,
        command=t[:, 24].astype(np.int8),
        episode=ep,
        skipped=tuple(skipped),
    )


#: CoRL2017's range-checked target columns: (column, name, range); speed in km/h.
_CORL2017_RANGES = (
    (0, "steer", LABEL_RANGES["steer"]),
    (1, "gas", LABEL_RANGES["throttle"]),
    (2, "brake", LABEL_RANGES["brake"]),
    (5, "steer_noise", LABEL_RANGES["steer"]),
    (6, "gas_noise", LABEL_RANGES["throttle"]),
    (7, "brake_noise", LABEL_RANGES["brake"]),
    (10, "speed", (SPEED_RANGE[0] * 3.6, SPEED_RANGE[1] * 3.6)),
)


def _corl2017_file(path: Path) -> tuple[np.ndarray, np.ndarray]:
    from .world import read_corl2017

    rgb, t = read_corl2017(path)
    if len(t) == 0:
        raise EpisodeError(f"{path}: no samples")
    bad = ~np.isfinite(t[:, [0, 1, 2, 5, 6, 7, 10, 24]]).all(axis=1)
    if bad.any():
        raise EpisodeError(f"{path}: sample {int(np.argmax(bad))} has a target that is not finite")
    # The same ranges as CARLA100's measurements (episode.LABEL_RANGES, SPEED_RANGE).
    for col, name, (lo, hi) in _CORL2017_RANGES:
        out = (t[:, col] < lo) | (t[:, col] > hi)
        if out.any():
            i = int(np.argmax(out))
            raise EpisodeError(f"{path}: sample {i}: target {name!r} (column {col}) is {float(t[i, col]):g}, outside [{lo:g}, {hi:g}]")
    codes = t[:, 24]
    wrong = ~np.isin(codes, (0.0, 2.0, 3.0, 4.0, 5.0))
    if wrong.any():
        i = int(np.argmax(wrong))
        raise EpisodeError(f"{path}: sample {i}: high-level command {codes[i]}, expected 2-5 (or 0)")
    return rgb, t


def split_by_episode(samples: Samples, validation: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Episode ids for training and validation: ``validation`` of them (at
    least one, when there are two or more) drawn from ``seed``."""
    if not 0.0 <= validation < 1.0:
        raise ValueError(f"validation: {validation}; expected a share in [0, 1)")
    ids = np.unique(samples.episode)
    n_val = int(round(validation * len(ids)))
    if validation > 0.0 and len(ids) >= 2:
        n_val = max(n_val, 1)
    order = np.random.default_rng(seed).permutation(ids)
    return np.sort(order[n_val:]), np.sort(order[:n_val])


def subsample(samples: Samples, share: float, seed: int) -> np.ndarray:
    """Row indices of ``share`` of the samples (the paper trains on 10 %),
    drawn from ``seed``, in order."""
    if not 0.0 < share <= 1.0:
        raise ValueError(f"share: {share}; expected (0, 1]")
    n = len(samples)
    k = max(1, int(round(share * n)))
    return np.sort(np.random.default_rng(seed).choice(n, size=k, replace=False))


def clear_cache() -> None:
    """Remove every cached dataset."""
    shutil.rmtree(cache_root(), ignore_errors=True)
