"""The training run's settings: one TOML file, validated, the paper's recipe as defaults.

Owns `TrainConfig` and its sections, `load` (a TOML file into a checked
config) and `to_dict` (the form written into every checkpoint and into the
exported bundle's provenance). A config is checked whole before anything
runs: an unknown section or key, a value of the wrong type or outside its
range is a `TrainConfigError` naming the key (``loss.alpha_steer``). Reading
the file is the only I/O; nothing here touches data or models.

The file's sections and their defaults (the paper's "Architecture and
Training" section, or our stated choice):

    extends = "other.toml"   (optional: that file's settings under this one's)
    seed = 0
    [model]     ModelConfig's fields (config.py): the paper's architecture
    [data]      format "carla100" | "corl2017"; previous "applied" | "expert";
                colour_order "RGB" | "BGR" (CoRL2017 files); subsample 1.0
                (the paper trains on 0.1); validation 0.1 (share of
                episodes); skip_bad false
    [loss]      lambda_controls 0.8, kappa_ccm 0.1, tau_stop 0.1;
                alpha_steer 0.5, beta_throttle 0.45, gamma_brake 0.05;
                stop_form "l1" | "bce" (L_SG's form; the paper's is L1)
    [noise]     sigma_controls 0.1, sigma_speed 1.0 (m/s), clip true
    [optim]     lr 1e-4, batch_size 64 (the global batch), epochs 100,
                scheduler "none" | "step", step_epochs 10, step_gamma 0.5
    [ablation]  single_stage, no_noise, no_state_token, no_stop_loss,
                no_ccm: all false (the paper's table, one switch each)
    [ccm]       epochs 20, lr 1e-3, batch_size 256: the CCM's pretraining
    [copycat]   previous_dropout 0.0, keyframe_weight 0.0, stationary_keep
                1.0, speed_head 0.0, speed_swap 0.0: remedies for copying
                the previous controls or the speed, each off (the paper's
                recipe) unless set
    [drive]     every 0 (epochs; 0 = never), episodes
                "training-empty,training-regular", time_limit 60 (s),
                suite_seed 3 (a tuning seed: never 1 or 2, the
                benchmark's), jobs 2, select "val_mae" | "driving": the
                closed-loop evaluation during training
    [compute]   autocast "none" | "bf16", channels_last false, compile false,
                fused_optimizer false, threads 0 (all), interop_threads 0
                (torch's): how the step
                runs, measured by ``statedrive-export train-bench``
"""

from __future__ import annotations

import dataclasses
import math
import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from . import files
from .config import MAX_SEED, ConfigError, ModelConfig
from .errors import TrainError, describe, one_line

#: The largest config file read.
LIMIT = files.MIB


class TrainConfigError(TrainError):
    """A training config that cannot run: the message names the key."""


def _range(lo: float, hi: float, *, lo_open: bool = False) -> dict[str, Any]:
    return {"range": (lo, hi, lo_open)}


def _choice(*values: str) -> dict[str, Any]:
    return {"choices": values}


@dataclass(frozen=True)
class DataConfig:
    format: str = field(default="carla100", metadata=_choice("carla100", "corl2017"))
    previous: str = field(default="applied", metadata=_choice("applied", "expert"))
    colour_order: str = field(default="RGB", metadata=_choice("RGB", "BGR"))
    subsample: float = field(default=1.0, metadata=_range(0.0, 1.0, lo_open=True))
    validation: float = field(default=0.1, metadata=_range(0.0, 0.9))
    skip_bad: bool = False


@dataclass(frozen=True)
class LossConfig:
    lambda_controls: float = field(default=0.8, metadata=_range(0.0, 100.0))
    kappa_ccm: float = field(default=0.1, metadata=_range(0.0, 100.0))
    tau_stop: float = field(default=0.1, metadata=_range(0.0, 100.0))
    alpha_steer: float = field(default=0.5, metadata=_range(0.0, 100.0))
    beta_throttle: float = field(default=0.45, metadata=_range(0.0, 100.0))
    gamma_brake: float = field(default=0.05, metadata=_range(0.0, 100.0))
    #: L_SG's form: the paper's mean L1 error of the stop intentions, or
    #: their binary cross-entropy (whose gradient in the sigmoid's logit,
    #: p − y, does not vanish where the sigmoid saturates; L1's does, and
    #: with 15–25 % of frames stopping for a pedestrian or a vehicle the L1
    #: optimum is "go" until the image separates them).
    stop_form: str = field(default="l1", metadata=_choice("l1", "bce"))
    #: L_SG's weight on the entries whose label says stop (1: the paper's,
    #: every entry alike). The pedestrian and vehicle intentions stop on
    #: 12-14 % of frames, and a stop/go stage that always says "go" is
    #: where L1 leaves them (their validation accuracy equals the constant
    #: baseline); about 6 weighs those stops as much as the goes.
    stop_positive_weight: float = field(default=1.0, metadata=_range(1.0, 100.0))


@dataclass(frozen=True)
class NoiseConfig:
    sigma_controls: float = field(default=0.1, metadata=_range(0.0, 10.0))
    sigma_speed: float = field(default=1.0, metadata=_range(0.0, 100.0))
    clip: bool = True


@dataclass(frozen=True)
class OptimConfig:
    lr: float = field(default=1e-4, metadata=_range(0.0, 1.0, lo_open=True))
    batch_size: int = field(default=64, metadata=_range(1, 65536))
    epochs: int = field(default=100, metadata=_range(1, 100000))
    scheduler: str = field(default="none", metadata=_choice("none", "step"))
    step_epochs: int = field(default=10, metadata=_range(1, 100000))
    step_gamma: float = field(default=0.5, metadata=_range(0.0, 1.0, lo_open=True))


@dataclass(frozen=True)
class AblationConfig:
    single_stage: bool = False
    no_noise: bool = False
    no_state_token: bool = False
    no_stop_loss: bool = False
    no_ccm: bool = False


@dataclass(frozen=True)
class CopycatConfig:
    """Remedies for a model that copies its previous controls (each off by default: the paper's recipe)."""

    #: Share of training samples whose previous controls in the state token
    #: are zeroed (ChauffeurNet's past-motion dropout); the speed stays.
    previous_dropout: float = field(default=0.0, metadata=_range(0.0, 1.0))
    #: Keyframe weighting (Wen et al. 2021): a sample's control loss is
    #: weighted by ``1 + k · |Δ label|`` (the expert's change of steer,
    #: throttle and brake from the frame before), normalised to a mean of 1.
    keyframe_weight: float = field(default=0.0, metadata=_range(0.0, 1000.0))
    #: Share of the still frames where the expert holds the brake that are
    #: kept for training (CILRS's balancing of stationary frames).
    stationary_keep: float = field(default=1.0, metadata=_range(0.0, 1.0, lo_open=True))
    #: Weight of CILRS's speed-prediction head (the speed from the backbone's
    #: features, L1, training only); 0 = no head.
    speed_head: float = field(default=0.0, metadata=_range(0.0, 100.0))
    #: Share of training samples whose state-token speed is another
    #: sample's, drawn at random from the data (per seed, epoch and row):
    #: for them the speed says nothing, so what "still" means (a stop) must
    #: come from the image. Aimed at a stop/go stage that copies the speed
    #: (docs/driving.md, the stop probe).
    speed_swap: float = field(default=0.0, metadata=_range(0.0, 1.0))


@dataclass(frozen=True)
class DriveConfig:
    """The closed-loop evaluation during training, and which checkpoint is the best."""

    #: Drive every this many epochs (and after the last); 0 = never.
    every: int = field(default=0, metadata=_range(0, 100000))
    #: Which nocrash-small episodes: comma-separated parts of their names.
    episodes: str = field(default="training-empty,training-regular", metadata={"pattern": r"[a-z0-9-]+(,[a-z0-9-]+)*"})
    #: Each episode ends by this many simulated seconds, s.
    time_limit: float = field(default=60.0, metadata=_range(1.0, 3600.0))
    #: The suite's seed (routes, towns, traffic): a tuning seed, never the
    #: benchmark's 1 or 2, so that checkpoints judged by driving are not
    #: chosen on the routes they are then evaluated on.
    suite_seed: int = field(default=3, metadata=_range(0, 2**32 - 1))
    #: Threads of the benchmark.
    jobs: int = field(default=2, metadata=_range(1, 64))
    #: What makes ``best.pt``: the lowest validation MAE, or the best driving
    #: (the highest mean completion, success counting 1; ties by val_mae).
    select: str = field(default="val_mae", metadata=_choice("val_mae", "driving"))


@dataclass(frozen=True)
class ComputeConfig:
    """How the training step runs on this machine (not the recipe; bf16 changes the numerics)."""

    autocast: str = field(default="none", metadata=_choice("none", "bf16"))
    channels_last: bool = False
    compile: bool = False
    #: Adam's fused kernel (one pass over all parameters; the same update).
    fused_optimizer: bool = False
    #: torch's intra-op threads; 0 = the cores this process may use.
    threads: int = field(default=0, metadata=_range(0, 1024))
    #: torch's inter-op threads; 0 = torch's default.
    interop_threads: int = field(default=0, metadata=_range(0, 1024))


@dataclass(frozen=True)
class CcmConfig:
    epochs: int = field(default=20, metadata=_range(1, 100000))
    lr: float = field(default=1e-3, metadata=_range(0.0, 1.0, lo_open=True))
    batch_size: int = field(default=256, metadata=_range(1, 1 << 20))


_SECTIONS: dict[str, type] = {
    "data": DataConfig,
    "loss": LossConfig,
    "noise": NoiseConfig,
    "optim": OptimConfig,
    "ablation": AblationConfig,
    "ccm": CcmConfig,
    "copycat": CopycatConfig,
    "drive": DriveConfig,
    "compute": ComputeConfig,
}


@dataclass(frozen=True)
class TrainConfig:
    seed: int = 0
    model: ModelConfig = field(default_factory=ModelConfig)
    data: DataConfig = field(default_factory=DataConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    noise: NoiseConfig = field(default_factory=NoiseConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    ablation: AblationConfig = field(default_factory=AblationConfig)
    ccm: CcmConfig = field(default_factory=CcmConfig)
    copycat: CopycatConfig = field(default_factory=CopycatConfig)
    drive: DriveConfig = field(default_factory=DriveConfig)
    compute: ComputeConfig = field(default_factory=ComputeConfig)

    @property
    def stop_loss(self) -> bool:
        """Whether the stop/go loss trains (not in the single-stage or w/o S/G ablations)."""
        return not (self.ablation.single_stage or self.ablation.no_stop_loss)

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {"seed": self.seed, "model": self.model.to_dict()}
        for name in _SECTIONS:
            out[name] = dataclasses.asdict(getattr(self, name))
        return out


def _value(section: str, f: dataclasses.Field, v: Any) -> Any:
    key = f"{section}.{f.name}"
    want = f.type if isinstance(f.type, type) else {"int": int, "float": float, "bool": bool, "str": str}[f.type]
    if want is bool:
        if not isinstance(v, bool):
            raise TrainConfigError(f"{key} is {describe(v)}, expected true or false")
        return v
    if want is str:
        if "pattern" in f.metadata:
            if not isinstance(v, str) or len(v) > 1000 or not re.fullmatch(f.metadata["pattern"], v):
                raise TrainConfigError(f"{key} is {describe(v)}, expected text matching {f.metadata['pattern']}")
            return v
        choices = f.metadata.get("choices", ())
        if not isinstance(v, str) or v not in choices:
            raise TrainConfigError(f"{key} is {describe(v)}, expected one of {list(choices)}")
        return v
    if isinstance(v, bool) or not isinstance(v, (int, float)) or (want is int and not isinstance(v, int)):
        raise TrainConfigError(f"{key} is {describe(v)}, expected {'an integer' if want is int else 'a number'}")
    lo, hi, lo_open = f.metadata["range"]
    if not math.isfinite(v) or not (lo < v if lo_open else lo <= v) or not v <= hi:
        raise TrainConfigError(f"{key} is {describe(v)}, expected {'(' if lo_open else '['}{lo}, {hi}]")
    return float(v) if want is float else v


def _section(name: str, cls: type, d: Any) -> Any:
    if not isinstance(d, dict):
        raise TrainConfigError(f"[{name}] is {describe(d)}, expected a table")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(d) - set(fields))
    if unknown:
        raise TrainConfigError(f"unknown key {name}.{unknown[0]}; [{name}] takes {sorted(fields)}")
    return cls(**{k: _value(name, fields[k], v) for k, v in d.items()})


def from_dict(d: Any) -> TrainConfig:
    """A checked `TrainConfig` from the parsed TOML (or a checkpoint's copy)."""
    if not isinstance(d, dict):
        raise TrainConfigError(f"the config is {describe(d)}, expected a table")
    known = {"seed", "model", *_SECTIONS}
    unknown = sorted(set(d) - known)
    if unknown:
        raise TrainConfigError(f"unknown key {unknown[0]}; a training config takes {sorted(known)}")
    seed = d.get("seed", 0)
    if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed <= MAX_SEED:
        raise TrainConfigError(f"seed is {describe(seed)}, expected an integer in 0..{MAX_SEED}")
    try:
        model = ModelConfig.from_dict(d.get("model", {}))
        model.check_runtime()
    except ConfigError as e:
        raise TrainConfigError(f"[model]: {e}") from None
    sections = {name: _section(name, cls, d.get(name, {})) for name, cls in _SECTIONS.items()}
    loss = sections["loss"]
    if loss.lambda_controls * (loss.alpha_steer + loss.beta_throttle + loss.gamma_brake) == 0.0:
        raise TrainConfigError(
            "[loss]: lambda_controls × (alpha_steer + beta_throttle + gamma_brake) is 0: the controls would never be trained"
        )
    return TrainConfig(seed=seed, model=model, **sections)


#: How deep ``extends`` may chain.
MAX_EXTENDS = 8


def _parse(path: Path, depth: int, seen: tuple[Path, ...]) -> dict[str, Any]:
    """The TOML file at ``path``, over the file its ``extends`` names (a
    path relative to it): tables merged key by key, this file's values win."""
    data = files.read_bytes(path, LIMIT, TrainConfigError)
    try:
        parsed = tomllib.loads(data.decode("utf-8"))
    except (UnicodeDecodeError, tomllib.TOMLDecodeError) as e:
        raise TrainConfigError(f"{path}: not a TOML file ({one_line(e)})") from None
    except RecursionError:
        raise TrainConfigError(f"{path}: not a TOML file this reads (arrays or tables nested too deep)") from None
    base = parsed.pop("extends", None)
    if base is None:
        return parsed
    if not isinstance(base, str) or not base:
        raise TrainConfigError(f"{path}: extends is {describe(base)}, expected the path of another config")
    target = (path.parent / base).resolve()
    if target in seen:
        raise TrainConfigError(f"{path}: extends {base} makes a loop")
    if depth >= MAX_EXTENDS:
        raise TrainConfigError(f"{path}: extends chains more than {MAX_EXTENDS} files")
    merged = _parse(target, depth + 1, (*seen, target))
    for key, value in parsed.items():
        if isinstance(value, dict) and isinstance(merged.get(key), dict):
            merged[key] = {**merged[key], **value}
        else:
            merged[key] = value
    return merged


def load(path: Path) -> TrainConfig:
    """Read and check a TOML training config (and the ones it ``extends``)."""
    path = Path(path)
    parsed = _parse(path, 0, (path.resolve(),))
    try:
        return from_dict(parsed)
    except TrainConfigError as e:
        raise TrainConfigError(f"{path}: {e}") from None
