"""The bad-inputs corpus of the training side: ``statedrive-export`` (and
``python -m statedrive_export.benchtable``) against hostile or careless input.

Each case asserts the exact behaviour: the exit status, and that stderr is
exactly one ``error: ...`` line naming what was wrong (the file, field or
flag, with the limit or range where there is one), never a traceback, never
a hang. Cases that could block or run away before the fix run the CLI in a
subprocess with a timeout; the others call ``cli.main`` in this process. Large
inputs are made at test time (sparse files, FIFOs, ``/dev/zero``), never
checked in. The runtime's cases are the ``*.rs`` files beside this one.
"""

from __future__ import annotations

import json
import os
import shutil
import struct
import subprocess
import sys
import zlib
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image
from statedrive_export import checkpoint, cli
from statedrive_export.bundle import write_bundle
from statedrive_export.config import ModelConfig
from statedrive_export.errors import EpisodeError
from statedrive_export.model import build

SEED = 0


# Helpers ------------------------------------------------------------------------


def run(*args: object, timeout: float = 120, module: str = "statedrive_export.cli") -> subprocess.CompletedProcess[str]:
    """The CLI in a subprocess, as a user runs it; a hang fails the test."""
    try:
        return subprocess.run([sys.executable, "-m", module, *map(str, args)], capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        pytest.fail(f"statedrive-export {' '.join(map(str, args))[:200]} did not finish in {timeout} s")


def main(capsys: pytest.CaptureFixture[str], *args: object) -> tuple[int, str, str]:
    """``cli.main`` in this process: (exit status, stdout, stderr)."""
    try:
        status = cli.main([str(a) for a in args])
    except SystemExit as e:
        status = e.code
    out, err = capsys.readouterr()
    return int(status or 0), out, err


def one_error(status: int, err: str, *needles: str, expect: int = 1) -> str:
    """Assert one ``error: ...`` line holding every needle, and the exit status."""
    assert "Traceback" not in err, err[-3000:]
    lines = err.splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), err[-3000:]
    for needle in needles:
        assert needle in lines[0], f"{needle!r} not in {lines[0]!r}"
    assert status == expect, f"exit status {status}, expected {expect}: {lines[0]}"
    return lines[0]


def proc_error(r: subprocess.CompletedProcess[str], *needles: str, expect: int = 1) -> str:
    line = one_error(r.returncode, r.stderr, *needles, expect=expect)
    assert r.stdout == "" or expect == 0, r.stdout[:300]
    return line


def png_bytes(width: int, height: int, depth: int = 8, colour: int = 2, data: bytes | None = None) -> bytes:
    """A PNG written by hand (PIL cannot write 16-bit RGB), its IHDR as given."""

    def chunk(kind: bytes, body: bytes) -> bytes:
        return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))

    channels = {0: 1, 2: 3, 3: 1, 4: 2, 6: 4}[colour]
    if data is None:
        row = b"\x00" + bytes(range(256)) * (width * channels * depth // 8 // 256 + 1)
        data = b"".join(row[: 1 + width * channels * depth // 8] for _ in range(height))
    ihdr = struct.pack(">IIBBBBB", width, height, depth, colour, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(data)) + chunk(b"IEND", b"")


def save_png(path: Path, array: np.ndarray, mode: str | None = None) -> Path:
    im = Image.fromarray(array) if mode is None else Image.fromarray(array).convert(mode)
    im.save(path)
    return path


def edit_manifest(bundle: Path, edit) -> None:
    path = bundle / "manifest.json"
    m = json.loads(path.read_text())
    edit(m)
    path.write_text(json.dumps(m, indent=1))


def fifo(path: Path) -> Path:
    os.mkfifo(path)
    return path


# Fixtures -----------------------------------------------------------------------


@pytest.fixture(scope="module")
def bundle_dir(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("bundles") / "b"
    write_bundle(build(ModelConfig(), SEED), out, {"source": "init", "seed": SEED})
    return out


@pytest.fixture
def bundle(bundle_dir, tmp_path) -> Path:
    """A copy of the bundle to break."""
    dst = tmp_path / "bundle"
    shutil.copytree(bundle_dir, dst)
    return dst


@pytest.fixture(scope="module")
def image(tmp_path_factory) -> Path:
    rng = np.random.default_rng(1)
    return save_png(tmp_path_factory.mktemp("images") / "frame.png", rng.integers(0, 256, (120, 160, 3), dtype=np.uint8))


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("checkpoints") / "w.pt"
    checkpoint.save(build(ModelConfig(), SEED), path)
    return path


# 1. Every failure is one error line; --debug shows the traceback --------------------


def test_a_manifest_nested_100000_deep_is_one_error_line(tmp_path):
    (tmp_path / "manifest.json").write_text(
        '{"format": "statedrive-bundle", "format_version": 1, "provenance": ' + "[" * 100000 + "]" * 100000 + "}"
    )
    proc_error(run("verify", tmp_path), "manifest.json: not valid JSON (nested deeper than 127")


def test_a_request_line_nested_30000_deep_is_one_error_line(tmp_path, bundle_dir):
    req = tmp_path / "req.jsonl"
    req.write_text('{"image": "x.png", "command": "left", "state": ' + "[" * 30000 + "]" * 30000 + "}\n")
    proc_error(run("reference", "--bundle", bundle_dir, "--requests", req), "req.jsonl:1: not valid JSON (nested deeper than 127")


def test_requests_from_dev_zero_are_refused_by_kind(bundle_dir):
    # An endless file without a newline: never read, refused by what it is.
    proc_error(
        run("reference", "--bundle", bundle_dir, "--requests", "/dev/zero", timeout=60),
        "/dev/zero: not a regular file (a character device)",
    )


def test_a_request_line_or_file_over_its_limit_is_refused_naming_the_limit(tmp_path, bundle_dir):
    long_line = tmp_path / "long.jsonl"
    long_line.write_bytes(b"x" * (64 * 1024 + 1))
    line = proc_error(run("reference", "--bundle", bundle_dir, "--requests", long_line), "long.jsonl:1: a line of 65537 bytes")
    assert "more than the 65536 bytes a line may have" in line
    big = tmp_path / "big.jsonl"
    with open(big, "wb") as f:
        f.truncate(64 * 1024 * 1024 + 1)  # sparse: nothing is written
    proc_error(
        run("reference", "--bundle", bundle_dir, "--requests", big), "big.jsonl: 67108865 bytes, more than the 67108864 bytes this reads"
    )


@pytest.mark.parametrize(
    "args, needle",
    [
        (("init", "--seed", "-1"), "argument --seed: -1 is outside 0..4294967295"),
        (("init", "--seed", "4294967296"), "argument --seed: 4294967296 is outside 0..4294967295"),
        (("init", "--seed", "1e3"), "argument --seed: '1e3' is not a whole number in 0..4294967295"),
        (("synth", "--frames", "3", "--seed", "-1"), "argument --seed: -1 is outside 0..4294967295"),
    ],
)
def test_seeds_are_range_checked(tmp_path, args, needle):
    proc_error(run(*args, "--out", tmp_path / "out", timeout=60), needle, expect=2)
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("command", ["init", "synth", "export"])
def test_out_below_a_file_is_a_clear_error(tmp_path, ckpt, command):
    (tmp_path / "file").write_text("not a folder")
    out = tmp_path / "file" / "sub"
    args = {
        "init": ("init", "--seed", "1", "--out", out),
        "synth": ("synth", "--frames", "2", "--out", out),
        "export": ("export", "--checkpoint", ckpt, "--out", out),
    }[command]
    proc_error(run(*args), f"--out {out}: {tmp_path / 'file'} is not a folder")


def test_save_checkpoint_onto_a_folder_is_refused_before_the_export(tmp_path):
    (tmp_path / "dir").mkdir()
    proc_error(
        run("init", "--seed", "1", "--out", tmp_path / "b", "--save-checkpoint", tmp_path / "dir"),
        "--save-checkpoint",
        "a directory; refusing to replace it",
    )
    assert not (tmp_path / "b").exists()


@pytest.mark.parametrize("where", ["before", "after"])
def test_debug_shows_the_traceback(tmp_path, where):
    args = ("--debug", "verify", tmp_path) if where == "before" else ("verify", tmp_path, "--debug")
    r = run(*args)
    assert r.returncode == 1
    assert "Traceback" in r.stderr and "BundleError" in r.stderr and "manifest.json: missing" in r.stderr


def test_an_unexpected_failure_is_one_error_line_too(capsys, monkeypatch, tmp_path):
    import statedrive_export.verify

    def broken(root, checkpoint=None):
        raise RuntimeError("a failure\nover two lines")

    monkeypatch.setattr(statedrive_export.verify, "verify", broken)
    status, _out, err = main(capsys, "verify", tmp_path)
    one_error(status, err, "error: RuntimeError: a failure over two lines", "--debug")


# 2. Checkpoints: no exponential message, size limit, config checked before building ----


def test_a_checkpoint_of_shared_nested_lists_does_not_hang(tmp_path):
    shared: list = []
    for _ in range(60):  # 2**60 leaves when printed, a few hundred bytes pickled
        shared = [shared, shared]
    path = tmp_path / "dag.pt"
    torch.save({"format": shared, "version": shared, "config": {}, "state_dict": {}}, path)
    assert path.stat().st_size < 4096
    proc_error(
        run("export", "--checkpoint", path, "--out", tmp_path / "b", timeout=60), "dag.pt: field 'format'/'version' is a list of 2 items"
    )


def test_a_checkpoint_over_the_size_limit_is_refused_before_reading(tmp_path):
    path = tmp_path / "huge.pt"
    with open(path, "wb") as f:
        f.truncate(1024**3 + 1)  # sparse
    proc_error(
        run("export", "--checkpoint", path, "--out", tmp_path / "b"), "huge.pt: 1073741825 bytes, more than the 1073741824 bytes this reads"
    )


@pytest.mark.parametrize(
    "config, needle",
    [
        ({"mlp_dim": 2_000_000}, "mlp_dim is 2000000, expected an integer in 1..8192"),
        ({"depth": True}, "depth is True, expected an integer in 1..32"),
        ({"dim": 64.0}, "dim is 64.0, expected an integer in 1..1024"),
        ({"conv_activation": "swish"}, "conv_activation is 'swish'; known:"),
        ({"commands": ["left", "left"]}, "commands ['left', 'left']: each of"),
        ({"image_width": 320}, "image_width is 320; the runtime is built for 200"),
        ({"conv_channels": [24, 36, 48, 64, 32]}, "feature_channels is 32; the runtime is built for 64"),
        ({"bogus": 1}, "unknown field(s) 'bogus'"),
    ],
)
def test_a_checkpoint_config_is_checked_before_the_model_is_built(tmp_path, config, needle):
    path = tmp_path / "cfg.pt"
    torch.save({"format": "statedrive-checkpoint", "version": 1, "config": config, "state_dict": {}}, path)
    proc_error(run("export", "--checkpoint", path, "--out", tmp_path / "b", timeout=60), "cfg.pt: field 'config': model config: ", needle)
    assert not (tmp_path / "b").exists()


def test_a_consistent_checkpoint_of_another_size_is_refused(tmp_path):
    # dim 32: a valid model, its tensors all match its config, but the runtime takes dim 64.
    path = tmp_path / "small.pt"
    checkpoint.save(build(ModelConfig(dim=32, dim_head=16, mlp_dim=64, head_hidden=32), 1), path)
    proc_error(
        run("export", "--checkpoint", path, "--out", tmp_path / "b"),
        "small.pt: field 'config': model config: dim is 32; the runtime is built for 64",
    )


def test_checkpoint_tensors_must_be_float_with_string_names(tmp_path):
    state = build(ModelConfig(), SEED).state_dict()
    name = "branches.left.stage1.projection.weight"
    payload = {"format": "statedrive-checkpoint", "version": 1, "config": {}}
    torch.save({**payload, "state_dict": {**state, name: state[name].to(torch.int64)}}, tmp_path / "int.pt")
    proc_error(run("export", "--checkpoint", tmp_path / "int.pt", "--out", tmp_path / "b"), f"tensor {name!r} is torch.int64")
    torch.save({**payload, "state_dict": {**state, 7: torch.zeros(1)}}, tmp_path / "key.pt")
    proc_error(
        run("export", "--checkpoint", tmp_path / "key.pt", "--out", tmp_path / "b"),
        "field 'state_dict' is not a mapping of names to tensors",
    )
    assert not (tmp_path / "b").exists()


# 3. Counts are range-checked where they are parsed ---------------------------------


@pytest.mark.parametrize(
    "args, needle",
    [
        (("synth", "--frames", "1000000000"), "argument --frames: 1000000000 is outside 1..100000"),
        (("synth", "--frames", "1e9"), "argument --frames: '1e9' is not a whole number in 1..100000"),
        (("synth", "--frames", "0"), "argument --frames: 0 is outside 1..100000"),
        (("bench", "--frames", "1000001"), "argument --frames: 1000001 is outside 1..1000000"),
        (("bench", "--frames", "0"), "argument --frames: 0 is outside 1..1000000"),
        (("bench", "--warmup", "-1"), "argument --warmup: -1 is outside 0..100000"),
        (("bench", "--warmup", "100001"), "argument --warmup: 100001 is outside 0..100000"),
    ],
)
def test_counts_are_range_checked(tmp_path, bundle_dir, args, needle):
    where = ("--out", tmp_path / "ep") if args[0] == "synth" else ("--bundle", bundle_dir)
    proc_error(run(*args, *where, timeout=60), needle, expect=2)
    assert not (tmp_path / "ep").exists()


@pytest.mark.parametrize(
    "args, needle",
    [
        (("--noise", "--noise-share", "1.5"), "argument --noise-share: '1.5' is not a share from 0 to 1"),
        (("--noise", "--noise-share", "nan"), "argument --noise-share: 'nan' is not a share from 0 to 1"),
        (("--noise-share", "0.5"), "--noise-share: without --noise there is no noise to share out"),
    ],
)
def test_the_noise_share_is_a_share_of_the_noisy_collection(tmp_path, args, needle):
    proc_error(run("world", "collect", *args, "--out", tmp_path / "ep", timeout=60), needle, expect=2 if "argument" in needle else 1)
    assert not (tmp_path / "ep").exists()


# 4. The state is range-checked; outputs are strict JSON ----------------------------


@pytest.mark.parametrize(
    "state, needle",
    [
        ("1e308,0,0,0", "speed 1e+308 is outside [0, 100]"),
        ("-1,0,0,0", "speed -1.0 is outside [0, 100]"),
        ("nan,0,0,0", "speed nan is outside [0, 100]"),
        ("5,1.5,0,0", "steer 1.5 is outside [-1, 1]"),
        ("5,0,inf,0", "throttle inf is outside [0, 1]"),
        ("5,0,0,-0.1", "brake -0.1 is outside [0, 1]"),
    ],
)
def test_a_state_out_of_range_is_refused_with_the_range(capsys, bundle_dir, image, state, needle):
    status, out, err = main(capsys, "reference", "--bundle", bundle_dir, "--image", image, "--command", "left", f"--state={state}")
    one_error(status, err, f"argument --state: {needle}", expect=2)
    assert out == ""


def test_a_request_state_out_of_range_is_refused_naming_the_line(capsys, tmp_path, bundle_dir, image):
    req = tmp_path / "req.jsonl"
    good = {"image": str(image), "command": "left", "state": [1.0, 0.0, 0.0, 0.0]}
    req.write_text(json.dumps(good) + "\n" + json.dumps({**good, "state": [1e308, 0, 0, 0]}) + "\n")
    status, out, err = main(capsys, "reference", "--bundle", bundle_dir, "--requests", req)
    one_error(status, err, "req.jsonl:2: field 'state': speed 1e+308 is outside [0, 100]")
    assert out == ""  # every line is checked before any is run


def test_a_non_finite_model_output_is_an_error_naming_it(capsys, tmp_path, image):
    agent = build(ModelConfig(), SEED)
    with torch.no_grad():
        agent.branches["left"].stage2.head[2].bias.fill_(float("nan"))
    write_bundle(agent, tmp_path / "nan", {"source": "weights with a NaN"})
    status, out, err = main(capsys, "reference", "--bundle", tmp_path / "nan", "--image", image, "--command", "left", "--state", "1,0,0,0")
    one_error(status, err, f"{image}: output 'steer' of the left branch is not finite")
    assert out == ""
    # The other branches are fine, and their output is strict JSON.
    status, out, err = main(capsys, "reference", "--bundle", tmp_path / "nan", "--image", image, "--command", "right", "--state", "1,0,0,0")
    assert status == 0, err
    json.loads(out, parse_constant=lambda c: pytest.fail(f"{c} in the output"))


# 5. Manifests: strict JSON, and everything the runtime refuses --------------------


@pytest.mark.parametrize("literal", ["NaN", "Infinity", "-Infinity"])
def test_a_manifest_with_a_non_finite_constant_is_refused(capsys, bundle, literal):
    path = bundle / "manifest.json"
    text = path.read_text()
    assert '"scale": 0.00392156862745098' in text
    path.write_text(text.replace('"scale": 0.00392156862745098', f'"scale": {literal}'))
    status, _out, err = main(capsys, "verify", bundle)
    one_error(status, err, f"manifest.json: not valid JSON ({literal} is not a JSON number)")


def _files(m: dict) -> dict:
    return m["files"]


def _only_left(m: dict, names: list[str]) -> None:
    m["model"]["commands"] = names
    m["commands"] = [c for c in m["commands"] if c["name"] == "left"] * len(names)
    m["files"] = {k: v for k, v in m["files"].items() if "/" not in k or k.startswith("left/")}


REFUSED = [
    # preprocessing: the new scale rule, the crop box, JSON types, dtype, resize
    (lambda m: m["preprocessing"].update(scale=0.5), "preprocessing.scale: 0.5; only 1/255 is defined"),
    (lambda m: m["preprocessing"].update(scale=0.00392), "preprocessing.scale: 0.00392; only 1/255 is defined"),
    (lambda m: m["preprocessing"].update(scale="1/255"), "preprocessing.scale: '1/255'; only 1/255 is defined"),
    (
        lambda m: m["preprocessing"].update(crop_box=[0, 500, 800, 485]),
        "preprocessing.crop_box: [0, 500, 800, 485] is empty or outside the reference size 800x600",
    ),
    (lambda m: m["preprocessing"].update(crop_box=[0, 90, 801, 485]), "preprocessing.crop_box: [0, 90, 801, 485] is empty or outside"),
    (lambda m: m["preprocessing"].update(crop_box=[0, 90, 800]), "preprocessing.crop_box: [0, 90, 800], expected 4 integers"),
    (lambda m: m["preprocessing"].update(crop_box=["0", 90, 800, 485]), "preprocessing.crop_box: ['0', 90, 800, 485], expected 4 integers"),
    (
        lambda m: m["preprocessing"].update(reference_size=[800.0, 600]),
        "preprocessing.reference_size: [800.0, 600], expected 2 integers",
    ),
    (lambda m: m["preprocessing"].update(dtype="float16"), "preprocessing.dtype: 'float16', expected 'float32'"),
    (lambda m: m["preprocessing"].pop("dtype"), "preprocessing.dtype: missing"),
    (lambda m: m["preprocessing"]["resize"].update(width=100), "preprocessing.resize: 100x88, the model takes 200x88"),
    (lambda m: m["preprocessing"]["resize"].update(method="bilinear"), "preprocessing.resize.method: 'bilinear'; only 'area' is defined"),
    # orders and units
    (
        lambda m: m.update(stop_order=["vehicle", "pedestrian", "traffic_light"]),
        "stop_order: ['vehicle', 'pedestrian', 'traffic_light'], expected",
    ),
    (lambda m: m.update(control_order=["throttle", "steer", "brake"]), "control_order: "),
    (lambda m: m["ccm"].update(input_order=["speed", "steer", "throttle", "brake"]), "ccm.input_order: "),
    (lambda m: m["state"]["units"].__setitem__(0, "km/h"), "state.units: speed must be in m/s"),
    (lambda m: m["state"].pop("units"), "state.units: missing"),
    (lambda m: m.update(feature_map=[5, 18]), "feature_map: [5, 18], expected [4, 18]"),
    (lambda m: m.update(feature_map=[4.0, 18]), "feature_map: [4.0, 18], expected [4, 18]"),
    # part paths: the layout is fixed, nothing outside the bundle
    (lambda m: m.update(backbone="../../etc/passwd"), "backbone: '../../etc/passwd', expected 'backbone.onnx'"),
    (lambda m: m["ccm"].update(file="left/stage1.onnx"), "ccm.file: 'left/stage1.onnx', expected 'ccm.onnx'"),
    (
        lambda m: m["commands"][0].update(stage1="left/stage1.onnx"),
        "commands[0].stage1: 'left/stage1.onnx', expected 'follow_lane/stage1.onnx'",
    ),
    # commands
    (lambda m: m["commands"][1].update(code=3.0), "commands[1].code: 3.0, expected an integer in 0..255"),
    (lambda m: m["commands"][1].update(code=True), "commands[1].code: True, expected an integer"),
    (lambda m: _only_left(m, ["left", "left"]), "commands ['left', 'left']: each of"),
    (lambda m: _only_left(m, []), "commands []: each of"),
    # files: role, command, sizes, declared I/O with JSON types
    (lambda m: _files(m)["ccm.onnx"].update(role="stage1"), "files[\"ccm.onnx\"].role: 'stage1', expected 'ccm'"),
    (lambda m: _files(m)["right/stage1.onnx"].update(command="left"), "files[\"right/stage1.onnx\"].command: 'left', expected 'right'"),
    (lambda m: _files(m)["ccm.onnx"].pop("bytes"), 'files["ccm.onnx"].bytes: missing'),
    (lambda m: _files(m)["ccm.onnx"].update(bytes=-1), 'files["ccm.onnx"].bytes: -1, expected an integer'),
    (lambda m: _files(m)["ccm.onnx"].update(parameters="5"), "files[\"ccm.onnx\"].parameters: '5', expected an integer"),
    (lambda m: _files(m)["backbone.onnx"]["inputs"][0].update(shape=[1, 3, 88.0, 200]), 'files["backbone.onnx"].inputs: '),
    (lambda m: _files(m)["ccm.onnx"]["outputs"][0].update(shape=[True, 1]), 'files["ccm.onnx"].outputs: '),
    # the model's sizes: required, integers, and the runtime's
    (lambda m: m["model"].pop("depth"), "model.depth: missing"),
    (lambda m: m["model"].update(dim=64.0), "model.dim: 64.0, expected an integer"),
    (lambda m: m["model"].update(image_width=320), "image_width is 320; the runtime is built for 200"),
    (lambda m: m["model"].update(mlp_dim=2_000_000), "mlp_dim is 2000000, expected an integer in 1..8192"),
    # the rest
    (lambda m: m.update(opset=10**30), "opset: an integer of 100 bits, expected an integer in"),
    (lambda m: m["provenance"].update(seed=-1), "provenance.seed: -1, expected an integer in 0..4294967295"),
    (lambda m: m["provenance"].update(seed=2**70), "provenance.seed: an integer of 71 bits"),
    (lambda m: m["provenance"].update(note="x" * (1 << 20)), "bytes, more than the 1048576 bytes this reads"),
]


@pytest.mark.parametrize("edit, needle", REFUSED, ids=[n[:40] for _, n in REFUSED])
def test_a_manifest_the_runtime_refuses_is_refused(capsys, bundle, edit, needle):
    edit_manifest(bundle, edit)
    status, out, err = main(capsys, "verify", bundle)
    one_error(status, err, f"{bundle / 'manifest.json'}: ", needle)
    assert out == ""
    # The two sides agree: the runtime refuses the same manifest.
    rt = subprocess.run([statedrive_bin(), "check-bundle", str(bundle)], capture_output=True, text=True, timeout=120)
    assert rt.returncode == 1, rt.stdout + rt.stderr
    # One error line, the last (under emulation tract may log lines first).
    errors = [line for line in rt.stderr.splitlines() if line.startswith("error: ")]
    assert len(errors) == 1 and rt.stderr.splitlines()[-1] == errors[0], rt.stderr
    assert errors[0].startswith(f"error: {bundle / 'manifest.json'}: "), rt.stderr


def statedrive_bin() -> str:
    """The built runtime (`$STATEDRIVE_BIN`, which scripts/test.sh sets)."""
    path = os.environ.get("STATEDRIVE_BIN")
    if not path:
        pytest.fail("STATEDRIVE_BIN is not set: run scripts/test.sh (it builds the runtime and sets it)")
    return path


def test_a_part_must_be_inside_the_bundle_and_of_the_listed_size(capsys, bundle, tmp_path):
    ccm = bundle / "ccm.onnx"
    outside = tmp_path / "outside.onnx"
    shutil.move(ccm, outside)
    ccm.symlink_to(outside)
    status, _out, err = main(capsys, "verify", bundle)
    one_error(status, err, f"{ccm}: resolves to {outside.resolve()}, outside the bundle")
    ccm.unlink()
    shutil.move(outside, ccm)
    edit_manifest(bundle, lambda m: m["files"]["ccm.onnx"].update(bytes=m["files"]["ccm.onnx"]["bytes"] + 1))
    status, _out, err = main(capsys, "verify", bundle)
    one_error(status, err, f"{ccm}: ", "bytes, the manifest's field 'bytes' says")


def test_a_part_with_external_data_is_refused(capsys, bundle):
    import hashlib

    import onnx
    from onnx.external_data_helper import convert_model_to_external_data

    path = bundle / "left" / "stage1.onnx"
    model = onnx.load(str(path))
    convert_model_to_external_data(model, all_tensors_to_one_file=True, location="weights.bin", size_threshold=0)
    onnx.save_model(model, str(path))
    data = path.read_bytes()
    edit_manifest(bundle, lambda m: m["files"]["left/stage1.onnx"].update(sha256=hashlib.sha256(data).hexdigest(), bytes=len(data)))
    status, _out, err = main(capsys, "verify", bundle)
    one_error(status, err, f"{path}: tensor ", "is stored in an external file; a part must be self-contained")


# 6. PNGs: 8 bits per channel, the size checked before decoding -------------------


def _pil_16bit_gray(path: Path) -> Path:
    Image.fromarray(np.full((60, 80), 40000, dtype=np.uint16)).save(path)
    assert Image.open(path).mode == "I;16"
    return path


@pytest.mark.parametrize(
    "make, kind",
    [
        (_pil_16bit_gray, "16-bit gray PNG (PIL mode I;16)"),
        (lambda p: p.write_bytes(png_bytes(80, 60, depth=16, colour=2)), "16-bit RGB PNG (PIL mode RGB)"),
        (lambda p: p.write_bytes(png_bytes(80, 60, depth=16, colour=6)), "16-bit RGBA PNG (PIL mode RGBA)"),
        (lambda p: p.write_bytes(png_bytes(80, 60, depth=16, colour=4)), "16-bit gray+alpha PNG (PIL mode RGBA)"),
    ],
)
def test_a_16_bit_png_is_refused(capsys, tmp_path, bundle_dir, make, kind):
    path = tmp_path / "deep.png"
    make(path)
    status, out, err = main(capsys, "reference", "--bundle", bundle_dir, "--image", path, "--command", "left", "--state", "1,0,0,0")
    one_error(status, err, f"{path}: a {kind}; only 8-bit gray, gray+alpha, RGB, RGBA and palette images are read")
    assert out == ""


def test_8_bit_pngs_of_every_colour_type_read_as_rgb(tmp_path):
    from statedrive_export.episode import load_rgb

    rng = np.random.default_rng(2)
    rgb = rng.integers(0, 256, (30, 40, 3), dtype=np.uint8)
    want = {
        "RGB": rgb,
        "RGBA": rgb,  # alpha dropped
        "L": np.repeat(np.asarray(Image.fromarray(rgb).convert("L"))[..., None], 3, axis=2),
        "P": np.asarray(Image.fromarray(rgb).convert("P").convert("RGB")),
        "1": np.asarray(Image.fromarray(rgb).convert("1").convert("RGB")),
    }
    for mode, expected in want.items():
        path = save_png(tmp_path / f"{mode}.png", rgb, mode)
        assert np.array_equal(load_rgb(path), expected), mode
    la = save_png(tmp_path / "LA.png", rgb, "LA")
    assert np.array_equal(load_rgb(la), want["L"])


@pytest.mark.parametrize("size", [(100_000, 100_000), (8193, 1), (1, 8193)])
def test_a_png_larger_than_8192_a_side_is_refused_before_decoding(tmp_path, bundle_dir, size):
    path = tmp_path / "huge.png"
    path.write_bytes(png_bytes(*size, data=b""))
    w, h = size
    proc_error(
        run("reference", "--bundle", bundle_dir, "--image", path, "--command", "left", "--state", "1,0,0,0"),
        f"{path}: a {w}x{h} PNG; each side must be 1 to 8192 pixels",
    )


def test_an_image_that_is_not_a_png_is_refused(capsys, tmp_path, bundle_dir):
    path = tmp_path / "frame.jpg"
    Image.fromarray(np.zeros((60, 80, 3), np.uint8)).save(path, "JPEG")
    status, _out, err = main(capsys, "reference", "--bundle", bundle_dir, "--image", path, "--command", "left", "--state", "1,0,0,0")
    one_error(status, err, f"{path}: not a PNG file")


# 7. Other hostile inputs ----------------------------------------------------------


@pytest.mark.parametrize("what", ["image", "requests", "checkpoint"])
def test_a_fifo_is_refused_instead_of_blocking(tmp_path, bundle_dir, what):
    pipe = fifo(tmp_path / "pipe")
    args = {
        "image": ("reference", "--bundle", bundle_dir, "--image", pipe, "--command", "left", "--state", "1,0,0,0"),
        "requests": ("reference", "--bundle", bundle_dir, "--requests", pipe),
        "checkpoint": ("export", "--checkpoint", pipe, "--out", tmp_path / "b"),
    }[what]
    proc_error(run(*args, timeout=60), f"{pipe}: not a regular file (a FIFO)")


def test_a_frame_too_small_for_the_crop_is_an_error_line(capsys, bundle, tmp_path):
    edit_manifest(bundle, lambda m: m["preprocessing"].update(crop_box=[0, 0, 1, 1]))
    path = save_png(tmp_path / "small.png", np.zeros((100, 100, 3), np.uint8))
    status, _out, err = main(capsys, "reference", "--bundle", bundle, "--image", path, "--command", "left", "--state", "1,0,0,0")
    one_error(status, err, f"{path}: a 100x100 frame leaves an empty crop box")


@pytest.mark.parametrize(
    "request_, needle",
    [
        ({"image": 5, "command": "left", "state": [1, 0, 0, 0]}, "field 'image' is 5, expected the path of a PNG"),
        ({"image": "x.png", "command": ["left"], "state": [1, 0, 0, 0]}, "field 'command' is ['left'], expected a command name"),
        ({"image": "x.png", "command": "left", "state": "1,0,0,0"}, "field 'state': '1,0,0,0', expected 4 numbers"),
        ({"image": "x.png", "command": "left", "state": [1, 0, 0, True]}, "field 'state': brake is True, not a number"),
        ({"image": "x.png", "command": "left"}, "missing ['state']"),
        ({"image": "x.png", "command": "left", "state": [1, 0, 0, 0], "speed": 3}, "unknown 'speed'"),
        ([1, 2], "[1, 2] is not a request {image, command, state}"),
    ],
)
def test_request_fields_are_checked(capsys, tmp_path, bundle_dir, request_, needle):
    req = tmp_path / "req.jsonl"
    req.write_text(json.dumps(request_) + "\n")
    status, _out, err = main(capsys, "reference", "--bundle", bundle_dir, "--requests", req)
    one_error(status, err, f"{req}:1: ", needle)


def test_requests_and_a_single_frame_are_not_mixed(capsys, tmp_path, bundle_dir, image):
    req = tmp_path / "req.jsonl"
    req.write_text(json.dumps({"image": str(image), "command": "left", "state": [1, 0, 0, 0]}) + "\n")
    status, out, err = main(capsys, "reference", "--bundle", bundle_dir, "--requests", req, "--image", image)
    one_error(status, err, "reference: --requests FILE takes no --image, --command or --state")
    assert out == ""


@pytest.fixture
def episode(tmp_path) -> Path:
    from statedrive_export.synth import synthesize

    synthesize(tmp_path / "ep", 2, 0)
    return tmp_path / "ep"


@pytest.mark.parametrize(
    "file, text, needle",
    [
        ("measurements_00001.json", '{"noise": NaN}', "measurements_00001.json: not valid JSON (NaN is not a JSON number)"),
        ("metadata.json", '{"fps": Infinity}', "metadata.json: not valid JSON (Infinity is not a JSON number)"),
        ("metadata.json", '{"fps": 0.01}', "metadata.json: field 'fps' is 0.01, outside [0.1, 1000]"),
    ],
)
def test_episode_json_is_strict_and_range_checked(episode, file, text, needle):
    from statedrive_export.episode import Episode

    path = episode / file
    if file.startswith("measurements"):
        d = json.loads(path.read_text())
        text = json.dumps(d)[:-1] + ", " + text[1:]
    path.write_text(text)
    with pytest.raises(EpisodeError) as e:
        Episode(episode)
    assert needle in str(e.value)


def test_episode_speed_is_range_checked(episode):
    from statedrive_export.episode import Episode

    path = episode / "measurements_00001.json"
    d = json.loads(path.read_text())
    d["playerMeasurements"]["forwardSpeed"] = 150.0
    path.write_text(json.dumps(d))
    with pytest.raises(EpisodeError, match=r"field 'forwardSpeed' is 150.0, outside \[-100, 100\] m/s"):
        Episode(episode)


def test_benchtable_refuses_bad_rounds_and_non_finite_samples(tmp_path):
    r = run(tmp_path, "many", module="statedrive_export.benchtable")
    proc_error(r, "ROUNDS: 'many' is not a whole number in 1..1000", expect=2)
    samples = {p: [1.0, 2.0] for p in ("backbone", "stage1", "stage2", "pipeline", "preprocess", "step")}
    (tmp_path / "ort-1.json").write_text(json.dumps({"samples": samples}))
    (tmp_path / "tract-1.json").write_text(json.dumps({"samples": samples}).replace("1.0", "NaN", 1))
    r = run(tmp_path, "1", module="statedrive_export.benchtable")
    proc_error(r, "tract-1.json: not a bench result", "NaN is not a JSON number")


def test_strict_json_helpers_name_the_file(tmp_path):
    from statedrive_export import files
    from statedrive_export.errors import InputError

    big = tmp_path / "int.json"
    big.write_text("1" * 5000)
    with pytest.raises(InputError, match=r"int\.json: not valid JSON \(Exceeds the limit"):
        files.read_json(big, 1 << 20)
    with pytest.raises(InputError, match="not a regular file \\(a directory\\)"):
        files.read_bytes(tmp_path, 10)


# 9. Training data, configs and closed-loop files (the hostile-user pass on the new surfaces) --


TINY_CONFIG = """
seed = 0
[data]
validation = 0.25
[optim]
epochs = 1
batch_size = 4
[ccm]
epochs = 1
"""


def write_config(path: Path, extra: str = "") -> Path:
    path.write_text(TINY_CONFIG + extra)
    return path


def tiny_episode(root: Path, frames: int = 8, seed: int = 0) -> Path:
    from statedrive_export.episode import EpisodeWriter, Measurement

    w = EpisodeWriter(root, {"fps": 10.0, "compact": True})
    rng = np.random.default_rng(seed)
    for k in range(frames):
        m = Measurement(0.0, 0.5, 0.0, 3.0, 2 + k % 4, 0.0, 0.0, 0.0)
        w.write(rng.integers(0, 256, (88, 200, 3), np.uint8), m, {"steer_noise": 0.0, "throttle_noise": 0.5, "brake_noise": 0.0})
    return root


def corl_file(path: Path, n: int = 8, edit=None) -> Path:
    import h5py
    from statedrive_export.world import COLUMNS

    t = np.zeros((n, len(COLUMNS)), np.float32)
    t[:, 1] = 0.5
    t[:, 10] = 20.0
    t[:, 24] = 2.0
    if edit:
        edit(t)
    with h5py.File(path, "w") as f:
        f.create_dataset("rgb", data=np.zeros((n, 88, 200, 3), np.uint8))
        f.create_dataset("targets", data=t)
    return path


@pytest.fixture
def data_dir(tmp_path, monkeypatch) -> Path:
    monkeypatch.setenv("STATEDRIVE_CACHE", str(tmp_path / "cache"))
    root = tmp_path / "data"
    for e in range(4):
        tiny_episode(root / f"episode_{e:05d}", seed=e)
    return root


@pytest.mark.parametrize("kind", ["fifo", "symlink"])
def test_world_plot_never_replaces_what_is_not_a_regular_file(capsys, tmp_path, kind):
    ep = tmp_path / "model" / "training-empty-r00-w1"
    ep.mkdir(parents=True)
    (ep / "score.json").write_text(json.dumps({"agent": "model", "score": {"outcome": "success", "completion": 1.0}}))
    (ep / "trace.jsonl").write_text(json.dumps({"time": 0.0, "speed": 0.0, "mode": "engaged", "raw": [0, 0, 0]}) + "\n")
    target = tmp_path / "out.png"
    if kind == "fifo":
        fifo(target)
    else:
        (tmp_path / "elsewhere.png").write_bytes(b"keep")
        target.symlink_to(tmp_path / "elsewhere.png")
    status, _, err = main(capsys, "world", "plot", ep, "--out", target)
    one_error(status, err, str(target), "refusing to replace")
    assert target.is_fifo() if kind == "fifo" else target.is_symlink(), "the target was replaced"
    assert kind == "fifo" or (tmp_path / "elsewhere.png").read_bytes() == b"keep"
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".out.png.tmp")], "a temporary was left"


def test_train_ccm_never_replaces_a_fifo(capsys, tmp_path, data_dir):
    target = fifo(tmp_path / "ccm.pt")
    status, _, err = main(capsys, "train-ccm", "--config", write_config(tmp_path / "c.toml"), "--data", data_dir, "--out", target)
    one_error(status, err, str(target), "a FIFO", "refusing to replace")
    assert target.is_fifo()


def test_a_killed_collects_temporary_folder_is_never_training_data(capsys, tmp_path, data_dir):
    partial = data_dir / ".episode_00004.tmp-4242"
    tiny_episode(partial, seed=9)
    (partial / "metadata.json").unlink()
    out = tmp_path / "run"
    status, _, err = main(capsys, "train", "--config", write_config(tmp_path / "c.toml"), "--data", data_dir, "--out", out)
    assert status == 0, err[-2000:]
    split = json.loads((out / "split.json").read_text())
    assert not [p for p in split["train"] + split["validation"] if ".tmp-" in p], split
    status, _, err = main(capsys, "train", "--config", tmp_path / "c.toml", "--data", partial, "--out", tmp_path / "run2")
    one_error(status, err, str(partial), "hidden folder")


def test_the_same_data_given_twice_is_refused(capsys, tmp_path, data_dir):
    a = data_dir / "episode_00000"
    status, _, err = main(
        capsys,
        "train",
        "--config",
        write_config(tmp_path / "c.toml"),
        "--data",
        a,
        a,
        data_dir / "episode_00001",
        "--out",
        tmp_path / "run",
    )
    one_error(status, err, str(a), "given twice")
    assert not (tmp_path / "run" / "best.pt").exists()


def test_a_config_that_trains_no_controls_is_refused(capsys, tmp_path, data_dir):
    config = write_config(tmp_path / "c.toml", "[loss]\nlambda_controls = 0.0\nkappa_ccm = 0.0\ntau_stop = 0.0\n")
    status, _, err = main(capsys, "train", "--config", config, "--data", data_dir, "--out", tmp_path / "run")
    one_error(status, err, "lambda_controls", "never be trained")
    assert not (tmp_path / "run").exists()


def test_a_run_without_validation_samples_is_refused(capsys, tmp_path, data_dir):
    config = tmp_path / "c.toml"
    config.write_text(TINY_CONFIG.replace("validation = 0.25", "validation = 0.0"))
    status, _, err = main(capsys, "train", "--config", config, "--data", data_dir, "--out", tmp_path / "run")
    one_error(status, err, "no validation samples", "best.pt")
    assert not (tmp_path / "run" / "best.pt").exists()


@pytest.mark.parametrize(
    ("column", "value", "needle"),
    [(1, 3.0, "'gas' (column 1) is 3"), (10, -1e6, "'speed' (column 10) is -1e+06"), (7, -0.5, "'brake_noise' (column 7)")],
)
def test_corl2017_targets_are_range_checked_as_carla100_measurements(capsys, tmp_path, monkeypatch, column, value, needle):
    monkeypatch.setenv("STATEDRIVE_CACHE", str(tmp_path / "cache"))

    def edit(t):
        t[3, column] = value

    files = [corl_file(tmp_path / f"data_{k:05d}.h5", edit=edit if k == 1 else None) for k in range(3)]
    config = write_config(tmp_path / "c.toml", "").read_text().replace("[data]\n", "[data]\nformat = 'corl2017'\n")
    (tmp_path / "c.toml").write_text(config)
    status, _, err = main(capsys, "train", "--config", tmp_path / "c.toml", "--data", *files, "--out", tmp_path / "run")
    one_error(status, err, str(files[1]), "sample 3", needle)


def test_a_corl2017_file_without_samples_is_refused(capsys, tmp_path, monkeypatch):
    monkeypatch.setenv("STATEDRIVE_CACHE", str(tmp_path / "cache"))
    files = [corl_file(tmp_path / "data_00000.h5"), corl_file(tmp_path / "data_00001.h5", n=0)]
    (tmp_path / "c.toml").write_text(TINY_CONFIG.replace("[data]\n", "[data]\nformat = 'corl2017'\n"))
    status, _, err = main(capsys, "train", "--config", tmp_path / "c.toml", "--data", *files, "--out", tmp_path / "run")
    one_error(status, err, str(files[1]), "no samples")


def _h5_with(path: Path, make) -> Path:
    import h5py
    from statedrive_export.world import COLUMNS

    with h5py.File(path, "w") as f:
        make(f, h5py, len(COLUMNS))
    return path


H5_CASES = {
    "rgb a group": (
        lambda f, h5py, c: (f.create_group("rgb"), f.create_dataset("targets", data=np.zeros((2, c), np.float32))),
        "'rgb' is a Group",
    ),
    "an external link": (lambda f, h5py, c: f.__setitem__("rgb", h5py.ExternalLink("elsewhere.h5", "/rgb")), "ExternalLink"),
    "a soft-link loop": (
        lambda f, h5py, c: (f.__setitem__("rgb", h5py.SoftLink("/targets")), f.__setitem__("targets", h5py.SoftLink("/rgb"))),
        "SoftLink",
    ),
    "20 M samples declared": (
        lambda f, h5py, c: (
            f.create_dataset("rgb", shape=(20_000_000, 88, 200, 3), dtype=np.uint8),
            f.create_dataset("targets", shape=(20_000_000, c), dtype=np.float32),
        ),
        "declares 20000000 samples",
    ),
    "a lying shape": (
        lambda f, h5py, c: (
            f.create_dataset("rgb", shape=(5_000, 88, 200, 3), dtype=np.uint8),
            f.create_dataset("targets", shape=(5_000, c), dtype=np.float32),
        ),
        "declares 264000000 bytes but stores 0",
    ),
}


@pytest.mark.parametrize("case", list(H5_CASES))
def test_an_hdf5_file_that_is_not_plain_data_is_refused_naming_it(tmp_path, case):
    from statedrive_export.data import load_corl2017

    make, needle = H5_CASES[case]
    path = _h5_with(tmp_path / "data_00000.h5", make)
    with pytest.raises(EpisodeError) as e:
        load_corl2017([path])
    assert str(path) in str(e.value) and needle in str(e.value), str(e.value)


def test_a_deeply_nested_config_is_an_error_line(capsys, tmp_path, data_dir):
    config = tmp_path / "c.toml"
    config.write_text("seed = " + "[" * 5000 + "]" * 5000 + "\n")
    status, _, err = main(capsys, "train", "--config", config, "--data", data_dir, "--out", tmp_path / "run")
    one_error(status, err, str(config), "nested too deep")


def _closed_loop_episode(root: Path, trace: str | None = None, score: str | None = None) -> Path:
    ep = root / "model" / "training-empty-r00-w1"
    ep.mkdir(parents=True)
    (ep / "score.json").write_text(score or json.dumps({"agent": "model", "score": {"outcome": "success", "completion": 1.0}}))
    (ep / "trace.jsonl").write_text(trace if trace is not None else json.dumps({"time": 0.0, "speed": 0.0, "mode": "engaged"}) + "\n")
    return ep


@pytest.mark.parametrize(
    ("trace", "needle"),
    [
        ("[" * 5000 + "]" * 5000 + "\n", "nested deeper"),
        ('{"time": NaN, "speed": 0.0, "mode": "engaged"}\n', "not a JSON number"),
        ('{"time": 0.0, "speed": "fast", "mode": "engaged"}\n', "'speed' is not a finite number"),
        ('{"time": 0.0, "speed": 0.0, "raw": [0, "a", 0], "mode": "engaged"}\n', "'raw' is not 3 finite numbers"),
    ],
)
def test_trace_rows_that_cannot_be_drawn_are_refused_by_line(capsys, tmp_path, trace, needle):
    ep = _closed_loop_episode(tmp_path, trace=trace)
    status, _, err = main(capsys, "world", "plot", ep)
    one_error(status, err, "trace.jsonl:1", needle)
    assert not (ep / "plot.png").exists()


@pytest.mark.parametrize("name", ["score.json", "trace.jsonl"])
def test_a_huge_sparse_closed_loop_file_is_refused_by_its_size(capsys, tmp_path, name):
    ep = _closed_loop_episode(tmp_path)
    with open(ep / name, "r+b") as f:
        f.truncate(3 * 1024**3)
    status, _, err = main(capsys, "world", "plot", ep)
    one_error(status, err, name, "more than the")


# 10. Children: the statedrive binary dies with its parent, and its failure is named --


def _fake_binary(tmp_path: Path, body: str) -> Path:
    exe = tmp_path / "statedrive"
    exe.write_text("#!/bin/sh\n" + body + "\n")
    exe.chmod(0o755)
    return exe


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # A zombie is dead too: it only waits for its parent to reap it.
    try:
        return Path(f"/proc/{pid}/stat").read_text().split(") ", 1)[1][0] != "Z"
    except (OSError, IndexError):
        return False


def _wait_for(predicate, seconds: float) -> bool:
    import time

    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.02)
    return predicate()


@pytest.mark.parametrize("signal_name", ["SIGTERM", "SIGKILL"])
def test_a_killed_corl2017_collect_leaves_no_child_writing(tmp_path, signal_name):
    import signal

    pidfile = tmp_path / "child.pid"
    # The binary's stand-in: says who it is, then writes files into its --out for as long as it lives.
    exe = _fake_binary(
        tmp_path,
        'exec >/dev/null 2>&1\nfor last; do :; done\nmkdir -p "$last"\necho $$ > "$PIDFILE"\ni=0\nwhile :; do i=$((i+1)); : > "$last/f$i"; sleep 0.01; done',
    )
    out = tmp_path / "out"
    env = {**os.environ, "STATEDRIVE_BIN": str(exe), "PIDFILE": str(pidfile)}
    cmd = [sys.executable, "-m", "statedrive_export.cli", "world", "collect", "--format", "corl2017", "--out", str(out)]
    parent = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    pid = None
    try:
        assert _wait_for(lambda: pidfile.exists() and pidfile.read_text().strip(), 30), "the child never started"
        pid = int(pidfile.read_text())
        parent.send_signal(getattr(signal, signal_name))
        _, err = parent.communicate(timeout=30)
        orphaned = not _wait_for(lambda: not _alive(pid), 5)
    finally:
        parent.kill()
        if pid is not None and _alive(pid):
            os.kill(pid, signal.SIGKILL)
    assert not orphaned, f"the statedrive child {pid} outlived its {signal_name}ed parent"
    if signal_name == "SIGTERM":
        one_error(parent.returncode, err, "terminated", expect=143)
        assert not list(out.glob(".compact-*")), "the parent's temporary folder was left behind"


@pytest.mark.parametrize(
    ("body", "needle"),
    [("kill -9 $$", "killed by SIGKILL"), ("exit 101", "exit status 101")],
)
def test_a_failing_binary_is_named_with_how_it_ended(capsys, tmp_path, monkeypatch, body, needle):
    monkeypatch.setenv("STATEDRIVE_BIN", str(_fake_binary(tmp_path, body)))
    for fmt in ("carla100", "corl2017"):
        status, _, err = main(capsys, "world", "collect", "--format", fmt, "--out", tmp_path / fmt)
        one_error(status, err, "world collect", needle)


# 11. Writers killed at any point: the output holds nothing new or a complete unit --
#
# A property over the kill time: each writer runs once to measure how long it
# takes, then again and again, SIGKILLed after a delay drawn (seeded) across
# that time. Whatever the moment, what a reader finds under the output name
# is the old unit, nothing, or a complete new one; hidden temporary names
# (`.NAME.tmp-PID`) may stay behind, and no reader takes them for data.

KILLS = 5


def _kill_points(seed: int, seconds: float) -> list[float]:
    import random

    rng = random.Random(seed)
    return sorted(rng.uniform(0.0, 1.1 * seconds) for _ in range(KILLS))


def _killed_at(cmd: list[str], delay: float, env: dict[str, str] | None = None) -> None:
    import signal
    import time

    p = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    time.sleep(delay)
    p.send_signal(signal.SIGKILL)
    p.wait(timeout=60)


def _timed(cmd: list[str], env: dict[str, str] | None = None) -> float:
    import time

    t0 = time.monotonic()
    done = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-2000:]
    return time.monotonic() - t0


def _cli(*args: object) -> list[str]:
    return [sys.executable, "-m", "statedrive_export.cli", *map(str, args)]


def _bundle_seed(root: Path) -> int:
    from statedrive_export import bundle as bundle_mod

    b = bundle_mod.load_manifest(root)
    bundle_mod.check_files(b)
    return int(b.manifest["provenance"]["seed"])


def test_a_bundle_and_checkpoint_killed_while_written_are_the_old_or_the_new(tmp_path):
    out, weights = tmp_path / "bundle", tmp_path / "w.pt"
    _timed(_cli("init", "--seed", 1, "--out", out, "--save-checkpoint", weights))
    seconds = _timed(_cli("init", "--seed", 2, "--out", out, "--save-checkpoint", weights))
    for i, delay in enumerate(_kill_points(11, seconds)):
        _killed_at(_cli("init", "--seed", 3 + i, "--out", out, "--save-checkpoint", weights), delay)
        # The name always holds a whole bundle: the one before, or this run's.
        seed = _bundle_seed(out)
        assert seed in (1, 2, *range(3, 3 + i + 1)), seed
        checkpoint.load(weights)  # whole, or the one before
    leftovers = [p.name for p in tmp_path.iterdir() if p.name not in ("bundle", "w.pt")]
    assert all(n.startswith(".") for n in leftovers), leftovers


def test_a_synthesized_episode_killed_while_written_is_absent_or_whole(tmp_path):
    from statedrive_export.episode import Episode

    env = {**os.environ, "STATEDRIVE_BIN": statedrive_bin()}
    seconds = _timed(_cli("synth", "--out", tmp_path / "timed", "--frames", 40, "--seed", 0), env)
    for i, delay in enumerate(_kill_points(12, seconds)):
        out = tmp_path / f"ep{i}"
        _killed_at(_cli("synth", "--out", out, "--frames", 40, "--seed", 0), delay, env)
        if out.exists():
            assert len(Episode(out)) == 40


def test_corl2017_files_killed_while_packed_are_each_whole(tmp_path):
    from statedrive_export.world import SAMPLES_PER_FILE, read_corl2017

    env = {**os.environ, "STATEDRIVE_BIN": statedrive_bin()}
    args = ("--episodes", 2, "--frames", 200, "--density", "empty")
    seconds = _timed(_cli("world", "collect", "--format", "corl2017", *args, "--out", tmp_path / "timed"), env)
    for i, delay in enumerate(_kill_points(13, seconds)):
        out = tmp_path / f"c{i}"
        _killed_at(_cli("world", "collect", "--format", "corl2017", *args, "--out", out), delay, env)
        for f in sorted(out.glob("data_*.h5")) if out.exists() else []:
            rgb, targets = read_corl2017(f)
            assert len(rgb) == len(targets) == SAMPLES_PER_FILE, f


def test_world_episodes_killed_while_collected_are_each_whole(tmp_path):
    from statedrive_export.episode import Episode
    from statedrive_export.train import TrainError, _episode_dirs

    exe = statedrive_bin()
    cmd = [exe, "world", "collect", "--episodes", "3", "--frames", "60", "--density", "empty", "--compact"]
    seconds = _timed([*cmd, "--out", str(tmp_path / "timed")])
    for i, delay in enumerate(_kill_points(14, seconds)):
        out = tmp_path / f"w{i}"
        _killed_at([*cmd, "--out", str(out)], delay)
        # What training would read: every episode it lists is whole.
        try:
            listed = _episode_dirs(out) if out.exists() else []
        except TrainError:  # killed before the first episode was whole: none listed
            listed = []
        for ep in listed:
            assert len(Episode(ep)) == 60, ep


def test_benchmark_episodes_killed_while_driven_are_absent_or_whole_and_resume_to_the_same_bytes(tmp_path):
    from statedrive_export.episode import Episode

    exe = statedrive_bin()
    cmd = [exe, "world", "benchmark", "--oracle", "expert", "--only", "training-empty", "--time-limit", "5", "--record-data"]
    seconds = _timed([*cmd, "--out", str(tmp_path / "timed")])
    names = sorted(p.name for p in (tmp_path / "timed" / "expert").iterdir())
    assert len(names) == 3, names
    out = tmp_path / "killed"
    for delay in _kill_points(15, seconds):
        _killed_at([*cmd, "--out", str(out)], delay)
        agent = out / "expert"
        # Every episode folder in sight is whole: its score, its files, its recorded data.
        for ep in sorted(p for p in agent.iterdir() if not p.name.startswith(".")) if agent.exists() else []:
            score = json.loads((ep / "score.json").read_text())
            assert score["recorded"] is True and (ep / "sheet.png").stat().st_size > 0, ep
            assert len(Episode(ep / "carla100")) == json.loads((ep / "carla100" / "metadata.json").read_text())["frames"]
    # Resumed to the end, the drives are the untouched run's, byte for byte.
    _timed([*cmd, "--out", str(out)])
    for name in names:
        for f in ("trace.jsonl", "can.log", "carla100/measurements_00020.json"):
            assert (out / "expert" / name / f).read_bytes() == (tmp_path / "timed" / "expert" / name / f).read_bytes(), (name, f)
    leftovers = [p.name for p in (out / "expert").iterdir() if p.name not in names]
    assert all(n.startswith(".") for n in leftovers), leftovers


def test_a_replay_killed_while_written_leaves_the_earlier_output_whole(tmp_path, bundle_dir):
    exe = statedrive_bin()
    env = {**os.environ, "STATEDRIVE_BIN": exe}
    episode, out = tmp_path / "ep", tmp_path / "replay"
    _timed(_cli("synth", "--out", episode, "--frames", 40, "--seed", 0), env)
    cmd = [exe, "replay", "--bundle", str(bundle_dir), "--episode", str(episode), "--out", str(out)]
    seconds = _timed(cmd)
    can = (out / "can.log").read_bytes()  # on the episode's clock: the same bytes every run
    for delay in _kill_points(16, seconds):
        _killed_at(cmd, delay)
        # The folder is the last whole replay's: all three files, every tick, never a mix.
        assert sorted(p.name for p in out.iterdir()) == ["can.log", "summary.txt", "telemetry.jsonl"]
        assert (out / "can.log").read_bytes() == can
        ticks = [json.loads(line) for line in (out / "telemetry.jsonl").read_text().splitlines()]
        assert len(ticks) == 40 and "ticks" in (out / "summary.txt").read_text()
    leftovers = [p.name for p in tmp_path.iterdir() if p.name not in ("ep", "replay")]
    assert all(n.startswith(".") for n in leftovers), leftovers
