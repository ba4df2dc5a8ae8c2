"""Closed-loop episode plots: drawn from what `statedrive world benchmark` writes; bad folders refused by name."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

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
    with pytest.raises(InputError, match=r"trace\.jsonl:2: not a trace row"):
        plot_episode(bad)
    (bad / "trace.jsonl").write_text("")
    with pytest.raises(InputError, match="no ticks"):
        plot_episode(bad)
    (bad / "score.json").write_text("[1, 2]")
    (bad / "trace.jsonl").write_text((episode / "trace.jsonl").read_text())
    with pytest.raises(InputError, match="no `score` object"):
        plot_episode(bad)
