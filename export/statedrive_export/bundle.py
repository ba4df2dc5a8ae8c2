"""The model bundle: write it from an `Agent`, read and verify it.

Owns the export → runtime contract: the file layout, the fixed I/O names and
batch-1 shapes of every ONNX part, and ``manifest.json`` (its schema, the one
written form of the contract: ``runtime/manifest.schema.json``; what this
module writes validates against it and ``load_manifest`` needs exactly the
fields its ``x-required-by`` gives the exporter, ``export/tests/test_schema.py``). A bundle is written into a temporary folder beside the
target and moved into place only once every part has been exported, checked
and hashed, so a failed export never leaves a partial bundle where a good one
was. Reading a bundle checks everything the manifest claims before trusting it,
refusing at least what the runtime refuses (``runtime/src/model/manifest.rs``,
``bundle.rs``): field types, orders, shapes, commands, hashes, preprocessing,
the sizes the runtime is built for, and each file's kind, size and place.

Layout::

    manifest.json
    backbone.onnx            image [1,3,88,200] -> features [1,72,64]
    ccm.onnx                 ccm_input [1,4] (steer, throttle, brake, speed) -> next_speed [1,1]
    <command>/stage1.onnx    features [1,72,64], state [1,4] -> seq [1,73,64], stop [1,3], attention [1,72]
    <command>/stage2.onnx    seq [1,73,64] -> controls [1,3], attention [1,72]

A single-stage model (``model.stages`` 1, the paper's ablation) keeps this
layout and these I/O, so every runtime that loads a bundle runs it: its
``stage1.onnx`` is the command stage's token embedding only (state token,
projection, positional embedding), with a stop output that is zero (no stop
intention: the model has none, and the guard's stop rule never fires on it)
and a uniform attention; its ``stage2.onnx`` is the command stage's encoder
and control head, whose attention is the model's one map.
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

from . import __version__, files
from .config import (
    CCM_INPUT_ORDER,
    COMMAND_CODES,
    CONTROL_ORDER,
    MAX_SEED,
    STATE_ORDER,
    STATE_UNITS,
    STOP_ORDER,
    ConfigError,
    ModelConfig,
)
from .errors import BundleError, describe, one_line
from .preprocess import PreprocessError, Preprocessing

if TYPE_CHECKING:  # torch is imported only where a model is exported
    from torch import nn

    from .model import Agent

FORMAT = "statedrive-bundle"
FORMAT_VERSION = 1
OPSET = 18
MANIFEST = "manifest.json"
#: The largest manifest read, and the largest part (the runtime's limits).
MANIFEST_LIMIT = files.MIB
PART_LIMIT = 512 * files.MIB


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
    """The torch module behind one part (single-stage models: see `model.SingleStage`)."""
    if role == "backbone":
        return agent.backbone
    if role == "ccm":
        return agent.ccm
    assert command is not None
    branch = agent.branches[command]
    if agent.cfg.stages == 1:
        from .model import SingleStageCommand, SingleStageEmbedding

        return (SingleStageEmbedding if role == "stage1" else SingleStageCommand)(branch.stage)
    return getattr(branch, role)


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


def onnx_io(path: Path, data: bytes | None = None) -> tuple[list[TensorSpec], list[TensorSpec]]:
    """The graph inputs and outputs declared inside an ONNX file (its bytes, if read already).

    A part must be self-contained: tensors stored in external files (which
    the manifest's hash does not cover) are refused.
    """
    import onnx

    if data is None:
        data = files.read_bytes(path, PART_LIMIT, BundleError)
    try:
        model = onnx.load_model_from_string(data)
    except Exception as e:
        raise BundleError(f"{path}: not a readable ONNX model ({one_line(e, 300)})") from None
    for t in model.graph.initializer:
        if t.data_location == onnx.TensorProto.EXTERNAL or t.external_data:
            raise BundleError(f"{path}: tensor {describe(t.name)} is stored in an external file; a part must be self-contained")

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
    pre = pre or Preprocessing()
    try:
        agent.cfg.check_runtime()
    except ConfigError as e:
        raise BundleError(f"{out}: {e}") from None
    out = Path(out)
    try:
        return _write_bundle(agent, out, provenance, pre)
    except OSError as e:
        raise BundleError(f"{out}: cannot write the bundle ({one_line(e)})") from None


def _write_bundle(agent: Agent, out: Path, provenance: dict[str, Any], pre: Preprocessing) -> dict[str, Any]:
    from .model import count_parameters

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
        entries: dict[str, dict[str, Any]] = {}
        for rel, role, command in parts(agent.cfg):
            path = tmp / rel
            path.parent.mkdir(parents=True, exist_ok=True)
            module = part_module(agent, role, command)
            _export_part(module, agent.cfg, role, path)
            want_in, want_out = part_io(agent.cfg, role)
            got_in, got_out = onnx_io(path)
            if (got_in, got_out) != (want_in, want_out):
                raise BundleError(f"{rel}: exported I/O {got_in} -> {got_out} differs from the contract")
            entries[rel] = {
                "role": role,
                "command": command,
                "sha256": sha256_file(path),
                "bytes": path.stat().st_size,
                "parameters": count_parameters(module),
                "inputs": [s.to_dict() for s in want_in],
                "outputs": [s.to_dict() for s in want_out],
            }
        manifest = build_manifest(agent, entries, provenance, pre)
        (tmp / MANIFEST).write_text(json.dumps(manifest, indent=2) + "\n")
        _swap_into_place(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return manifest


def _swap_into_place(tmp: Path, out: Path) -> None:
    """``tmp`` becomes ``out``: a rename, or a swap with the old bundle in one
    step (killed at any point, ``out`` is the old bundle or the new one)."""
    if not out.exists():
        tmp.rename(out)
        return
    if files.exchange(tmp, out):
        shutil.rmtree(tmp, ignore_errors=True)  # the old bundle, under the temporary name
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

_U64 = 2**64 - 1
_I64 = (-(2**63), 2**63 - 1)


def _quote(key: str) -> str:
    """A file name of the manifest as the runtime prints it (``files["left/stage1.onnx"]``)."""
    return json.dumps(key) if len(key) <= 100 else describe(key)


class _Reader:
    """Typed reads from the parsed manifest: each failure a `BundleError`
    naming the manifest and the field's path (``commands[1].code``), as the
    runtime's ``Manifest::parse`` names it."""

    def __init__(self, where: str) -> None:
        self.where = where

    def fail(self, path: str, problem: str) -> BundleError:
        return BundleError(f"{self.where}: {path}: {problem}")

    def get(self, obj: Any, key: str, path: str) -> Any:
        full = f"{path}.{key}" if path else key
        if not isinstance(obj, dict):
            raise self.fail(path or "the top level", f"{describe(obj)}, expected an object")
        if key not in obj:
            raise self.fail(full, "missing")
        return obj[key]

    def object(self, obj: Any, key: str, path: str = "") -> dict[str, Any]:
        v = self.get(obj, key, path)
        if not isinstance(v, dict):
            raise self.fail(f"{path}.{key}" if path else key, f"{describe(v)}, expected an object")
        return v

    def string(self, obj: Any, key: str, path: str = "") -> str:
        v = self.get(obj, key, path)
        if not isinstance(v, str):
            raise self.fail(f"{path}.{key}" if path else key, f"{describe(v)}, expected a string")
        return v

    def integer(self, obj: Any, key: str, path: str = "", lo: int = 0, hi: int = _U64) -> int:
        v = self.get(obj, key, path)
        if not isinstance(v, int) or isinstance(v, bool) or not lo <= v <= hi:
            raise self.fail(f"{path}.{key}" if path else key, f"{describe(v)}, expected an integer in {lo}..{hi}")
        return v

    def strings(self, obj: Any, key: str, path: str = "") -> list[str]:
        v = self.get(obj, key, path)
        if not isinstance(v, list) or not all(isinstance(x, str) for x in v):
            raise self.fail(f"{path}.{key}" if path else key, f"{describe(v)}, expected a list of strings")
        return v

    def order(self, obj: Any, key: str, want: tuple[str, ...], path: str = "") -> None:
        got = self.strings(obj, key, path)
        if got != list(want):
            raise self.fail(f"{path}.{key}" if path else key, f"{describe(got)}, expected {list(want)}")

    def list_of(self, obj: Any, key: str, path: str = "") -> list[Any]:
        v = self.get(obj, key, path)
        if not isinstance(v, list):
            raise self.fail(f"{path}.{key}" if path else key, f"{describe(v)}, expected a list")
        return v


def _decl_is(got: Any, want: TensorSpec) -> bool:
    """A manifest tensor declaration is exactly ``want`` (integers as integers, not 88.0 or true)."""
    if not isinstance(got, dict) or set(got) != {"name", "shape", "dtype"}:
        return False
    shape = got["shape"]
    return (
        got["name"] == want.name
        and got["dtype"] == "float32"
        and isinstance(shape, list)
        and all(type(x) is int for x in shape)
        and shape == list(want.shape)
    )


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
        raise BundleError(f"unknown command {describe(name)}; this bundle has {[c['name'] for c in self.manifest['commands']]}")


def load_manifest(root: Path) -> Bundle:
    """Parse and validate ``manifest.json`` (structure and versions, not the files).

    Refuses everything the runtime's ``Manifest::parse`` refuses
    (``runtime/src/model/manifest.rs``) and, where this package's layout is
    fixed (``backbone.onnx``, ``<command>/stage1.onnx``, ...), anything else.
    """
    root = Path(root)
    mpath = root / MANIFEST
    where = str(mpath)
    if not mpath.exists():
        raise BundleError(f"{where}: missing (is {root} a bundle?)")
    m = files.read_json(mpath, MANIFEST_LIMIT, BundleError)
    r = _Reader(where)
    if not isinstance(m, dict):
        raise BundleError(f"{where}: the top level is not an object")
    fmt = r.get(m, "format", "")
    if fmt != FORMAT:
        raise BundleError(f"{where}: field 'format' is {describe(fmt)}, expected {FORMAT!r}")
    version = r.get(m, "format_version", "")
    if type(version) is not int or version != FORMAT_VERSION:
        raise BundleError(f"{where}: field 'format_version' is {describe(version)}; this exporter reads {FORMAT_VERSION}")
    r.integer(m, "opset", "", *_I64)

    # The model: the sizes the runtime reads must be there, as integers.
    model = r.object(m, "model")
    for key in _RUNTIME_MODEL_FIELDS:
        r.integer(model, key, "model")
    r.strings(model, "commands", "model")
    try:
        cfg = ModelConfig.from_dict(model)
        cfg.check_runtime()
    except ConfigError as e:
        raise BundleError(f"{where}: field 'model': {e}") from None
    fmap = r.get(m, "feature_map", "")
    if not isinstance(fmap, list) or not all(type(x) is int for x in fmap) or fmap != [cfg.feature_height, cfg.feature_width]:
        raise r.fail("feature_map", f"{describe(fmap)}, expected [{cfg.feature_height}, {cfg.feature_width}]")

    try:
        pre = Preprocessing.from_dict(r.object(m, "preprocessing"))
    except PreprocessError as e:
        raise BundleError(f"{where}: {e}") from None
    if (pre.out_width, pre.out_height) != (cfg.image_width, cfg.image_height):
        raise r.fail("preprocessing.resize", f"{pre.out_width}x{pre.out_height}, the model takes {cfg.image_width}x{cfg.image_height}")

    r.order(r.object(m, "state"), "order", STATE_ORDER, "state")
    units = r.strings(m["state"], "units", "state")
    if units[:1] != ["m/s"]:
        raise r.fail("state.units", "speed must be in m/s")
    ccm = r.object(m, "ccm")
    r.order(ccm, "input_order", CCM_INPUT_ORDER, "ccm")
    r.order(m, "stop_order", STOP_ORDER)
    r.order(m, "control_order", CONTROL_ORDER)
    for path, got, want in (("backbone", r.string(m, "backbone"), "backbone.onnx"), ("ccm.file", r.string(ccm, "file", "ccm"), "ccm.onnx")):
        if got != want:
            raise r.fail(path, f"{describe(got)}, expected {want!r}")

    commands = r.list_of(m, "commands")
    if not commands:
        raise r.fail("commands", "no branch")
    names = []
    for i, c in enumerate(commands):
        at = f"commands[{i}]"
        name = r.string(c, "name", at)
        if name not in COMMAND_CODES:
            raise r.fail(f"{at}.name", f"unknown command {describe(name)}")
        code = r.integer(c, "code", at, 0, 255)
        if code != COMMAND_CODES[name]:
            raise BundleError(f"{where}: command {name!r} has code {code}, expected {COMMAND_CODES[name]}")
        if name in names:
            raise r.fail(f"{at}.name", f"{name} listed twice")
        for stage in ("stage1", "stage2"):
            got = r.string(c, stage, at)
            if got != f"{name}/{stage}.onnx":
                raise r.fail(f"{at}.{stage}", f"{describe(got)}, expected {name + '/' + stage + '.onnx'!r}")
        names.append(name)
    if names != list(cfg.commands):
        raise BundleError(f"{where}: field 'commands' names {names}, the model config has {list(cfg.commands)}")

    entries = r.object(m, "files")
    expected = {rel: (role, cmd) for rel, role, cmd in parts(cfg)}
    missing = sorted(set(expected) - set(entries))
    extra = sorted(set(entries) - set(expected))
    if missing or extra:
        shown = [_quote(x) for x in extra[:5]] + (["..."] if len(extra) > 5 else [])
        raise BundleError(f"{where}: field 'files' lists {', '.join(shown) or 'nothing'} extra and lacks {missing or 'nothing'}")
    for rel, (role, cmd) in expected.items():
        entry = entries[rel]
        at = f"files[{_quote(rel)}]"
        got_role = r.string(entry, "role", at)
        if got_role != role:
            raise r.fail(f"{at}.role", f"{describe(got_role)}, expected {role!r}")
        got_cmd = entry.get("command")
        if got_cmd != cmd:
            raise r.fail(f"{at}.command", f"{describe(got_cmd)}, expected {describe(cmd)}")
        sha = r.string(entry, "sha256", at)
        if len(sha) != 64 or any(ch not in "0123456789abcdef" for ch in sha):
            raise r.fail(f"{at}.sha256", "not 64 lowercase hex digits")
        r.integer(entry, "bytes", at)
        r.integer(entry, "parameters", at)
        want_in, want_out = part_io(cfg, role)
        for key, want in (("inputs", want_in), ("outputs", want_out)):
            got = r.list_of(entry, key, at)
            if len(got) != len(want) or not all(_decl_is(g, w) for g, w in zip(got, want)):
                shown = got if len(json.dumps(got)) <= 300 else describe(got)
                raise r.fail(f"{at}.{key}", f"{shown}, the contract says {[s.to_dict() for s in want]}")
    prov = r.object(m, "provenance")
    # Typed as the runtime's check-bundle reads it (manifest.rs).
    if prov.get("source") == "init" and "seed" in prov:
        seed = prov["seed"]
        if type(seed) is not int or not 0 <= seed <= MAX_SEED:
            raise r.fail("provenance.seed", f"{describe(seed)}, expected an integer in 0..{MAX_SEED}")
    if prov.get("source") == "checkpoint" and "checkpoint" in prov and not isinstance(prov["checkpoint"], str):
        raise r.fail("provenance.checkpoint", f"{describe(prov['checkpoint'])}, expected a path")
    return Bundle(root=root, manifest=m, config=cfg, preprocessing=pre)


#: The fields of ``model`` the runtime reads (``ModelInfo``): required, unsigned integers.
_RUNTIME_MODEL_FIELDS = ("image_width", "image_height", "dim", "depth", "heads", "dim_head", "mlp_dim")


def check_files(bundle: Bundle) -> None:
    """Every listed file is a regular file inside the bundle, of the listed
    size (at most `PART_LIMIT`), with its hash, and declares the contract's I/O."""
    inside = bundle.root.resolve()
    for rel, entry in bundle.manifest["files"].items():
        path = bundle.path(rel)
        if not path.exists():
            raise BundleError(f"{path}: missing (listed in {MANIFEST})")
        target = path.resolve()
        if not target.is_relative_to(inside):
            raise BundleError(f"{path}: resolves to {target}, outside the bundle")
        data = files.read_bytes(path, PART_LIMIT, BundleError)
        if len(data) != entry["bytes"]:
            raise BundleError(f"{path}: {len(data)} bytes, the manifest's field 'bytes' says {entry['bytes']}")
        digest = hashlib.sha256(data).hexdigest()
        if digest != entry["sha256"]:
            raise BundleError(f"{path}: sha256 {digest} does not match the manifest's {entry['sha256']}")
        want_in = [TensorSpec(s["name"], tuple(s["shape"])) for s in entry["inputs"]]
        want_out = [TensorSpec(s["name"], tuple(s["shape"])) for s in entry["outputs"]]
        got_in, got_out = onnx_io(path, data)
        if got_in != want_in:
            raise BundleError(f"{path}: graph inputs {got_in} differ from the manifest's {want_in}")
        if got_out != want_out:
            raise BundleError(f"{path}: graph outputs {got_out} differ from the manifest's {want_out}")
