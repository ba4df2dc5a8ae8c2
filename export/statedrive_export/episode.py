"""The CARLA100 / NoCrash episode format: read and write episode folders.

Owns the on-disk drive that training reads and the runtime replays: a folder
with ``CentralRGB_XXXXX.png`` (800 × 600 RGB) and ``measurements_XXXXX.json``
per frame, numbered from 00000 without gaps, and an optional
``metadata.json``. Field names are CARLA100's own:

- ``steer``, ``throttle``, ``brake`` (the expert's controls at that frame),
- ``playerMeasurements.forwardSpeed`` in m/s (protobuf JSON omits zeros, so a
  missing key means 0, as coiltraine reads it),
- ``directions``: 2 follow lane, 3 left, 4 right, 5 straight; 0 ("reach
  goal") is read as follow lane, as the command branch of the last segment,
- ``stop_pedestrian``, ``stop_vehicle``, ``stop_traffic_lights``: the CARLA
  autopilot's *speed factors* (1 = free to go, 0 = must stop; the data
  collector takes their minimum to scale the target speed). The model's stop
  outputs are intentions, so the reader gives ``stop = 1 - factor``.

Anything else (hand_brake, noise fields, transforms) is kept in ``raw`` but not
interpreted. A malformed episode (missing frame, missing field, non-numeric
value, a value out of its range: speed within ±100 m/s, ``fps`` in 0.1–1000,
as the runtime reads it) raises `EpisodeError` naming the file and the field.
Each JSON file is a regular file of at most 1 MiB, read as strict JSON
(`files`: no NaN or Infinity).

`load_rgb` is the one PNG reader of this package (episodes, ``reference``,
``bench``), with the runtime's rules (``RgbImage::load``): a regular file of
at most `PNG_LIMIT` bytes, each side at most `MAX_SIDE` pixels (read from
the header, before decoding), 8 bits per channel (gray, gray + alpha, RGB,
RGBA or palette, alpha dropped); a 16-bit PNG is refused rather than
converted, since the two decoders would convert it differently.
Images are turned into model input only through `preprocess.Preprocessing`.
"""

from __future__ import annotations

import io
import json
import math
import re
import struct
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image

from . import files
from .config import COMMAND_CODES
from .errors import EpisodeError, describe, one_line
from .preprocess import Preprocessing

IMAGE_PATTERN = "CentralRGB_{:05d}.png"
MEASUREMENT_PATTERN = "measurements_{:05d}.json"
METADATA = "metadata.json"
DEFAULT_FPS = 10.0
_CODE_TO_COMMAND = {code: name for name, code in COMMAND_CODES.items()}
_NUMBERED = re.compile(r"^(CentralRGB|measurements)_([0-9]{5})\.(png|json)$")
#: The largest measurements or metadata file read (the runtime's limit).
JSON_LIMIT = files.MIB
#: Forward speeds read, m/s; frame rates read, frames per second (the runtime's ranges).
SPEED_RANGE = (-100.0, 100.0)
#: The range of every label and applied control a data source may hold, both
#: formats (CARLA100 measurements, CoRL2017 targets): inclusive.
LABEL_RANGES: dict[str, tuple[float, float]] = {
    "steer": (-1.0, 1.0),
    "throttle": (0.0, 1.0),
    "brake": (0.0, 1.0),
    "stop_pedestrian": (0.0, 1.0),
    "stop_vehicle": (0.0, 1.0),
    "stop_traffic_lights": (0.0, 1.0),
}
FPS_RANGE = (0.1, 1000.0)
#: The largest PNG read, and the longest side it may have (the runtime's limits).
PNG_LIMIT = 64 * files.MIB
MAX_SIDE = 8192
_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_COLOUR_TYPES = {0: "gray", 2: "RGB", 3: "palette", 4: "gray+alpha", 6: "RGBA"}
#: The PIL modes of 8-bit (or fewer) PNGs; 16-bit ones open as I;16, I, or RGB(A) from 16-bit samples.
_MODES = ("1", "L", "LA", "RGB", "RGBA", "P")


@dataclass(frozen=True)
class Measurement:
    """One frame's validated measurements."""

    steer: float
    throttle: float
    brake: float
    speed: float
    directions: int
    stop_pedestrian: float
    stop_vehicle: float
    stop_traffic_lights: float
    raw: dict[str, Any] = field(default_factory=dict, compare=False, repr=False)

    @property
    def command(self) -> str:
        """The branch name of ``directions`` (0 reads as follow_lane)."""
        return _CODE_TO_COMMAND[2 if self.directions == 0 else self.directions]

    @property
    def stop(self) -> tuple[float, float, float]:
        """Stop intentions in the model's order (traffic light, pedestrian, vehicle)."""
        return (1.0 - self.stop_traffic_lights, 1.0 - self.stop_pedestrian, 1.0 - self.stop_vehicle)


@dataclass(frozen=True)
class Frame:
    """A frame of an episode: its number, image path and measurements."""

    index: int
    image_path: Path
    measurement: Measurement


def _number(d: dict[str, Any], key: str, where: str, default: float | None = None) -> float:
    if key not in d:
        if default is not None:
            return default
        raise EpisodeError(f"{where}: missing field {key!r}")
    v = d[key]
    if isinstance(v, bool) or not isinstance(v, (int, float)) or isinstance(v, int) and abs(v) > 2**64:
        raise EpisodeError(f"{where}: field {key!r} is not a number ({describe(v)})")
    v = float(v)
    if not math.isfinite(v):
        raise EpisodeError(f"{where}: field {key!r} is not finite ({v})")
    return v


def parse_measurement(d: Any, where: str) -> Measurement:
    """Validate one measurements JSON object."""
    if not isinstance(d, dict):
        raise EpisodeError(f"{where}: the top level is not an object")
    player = d.get("playerMeasurements", {})
    if not isinstance(player, dict):
        raise EpisodeError(f"{where}: field 'playerMeasurements' is not an object")
    directions = _number(d, "directions", where)
    if directions != int(directions) or int(directions) not in (0, *COMMAND_CODES.values()):
        raise EpisodeError(f"{where}: field 'directions' is {directions}, expected 2-5 (or 0)")
    values = {k: _number(d, k, where) for k in ("steer", "throttle", "brake")}
    stops = {k: _number(d, k, where) for k in ("stop_pedestrian", "stop_vehicle", "stop_traffic_lights")}
    for k, v in {**values, **stops}.items():
        lo, hi = LABEL_RANGES[k]
        if not lo <= v <= hi:
            raise EpisodeError(f"{where}: field {k!r} is {v}, outside [{lo:g}, {hi:g}]")
    speed = _number(player, "forwardSpeed", f"{where}: playerMeasurements", default=0.0)
    if not SPEED_RANGE[0] <= speed <= SPEED_RANGE[1]:
        raise EpisodeError(
            f"{where}: playerMeasurements: field 'forwardSpeed' is {speed}, outside [{SPEED_RANGE[0]:g}, {SPEED_RANGE[1]:g}] m/s"
        )
    return Measurement(speed=speed, directions=int(directions), raw=d, **values, **stops)


def measurement_dict(m: Measurement, extra: dict[str, Any] | None = None) -> dict[str, Any]:
    """The JSON object CARLA100 writes for a measurement (zero speed omitted)."""
    player: dict[str, Any] = dict((extra or {}).get("playerMeasurements", {}))
    if m.speed != 0.0:
        player["forwardSpeed"] = m.speed
    d: dict[str, Any] = {k: v for k, v in (extra or {}).items() if k != "playerMeasurements"}
    d.update(
        {
            "steer": m.steer,
            "throttle": m.throttle,
            "brake": m.brake,
            "hand_brake": False,
            "reverse": False,
            "directions": float(m.directions),
            "stop_pedestrian": m.stop_pedestrian,
            "stop_vehicle": m.stop_vehicle,
            "stop_traffic_lights": m.stop_traffic_lights,
            "playerMeasurements": player,
        }
    )
    return d


class Episode:
    """A CARLA100 episode folder, validated when opened."""

    def __init__(self, root: Path) -> None:
        self.root = Path(root)
        if not self.root.is_dir():
            raise EpisodeError(f"{self.root}: not a folder")
        images, measurements = set(), set()
        for p in self.root.iterdir():
            match = _NUMBERED.match(p.name)
            if match:
                (images if match.group(1) == "CentralRGB" else measurements).add(int(match.group(2)))
        if not measurements:
            raise EpisodeError(f"{self.root}: no measurements_XXXXX.json files")
        last = max(measurements | images)
        for i in range(last + 1):
            if i not in measurements:
                raise EpisodeError(f"{self.root / MEASUREMENT_PATTERN.format(i)}: missing (frame {i} of 0..{last})")
            if i not in images:
                raise EpisodeError(f"{self.root / IMAGE_PATTERN.format(i)}: missing (frame {i} of 0..{last})")
        self.metadata: dict[str, Any] = {}
        meta = self.root / METADATA
        if meta.exists():
            self.metadata = files.read_json(meta, JSON_LIMIT, EpisodeError)
            if not isinstance(self.metadata, dict):
                raise EpisodeError(f"{meta}: the top level is not an object")
        self.fps = _number(self.metadata, "fps", str(meta), default=DEFAULT_FPS) if self.metadata else DEFAULT_FPS
        if not FPS_RANGE[0] <= self.fps <= FPS_RANGE[1]:
            raise EpisodeError(f"{meta}: field 'fps' is {self.fps}, outside [{FPS_RANGE[0]:g}, {FPS_RANGE[1]:g}]")
        self.frames = [self._frame(i) for i in range(last + 1)]

    def _frame(self, i: int) -> Frame:
        path = self.root / MEASUREMENT_PATTERN.format(i)
        d = files.read_json(path, JSON_LIMIT, EpisodeError)
        return Frame(i, self.root / IMAGE_PATTERN.format(i), parse_measurement(d, str(path)))

    def __len__(self) -> int:
        return len(self.frames)

    def __iter__(self) -> Iterator[Frame]:
        return iter(self.frames)

    def image(self, i: int) -> np.ndarray:
        """Frame ``i``'s image as uint8 [H, W, 3] RGB."""
        return load_rgb(self.frames[i].image_path)

    def model_input(self, i: int, pre: Preprocessing) -> np.ndarray:
        """Frame ``i`` preprocessed into float32 [3, 88, 200]."""
        return pre.apply(self.image(i))


def load_rgb(path: Path) -> np.ndarray:
    """An 8-bit PNG as uint8 [H, W, 3] RGB (alpha dropped), or `EpisodeError` naming the file."""
    data = files.read_bytes(path, PNG_LIMIT, EpisodeError)
    if len(data) < 33 or data[:8] != _PNG_SIGNATURE or data[12:16] != b"IHDR":
        raise EpisodeError(f"{path}: not a PNG file")
    width, height, depth, colour = struct.unpack(">IIBB", data[16:26])
    if not (1 <= width <= MAX_SIDE and 1 <= height <= MAX_SIDE):
        raise EpisodeError(f"{path}: a {width}x{height} PNG; each side must be 1 to {MAX_SIDE} pixels")
    try:
        with Image.open(io.BytesIO(data), formats=["PNG"]) as im:
            if depth > 8 or im.mode not in _MODES:
                kind = f"{depth}-bit {_COLOUR_TYPES.get(colour, 'unknown colour type')}"
                raise EpisodeError(
                    f"{path}: a {kind} PNG (PIL mode {im.mode}); only 8-bit gray, gray+alpha, RGB, RGBA and palette images are read"
                )
            return np.asarray(im.convert("RGB"), dtype=np.uint8)
    except EpisodeError:
        raise
    except Exception as e:  # the decoder's many failure types (OSError, SyntaxError, zlib, ...)
        raise EpisodeError(f"{path}: not a readable PNG ({type(e).__name__}: {one_line(e, 300)})") from None


class EpisodeWriter:
    """Writes frames in order into a new episode folder."""

    def __init__(self, root: Path, metadata: dict[str, Any]) -> None:
        self.root = Path(root)
        if self.root.exists() and any(self.root.iterdir()):
            raise EpisodeError(f"{self.root}: exists and is not empty; refusing to mix episodes")
        self.root.mkdir(parents=True, exist_ok=True)
        self.count = 0
        (self.root / METADATA).write_text(json.dumps(metadata, indent=2, allow_nan=False) + "\n")

    def write(self, rgb: np.ndarray, m: Measurement, extra: dict[str, Any] | None = None) -> None:
        i = self.count
        Image.fromarray(rgb, "RGB").save(self.root / IMAGE_PATTERN.format(i), compress_level=1)
        (self.root / MEASUREMENT_PATTERN.format(i)).write_text(json.dumps(measurement_dict(m, extra), allow_nan=False) + "\n")
        self.count += 1
