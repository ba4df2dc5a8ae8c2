"""The model bundle: write it from an `Agent`, read and verify it.

Owns the export → runtime contract: the file layout, the fixed I/O names and
batch-1 shapes of every ONNX part, and ``manifest.json`` (schema in
the README, "The model bundle"). A bundle is written into a temporary folder beside the
target and moved into place only once every part has been exported, checked
and hashed, so a failed export never leaves a partial bundle where a good one
was. Reading a bundle checks everything the manifest claims before trusting it.

Layout::

    manifest.json
    backbone.onnx            image [1,3,88,200] -> features [1,72,64]
    ccm.onnx                 ccm_input [1,4] (steer, throttle, brake, speed) -> next_speed [1,1]
    <command>/stage1.onnx    features [1,72,64], state [1,4] -> seq [1,73,64], stop [1,3], attention [1,72]
    <command>/stage2.onnx    seq [1,73,64] -> controls [1,3], attention [1,72]
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import platform
import shutil
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from . import __version__
from .config import (
    CCM_INPUT_ORDER,
    COMMAND_CODES,
    CONTROL_ORDER,
    STATE_ORDER,
    STATE_UNITS,
    STOP_ORDER,
    ModelConfig,
)
from .errors import BundleError
from .preprocess import Preprocessing

if TYPE_CHECKING:  # torch is imported only where a model is exported
    from torch import nn

    from .model import Agent

FORMAT = "statedrive-bundle"
FORMAT_VERSION = 1
OPSET = 18
MANIFEST = "manifest.json"


@dataclass(frozen=True)
class TensorSpec:
    """One named float32 input or output with a fixed shape."""

    name: str
    shape: tuple[int, ...]

    def to_dict(self) -> dict[str, Any]:
        return {"name": self.name, "shape": list(self.shape), "dtype": "float32"}


def part_io(cfg: ModelConfig, role: str) -> tuple[list[TensorSpec], list[TensorSpec]]:
    """The fixed inputs and outputs of a part ('backbone', 'ccm', 'stage1', 'stage2')."""
    n, c, d = cfg.num_tokens, cfg.feature_channels, cfg.dim
    if role == "backbone":
        return [TensorSpec("image", (1, 3, cfg.image_height, cfg.image_width))], [TensorSpec("features", (1, n, c))]
    if role == "ccm":
        return [TensorSpec("ccm_input", (1, len(CCM_INPUT_ORDER)))], [TensorSpec("next_speed", (1, 1))]
    if role == "stage1":
        return (
            [TensorSpec("features", (1, n, c)), TensorSpec("state", (1, cfg.state_size))],
            [TensorSpec("seq", (1, n + 1, d)), TensorSpec("stop", (1, len(STOP_ORDER))), TensorSpec("attention", (1, n))],
        )
    if role == "stage2":
        return (
            [TensorSpec("seq", (1, n + 1, d))],
            [TensorSpec("controls", (1, len(CONTROL_ORDER))), TensorSpec("attention", (1, n))],
        )
    raise ValueError(f"unknown part role {role!r}")


def parts(cfg: ModelConfig) -> list[tuple[str, str, str | None]]:
    """(relative path, role, command) of every file of a bundle, in order."""
    out: list[tuple[str, str, str | None]] = [("backbone.onnx", "backbone", None), ("ccm.onnx", "ccm", None)]
    for name in cfg.commands:
        out.append((f"{name}/stage1.onnx", "stage1", name))
        out.append((f"{name}/stage2.onnx", "stage2", name))
    return out


def part_module(agent: Agent, role: str, command: str | None) -> nn.Module:
    """The torch module behind one part."""
    if role == "backbone":
        return agent.backbone
    if role == "ccm":
        return agent.ccm
    assert command is not None
    return getattr(agent.branches[command], role)


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def sample_inputs(cfg: ModelConfig, role: str, seed: int = 0) -> dict[str, np.ndarray]:
    """Plausible inputs for a part (images in [0,1], speeds in [0,10], controls in range)."""
    rng = np.random.default_rng(seed)
    inputs, _ = part_io(cfg, role)
    out: dict[str, np.ndarray] = {}
    for spec in inputs:
        if spec.name == "state":
            v = np.array([[rng.uniform(0, 10), rng.uniform(-1, 1), rng.uniform(0, 1), rng.uniform(0, 1)]])
        elif spec.name == "ccm_input":
            v = np.array([[rng.uniform(-1, 1), rng.uniform(0, 1), rng.uniform(0, 1), rng.uniform(0, 10)]])
        elif spec.name == "image":
            v = rng.uniform(0, 1, spec.shape)
        else:
            v = rng.normal(0, 1, spec.shape)
        out[spec.name] = v.astype(np.float32)
    return out


def versions() -> dict[str, str]:
    import onnx
    import torch

    out = {
        "statedrive_export": __version__,
        "python": platform.python_version(),
        "torch": torch.__version__,
        "onnx": onnx.__version__,
        "numpy": np.__version__,
    }
    try:
        import onnxruntime

        out["onnxruntime"] = onnxruntime.__version__
    except ImportError:  # pragma: no cover - onnxruntime is a dependency
        pass
    return out


def _export_part(module: nn.Module, cfg: ModelConfig, role: str, path: Path) -> None:
    import torch

    inputs, outputs = part_io(cfg, role)
    args = tuple(torch.from_numpy(v) for v in sample_inputs(cfg, role).values())
    buf = io.BytesIO()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(
            module,
            args,
            buf,
            input_names=[s.name for s in inputs],
            output_names=[s.name for s in outputs],
            opset_version=OPSET,
            dynamo=False,
            do_constant_folding=True,
        )
    path.write_bytes(buf.getvalue())


def onnx_io(path: Path) -> tuple[list[TensorSpec], list[TensorSpec]]:
    """The graph inputs and outputs declared inside an ONNX file."""
    import onnx

    try:
        model = onnx.load(str(path))
    except Exception as e:
        raise BundleError(f"{path}: not a readable ONNX model ({e})") from None

    def specs(values: Any, kind: str) -> list[TensorSpec]:
        out = []
        for v in values:
            t = v.type.tensor_type
            if t.elem_type != onnx.TensorProto.FLOAT:
                raise BundleError(f"{path}: {kind} {v.name!r} is not float32")
            dims = []
            for dim in t.shape.dim:
                if not dim.HasField("dim_value"):
                    raise BundleError(f"{path}: {kind} {v.name!r} has a dynamic dimension {dim.dim_param!r}")
                dims.append(dim.dim_value)
            out.append(TensorSpec(v.name, tuple(dims)))
        return out

    inits = {i.name for i in model.graph.initializer}
    return specs([i for i in model.graph.input if i.name not in inits], "input"), specs(model.graph.output, "output")


def build_manifest(agent: Agent, files: dict[str, dict[str, Any]], provenance: dict[str, Any], pre: Preprocessing) -> dict[str, Any]:
    cfg = agent.cfg
    return {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "opset": OPSET,
        "model": cfg.to_dict(),
        "preprocessing": pre.to_dict(),
        "state": {
            "order": list(STATE_ORDER),
            "units": list(STATE_UNITS),
            "meaning": "speed at t (m/s); steer, throttle, brake applied at t-1",
        },
        "ccm": {"file": "ccm.onnx", "input_order": list(CCM_INPUT_ORDER), "output": "next speed (m/s)"},
        "stop_order": list(STOP_ORDER),
        "stop_meaning": "intention in [0,1]; 1 = must stop (1 - CARLA100's stop_* speed factor)",
        "control_order": list(CONTROL_ORDER),
        "control_ranges": {"steer": [-1.0, 1.0], "throttle": [0.0, 1.0], "brake": [0.0, 1.0]},
        "attention": "last layer, token 0 over the N visual tokens, mean over heads, renormalised to sum 1; "
        "token i is feature-map cell (i // W_f, i % W_f)",
        "feature_map": [cfg.feature_height, cfg.feature_width],
        "backbone": "backbone.onnx",
        "commands": [
            {"name": name, "code": COMMAND_CODES[name], "stage1": f"{name}/stage1.onnx", "stage2": f"{name}/stage2.onnx"}
            for name in cfg.commands
        ],
        "files": files,
        "provenance": provenance,
    }


def write_bundle(agent: Agent, out: Path, provenance: dict[str, Any], pre: Preprocessing | None = None) -> dict[str, Any]:
    """Export every part of ``agent`` into the bundle folder ``out``, atomically.

    Returns the manifest. ``out`` may be absent, empty or an existing bundle
    (which is replaced only when the new one is complete); anything else is
    refused, so a mistyped path never deletes a user's folder.
    """
    from .model import count_parameters

    pre = pre or Preprocessing()
    out = Path(out)
    if out.exists():
        if not out.is_dir():
            raise BundleError(f"{out}: exists and is not a folder")
        if any(out.iterdir()) and not (out / MANIFEST).is_file():
            raise BundleError(f"{out}: a non-empty folder that is not a bundle (no {MANIFEST}); refusing to replace it")
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.parent / f".{out.name}.tmp-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir()
    agent = agent.eval()
    try:
        files: dict[str, dict[str, Any]] = {}
        for rel, role, command in parts(agent.cfg):
            path = tmp / rel
            path.parent.mkdir(parents=True, exist_ok=True)
            module = part_module(agent, role, command)
            _export_part(module, agent.cfg, role, path)
            want_in, want_out = part_io(agent.cfg, role)
            got_in, got_out = onnx_io(path)
            if (got_in, got_out) != (want_in, want_out):
                raise BundleError(f"{rel}: exported I/O {got_in} -> {got_out} differs from the contract")
            files[rel] = {
                "role": role,
                "command": command,
                "sha256": sha256_file(path),
                "bytes": path.stat().st_size,
                "parameters": count_parameters(module),
                "inputs": [s.to_dict() for s in want_in],
                "outputs": [s.to_dict() for s in want_out],
            }
        manifest = build_manifest(agent, files, provenance, pre)
        (tmp / MANIFEST).write_text(json.dumps(manifest, indent=2) + "\n")
        _swap_into_place(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return manifest


def _swap_into_place(tmp: Path, out: Path) -> None:
    if not out.exists():
        tmp.rename(out)
        return
    old = out.parent / f".{out.name}.old-{os.getpid()}"
    if old.exists():
        shutil.rmtree(old)
    out.rename(old)
    try:
        tmp.rename(out)
    except BaseException:
        old.rename(out)
        raise
    shutil.rmtree(old, ignore_errors=True)


# Reading -------------------------------------------------------------------------


def _require(d: Any, key: str, kind: type | tuple[type, ...], where: str) -> Any:
    if not isinstance(d, dict) or key not in d:
        raise BundleError(f"{where}: missing field {key!r}")
    v = d[key]
    if not isinstance(v, kind) or isinstance(v, bool) and kind is not bool:
        raise BundleError(f"{where}: field {key!r} has the wrong type ({type(v).__name__})")
    return v


@dataclass
class Bundle:
    """A parsed manifest and the folder it came from (hashes not yet checked)."""

    root: Path
    manifest: dict[str, Any]
    config: ModelConfig
    preprocessing: Preprocessing

    def path(self, rel: str) -> Path:
        return self.root / rel

    def command_code(self, name: str) -> int:
        for c in self.manifest["commands"]:
            if c["name"] == name:
                return int(c["code"])
        raise BundleError(f"unknown command {name!r}; this bundle has {[c['name'] for c in self.manifest['commands']]}")


def load_manifest(root: Path) -> Bundle:
    """Parse and validate ``manifest.json`` (structure and versions, not the files)."""
    root = Path(root)
    mpath = root / MANIFEST
    where = str(mpath)
    if not mpath.is_file():
        raise BundleError(f"{where}: missing (is {root} a bundle?)")
    try:
        m = json.loads(mpath.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise BundleError(f"{where}: not valid JSON ({e})") from None
    if not isinstance(m, dict):
        raise BundleError(f"{where}: the top level is not an object")
    if _require(m, "format", str, where) != FORMAT:
        raise BundleError(f"{where}: field 'format' is {m['format']!r}, expected {FORMAT!r}")
    version = _require(m, "format_version", int, where)
    if version != FORMAT_VERSION:
        raise BundleError(f"{where}: field 'format_version' is {version}; this exporter reads {FORMAT_VERSION}")
    try:
        cfg = ModelConfig.from_dict(_require(m, "model", dict, where))
    except (ValueError, TypeError) as e:
        raise BundleError(f"{where}: field 'model': {e}") from None
    try:
        pre = Preprocessing.from_dict(_require(m, "preprocessing", dict, where))
    except ValueError as e:
        raise BundleError(f"{where}: field 'preprocessing': {e}") from None
    files = _require(m, "files", dict, where)
    expected = {rel: (role, cmd) for rel, role, cmd in parts(cfg)}
    missing = sorted(set(expected) - set(files))
    extra = sorted(set(files) - set(expected))
    if missing or extra:
        raise BundleError(f"{where}: field 'files' lists {extra or 'nothing'} extra and lacks {missing or 'nothing'}")
    for rel, (role, _cmd) in expected.items():
        entry = files[rel]
        fw = f"{where}: files[{rel!r}]"
        sha = _require(entry, "sha256", str, fw)
        if len(sha) != 64 or any(ch not in "0123456789abcdef" for ch in sha):
            raise BundleError(f"{fw}: field 'sha256' is not 64 lowercase hex digits")
        want_in, want_out = part_io(cfg, role)
        for key, want in (("inputs", want_in), ("outputs", want_out)):
            got = _require(entry, key, list, fw)
            if got != [s.to_dict() for s in want]:
                raise BundleError(f"{fw}: field {key!r} is {got}, the contract says {[s.to_dict() for s in want]}")
    commands = _require(m, "commands", list, where)
    names = [c.get("name") if isinstance(c, dict) else None for c in commands]
    if names != list(cfg.commands):
        raise BundleError(f"{where}: field 'commands' names {names}, the model config has {list(cfg.commands)}")
    for c in commands:
        if c.get("code") != COMMAND_CODES[c["name"]]:
            raise BundleError(f"{where}: command {c['name']!r} has code {c.get('code')}, expected {COMMAND_CODES[c['name']]}")
    if _require(m, "state", dict, where).get("order") != list(STATE_ORDER):
        raise BundleError(f"{where}: field 'state.order' must be {list(STATE_ORDER)}")
    _require(m, "provenance", dict, where)
    _require(m, "opset", int, where)
    return Bundle(root=root, manifest=m, config=cfg, preprocessing=pre)


def check_files(bundle: Bundle) -> None:
    """Every listed file exists, has its hash and declares the contract's I/O."""
    for rel, entry in bundle.manifest["files"].items():
        path = bundle.path(rel)
        if not path.is_file():
            raise BundleError(f"{path}: missing (listed in {MANIFEST})")
        digest = sha256_file(path)
        if digest != entry["sha256"]:
            raise BundleError(f"{path}: sha256 {digest} does not match the manifest's {entry['sha256']}")
        want_in = [TensorSpec(s["name"], tuple(s["shape"])) for s in entry["inputs"]]
        want_out = [TensorSpec(s["name"], tuple(s["shape"])) for s in entry["outputs"]]
        got_in, got_out = onnx_io(path)
        if got_in != want_in:
            raise BundleError(f"{path}: graph inputs {got_in} differ from the manifest's {want_in}")
        if got_out != want_out:
            raise BundleError(f"{path}: graph outputs {got_out} differ from the manifest's {want_out}")
