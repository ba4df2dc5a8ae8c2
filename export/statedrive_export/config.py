"""The model's hyper-parameters: one object, the paper's values as defaults.

Owns `ModelConfig`, the single place where the architecture's sizes live. It is
written into the bundle's manifest (``manifest.json`` → ``model``) and into
every checkpoint, so the runtime and a later export see the same numbers.

What the paper fixes (Sec. "Architecture and Training"): image 200×88, a
backbone of 5 conv layers with ELU (24, 36, 48 filters 5×5 stride 2; two 64
filters 3×3 stride 1), D = 64, 3 heads, depth 4 per stage, 4 state scalars each
lifted to D/4, a learnable positional embedding over N+1 tokens, a 3-layer
CCM with ELU.

What the paper leaves open, and what we chose (and why):

- ``dim_head = 64``: D = 64 is not divisible by 3 heads, so each head keeps its
  own width (inner 3 × 64 = 192, projected back to 64), as in vit-pytorch,
  which the authors' ViT lineage uses.
- ``mlp_dim = 128`` (2 × D) with GELU: the MAC count measured for this design
  (27.3 M per stage, the design figure in docs/model.md) is met exactly by 128; GELU is the ViT default.
- pre-norm encoder layers, a final LayerNorm per stage, no bias on the fused
  QKV projection (vit-pytorch's layout).
- heads (FFN on token 0, already normalised by the stage's final LayerNorm):
  Linear(D, 64) → GELU → Linear(64, k).
- output activations: sigmoid for the stop signals (intentions in [0, 1]),
  tanh for steer ([−1, 1] as in CARLA), sigmoid for throttle and brake.
- CCM hidden width 64, ELU after the first two layers, linear output (m/s).
- dropout 0.0: the paper gives none; training may set it.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

#: High-level commands, in branch order, with their CARLA `directions` codes.
COMMANDS: tuple[tuple[str, int], ...] = (
    ("follow_lane", 2),
    ("left", 3),
    ("right", 4),
    ("straight", 5),
)
COMMAND_NAMES: tuple[str, ...] = tuple(name for name, _ in COMMANDS)
COMMAND_CODES: dict[str, int] = dict(COMMANDS)

#: The state token's scalars, in input order, with their units.
STATE_ORDER: tuple[str, ...] = ("speed", "steer", "throttle", "brake")
STATE_UNITS: tuple[str, ...] = ("m/s", "1", "1", "1")
#: The CCM's inputs, in order (the paper: steer, throttle, brake, speed at t).
CCM_INPUT_ORDER: tuple[str, ...] = ("steer", "throttle", "brake", "speed")
#: Stage 1's outputs: stop intentions, 1 = must stop.
STOP_ORDER: tuple[str, ...] = ("traffic_light", "pedestrian", "vehicle")
#: Stage 2's outputs.
CONTROL_ORDER: tuple[str, ...] = ("steer", "throttle", "brake")


class ConfigError(ValueError):
    """A configuration that names an unknown field or an impossible value."""


@dataclass(frozen=True)
class ModelConfig:
    """Every size of the model. Defaults are the paper's (or our stated choice)."""

    image_width: int = 200
    image_height: int = 88
    conv_channels: tuple[int, ...] = (24, 36, 48, 64, 64)
    conv_kernels: tuple[int, ...] = (5, 5, 5, 3, 3)
    conv_strides: tuple[int, ...] = (2, 2, 2, 1, 1)
    conv_activation: str = "elu"
    dim: int = 64
    depth: int = 4
    heads: int = 3
    dim_head: int = 64
    mlp_dim: int = 128
    mlp_activation: str = "gelu"
    dropout: float = 0.0
    state_size: int = 4
    head_hidden: int = 64
    head_activation: str = "gelu"
    stop_activation: str = "sigmoid"
    steer_activation: str = "tanh"
    pedal_activation: str = "sigmoid"
    ccm_hidden: int = 64
    ccm_layers: int = 3
    ccm_activation: str = "elu"
    commands: tuple[str, ...] = field(default=COMMAND_NAMES)

    def __post_init__(self) -> None:
        n = len(self.conv_channels)
        if not (len(self.conv_kernels) == n == len(self.conv_strides)):
            raise ConfigError("conv_channels, conv_kernels and conv_strides must have the same length")
        if self.dim % self.state_size != 0:
            raise ConfigError(f"dim ({self.dim}) must be divisible by state_size ({self.state_size})")
        for name in ("dim", "depth", "heads", "dim_head", "mlp_dim", "head_hidden", "ccm_hidden"):
            if getattr(self, name) <= 0:
                raise ConfigError(f"{name} must be positive, got {getattr(self, name)}")
        if self.ccm_layers < 2:
            raise ConfigError(f"ccm_layers must be at least 2, got {self.ccm_layers}")
        unknown = [c for c in self.commands if c not in COMMAND_CODES]
        if unknown:
            raise ConfigError(f"unknown command(s) {unknown}; known: {list(COMMAND_NAMES)}")
        if self.feature_height <= 0 or self.feature_width <= 0:
            raise ConfigError("the backbone reduces the image to nothing")

    # Derived sizes -----------------------------------------------------------

    def _feature_hw(self) -> tuple[int, int]:
        h, w = self.image_height, self.image_width
        for k, s in zip(self.conv_kernels, self.conv_strides):
            h = (h - k) // s + 1
            w = (w - k) // s + 1
        return h, w

    @property
    def feature_height(self) -> int:
        """Rows of the backbone's feature map (4 for the paper's model)."""
        return self._feature_hw()[0]

    @property
    def feature_width(self) -> int:
        """Columns of the backbone's feature map (18 for the paper's model)."""
        return self._feature_hw()[1]

    @property
    def feature_channels(self) -> int:
        """C, the width of a visual token (64)."""
        return self.conv_channels[-1]

    @property
    def num_tokens(self) -> int:
        """N, the number of visual tokens (72)."""
        return self.feature_height * self.feature_width

    @property
    def inner_dim(self) -> int:
        """heads × dim_head (192)."""
        return self.heads * self.dim_head

    # Serialisation -------------------------------------------------------------

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        return {k: list(v) if isinstance(v, tuple) else v for k, v in d.items()}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ModelConfig:
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ConfigError(f"model config: unknown field(s) {unknown}")
        kwargs = {k: tuple(v) if isinstance(v, list) else v for k, v in d.items()}
        return cls(**kwargs)

    # Parameter counts, from the formula (the tests hold the model to these) ----

    def backbone_parameters(self) -> int:
        total, c_in = 0, 3
        for c, k in zip(self.conv_channels, self.conv_kernels):
            total += c_in * c * k * k + c
            c_in = c
        return total

    def encoder_parameters(self) -> int:
        d, inner, m = self.dim, self.inner_dim, self.mlp_dim
        layer = (
            2 * d  # attention pre-norm
            + d * 3 * inner  # fused QKV, no bias
            + inner * d
            + d  # output projection
            + 2 * d  # MLP pre-norm
            + d * m
            + m
            + m * d
            + d  # MLP
        )
        return self.depth * layer + 2 * d  # + final LayerNorm

    def head_parameters(self, outputs: int) -> int:
        d, h = self.dim, self.head_hidden
        return d * h + h + h * outputs + outputs

    def stage1_parameters(self) -> int:
        d = self.dim
        projection = self.feature_channels * d + d
        lift = self.state_size * (1 * (d // self.state_size) + d // self.state_size)
        pos = (self.num_tokens + 1) * d
        return projection + lift + pos + self.encoder_parameters() + self.head_parameters(len(STOP_ORDER))

    def stage2_parameters(self) -> int:
        return self.encoder_parameters() + self.head_parameters(len(CONTROL_ORDER))

    def ccm_parameters(self) -> int:
        h = self.ccm_hidden
        sizes = [len(CCM_INPUT_ORDER)] + [h] * (self.ccm_layers - 1) + [1]
        return sum(a * b + b for a, b in zip(sizes, sizes[1:]))

    def total_parameters(self) -> int:
        per_branch = self.stage1_parameters() + self.stage2_parameters()
        return self.backbone_parameters() + len(self.commands) * per_branch + self.ccm_parameters()
