"""The ex-post semantic explanation (the paper's k-NN over backbone features).

Owns the feature index (``statedrive-export explain build-index``), its
query (``explain query``, with an HTML report), the comparison of index
kinds (``explain compare-index``) and the paper's Tab. 7 analysis on
closed-loop drives (``explain analyze``). It never writes into the data or
the bundle, and refuses an index built for another backbone.

The index holds, for every indexed training frame, the bundle's backbone
feature (64 values) at each of the 72 locations of its 4 × 18 map, in a
FAISS index, each labelled with the semantic classes of the location's
region, read from the frame's segmentation (``SegCentral_*.png``: the
CARLA 0.8 tag in red, the world's light state in green).

Our choices where the paper is silent:

- **The region of a location** is its receptive field in the model's
  input (200 × 88; the token grid of the bundle's convolutions: first
  centre 30.5 px, stride 8, field 61), its pixels weighed by a Gaussian on
  the token's centre with σ = field / 6 (about 10 px): a convolution's
  effective receptive field is about Gaussian and much smaller than the
  theoretical one (Luo et al. 2016). A label is the weighed share of each
  of the 13 classes, and of light-head pixels in each light state.
- **A cause is present** at a location when its share reaches
  `PRESENT`: 1 % for pedestrians and vehicles, 0.1 % for a red light
  head. Light heads are a few pixels high in the top third of the input,
  above every token's centre (the centres run from 30.5 to 54.5 down): on
  the reference data no location holds more than 1.5 % of red light, and
  these thresholds give each cause about the same base rate (9 % of the
  index's entries hold a red light, 16 % a pedestrian, 16 % a vehicle),
  which `analyze` reports beside its shares as the chance that ``k``
  random entries hold each.
- **Full-size frames** (800 × 600) are cropped and area-resized as the
  bundle says; their segmentation is sampled at the centre of the area each
  model pixel covers, as the world's ``--compact`` writes it, so compact
  and full data give the same labels. A 200 × 88 query image is taken as
  already preprocessed.
- **The index kind**: exact L2 (``IndexFlatL2``) up to `FLAT_MAX`
  vectors, an inverted file (``IndexIVFFlat``, 4·√N lists, `NPROBE`
  probed) above; ``compare-index`` measures both and HNSW on an index's
  own vectors.
"""

from __future__ import annotations

import base64
import io
import json
import math
import re
import sys
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from . import files
from .errors import ExportError, describe

#: CARLA 0.8's semantic tags, by id.
CLASSES = (
    "none",
    "building",
    "fence",
    "other",
    "pedestrian",
    "pole",
    "road_line",
    "road",
    "sidewalk",
    "vegetation",
    "vehicle",
    "wall",
    "traffic_sign",
)
#: The world's light states of light-head pixels (green channel 1, 2, 3).
LIGHTS = ("green", "yellow", "red")
#: The label columns: the class shares, then the light shares.
LABELS = CLASSES + tuple(f"light_{s}" for s in LIGHTS)
#: The classes the paper's analysis counts among the neighbours.
CAUSES = {"red_light": "light_red", "pedestrian": "pedestrian", "vehicle": "vehicle"}
#: A cause is present at a location from this weighed share on.
PRESENT = {"red_light": 0.001, "pedestrian": 0.01, "vehicle": 0.01}
#: Shares shown on the report (the largest, from this on).
SHOWN = 0.01
#: The Gaussian's σ as a share of the receptive field.
SIGMA_OF_FIELD = 1.0 / 6.0
#: Exact search up to this many vectors (256 MB of float32 at 64 values).
FLAT_MAX = 2_000_000
#: Lists probed by an inverted-file index.
NPROBE = 16
#: Nearest neighbours returned by default.
K = 10

FORMAT = "statedrive-explain-index"
FORMAT_VERSION = 1
MANIFEST = "manifest.json"
INDEX_FILE = "index.faiss"
ENTRIES = "entries.npz"
MANIFEST_LIMIT = 64 * files.MIB
ENTRIES_LIMIT = 8 * files.GIB
_FRAME = re.compile(r"^CentralRGB_([0-9]{5})\.png$")


class ExplainError(ExportError):
    """A bad index, data folder, query or analysis input; the message names it."""


# --------------------------------------------------------------------------
# Geometry: the token grid and the regions' weights.


@dataclass(frozen=True)
class Grid:
    """Where the backbone's tokens sit in the model's input."""

    rows: int
    cols: int
    width: int
    height: int
    first: float
    stride: float
    field: float

    @classmethod
    def of(cls, bundle: Any) -> Grid:
        """The grid of a bundle's backbone: its unpadded convolutions'
        kernels and strides (the runtime's `TokenGrid::of_convs`)."""
        cfg = bundle.config
        jump, first, field = 1.0, 0.5, 1.0
        for k, s in zip(cfg.conv_kernels, cfg.conv_strides):
            first += (k - 1) / 2 * jump
            field += (k - 1) * jump
            jump *= s
        rows, cols = (int(v) for v in bundle.manifest["feature_map"])
        return cls(rows, cols, cfg.image_width, cfg.image_height, first, jump, field)

    @property
    def tokens(self) -> int:
        return self.rows * self.cols

    def centre(self, token: int) -> tuple[float, float]:
        """Token ``token``'s centre, (x, y) pixels of the model's input."""
        return self.first + self.stride * (token % self.cols), self.first + self.stride * (token // self.cols)

    def box(self, token: int) -> tuple[float, float, float, float]:
        """The receptive field of ``token`` in the model's input, clipped: (x0, y0, x1, y1)."""
        x, y = self.centre(token)
        h = self.field / 2
        return max(0.0, x - h), max(0.0, y - h), min(float(self.width), x + h), min(float(self.height), y + h)

    def weights(self) -> tuple[np.ndarray, np.ndarray]:
        """The separable region weights: ``wy`` [rows, height], ``wx`` [cols, width],
        each row a Gaussian on the token's centre inside its field, summing to 1."""
        sigma = self.field * SIGMA_OF_FIELD

        def axis(n_tokens: int, size: int) -> np.ndarray:
            px = np.arange(size, dtype=np.float64) + 0.5
            centres = self.first + self.stride * np.arange(n_tokens, dtype=np.float64)
            d = px[None, :] - centres[:, None]
            w = np.exp(-0.5 * (d / sigma) ** 2) * (np.abs(d) <= self.field / 2)
            return w / w.sum(axis=1, keepdims=True)

        return axis(self.rows, self.height), axis(self.cols, self.width)


def labels_of(tags: np.ndarray, lights: np.ndarray, grid: Grid) -> np.ndarray:
    """The label of every location, float32 [tokens, len(LABELS)], from a
    segmentation at the model's geometry: ``tags`` and ``lights`` uint8
    [height, width] (tag ids; light states 0 none, 1 green, 2 yellow, 3 red).
    Tags beyond CARLA 0.8's are counted as ``none``."""
    if tags.shape != (grid.height, grid.width) or lights.shape != tags.shape:
        raise ExplainError(f"a segmentation of {tags.shape[::-1]} pixels; the model's input is {grid.width}x{grid.height}")
    n = len(CLASSES)
    onehot = np.zeros((grid.height, grid.width, len(LABELS)), np.float64)
    t = np.where(tags < n, tags, 0).astype(np.intp)
    np.put_along_axis(onehot, t[..., None], 1.0, axis=2)
    for i in range(len(LIGHTS)):
        onehot[..., n + i] = lights == i + 1
    wy, wx = grid.weights()
    shares = np.einsum("ry,yxk,cx->rck", wy, onehot, wx, optimize=True)
    return shares.reshape(grid.tokens, len(LABELS)).astype(np.float32)


def seg_at_model(seg: np.ndarray, pre: Any, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """A segmentation image (uint8 [H, W, 3]) at the model's geometry: as it
    is when it is already ``width`` × ``height``, else the crop sampled at the
    centre of the area each model pixel covers. Returns (tags, lights)."""
    h, w = seg.shape[:2]
    if (w, h) != (width, height):
        left, top, right, bottom = pre.crop_box(w, h)
        xs = np.floor(left + (np.arange(width) + 0.5) * (right - left) / width).astype(np.intp)
        ys = np.floor(top + (np.arange(height) + 0.5) * (bottom - top) / height).astype(np.intp)
        seg = seg[ys][:, xs]
    return np.ascontiguousarray(seg[..., 0]), np.ascontiguousarray(seg[..., 1])


# --------------------------------------------------------------------------
# Data: the frames of episode folders.


def episode_dirs(paths: Sequence[Path]) -> list[Path]:
    """Every episode folder of ``paths`` (an episode, or a folder of them), in order."""
    out: list[Path] = []
    for path in paths:
        path = Path(path)
        if not path.is_dir():
            raise ExplainError(f"--data {path}: not a folder")
        if _is_episode(path):
            out.append(path)
            continue
        found = sorted(p for p in path.iterdir() if not p.name.startswith(".") and p.is_dir() and _is_episode(p))
        if not found:
            raise ExplainError(f"--data {path}: no CARLA100 episode in it (a folder with CentralRGB_*.png frames)")
        out.extend(found)
    return out


def _is_episode(path: Path) -> bool:
    return (path / "CentralRGB_00000.png").is_file()


def frame_numbers(episode: Path) -> list[int]:
    """The numbers of an episode's ``CentralRGB_*.png`` frames, each with its
    ``SegCentral_*.png`` (a missing one is an error naming it)."""
    numbers = sorted(int(m.group(1)) for p in episode.iterdir() if (m := _FRAME.match(p.name)))
    for n in numbers:
        seg = episode / f"SegCentral_{n:05d}.png"
        if not seg.is_file():
            raise ExplainError(f"{seg}: missing (the segmentation of frame {n}; collect with the world, which writes it)")
    return numbers


def model_image(path: Path, bundle: Any) -> np.ndarray:
    """A frame as the model's input, float32 [3, height, width]: taken as it
    is when it is already the input's size (compact data), else preprocessed
    as the bundle says."""
    from .episode import load_rgb
    from .preprocess import PreprocessError

    rgb = load_rgb(path)
    cfg = bundle.config
    if rgb.shape[:2] == (cfg.image_height, cfg.image_width):
        return (rgb.astype(np.float32) * np.float32(bundle.preprocessing.scale)).transpose(2, 0, 1).copy()
    try:
        return bundle.preprocessing.apply(rgb)
    except PreprocessError as e:
        raise ExplainError(f"{path}: {e}") from None


def frame_box(box: Sequence[float], frame_size: tuple[int, int], bundle: Any) -> list[float]:
    """A box of the model's input reprojected onto a frame of ``frame_size``
    (width, height): through the resize and the crop, as the bundle's
    preprocessing maps the frame; the same box for a frame already the
    input's size."""
    cfg = bundle.config
    w, h = frame_size
    if (w, h) == (cfg.image_width, cfg.image_height):
        return [round(float(v), 2) for v in box]
    left, top, right, bottom = bundle.preprocessing.crop_box(w, h)
    sx, sy = (right - left) / cfg.image_width, (bottom - top) / cfg.image_height
    x0, y0, x1, y1 = box
    return [round(v, 2) for v in (left + x0 * sx, top + y0 * sy, left + x1 * sx, top + y1 * sy)]


def _frame_size(path: Path) -> tuple[int, int]:
    from PIL import Image

    with Image.open(path) as im:
        return im.size


def features_of(oracle: Any, image: np.ndarray) -> np.ndarray:
    """The backbone's features of one model input: float32 [tokens, dim]."""
    from .oracle import _run

    (f,) = _run(oracle.backbone, ["features"], {"image": np.ascontiguousarray(image, np.float32)[None]})
    return f[0]


# --------------------------------------------------------------------------
# The index.


@dataclass
class Index:
    """A built feature index: the FAISS index, its entries and manifest."""

    root: Path
    manifest: dict[str, Any]
    faiss_index: Any
    frame: np.ndarray  # int32 [N]: the entry's frame, a row of `frames`
    location: np.ndarray  # uint8 [N]
    labels: np.ndarray  # float16 [N, len(LABELS)]
    frames: list[tuple[str, int]]  # (episode folder, frame number)

    def image_path(self, frame: int) -> Path:
        episode, n = self.frames[frame]
        return Path(episode) / f"CentralRGB_{n:05d}.png"


def backbone_id(bundle: Any) -> dict[str, Any]:
    """What an index records of the bundle whose backbone made it."""
    m = bundle.manifest
    entry = m["files"][m["backbone"]]
    out = entry["outputs"][0]["shape"]
    return {"sha256": entry["sha256"], "tokens": int(out[1]), "dim": int(out[2]), "feature_map": [int(v) for v in m["feature_map"]]}


def kind_for(n: int) -> str:
    """The index kind chosen for ``n`` vectors."""
    return "flat" if n <= FLAT_MAX else "ivf"


def make_index(vectors: np.ndarray, kind: str, seed: int = 0) -> Any:
    """A FAISS index of ``kind`` (flat, ivf, hnsw) holding ``vectors`` (float32 [N, d])."""
    import faiss

    n, d = vectors.shape
    if kind == "flat":
        index = faiss.IndexFlatL2(d)
    elif kind == "ivf":
        # FAISS's guide: 4·√N lists, trained on at least 39 vectors per list.
        lists = max(1, min(int(round(4 * math.sqrt(n))), n // 39 or 1))
        index = faiss.IndexIVFFlat(faiss.IndexFlatL2(d), d, lists)
        rng = np.random.default_rng(seed)
        sample = vectors[np.sort(rng.choice(n, size=min(n, 39 * lists), replace=False))]
        index.cp.seed = seed
        index.train(sample)
        index.nprobe = min(NPROBE, lists)
    elif kind == "hnsw":
        index = faiss.IndexHNSWFlat(d, 32)
        index.hnsw.efSearch = 64
    else:
        raise ExplainError(f"--kind: {describe(kind)}; one of flat, ivf, hnsw, auto")
    index.add(np.ascontiguousarray(vectors, np.float32))
    return index


def build_index(
    data: Sequence[Path], bundle_dir: Path, out: Path, every: int = 1, kind: str = "auto", progress: bool = True
) -> dict[str, Any]:
    """Build the index of ``data``'s frames (every ``every``-th of each
    episode) for the bundle at ``bundle_dir`` into the folder ``out``
    (written beside it and moved into place; an existing ``out`` is
    refused). Returns the manifest."""
    import faiss
    from tqdm import tqdm

    from .bundle import check_files, load_manifest
    from .episode import load_rgb
    from .oracle import Oracle

    out = Path(out)
    if out.exists():
        raise ExplainError(f"--out {out}: exists; refusing to overwrite an index")
    if every < 1:
        raise ExplainError(f"--every: {every}; must be at least 1")
    bundle = load_manifest(bundle_dir)
    check_files(bundle)
    grid = Grid.of(bundle)
    oracle = Oracle(bundle)
    frames: list[tuple[str, int]] = []
    for ep in episode_dirs(data):
        frames.extend((str(ep.resolve()), n) for n in frame_numbers(ep)[::every])
    if not frames:
        raise ExplainError(f"--data {' '.join(map(str, data))}: no frames")
    ident = backbone_id(bundle)
    n = len(frames) * grid.tokens
    vectors = np.empty((n, ident["dim"]), np.float32)
    labels = np.empty((n, len(LABELS)), np.float16)
    start = time.perf_counter()
    for i, (episode, number) in enumerate(tqdm(frames, desc="explain: features", disable=not progress, file=sys.stderr, mininterval=1.0)):
        ep = Path(episode)
        image = model_image(ep / f"CentralRGB_{number:05d}.png", bundle)
        rows = slice(i * grid.tokens, (i + 1) * grid.tokens)
        vectors[rows] = features_of(oracle, image)
        tags, lights = seg_at_model(load_rgb(ep / f"SegCentral_{number:05d}.png"), bundle.preprocessing, grid.width, grid.height)
        labels[rows] = labels_of(tags, lights, grid)
    features_s = time.perf_counter() - start
    chosen = kind_for(n) if kind == "auto" else kind
    t0 = time.perf_counter()
    index = make_index(vectors, chosen)
    index_s = time.perf_counter() - t0
    tmp = out.parent / f".{out.name}.tmp"
    if tmp.exists():
        import shutil

        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    faiss.write_index(index, str(tmp / INDEX_FILE))
    frame = np.repeat(np.arange(len(frames), dtype=np.int32), grid.tokens)
    location = np.tile(np.arange(grid.tokens, dtype=np.uint8), len(frames))
    np.savez(tmp / ENTRIES, frame=frame, location=location, labels=labels)
    episodes = sorted({e for e, _ in frames})
    at = {e: i for i, e in enumerate(episodes)}
    manifest = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "backbone": ident,
        "grid": {"first": grid.first, "stride": grid.stride, "field": grid.field, "sigma": grid.field * SIGMA_OF_FIELD},
        "labels": list(LABELS),
        "present": PRESENT,
        "kind": chosen,
        "vectors": n,
        "every": every,
        "episodes": episodes,
        "frames": [[at[e], k] for e, k in frames],
        "timing_s": {"features": round(features_s, 3), "index": round(index_s, 3)},
        "bytes": {"index": (tmp / INDEX_FILE).stat().st_size, "entries": (tmp / ENTRIES).stat().st_size},
    }
    (tmp / MANIFEST).write_text(json.dumps(manifest, indent=1) + "\n")
    tmp.rename(out)
    return manifest


def load_index(root: Path, bundle: Any | None = None) -> Index:
    """The index at ``root``, refused with the reason when a file is missing
    or malformed, or (given ``bundle``) when another backbone made it."""
    import faiss

    root = Path(root)
    for name in (MANIFEST, INDEX_FILE, ENTRIES):
        if not (root / name).is_file():
            raise ExplainError(f"--index {root}: no {name} (not an index built by `statedrive-export explain build-index`)")
    m = files.read_json(root / MANIFEST, MANIFEST_LIMIT, ExplainError)
    if not isinstance(m, dict) or m.get("format") != FORMAT:
        raise ExplainError(f"--index {root}: {MANIFEST} is not a {FORMAT} manifest")
    if m.get("format_version") != FORMAT_VERSION:
        raise ExplainError(f"--index {root}: format_version {describe(m.get('format_version'))}; this reads {FORMAT_VERSION}")
    if m.get("labels") != list(LABELS):
        raise ExplainError(f"--index {root}: its labels are {describe(m.get('labels'))}, expected {list(LABELS)}")
    if bundle is not None:
        ours, theirs = backbone_id(bundle), m.get("backbone")
        if not isinstance(theirs, dict):
            raise ExplainError(f"--index {root}: the manifest names no backbone")
        for key in ("dim", "tokens", "feature_map", "sha256"):
            if theirs.get(key) != ours[key]:
                what = "another bundle's backbone" if key == "sha256" else f"features of another {key}"
                raise ExplainError(
                    f"--index {root}: built from {what} (backbone {key} {describe(theirs.get(key))}; --bundle {bundle.root} has {describe(ours[key])})"
                )
    try:
        index = faiss.read_index(str(root / INDEX_FILE))
    except Exception as e:  # faiss raises RuntimeError with its own text
        raise ExplainError(f"--index {root}: {INDEX_FILE} is not a FAISS index ({str(e).splitlines()[0][:200]})") from None
    with np.load(root / ENTRIES) as z:
        try:
            frame, location, labels = z["frame"], z["location"], z["labels"]
        except KeyError as e:
            raise ExplainError(f"--index {root}: {ENTRIES} lacks {e}") from None
    n = int(m.get("vectors", -1))
    if not (index.ntotal == n == len(frame) == len(location) == len(labels)) or labels.shape[1:] != (len(LABELS),):
        raise ExplainError(
            f"--index {root}: {index.ntotal} vectors in {INDEX_FILE}, {len(frame)} entries, {n} in the manifest: the files do not belong together"
        )
    episodes = m.get("episodes", [])
    frames = [(episodes[e], int(k)) for e, k in m.get("frames", [])]
    if frame.size and (frame.max() >= len(frames) or frame.min() < 0):
        raise ExplainError(f"--index {root}: an entry names frame {int(frame.max())}, the manifest lists {len(frames)}")
    if index.d != int(m["backbone"]["dim"]):
        raise ExplainError(f"--index {root}: {INDEX_FILE} holds {index.d}-d vectors, the manifest says {m['backbone']['dim']}")
    return Index(root, m, index, frame, location, labels, frames)


def search(index: Index, vectors: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """The ``k`` nearest entries of each vector: (squared L2 distances, entry rows)."""
    if k < 1:
        raise ExplainError(f"--k: {k}; must be at least 1")
    k = min(k, index.faiss_index.ntotal)
    return index.faiss_index.search(np.ascontiguousarray(vectors, np.float32), k)


def present(labels: np.ndarray) -> dict[str, bool]:
    """Which of the analysis's causes a label holds."""
    return {cause: bool(labels[LABELS.index(col)] >= PRESENT[cause]) for cause, col in CAUSES.items()}


def _shares(labels: np.ndarray, top: int = 4) -> dict[str, float]:
    """A label's largest shares, by name (at least `SHOWN`)."""
    order = np.argsort(-labels.astype(np.float64), kind="stable")
    return {LABELS[i]: round(float(labels[i]), 4) for i in order[:top] if labels[i] >= SHOWN}


# --------------------------------------------------------------------------
# The query.


def query(
    index: Index,
    bundle: Any,
    oracle: Any,
    image_path: Path,
    command: str,
    state: Sequence[float],
    location: int | None = None,
    stage: int = 1,
    k: int = K,
) -> dict[str, Any]:
    """The explanation of one frame: the model's outputs, the queried
    location (the chosen stage's most attended one, or ``location``) and its
    ``k`` nearest training locations."""
    grid = Grid.of(bundle)
    if stage not in (1, 2):
        raise ExplainError(f"--stage: {describe(stage)}; 1 or 2")
    image = model_image(image_path, bundle)
    out = oracle.run(image, list(state), command)
    attention = np.asarray(out[f"attention{stage}"], np.float64)
    if location is None:
        location = int(np.argmax(attention))
        how = f"stage {stage}'s most attended"
    elif not 0 <= location < grid.tokens:
        raise ExplainError(f"--location: {location} is outside 0..{grid.tokens - 1}")
    else:
        how = "given"
    feats = np.asarray(out["features"], np.float32).reshape(grid.tokens, -1)
    dist, rows = search(index, feats[location : location + 1], k)
    neighbours = []
    for d, row in zip(dist[0], rows[0]):
        if row < 0:
            continue
        f = int(index.frame[row])
        lab = index.labels[row].astype(np.float32)
        neighbours.append(
            {
                "distance": float(math.sqrt(max(0.0, float(d)))),
                "image": str(index.image_path(f)),
                "location": int(index.location[row]),
                "box": frame_box(grid.box(int(index.location[row])), _frame_size(index.image_path(f)), bundle),
                "present": present(lab),
                "labels": {name: round(float(v), 4) for name, v in zip(LABELS, lab)},
            }
        )
    causes = {c: sum(n["present"][c] for n in neighbours) for c in CAUSES}
    return {
        "image": str(image_path),
        "command": command,
        "state": [float(v) for v in state],
        "stage": stage,
        "location": location,
        "location_is": how,
        "box": frame_box(grid.box(location), _frame_size(Path(image_path)), bundle),
        "attention": float(attention[location]),
        "outputs": {key: out[key] for key in ("stop", "steer", "throttle", "brake")},
        "attention1": out["attention1"],
        "attention2": out["attention2"],
        "k": len(neighbours),
        "neighbours_with": causes,
        "neighbours": neighbours,
    }


# --------------------------------------------------------------------------
# The report page.


def _png(image: Any) -> str:
    buf = io.BytesIO()
    image.save(buf, format="PNG")
    return "data:image/png;base64," + base64.b64encode(buf.getvalue()).decode("ascii")


def _frame_picture(path: Path, box: Sequence[float], width: int, colour: tuple[int, int, int]) -> Any:
    """A frame as it is (a camera frame or a compact one), ``width`` pixels
    across, with ``box`` (the frame's own pixels) drawn on it."""
    from PIL import Image, ImageDraw

    from .episode import load_rgb

    im = Image.fromarray(load_rgb(path))
    k = width / im.width
    im = im.resize((width, max(1, round(im.height * k))), Image.Resampling.BILINEAR)
    x0, y0, x1, y1 = (v * k for v in box)
    ImageDraw.Draw(im).rectangle([x0, y0, x1 - 1, y1 - 1], outline=colour, width=2)
    return im


def _model_picture(image: np.ndarray, scale: int = 3) -> Any:
    from PIL import Image

    rgb = np.clip(image.transpose(1, 2, 0) * 255.0 + 0.5, 0, 255).astype(np.uint8)
    im = Image.fromarray(rgb)
    return im.resize((im.width * scale, im.height * scale), Image.Resampling.NEAREST)


def _heat(picture: Any, attention: Sequence[float], grid: Grid, scale: int) -> Any:
    """The attention over the model's input, bilinearly upsampled from the
    token centres (constant beyond the outermost), in matplotlib's inferno
    with alpha rising with the heat."""
    from matplotlib import colormaps
    from PIL import Image

    a = np.asarray(attention, np.float64).reshape(grid.rows, grid.cols)
    # From the least weight to the largest, as the runtime draws it (the
    # softmax's weights all sit near 1/72: what matters is where they are higher).
    a = (a - a.min()) / max(float(a.max() - a.min()), 1e-12)
    ys = (np.arange(picture.height) + 0.5) / scale
    xs = (np.arange(picture.width) + 0.5) / scale
    fy = np.clip((ys - grid.first) / grid.stride, 0, grid.rows - 1)
    fx = np.clip((xs - grid.first) / grid.stride, 0, grid.cols - 1)
    y0, x0 = np.floor(fy).astype(int), np.floor(fx).astype(int)
    y1, x1 = np.minimum(y0 + 1, grid.rows - 1), np.minimum(x0 + 1, grid.cols - 1)
    ty, tx = (fy - y0)[:, None], (fx - x0)[None, :]
    up = a[y0][:, x0] * (1 - ty) * (1 - tx) + a[y0][:, x1] * (1 - ty) * tx + a[y1][:, x0] * ty * (1 - tx) + a[y1][:, x1] * ty * tx
    rgba = (colormaps["inferno"](up) * 255).astype(np.uint8)
    rgba[..., 3] = (200 * up).astype(np.uint8)
    base = picture.convert("RGBA")
    return Image.alpha_composite(base, Image.fromarray(rgba, "RGBA")).convert("RGB")


def _boxed(picture: Any, box: Sequence[float], scale: int, colour: tuple[int, int, int] = (0, 255, 255)) -> Any:
    from PIL import ImageDraw

    im = picture.copy()
    x0, y0, x1, y1 = (v * scale for v in box)
    ImageDraw.Draw(im).rectangle([x0, y0, x1 - 1, y1 - 1], outline=colour, width=2)
    return im


def _short(path: Any, parts: int = 3) -> str:
    """A path's last ``parts`` names (the page shows where a frame is from, not the machine's folders)."""
    names = Path(str(path)).parts
    return ("…/" if len(names) > parts else "") + "/".join(names[-parts:])


def _esc(text: Any) -> str:
    import html

    return html.escape(str(text), quote=True)


def write_report(result: dict[str, Any], index: Index, bundle: Any, out: Path) -> None:
    """A self-contained HTML page: the query frame with both stages'
    heatmaps and the queried region boxed, then each neighbour's frame with
    its region boxed, its distance and classes."""
    grid = Grid.of(bundle)
    scale = 3
    query_pic = _model_picture(model_image(Path(result["image"]), bundle), scale)
    tiles = []
    for stage in (1, 2):
        pic = _heat(query_pic, result[f"attention{stage}"], grid, scale)
        if stage == result["stage"]:
            pic = _boxed(pic, grid.box(result["location"]), scale)
        tiles.append(
            f'<figure><img alt="stage {stage} attention" src="{_png(pic)}"><figcaption>stage {stage} attention</figcaption></figure>'
        )
    o = result["outputs"]
    stop = ", ".join(f"{n} {v:.2f}" for n, v in zip(("traffic light", "pedestrian", "vehicle"), o["stop"]))
    rows = []
    for i, n in enumerate(result["neighbours"], 1):
        pic = _frame_picture(Path(n["image"]), n["box"], 400, (255, 64, 64))
        marks = " ".join(f'<span class="c">{_esc(c)}</span>' for c, v in n["present"].items() if v) or "none of the causes"
        shares = ", ".join(f"{_esc(k)} {v:.0%}" for k, v in _shares(np.array([n["labels"][k] for k in LABELS], np.float32)).items())
        rows.append(
            f'<figure class="n"><img alt="neighbour {i}" src="{_png(pic)}"><figcaption>#{i} · distance {n["distance"]:.3f} · '
            f"location {n['location']}<br>{marks}<br><small>{shares}</small><br><small>{_esc(_short(n['image']))}</small></figcaption></figure>"
        )
    with_ = ", ".join(f"{c.replace('_', ' ')} {v} of {result['k']}" for c, v in result["neighbours_with"].items())
    page = f"""<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>statedrive explanation: {_esc(_short(result["image"]))}</title>
<style>body{{font:14px sans-serif;margin:16px;background:#fafafa}} figure{{display:inline-block;margin:6px;vertical-align:top}}
figure.n{{width:410px}} .c{{background:#c33;color:#fff;padding:0 4px;border-radius:3px}} img{{border:1px solid #999}}</style></head>
<body><h1>Why: {_esc(result["location_is"])} location {result["location"]}</h1>
<p id="query">{_esc(_short(result["image"]))} · command {_esc(result["command"])} · state (speed, steer, throttle, brake) {_esc(result["state"])}</p>
<p id="outputs">stop intentions: {_esc(stop)} · steer {o["steer"]:.3f}, throttle {o["throttle"]:.3f}, brake {o["brake"]:.3f}</p>
{"".join(tiles)}
<h2>The {result["k"]} nearest training locations</h2>
<p id="summary">neighbours with {_esc(with_)} (a cause counts from {", ".join(f"{v:.1%} {c.replace('_', ' ')}" for c, v in PRESENT.items())} of a region)</p>
{"".join(rows)}
</body></html>
"""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.tmp")
    tmp.write_text(page)
    tmp.replace(out)


# --------------------------------------------------------------------------
# Comparing index kinds.


def compare_kinds(index: Index, queries: int = 500, k: int = K, seed: int = 0) -> list[dict[str, Any]]:
    """Each kind built on the index's own vectors: build time, size, query
    time (median per vector, one thread) and recall@k against exact search."""
    import faiss

    n = index.faiss_index.ntotal
    vectors = index.faiss_index.reconstruct_n(0, n) if index.manifest["kind"] == "flat" else None
    if vectors is None:
        raise ExplainError(f"--index {index.root}: compare-index needs a flat index (this one is {index.manifest['kind']})")
    rng = np.random.default_rng(seed)
    q = vectors[rng.choice(n, size=min(queries, n), replace=False)] + rng.normal(0, 0.01, (min(queries, n), vectors.shape[1])).astype(
        np.float32
    )
    faiss.omp_set_num_threads(1)
    _, exact = index.faiss_index.search(q, k)
    rows = []
    for kind in ("flat", "ivf", "hnsw"):
        t0 = time.perf_counter()
        built = make_index(vectors, kind, seed) if kind != "flat" else index.faiss_index
        build_s = time.perf_counter() - t0 if kind != "flat" else float(index.manifest["timing_s"]["index"])
        times = []
        found = []
        for v in q:
            t = time.perf_counter()
            _, r = built.search(v[None], k)
            times.append(time.perf_counter() - t)
            found.append(r[0])
        recall = float(np.mean([len(set(a) & set(b)) / k for a, b in zip(found, exact)]))
        buf = faiss.serialize_index(built)
        rows.append(
            {
                "kind": kind,
                "vectors": n,
                "build_s": round(build_s, 2),
                "bytes": int(buf.size),
                "query_ms": round(1000 * float(np.median(times)), 3),
                "recall": round(recall, 4),
            }
        )
    return rows


# --------------------------------------------------------------------------
# The paper's Tab. 7 analysis on closed-loop drives.


#: Still, in m/s.
STILL = 0.1
#: A stretch of still frames counts from this long on, in frames (3 s at 10 fps).
STRETCH = 30
#: Analyse one frame in this many of a stretch.
ANALYSE_EVERY = 10


def drive_frames(folder: Path) -> Iterable[tuple[Path, int, str, list[float], str]]:
    """The frames of the recorded closed-loop drives under ``folder`` (each
    ``carla100`` folder of ``world benchmark --record-data``) where the car
    stands: (episode, frame, group, state, command); group ``stuck``
    where the shadow expert would go (nothing requires a stop: the
    inertia failures' frames), ``stopped`` where it brakes too. Only still
    stretches of `STRETCH` frames or more, one frame in `ANALYSE_EVERY`."""
    from .episode import Episode

    eps = sorted(p for p in Path(folder).rglob("carla100") if p.is_dir() and _is_episode(p))
    if not eps:
        raise ExplainError(f"{folder}: no recorded drive (carla100 folders of `statedrive world benchmark --record-data`)")
    for ep in eps:
        frames = Episode(ep).frames
        still = [f.measurement.speed < STILL for f in frames]
        i = 0
        while i < len(frames):
            if not still[i]:
                i += 1
                continue
            j = i
            while j < len(frames) and still[j]:
                j += 1
            if j - i >= STRETCH:
                for n in range(i + STRETCH // 2, j, ANALYSE_EVERY):
                    m = frames[n].measurement
                    goes = m.throttle > 0.1 and m.brake < 0.1
                    brakes = m.brake > 0.5
                    if goes or brakes:
                        state = [m.speed, *_applied(frames[n - 1].measurement)]
                        yield ep, n, "stuck" if goes else "stopped", state, m.command
            i = j


def _applied(m: Any) -> list[float]:
    """The controls applied on a frame (the next state token's previous
    controls): the recorded ``*_noise`` fields, else the labels."""
    return [float(m.raw.get(f"{c}_noise", getattr(m, c))) for c in ("steer", "throttle", "brake")]


#: The speed (m/s) the analysis also gives each still frame's state token.
PROBE_SPEED = 5.0
#: The analysis's groups: where the car stands and why.
GROUPS = ("stuck_at_light", "stuck_no_light", "stopped")


def situation(ep: Path, n: int, group: str) -> str:
    """The group of a still frame: ``stopped`` (the expert brakes too), else
    ``stuck_at_light`` when the frame's own segmentation shows a light head
    (the expert goes, so the car's own light is green, or it has none in
    front of it), ``stuck_no_light`` when it shows none."""
    if group == "stopped":
        return group
    from .episode import load_rgb

    lights = load_rgb(ep / f"SegCentral_{n:05d}.png")[..., 1]
    return "stuck_at_light" if (lights > 0).any() else "stuck_no_light"


def dominant(with_: dict[str, int]) -> str | None:
    """The cause most neighbours hold (ties in `CAUSES`' order), or None."""
    best = max(CAUSES, key=lambda c: with_[c])
    return best if with_[best] > 0 else None


def analyze(index: Index, bundle: Any, oracle: Any, folders: Sequence[Path], k: int = K, stage: int = 1) -> dict[str, Any]:
    """The paper's Tab. 7 on recorded drives: of the frames where a car
    stands (`drive_frames`), by `GROUPS`, the share whose ``k`` nearest
    neighbours (of the stage's most attended location) hold a red light, a
    pedestrian or a vehicle (``with``, not exclusive), and the share of each
    dominant cause (``dominant``, exclusive, with their total: the paper's
    layout); beside them, the share whose stop/go stage itself says stop
    for each cause (its intention above 0.5: the built-in explanation), as
    the car stands and with the state token's speed replaced by
    `PROBE_SPEED` (the same frame, "moving")."""
    groups: dict[str, dict[str, Any]] = {
        g: {
            "frames": 0,
            "episodes": set(),
            "with": dict.fromkeys(CAUSES, 0),
            "dominant": dict.fromkeys(CAUSES, 0),
            "stop_says": dict.fromkeys(CAUSES, 0),
            "stop_says_moving": dict.fromkeys(CAUSES, 0),
            "examples": [],
        }
        for g in GROUPS
    }
    for folder in folders:
        for ep, n, group, state, command in drive_frames(folder):
            r = query(index, bundle, oracle, ep / f"CentralRGB_{n:05d}.png", command, state, stage=stage, k=k)
            g = groups[situation(ep, n, group)]
            g["frames"] += 1
            g["episodes"].add(str(ep))
            for c in CAUSES:
                g["with"][c] += r["neighbours_with"][c] > 0
            image = model_image(ep / f"CentralRGB_{n:05d}.png", bundle)
            moving = oracle.run(image, [PROBE_SPEED, *state[1:]], command)["stop"]
            for c, v, w in zip(CAUSES, r["outputs"]["stop"], moving):
                g["stop_says"][c] += v > 0.5
                g["stop_says_moving"][c] += w > 0.5
            d = dominant(r["neighbours_with"])
            if d is not None:
                g["dominant"][d] += 1
            if len(g["examples"]) < 3:
                g["examples"].append({"image": r["image"], "location": r["location"], "neighbours_with": r["neighbours_with"]})
    base = {c: float(np.mean(index.labels[:, LABELS.index(col)].astype(np.float32) >= PRESENT[c])) for c, col in CAUSES.items()}
    chance = {c: round(1.0 - (1.0 - p) ** k, 4) for c, p in base.items()}
    out: dict[str, Any] = {"k": k, "stage": stage, "present": PRESENT, "base_rate": {c: round(p, 4) for c, p in base.items()}}
    out["chance"] = chance
    out["probe_speed"] = PROBE_SPEED
    out["groups"] = {}
    for name, g in groups.items():
        f = g["frames"]

        def share(v: int, f: int = f) -> float | None:
            return round(v / f, 4) if f else None

        out["groups"][name] = {
            "frames": f,
            "episodes": len(g["episodes"]),
            "with": {c: share(v) for c, v in g["with"].items()},
            "dominant": {c: share(v) for c, v in g["dominant"].items()},
            "dominant_total": share(sum(g["dominant"].values())),
            "stop_says": {c: share(v) for c, v in g["stop_says"].items()},
            "stop_says_moving": {c: share(v) for c, v in g["stop_says_moving"].items()},
            "examples": g["examples"],
        }
    return out


def analysis_table(result: dict[str, Any]) -> str:
    """The analysis as Markdown: per group, the frames and episodes, the
    share whose neighbours hold each cause (and, in brackets, the share
    where it is the dominant one), the dominant causes' total, and the stop
    stage's own verdict; the chance row is ``k`` random entries."""
    names = {"red_light": "red light", "pedestrian": "pedestrian", "vehicle": "vehicle"}
    titles = {
        "stuck_at_light": "stuck, a light head in view (the expert goes)",
        "stuck_no_light": "stuck, no light in view (the expert goes)",
        "stopped": "stopped where the expert brakes too",
    }

    def pct(v: float | None) -> str:
        return "–" if v is None else f"{100 * v:.0f}"

    head = " | ".join(f"{n}: neighbours (dominant) %" for n in names.values())
    stop = " / ".join(names.values())
    lines = [
        f"| frames of the car standing | frames (episodes) | {head} | dominant, total % | the stop stage says stop: {stop} % "
        f"| the same at {result['probe_speed']:g} m/s % |",
        "|---|---:|" + "---:|" * len(names) + "---:|---|---|",
    ]
    for g, v in result["groups"].items():
        cells = " | ".join(f"{pct(v['with'][c])} ({pct(v['dominant'][c])})" for c in names)
        says = " / ".join(pct(v["stop_says"][c]) for c in names)
        moving = " / ".join(pct(v["stop_says_moving"][c]) for c in names)
        lines.append(f"| {titles.get(g, g)} | {v['frames']} ({v['episodes']}) | {cells} | {pct(v['dominant_total'])} | {says} | {moving} |")
    chance = " | ".join(f"{pct(result['chance'][c])}" for c in names)
    lines.append(f"| chance: {result['k']} random entries of the index | – | {chance} | – | – | – |")
    return "\n".join(lines) + "\n"
