"""Shared fixtures: one bundle and one generated episode per test session; the training tests' tiny data and config."""

from __future__ import annotations

import hashlib
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from statedrive_export import train_config
from statedrive_export.bundle import write_bundle
from statedrive_export.config import ModelConfig
from statedrive_export.episode import EpisodeWriter, Measurement
from statedrive_export.model import build
from statedrive_export.synth import synthesize

SEED = 7


def run_cli(*args: str) -> subprocess.CompletedProcess[str]:
    """Run ``statedrive-export`` in a subprocess, as a user would."""
    return subprocess.run([sys.executable, "-m", "statedrive_export.cli", *args], capture_output=True, text=True, timeout=300)


@pytest.fixture(scope="session")
def agent():
    return build(ModelConfig(), SEED)


@pytest.fixture(scope="session")
def bundle_dir(tmp_path_factory, agent) -> Path:
    out = tmp_path_factory.mktemp("bundles") / "b"
    write_bundle(agent, out, {"source": "init", "seed": SEED})
    return out


@pytest.fixture(scope="session")
def episode_dir(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("episodes") / "episode_00000"
    synthesize(out, frames=260, seed=3)
    return out


TINY = """
seed = 3
[data]
validation = 0.25
[optim]
batch_size = 8
epochs = 2
[ccm]
epochs = 2
batch_size = 16
"""


@pytest.fixture
def train_cache(tmp_path, monkeypatch):
    """The data cache in the test's own folder (the training tests use it)."""
    monkeypatch.setenv("STATEDRIVE_CACHE", str(tmp_path / "cache"))


def episode(root: Path, frames: int, seed: int) -> Path:
    """A compact episode: every frame has a command (2-5), a speed, stops, noisy applied controls."""
    w = EpisodeWriter(root, {"fps": 10.0, "compact": True})
    rng = np.random.default_rng(seed)
    speed = 3.0
    for k in range(frames):
        steer = float(rng.uniform(-0.3, 0.3))
        throttle = float(rng.uniform(0, 1))
        brake = float(rng.uniform(0, 1) > 0.8)
        speed = max(0.0, speed + throttle - 2 * brake - 0.2)
        stops = [float(rng.uniform() > 0.5), 1.0, float(rng.uniform() > 0.3)]
        m = Measurement(steer, throttle, brake, speed, 2 + (k + seed) % 4, *stops)
        extra = {"steer_noise": steer + 0.05, "throttle_noise": throttle, "brake_noise": brake}
        w.write(rng.integers(0, 256, (88, 200, 3), np.uint8), m, extra)
    return root


@pytest.fixture
def dataset(tmp_path) -> Path:
    root = tmp_path / "data"
    for e in range(4):
        episode(root / f"episode_{e:05d}", 16, e)
    return root


def tiny(extra: str = "") -> train_config.TrainConfig:
    import tomllib

    d = tomllib.loads(TINY)
    for k, v in tomllib.loads(extra).items():
        if isinstance(v, dict):
            d.setdefault(k, {}).update(v)
        else:
            d[k] = v
    return train_config.from_dict(d)


def weights(path: Path) -> dict[str, torch.Tensor]:
    return torch.load(path, map_location="cpu", weights_only=True)["state_dict"]


def sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()
