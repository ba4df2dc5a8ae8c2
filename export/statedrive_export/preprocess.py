"""Image preprocessing: the one definition of crop, resize and scale.

Owns `Preprocessing`, written into the manifest (``preprocessing``) and used by
every data reader in this package, so training, export, the reference oracle
and the Rust runtime all turn a camera frame into the model's input the same
way. Pure functions on arrays; no I/O.

The rule, for an RGB24 frame of W × H pixels:

1. Crop. The box is given for a reference frame (800 × 600, as coiltraine's
   NoCrash configs crop rows [90, 485) of the 600, all columns) and scaled to
   the frame with integers: ``x' = (2·x·W + W_ref) // (2·W_ref)`` (round half
   up), likewise for y with H. Right and bottom are exclusive.
2. Resize to 200 × 88 with the "area" filter: output pixel i covers the source
   interval [i·s, (i+1)·s) with s = n_in / n_out; its value is the mean of the
   source pixels weighted by their overlap with that interval (fractional
   overlap, like OpenCV's INTER_AREA; for s < 1 it interpolates between the
   one or two pixels it overlaps). Rows and columns are filtered separably,
   in float64, without intermediate rounding.
3. Scale by 1/255 (no mean or std, as coiltraine), cast to float32, CHW.
   1/255 is the only scale defined, on both sides (``|scale - 1/255| <= 1e-9``).

`Preprocessing.from_dict` reads the manifest's ``preprocessing`` as strictly
as the runtime does (``runtime/src/model/manifest.rs``): every field present,
with its JSON type (integers where the runtime has integers), the crop box
non-empty and inside the reference size, each error naming the field.

Why area and not bilinear: the frame is shrunk about 4×; bilinear without
antialiasing aliases, and PIL's antialiased filters round to uint8 between
passes, which a second implementation can match only by copying PIL.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from .errors import ExportError, describe

#: The one scale defined, and how far a manifest's value may be from it.
SCALE = 1.0 / 255.0
SCALE_TOLERANCE = 1e-9
_U32 = 2**32 - 1
#: The largest output side (the model takes 200 x 88).
MAX_OUT = 4096


class PreprocessError(ExportError, ValueError):
    """A frame or a preprocessing description that cannot be used."""


def area_weights(n_in: int, n_out: int) -> np.ndarray:
    """[n_out, n_in] matrix of the area filter (rows sum to 1)."""
    if n_in <= 0 or n_out <= 0:
        raise PreprocessError(f"cannot resize {n_in} pixels to {n_out}")
    s = n_in / n_out
    w = np.zeros((n_out, n_in), dtype=np.float64)
    for i in range(n_out):
        lo, hi = i * s, (i + 1) * s
        k0 = int(np.floor(lo))
        k1 = min(int(np.ceil(hi)), n_in)
        for k in range(k0, k1):
            overlap = min(hi, k + 1) - max(lo, k)
            if overlap > 0:
                w[i, k] = overlap / s
    return w


@dataclass(frozen=True)
class Preprocessing:
    """Crop box (for a reference frame), resize method and scale."""

    reference_width: int = 800
    reference_height: int = 600
    crop_left: int = 0
    crop_top: int = 90
    crop_right: int = 800
    crop_bottom: int = 485
    resize_method: str = "area"
    out_width: int = 200
    out_height: int = 88
    scale: float = SCALE

    def __post_init__(self) -> None:
        if self.resize_method != "area":
            raise PreprocessError(f"preprocessing.resize.method: {describe(self.resize_method)}; only 'area' is defined")
        box = [self.crop_left, self.crop_top, self.crop_right, self.crop_bottom]
        rw, rh = self.reference_width, self.reference_height
        if not (0 <= self.crop_left < self.crop_right <= rw and 0 <= self.crop_top < self.crop_bottom <= rh):
            raise PreprocessError(f"preprocessing.crop_box: {box} is empty or outside the reference size {rw}x{rh}")
        if not (0 < self.out_width <= MAX_OUT and 0 < self.out_height <= MAX_OUT):
            raise PreprocessError(f"preprocessing.resize: {self.out_width}x{self.out_height}, each side must be 1 to {MAX_OUT}")
        # Compared as the runtime reads it: rounded to float32 first.
        as_f32 = float(np.float32(self.scale)) if math.isfinite(self.scale) else math.nan
        if not (math.isfinite(as_f32) and abs(as_f32 - SCALE) <= SCALE_TOLERANCE):
            raise PreprocessError(f"preprocessing.scale: {self.scale}; only 1/255 is defined")

    def crop_box(self, width: int, height: int) -> tuple[int, int, int, int]:
        """(left, top, right, bottom) in pixels of a width × height frame."""

        def scale(v: int, size: int, ref: int) -> int:
            return (2 * v * size + ref) // (2 * ref)

        box = (
            scale(self.crop_left, width, self.reference_width),
            scale(self.crop_top, height, self.reference_height),
            scale(self.crop_right, width, self.reference_width),
            scale(self.crop_bottom, height, self.reference_height),
        )
        if box[2] <= box[0] or box[3] <= box[1]:
            raise PreprocessError(f"a {width}x{height} frame leaves an empty crop box {box}")
        return box

    def apply(self, rgb: np.ndarray) -> np.ndarray:
        """uint8 [H, W, 3] RGB frame → float32 [3, out_height, out_width]."""
        if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
            raise PreprocessError(f"expected a uint8 [H, W, 3] RGB frame, got {rgb.dtype} {list(rgb.shape)}")
        h, w, _ = rgb.shape
        left, top, right, bottom = self.crop_box(w, h)
        crop = rgb[top:bottom, left:right].astype(np.float64)
        wy = area_weights(bottom - top, self.out_height)
        wx = area_weights(right - left, self.out_width)
        # [oh, ih] @ [ih, iw, 3] -> [oh, iw, 3]; then columns.
        rows = np.einsum("oi,iwc->owc", wy, crop)
        out = np.einsum("pw,owc->cop", wx, rows)
        return (out * self.scale).astype(np.float32)

    def to_dict(self) -> dict[str, Any]:
        return {
            "reference_size": [self.reference_width, self.reference_height],
            "crop_box": [self.crop_left, self.crop_top, self.crop_right, self.crop_bottom],
            "crop_rounding": "x' = (2*x*W + W_ref) // (2*W_ref)",
            "resize": {"method": self.resize_method, "width": self.out_width, "height": self.out_height},
            "scale": self.scale,
            "channel_order": "RGB",
            "layout": "NCHW",
            "dtype": "float32",
        }

    @classmethod
    def from_dict(cls, d: Any) -> Preprocessing:
        """The manifest's ``preprocessing``, with the runtime's types and rules."""

        def get(obj: Any, key: str, where: str) -> Any:
            if not isinstance(obj, dict):
                raise PreprocessError(f"{where}: {describe(obj)}, expected an object")
            if key not in obj:
                raise PreprocessError(f"{where}.{key}: missing")
            return obj[key]

        def uints(key: str, n: int) -> list[int]:
            v = get(d, key, "preprocessing")
            ok = isinstance(v, list) and len(v) == n and all(isinstance(x, int) and not isinstance(x, bool) and 0 <= x <= _U32 for x in v)
            if not ok:
                raise PreprocessError(f"preprocessing.{key}: {describe(v)}, expected {n} integers in 0..{_U32}")
            return v

        def string(obj: Any, key: str, where: str, want: str) -> str:
            v = get(obj, key, where)
            if v != want:
                raise PreprocessError(f"{where}.{key}: {describe(v)}, expected {want!r}")
            return v

        rw, rh = uints("reference_size", 2)
        left, top, right, bottom = uints("crop_box", 4)
        resize = get(d, "resize", "preprocessing")
        method = get(resize, "method", "preprocessing.resize")
        if not isinstance(method, str):
            raise PreprocessError(f"preprocessing.resize.method: {describe(method)}, expected a string")
        size = [get(resize, "width", "preprocessing.resize"), get(resize, "height", "preprocessing.resize")]
        if not all(isinstance(x, int) and not isinstance(x, bool) and 0 <= x < 2**64 for x in size):
            raise PreprocessError(f"preprocessing.resize: width and height {', '.join(describe(x) for x in size)}, expected integers")
        scale = get(d, "scale", "preprocessing")
        if isinstance(scale, bool) or not isinstance(scale, (int, float)) or isinstance(scale, int) and abs(scale) > 2**64:
            raise PreprocessError(f"preprocessing.scale: {describe(scale)}; only 1/255 is defined")
        string(d, "channel_order", "preprocessing", "RGB")
        string(d, "layout", "preprocessing", "NCHW")
        string(d, "dtype", "preprocessing", "float32")
        return cls(
            reference_width=rw,
            reference_height=rh,
            crop_left=left,
            crop_top=top,
            crop_right=right,
            crop_bottom=bottom,
            resize_method=method,
            out_width=size[0],
            out_height=size[1],
            scale=float(scale),
        )


DEFAULT = Preprocessing()
