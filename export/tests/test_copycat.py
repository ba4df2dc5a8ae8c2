"""The remedies for copying the previous controls, the training's compute settings, the
closed-loop evaluation's figures and the state-token diagnosis: each switch does what it
says, off by default, deterministic, resumable."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import episode, tiny, weights
from statedrive_export import diagnose, drive_eval, train, train_bench, train_config
from statedrive_export.errors import TrainError
from statedrive_export.train_config import TrainConfig, TrainConfigError

pytestmark = pytest.mark.usefixtures("train_cache")


def test_every_remedy_is_off_by_default_and_the_drive_evaluation_never_runs():
    c = TrainConfig()
    assert (c.copycat.previous_dropout, c.copycat.keyframe_weight, c.copycat.stationary_keep, c.copycat.speed_head) == (0.0, 0.0, 1.0, 0.0)
    assert c.copycat.speed_swap == 0.0
    assert c.drive.every == 0 and c.drive.select == "val_mae"
    assert (c.compute.autocast, c.compute.channels_last, c.compute.compile, c.compute.fused_optimizer) == ("none", False, False, False)
    assert train_config.from_dict(c.to_dict()) == c


@pytest.mark.parametrize(
    ("text", "named"),
    [
        ("[copycat]\nprevious_dropout = 1.5\n", "copycat.previous_dropout"),
        ("[copycat]\nstationary_keep = 0\n", "copycat.stationary_keep"),
        ("[copycat]\nkeyframe_weight = -1\n", "copycat.keyframe_weight"),
        ("[drive]\nepisodes = 'a b'\n", "drive.episodes"),
        ("[drive]\nselect = 'best'\n", "drive.select"),
        ("[drive]\ntime_limit = 0\n", "drive.time_limit"),
        ("[compute]\nautocast = 'fp16'\n", "compute.autocast"),
        ("[compute]\nthreads = -1\n", "compute.threads"),
    ],
)
def test_a_bad_remedy_or_setting_is_refused_naming_the_key(tmp_path, text, named):
    p = tmp_path / "c.toml"
    p.write_text(text)
    with pytest.raises(TrainConfigError, match=named.replace(".", r"\.")):
        train_config.load(p)


def test_previous_dropout_zeroes_that_share_of_previous_controls_and_keeps_the_speed(dataset):
    cfg = tiny("[copycat]\nprevious_dropout = 0.5\n[ablation]\nno_noise = true")
    d = train.load_data(cfg, [dataset])
    rows = d.train
    clean = train.state_token(tiny("[ablation]\nno_noise = true"), d, rows, 0, True, torch.device("cpu"))
    got = train.state_token(cfg, d, rows, 0, True, torch.device("cpu"))
    assert torch.equal(got[:, 0], clean[:, 0])
    dropped = (got[:, 1:] == 0).all(dim=1) & ~(clean[:, 1:] == 0).all(dim=1)
    assert 0.25 < float(dropped.float().mean()) < 0.75
    kept = ~(got[:, 1:] == 0).all(dim=1)
    assert torch.equal(got[kept], clean[kept])
    # The same per (seed, epoch); another epoch draws anew; validation never drops.
    assert torch.equal(got, train.state_token(cfg, d, rows, 0, True, torch.device("cpu")))
    assert not torch.equal(got, train.state_token(cfg, d, rows, 1, True, torch.device("cpu")))
    assert torch.equal(train.state_token(cfg, d, rows, 0, False, torch.device("cpu")), clean)


def test_speed_swap_gives_that_share_of_samples_another_samples_speed(dataset):
    cfg = tiny("[copycat]\nspeed_swap = 0.5\n[ablation]\nno_noise = true")
    d = train.load_data(cfg, [dataset])
    rows = d.train
    clean = train.state_token(tiny("[ablation]\nno_noise = true"), d, rows, 0, True, torch.device("cpu"))
    got = train.state_token(cfg, d, rows, 0, True, torch.device("cpu"))
    # The previous controls stay; some speeds change, each to a speed the data holds.
    assert torch.equal(got[:, 1:], clean[:, 1:])
    changed = got[:, 0] != clean[:, 0]
    assert 0.15 < float(changed.float().mean()) < 0.75
    speeds = d.samples.speed.astype(np.float32)
    assert all(np.abs(speeds - float(v)).min() < 1e-6 for v in got[changed, 0])
    # The same per (seed, epoch); another epoch draws anew; validation never swaps.
    assert torch.equal(got, train.state_token(cfg, d, rows, 0, True, torch.device("cpu")))
    assert not torch.equal(got, train.state_token(cfg, d, rows, 1, True, torch.device("cpu")))
    assert torch.equal(train.state_token(cfg, d, rows, 0, False, torch.device("cpu")), clean)


def test_keyframes_weigh_the_frames_where_the_expert_changes_its_controls(dataset):
    cfg = tiny("[copycat]\nkeyframe_weight = 5.0")
    d = train.load_data(cfg, [dataset])
    s = d.samples
    assert abs(float(d.weight[d.train].mean()) - 1.0) < 1e-5
    change = np.zeros(len(s))
    same = s.episode[1:] == s.episode[:-1]
    change[1:] = np.where(same, np.abs(s.controls[1:] - s.controls[:-1]).sum(axis=1), 0.0)
    order = np.argsort(change)
    assert d.weight[order[-1]] > d.weight[order[0]]
    assert np.allclose(d.weight[change == 0], d.weight[change == 0][0])
    # Off, every weight is 1 and the loss is the paper's.
    assert np.all(train.load_data(tiny(), [dataset]).weight == 1.0)


def test_stationary_balancing_leaves_out_that_share_of_held_still_frames(tmp_path):
    root = tmp_path / "data"
    for e in range(4):
        episode(root / f"episode_{e:05d}", 40, e)
    full = train.load_data(tiny(), [root])
    s = full.samples
    held = (s.speed[full.train] < 0.1) & (s.controls[full.train, 2] > 0)
    assert held.sum() > 5, "the fixture holds still frames"
    cut = train.load_data(tiny("[copycat]\nstationary_keep = 0.2"), [root])
    assert cut.provenance["stationary_left_out"] == len(full.train) - len(cut.train)
    assert 0 < len(full.train) - len(cut.train) <= int(held.sum())
    left = np.setdiff1d(full.train, cut.train)
    assert np.all(s.speed[left] < 0.1) and np.all(s.controls[left, 2] > 0)


class _Stop(Exception):
    pass


def _stop_at(step: int):
    def hook(k: int) -> None:
        if k == step:
            raise _Stop

    return hook


def test_the_speed_head_trains_is_kept_apart_from_the_agent_and_resumes(dataset, tmp_path):
    cfg = tiny("[copycat]\nspeed_head = 0.5")
    m = train.train(cfg, [dataset], tmp_path / "whole", log=lambda m: None)
    assert m["loss_speed"] > 0
    payload = torch.load(tmp_path / "whole" / "last.pt", weights_only=True)
    head = payload["train"]["speed_head"]
    assert head is not None
    assert not any(k.startswith("speed") for k in payload["state_dict"])
    # Stopped in the second epoch and resumed: the same agent and head.
    with pytest.raises(_Stop):
        train.train(cfg, [dataset], tmp_path / "cut", on_step=_stop_at(9), log=lambda m: None)
    train.train(cfg, [dataset], tmp_path / "cut", resume=True, log=lambda m: None)
    again = torch.load(tmp_path / "cut" / "last.pt", weights_only=True)
    assert all(torch.equal(payload["state_dict"][k], again["state_dict"][k]) for k in payload["state_dict"])
    assert all(torch.equal(head[k], again["train"]["speed_head"][k]) for k in head)
    # The bundle exports from it as from any run.
    from conftest import run_cli

    r = run_cli("export", "--checkpoint", str(tmp_path / "whole" / "best.pt"), "--out", str(tmp_path / "b"))
    assert r.returncode == 0, r.stderr


def test_the_remedies_together_train_deterministically(dataset, tmp_path):
    extra = "[copycat]\nprevious_dropout = 0.3\nkeyframe_weight = 2.0\nstationary_keep = 0.5\nspeed_head = 0.1"
    train.train(tiny(extra), [dataset], tmp_path / "a", log=lambda m: None)
    train.train(tiny(extra), [dataset], tmp_path / "b", log=lambda m: None)
    a, b = weights(tmp_path / "a" / "last.pt"), weights(tmp_path / "b" / "last.pt")
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_channels_last_and_the_fused_optimizer_keep_the_weights_within_rounding(dataset, tmp_path):
    train.train(tiny(), [dataset], tmp_path / "a", log=lambda m: None)
    train.train(tiny("[compute]\nchannels_last = true\nfused_optimizer = true"), [dataset], tmp_path / "b", log=lambda m: None)
    a, b = weights(tmp_path / "a" / "last.pt"), weights(tmp_path / "b" / "last.pt")
    for k in a:
        torch.testing.assert_close(b[k], a[k], rtol=1e-3, atol=1e-4, msg=k)


def test_a_resume_may_change_the_threads_but_not_the_numerics(dataset, tmp_path):
    train.train(tiny("[optim]\nepochs = 1"), [dataset], tmp_path / "r", log=lambda m: None)
    cfg = tiny("[optim]\nepochs = 1\n[compute]\nthreads = 1")
    train.train(cfg, [dataset], tmp_path / "r", resume=True, log=lambda m: None)
    with pytest.raises(TrainError, match="compute.autocast"):
        train.train(tiny("[optim]\nepochs = 1\n[compute]\nautocast = 'bf16'"), [dataset], tmp_path / "r", resume=True, log=lambda m: None)


# --- checkpoints chosen by driving ---------------------------------------------------


def _score(folder: Path, name: str, outcome: str, completion: float, inertia: bool, mae: list[float]) -> None:
    p = folder / name
    p.mkdir(parents=True)
    score = {
        "outcome": outcome,
        "completion": completion,
        "inertia": inertia,
        "red_lights": 1,
        "shadow": {"ticks": 10, "mae": mae, "stop_mae": [0, 0, 0], "diverged_at_s": None},
    }
    (p / "score.json").write_text(json.dumps({"score": score}))


def test_the_driving_figures_count_success_as_full_completion(tmp_path):
    _score(tmp_path, "a", "success", 1.0, False, [0.1, 0.2, 0.3])
    _score(tmp_path, "b", "timeout", 0.25, True, [0.3, 0.4, 0.5])
    got = drive_eval.summarise(tmp_path)
    assert got["drive_episodes"] == 2 and got["drive_success"] == 0.5
    assert got["drive_completion"] == pytest.approx(0.625)
    assert got["drive_inertia"] == 0.5 and got["drive_red_lights"] == 2
    assert got["drive_online_mae_throttle"] == pytest.approx(0.3)
    with pytest.raises(TrainError, match="drove no episode"):
        drive_eval.summarise(tmp_path / "none")


def test_the_best_checkpoint_by_driving_is_the_most_complete_ties_by_mae():
    cfg = tiny("[drive]\nevery = 1\nselect = 'driving'")
    a = train.selection(cfg, {"val_mae": 0.2, "loss_controls": 0, "drive_completion": 0.5})
    b = train.selection(cfg, {"val_mae": 0.1, "loss_controls": 0, "drive_completion": 0.5})
    c = train.selection(cfg, {"val_mae": 0.3, "loss_controls": 0, "drive_completion": 0.9})
    assert c < b < a
    assert train.selection(cfg, {"val_mae": 0.01, "loss_controls": 0}) is None
    assert train.selection(tiny(), {"val_mae": 0.1, "loss_controls": 0}) == [0.1, float("inf")]


def test_the_drive_evaluation_command_names_its_episodes_and_limits(tmp_path):
    cfg = tiny("[drive]\nevery = 2\nepisodes = 'training-empty,new-town-regular'\ntime_limit = 30").drive
    cmd = drive_eval.command(cfg, tmp_path / "b", tmp_path / "o", Path("/bin/statedrive"))
    assert cmd[:3] == ["/bin/statedrive", "world", "benchmark"]
    assert cmd[cmd.index("--time-limit") + 1] == "30"
    assert [cmd[i + 1] for i, a in enumerate(cmd) if a == "--only"] == ["training-empty", "new-town-regular"]


# --- throughput and diagnosis ---------------------------------------------------------


def test_the_throughput_bench_times_each_variant_beside_base_and_compares_quality(dataset):
    results, info = train_bench.bench(
        tiny(), [dataset], ["channels_last"], steps=2, warmup=1, rounds=2, quality_steps=2, log=lambda m: None
    )
    names = [r.name for r in results]
    assert names == ["base", "channels_last", train_bench.NOISE_VARIANT]
    assert all(len(r.samples_per_s) == 2 for r in results[:2])
    assert all(r.val_loss is not None and np.isfinite(r.val_loss) for r in results)
    text = train_bench.table(results, info)
    assert "| base |" in text and "× base" in text and "1.00" in text
    with pytest.raises(ValueError, match="unknown variant"):
        train_bench.bench(tiny(), [dataset], ["nope"], steps=1, log=lambda m: None)


def test_the_diagnosis_tables_the_state_token_at_starts_and_move_offs(tmp_path):
    root = tmp_path / "data"
    for e in range(3):
        episode(root / f"episode_{e:05d}", 40, e)
    s = train.load_data(tiny(), [root]).samples
    starts = diagnose.data_starts(s, frames=3)
    assert "episode starts: 3 anchor(s)" in starts and starts.count("\n|") == 5  # header, rule, 3 frames
    assert "| 0 | " in starts
    offs = diagnose.move_offs(s)
    assert np.all(s.speed[offs] < 0.1) and np.all(s.previous[offs, 2] > 0.5) and np.all(s.controls[offs, 1] > 0)
    table = diagnose.stationary(s)
    assert "| all | 120 | 100 % |" in table


class _Copycat(torch.nn.Module):
    """A model that reads its controls off the state token: the previous steer, throttle and brake."""

    class cfg:  # noqa: N801 - the attribute the probe reads, as on an Agent
        commands = ("follow_lane", "left", "right", "straight")

    def forward(self, image, state, command_index):
        assert image.shape[1:] == (3, 88, 200) and float(image.max()) <= 1.0
        return {"controls": torch.stack([state[:, 1], state[:, 2], state[:, 3]], dim=1)}


def test_the_copycat_probe_shows_a_model_that_brakes_only_once_it_braked():
    from statedrive_export.data import Samples

    # rows: 0 episode start; 1 cruising; 2 the expert starts braking; 3 brakes on;
    # 4 still, held; 5 moves off; 6 throttles on from rest; 7 starts steering
    # left (previous steer 0.1); 8 steers on right (previous 0.5).
    speed = np.array([0.0, 8.0, 8.0, 6.0, 0.0, 0.0, 0.0, 8.0, 8.0], np.float32)
    previous = np.array(
        [[0, 0, 0], [0, 0.5, 0], [0, 0.5, 0], [0, 0, 1.0], [0, 0, 1.0], [0, 0, 0.9], [0, 0.8, 0], [-0.1, 0.5, 0], [0.5, 0.5, 0]],
        np.float32,
    )
    controls = np.array(
        [[0, 0.75, 0], [0, 0.5, 0], [0, 0, 1.0], [0, 0, 0.8], [0, 0, 1.0], [0, 0.75, 0], [0, 0.75, 0], [-0.2, 0.5, 0], [0.6, 0.5, 0]],
        np.float32,
    )
    n = len(speed)
    s = Samples(
        images=np.full((n, 88, 200, 3), 128, np.uint8),
        speed=speed,
        previous=previous,
        applied=previous,
        controls=controls,
        stop=None,
        next_speed=speed,
        has_next=np.ones(n, bool),
        command=np.full(n, 2, np.int64),
        episode=np.zeros(n, np.int64),
    )
    names = [what for what, _, _ in diagnose.copycat_regimes(s)]
    rows = {what: list(r) for what, _, r in diagnose.copycat_regimes(s)}
    assert rows[names[0]] == [2] and rows[names[1]] == [3] and rows[names[2]] == [5] and rows[names[3]] == [6]
    assert rows[names[4]] == [7] and rows[names[5]] == [8]
    table = diagnose.copycat(s, _Copycat())
    # Where the expert starts braking the copycat sends the previous brake (0): MAE 1.
    assert f"| {names[0]} | 1 | brake | 1.000 | 0.000 | 1.000 |" in table, table
    assert f"| {names[1]} | 1 | brake | 0.800 | 1.000 | 0.200 |" in table, table
    assert f"| {names[2]} | 1 | throttle | 0.750 | 0.000 | 0.750 |" in table, table
    assert f"| {names[3]} | 1 | throttle | 0.750 | 0.800 | 0.050 |" in table, table
    # Steer's means are magnitudes, the model's along the label's sign.
    assert f"| {names[4]} | 1 | |steer| | 0.200 | 0.100 | 0.100 |" in table, table
    assert f"| {names[5]} | 1 | |steer| | 0.600 | 0.500 | 0.100 |" in table, table


class _StillMeansStop(torch.nn.Module):
    """A stop/go stage that reads "still" as "stop for a light" and never looks at the image."""

    class cfg:  # noqa: N801 - the attribute the probe reads, as on an Agent
        commands = ("follow_lane", "left", "right", "straight")

    def forward(self, image, state, command_index):
        still = (state[:, 0] < 1.0).float()
        return {"stop": torch.stack([still, torch.zeros_like(still), torch.zeros_like(still)], dim=1)}


def test_the_stop_probe_shows_a_stop_stage_that_follows_the_speed():
    from statedrive_export.data import Samples

    # rows: 0-1 still, the expert goes (the light is green); 2 still, the expert
    # brakes at a red light; 3 moving towards a red light; 4-5 moving, nothing.
    speed = np.array([0.0, 0.0, 0.0, 8.0, 8.0, 6.0], np.float32)
    controls = np.array([[0, 0.75, 0], [0, 0.75, 0], [0, 0, 1.0], [0, 0, 1.0], [0, 0.5, 0], [0, 0.5, 0]], np.float32)
    stop = np.array([[0, 0, 0], [0, 0, 0], [1, 0, 0], [1, 0, 0], [0, 0, 0], [0, 0, 0]], np.float32)
    n = len(speed)
    s = Samples(
        images=np.full((n, 88, 200, 3), 128, np.uint8),
        speed=speed,
        previous=np.zeros((n, 3), np.float32),
        applied=np.zeros((n, 3), np.float32),
        controls=controls,
        stop=stop,
        next_speed=speed,
        has_next=np.ones(n, bool),
        command=np.full(n, 2, np.int64),
        episode=np.zeros(n, np.int64),
    )
    table = diagnose.stop_speed(s, _StillMeansStop())
    # Still with the light green: it says stop as recorded, and not once the speed says moving.
    assert "| still, the expert goes (speed replaced by 5 m/s) | 2 | 0 / 0 / 0 | 100 / 0 / 0 | 0 / 0 / 0 |" in table, table
    assert "| still, the expert brakes (speed replaced by 5 m/s) | 1 | 100 / 0 / 0 | 100 / 0 / 0 | 0 / 0 / 0 |" in table, table
    # Moving: it misses the red light ahead, and "sees" one once the speed says still.
    assert "| moving, the labels stop for a light (speed replaced by 0 m/s) | 1 | 100 / 0 / 0 | 0 / 0 / 0 | 100 / 0 / 0 |" in table, table
    assert "| moving, the labels stop for nothing (speed replaced by 0 m/s) | 2 | 0 / 0 / 0 | 0 / 0 / 0 | 100 / 0 / 0 |" in table, table
    assert diagnose.stop_speed(Samples(**{**s.__dict__, "stop": None}), _StillMeansStop()).startswith("(the data holds no stop labels)")


def test_the_diagnosis_reads_a_closed_loop_episode_and_its_shadow(tmp_path):
    ep = tmp_path / "model" / "training-empty-r00-w1"
    ep.mkdir(parents=True)
    score = {"outcome": "timeout", "completion": 0.0, "shadow": {"ticks": 2, "mae": [0, 0, 0], "diverged_at_s": 0.3}}
    (ep / "score.json").write_text(json.dumps({"agent": "model", "score": score}))
    rows = [
        {
            "time": 0.3,
            "speed": 0.0,
            "mode": "engaged",
            "state": [0, 0, 0, 0],
            "raw": [0, 0.7, 0],
            "guarded": [0, 0.1, 0],
            "expert": [0, 0.75, 0],
        },
        {
            "time": 0.4,
            "speed": 0.02,
            "mode": "engaged",
            "state": [0.02, 0, 0.1, 0],
            "raw": [0, 0, 0.9],
            "guarded": [0, 0, 0.9],
            "expert": [0, 0.75, 0],
        },
    ]
    (ep / "trace.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    table = diagnose.episode_start(ep, 5)
    assert "| 0.40 | engaged | 0.02, 0.00, 0.10, 0.00 | 0.00, 0.00, 0.90 |" in table
    err = diagnose.online_error([ep])
    assert "| car still, expert goes | 2 |" in err
    assert "1 of 1 episode(s) left the expert" in err
    assert diagnose.scores(tmp_path / "model") == [ep]


def test_the_coherency_table_counts_the_ticks_each_rule_would_brake_on(tmp_path):
    ep = tmp_path / "expert" / "training-empty-r00-w1"
    ep.mkdir(parents=True)
    (ep / "score.json").write_text(json.dumps({"score": {"outcome": "success"}}))
    strong = {"time": 0.0, "speed": 5.0, "mode": "engaged", "stop": [0.9, 0, 0], "ccm": 5.1, "guarded": [0, 0, 0]}
    soft = {**strong, "stop": [0.6, 0, 0]}
    slowing = {**strong, "ccm": 4.5}
    rows = [strong] * 4 + [soft] * 4 + [slowing] * 2
    (ep / "trace.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    table = diagnose.coherency([ep], rules=((0.5, 1), (0.7, 3)))
    assert "fires on (of 10 engaged ticks)" in table
    assert "| 0.5 | 1 | 80.00 % |" in table  # every tick that does not slow
    assert "| 0.7 | 3 | 20.00 % |" in table  # the 3rd and 4th strong ticks


def test_a_config_extends_another_key_by_key_and_a_loop_is_refused(tmp_path):
    (tmp_path / "base.toml").write_text("seed = 4\n[optim]\nepochs = 7\nbatch_size = 32\n[copycat]\nkeyframe_weight = 2.0\n")
    (tmp_path / "lever.toml").write_text('extends = "base.toml"\n[optim]\nepochs = 3\n[copycat]\nprevious_dropout = 0.5\n')
    c = train_config.load(tmp_path / "lever.toml")
    assert (c.seed, c.optim.epochs, c.optim.batch_size) == (4, 3, 32)
    assert (c.copycat.keyframe_weight, c.copycat.previous_dropout) == (2.0, 0.5)
    (tmp_path / "a.toml").write_text('extends = "b.toml"\n')
    (tmp_path / "b.toml").write_text('extends = "a.toml"\n')
    with pytest.raises(TrainConfigError, match="loop"):
        train_config.load(tmp_path / "a.toml")
    (tmp_path / "c.toml").write_text("extends = 3\n")
    with pytest.raises(TrainConfigError, match="extends is"):
        train_config.load(tmp_path / "c.toml")
    (tmp_path / "d.toml").write_text('extends = "missing.toml"\n')
    with pytest.raises(TrainConfigError, match="missing.toml"):
        train_config.load(tmp_path / "d.toml")


def test_runs_are_tabled_by_their_last_driven_epoch(tmp_path):
    run = tmp_path / "keyframes"
    run.mkdir()
    rows = [
        {"epoch": 1, "val_mae_steer": 0.1, "drive_completion": 0.2, "drive_success": 0.0, "drive_episodes": 9},
        {"epoch": 2, "val_mae_steer": 0.05},
    ]
    (run / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    table = drive_eval.runs_table([run])
    assert "| keyframes | 1 | 0.100 / – / – | 9 | 0 | 20 |" in table
    with pytest.raises(TrainError, match="metrics"):
        drive_eval.runs_table([tmp_path / "none"])


def test_a_run_extended_by_more_epochs_reaches_the_weights_of_the_longer_run(dataset, tmp_path):
    train.train(tiny("[optim]\nepochs = 3"), [dataset], tmp_path / "long", log=lambda m: None)
    train.train(tiny("[optim]\nepochs = 2"), [dataset], tmp_path / "short", log=lambda m: None)
    train.train(tiny("[optim]\nepochs = 3"), [dataset], tmp_path / "short", resume=True, log=lambda m: None)
    a, b = weights(tmp_path / "long" / "last.pt"), weights(tmp_path / "short" / "last.pt")
    assert all(torch.equal(a[k], b[k]) for k in a)
