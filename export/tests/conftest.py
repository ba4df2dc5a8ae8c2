"""Shared fixtures: one bundle and one generated episode per test session."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
from statedrive_export.bundle import write_bundle
from statedrive_export.config import ModelConfig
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
