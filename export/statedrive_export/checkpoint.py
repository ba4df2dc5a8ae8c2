"""Checkpoints: a model config and its weights, saved by torch.

Owns the on-disk form that training writes and ``statedrive-export export``
reads: a ``torch.save`` dict ``{"format": "statedrive-checkpoint", "version":
1, "config": {...}, "state_dict": {...}}`` loaded with ``weights_only=True``
(no pickled code runs). A bare state dict is accepted too and read with the
default config. Every tensor is checked against the config before use: a
missing, unexpected or wrongly shaped tensor is an error that names it.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch

from .config import ConfigError, ModelConfig
from .errors import CheckpointError
from .model import Agent

FORMAT = "statedrive-checkpoint"
VERSION = 1


def save(agent: Agent, path: Path, extra: dict[str, Any] | None = None) -> None:
    """Write ``agent``'s config and weights to ``path``."""
    payload = {
        "format": FORMAT,
        "version": VERSION,
        "config": agent.cfg.to_dict(),
        "state_dict": agent.state_dict(),
        "extra": extra or {},
    }
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    torch.save(payload, str(path))


def load(path: Path) -> Agent:
    """Read a checkpoint into an `Agent` in eval mode, or raise `CheckpointError`."""
    path = Path(path)
    try:
        payload = torch.load(str(path), map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise CheckpointError(f"{path}: no such file") from None
    except Exception as e:
        raise CheckpointError(f"{path}: not a readable torch checkpoint ({type(e).__name__}: {e})") from None
    if not isinstance(payload, dict):
        raise CheckpointError(f"{path}: expected a dict, got {type(payload).__name__}")
    if "state_dict" in payload:
        if payload.get("format") != FORMAT or payload.get("version") != VERSION:
            raise CheckpointError(
                f"{path}: field 'format'/'version' is {payload.get('format')!r}/{payload.get('version')!r}, expected {FORMAT!r}/{VERSION}"
            )
        try:
            cfg = ModelConfig.from_dict(payload.get("config", {}))
        except (ConfigError, TypeError) as e:
            raise CheckpointError(f"{path}: field 'config': {e}") from None
        state = payload["state_dict"]
    else:
        cfg, state = ModelConfig(), payload
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise CheckpointError(f"{path}: field 'state_dict' is not a mapping of names to tensors")
    agent = Agent(cfg)
    want = agent.state_dict()
    missing = sorted(set(want) - set(state))
    unexpected = sorted(set(state) - set(want))
    if missing or unexpected:
        raise CheckpointError(
            f"{path}: tensors do not match the config: missing {missing[:5]}{'...' if len(missing) > 5 else ''}, "
            f"unexpected {unexpected[:5]}{'...' if len(unexpected) > 5 else ''}"
        )
    for name, tensor in want.items():
        got = state[name]
        if tuple(got.shape) != tuple(tensor.shape):
            raise CheckpointError(f"{path}: tensor {name!r} has shape {list(got.shape)}, the config needs {list(tensor.shape)}")
        if not torch.isfinite(got).all():
            raise CheckpointError(f"{path}: tensor {name!r} holds non-finite values")
    agent.load_state_dict({k: v.to(torch.float32) for k, v in state.items()})
    return agent.eval()
