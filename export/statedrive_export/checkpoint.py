"""Checkpoints: a model config and its weights, saved by torch.

Owns the on-disk form that training writes and ``statedrive-export export``
reads: a ``torch.save`` dict ``{"format": "statedrive-checkpoint", "version":
1, "config": {...}, "state_dict": {...}}`` loaded with ``weights_only=True``
(no pickled code runs). A bare state dict is accepted too and read with the
default config.

Nothing in a checkpoint is trusted before it is checked: the file is a
regular file of at most `LIMIT` bytes (checked before torch reads it); the
config is range-checked and must have the sizes the runtime is built for
before a model is built; every tensor is checked against the config before
use: a missing, unexpected, wrongly shaped, non-float or non-finite tensor is
an error that names it. Values from the file enter messages only through
`errors.describe`.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch

from . import files
from .config import ConfigError, ModelConfig
from .errors import CheckpointError, ExportError, describe, one_line
from .model import Agent

FORMAT = "statedrive-checkpoint"
VERSION = 1
#: The largest checkpoint read (the paper's model is about 10 MB).
LIMIT = files.GIB
_FLOATS = (torch.float16, torch.bfloat16, torch.float32, torch.float64)


def save(agent: Agent, path: Path, extra: dict[str, Any] | None = None) -> None:
    """Write ``agent``'s config and weights to ``path``."""
    payload = {
        "format": FORMAT,
        "version": VERSION,
        "config": agent.cfg.to_dict(),
        "state_dict": agent.state_dict(),
        "extra": extra or {},
    }
    try:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        torch.save(payload, str(path))
    except OSError as e:
        raise CheckpointError(f"{path}: cannot write ({one_line(e)})") from None


def _names(keys: list[Any]) -> str:
    shown = [describe(k) for k in keys[:5]]
    return f"[{', '.join(shown)}{', ...' if len(keys) > 5 else ''}]"


def read(path: Path, error: type[ExportError] = CheckpointError) -> Any:
    """What ``torch.save`` wrote to ``path`` (a regular file of at most
    `LIMIT` bytes), loaded with ``weights_only=True``, or ``error``."""
    f, _size = files.open_regular(Path(path), LIMIT, error)
    with f:
        try:
            return torch.load(f, map_location="cpu", weights_only=True)
        except Exception as e:
            raise error(f"{path}: not a readable torch checkpoint ({type(e).__name__}: {one_line(e, 300)})") from None


def load(path: Path) -> Agent:
    """Read a checkpoint into an `Agent` in eval mode, or raise `CheckpointError`."""
    path = Path(path)
    payload = read(path)
    if not isinstance(payload, dict):
        raise CheckpointError(f"{path}: expected a dict, got {describe(payload)}")
    if "state_dict" in payload:
        fmt, version = payload.get("format"), payload.get("version")
        if not (isinstance(fmt, str) and fmt == FORMAT and type(version) is int and version == VERSION):
            raise CheckpointError(f"{path}: field 'format'/'version' is {describe(fmt)}/{describe(version)}, expected {FORMAT!r}/{VERSION}")
        try:
            cfg = ModelConfig.from_dict(payload.get("config", {}))
        except ConfigError as e:
            raise CheckpointError(f"{path}: field 'config': {e}") from None
        state = payload["state_dict"]
    else:
        cfg, state = ModelConfig(), payload
    try:
        cfg.check_runtime()
    except ConfigError as e:
        raise CheckpointError(f"{path}: field 'config': {e}") from None
    if not isinstance(state, dict) or not all(isinstance(k, str) and isinstance(v, torch.Tensor) for k, v in state.items()):
        raise CheckpointError(f"{path}: field 'state_dict' is not a mapping of names to tensors")
    agent = Agent(cfg)
    want = agent.state_dict()
    missing = sorted(set(want) - set(state))
    unexpected = sorted(set(state) - set(want))
    if missing or unexpected:
        raise CheckpointError(f"{path}: tensors do not match the config: missing {_names(missing)}, unexpected {_names(unexpected)}")
    for name, tensor in want.items():
        got = state[name]
        if got.layout != torch.strided or got.dtype not in _FLOATS:
            raise CheckpointError(f"{path}: tensor {name!r} is {got.dtype} ({got.layout}); weights are dense floating point")
        if tuple(got.shape) != tuple(tensor.shape):
            raise CheckpointError(f"{path}: tensor {name!r} has shape {list(got.shape)}, the config needs {list(tensor.shape)}")
        if not torch.isfinite(got).all():
            raise CheckpointError(f"{path}: tensor {name!r} holds non-finite values")
    agent.load_state_dict({k: v.to(torch.float32) for k, v in state.items()})
    return agent.eval()
