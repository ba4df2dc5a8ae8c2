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

Why area and not bilinear: the frame is shrunk about 4×; bilinear without
antialiasing aliases, and PIL's antialiased filters round to uint8 between
passes, which a second implementation can match only by copying PIL.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np


class PreprocessError(ValueError):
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
    scale: float = 1.0 / 255.0

    def __post_init__(self) -> None:
        if self.resize_method != "area":
            raise PreprocessError(f"resize_method {self.resize_method!r} is not supported (only 'area')")
        if not (0 <= self.crop_left < self.crop_right <= self.reference_width):
            raise PreprocessError("crop_left/crop_right outside the reference width")
        if not (0 <= self.crop_top < self.crop_bottom <= self.reference_height):
            raise PreprocessError("crop_top/crop_bottom outside the reference height")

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
    def from_dict(cls, d: dict[str, Any]) -> Preprocessing:
        try:
            rw, rh = d["reference_size"]
            left, top, right, bottom = d["crop_box"]
            resize = d["resize"]
            p = cls(
                reference_width=int(rw),
                reference_height=int(rh),
                crop_left=int(left),
                crop_top=int(top),
                crop_right=int(right),
                crop_bottom=int(bottom),
                resize_method=str(resize["method"]),
                out_width=int(resize["width"]),
                out_height=int(resize["height"]),
                scale=float(d["scale"]),
            )
        except (KeyError, TypeError, ValueError) as e:
            raise PreprocessError(f"preprocessing: malformed field ({e!r})") from None
        if d.get("channel_order") != "RGB" or d.get("layout") != "NCHW":
            raise PreprocessError("preprocessing: only channel_order RGB and layout NCHW are supported")
        return p


DEFAULT = Preprocessing()
