"""The bundle: layout, manifest, parity of onnxruntime with torch, bad input."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from statedrive_export import bundle as bundle_mod
from statedrive_export import checkpoint
from statedrive_export.bundle import FORMAT_VERSION, check_files, load_manifest, parts, sample_inputs, sha256_file, write_bundle
from statedrive_export.config import COMMAND_NAMES, ModelConfig
from statedrive_export.errors import BundleError, CheckpointError
from statedrive_export.model import build
from statedrive_export.oracle import Oracle
from statedrive_export.preprocess import Preprocessing
from statedrive_export.verify import verify

EXPECTED_FILES = {"backbone.onnx", "ccm.onnx"} | {f"{c}/stage{i}.onnx" for c in COMMAND_NAMES for i in (1, 2)}


def copy(bundle_dir: Path, tmp_path: Path) -> Path:
    dst = tmp_path / "copy"
    shutil.copytree(bundle_dir, dst)
    return dst


def test_layout_and_manifest(bundle_dir):
    on_disk = {str(p.relative_to(bundle_dir)) for p in bundle_dir.rglob("*.onnx")}
    assert on_disk == EXPECTED_FILES
    m = json.loads((bundle_dir / "manifest.json").read_text())
    assert m["format"] == "statedrive-bundle" and m["format_version"] == FORMAT_VERSION
    assert m["opset"] == 18
    assert m["state"]["order"] == ["speed", "steer", "throttle", "brake"] and m["state"]["units"][0] == "m/s"
    assert [(c["name"], c["code"]) for c in m["commands"]] == [("follow_lane", 2), ("left", 3), ("right", 4), ("straight", 5)]
    assert m["preprocessing"]["crop_box"] == [0, 90, 800, 485]
    assert m["preprocessing"]["resize"] == {"method": "area", "width": 200, "height": 88}
    assert m["provenance"]["source"] == "init" and m["provenance"]["seed"] == 7
    assert m["model"]["depth"] == 4 and m["model"]["heads"] == 3
    for rel, entry in m["files"].items():
        assert entry["sha256"] == sha256_file(bundle_dir / rel)
    s1 = m["files"]["left/stage1.onnx"]
    assert s1["inputs"] == [
        {"name": "features", "shape": [1, 72, 64], "dtype": "float32"},
        {"name": "state", "shape": [1, 4], "dtype": "float32"},
    ]
    assert [o["name"] for o in s1["outputs"]] == ["seq", "stop", "attention"]
    assert m["files"]["backbone.onnx"]["inputs"][0]["shape"] == [1, 3, 88, 200]
    assert m["files"]["ccm.onnx"]["outputs"] == [{"name": "next_speed", "shape": [1, 1], "dtype": "float32"}]


def test_manifest_round_trip(bundle_dir):
    b = load_manifest(bundle_dir)
    assert b.config == ModelConfig()
    assert b.preprocessing == Preprocessing()
    assert Preprocessing.from_dict(b.preprocessing.to_dict()) == b.preprocessing
    check_files(b)


def test_onnxruntime_matches_torch_on_every_output_of_every_part(agent, bundle_dir):
    oracle = Oracle(load_manifest(bundle_dir))
    for rel, role, command in parts(agent.cfg):
        module = bundle_mod.part_module(agent, role, command)
        for seed in range(3):
            inputs = sample_inputs(agent.cfg, role, seed=seed)
            with torch.no_grad():
                ref = module(*(torch.from_numpy(v) for v in inputs.values()))
            ref = ref if isinstance(ref, tuple) else (ref,)
            got = oracle.run_part(rel, inputs)
            assert len(got) == len(ref)
            for (name, g), r in zip(got.items(), ref):
                diff = float(np.max(np.abs(g - r.numpy())))
                assert diff <= 1e-5, f"{rel}:{name} differs by {diff}"


@pytest.mark.parametrize("command", COMMAND_NAMES)
def test_chained_pipeline_matches_torch_on_a_real_frame(agent, bundle_dir, episode_dir, command):
    from statedrive_export.episode import Episode

    ep = Episode(episode_dir)
    b = load_manifest(bundle_dir)
    image = ep.model_input(200, b.preprocessing)
    state = [4.2, 0.1, 0.3, 0.0]
    out = Oracle(b).run(image, state, command)
    with torch.no_grad():
        ref = agent.forward_command(torch.from_numpy(image)[None], torch.tensor([state]), command)
    assert np.max(np.abs(np.array(out["stop"]) - ref["stop"][0].numpy())) <= 1e-5
    controls = np.array([out["steer"], out["throttle"], out["brake"]])
    assert np.max(np.abs(controls - ref["controls"][0].numpy())) <= 1e-5
    for key in ("attention1", "attention2"):
        a = np.array(out[key])
        assert a.shape == (72,) and abs(a.sum() - 1) < 1e-5 and (a >= 0).all()
        assert np.max(np.abs(a - ref[key][0].numpy())) <= 1e-5


def test_same_seed_gives_identical_files(tmp_path, bundle_dir):
    again = tmp_path / "again"
    write_bundle(build(ModelConfig(), 7), again, {"source": "init", "seed": 7})
    a = json.loads((bundle_dir / "manifest.json").read_text())["files"]
    b = json.loads((again / "manifest.json").read_text())["files"]
    assert {k: v["sha256"] for k, v in a.items()} == {k: v["sha256"] for k, v in b.items()}


def test_verify_reports_torch_parity(bundle_dir):
    report = verify(bundle_dir)
    assert report["hashes"] == "ok" and report["torch_reference"] == "init seed 7"
    assert set(report["max_abs_diff"]) == EXPECTED_FILES
    assert max(report["max_abs_diff"].values()) <= 1e-5


def test_tampered_file_is_refused_naming_it(bundle_dir, tmp_path):
    b = copy(bundle_dir, tmp_path)
    path = b / "left" / "stage2.onnx"
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(data))
    with pytest.raises(BundleError, match=r"left/stage2\.onnx: sha256"):
        verify(b)


def test_missing_file_is_refused_naming_it(bundle_dir, tmp_path):
    b = copy(bundle_dir, tmp_path)
    (b / "ccm.onnx").unlink()
    with pytest.raises(BundleError, match=r"ccm\.onnx: missing"):
        verify(b)


@pytest.mark.parametrize(
    "edit, message",
    [
        (lambda m: m.update(format_version=99), "format_version"),
        (lambda m: m.pop("provenance"), "provenance"),
        (lambda m: m["model"].update(depht=4), "unknown field"),
        (
            lambda m: m["files"]["backbone.onnx"]["inputs"][0].update(shape=[1, 3, 88, 201]),
            r'files\["backbone.onnx"\]\.inputs: .*the contract says',
        ),
        (lambda m: m["files"].pop("right/stage1.onnx"), "lacks"),
        (lambda m: m["files"]["ccm.onnx"].update(sha256="xyz"), "sha256"),
        (lambda m: m["commands"][1].update(code=9), "code 9"),
    ],
)
def test_bad_manifest_is_refused_naming_the_field(bundle_dir, tmp_path, edit, message):
    b = copy(bundle_dir, tmp_path)
    m = json.loads((b / "manifest.json").read_text())
    edit(m)
    (b / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(BundleError, match=message):
        load_manifest(b)


def test_manifest_not_json_is_refused(bundle_dir, tmp_path):
    b = copy(bundle_dir, tmp_path)
    (b / "manifest.json").write_text("{ not json")
    with pytest.raises(BundleError, match="manifest.json: not valid JSON"):
        load_manifest(b)


def test_failed_export_leaves_the_good_bundle_in_place(bundle_dir, tmp_path, monkeypatch):
    b = copy(bundle_dir, tmp_path)
    before = {p: p.read_bytes() for p in b.rglob("*") if p.is_file()}
    calls = {"n": 0}
    real = bundle_mod._export_part

    def flaky(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 4:
            raise RuntimeError("disk full")
        return real(*args, **kwargs)

    monkeypatch.setattr(bundle_mod, "_export_part", flaky)
    with pytest.raises(RuntimeError, match="disk full"):
        write_bundle(build(ModelConfig(), 8), b, {"source": "init", "seed": 8})
    after = {p: p.read_bytes() for p in b.rglob("*") if p.is_file()}
    assert after == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["copy"]  # no temporary folder left


def test_refuses_to_replace_a_folder_that_is_not_a_bundle(tmp_path):
    precious = tmp_path / "home"
    precious.mkdir()
    (precious / "notes.txt").write_text("keep me")
    with pytest.raises(BundleError, match="not a bundle"):
        write_bundle(build(ModelConfig(), 1), precious, {"source": "init", "seed": 1})
    assert (precious / "notes.txt").read_text() == "keep me"


def test_checkpoint_round_trip_and_export(tmp_path, agent):
    ckpt = tmp_path / "model.pt"
    checkpoint.save(agent, ckpt)
    loaded = checkpoint.load(ckpt)
    assert all(torch.equal(loaded.state_dict()[k], v) for k, v in agent.state_dict().items())


def test_checkpoint_with_a_wrong_tensor_names_it(tmp_path, agent):
    state = agent.state_dict()
    state["branches.left.stage1.projection.weight"] = torch.zeros(64, 63)
    ckpt = tmp_path / "bad.pt"
    torch.save({"format": "statedrive-checkpoint", "version": 1, "config": agent.cfg.to_dict(), "state_dict": state}, ckpt)
    with pytest.raises(CheckpointError, match=r"bad\.pt: tensor 'branches\.left\.stage1\.projection\.weight' has shape \[64, 63\]"):
        checkpoint.load(ckpt)
    del state["branches.left.stage1.projection.weight"]
    torch.save(state, ckpt)
    with pytest.raises(CheckpointError, match="missing .*branches.left.stage1.projection.weight"):
        checkpoint.load(ckpt)
    ckpt.write_bytes(b"garbage")
    with pytest.raises(CheckpointError, match="not a readable torch checkpoint"):
        checkpoint.load(ckpt)


REFERENCE = Path(__file__).resolve().parents[2] / "runtime" / "reference"


def test_the_shipped_reference_bundle_verifies():
    """The committed model (runtime/reference): hashes, names, shapes and
    finite onnxruntime outputs; its provenance names a training checkpoint
    by name and hash (the checkpoint is not shipped, so torch is not run)."""
    report = verify(REFERENCE)
    assert report["hashes"] == "ok" and set(report["outputs"]) == EXPECTED_FILES
    assert report["torch_reference"].startswith("checkpoint ") and "not given" in report["torch_reference"]
    prov = load_manifest(REFERENCE).manifest["provenance"]
    assert prov["source"] == "checkpoint" and len(prov["checkpoint_sha256"]) == 64
