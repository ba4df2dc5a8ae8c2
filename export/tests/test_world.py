"""CoRL2017 HDF5 from world episodes: the columns, packing, reading back, and bad files."""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np
import pytest
from statedrive_export.episode import EpisodeWriter, Measurement
from statedrive_export.errors import EpisodeError, InputError
from statedrive_export.world import COLUMNS, SAMPLES_PER_FILE, binary, pack_corl2017, read_corl2017, targets_row


def measurement(k: int) -> dict:
    return {
        "playerMeasurements": {
            "transform": {"location": {"x": 1.5 + k, "y": -2.0, "z": 0.0}, "orientation": {"x": 1.0, "y": 0.0, "z": 0.0}},
            "acceleration": {"x": 0.5, "y": 0.0, "z": 0.0},
            "collisionOther": 0.0,
            "collisionPedestrians": 0.0,
            "collisionVehicles": 0.0,
            "intersectionOtherlane": 0.25,
            "intersectionOffroad": 0.0,
        },
        "gameTimestamp": 100 * k,
        "platformTimestamp": 100 * k,
        "steer_noise": 0.1,
        "throttle_noise": 0.6,
        "brake_noise": 0.0,
    }


def compact_episode(root: Path, frames: int, start: int = 0, compact: bool = True) -> Path:
    w = EpisodeWriter(root, {"fps": 10.0, "compact": compact, "lateral_noise": True})
    for k in range(frames):
        m = Measurement(0.05, 0.5, 0.0, 5.0, 0 if k == frames - 1 else 3, 1.0, 1.0, 0.5)
        w.write(np.full((88, 200, 3), (start + k) % 256, np.uint8), m, measurement(start + k))
    return root


def test_the_28_columns_are_the_datasets_in_its_units():
    assert len(COLUMNS) == 28 and COLUMNS[10] == "speed" and COLUMNS[24] == "high_level_command"
    m = {**measurement(2), "steer": -0.2, "throttle": 0.4, "brake": 0.0, "directions": 0.0}
    m["playerMeasurements"]["forwardSpeed"] = 10.0
    row = targets_row(m, noise=True)
    assert row.dtype == np.float32 and row.shape == (28,)
    by = dict(zip(COLUMNS, row.tolist(), strict=True))
    assert by["steer"] == pytest.approx(-0.2) and by["gas"] == pytest.approx(0.4)
    assert by["speed"] == pytest.approx(36.0), "km/h"
    assert by["position_x"] == pytest.approx(350.0), "cm"
    assert by["game_time"] == 200.0, "ms"
    assert by["high_level_command"] == 2.0, "a goal's 0 is written as follow lane"
    assert by["steer_noise"] == pytest.approx(0.1) and by["noise"] == 1.0 and by["camera"] == 1.0
    assert by["opposite_lane_inter"] == 0.25


def test_episodes_pack_into_files_of_200_and_read_back(tmp_path):
    a = compact_episode(tmp_path / "eps" / "episode_00000", 150)
    b = compact_episode(tmp_path / "eps" / "episode_00001", 120, start=150)
    summary = pack_corl2017([a, b], tmp_path / "h5", shard=(1, 3))
    assert summary == {"files": 1, "samples": 200, "left_over": 70, "read": 270}
    files = sorted((tmp_path / "h5").glob("*.h5"))
    assert [f.name for f in files] == ["data_00001.h5"], "file k of shard I/N is k*N + I"
    rgb, targets = read_corl2017(files[0])
    assert rgb.shape == (SAMPLES_PER_FILE, 88, 200, 3) and rgb.dtype == np.uint8
    assert targets.shape == (SAMPLES_PER_FILE, 28) and targets.dtype == np.float32
    # In order, across the episode boundary.
    assert rgb[149, 0, 0, 0] == 149 and rgb[150, 0, 0, 0] == 150 and rgb[199, 0, 0, 0] == 199
    assert targets[0, COLUMNS.index("high_level_command")] == 3.0
    assert targets[149, COLUMNS.index("high_level_command")] == 2.0
    with h5py.File(files[0]) as f:
        assert set(f.keys()) == {"rgb", "targets"}


def test_bad_files_are_refused_with_the_file_named(tmp_path):
    junk = tmp_path / "data_00000.h5"
    junk.write_bytes(b"not hdf5 at all" * 10)
    with pytest.raises(EpisodeError, match="data_00000.h5: not a readable HDF5"):
        read_corl2017(junk)
    truncated = tmp_path / "t.h5"
    with h5py.File(truncated, "w") as f:
        f.create_dataset("rgb", data=np.zeros((200, 88, 200, 3), np.uint8))
        f.create_dataset("targets", data=np.zeros((200, 28), np.float32))
    truncated.write_bytes(truncated.read_bytes()[:5000])
    with pytest.raises(EpisodeError, match="t.h5"):
        read_corl2017(truncated)
    for name, rgb, targets, want in [
        ("shape.h5", np.zeros((200, 88, 200, 1), np.uint8), np.zeros((200, 28), np.float32), "'rgb' is"),
        ("dtype.h5", np.zeros((200, 88, 200, 3), np.uint8), np.zeros((200, 28), np.float64), "'targets' is"),
        ("columns.h5", np.zeros((200, 88, 200, 3), np.uint8), np.zeros((200, 27), np.float32), "'targets' is"),
        ("missing.h5", np.zeros((200, 88, 200, 3), np.uint8), None, "no dataset 'targets'"),
    ]:
        with h5py.File(tmp_path / name, "w") as f:
            f.create_dataset("rgb", data=rgb)
            if targets is not None:
                f.create_dataset("targets", data=targets)
        with pytest.raises(EpisodeError, match=f"{name}: {want}"):
            read_corl2017(tmp_path / name)


def test_packing_refuses_what_is_not_the_compact_form_or_is_broken(tmp_path):
    full = compact_episode(tmp_path / "full", 3, compact=False)
    with pytest.raises(EpisodeError, match="not the compact form"):
        pack_corl2017([full], tmp_path / "out")
    broken = compact_episode(tmp_path / "broken", 3)
    png = broken / "CentralRGB_00001.png"
    png.write_bytes(png.read_bytes()[:40])
    with pytest.raises(EpisodeError, match="CentralRGB_00001.png"):
        pack_corl2017([broken], tmp_path / "out")
    missing = compact_episode(tmp_path / "missing", 3)
    m = missing / "measurements_00002.json"
    d = json.loads(m.read_text())
    del d["steer"]
    m.write_text(json.dumps(d))
    with pytest.raises(EpisodeError, match="measurements_00002.json: missing field 'steer'"):
        pack_corl2017([missing], tmp_path / "out")
    assert not list((tmp_path / "out").glob("*.h5"))


def test_the_world_binary_is_required_and_named(monkeypatch, tmp_path):
    monkeypatch.setenv("STATEDRIVE_BIN", str(tmp_path / "nope"))
    with pytest.raises(InputError, match="STATEDRIVE_BIN=.*nope is not a file"):
        binary()
