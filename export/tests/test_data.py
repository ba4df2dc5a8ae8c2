"""Training data from both formats: labels, state inputs, the image cache, the split, bad files."""

from __future__ import annotations

import numpy as np
import pytest
from statedrive_export import data
from statedrive_export.episode import EpisodeWriter, Measurement
from statedrive_export.errors import EpisodeError
from statedrive_export.preprocess import Preprocessing
from statedrive_export.world import COLUMNS


@pytest.fixture(autouse=True)
def cache(tmp_path, monkeypatch):
    monkeypatch.setenv("STATEDRIVE_CACHE", str(tmp_path / "cache"))


def episode(root, frames, start=0, compact=False, shape=(300, 400, 3)):
    """An episode whose frame k has steer (k mod 90)/100, speed k mod 50 m/s, applied controls apart from the labels."""
    w = EpisodeWriter(root, {"fps": 10.0, "compact": compact})
    rng = np.random.default_rng(start)
    for k in range(frames):
        steer = (k % 90) / 100
        m = Measurement(steer, 0.5, 0.0, float(k % 50), 0 if k == frames - 1 else 3 + k % 3, 1.0, 0.25, 0.5)
        extra = {"steer_noise": steer + 0.01, "throttle_noise": 0.6, "brake_noise": 0.1}
        w.write(rng.integers(0, 256, shape, np.uint8), m, extra)
    return root


def test_carla100_samples_carry_the_papers_inputs_and_labels(tmp_path):
    a = episode(tmp_path / "a", 4)
    b = episode(tmp_path / "b", 3, start=1)
    s = data.load_carla100([a, b])
    assert len(s) == 7 and s.images.shape == (7, 88, 200, 3) and s.images.dtype == np.uint8
    np.testing.assert_allclose(s.speed, [0, 1, 2, 3, 0, 1, 2])
    # The state token's previous controls: the applied ones at t - 1, zero on each first frame.
    np.testing.assert_allclose(s.previous[:, 0], [0, 0.01, 0.02, 0.03, 0, 0.01, 0.02], atol=1e-7)
    np.testing.assert_allclose(s.previous[1], [0.01, 0.6, 0.1], atol=1e-7)
    assert not s.previous[4].any()
    expert = data.load_carla100([a, b], previous="expert")
    np.testing.assert_allclose(expert.previous[1], [0.0, 0.5, 0.0], atol=1e-7)
    np.testing.assert_allclose(s.controls[2], [0.02, 0.5, 0.0], atol=1e-7)
    # Stop targets 1 - stop_* in (light, pedestrian, vehicle) order.
    np.testing.assert_allclose(s.stop[0], [0.5, 0.0, 0.75])
    # The next speed within an episode only.
    assert s.has_next.tolist() == [True, True, True, False, True, True, False]
    np.testing.assert_allclose(s.next_speed[:3], [1, 2, 3])
    assert s.command.tolist() == [3, 4, 5, 0, 3, 4, 0] and s.branch_mask.sum() == 5
    assert s.episode.tolist() == [0, 0, 0, 0, 1, 1, 1]


def test_full_frames_are_the_runtimes_preprocessing_and_compact_ones_are_taken_as_they_are(tmp_path):
    full = episode(tmp_path / "full", 2, shape=(600, 800, 3))
    s = data.load_carla100([full], cache=False)
    from statedrive_export.episode import Episode

    x = Preprocessing().apply(Episode(full).image(1))
    np.testing.assert_array_equal(s.images[1], np.clip(np.floor(x.transpose(1, 2, 0) * 255.0 + 0.5), 0, 255).astype(np.uint8))
    compact = episode(tmp_path / "compact", 2, compact=True, shape=(88, 200, 3))
    c = data.load_carla100([compact], cache=False)
    np.testing.assert_array_equal(c.images[1], Episode(compact).image(1))
    # A compact episode with a full-size frame is refused, naming the file.
    wrong = episode(tmp_path / "wrong", 2, compact=True)
    with pytest.raises(EpisodeError, match="CentralRGB_00000.png: 400x300, but metadata.json says compact"):
        data.load_carla100([wrong], cache=False)


def test_images_are_decoded_once_per_dataset_then_memory_mapped(tmp_path, monkeypatch):
    a = episode(tmp_path / "a", 3)
    first = data.load_carla100([a])
    assert isinstance(first.images, np.memmap)
    calls = []
    real = data.load_rgb
    monkeypatch.setattr(data, "load_rgb", lambda p: calls.append(p))
    again = data.load_carla100([a])
    assert calls == [] and np.array_equal(again.images, first.images)
    # A changed file is another dataset: decoded again.
    (a / "measurements_00001.json").write_text((a / "measurements_00001.json").read_text() + " ")
    monkeypatch.setattr(data, "load_rgb", real)
    data.load_carla100([a])
    assert len(list(data.cache_root().iterdir())) == 2


def test_corl2017_reads_the_columns_in_their_units_and_has_no_stop_labels(tmp_path):
    import h5py

    rng = np.random.default_rng(0)
    files = []
    for n in range(2):
        t = np.zeros((200, len(COLUMNS)), np.float32)
        k = np.arange(200)
        t[:, 0], t[:, 1], t[:, 10] = (k % 90) / 100, 0.5, 3.6 * (k % 50)  # steer, gas, speed km/h
        t[:, 5], t[:, 6], t[:, 7] = (k % 90) / 100 + 0.01, 0.6, 0.1  # the applied controls
        t[:, 24] = 3 + k % 3
        path = tmp_path / f"data_{n:05d}.h5"
        with h5py.File(path, "w") as f:
            f.create_dataset("rgb", data=rng.integers(0, 256, (200, 88, 200, 3), np.uint8))
            f.create_dataset("targets", data=t)
        files.append(path)
    s = data.load_corl2017(files)
    assert len(s) == 400 and s.stop is None
    np.testing.assert_allclose(s.speed[:3], [0, 1, 2], atol=1e-5)  # km/h in the file, m/s here
    np.testing.assert_allclose(s.controls[5], [0.05, 0.5, 0.0], atol=1e-6)
    np.testing.assert_allclose(s.previous[5], [0.05, 0.6, 0.1], atol=1e-6)
    assert not s.previous[200].any(), "a file's first sample has no previous one"
    assert s.command[:3].tolist() == [3, 4, 5] and s.episode[199:201].tolist() == [0, 1]
    assert not s.has_next[199] and s.has_next[198]
    bgr = data.load_corl2017(files, colour_order="BGR")
    np.testing.assert_array_equal(bgr.images[0], s.images[0][..., ::-1])
    # A command outside 2-5 (or 0) is refused, naming the file and the sample.
    with h5py.File(files[1], "r+") as f:
        f["targets"][7, 24] = 9.0
    with pytest.raises(EpisodeError, match=r"data_00001.h5: sample 7: high-level command 9.0"):
        data.load_corl2017(files)


def test_the_split_is_by_episode_and_the_subsample_by_seed(tmp_path):
    eps = [episode(tmp_path / f"e{k}", 2, start=k, compact=True, shape=(88, 200, 3)) for k in range(10)]
    s = data.load_carla100(eps)
    train, val = data.split_by_episode(s, 0.2, seed=3)
    assert len(val) == 2 and not set(train) & set(val) and len(train) + len(val) == 10
    assert data.split_by_episode(s, 0.2, seed=3)[1].tolist() == val.tolist()
    rows = data.subsample(s, 0.1, seed=1)
    assert len(rows) == 2 and rows.tolist() == sorted(rows.tolist())
    part = s.take(rows)
    assert len(part) == 2 and part.images.shape == (2, 88, 200, 3)


def test_bad_inputs_name_the_file(tmp_path):
    a = episode(tmp_path / "a", 3)
    (a / "CentralRGB_00001.png").write_bytes((a / "CentralRGB_00001.png").read_bytes()[:100])
    with pytest.raises(EpisodeError, match="CentralRGB_00001.png"):
        data.load_carla100([a])
    b = episode(tmp_path / "b", 3)
    (b / "measurements_00002.json").unlink()
    with pytest.raises(EpisodeError, match="measurements_00002.json: missing"):
        data.load_carla100([b])
    c = episode(tmp_path / "c", 2)
    p = c / "measurements_00001.json"
    p.write_text(p.read_text().replace('"steer_noise": 0.02', '"steer_noise": "x"'))
    with pytest.raises(EpisodeError, match="measurements_00001.json: field 'steer_noise' is not a finite number"):
        data.load_carla100([c])
    with pytest.raises(ValueError, match="previous: 'noisy'"):
        data.load_carla100([a], previous="noisy")
    with pytest.raises(EpisodeError, match="no HDF5 files given"):
        data.load_corl2017([])


def test_a_warm_cache_reads_no_measurement_and_a_changed_file_is_another_dataset(tmp_path, monkeypatch):
    a = episode(tmp_path / "a", 3)
    first = data.load_carla100([a])

    def no_parsing(*args):
        raise AssertionError("parsed the measurements again")

    with monkeypatch.context() as m:
        m.setattr(data, "_episode_rows", no_parsing)
        again = data.load_carla100([a])
    np.testing.assert_array_equal(again.controls, first.controls)
    np.testing.assert_array_equal(again.images, first.images)
    # A rewritten measurement changes the listing: parsed anew.
    (a / "measurements_00001.json").write_text((a / "measurements_00001.json").read_text().replace('"steer": 0.01', '"steer": 0.5'))
    changed = data.load_carla100([a])
    assert changed.controls[1, 0] == 0.5
