"""The ex-post explanation: labels from the segmentation, the feature index
(build, query, refusals), the report page in a real browser, the analysis."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
from conftest import run_cli
from PIL import Image
from statedrive_export import child, explain
from statedrive_export.bundle import load_manifest, write_bundle
from statedrive_export.config import ModelConfig
from statedrive_export.episode import EpisodeWriter, Measurement
from statedrive_export.explain import LABELS, ExplainError, Grid
from statedrive_export.model import build
from statedrive_export.oracle import Oracle
from statedrive_export.world import binary

ROAD, VEHICLE, SIGN, BUILDING = 7, 10, 12, 1


def col(name: str) -> int:
    return LABELS.index(name)


@pytest.fixture(scope="module")
def grid(bundle_dir) -> Grid:
    return Grid.of(load_manifest(bundle_dir))


def test_the_grid_is_the_runtimes(grid):
    # The runtime's TokenGrid::PAPER: first centre 30.5, stride 8, field 61.
    assert (grid.rows, grid.cols, grid.first, grid.stride, grid.field) == (4, 18, 30.5, 8.0, 61.0)
    assert grid.centre(0) == (30.5, 30.5) and grid.centre(71) == (166.5, 54.5)
    wy, wx = grid.weights()
    assert np.allclose(wy.sum(1), 1) and np.allclose(wx.sum(1), 1)
    # Each weight row peaks at its token's centre pixel.
    assert list(wx.argmax(1)) == [int(grid.first + grid.stride * c) for c in range(18)]


def scripted_scene() -> tuple[np.ndarray, np.ndarray, int, int]:
    """Road below, buildings above; a 10 x 10 vehicle on token 20's centre and
    a red light head (2 x 4) on token 5's."""
    g = Grid(4, 18, 200, 88, 30.5, 8.0, 61.0)
    tags = np.full((88, 200), ROAD, np.uint8)
    tags[:40] = BUILDING
    lights = np.zeros_like(tags)
    car, light = 20, 5
    x, y = (int(v) for v in g.centre(car))
    tags[y - 5 : y + 5, x - 5 : x + 5] = VEHICLE
    x, y = (int(v) for v in g.centre(light))
    tags[y - 2 : y + 2, x - 1 : x + 1] = SIGN
    lights[y - 2 : y + 2, x - 1 : x + 1] = 3
    return tags, lights, car, light


def test_labels_agree_with_the_segmentation_of_a_scripted_scene(grid):
    tags, lights, car, light = scripted_scene()
    labels = explain.labels_of(tags, lights, grid)
    assert labels.shape == (72, len(LABELS))
    assert np.allclose(labels[:, : len(explain.CLASSES)].sum(1), 1, atol=1e-5)
    # The vehicle is present where it is, and nowhere two tokens away or more.
    assert labels[car, col("vehicle")] > 0.1  # 100 px under a Gaussian of sigma 10 px
    for t in range(72):
        (cx, cy), (x, y) = grid.centre(t), grid.centre(car)
        if max(abs(cx - x), abs(cy - y)) >= 3 * grid.stride:
            assert labels[t, col("vehicle")] < explain.PRESENT["vehicle"], t
    # The red light: a red light head is a traffic sign in the red state.
    assert explain.present(labels[light])["red_light"]
    assert labels[light, col("light_red")] == pytest.approx(labels[light, col("traffic_sign")])
    assert labels[:, col("light_green")].max() == 0
    far = [t for t in range(72) if abs(grid.centre(t)[0] - grid.centre(light)[0]) > 3 * grid.stride]
    assert not any(explain.present(labels[t])["red_light"] for t in far)
    # Shares follow the pixels: the top row of tokens sees more building than the bottom.
    assert labels[:18, col("building")].mean() > labels[54:, col("building")].mean()


def test_a_bad_segmentation_size_is_refused(grid):
    with pytest.raises(ExplainError, match="200x88"):
        explain.labels_of(np.zeros((60, 80), np.uint8), np.zeros((60, 80), np.uint8), grid)


def collect(out: Path, compact: bool) -> Path:
    args = ["world", "collect", "--town", "Town01", "--weather", "ClearNoon", "--density", "regular"]
    args += ["--episodes", "1", "--frames", "4", "--seed", "9", "--out", str(out)] + (["--compact"] if compact else [])
    done = child.run([binary(), *args], capture=True)
    assert done.returncode == 0, done.stderr
    return out / "episode_00000"


def test_a_full_frames_segmentation_reads_as_the_worlds_compact_one(tmp_path, bundle_dir):
    # The same episode collected full-size and compact by the world: the
    # full segmentation sampled to the model's geometry is the world's own.
    full, compact = collect(tmp_path / "full", False), collect(tmp_path / "compact", True)
    bundle = load_manifest(bundle_dir)
    for n in range(4):
        seg = np.asarray(Image.open(full / f"SegCentral_{n:05d}.png").convert("RGB"))
        assert seg.shape == (600, 800, 3)
        tags, lights = explain.seg_at_model(seg, bundle.preprocessing, 200, 88)
        want = np.asarray(Image.open(compact / f"SegCentral_{n:05d}.png").convert("RGB"))
        assert np.array_equal(tags, want[..., 0]), n
        assert np.array_equal(lights, want[..., 1]), n


@pytest.fixture(scope="module")
def index_dir(tmp_path_factory, bundle_dir, episode_dir) -> Path:
    out = tmp_path_factory.mktemp("index") / "ix"
    explain.build_index([episode_dir], bundle_dir, out, every=13, progress=False)
    return out


def test_build_is_deterministic_and_records_its_figures(tmp_path, index_dir, bundle_dir, episode_dir):
    again = tmp_path / "again"
    done = run_cli("explain", "build-index", "--data", str(episode_dir), "--bundle", str(bundle_dir), "--out", str(again), "--every", "13")
    assert done.returncode == 0, done.stderr
    summary = json.loads(done.stdout)
    assert summary["kind"] == "flat" and summary["vectors"] == 72 * summary["frames"] == 72 * 20
    for name in (explain.INDEX_FILE, explain.ENTRIES):
        assert (again / name).read_bytes() == (index_dir / name).read_bytes(), name
    m = json.loads((index_dir / explain.MANIFEST).read_text())
    assert m["frames"][:2] == [[0, 0], [0, 13]] and m["backbone"]["dim"] == 64
    assert m["timing_s"]["features"] > 0 and m["bytes"]["index"] > 72 * 20 * 64 * 4
    # An existing --out is refused, and nothing in it is touched.
    done = run_cli("explain", "build-index", "--data", str(episode_dir), "--bundle", str(bundle_dir), "--out", str(again))
    assert done.returncode == 1 and "exists" in done.stderr


def test_a_training_frames_own_feature_is_its_nearest_neighbour(index_dir, bundle_dir, episode_dir):
    bundle = load_manifest(bundle_dir)
    index = explain.load_index(index_dir, bundle)
    oracle = Oracle(bundle)
    image = episode_dir / "CentralRGB_00026.png"
    for location in (0, 40, 71):
        r = explain.query(index, bundle, oracle, image, "follow_lane", [3.0, 0, 0.5, 0], location=location, k=5)
        first = r["neighbours"][0]
        assert first["distance"] == pytest.approx(0.0, abs=1e-3)
        assert (Path(first["image"]).name, first["location"]) == (image.name, location)
        assert [n["distance"] for n in r["neighbours"]] == sorted(n["distance"] for n in r["neighbours"])
    # Its labels are the frame's own.
    seg = np.asarray(Image.open(episode_dir / "SegCentral_00026.png").convert("RGB"))
    tags, lights = explain.seg_at_model(seg, bundle.preprocessing, 200, 88)
    own = explain.labels_of(tags, lights, Grid.of(bundle))[71]
    got = np.array([r["neighbours"][0]["labels"][k] for k in LABELS])
    assert np.allclose(got, own, atol=1e-3)


def test_a_region_is_reprojected_onto_the_frame_it_came_from(bundle_dir):
    bundle = load_manifest(bundle_dir)
    grid = Grid.of(bundle)
    # The crop box of an 800 x 600 frame is (0, 90)-(800, 485): 4 px across and 395/88 down per input pixel.
    box = grid.box(0)
    assert box == (0.0, 0.0, 61.0, 61.0)
    assert explain.frame_box(box, (800, 600), bundle) == [0.0, 90.0, 244.0, round(90 + 61 * 395 / 88, 2)]
    # Another camera size: the crop box scales with it, rounded as the
    # bundle says: (0, 45)-(400, 243), 2 px across and 198/88 down per input pixel.
    assert bundle.preprocessing.crop_box(400, 300) == (0, 45, 400, 243)
    assert explain.frame_box(grid.box(71), (400, 300), bundle) == [272.0, 45 + 24 * 2.25, 394.0, 45 + 85 * 2.25]
    # A compact frame is the input: the box as it is.
    assert explain.frame_box(box, (200, 88), bundle) == [0.0, 0.0, 61.0, 61.0]


def query_args(index: Path, bundle: Path, image: Path) -> list[str]:
    """``explain query``'s command line up to the frame."""
    return ["explain", "query", "--index", str(index), "--bundle", str(bundle), "--image", str(image)]


def test_query_is_deterministic_and_picks_the_most_attended_location(index_dir, bundle_dir, episode_dir):
    args = [
        *query_args(index_dir, bundle_dir, episode_dir / "CentralRGB_00100.png"),
        "--command",
        "left",
        "--state",
        "4,0.1,0.3,0",
        "--k",
        "7",
    ]
    one, two = run_cli(*args), run_cli(*args)
    assert one.returncode == 0, one.stderr
    assert one.stdout == two.stdout
    r = json.loads(one.stdout)
    assert r["location"] == int(np.argmax(r["attention1"])) and r["location_is"] == "stage 1's most attended"
    assert r["k"] == 7 and len(r["neighbours"]) == 7
    stage2 = json.loads(run_cli(*args, "--stage", "2").stdout)
    assert stage2["location"] == int(np.argmax(stage2["attention2"]))


def test_a_missing_or_mismatched_index_is_refused_with_the_reason(tmp_path, index_dir, bundle_dir, episode_dir):
    base = ["explain", "query", "--bundle", str(bundle_dir), "--image", str(episode_dir / "CentralRGB_00000.png")]
    base += ["--command", "follow_lane", "--state", "0,0,0,0"]

    def refused(index: Path, bundle: Path = bundle_dir) -> str:
        args = [*base, "--index", str(index)]
        args[args.index("--bundle") + 1] = str(bundle)
        done = run_cli(*args)
        assert done.returncode == 1 and done.stderr.startswith("error: "), done.stderr
        return done.stderr

    assert "no manifest.json" in refused(tmp_path / "nothing")
    other = tmp_path / "other-bundle"
    write_bundle(build(ModelConfig(), 99), other, {"source": "init", "seed": 99})
    assert "another bundle's backbone" in refused(index_dir, other)
    bad = tmp_path / "dim"
    shutil.copytree(index_dir, bad)
    m = json.loads((bad / "manifest.json").read_text())
    m["backbone"]["dim"] = 32
    (bad / "manifest.json").write_text(json.dumps(m))
    assert "features of another dim" in refused(bad)
    broken = tmp_path / "broken"
    shutil.copytree(index_dir, broken)
    (broken / "index.faiss").write_bytes(b"not an index")
    assert "not a FAISS index" in refused(broken)
    short = tmp_path / "short"
    shutil.copytree(index_dir, short)
    m = json.loads((short / "manifest.json").read_text())
    m["vectors"] = 10
    (short / "manifest.json").write_text(json.dumps(m))
    assert "do not belong together" in refused(short)
    # An index cannot be the query's unknown command's fault.
    done = run_cli(*[a if a != "follow_lane" else "reverse" for a in base], "--index", str(index_dir))
    assert done.returncode == 1 and "unknown command" in done.stderr


def browser() -> str | None:
    path = shutil.which("chromium") or shutil.which("chromium-browser")
    if path is None and os.environ.get("STATEDRIVE_REQUIRE_BROWSER") == "1":
        pytest.fail("chromium not found, and STATEDRIVE_REQUIRE_BROWSER=1 (scripts/test.sh installs Debian's chromium)")
    return path


def test_the_report_page_renders_in_headless_chromium(tmp_path, index_dir, bundle_dir, episode_dir):
    exe = browser()
    page = tmp_path / "report.html"
    args = query_args(index_dir, bundle_dir, episode_dir / "CentralRGB_00130.png")
    done = run_cli(*args, "--command", "follow_lane", "--state", "5,0,0.5,0", "--k", "4", "--report", str(page))
    assert done.returncode == 0, done.stderr
    html = page.read_text()
    assert html.count("<img") == 2 + 4 and "stage 1 attention" in html and "nearest training locations" in html
    if exe is None:
        pytest.skip("chromium not installed (scripts/test.sh installs it)")
    shot = tmp_path / "shot.png"
    flags = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run", "--disable-background-networking"]
    flags += ["--disable-component-update", "--disable-sync", f"--user-data-dir={tmp_path / 'profile'}", "--window-size=1300,1200"]
    subprocess.run([exe, *flags, f"--screenshot={shot}", page.as_uri()], capture_output=True, timeout=120, check=False)
    assert shot.is_file(), "chromium wrote no screenshot"
    pixels = np.asarray(Image.open(shot).convert("RGB"))
    assert pixels.shape == (1200, 1300, 3)
    # The page's images were drawn: the heatmap's inferno colours are there,
    # not only the page's background and text.
    assert len(np.unique(pixels.reshape(-1, 3), axis=0)) > 1000
    shutil.copy(shot, tmp_path.parent / "explain-report-screenshot.png")


def test_the_analysis_counts_stuck_and_stopped_frames(tmp_path, index_dir, bundle_dir, episode_dir):
    # A recorded drive: 40 still frames where the expert would go (stuck),
    # then 40 where it brakes (stopped), then moving.
    ep = tmp_path / "drives" / "policy" / "e" / "carla100"
    w = EpisodeWriter(ep, {"fps": 10.0, "compact": True})
    frame = np.asarray(Image.open(episode_dir / "CentralRGB_00050.png").convert("RGB"))
    bundle = load_manifest(bundle_dir)
    image = np.clip(bundle.preprocessing.apply(frame).transpose(1, 2, 0) * 255 + 0.5, 0, 255).astype(np.uint8)
    for k in range(100):
        speed = 0.0 if k < 80 else 5.0
        throttle, brake = (0.75, 0.0) if k < 40 or k >= 80 else (0.0, 1.0)
        w.write(
            image,
            Measurement(0.0, throttle, brake, speed, 2, 1.0, 1.0, 1.0),
            {"steer_noise": 0.0, "throttle_noise": 0.0, "brake_noise": 1.0},
        )
    seg = np.asarray(Image.open(episode_dir / "SegCentral_00050.png").convert("RGB"))
    tags, lights = explain.seg_at_model(seg, bundle.preprocessing, 200, 88)
    for k in range(100):
        Image.fromarray(np.stack([tags, lights, np.zeros_like(tags)], -1)).save(ep / f"SegCentral_{k:05d}.png")
    done = run_cli("explain", "analyze", "--index", str(index_dir), "--bundle", str(bundle_dir), str(tmp_path / "drives"), "--k", "5")
    assert done.returncode == 0, done.stderr
    r = json.loads(done.stdout)
    # Stretches from 15 frames in, one in 10: frames 15, 25, 35 go; 45 .. 75 brake.
    groups = r["groups"]
    assert set(groups) == set(explain.GROUPS)
    assert sum(groups[g]["frames"] for g in explain.GROUPS if g.startswith("stuck")) == 3
    assert groups["stopped"]["frames"] == 4 and groups["stopped"]["episodes"] == 1
    for g in groups.values():
        if g["frames"]:
            assert all(0 <= v <= 1 for v in g["with"].values())
            assert g["dominant_total"] == pytest.approx(sum(g["dominant"].values()))
            assert all(g["dominant"][c] <= g["with"][c] for c in explain.CAUSES)
            assert all(0 <= v <= 1 for v in g["stop_says"].values())
            assert all(0 <= v <= 1 for v in g["stop_says_moving"].values())
    table = run_cli(
        "explain", "analyze", "--index", str(index_dir), "--bundle", str(bundle_dir), str(tmp_path / "drives"), "--k", "5", "--markdown"
    )
    assert table.returncode == 0, table.stderr
    rows = table.stdout.splitlines()
    assert len(rows) == 2 + len(explain.GROUPS) + 1 and rows[-1].startswith("| chance: 5 random entries")
    assert "| stopped where the expert brakes too | 4 (1) |" in table.stdout


def test_the_dominant_cause_is_the_one_most_neighbours_hold():
    assert explain.dominant({"red_light": 2, "pedestrian": 5, "vehicle": 0}) == "pedestrian"
    assert explain.dominant({"red_light": 3, "pedestrian": 3, "vehicle": 3}) == "red_light"
    assert explain.dominant(dict.fromkeys(explain.CAUSES, 0)) is None
