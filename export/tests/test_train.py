"""Training: the config, the recipe's terms, determinism, resume after a kill, DDP, export, bad input."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import TINY, run_cli, sha, tiny, weights
from statedrive_export import checkpoint, train, train_config
from statedrive_export.episode import EpisodeWriter, Measurement
from statedrive_export.errors import EpisodeError, TrainError
from statedrive_export.train_config import TrainConfig, TrainConfigError
from statedrive_export.world import COLUMNS, _write

pytestmark = pytest.mark.usefixtures("train_cache")


# --- the config --------------------------------------------------------------------


def test_the_default_config_is_the_papers_recipe():
    c = TrainConfig()
    assert (c.loss.lambda_controls, c.loss.kappa_ccm, c.loss.tau_stop) == (0.8, 0.1, 0.1)
    assert (c.loss.alpha_steer, c.loss.beta_throttle, c.loss.gamma_brake) == (0.5, 0.45, 0.05)
    assert (c.noise.sigma_controls, c.noise.sigma_speed) == (0.1, 1.0)
    assert (c.optim.lr, c.optim.batch_size, c.optim.epochs) == (1e-4, 64, 100)
    assert train_config.from_dict(c.to_dict()) == c


@pytest.mark.parametrize(
    ("text", "named"),
    [
        ("[loss]\nalpha = 0.5\n", "loss.alpha"),
        ("[optimizer]\nlr = 1\n", "optimizer"),
        ("[optim]\nlr = 0\n", "optim.lr"),
        ("[optim]\nbatch_size = 6.5\n", "optim.batch_size"),
        ("[data]\nformat = 'png'\n", "data.format"),
        ("[noise]\nclip = 1\n", "noise.clip"),
        ("[model]\ndim = 32\n", "dim"),
        ("seed = -1\n", "seed"),
        ("[ablation]\nno_ccm = 'yes'\n", "ablation.no_ccm"),
    ],
)
def test_a_bad_config_is_refused_naming_the_key(tmp_path, text, named):
    p = tmp_path / "c.toml"
    p.write_text(text)
    with pytest.raises(TrainConfigError, match=named.replace(".", r"\.")) as e:
        train_config.load(p)
    assert str(p) in str(e.value)


def test_a_file_of_another_kind_is_not_a_config(tmp_path):
    p = tmp_path / "manifest.json"
    p.write_text('{"format_version": 2}')
    with pytest.raises(TrainConfigError, match="not a TOML file"):
        train_config.load(p)


# --- the recipe's parts --------------------------------------------------------------


def test_noise_is_on_the_state_token_only_with_the_papers_sigmas_and_clipped(dataset):
    cfg = tiny()
    d = train.load_data(cfg, [dataset])
    rows = d.train
    clean = train.state_token(cfg, d, rows, 0, False, torch.device("cpu"))
    want = np.concatenate([d.samples.speed[rows, None], d.samples.previous[rows]], axis=1)
    np.testing.assert_allclose(clean.numpy(), want)
    noisy = train.state_token(cfg, d, rows, 0, True, torch.device("cpu"))
    assert not torch.equal(noisy, clean)
    assert (noisy[:, 0] >= 0).all() and (noisy[:, 1].abs() <= 1).all() and ((noisy[:, 2:] >= 0) & (noisy[:, 2:] <= 1)).all()
    # The same sample gets the same noise whatever batch it is in; another epoch draws anew.
    again = train.state_token(cfg, d, rows[::-1].copy(), 0, True, torch.device("cpu"))
    assert torch.equal(again.flip(0), noisy)
    assert not torch.equal(train.state_token(cfg, d, rows, 1, True, torch.device("cpu")), noisy)
    # sigma 1 m/s on the speed, 0.1 on the controls (the table, before clipping).
    table = train._table(cfg.seed, 0, 1, 200_000) * torch.tensor([1.0, 0.1, 0.1, 0.1])
    np.testing.assert_allclose(table.std(dim=0).numpy(), [1.0, 0.1, 0.1, 0.1], rtol=0.02)
    off = train.state_token(tiny("[ablation]\nno_noise = true"), d, rows, 0, True, torch.device("cpu"))
    assert torch.equal(off, clean)
    rand = train.state_token(tiny("[ablation]\nno_state_token = true"), d, rows, 0, True, torch.device("cpu"))
    assert not torch.equal(rand, clean) and rand.shape == clean.shape


def test_a_frame_that_must_stop_is_trained_toward_a_stop_intention_of_one(tmp_path):
    # One frame: the light's speed factor 0 (must stop), the others 1 (free).
    for e in range(2):
        w = EpisodeWriter(tmp_path / f"episode_{e:05d}", {"fps": 10.0, "compact": True})
        for _ in range(4):
            m = Measurement(0.0, 0.0, 1.0, 3.0, 2, 1.0, 1.0, 0.0)
            w.write(np.zeros((88, 200, 3), np.uint8), m, {"steer_noise": 0.0, "throttle_noise": 0.0, "brake_noise": 1.0})
    cfg = tiny()
    d = train.load_data(cfg, [tmp_path])
    np.testing.assert_array_equal(d.samples.stop[0], [1.0, 0.0, 0.0])
    agent = train.build(cfg.model, 0)
    rows = np.array([0])
    t, out = train.losses(cfg, agent, agent.ccm, d, rows, 0, False, torch.device("cpu"))
    want = (out["stop"][0] - torch.tensor([1.0, 0.0, 0.0])).abs().mean()
    np.testing.assert_allclose(float(t.stop.detach()), float(want.detach()), rtol=1e-5)


def test_the_loss_is_the_papers_weighted_sum(dataset):
    cfg = tiny()
    d = train.load_data(cfg, [dataset])
    agent = train.build(cfg.model, 0)
    rows = d.train[:8]
    t, out = train.losses(cfg, agent, agent.ccm, d, rows, 0, False, torch.device("cpu"))
    s = d.samples
    err = (out["controls"] - torch.from_numpy(s.controls[rows])).abs()
    np.testing.assert_allclose(float(t.controls), float((err @ torch.tensor([0.5, 0.45, 0.05])).sum()), rtol=1e-5)
    # The targets are the intentions the data holds (1 = stop: the bundle's
    # meaning, which the runtime's guard reads), not inverted again.
    stop = (out["stop"] - torch.from_numpy(s.stop[rows])).abs().mean(dim=1).sum()
    np.testing.assert_allclose(float(t.stop), float(stop), rtol=1e-5)
    x = torch.cat([out["controls"], torch.from_numpy(s.speed[rows, None])], dim=1)
    ccm = ((agent.ccm(x) - torch.from_numpy(s.next_speed[rows, None])).abs().squeeze(1) * torch.from_numpy(s.has_next[rows])).sum()
    np.testing.assert_allclose(float(t.ccm), float(ccm), rtol=1e-5)
    total = train._total(cfg, t, torch.tensor([t.n, t.n_ccm, t.n_stop]), 1)
    want = 0.8 * float(t.controls) / t.n + 0.1 * float(t.ccm) / t.n_ccm + 0.1 * float(t.stop) / t.n_stop
    np.testing.assert_allclose(float(total), want, rtol=1e-5)
    # Each sample's controls come from its command's branch alone.
    one = agent.forward_command(
        torch.from_numpy(s.images[rows[:1]]).permute(0, 3, 1, 2).float() / 255,
        train.state_token(cfg, d, rows[:1], 0, False, torch.device("cpu")),
        cfg.model.commands[d.branch[rows[0]]],
    )
    torch.testing.assert_close(one["controls"][0], out["controls"][0])


def test_the_bce_stop_form_is_the_cross_entropy_and_keeps_its_gradient_where_l1_loses_it(dataset):
    cfg = tiny('[loss]\nstop_form = "bce"')
    d = train.load_data(cfg, [dataset])
    agent = train.build(cfg.model, 0)
    rows = d.train[:8]
    t, out = train.losses(cfg, agent, agent.ccm, d, rows, 0, False, torch.device("cpu"))
    p, y = out["stop"].double(), torch.from_numpy(d.samples.stop[rows]).double()
    want = -(y * p.log() + (1 - y) * (1 - p).log()).mean(dim=1).sum()
    np.testing.assert_allclose(float(t.stop), float(want), rtol=1e-4)
    # A saturated "go" (logit -12) on a frame that must stop: L1's gradient
    # in the logit is p(1 - p), 6e-6; the cross-entropy's is p - y, about -1.
    z = torch.tensor([-12.0], requires_grad=True)
    (torch.sigmoid(z) - 1.0).abs().sum().backward()
    l1 = float(z.grad)
    z.grad = None
    torch.nn.functional.binary_cross_entropy(torch.sigmoid(z), torch.ones(1)).backward()
    assert abs(l1) < 1e-5 and float(z.grad) < -0.99
    with pytest.raises(train_config.TrainConfigError, match=r"loss\.stop_form"):
        tiny('[loss]\nstop_form = "l2"')


def test_the_stop_positive_weight_weighs_the_entries_that_say_stop(dataset):
    cfg = tiny("[loss]\nstop_positive_weight = 6.0")
    d = train.load_data(cfg, [dataset])
    agent = train.build(cfg.model, 0)
    rows = d.train[:16]
    t, out = train.losses(cfg, agent, agent.ccm, d, rows, 0, False, torch.device("cpu"))
    p, y = out["stop"].double(), torch.from_numpy(d.samples.stop[rows]).double()
    assert bool((y >= 0.5).any()), "the synthetic data should hold stops"
    want = ((p - y).abs() * (1 + 5 * (y >= 0.5))).mean(dim=1).sum()
    np.testing.assert_allclose(float(t.stop), float(want), rtol=1e-5)
    plain, _ = train.losses(tiny(), agent, agent.ccm, d, rows, 0, False, torch.device("cpu"))
    assert float(t.stop) > float(plain.stop)
    with pytest.raises(train_config.TrainConfigError, match=r"loss\.stop_positive_weight"):
        tiny("[loss]\nstop_positive_weight = 0.5")


def test_the_ccm_is_pretrained_against_the_constant_speed_baseline_and_frozen(dataset, tmp_path):
    cfg = tiny("[ccm]\nepochs = 30")
    d = train.load_data(cfg, [dataset])
    ccm, report = train.train_ccm(cfg, d, tmp_path / "ccm.pt", log=lambda m: None)
    assert report["set"] == "validation" and report["samples"] > 0
    assert math.isfinite(report["mae_mps"]) and report["constant_speed_mae_mps"] > 0
    assert not any(p.requires_grad for p in ccm.parameters())
    state, again = train.load_ccm(tmp_path / "ccm.pt", cfg)
    assert again == report and set(state) == set(ccm.state_dict())


# --- runs --------------------------------------------------------------------------


def test_a_run_writes_metrics_plot_tensorboard_and_checkpoints_and_is_deterministic(dataset, tmp_path):
    cfg = tiny()
    m = train.train(cfg, [dataset], tmp_path / "a", log=lambda m: None)
    train.train(cfg, [dataset], tmp_path / "b", log=lambda m: None)
    a, b = weights(tmp_path / "a" / "last.pt"), weights(tmp_path / "b" / "last.pt")
    assert all(torch.equal(a[k], b[k]) for k in a)
    rows = [json.loads(line) for line in (tmp_path / "a" / "metrics.jsonl").read_text().splitlines()]
    assert [r["epoch"] for r in rows] == [1, 2] and rows[-1] == json.loads(json.dumps(m))
    for key in (
        "loss",
        "loss_controls",
        "loss_ccm",
        "loss_stop",
        "val_mae_steer",
        "val_mae_throttle",
        "val_mae_brake",
        "val_stop_acc_traffic_light",
        "samples_per_s",
        "baseline_mae_steer",
    ):
        assert key in m, key
    assert (tmp_path / "a" / "curves.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert any((tmp_path / "a" / "tensorboard").iterdir())
    split = json.loads((tmp_path / "a" / "split.json").read_text())
    assert len(split["validation"]) == 1 and len(split["train"]) == 3
    assert (tmp_path / "a" / "best.pt").is_file() and (tmp_path / "a" / "ccm.pt").is_file()
    # The run refuses to overwrite itself.
    with pytest.raises(TrainError, match="--resume"):
        train.train(cfg, [dataset], tmp_path / "a", log=lambda m: None)


DRIVER = """
import os, signal, sys
from pathlib import Path
from statedrive_export import train
cfg = train.load_config(Path(sys.argv[1]))
def kill(step):
    if step == int(sys.argv[4]):
        os.kill(os.getpid(), signal.SIGKILL)
train.train(cfg, [Path(sys.argv[2])], Path(sys.argv[3]), on_step=kill)
"""


def _driver(tmp_path: Path) -> tuple[Path, Path]:
    (tmp_path / "driver.py").write_text(DRIVER)
    (tmp_path / "tiny.toml").write_text(TINY)
    return tmp_path / "driver.py", tmp_path / "tiny.toml"


def _env() -> dict[str, str]:
    return {**os.environ, "PYTHONPATH": str(Path(train.__file__).parent.parent)}


def test_a_killed_run_resumed_reaches_the_weights_of_an_uninterrupted_one(dataset, tmp_path):
    driver, config = _driver(tmp_path)
    train.train(tiny(), [dataset], tmp_path / "whole", log=lambda m: None)
    # 48 training samples, batch 8: 6 steps an epoch; killed in the second epoch.
    p = subprocess.run(
        [sys.executable, str(driver), str(config), str(dataset), str(tmp_path / "cut"), "9"], env=_env(), capture_output=True, text=True
    )
    assert p.returncode == -9, p.stderr
    assert torch.load(tmp_path / "cut" / "last.pt", weights_only=True)["train"]["epoch"] == 1
    r = run_cli("train", "--config", str(config), "--data", str(dataset), "--out", str(tmp_path / "cut"), "--resume")
    assert r.returncode == 0, r.stderr
    a, b = weights(tmp_path / "whole" / "last.pt"), weights(tmp_path / "cut" / "last.pt")
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert len((tmp_path / "cut" / "metrics.jsonl").read_text().splitlines()) == 2


def test_resume_refuses_another_config(dataset, tmp_path):
    train.train(tiny("[optim]\nepochs = 1"), [dataset], tmp_path / "r", log=lambda m: None)
    with pytest.raises(TrainError, match=r"key loss\.tau_stop differs"):
        train.train(tiny("[optim]\nepochs = 1\n[loss]\ntau_stop = 0.2"), [dataset], tmp_path / "r", resume=True, log=lambda m: None)


def test_a_fine_tune_starts_from_the_checkpoints_weights_and_names_it(dataset, tmp_path):
    train.train(tiny("[optim]\nepochs = 1"), [dataset], tmp_path / "base", log=lambda m: None)
    base = tmp_path / "base" / "best.pt"
    # At a learning rate of 1e-12 the fine-tune's weights are the checkpoint's, CCM included.
    train.train(tiny("[optim]\nepochs = 1\nlr = 1e-12"), [dataset], tmp_path / "ft", init=base, log=lambda m: None)
    a, b = weights(base), weights(tmp_path / "ft" / "last.pt")
    assert all(torch.allclose(a[k], b[k], atol=1e-8) for k in a)
    init = torch.load(tmp_path / "ft" / "last.pt", weights_only=True)["train"]["init"]
    assert init == {"checkpoint": "best.pt", "sha256": sha(base)}
    assert train.run_provenance(tmp_path / "ft" / "last.pt")["init"] == init
    assert not (tmp_path / "ft" / "ccm.pt").exists()  # the CCM came with the weights
    # The state's wiring may change (the same parameters); the run says so and the model has it.
    train.train(
        tiny('[optim]\nepochs = 1\nlr = 1e-12\n[model]\nstate_into = "stage2"'), [dataset], tmp_path / "s2", init=base, log=lambda m: None
    )
    s2 = torch.load(tmp_path / "s2" / "last.pt", weights_only=True)["train"]
    assert s2["init"]["model_changed"] == {"state_into": ["stage1", "stage2"]}
    assert s2["config"]["model"]["state_into"] == "stage2"
    # Another model is refused naming the key; so are --resume beside it and a file that is not a checkpoint.
    with pytest.raises(
        TrainError, match=r"--init: .*best\.pt has model\.mlp_dim = 128, this config's is 64 \(a fine-tune keeps the model\)"
    ):
        train.train(tiny("[model]\nmlp_dim = 64"), [dataset], tmp_path / "other", init=base, log=lambda m: None)
    with pytest.raises(TrainError, match="--init with --resume"):
        train.train(tiny("[optim]\nepochs = 1"), [dataset], tmp_path / "base", init=base, resume=True, log=lambda m: None)
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(TrainError, match=r"--init: .*junk\.pt"):
        train.train(tiny(), [dataset], tmp_path / "junk", init=tmp_path / "junk.pt", log=lambda m: None)


def _torchrun(*args: str) -> subprocess.CompletedProcess[str]:
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2", *args]
    return subprocess.run(cmd, env=_env(), capture_output=True, text=True, timeout=600)


def test_two_processes_reach_the_weights_of_one_and_a_killed_two_process_run_resumes(dataset, tmp_path):
    driver, config = _driver(tmp_path)
    train.train(tiny(), [dataset], tmp_path / "one", log=lambda m: None)
    cli = ["-m", "statedrive_export.cli"]
    r = _torchrun(*cli, "train", "--config", str(config), "--data", str(dataset), "--out", str(tmp_path / "two"), "--device", "cpu")
    assert r.returncode == 0, r.stderr[-3000:]
    one, two = weights(tmp_path / "one" / "last.pt"), weights(tmp_path / "two" / "last.pt")
    for k in one:
        torch.testing.assert_close(two[k], one[k], rtol=1e-4, atol=1e-5, msg=k)
    m1 = [json.loads(x) for x in (tmp_path / "one" / "metrics.jsonl").read_text().splitlines()]
    m2 = [json.loads(x) for x in (tmp_path / "two" / "metrics.jsonl").read_text().splitlines()]
    assert m1[-1]["val_samples"] == m2[-1]["val_samples"] == 16  # exact: no padded duplicates
    for key in ("val_mae", "loss", "loss_controls", "loss_ccm", "loss_stop"):
        assert abs(m1[-1][key] - m2[-1][key]) < 1e-4, key
    assert "2 processes" in r.stderr
    # 48 samples, global batch 8 as 2 x 4: 6 steps an epoch; both killed at step 8.
    r = _torchrun(str(driver), str(config), str(dataset), str(tmp_path / "cut"), "8")
    assert r.returncode != 0
    assert torch.load(tmp_path / "cut" / "last.pt", weights_only=True)["train"]["epoch"] == 1
    r = _torchrun(
        *cli, "train", "--config", str(config), "--data", str(dataset), "--out", str(tmp_path / "cut"), "--resume", "--device", "cpu"
    )
    assert r.returncode == 0, r.stderr[-3000:]
    cut = weights(tmp_path / "cut" / "last.pt")
    for k in two:
        torch.testing.assert_close(cut[k], two[k], rtol=1e-5, atol=1e-6, msg=k)


@pytest.mark.parametrize("switch", ["single_stage", "no_noise", "no_state_token", "no_stop_loss", "no_ccm"])
def test_each_ablation_trains(dataset, tmp_path, switch):
    cfg = tiny(f"[optim]\nepochs = 1\n[ablation]\n{switch} = true")
    m = train.train(cfg, [dataset], tmp_path / switch, log=lambda m: None)
    assert math.isfinite(m["loss"])
    saved = torch.load(tmp_path / switch / "last.pt", weights_only=True)
    assert saved["train"]["config"]["ablation"][switch] is True
    assert ("loss_stop" in m) == (switch not in ("single_stage", "no_stop_loss"))
    assert ("loss_ccm" in m) == (switch != "no_ccm")
    if switch == "single_stage":
        assert saved["config"]["stages"] == 1 and not any(k.startswith("branches.follow_lane.stage1") for k in saved["state_dict"])
        assert "val_stop_acc_vehicle" not in m


def test_corl2017_trains_with_the_stop_loss_off_and_says_so(tmp_path):
    rng = np.random.default_rng(0)
    files = []
    for k in range(3):
        t = np.zeros((20, len(COLUMNS)), np.float32)
        t[:, 0] = rng.uniform(-0.2, 0.2, 20)
        t[:, 1] = rng.uniform(0, 1, 20)
        t[:, 5:8] = t[:, 0:3]
        t[:, 10] = rng.uniform(0, 30, 20)
        t[:, 24] = 2 + np.arange(20) % 4
        files.append(tmp_path / f"data_{k:05d}.h5")
        _write(files[-1], rng.integers(0, 256, (20, 88, 200, 3), np.uint8), t)
    cfg = tiny("[data]\nformat = 'corl2017'\nvalidation = 0.34\n[optim]\nepochs = 1")
    with pytest.warns(UserWarning, match="no stop labels"):
        m = train.train(cfg, [tmp_path], tmp_path / "run", log=lambda m: None)
    assert "loss_stop" not in m and "val_stop_acc_vehicle" not in m and math.isfinite(m["val_mae"])


# --- bad input -----------------------------------------------------------------------


def test_a_non_finite_loss_stops_naming_the_step_and_leaves_the_last_checkpoint(dataset, tmp_path, monkeypatch):
    real = train.losses
    calls = {"n": 0}

    def poisoned(cfg, agent, *args):
        terms, out = real(cfg, agent, *args)
        if agent.training:
            calls["n"] += 1
            if calls["n"] == 8:
                terms.controls = terms.controls * float("nan")
        return terms, out

    monkeypatch.setattr(train, "losses", poisoned)
    out = tmp_path / "nan"
    before = {}

    def remember(step):
        if step == 7:  # the first step of epoch 2: epoch 1's checkpoint is written
            before["sha"] = sha(out / "last.pt")

    with pytest.raises(TrainError, match=r"step 8 \(epoch 2, batch 1 of rows .*\): the loss is not finite") as e:
        train.train(tiny(), [dataset], out, on_step=remember, log=lambda m: None)
    assert "last.pt" in str(e.value)
    assert sha(out / "last.pt") == before["sha"]
    saved = torch.load(out / "last.pt", weights_only=True)
    assert saved["train"]["epoch"] == 1 and saved["train"]["step"] == 6


def test_missing_and_corrupt_files_are_named_or_skipped_and_listed(dataset, tmp_path):
    (dataset / "episode_00001" / "measurements_00003.json").unlink()
    png = dataset / "episode_00002" / "CentralRGB_00005.png"
    png.write_bytes(png.read_bytes()[:40])
    with pytest.raises(EpisodeError, match="episode_00001"):
        train.load_data(tiny(), [dataset])
    cfg = tiny("[data]\nskip_bad = true")
    d = train.load_data(cfg, [dataset])
    assert len(d.provenance["skipped"]) == 2
    assert any("episode_00001" in s for s in d.provenance["skipped"]) and any("CentralRGB_00005" in s for s in d.provenance["skipped"])
    # Nothing trains on either episode.
    assert not np.isin(d.samples.episode[np.r_[d.train, d.val]], [1, 2]).any()


def test_an_hdf5_file_of_the_wrong_shape_is_refused(tmp_path):
    import h5py

    with h5py.File(tmp_path / "data_00000.h5", "w") as f:
        f["rgb"] = np.zeros((4, 88, 200), np.uint8)
        f["targets"] = np.zeros((4, 28), np.float32)
    with pytest.raises(EpisodeError, match=r"data_00000\.h5: 'rgb' is \(4, 88, 200\)"):
        train.load_data(tiny("[data]\nformat = 'corl2017'"), [tmp_path])


# --- export ----------------------------------------------------------------------------


def test_the_best_checkpoint_exports_a_bundle_that_verifies_and_names_its_training(dataset, tmp_path):
    train.train(tiny("[optim]\nepochs = 1"), [dataset], tmp_path / "run", log=lambda m: None)
    best = tmp_path / "run" / "best.pt"
    r = run_cli("export", "--checkpoint", str(best), "--out", str(tmp_path / "bundle"))
    assert r.returncode == 0, r.stderr
    assert run_cli("verify", str(tmp_path / "bundle")).returncode == 0
    prov = json.loads((tmp_path / "bundle" / "manifest.json").read_text())["provenance"]
    assert prov["checkpoint_sha256"] == sha(best)
    assert prov["training"]["config"]["optim"]["batch_size"] == 8
    # Names and hashes, no machine's paths.
    assert prov["checkpoint"] == "best.pt"
    data = prov["training"]["data"]
    assert data["paths"] == [dataset.name]
    assert len(data["labels_sha256"]) == 64 and len(data["images_sha256"]) == 64
    assert data["collection"]["episodes"] == 4
    assert str(tmp_path) not in json.dumps(prov)
    assert checkpoint.load(best) is not None


def test_a_single_stage_model_exports_a_bundle_in_the_same_contract(dataset, tmp_path):
    from statedrive_export.bundle import load_manifest
    from statedrive_export.oracle import Oracle

    train.train(tiny("[optim]\nepochs = 1\n[ablation]\nsingle_stage = true"), [dataset], tmp_path / "run", log=lambda m: None)
    r = run_cli("export", "--checkpoint", str(tmp_path / "run" / "last.pt"), "--out", str(tmp_path / "bundle"))
    assert r.returncode == 0, r.stderr
    assert run_cli("verify", str(tmp_path / "bundle")).returncode == 0
    b = load_manifest(tmp_path / "bundle")
    assert b.config.stages == 1
    agent = checkpoint.load(tmp_path / "run" / "last.pt")
    rng = np.random.default_rng(0)
    image = rng.uniform(0, 1, (1, 3, 88, 200)).astype(np.float32)
    state = np.array([[4.0, 0.1, 0.3, 0.0]], np.float32)
    out = Oracle(b).run(image[0], state[0], "left")
    with torch.no_grad():
        want = agent.forward_command(torch.from_numpy(image), torch.from_numpy(state), "left")
    np.testing.assert_allclose([out["steer"], out["throttle"], out["brake"]], want["controls"][0].numpy(), atol=1e-5)
    assert out["stop"] == [0.0, 0.0, 0.0]
