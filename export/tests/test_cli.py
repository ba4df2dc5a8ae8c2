"""``statedrive-export`` end to end, as a user runs it."""

from __future__ import annotations

import json

from conftest import run_cli


def test_init_verify_reference(tmp_path, episode_dir):
    out = tmp_path / "bundle"
    r = run_cli("init", "--seed", "5", "--out", str(out), "--save-checkpoint", str(tmp_path / "w.pt"))
    assert r.returncode == 0, r.stderr
    r = run_cli("verify", str(out))
    assert r.returncode == 0, r.stderr
    assert "hashes ok" in r.stdout and "init seed 5" in r.stdout
    r = run_cli(
        "reference",
        "--bundle",
        str(out),
        "--image",
        str(episode_dir / "CentralRGB_00010.png"),
        "--command",
        "right",
        "--state",
        "5.0,0.1,0.4,0.0",
    )
    assert r.returncode == 0, r.stderr
    ref = json.loads(r.stdout)
    assert len(ref["stop"]) == 3 and len(ref["attention1"]) == 72 and len(ref["attention2"]) == 72
    assert {"steer", "throttle", "brake"} <= set(ref) and ref["code"] == 4
    assert len(ref["features"]) == 72 * 64 and len(ref["seq"]) == 73 * 64


def test_export_from_checkpoint_and_verify_against_it(tmp_path):
    ckpt = tmp_path / "w.pt"
    assert run_cli("init", "--seed", "2", "--out", str(tmp_path / "a"), "--save-checkpoint", str(ckpt)).returncode == 0
    r = run_cli("export", "--checkpoint", str(ckpt), "--out", str(tmp_path / "b"))
    assert r.returncode == 0, r.stderr
    r = run_cli("verify", "--json", str(tmp_path / "b"))
    assert r.returncode == 0, r.stderr
    assert "not given (--checkpoint FILE)" in json.loads(r.stdout)["torch_reference"]
    r = run_cli("verify", "--json", str(tmp_path / "b"), "--checkpoint", str(ckpt))
    assert r.returncode == 0, r.stderr
    report = json.loads(r.stdout)
    assert report["torch_reference"].startswith("checkpoint ") and max(report["max_abs_diff"].values()) <= 1e-5
    a = json.loads((tmp_path / "a" / "manifest.json").read_text())["files"]
    b = json.loads((tmp_path / "b" / "manifest.json").read_text())["files"]
    assert {k: v["sha256"] for k, v in a.items()} == {k: v["sha256"] for k, v in b.items()}


def test_bad_input_exits_non_zero_with_a_named_error(tmp_path, bundle_dir, episode_dir):
    image = str(episode_dir / "CentralRGB_00000.png")
    r = run_cli("reference", "--bundle", str(bundle_dir), "--image", image, "--command", "u_turn", "--state", "1,0,0,0")
    assert r.returncode == 1 and "unknown command 'u_turn'" in r.stderr
    r = run_cli("reference", "--bundle", str(bundle_dir), "--image", image, "--command", "left", "--state", "1,0,0")
    assert r.returncode == 2 and "argument --state: needs 4" in r.stderr
    r = run_cli("reference", "--bundle", str(bundle_dir), "--image", str(tmp_path / "nope.png"), "--command", "left", "--state", "1,0,0,0")
    assert r.returncode == 1 and "nope.png" in r.stderr
    (tmp_path / "junk.pt").write_bytes(b"junk")
    r = run_cli("export", "--checkpoint", str(tmp_path / "junk.pt"), "--out", str(tmp_path / "x"))
    assert r.returncode == 1 and "junk.pt" in r.stderr and not (tmp_path / "x").exists()
    r = run_cli("verify", str(tmp_path))
    assert r.returncode == 1 and "manifest.json: missing" in r.stderr
    r = run_cli("synth", "--out", str(episode_dir), "--frames", "3")
    assert r.returncode == 1 and "exists" in r.stderr
    assert "Traceback" not in r.stderr


def test_synth_writes_a_readable_episode(tmp_path):
    r = run_cli("synth", "--out", str(tmp_path / "ep"), "--frames", "12", "--seed", "1")
    assert r.returncode == 0, r.stderr
    from statedrive_export.episode import Episode

    assert len(Episode(tmp_path / "ep")) == 12


def test_bench_samples_threads_and_the_onnxruntime_profile(bundle_dir):
    r = run_cli("bench", "--bundle", str(bundle_dir), "--frames", "3", "--warmup", "1", "--threads", "2")
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["threads"] == 2 and len(out["samples"]["pipeline"]) == 3
    r = run_cli("bench", "--bundle", str(bundle_dir), "--frames", "3", "--warmup", "1", "--profile", "--top", "4")
    assert r.returncode == 0, r.stderr
    parts = [line for line in r.stdout.splitlines() if line.startswith("== ")]
    assert [p.split(":")[0] for p in parts] == ["== backbone.onnx", "== follow_lane/stage1.onnx", "== follow_lane/stage2.onnx"]
    rows = [line.split() for line in r.stdout.splitlines() if line.strip() and line.strip()[0].isdigit()]
    assert len(rows) == 12 and all(float(row[0]) >= 0 for row in rows)
    assert "Conv" in {row[2] for row in rows}
    r = run_cli("bench", "--bundle", str(bundle_dir), "--profile", "--command", "reverse")
    assert r.returncode != 0 and "reverse" in r.stderr
