"""The CARLA100 episode format, the generated drive, and preprocessing."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from statedrive_export.episode import Episode, EpisodeWriter, Measurement, load_rgb
from statedrive_export.errors import EpisodeError
from statedrive_export.preprocess import PreprocessError, Preprocessing, area_weights


def test_generated_episode_uses_carla100_names_and_sizes(episode_dir):
    names = sorted(p.name for p in episode_dir.iterdir())
    assert names[0] == "CentralRGB_00000.png" and "measurements_00259.json" in names and "metadata.json" in names
    raw = json.loads((episode_dir / "measurements_00100.json").read_text())
    for key in ("steer", "throttle", "brake", "directions", "stop_pedestrian", "stop_vehicle", "stop_traffic_lights"):
        assert isinstance(raw[key], float), key
    assert isinstance(raw["playerMeasurements"]["forwardSpeed"], float)
    assert load_rgb(episode_dir / "CentralRGB_00000.png").shape == (600, 800, 3)


def test_generated_drive_is_plausible(episode_dir):
    ep = Episode(episode_dir)
    assert len(ep) == 260 and ep.fps == 10.0
    ms = [f.measurement for f in ep]
    speeds = np.array([m.speed for m in ms])
    assert speeds[0] == 0.0 and 0 <= speeds.min() and speeds.max() < 10.0
    assert all(not (m.throttle > 0 and m.brake > 0) for m in ms)
    held = [i for i, m in enumerate(ms) if m.stop_traffic_lights == 0.0]
    assert held, "the drive should meet a red light"
    # While held at the light the car slows down, and it stops at some point.
    assert speeds[held[-1]] < speeds[held[0]] and speeds[held].min() < 0.5
    assert {m.directions for m in ms} >= {2} and len({m.directions for m in ms}) >= 2
    # The light's state is visible: frames differ in the lit lamp's colour.
    assert not np.array_equal(ep.image(held[0]), ep.image(0))


def test_write_read_round_trip(tmp_path):
    written = [
        Measurement(
            steer=-0.25, throttle=0.5, brake=0.0, speed=3.5, directions=3, stop_pedestrian=1.0, stop_vehicle=0.0, stop_traffic_lights=1.0
        ),
        Measurement(
            steer=0.0, throttle=0.0, brake=1.0, speed=0.0, directions=5, stop_pedestrian=0.25, stop_vehicle=1.0, stop_traffic_lights=0.0
        ),
    ]
    w = EpisodeWriter(tmp_path / "ep", {"fps": 20.0})
    rgb = np.random.default_rng(0).integers(0, 256, (600, 800, 3), dtype=np.uint8)
    for m in written:
        w.write(rgb, m)
    ep = Episode(tmp_path / "ep")
    assert ep.fps == 20.0
    assert [f.measurement for f in ep] == written
    assert np.array_equal(ep.image(1), rgb)
    raw = json.loads((tmp_path / "ep" / "measurements_00001.json").read_text())
    assert "forwardSpeed" not in raw["playerMeasurements"]  # protobuf JSON omits zeros
    assert raw["directions"] == 5.0 and raw["brake"] == 1.0
    assert ep.frames[0].measurement.command == "left" and ep.frames[1].measurement.command == "straight"
    assert ep.frames[1].measurement.stop == (1.0, 0.75, 0.0)


def break_field(episode_dir: Path, tmp_path: Path, frame: int, edit) -> Path:
    dst = tmp_path / "ep"
    shutil.copytree(episode_dir, dst)
    path = dst / f"measurements_{frame:05d}.json"
    d = json.loads(path.read_text())
    edit(d)
    path.write_text(json.dumps(d))
    return dst


@pytest.mark.parametrize(
    "edit, message",
    [
        (lambda d: d.pop("steer"), r"measurements_00012\.json: missing field 'steer'"),
        (lambda d: d.update(throttle="fast"), r"measurements_00012\.json: field 'throttle' is not a number"),
        (lambda d: d.update(brake=True), r"field 'brake' is not a number"),
        (lambda d: d.update(directions=7.0), r"field 'directions' is 7.0"),
        (lambda d: d.update(stop_vehicle=1.5), r"field 'stop_vehicle' is 1.5, outside"),
        (lambda d: d["playerMeasurements"].update(forwardSpeed="NaN"), r"playerMeasurements: field 'forwardSpeed' is not a number"),
    ],
)
def test_malformed_measurement_names_file_and_field(episode_dir, tmp_path, edit, message):
    with pytest.raises(EpisodeError, match=message):
        Episode(break_field(episode_dir, tmp_path, 12, edit))


def test_missing_speed_reads_as_zero(episode_dir, tmp_path):
    ep = Episode(break_field(episode_dir, tmp_path, 12, lambda d: d["playerMeasurements"].clear()))
    assert ep.frames[12].measurement.speed == 0.0


def test_missing_frame_is_named(episode_dir, tmp_path):
    dst = tmp_path / "ep"
    shutil.copytree(episode_dir, dst)
    (dst / "CentralRGB_00040.png").unlink()
    with pytest.raises(EpisodeError, match=r"CentralRGB_00040\.png: missing"):
        Episode(dst)
    (dst / "measurements_00041.json").unlink()
    with pytest.raises(EpisodeError, match=r"measurements_00041\.json: missing|CentralRGB_00040"):
        Episode(dst)


def test_crop_box_scales_with_the_camera():
    p = Preprocessing()
    assert p.crop_box(800, 600) == (0, 90, 800, 485)
    assert p.crop_box(1600, 1200) == (0, 180, 1600, 970)
    assert p.crop_box(640, 480) == (0, 72, 640, 388)  # 485*480/600 = 388
    with pytest.raises(PreprocessError):
        p.crop_box(0, 600)


def test_area_resize_is_the_block_mean_for_integer_factors():
    rng = np.random.default_rng(1)
    frame = rng.integers(0, 256, (600, 800, 3), dtype=np.uint8)
    # A crop of 800 x 352 shrinks by exactly 4 in both directions.
    p = Preprocessing(crop_top=100, crop_bottom=452)
    out = p.apply(frame)
    block = frame[100:452].astype(np.float64).reshape(88, 4, 200, 4, 3).mean(axis=(1, 3)) / 255.0
    assert out.shape == (3, 88, 200) and out.dtype == np.float32
    assert np.max(np.abs(out - block.transpose(2, 0, 1))) < 1e-6


def test_area_weights_are_normalised_and_local():
    w = area_weights(395, 88)
    assert np.allclose(w.sum(axis=1), 1.0)
    assert (np.count_nonzero(w, axis=1) <= 6).all()
    up = area_weights(50, 88)  # upscaling still gives a convex combination
    assert np.allclose(up.sum(axis=1), 1.0)


def test_preprocessing_of_a_constant_frame_is_constant():
    frame = np.full((600, 800, 3), 51, dtype=np.uint8)
    out = Preprocessing().apply(frame)
    assert np.allclose(out, 51 / 255.0, atol=1e-6)
    with pytest.raises(PreprocessError, match="uint8"):
        Preprocessing().apply(frame.astype(np.float32))
