"""The model's hyper-parameters: one object, the paper's values as defaults.

Owns `ModelConfig`, the single place where the architecture's sizes live. It is
written into the bundle's manifest (``manifest.json`` → ``model``) and into
every checkpoint, so the runtime and a later export see the same numbers.
A config is checked when it is made, before any model is built: every field
has its type and a range (`INT_RANGES`, ...), the whole model at most
`MAX_PARAMETERS`; `ModelConfig.check_runtime` adds the sizes the vehicle
runtime is built for (`RUNTIME_SIZES`, from ``runtime/src/model/contract.rs``),
which a bundle or a checkpoint to export must have. Also the state token's
order, units and the ranges ``statedrive infer`` accepts (`STATE_RANGES`),
and the seeds ``init`` and ``synth`` take (`MAX_SEED`).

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

from .errors import describe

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
#: Their ranges, inclusive: what ``statedrive infer`` accepts (check_state in
#: runtime/src/bin/statedrive/main.rs); the reference oracle takes the same.
#: Below this speed the car is still, m/s (the closed loop's, the guard's and the training data's).
STILL_SPEED = 0.1
STATE_RANGES: tuple[tuple[float, float], ...] = ((0.0, 100.0), (-1.0, 1.0), (0.0, 1.0), (0.0, 1.0))
#: The CCM's inputs, in order (the paper: steer, throttle, brake, speed at t).
CCM_INPUT_ORDER: tuple[str, ...] = ("steer", "throttle", "brake", "speed")
#: Stage 1's outputs: stop intentions, 1 = must stop.
STOP_ORDER: tuple[str, ...] = ("traffic_light", "pedestrian", "vehicle")
#: Stage 2's outputs.
CONTROL_ORDER: tuple[str, ...] = ("steer", "throttle", "brake")


#: The seeds ``init`` and ``synth`` take (and a manifest's ``provenance.seed``).
MAX_SEED = 2**32 - 1

#: Activation names a config may use (`model.activation` builds them).
ACTIVATIONS: tuple[str, ...] = ("elu", "gelu", "relu", "sigmoid", "tanh", "identity")

#: Inclusive bounds of every integer field, and of each entry of the conv lists
#: (at most `MAX_CONV_LAYERS` of them): generous for training, small enough
#: that building the model cannot exhaust memory.
INT_RANGES: dict[str, tuple[int, int]] = {
    "image_width": (1, 4096),
    "image_height": (1, 4096),
    "dim": (1, 1024),
    "depth": (1, 32),
    "heads": (1, 32),
    "dim_head": (1, 512),
    "mlp_dim": (1, 8192),
    "state_size": (1, 16),
    "head_hidden": (1, 1024),
    "ccm_hidden": (1, 1024),
    "ccm_layers": (2, 16),
    "stages": (1, 2),
}
CONV_RANGES: dict[str, tuple[int, int]] = {"conv_channels": (1, 1024), "conv_kernels": (1, 15), "conv_strides": (1, 8)}
MAX_CONV_LAYERS = 16
#: The most scalar parameters a config may describe (the paper's model has 2.3 M).
MAX_PARAMETERS = 100_000_000

#: The sizes the vehicle runtime's buffers are built for (runtime/src/model/contract.rs).
RUNTIME_SIZES: dict[str, int] = {
    "image_width": 200,
    "image_height": 88,
    "dim": 64,
    "state_size": 4,
    "feature_channels": 64,
    "feature_height": 4,
    "feature_width": 18,
    "num_tokens": 72,
}


#: Where the state token may enter the model (`ModelConfig.state_into`).
STATE_INTO = ("stage1", "stage2")


class ConfigError(ValueError):
    """A configuration that names an unknown field or an impossible value."""


def _is_int(v: object) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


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
    #: 2: the paper's stop/go stage then command stage; 1: the single-stage
    #: ablation (the command stage alone, on the backbone tokens).
    stages: int = 2
    #: Whether the state token holds the previous steer, throttle and brake
    #: (the paper: true). False: speed only; the three inputs stay in the
    #: graph (the runtime's state contract is the same) and are multiplied by
    #: zero before their lift, so a model cannot copy its previous pedals.
    previous_controls: bool = True
    #: Where the state token enters: ``stage1`` (the paper: token 0 of the
    #: stop/go stage, and through its output the command stage) or
    #: ``stage2`` (the stop/go stage on a state-free token, the state added
    #: to token 0 of its output: only the command stage reads the speed).
    #: Same parameters and bundle contract; two stages only.
    state_into: str = "stage1"
    commands: tuple[str, ...] = field(default=COMMAND_NAMES)

    def __post_init__(self) -> None:
        # Types and ranges first: nothing below may meet a huge or odd value.
        for name, (lo, hi) in INT_RANGES.items():
            v = getattr(self, name)
            if not _is_int(v) or not lo <= v <= hi:
                raise ConfigError(f"model config: {name} is {describe(v)}, expected an integer in {lo}..{hi}")
        for name, (lo, hi) in CONV_RANGES.items():
            v = getattr(self, name)
            if not isinstance(v, tuple) or not 1 <= len(v) <= MAX_CONV_LAYERS:
                raise ConfigError(f"model config: {name} is {describe(v)}, expected a list of 1 to {MAX_CONV_LAYERS} integers")
            for i, x in enumerate(v):
                if not _is_int(x) or not lo <= x <= hi:
                    raise ConfigError(f"model config: {name}[{i}] is {describe(x)}, expected an integer in {lo}..{hi}")
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if f.name.endswith("_activation") and (not isinstance(v, str) or v not in ACTIVATIONS):
                raise ConfigError(f"model config: {f.name} is {describe(v)}; known: {list(ACTIVATIONS)}")
        d = self.dropout
        if isinstance(d, bool) or not isinstance(d, (int, float)) or not 0.0 <= d < 1.0:
            raise ConfigError(f"model config: dropout is {describe(d)}, expected a number in [0, 1)")
        if not isinstance(self.previous_controls, bool):
            raise ConfigError(f"model config: previous_controls is {describe(self.previous_controls)}, expected true or false")
        if self.state_into not in STATE_INTO:
            raise ConfigError(f"model config: state_into is {describe(self.state_into)}; known: {list(STATE_INTO)}")
        if self.state_into != "stage1" and self.stages != 2:
            raise ConfigError(f"model config: state_into = {self.state_into!r} needs two stages (stages is {self.stages})")
        c = self.commands
        if not isinstance(c, tuple) or not all(isinstance(x, str) for x in c):
            raise ConfigError(f"model config: commands is {describe(c)}, expected a list of command names")
        unknown = [describe(x) for x in c if x not in COMMAND_CODES]
        if unknown:
            raise ConfigError(f"model config: unknown command(s) {', '.join(unknown[:5])}; known: {list(COMMAND_NAMES)}")
        if not c or len(set(c)) != len(c):
            raise ConfigError(f"model config: commands {list(c)}: each of {list(COMMAND_NAMES)} at most once, at least one")
        n = len(self.conv_channels)
        if not (len(self.conv_kernels) == n == len(self.conv_strides)):
            raise ConfigError("conv_channels, conv_kernels and conv_strides must have the same length")
        if self.dim % self.state_size != 0:
            raise ConfigError(f"dim ({self.dim}) must be divisible by state_size ({self.state_size})")
        if self.feature_height <= 0 or self.feature_width <= 0:
            raise ConfigError("the backbone reduces the image to nothing")
        if self.total_parameters() > MAX_PARAMETERS:
            raise ConfigError(f"model config: {self.total_parameters()} parameters, more than the {MAX_PARAMETERS} a model may have")

    def check_runtime(self) -> None:
        """Raise `ConfigError` unless the vehicle runtime can load this model (`RUNTIME_SIZES`)."""
        for name, want in RUNTIME_SIZES.items():
            got = getattr(self, name)
            if got != want:
                raise ConfigError(f"model config: {name} is {got}; the runtime is built for {want}")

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
    def from_dict(cls, d: Any, required: tuple[str, ...] = ()) -> ModelConfig:
        """The config of a manifest's or checkpoint's ``model``: fields missing
        take the defaults, except those in ``required``."""
        if not isinstance(d, dict):
            raise ConfigError(f"model config: {describe(d)}, expected an object of fields")
        if not all(isinstance(k, str) for k in d):
            raise ConfigError("model config: a field name that is not a string")
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ConfigError(f"model config: unknown field(s) {', '.join(describe(k) for k in unknown[:5])}")
        missing = [k for k in required if k not in d]
        if missing:
            raise ConfigError(f"model config: missing field(s) {missing}")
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

    def branch_parameters(self) -> int:
        """One command's stages; the single stage is stage 1 with the control head."""
        if self.stages == 1:
            return self.stage1_parameters() - self.head_parameters(len(STOP_ORDER)) + self.head_parameters(len(CONTROL_ORDER))
        return self.stage1_parameters() + self.stage2_parameters()

    def ccm_parameters(self) -> int:
        h = self.ccm_hidden
        sizes = [len(CCM_INPUT_ORDER)] + [h] * (self.ccm_layers - 1) + [1]
        return sum(a * b + b for a, b in zip(sizes, sizes[1:]))

    def total_parameters(self) -> int:
        return self.backbone_parameters() + len(self.commands) * self.branch_parameters() + self.ccm_parameters()
