"""A bundle's weights back into a torch model: ``statedrive-export import-bundle``.

Owns `agent_from_bundle`: the checkpoint a bundle was exported from, rebuilt
from the bundle alone, so that a shipped model can be fine-tuned (``train
--init``: DAgger's rounds) when its training checkpoint is gone. The
exporter's ONNX names a convolution's or a norm's weight after its
parameter but a linear layer's weight anonymously (``onnx::MatMul_460``,
transposed by constant folding), and merges initializers of equal values
(a fresh model's norms), so the map from the graph to the parameters is
found, not assumed: each part's module is given distinct random weights
and exported the same way, every initializer of that probe is matched to
the one parameter whose values it holds (as they are or transposed), and
each node input that reads one is mapped to that parameter. The bundle's
graph must have the probe's nodes in the probe's order; the initializer
each of its node inputs reads then fills that input's parameter. The
result is refused unless every parameter is filled (a parameter two
parts share, from both, with the same values) and
onnxruntime on the bundle agrees with torch on the rebuilt model within
`verify.TOLERANCE` on every output of every part.
"""

from __future__ import annotations

import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import torch

from .bundle import Bundle, check_files, load_manifest, part_module, parts
from .errors import BundleError
from .model import Agent, build
from .oracle import Oracle
from .verify import TOLERANCE, torch_vs_onnx


def _graph(path: Path) -> tuple[list[str], dict[tuple[int, int], str], dict[str, np.ndarray]]:
    """An ONNX file's node op types in order, the initializer each node input
    slot (node, input) reads, and the initializers' values."""
    import onnx
    from onnx import numpy_helper

    g = onnx.load(str(path)).graph
    values = {t.name: numpy_helper.to_array(t) for t in g.initializer}
    # Equal initializers merged by the exporter are read through Identity
    # nodes: read through them, and leave them out of the node order.
    alias: dict[str, str] = {}
    nodes = []
    for node in g.node:
        if node.op_type == "Identity" and len(node.input) == 1 and alias.get(node.input[0], node.input[0]) in values:
            alias[node.output[0]] = alias.get(node.input[0], node.input[0])
        else:
            nodes.append(node)
    slots = {
        (i, j): alias.get(name, name)
        for i, node in enumerate(nodes)
        for j, name in enumerate(node.input)
        if alias.get(name, name) in values
    }
    return [n.op_type for n in nodes], slots, values


def _probe_map(module: torch.nn.Module, cfg: Any, role: str, seed: int) -> tuple[list[str], dict[tuple[int, int], tuple[str, bool]]]:
    """The probe export of ``module`` as ``role`` with distinct random
    weights: its node op types, and for each input slot that reads an
    initializer, the parameter it holds (and whether transposed)."""
    from .bundle import _export_part

    g = torch.Generator().manual_seed(seed)
    params = dict(module.named_parameters())
    with torch.no_grad():
        for p in params.values():
            p.copy_(torch.randn(p.shape, generator=g))
    with tempfile.TemporaryDirectory() as tmp:
        probe = Path(tmp) / "probe.onnx"
        _export_part(module, cfg, role, probe)
        ops, slots, inits = _graph(probe)
    values = {n: p.detach().numpy() for n, p in params.items()}
    which: dict[str, tuple[str, bool]] = {}
    for name, a in inits.items():
        hits = [(n, False) for n, v in values.items() if v.shape == a.shape and np.array_equal(v, a)]
        hits += [(n, True) for n, v in values.items() if v.ndim == 2 and v.T.shape == a.shape and np.array_equal(v.T, a)]
        if len(hits) != 1:
            raise BundleError(f"{role}: initializer {name!r} matches {len(hits)} parameters of the model; cannot map it back")
        which[name] = hits[0]
    return ops, {slot: which[name] for slot, name in slots.items()}


def agent_from_bundle(root: Path) -> tuple[Agent, Bundle, dict[str, float]]:
    """The torch model behind bundle ``root`` (checked first), with its
    largest difference from onnxruntime per part."""
    bundle = load_manifest(root)
    check_files(bundle)
    cfg = bundle.config
    agent = build(cfg, 0)
    filled: dict[str, int] = {}
    for k, (rel, role, command) in enumerate(parts(cfg)):
        module = part_module(agent, role, command)
        # The names of this part's parameters inside the agent.
        prefix = {id(p): n for n, p in agent.named_parameters()}
        names = {n: prefix[id(p)] for n, p in module.named_parameters()}
        probe_ops, mapping = _probe_map(module, cfg, role, seed=k)
        ops, slots, values = _graph(bundle.path(rel))
        if ops != probe_ops or set(slots) != set(mapping):
            raise BundleError(
                f"{bundle.path(rel)}: its graph is not the exporter's for this model "
                f"({len(ops)} nodes and {len(slots)} weight inputs, the exporter's {len(probe_ops)} and {len(mapping)})"
            )
        params = dict(module.named_parameters())
        with torch.no_grad():
            for slot, (pname, transposed) in mapping.items():
                init = slots[slot]
                value = values[init].T if transposed else values[init]
                p = params[pname]
                if tuple(value.shape) != tuple(p.shape):
                    raise BundleError(f"{bundle.path(rel)}: {init!r} has shape {list(value.shape)}, the parameter {pname} {list(p.shape)}")
                full = names[pname]
                new = torch.from_numpy(np.array(value, dtype=np.float32, copy=True))
                if full in filled and not torch.equal(p.detach(), new):
                    raise BundleError(f"{bundle.path(rel)}: {init!r} gives {full}, which another part holds with other values")
                p.copy_(new)
                filled[full] = filled.get(full, 0) + 1
    every = [n for n, _ in agent.named_parameters()]
    unfilled = [n for n in every if n not in filled]
    if unfilled:
        raise BundleError(f"{root}: no part of the bundle holds {unfilled[:3]} ({len(unfilled)} parameters)")
    agent.eval()
    diffs = torch_vs_onnx(agent, Oracle(bundle))
    bad = {rel: d for rel, d in diffs.items() if not d <= TOLERANCE}
    if bad:
        raise BundleError(f"{root}: the rebuilt model differs from onnxruntime by more than {TOLERANCE}: {bad}")
    return agent, bundle, diffs
