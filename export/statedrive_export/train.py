"""Training: the CCM's pretraining and the agent's, the paper's recipe and its ablations.

Owns `train_ccm` (``statedrive-export train-ccm``) and `train`
(``statedrive-export train``): the data of a run (`RunData`: the samples, the
split by episode, the rows each set trains on), the loss, the epoch loop on
one process or under ``torchrun`` (DDP, gloo on CPU, NCCL on GPU), the
metrics, the plot and the checkpoints. Rank 0 alone writes files.

**The loss** (the paper's "Architecture and Training"):
``L = λ L_c + κ L_CCM + τ L_SG``, with
``L_c = α|s − s̄| + β|t − t̄| + γ|b − b̄|`` on the branch of the sample's
command, ``L_SG`` the mean L1 error of the three stop intentions against
``1 − stop_*`` (or, with ``loss.stop_form = "bce"``, their binary
cross-entropy: our switch, not the paper's), and ``L_CCM`` — which the paper names but does not write
out — the L1 error between the frozen CCM's next speed for the *predicted*
controls (with the recorded speed at t) and the recorded speed at t + 1,
over the samples that have a next frame. Each term is a mean over the
samples it covers in the *global* batch: the counts are summed over the
processes before the division, so N processes of 64 / N compute the very
gradient one process of 64 does.

**Noise injection** is on the state token only: zero-mean Gaussian, σ 0.1 on
the three previous controls and σ 1 m/s on the speed, drawn per sample (a
table per epoch from the seed and the epoch, indexed by the sample's row,
so that it does not depend on the number of processes or on a resume),
then clipped to the state's ranges (`config.STATE_RANGES`) unless
``noise.clip`` is false. Not applied in validation.

**Branches.** Frames with command 0 train no branch and are left out. Each
sample goes through its command's branch only; a branch that a batch lacks
gets a zero gradient (a ``0 · Σ p`` term), so that DDP never meets an unused
parameter and one process and N agree exactly — the same zero gradient
coiltraine's "run every branch, mask the loss" gives, at a quarter of the cost.

**Ablations** (the paper's table): ``single_stage`` (the command stage on the
backbone tokens, no stop/go stage, no L_SG), ``no_noise``, ``no_state_token``
(the state token is a standard-normal vector, drawn per sample like the
noise, in training and validation), ``no_stop_loss`` (τ = 0), ``no_ccm``
(κ = 0, no CCM loaded). Data without stop labels (CoRL2017) turn L_SG off
with a warning.

**Determinism.** For a seed on one process a run is reproducible, and a run
killed and resumed (``--resume``) reaches the weights of one that was not:
every random draw comes from (seed, epoch), and the checkpoint written after
each epoch holds the model, optimizer, scheduler, epoch and RNG states.
Checkpoints are written to a temporary file and renamed.

A loss that is not finite stops the run with a `TrainError` naming the step,
the epoch and the batch's rows; the last checkpoint stays as it was.

Never here: reading PNGs (the data layer's cache does that once), writing
from a rank other than 0.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import math
import os
import sys
import time
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from . import checkpoint, data, files, train_config
from .config import COMMANDS, CONTROL_ORDER, STATE_RANGES, STOP_ORDER, ModelConfig
from .config import STILL_SPEED as STILL
from .errors import CheckpointError, TrainError, describe
from .model import CCM, build
from .train_config import TrainConfig

CCM_FORMAT = "statedrive-ccm"
CCM_VERSION = 1
#: Files of a run folder.
LAST, BEST, CCM_FILE, METRICS, PLOT, SPLIT, CONFIG = (
    "last.pt",
    "best.pt",
    "ccm.pt",
    "metrics.jsonl",
    "curves.png",
    "split.json",
    "config.json",
)


# --- processes ------------------------------------------------------------------


@dataclass(frozen=True)
class World:
    """This process's place among the training processes."""

    rank: int = 0
    size: int = 1
    device: torch.device = torch.device("cpu")

    @property
    def main(self) -> bool:
        return self.rank == 0

    def sum(self, values: Sequence[float] | Tensor) -> Tensor:
        """``values`` summed over the processes (float64)."""
        t = torch.as_tensor(values, dtype=torch.float64)
        if self.size > 1:
            t = t.to(self.device)
            torch.distributed.all_reduce(t)
        return t.cpu()


def world(device: str = "auto") -> World:
    """Join the process group when run under ``torchrun`` (``WORLD_SIZE`` > 1)."""
    size = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local = int(os.environ.get("LOCAL_RANK", "0"))
    cuda = torch.cuda.is_available() if device == "auto" else device == "cuda"
    if cuda and not torch.cuda.is_available():
        raise TrainError("--device cuda: no CUDA device is available")
    dev = torch.device(f"cuda:{local}" if cuda else "cpu")
    if cuda:
        torch.cuda.set_device(dev)
    else:
        local_size = int(os.environ.get("LOCAL_WORLD_SIZE", "1"))
        torch.set_num_threads(max(1, (os.cpu_count() or 1) // local_size))
    if size > 1 and not torch.distributed.is_initialized():
        torch.distributed.init_process_group(backend="nccl" if cuda else "gloo")
    return World(rank=rank, size=size, device=dev)


# --- data -------------------------------------------------------------------------


def _is_episode(path: Path) -> bool:
    return (path / "measurements_00000.json").is_file() or (path / "metadata.json").is_file()


def _episode_dirs(path: Path) -> list[Path]:
    if path.name.startswith("."):
        raise TrainError(f"{path}: a hidden folder (a writer's unfinished temporary, such as a killed collect's); not an episode")
    if _is_episode(path):
        return [path]
    # Hidden names are writers' temporaries (a killed collect leaves .episode_N.tmp-PID): never data.
    found = sorted(p for p in path.iterdir() if not p.name.startswith(".") and p.is_dir() and _is_episode(p))
    if not found:
        raise TrainError(f"{path}: no CARLA100 episode in it (a folder with metadata.json or measurements_00000.json)")
    return found


def _h5_files(path: Path) -> list[Path]:
    if path.is_file():
        return [path]
    found = sorted(path.glob("*.h5"))
    if not found:
        raise TrainError(f"{path}: no .h5 file in it")
    return found


@dataclass
class RunData:
    """A run's samples and which rows train and validate."""

    samples: data.Samples
    #: Rows (into ``samples``) of the training and validation sets: command 2-5 only.
    train: np.ndarray
    val: np.ndarray
    #: Branch index (into the model's commands) of every row; -1 for none.
    branch: np.ndarray
    #: The control loss's weight of every row (keyframes; 1 without them),
    #: with a mean of 1 over the training rows.
    weight: np.ndarray
    provenance: dict[str, Any]
    split: dict[str, Any]


def load_data(cfg: TrainConfig, paths: Sequence[Path]) -> RunData:
    """The samples of ``paths`` (episode folders, folders of episodes, HDF5
    files or folders of them), split by episode, subsampled as configured."""
    if not paths:
        raise TrainError("no --data given")
    for p in paths:
        if not Path(p).exists():
            raise TrainError(f"{p}: no such file or folder")
    if cfg.data.format == "carla100":
        sources = [d for p in paths for d in _episode_dirs(Path(p))]
    else:
        sources = [f for p in paths for f in _h5_files(Path(p))]
    seen: dict[Path, Path] = {}
    for src in sources:
        key = src.resolve()
        if key in seen:
            raise TrainError(
                f"{src}: given twice in --data (also as {seen[key]}); an episode in both splits would validate on training data"
            )
        seen[key] = src
    if cfg.data.format == "carla100":
        samples = data.load_carla100(sources, previous=cfg.data.previous, skip_bad=cfg.data.skip_bad)
    else:
        samples = data.load_corl2017(sources, previous=cfg.data.previous, colour_order=cfg.data.colour_order, skip_bad=cfg.data.skip_bad)
    code_to_branch = {code: cfg.model.commands.index(name) for name, code in COMMANDS if name in cfg.model.commands}
    branch = np.full(len(samples), -1, np.int64)
    for code, b in code_to_branch.items():
        branch[samples.command == code] = b
    train_eps, val_eps = data.split_by_episode(samples, cfg.data.validation, cfg.seed)
    rows = np.flatnonzero(branch >= 0)
    train = rows[np.isin(samples.episode[rows], train_eps)]
    val = rows[np.isin(samples.episode[rows], val_eps)]
    balanced = 0
    if cfg.copycat.stationary_keep < 1.0 and len(train):
        held = (samples.speed[train] < STILL) & (samples.controls[train, 2] > 0.0)
        keep = ~held | (np.random.default_rng([cfg.seed, 17]).random(len(train)) < cfg.copycat.stationary_keep)
        balanced = int((~keep).sum())
        train = train[keep]
    if cfg.data.subsample < 1.0 and len(train):
        k = max(1, int(round(cfg.data.subsample * len(train))))
        train = np.sort(np.random.default_rng(cfg.seed).choice(train, size=k, replace=False))
    if len(train) == 0:
        raise TrainError(f"no training samples: {len(samples)} frames, {len(rows)} with a command the model has")
    names = [str(s) for s in sources]
    h = hashlib.sha256()
    for a in (samples.speed, samples.previous, samples.applied, samples.controls, samples.next_speed, samples.command, samples.episode):
        h.update(np.ascontiguousarray(a).tobytes())
    if samples.stop is not None:
        h.update(np.ascontiguousarray(samples.stop).tobytes())
    skipped = list(samples.skipped)
    weight = keyframe_weights(samples, train, cfg.copycat.keyframe_weight)
    provenance = {
        "format": cfg.data.format,
        "paths": relative_names([Path(p) for p in paths]),
        "collection": collection(sources) if cfg.data.format == "carla100" else None,
        "images_sha256": images_sha256(samples),
        "sources": len(names),
        "frames": len(samples),
        "train_samples": len(train),
        "val_samples": len(val),
        "stop_labels": samples.stop is not None,
        "stationary_left_out": balanced,
        "labels_sha256": h.hexdigest(),
        "skipped": skipped,
    }
    split = {
        "train": [names[i] for i in train_eps],
        "validation": [names[i] for i in val_eps],
    }
    return RunData(samples=samples, train=train, val=val, branch=branch, weight=weight, provenance=provenance, split=split)


def relative_names(paths: Sequence[Path]) -> list[str]:
    """The data paths as names under their common folder (no machine's
    absolute paths in a run's provenance): ``w1-empty``, ``w1-regular``…"""
    resolved = [Path(p).resolve() for p in paths]
    if not resolved:
        return []
    if len(resolved) == 1:
        return [resolved[0].name]
    common = Path(os.path.commonpath(resolved))
    return [str(p.relative_to(common)) or p.name for p in resolved]


def collection(episodes: Sequence[Path]) -> dict[str, Any]:
    """What the episodes' ``metadata.json`` say of how they were collected:
    the seeds, towns, weathers, densities, actuation, noise, compact form."""
    keys = ("seed", "town", "weather", "density", "actuation", "compact", "lateral_noise", "longitudinal_noise")
    seen: dict[str, set[Any]] = {k: set() for k in keys}
    read = 0
    for ep in episodes:
        try:
            meta = json.loads((Path(ep) / "metadata.json").read_text())
        except (OSError, ValueError):
            continue
        if not isinstance(meta, dict):
            continue
        read += 1
        for k in keys:
            v = meta.get(k)
            if isinstance(v, (str, int, float, bool)):
                seen[k].add(v)
    out: dict[str, Any] = {"episodes": len(episodes), "with_metadata": read}
    for k, vs in seen.items():
        out[k] = sorted(vs, key=lambda v: (str(type(v)), v))
    return out


def images_sha256(samples: data.Samples) -> str:
    """A SHA-256 of every image the run reads, in order (the labels have their own)."""
    h = hashlib.sha256()
    step = 4096
    for i in range(0, len(samples), step):
        h.update(np.ascontiguousarray(samples.images[i : i + step]).tobytes())
    return h.hexdigest()


def git_commit() -> dict[str, Any] | None:
    """The training code's git commit, and whether its work tree had changes; None outside a checkout."""
    import subprocess

    here = Path(__file__).resolve().parent
    try:
        head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=here, capture_output=True, text=True, timeout=10, check=True).stdout.strip()
        status = subprocess.run(["git", "status", "--porcelain"], cwd=here, capture_output=True, text=True, timeout=10, check=True).stdout
    except (OSError, subprocess.SubprocessError):
        return None
    return {"commit": head, "dirty": bool(status.strip())}


def keyframe_weights(samples: data.Samples, train: np.ndarray, k: float) -> np.ndarray:
    """Every row's control-loss weight: ``1 + k · Δ``, Δ the L1 change of the
    expert's (steer, throttle, brake) from the previous frame of the same
    episode (0 on an episode's first frame), scaled to a mean of 1 over
    ``train``; all ones when ``k`` is 0."""
    n = len(samples)
    if k == 0.0 or n == 0:
        return np.ones(n, np.float32)
    change = np.zeros(n, np.float64)
    same = samples.episode[1:] == samples.episode[:-1]
    change[1:] = np.where(same, np.abs(samples.controls[1:] - samples.controls[:-1]).sum(axis=1), 0.0)
    w = 1.0 + k * change
    return (w / w[train].mean()).astype(np.float32) if len(train) else w.astype(np.float32)


def _images(samples: data.Samples, rows: np.ndarray, device: torch.device, channels_last: bool = False) -> Tensor:
    x = torch.from_numpy(np.ascontiguousarray(samples.images[rows]))
    x = x.to(device).permute(0, 3, 1, 2).float().div_(255.0)
    # [B, H, W, C] storage permuted is channels-last already; plain NCHW copies it.
    return x.contiguous(memory_format=torch.channels_last if channels_last else torch.contiguous_format)


def apply_compute(cfg: TrainConfig, agent: nn.Module) -> None:
    """Set the process's threads and the agent's memory format as ``[compute]`` says."""
    c = cfg.compute
    if c.threads:
        torch.set_num_threads(c.threads)
    if c.interop_threads:
        try:
            torch.set_num_interop_threads(c.interop_threads)
        except RuntimeError:
            # Only settable before torch's first parallel work: a second run in one process keeps the first's.
            pass
    if c.channels_last:
        agent.backbone.to(memory_format=torch.channels_last)


class SpeedHead(nn.Module):
    """CILRS's speed prediction from the perception: the backbone's tokens,
    averaged, through a small MLP to the speed (m/s). Training only: it
    shapes the backbone and is never exported."""

    def __init__(self, channels: int, hidden: int = 64) -> None:
        super().__init__()
        self.net = nn.Sequential(nn.Linear(channels, hidden), nn.ELU(), nn.Linear(hidden, 1))

    def forward(self, features: Tensor) -> Tensor:
        return self.net(features.mean(dim=1))


class Trainee(nn.Module):
    """What a training step runs: the agent and the training-only heads.
    Its forward is the agent's, with ``speed`` [B, 1] added when there is a
    speed head; the checkpoint keeps the agent's weights as the bundle needs
    them and the heads' apart."""

    def __init__(self, agent: nn.Module, speed_head: SpeedHead | None) -> None:
        super().__init__()
        self.agent = agent
        self.speed_head = speed_head

    def forward(self, image: Tensor, state: Tensor, command_index: Tensor) -> dict[str, Tensor]:
        out = self.agent(image, state, command_index)
        if self.speed_head is not None:
            out["speed"] = self.speed_head(out["features"])
        return out


def trainee(cfg: TrainConfig, agent: nn.Module) -> Trainee:
    """The agent with the heads ``cfg`` asks for (seeded from the config's seed)."""
    head = None
    if cfg.copycat.speed_head > 0.0:
        gen = torch.random.get_rng_state()
        try:
            torch.manual_seed(cfg.seed + 1)
            head = SpeedHead(cfg.model.feature_channels)
        finally:
            torch.random.set_rng_state(gen)
    return Trainee(agent, head)


def optimizer(cfg: TrainConfig, params: list[nn.Parameter]) -> torch.optim.Optimizer:
    """Adam at ``optim.lr``; its fused kernel with ``compute.fused_optimizer``."""
    return torch.optim.Adam(params, lr=cfg.optim.lr, fused=True if cfg.compute.fused_optimizer else None)


def training_forward(cfg: TrainConfig, model: nn.Module) -> Callable[..., dict[str, Tensor]]:
    """The training step's forward: ``model`` itself, or compiled (``compute.compile``)."""
    return torch.compile(model, dynamic=True) if cfg.compute.compile else model


def _f(a: np.ndarray, device: torch.device) -> Tensor:
    return torch.from_numpy(np.ascontiguousarray(a, dtype=np.float32)).to(device)


@functools.lru_cache(maxsize=2)
def _table(seed: int, epoch: int, salt: int, n: int) -> Tensor:
    """A standard-normal [n, 4] table for (seed, epoch, salt): one row per
    sample; drawn once and kept while an epoch's batches index it."""
    g = torch.Generator().manual_seed((seed * 1_000_003 + epoch * 7919 + salt) % (2**63))
    return torch.randn(n, 4, generator=g)


_LO = torch.tensor([lo for lo, _ in STATE_RANGES])
_HI = torch.tensor([hi for _, hi in STATE_RANGES])


def state_token(cfg: TrainConfig, d: RunData, rows: np.ndarray, epoch: int, training: bool, device: torch.device) -> Tensor:
    """The state token inputs (speed, previous steer, throttle, brake) of ``rows``."""
    n = len(d.samples)
    if cfg.ablation.no_state_token:
        table = _table(cfg.seed, epoch if training else -1, 2, n)
        return table[rows].to(device)
    s = d.samples
    state = torch.from_numpy(np.concatenate([s.speed[rows, None], s.previous[rows]], axis=1).astype(np.float32))
    if training and cfg.copycat.speed_swap > 0.0:
        # The swapped rows, as for the dropout below; each takes the speed of
        # a sample drawn uniformly from the data (the donor's, before noise).
        cut = float(torch.distributions.Normal(0.0, 1.0).icdf(torch.tensor(cfg.copycat.speed_swap).clamp(1e-12, 1 - 1e-12)))
        swapped = (_table(cfg.seed, epoch, 4, n)[rows, 0] < cut).numpy()
        g = np.random.default_rng([cfg.seed, max(epoch, 0), 5])
        donors = g.integers(0, n, n)[rows]
        state[swapped, 0] = torch.from_numpy(s.speed[donors[swapped]].astype(np.float32))
    if training and not cfg.ablation.no_noise:
        sigma = torch.tensor([cfg.noise.sigma_speed, *[cfg.noise.sigma_controls] * 3])
        state = state + _table(cfg.seed, epoch, 1, n)[rows] * sigma
        if cfg.noise.clip:
            state = torch.maximum(torch.minimum(state, _HI), _LO)
    if training and cfg.copycat.previous_dropout > 0.0:
        # A standard-normal draw below the quantile: the share asked for, per (seed, epoch, row).
        cut = float(torch.distributions.Normal(0.0, 1.0).icdf(torch.tensor(cfg.copycat.previous_dropout).clamp(1e-12, 1 - 1e-12)))
        dropped = _table(cfg.seed, epoch, 3, n)[rows, 0] < cut
        state[dropped, 1:] = 0.0
    return state.to(device)


# --- the CCM ----------------------------------------------------------------------


def _ccm_rows(d: RunData, episodes: np.ndarray) -> np.ndarray:
    s = d.samples
    return np.flatnonzero(s.has_next & np.isin(s.episode, episodes))


def _ccm_xy(s: data.Samples, rows: np.ndarray) -> tuple[Tensor, Tensor]:
    x = np.concatenate([s.applied[rows], s.speed[rows, None]], axis=1)
    return torch.from_numpy(x.astype(np.float32)), torch.from_numpy(s.next_speed[rows, None].astype(np.float32))


def train_ccm(cfg: TrainConfig, d: RunData, out: Path | None, log: Callable[[str], None] = print) -> tuple[CCM, dict[str, Any]]:
    """Fit the CCM to (applied steer, throttle, brake, speed at t) → speed at
    t + 1 on the training episodes, L1; report the validation MAE (m/s)
    against the constant-speed baseline; save it to ``out`` if given."""
    s = d.samples
    ids = np.unique(s.episode[d.train])
    val_ids = np.unique(s.episode[d.val]) if len(d.val) else np.array([], np.int64)
    xt, yt = _ccm_xy(s, _ccm_rows(d, ids))
    xv, yv = _ccm_xy(s, _ccm_rows(d, val_ids))
    if len(xt) == 0:
        raise TrainError("CCM: no training frame has a next frame")
    gen_state = torch.random.get_rng_state()
    torch.manual_seed(cfg.seed)
    ccm = CCM(cfg.model)
    torch.random.set_rng_state(gen_state)
    opt = torch.optim.Adam(ccm.parameters(), lr=cfg.ccm.lr)
    g = torch.Generator().manual_seed(cfg.seed)
    bs = cfg.ccm.batch_size
    for epoch in range(cfg.ccm.epochs):
        order = torch.randperm(len(xt), generator=g)
        total = 0.0
        for i in range(0, len(xt), bs):
            k = order[i : i + bs]
            loss = (ccm(xt[k]) - yt[k]).abs().mean()
            if not torch.isfinite(loss):
                raise TrainError(f"CCM: epoch {epoch + 1}, batch {i // bs}: loss is not finite")
            opt.zero_grad()
            loss.backward()
            opt.step()
            total += loss.item() * len(k)
        log(f"ccm epoch {epoch + 1}/{cfg.ccm.epochs}: train L1 {total / len(xt):.4f} m/s")
    ccm.eval()
    for p in ccm.parameters():
        p.requires_grad_(False)
    x_eval, y_eval, which = (xv, yv, "validation") if len(xv) else (xt, yt, "training (no validation episodes)")
    with torch.no_grad():
        mae = float((ccm(x_eval) - y_eval).abs().mean())
    baseline = float((x_eval[:, 3:4] - y_eval).abs().mean())
    report = {
        "set": which,
        "samples": len(x_eval),
        "train_samples": len(xt),
        "mae_mps": mae,
        "constant_speed_mae_mps": baseline,
        "epochs": cfg.ccm.epochs,
    }
    log(f"ccm: {which} MAE {mae:.4f} m/s, constant-speed baseline {baseline:.4f} m/s ({len(x_eval)} frames)")
    if out is not None:
        _atomic_save(
            {"format": CCM_FORMAT, "version": CCM_VERSION, "model": cfg.model.to_dict(), "state_dict": ccm.state_dict(), "report": report},
            out,
        )
    return ccm, report


def load_ccm(path: Path, cfg: TrainConfig) -> tuple[dict[str, Tensor], dict[str, Any]]:
    """A CCM saved by `train_ccm`: its weights (checked against the config) and report."""
    payload = checkpoint.read(Path(path), TrainError)
    if not isinstance(payload, dict) or payload.get("format") != CCM_FORMAT or payload.get("version") != CCM_VERSION:
        raise TrainError(
            f"{path}: not a CCM written by train-ccm (format {describe(payload.get('format') if isinstance(payload, dict) else payload)})"
        )
    want = CCM(cfg.model).state_dict()
    state = payload.get("state_dict")
    if not isinstance(state, dict) or set(state) != set(want) or any(tuple(state[k].shape) != tuple(v.shape) for k, v in want.items()):
        raise TrainError(
            f"{path}: its tensors do not match the config's CCM (ccm_hidden {cfg.model.ccm_hidden}, ccm_layers {cfg.model.ccm_layers})"
        )
    if not all(torch.isfinite(v).all() for v in state.values()):
        raise TrainError(f"{path}: holds non-finite weights")
    return state, payload.get("report", {})


# --- the agent ---------------------------------------------------------------------


def _atomic_save(payload: dict[str, Any], path: Path) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        with open(tmp, "wb") as f:
            torch.save(payload, f)
            f.flush()
            os.fsync(f.fileno())
        files.replace(tmp, path, TrainError)
    finally:
        if tmp.exists():
            tmp.unlink()


@dataclass
class Terms:
    """Per-batch sums of the loss terms and the counts they are means over."""

    controls: Tensor
    ccm: Tensor
    stop: Tensor
    #: The unweighted absolute error of each control, summed over the rows [3].
    err: Tensor
    n: float
    n_ccm: float
    n_stop: float
    #: The speed head's L1 error summed over the rows (zero without a head).
    speed: Tensor | None = None


def _weights(cfg: TrainConfig) -> Tensor:
    return torch.tensor([cfg.loss.alpha_steer, cfg.loss.beta_throttle, cfg.loss.gamma_brake])


def losses(
    cfg: TrainConfig,
    agent: Callable[..., dict[str, Tensor]],
    ccm: CCM | None,
    d: RunData,
    rows: np.ndarray,
    epoch: int,
    training: bool,
    device: torch.device,
) -> tuple[Terms, dict[str, Tensor]]:
    """The loss terms' sums over ``rows`` and the model's outputs. In
    training the forward runs under ``compute.autocast``; validation is
    always float32, as the bundle runs."""
    s = d.samples
    image = _images(s, rows, device, cfg.compute.channels_last)
    state = state_token(cfg, d, rows, epoch, training, device)
    bf16 = training and cfg.compute.autocast == "bf16"
    with torch.autocast(device.type, dtype=torch.bfloat16, enabled=bf16):
        out = agent(image, state, torch.from_numpy(d.branch[rows]).to(device))
    if bf16:
        out = {k: v.float() for k, v in out.items()}
    labels = _f(s.controls[rows], device)
    err = (out["controls"] - labels).abs()
    weighted = err * _weights(cfg).to(device)
    if cfg.copycat.keyframe_weight and training:
        weighted = weighted * _f(d.weight[rows, None], device)
    controls = weighted.sum()
    zero = out["controls"].new_zeros(())
    speed_err = None
    if "speed" in out:
        speed_err = (out["speed"].squeeze(1) - _f(s.speed[rows], device)).abs().sum()
    n_stop = 0.0
    stop = zero
    if cfg.stop_loss and s.stop is not None:
        # `Samples.stop` already holds intentions (1 − CARLA100's speed
        # factors; 1 = stop), the bundle's meaning of the stop outputs.
        target = _f(s.stop[rows], device)
        if cfg.loss.stop_form == "bce":
            # Float32 here (outside the autocast); torch clamps the logs at -100.
            per = nn.functional.binary_cross_entropy(out["stop"], target, reduction="none")
        else:
            per = (out["stop"] - target).abs()
        if cfg.loss.stop_positive_weight != 1.0:
            per = per * (1.0 + (cfg.loss.stop_positive_weight - 1.0) * (target >= 0.5))
        stop = per.mean(dim=1).sum()
        n_stop = float(len(rows))
    ccm_sum, n_ccm = zero, 0.0
    if ccm is not None:
        has = torch.from_numpy(s.has_next[rows]).to(device)
        if bool(has.any()):
            speed = _f(s.speed[rows, None], device)
            pred = ccm(torch.cat([out["controls"], speed], dim=1))
            ccm_sum = ((pred - _f(s.next_speed[rows, None], device)).abs().squeeze(1) * has).sum()
            n_ccm = float(has.sum())
    return Terms(controls, ccm_sum, stop, err.detach().sum(dim=0), float(len(rows)), n_ccm, n_stop, speed_err), out


def _total(cfg: TrainConfig, t: Terms, counts: Tensor, size: int) -> Tensor:
    """The loss whose gradient, averaged over ``size`` processes, is the global batch's."""
    n, n_ccm, n_stop = (max(float(c), 1.0) for c in counts[:3])
    return size * (
        cfg.loss.lambda_controls * t.controls / n
        + (cfg.loss.kappa_ccm * t.ccm / n_ccm if not cfg.ablation.no_ccm else 0.0)
        + (cfg.loss.tau_stop * t.stop / n_stop if cfg.stop_loss else 0.0)
        + (cfg.copycat.speed_head * t.speed / n if t.speed is not None else 0.0)
    )


def _shard_rows(rows: np.ndarray, w: World) -> np.ndarray:
    return rows[w.rank :: w.size]


def validate(cfg: TrainConfig, agent: nn.Module, ccm: CCM | None, d: RunData, w: World, batch: int) -> dict[str, float]:
    """coiltraine's offline metric, exact across processes: the unweighted MAE
    of each control on the selected branch, stop accuracy per cause (the
    intention thresholded at 0.5 against the target), and the loss terms."""
    rows = _shard_rows(d.val, w)
    sums = torch.zeros(3 + 3 + 6, dtype=torch.float64)  # mae×3, stop correct×3, loss sums×3, counts×3
    agent.eval()
    with torch.no_grad():
        for i in range(0, len(rows), batch):
            r = rows[i : i + batch]
            t, out = losses(cfg, agent, ccm, d, r, 0, False, w.device)
            sums[0:3] += t.err.double().cpu()
            if d.samples.stop is not None and cfg.model.stages == 2:
                want = _f(d.samples.stop[r], w.device) > 0.5
                sums[3:6] += ((out["stop"] > 0.5) == want).sum(dim=0).double().cpu()
            sums[6:9] += torch.tensor([float(t.controls), float(t.ccm), float(t.stop)], dtype=torch.float64)
            sums[9:12] += torch.tensor([t.n, t.n_ccm, t.n_stop], dtype=torch.float64)
    agent.train()
    sums = w.sum(sums)
    n = float(sums[9])
    out: dict[str, float] = {"val_samples": n}
    if n == 0:
        return out
    for i, name in enumerate(CONTROL_ORDER):
        out[f"val_mae_{name}"] = float(sums[i]) / n
    out["val_mae"] = float(sums[0:3].sum()) / (3 * n)
    if d.samples.stop is not None and cfg.model.stages == 2:
        for i, name in enumerate(STOP_ORDER):
            out[f"val_stop_acc_{name}"] = float(sums[3 + i]) / n
    out["val_loss_controls"] = float(sums[6]) / n
    if sums[10] > 0:
        out["val_loss_ccm"] = float(sums[7]) / float(sums[10])
    if sums[11] > 0:
        out["val_loss_stop"] = float(sums[8]) / float(sums[11])
    return out


def mean_baseline(d: RunData) -> dict[str, float]:
    """What a model that ignores its input scores on validation: the MAE per
    control of predicting the training labels' mean, and the stop accuracy
    per cause of predicting the training set's more frequent intention."""
    if len(d.val) == 0:
        return {}
    s = d.samples
    mean = s.controls[d.train].mean(axis=0)
    mae = np.abs(s.controls[d.val] - mean).mean(axis=0)
    out = {f"baseline_mae_{name}": float(v) for name, v in zip(CONTROL_ORDER, mae)}
    if s.stop is not None:
        majority = (s.stop[d.train] > 0.5).mean(axis=0) > 0.5
        acc = ((s.stop[d.val] > 0.5) == majority).mean(axis=0)
        out.update({f"baseline_stop_acc_{name}": float(v) for name, v in zip(STOP_ORDER, acc)})
    return out


def _recipe(config: dict[str, Any]) -> dict[str, Any]:
    """A config without the settings a resume may change: the threads
    (another machine) and the number of epochs (a run extended: nothing an
    epoch draws depends on how many there are, so an extended run reaches
    the weights of one that had the larger number from the start)."""
    out = dict(config)
    compute = dict(out.get("compute", {}))
    compute.pop("threads", None)
    compute.pop("interop_threads", None)
    out["compute"] = compute
    optim = dict(out.get("optim", {}))
    optim.pop("epochs", None)
    out["optim"] = optim
    return out


def _config_diff(a: dict[str, Any], b: dict[str, Any], at: str = "") -> str | None:
    for k in sorted(set(a) | set(b)):
        key = f"{at}{k}"
        if k not in a or k not in b:
            return key
        if isinstance(a[k], dict) and isinstance(b[k], dict):
            sub = _config_diff(a[k], b[k], f"{key}.")
            if sub:
                return sub
        elif a[k] != b[k]:
            return key
    return None


def _plot(rows: list[dict[str, Any]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ep = [r["epoch"] for r in rows]
    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 4))
    for key in ("loss", "loss_controls", "loss_ccm", "loss_stop"):
        if any(key in r for r in rows):
            a.plot(ep, [r.get(key, math.nan) for r in rows], label=f"train {key}")
    for key in ("val_loss_controls",):
        if any(key in r for r in rows):
            a.plot(ep, [r.get(key, math.nan) for r in rows], "--", label=key)
    a.set_xlabel("epoch")
    a.set_title("loss")
    a.legend(fontsize=7)
    for name in CONTROL_ORDER:
        key = f"val_mae_{name}"
        if any(key in r for r in rows):
            b.plot(ep, [r.get(key, math.nan) for r in rows], label=name)
    b.set_xlabel("epoch")
    b.set_title("validation MAE (selected branch)")
    b.legend(fontsize=7)
    fig.tight_layout()
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}.png")
    fig.savefig(tmp, dpi=90)
    plt.close(fig)
    files.replace(tmp, path, TrainError)


def _progress(enabled: bool, total: int, desc: str):
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, disable=not enabled, mininterval=1.0, file=sys.stderr, dynamic_ncols=True, leave=False)


def train(
    cfg: TrainConfig,
    paths: Sequence[Path],
    out: Path,
    resume: bool = False,
    ccm_path: Path | None = None,
    device: str = "auto",
    on_step: Callable[[int], None] | None = None,
    log: Callable[[str], None] | None = None,
    init: Path | None = None,
) -> dict[str, Any]:
    """Train the agent into the run folder ``out``; return the last epoch's metrics.

    ``init`` starts from a checkpoint's weights (its CCM too, unless
    ``ccm_path`` is given) with a fresh optimizer: a fine-tune, such as a
    DAgger round on data that adds the policy's own drives. Its model
    config must be this config's; the run's provenance names it by file
    name and sha256.

    ``on_step(step)`` is called after each optimizer step (the global step
    count, from 1), on every process."""
    w = world(device)
    say = log or (lambda m: print(m, file=sys.stderr, flush=True))

    def info(m: str) -> None:
        if w.main:
            say(m)

    out = Path(out)
    last = out / LAST
    if w.size > 1 and cfg.optim.batch_size % w.size:
        raise TrainError(f"optim.batch_size {cfg.optim.batch_size} is not divisible by the {w.size} processes")
    if not resume and last.exists():
        raise TrainError(f"{out}: already holds a run ({LAST}); pass --resume to continue it or choose another --out")
    if resume and not last.exists():
        raise TrainError(f"--resume: {last} does not exist")
    if resume and init is not None:
        raise TrainError("--init with --resume: a resumed run starts from its own last.pt; give one of them")
    run_model = dataclasses.replace(cfg.model, stages=1) if cfg.ablation.single_stage else cfg.model
    start_from = _init_agent(init, run_model) if init is not None else None
    d = load_data(cfg, paths)
    if len(d.val) == 0:
        raise TrainError(
            f"no validation samples: data.validation {cfg.data.validation} of {len(np.unique(d.samples.episode))} episode(s) or file(s) "
            "leaves none, and best.pt is chosen on them (give at least two episodes and a validation share above 0)"
        )
    stop_labels = d.samples.stop is not None
    if cfg.stop_loss and not stop_labels:
        warnings.warn(f"the {cfg.data.format} data carry no stop labels: the stop/go loss is off (τ L_SG = 0)", stacklevel=2)
        info(f"warning: the {cfg.data.format} data carry no stop labels: the stop/go loss is off")
        cfg = dataclasses.replace(cfg, ablation=dataclasses.replace(cfg.ablation, no_stop_loss=True))
    model_cfg = dataclasses.replace(cfg.model, stages=1) if cfg.ablation.single_stage else cfg.model
    cfg = dataclasses.replace(cfg, model=model_cfg)
    info(
        f"data: {len(d.samples)} frames, {len(d.train)} training and {len(d.val)} validation samples; {w.size} process{'es' if w.size > 1 else ''} on {w.device}"
    )

    agent = build(cfg.model, cfg.seed).to(w.device).train()
    init_report: dict[str, Any] | None = None
    if start_from is not None:
        agent.load_state_dict(start_from[0].state_dict())
        init_report = start_from[1]
        info(f"starting from {init_report['checkpoint']} ({init_report['sha256'][:12]})")
    for p in agent.ccm.parameters():
        p.requires_grad_(False)
    ccm_report: dict[str, Any] = {}
    if not cfg.ablation.no_ccm:
        if ccm_path is not None:
            state, ccm_report = load_ccm(ccm_path, cfg)
        elif resume and (out / CCM_FILE).exists():
            state, ccm_report = load_ccm(out / CCM_FILE, cfg)
        elif start_from is not None:
            state, ccm_report = agent.ccm.state_dict(), {"from": "init", **start_from[1]}
        else:
            fitted, ccm_report = train_ccm(cfg, d, out / CCM_FILE if w.main else None, log=info)
            state = fitted.state_dict()
        agent.ccm.load_state_dict(state)
    ccm = None if cfg.ablation.no_ccm else agent.ccm.eval()
    model = trainee(cfg, agent).to(w.device).train()
    params = [p for p in model.parameters() if p.requires_grad]
    opt = optimizer(cfg, params)
    gamma = cfg.optim.step_gamma if cfg.optim.scheduler == "step" else 1.0
    sched = torch.optim.lr_scheduler.StepLR(opt, step_size=cfg.optim.step_epochs, gamma=gamma)
    start, step = 0, 0
    code = git_commit() if w.main else None
    best: list[float] = [math.inf, math.inf]
    exe = None
    if cfg.drive.every and w.main:
        from .world import binary

        exe = binary()
    history: list[dict[str, Any]] = []
    if resume:
        payload = _load_run(last)
        tr = payload["train"]
        diff = _config_diff(_recipe(tr["config"]), _recipe(cfg.to_dict()))
        if diff:
            raise TrainError(f"--resume: {last} was trained with another config (key {diff} differs)")
        init_report = tr.get("init")
        if tr["data"]["labels_sha256"] != d.provenance["labels_sha256"]:
            raise TrainError(f"--resume: {last} was trained on other data (labels differ; it had {tr['data']['paths']})")
        agent.load_state_dict(payload["state_dict"])
        if model.speed_head is not None:
            model.speed_head.load_state_dict(tr["speed_head"])
        opt.load_state_dict(tr["optimizer"])
        sched.load_state_dict(tr["scheduler"])
        torch.random.set_rng_state(tr["rng"])
        start, step = int(tr["epoch"]), int(tr["step"])
        best = [float(v) for v in tr["best"]] if isinstance(tr["best"], list) else [float(tr["best"]), math.inf]
        if (out / METRICS).exists():
            history = [json.loads(line) for line in (out / METRICS).read_text().splitlines() if line.strip()][:start]
        info(f"resumed {last} after epoch {start} (step {step})")
    apply_compute(cfg, agent)
    ddp: nn.Module = model
    if w.size > 1:
        ddp = nn.parallel.DistributedDataParallel(model, device_ids=[w.device.index] if w.device.type == "cuda" else None)
    forward = training_forward(cfg, ddp)
    if w.main:
        out.mkdir(parents=True, exist_ok=True)
        (out / CONFIG).write_text(json.dumps(cfg.to_dict(), indent=2) + "\n")
        (out / SPLIT).write_text(json.dumps(d.split, indent=2) + "\n")
    writer = None
    if w.main:
        from torch.utils.tensorboard import SummaryWriter

        writer = SummaryWriter(str(out / "tensorboard"), purge_step=start + 1 if resume else None)
    baseline = mean_baseline(d)
    sampler = torch.utils.data.DistributedSampler(d.train, num_replicas=w.size, rank=w.rank, shuffle=True, seed=cfg.seed, drop_last=False)
    local = cfg.optim.batch_size // w.size
    metrics: dict[str, Any] = {}
    for epoch in range(start, cfg.optim.epochs):
        sampler.set_epoch(epoch)
        positions = np.fromiter(iter(sampler), np.int64)
        batches = [d.train[positions[i : i + local]] for i in range(0, len(positions), local)]
        sums = torch.zeros(6, dtype=torch.float64)  # this process's loss sums and counts
        speed_sum = torch.zeros(1, dtype=torch.float64)
        t0 = time.perf_counter()
        bar = _progress(w.main, len(batches), f"epoch {epoch + 1}/{cfg.optim.epochs}")
        for k, rows in enumerate(batches):
            terms, _ = losses(cfg, forward, ccm, d, rows, epoch, True, w.device)
            part = torch.stack([terms.controls.detach(), terms.ccm.detach(), terms.stop.detach()]).double().cpu()
            finite = float(torch.isfinite(part).all())
            got = w.sum([terms.n, terms.n_ccm, terms.n_stop, 1.0 - finite])
            if got[3] > 0:
                shown = ", ".join(str(int(r)) for r in rows[:8])
                raise TrainError(
                    f"step {step + 1} (epoch {epoch + 1}, batch {k} of rows {shown}{', ...' if len(rows) > 8 else ''}): "
                    f"the loss is not finite (controls {float(part[0])}, ccm {float(part[1])}, stop {float(part[2])}); "
                    f"the last checkpoint {last} is left as it was"
                )
            loss = _total(cfg, terms, got, w.size) + 0.0 * sum(p.sum() for p in params)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            step += 1
            sums += torch.cat([part, torch.tensor([terms.n, terms.n_ccm, terms.n_stop], dtype=torch.float64)])
            if terms.speed is not None:
                speed_sum += float(terms.speed.detach())
            if on_step is not None:
                on_step(step)
            if w.main:
                done = (k + 1) * cfg.optim.batch_size
                running = [float(sums[i]) / max(float(sums[3 + i]), 1.0) for i in range(3)]
                shown = f"L_c {running[0]:.3f}"
                if ccm is not None:
                    shown += f" L_CCM {running[1]:.3f}"
                if cfg.stop_loss:
                    shown += f" L_SG {running[2]:.3f}"
                bar.set_postfix_str(
                    f"step {step} {done / max(time.perf_counter() - t0, 1e-9):.0f} samples/s {shown} (this process's running means)"
                )
                bar.update(1)
        bar.close()
        sched.step()
        sums = w.sum(sums)
        speed_sum = w.sum(speed_sum)
        seconds = time.perf_counter() - t0
        n, n_ccm, n_stop = (max(float(c), 1.0) for c in sums[3:6])
        metrics = {
            "epoch": epoch + 1,
            "step": step,
            "lr": opt.param_groups[0]["lr"],
            "seconds": seconds,
            "samples_per_s": float(sums[3]) / seconds,
            "loss_controls": float(sums[0]) / n,
        }
        if ccm is not None:
            metrics["loss_ccm"] = float(sums[1]) / n_ccm
        if cfg.stop_loss:
            metrics["loss_stop"] = float(sums[2]) / n_stop
        if model.speed_head is not None:
            metrics["loss_speed"] = float(speed_sum[0]) / n
        metrics["loss"] = (
            cfg.loss.lambda_controls * metrics["loss_controls"]
            + (cfg.loss.kappa_ccm * metrics.get("loss_ccm", 0.0))
            + (cfg.loss.tau_stop * metrics.get("loss_stop", 0.0))
            + (cfg.copycat.speed_head * metrics.get("loss_speed", 0.0))
        )
        metrics.update(validate(cfg, agent, ccm, d, w, max(local, 64)))
        metrics.update(baseline)
        history.append(metrics)
        if exe is not None and ((epoch + 1) % cfg.drive.every == 0 or epoch + 1 == cfg.optim.epochs):
            from . import drive_eval

            folder = out / "drive" / f"epoch-{epoch + 1:03d}"
            metrics.update(drive_eval.evaluate(agent, cfg.drive, folder, exe, {"training": {"epoch": epoch + 1, "config": cfg.to_dict()}}))
            info(
                f"epoch {epoch + 1}: driving {metrics['drive_success']:.0%} success, {metrics['drive_completion']:.0%} completion, "
                f"{metrics['drive_inertia']:.0%} inertia over {int(metrics['drive_episodes'])} episodes ({metrics['drive_seconds']:.0f} s)"
            )
        if w.main:
            score = selection(cfg, metrics)
            is_best = score is not None and score < best
            if is_best:
                best = score
            payload = {
                "format": checkpoint.FORMAT,
                "version": checkpoint.VERSION,
                "config": cfg.model.to_dict(),
                "state_dict": agent.state_dict(),
                "extra": {"seed": cfg.seed},
                "train": {
                    "config": cfg.to_dict(),
                    "data": d.provenance,
                    "ccm": ccm_report,
                    "epoch": epoch + 1,
                    "step": step,
                    "best": best,
                    "metrics": metrics,
                    "optimizer": opt.state_dict(),
                    "scheduler": sched.state_dict(),
                    "sampler": {"seed": cfg.seed, "epoch": epoch + 1},
                    "rng": torch.random.get_rng_state(),
                    "speed_head": None if model.speed_head is None else model.speed_head.state_dict(),
                    "code": code,
                    "init": init_report,
                },
            }
            with open(out / METRICS, "w") as f:
                for row in history:
                    f.write(json.dumps(row, allow_nan=False) + "\n")
            for key, v in metrics.items():
                if key not in ("epoch", "step"):
                    writer.add_scalar(key, v, epoch + 1)
            writer.flush()
            _plot(history, out / PLOT)
            _atomic_save(payload, last)
            if is_best:
                _atomic_save(payload, out / BEST)
            shown = " ".join(f"{k} {v:.4f}" for k, v in metrics.items() if k.startswith(("loss", "val_mae")))
            info(f"epoch {epoch + 1}/{cfg.optim.epochs}: {metrics['samples_per_s']:.1f} samples/s, {shown}")
        if w.size > 1:
            torch.distributed.barrier()
    if writer is not None:
        writer.close()
    return metrics


def selection(cfg: TrainConfig, metrics: dict[str, Any]) -> list[float] | None:
    """What ``best.pt`` is chosen by, lower first (compared as a list):
    the validation MAE, or with ``drive.select = "driving"`` one minus the
    driving completion, ties broken by the validation MAE; None on an epoch
    that was not driven (it cannot be the best by driving)."""
    mae = float(metrics.get("val_mae", metrics["loss_controls"]))
    if cfg.drive.select == "val_mae":
        return [mae, math.inf]
    if "drive_completion" not in metrics:
        return None
    return [1.0 - float(metrics["drive_completion"]), mae]


#: Model fields a fine-tune (``--init``) may change: the same parameters
#: under another wiring (`ModelConfig.state_into`).
FINE_TUNE_SWITCHES = ("state_into",)


def _init_agent(path: Path, model: ModelConfig) -> tuple[Any, dict[str, Any]]:
    """The agent of checkpoint ``path`` to start from, and how the run's
    provenance names it; refused if its model is not the config's."""
    try:
        agent = checkpoint.load(path)
    except CheckpointError as e:
        raise TrainError(f"--init: {e}") from None
    ours, theirs = model.to_dict(), agent.cfg.to_dict()
    # Switches that leave every parameter where it was may change in a fine-tune.
    same = {k: v for k, v in theirs.items() if k not in FINE_TUNE_SWITCHES}
    key = _config_diff({k: v for k, v in ours.items() if k not in FINE_TUNE_SWITCHES}, same)
    if key is not None:
        raise TrainError(
            f"--init: {path} has model.{key} = {theirs.get(key)!r}, this config's is {ours.get(key)!r} (a fine-tune keeps the model)"
        )
    report: dict[str, Any] = {"checkpoint": Path(path).name, "sha256": files.sha256(Path(path), checkpoint.LIMIT, TrainError)}
    changed = {k: [theirs.get(k), ours.get(k)] for k in FINE_TUNE_SWITCHES if theirs.get(k) != ours.get(k)}
    if changed:
        report["model_changed"] = changed
    return agent, report


def _load_run(path: Path) -> dict[str, Any]:
    payload = checkpoint.read(path, TrainError)
    if not isinstance(payload, dict) or not isinstance(payload.get("train"), dict):
        raise TrainError(f"{path}: not a training checkpoint (no 'train' state)")
    return payload


def run_provenance(path: Path) -> dict[str, Any] | None:
    """What an exported bundle records of the training checkpoint ``path``:
    the config, the data, the epoch and its metrics; None for a checkpoint
    that training did not write."""
    try:
        payload = _load_run(path)
    except TrainError:
        return None
    tr = payload["train"]
    return {k: tr.get(k) for k in ("config", "data", "ccm", "epoch", "step", "metrics", "code", "init")}


def load_config(path: Path | None) -> TrainConfig:
    """The config file, or the paper's defaults."""
    return train_config.load(path) if path is not None else train_config.TrainConfig()
