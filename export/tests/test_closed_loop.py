"""Closed-loop episode plots: drawn from what `statedrive world benchmark` writes; bad folders refused by name."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import numpy as np
import pytest
from statedrive_export.cli import main
from statedrive_export.closed_loop import plot_episode
from statedrive_export.errors import InputError
from statedrive_export.world import binary


@pytest.fixture(scope="module")
def episode(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("bench")
    args = ["world", "benchmark", "--oracle", "expert", "--only", "training-empty-r00", "--time-limit", "20", "--out", str(out)]
    subprocess.run([str(binary()), *args], check=True, capture_output=True)
    return out / "expert" / "training-empty-r00-w1"


def test_an_episode_is_plotted_over_its_time(episode: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "plot.png"
    assert main(["world", "plot", str(episode), "--out", str(out)]) == 0
    assert json.loads(capsys.readouterr().out) == {"plot": str(out)}
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert out.stat().st_size > 20_000
    # By default beside the episode's files.
    assert plot_episode(episode) == episode / "plot.png"


def test_a_folder_that_is_not_an_episode_is_refused_naming_the_file(episode: Path, tmp_path: Path) -> None:
    with pytest.raises(InputError, match=r"score\.json: missing"):
        plot_episode(tmp_path)
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "score.json").write_text((episode / "score.json").read_text())
    (bad / "trace.jsonl").write_text('{"time": 0.0, "speed": 1.0}\nnot json\n')
    with pytest.raises(InputError, match=r"trace\.jsonl:2: not valid JSON"):
        plot_episode(bad)
    (bad / "trace.jsonl").write_text('{"time": 0.0, "speed": 1.0}\n{"time": 0.1}\n')
    with pytest.raises(InputError, match=r"trace\.jsonl:2: not a trace row: field 'speed' is not a finite number"):
        plot_episode(bad)
    (bad / "trace.jsonl").write_text("")
    with pytest.raises(InputError, match="no ticks"):
        plot_episode(bad)
    (bad / "score.json").write_text("[1, 2]")
    (bad / "trace.jsonl").write_text((episode / "trace.jsonl").read_text())
    with pytest.raises(InputError, match="no `score` object"):
        plot_episode(bad)


def test_the_shadow_expert_is_in_the_trace_and_the_score(episode: Path) -> None:
    rows = [json.loads(line) for line in (episode / "trace.jsonl").read_text().splitlines()]
    assert all(len(r["expert"]) == 3 and len(r["expert_stop"]) == 3 and len(r["state"]) == 4 for r in rows)
    shadow = json.loads((episode / "score.json").read_text())["score"]["shadow"]
    # The expert behind the runtime is its own shadow.
    assert shadow["ticks"] > 100 and max(shadow["mae"]) < 1e-6 and shadow["diverged_at_s"] is None


def test_one_episode_per_outcome_and_agent_is_picked_for_plotting(episode: Path, tmp_path: Path) -> None:
    from statedrive_export.closed_loop import examples

    assert examples(episode.parent.parent) == [episode]
    for agent, name, outcome in [("a", "x-1", "success"), ("a", "x-2", "success"), ("a", "x-3", "timeout"), ("b", "x-1", "collision")]:
        (tmp_path / agent / name).mkdir(parents=True)
        (tmp_path / agent / name / "score.json").write_text(json.dumps({"score": {"outcome": outcome}}))
    (tmp_path / ".hidden").mkdir()
    assert examples(tmp_path) == [tmp_path / "a" / "x-1", tmp_path / "a" / "x-3", tmp_path / "b" / "x-1"]


def test_tables_go_between_the_markers_and_nowhere_else(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from statedrive_export.closed_loop import splice

    doc = "intro\n<!-- tables:small -->\nold\n<!-- /tables:small -->\nafter\n"
    assert splice(doc, "small", "| a |") == "intro\n<!-- tables:small -->\n| a |\n<!-- /tables:small -->\nafter\n"
    for bad in ("no markers\n", doc + doc, "<!-- /tables:small -->\n<!-- tables:small -->\n"):
        with pytest.raises(InputError, match="tables:small"):
            splice(bad, "small", "x")
    out = tmp_path / "bench"
    out.mkdir()
    (out / "report.md").write_text("# Closed-loop benchmark: bench\n\n36 episode(s).\n\nSuccess rate\n\n| agent |\n")
    readme = tmp_path / "README.md"
    readme.write_text(doc)
    assert main(["world", "tables", str(out), "--into", str(readme), "--block", "small", "--note", "seed 1, 2026"]) == 0
    assert readme.read_text() == "intro\n<!-- tables:small -->\nseed 1, 2026\n\nSuccess rate\n\n| agent |\n<!-- /tables:small -->\nafter\n"
    assert main(["world", "tables", str(out), "--into", str(tmp_path), "--block", "small"]) == 1
    assert "not a regular file" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["world", "tables", str(out), "--into", str(readme), "--block", "Bad Name"])
    # All documents or none: one without the markers leaves the others as they were.
    before = readme.read_text()
    other = tmp_path / "other.md"
    other.write_text("no markers here\n")
    (out / "report.md").write_text("# Closed-loop benchmark: bench\n\n1 episode(s).\n\nNew\n")
    assert main(["world", "tables", str(out), "--into", str(readme), str(other), "--block", "small"]) == 1
    assert "other.md" in capsys.readouterr().err
    assert readme.read_text() == before and other.read_text() == "no markers here\n"


def test_an_episodes_score_is_summed_up_in_a_few_lines(episode: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["world", "score", str(episode)]) == 0
    text = capsys.readouterr().out
    assert text.startswith("expert · training-empty-r00-w1 (Town01, ClearNoon, empty): ")
    assert "red light(s) of" in text and "drive commands read" in text and "never left it" in text


def test_a_recorded_drive_is_training_data_labelled_by_the_shadow_expert(tmp_path: Path) -> None:
    """``--record-data`` (DAgger): the states a policy reaches, each camera
    frame with the expert's labels there, read by the training side as
    any CARLA100 episode. The kerb oracle steers off the road: the labels
    are the expert's correction, the applied controls the oracle's."""
    from statedrive_export.data import IMAGE_SHAPE, load_carla100

    out = tmp_path / "bench"
    args = ["world", "benchmark", "--oracle", "kerb", "--only", "training-empty-r00", "--time-limit", "6", "--record-data"]
    subprocess.run([str(binary()), *args, "--out", str(out)], check=True, capture_output=True)
    episode = out / "kerb" / "training-empty-r00-w1"
    rows = [json.loads(line) for line in (episode / "trace.jsonl").read_text().splitlines()]
    meta = json.loads((episode / "carla100" / "metadata.json").read_text())
    assert meta["source"] == "closed-loop" and meta["agent"] == "kerb" and meta["compact"] is True
    samples = load_carla100([episode / "carla100"], cache=False)
    n = len(samples.speed)
    assert n == meta["frames"] and abs(n - len(rows)) <= 1, (n, len(rows))
    # Frame k is tick k's camera frame: the label is the trace's shadow expert.
    k = min(n, len(rows))
    expert = np.array([r["expert"] for r in rows[:k]], np.float32)
    assert np.allclose(samples.controls[:k], expert, atol=1e-6)
    assert np.allclose(samples.speed[:k], [r["speed"] for r in rows[:k]], atol=1e-5)
    # The car is under the oracle's steer, not the expert's.
    assert np.abs(samples.applied[k // 2 :, 0] - samples.controls[k // 2 :, 0]).max() > 0.3
    assert samples.images.shape[1:] == IMAGE_SHAPE
