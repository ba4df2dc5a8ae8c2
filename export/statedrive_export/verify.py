"""Verify a bundle: manifest, hashes, names, shapes, and ONNX against torch.

Owns ``statedrive-export verify``. A bundle passes when its manifest parses,
every file's sha256 and declared I/O match, onnxruntime runs every part on
sample inputs with finite outputs of the declared shapes, and, where the
weights are known (an ``init`` seed in 0..2**32-1, or a checkpoint file that
still has the recorded sha256 and the manifest's model config), onnxruntime
agrees with torch within ``TOLERANCE`` on every output of every part.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch

from . import checkpoint, files
from .bundle import Bundle, check_files, load_manifest, part_module, parts, sample_inputs
from .config import MAX_SEED
from .errors import BundleError, describe
from .model import Agent, build
from .oracle import Oracle

TOLERANCE = 1e-5


def known_agent(bundle: Bundle, ckpt: Path | None = None) -> tuple[Agent | None, str]:
    """The torch model behind a bundle, when its provenance lets us rebuild it:
    an init seed, or a checkpoint. The provenance holds a checkpoint's name
    and hash, never a path: ``ckpt`` is the file (its hash must match)."""
    prov = bundle.manifest["provenance"]
    where = bundle.path("manifest.json")
    source = prov.get("source")
    if source == "init" and "seed" in prov:
        seed = prov["seed"]
        if type(seed) is not int or not 0 <= seed <= MAX_SEED:
            raise BundleError(f"{where}: provenance.seed: {describe(seed)}, expected an integer in 0..{MAX_SEED}")
        return build(bundle.config, seed), f"init seed {seed}"
    if source == "checkpoint":
        name = prov.get("checkpoint", "")
        if not isinstance(name, str):
            raise BundleError(f"{where}: provenance.checkpoint: {describe(name)}, expected a path")
        if ckpt is None:
            return None, f"checkpoint {name or '?'} not given (--checkpoint FILE): torch comparison skipped"
        path = Path(ckpt)
        if files.sha256(path, checkpoint.LIMIT, BundleError) != prov.get("checkpoint_sha256"):
            raise BundleError(f"{path}: sha256 differs from provenance.checkpoint_sha256 (the checkpoint changed)")
        agent = checkpoint.load(path)
        if agent.cfg != bundle.config:
            raise BundleError(f"{path}: the checkpoint's model config differs from the manifest's")
        return agent, f"checkpoint {path}"
    return None, "weights unknown (no seed, no checkpoint): torch comparison skipped"


def torch_vs_onnx(agent: Agent, oracle: Oracle, samples: int = 3) -> dict[str, float]:
    """Max absolute difference per part over ``samples`` random inputs."""
    out: dict[str, float] = {}
    for rel, role, command in parts(agent.cfg):
        module = part_module(agent, role, command).eval()
        worst = 0.0
        for seed in range(samples):
            inputs = sample_inputs(agent.cfg, role, seed=seed)
            with torch.no_grad():
                ref = module(*(torch.from_numpy(v) for v in inputs.values()))
            ref = ref if isinstance(ref, tuple) else (ref,)
            got = list(oracle.run_part(rel, inputs).values())
            for r, g in zip(ref, got):
                worst = max(worst, float(np.max(np.abs(r.numpy() - g))))
        out[rel] = worst
    return out


def verify(root: Path, ckpt: Path | None = None) -> dict[str, Any]:
    """Check a bundle; raise `BundleError` on the first problem, else a report.
    ``ckpt``: the checkpoint it was exported from, to compare torch with."""
    bundle = load_manifest(root)
    check_files(bundle)
    oracle = Oracle(bundle)
    shapes: dict[str, Any] = {}
    for rel, role, _command in parts(bundle.config):
        entry = bundle.manifest["files"][rel]
        result = oracle.run_part(rel, sample_inputs(bundle.config, role))
        for spec in entry["outputs"]:
            value = result[spec["name"]]
            if list(value.shape) != spec["shape"]:
                raise BundleError(f"{bundle.path(rel)}: output {spec['name']!r} has shape {list(value.shape)}")
            if not np.all(np.isfinite(value)):
                raise BundleError(f"{bundle.path(rel)}: output {spec['name']!r} is not finite on sample inputs")
        shapes[rel] = {s["name"]: s["shape"] for s in entry["outputs"]}
    agent, how = known_agent(bundle, ckpt)
    diffs = torch_vs_onnx(agent, oracle) if agent is not None else {}
    bad = {rel: d for rel, d in diffs.items() if not d <= TOLERANCE}
    if bad:
        raise BundleError(f"{root}: onnxruntime differs from torch by more than {TOLERANCE}: {bad}")
    return {
        "bundle": str(root),
        "format_version": bundle.manifest["format_version"],
        "files": len(bundle.manifest["files"]),
        "hashes": "ok",
        "outputs": shapes,
        "torch_reference": how,
        "max_abs_diff": diffs,
        "tolerance": TOLERANCE,
    }
