"""A bundle's weights back into a checkpoint (`import-bundle`): exact, checked, refused when not the exporter's."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import onnx
import pytest
import torch
from statedrive_export import checkpoint
from statedrive_export.bundle import sha256_file
from statedrive_export.errors import BundleError
from statedrive_export.weights import agent_from_bundle


def test_the_rebuilt_model_holds_every_weight_of_the_exported_one(bundle_dir, agent):
    rebuilt, _bundle, diffs = agent_from_bundle(bundle_dir)
    ours, theirs = rebuilt.state_dict(), agent.state_dict()
    assert ours.keys() == theirs.keys()
    for name, value in theirs.items():
        assert torch.equal(ours[name], value), name
    assert len(diffs) == 10 and max(diffs.values()) <= 1e-5


def test_a_bundle_with_the_state_into_stage2_is_rebuilt_exactly(tmp_path):
    from statedrive_export.bundle import write_bundle
    from statedrive_export.config import ModelConfig
    from statedrive_export.model import build

    agent = build(ModelConfig(state_into="stage2"), 5)
    write_bundle(agent, tmp_path / "b", {"source": "init", "seed": 5})
    rebuilt, bundle, diffs = agent_from_bundle(tmp_path / "b")
    assert bundle.config.state_into == "stage2" and rebuilt.cfg.state_into == "stage2"
    for name, value in agent.state_dict().items():
        assert torch.equal(rebuilt.state_dict()[name], value), name
    assert max(diffs.values()) <= 1e-5


def test_import_then_export_gives_the_same_parts_byte_for_byte(bundle_dir, tmp_path):
    ckpt = tmp_path / "imported.pt"
    cli = [sys.executable, "-m", "statedrive_export.cli"]
    r = subprocess.run([*cli, "import-bundle", "--bundle", str(bundle_dir), "--out", str(ckpt)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert "10 parts" in r.stdout
    out = tmp_path / "again"
    r = subprocess.run([*cli, "export", "--checkpoint", str(ckpt), "--out", str(out)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    a = json.loads((bundle_dir / "manifest.json").read_text())["files"]
    b = json.loads((out / "manifest.json").read_text())["files"]
    assert {k: v["sha256"] for k, v in a.items()} == {k: v["sha256"] for k, v in b.items()}
    extra = checkpoint.read(ckpt)["extra"]["imported_from_bundle"]
    assert extra["manifest_sha256"] == sha256_file(bundle_dir / "manifest.json")


def _rehash(root: Path, rel: str) -> None:
    m = json.loads((root / "manifest.json").read_text())
    m["files"][rel]["sha256"] = sha256_file(root / rel)
    m["files"][rel]["bytes"] = (root / rel).stat().st_size
    (root / "manifest.json").write_text(json.dumps(m, indent=2))


def test_a_part_whose_graph_is_not_the_exporters_is_refused_with_its_name(bundle_dir, tmp_path):
    root = tmp_path / "b"
    shutil.copytree(bundle_dir, root)
    rel = "left/stage2.onnx"
    model = onnx.load(str(root / rel))
    # The same outputs through one more node: a valid graph, not the exporter's.
    last = next(n for n in model.graph.node if "controls" in n.output)
    last.output[list(last.output).index("controls")] = "controls_raw"
    model.graph.node.append(onnx.helper.make_node("Identity", ["controls_raw"], ["controls"]))
    onnx.save(model, str(root / rel))
    _rehash(root, rel)
    with pytest.raises(BundleError, match=r"left/stage2\.onnx: its graph is not the exporter's"):
        agent_from_bundle(root)


def test_a_bundle_with_a_changed_part_is_refused_before_any_work(bundle_dir, tmp_path):
    root = tmp_path / "b"
    shutil.copytree(bundle_dir, root)
    with open(root / "ccm.onnx", "ab") as f:
        f.write(b"\0")
    with pytest.raises(BundleError, match="ccm.onnx"):
        agent_from_bundle(root)
