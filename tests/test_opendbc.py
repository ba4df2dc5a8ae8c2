"""Real vehicles' CAN: the Rust codec against opendbc's DBC files, its
packer's checksums and counters, cantools and python-can.

- every DBC the opendbc package ships or generates at import loads; what
  the codec leaves out is a warning with one of the listed reasons;
- decoding equals cantools on random frames of every message that loads,
  of every one of those files (CAN FD ones as `##` lines);
- each end-to-end scheme agrees with opendbc's packer on random payloads:
  our verdict accepts its frames and refuses them with any single data bit
  flipped, and our encoder writes the same bytes;
- python-can reads the runtime's candump logs frame for frame, classic and
  FD.

Needs $STATEDRIVE_BIN (the built `statedrive`), which scripts/test.sh sets.
"""

from __future__ import annotations

import json
import math
import random
import subprocess
from pathlib import Path

import can
import cantools
import pytest
from test_cantools import close, random_payload, run

opendbc = pytest.importorskip("opendbc", reason="opendbc is installed by scripts/setup-python.sh")
from opendbc import DBC_PATH, get_generated_dbcs  # noqa: E402
from opendbc.can.packer import CANPacker  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent

# Why the codec may leave a message of a real DBC out (database::SkipReason).
LISTED = {
    "pseudo_message",
    "id_range",
    "duplicate_id",
    "duplicate_name",
    "length",
    "cycle_time",
    "signal",
    "signal_outside",
    "duplicate_signal",
    "overlap",
    "multiplexing",
    "counter",
    "checksum",
}


def all_dbcs() -> dict[str, str]:
    """Every DBC of the package: shipped files and generated ones, by name."""
    out = {p.stem: p.read_text(encoding="utf-8", errors="surrogateescape") for p in Path(DBC_PATH).glob("*.dbc")}
    out.update(get_generated_dbcs())
    return dict(sorted(out.items()))


DBCS = all_dbcs()


@pytest.fixture(scope="module")
def dbc_dir(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("opendbc")
    for name, text in DBCS.items():
        (d / f"{name}.dbc").write_text(text, encoding="utf-8", errors="surrogateescape")
    return d


def cantools_db(text: str):
    """cantools' reading of a DBC, as lenient as it goes: what its stricter
    reading refuses is taken out and the rest read (at most 50 times): a line
    its grammar refuses (a malformed comment, `CM_ 145 "…"`), a message with
    a standard ID above 11 bits (left out by our codec too), a value table of
    a signal that does not exist."""
    import re

    # Numbers written without their leading zero (`(.25,-500)`), and value
    # tables and comments without their closing `;`: CANdb++ takes both, cantools neither.
    text = re.sub(r"(?<=[(,\[|])(-?)\.(\d)", r"\g<1>0.\2", text)
    text = re.sub(r"(?m)^(VAL_ .*[^;\s])\s*$", r"\1 ;", text)
    text = re.sub(r'(?m)^(CM_ "[^"]*")\s*$', r"\1;", text)
    lines = text.splitlines()
    for _ in range(50):
        try:
            return cantools.database.load_string("\n".join(lines), database_format="dbc", strict=False)
        except cantools.database.errors.UnsupportedDatabaseFormatError as e:
            msg = str(e)
            if m := re.search(r"at line (\d+)", msg):
                del lines[int(m.group(1)) - 1]
            elif m := re.search(r"in message (\w+)\.", msg):
                start = next(i for i, x in enumerate(lines) if re.match(rf"BO_ \d+ {m.group(1)}\s*:", x))
                end = start + 1
                while end < len(lines) and lines[end].strip().startswith("SG_"):
                    end += 1
                del lines[start:end]
            elif unused := re.findall(r"VAL_ (\d+) (\w+)", msg):
                drop = {f"VAL_ {a} {b} " for a, b in unused}
                lines = [x for x in lines if not any(x.startswith(d) for d in drop)]
            else:
                raise
    raise AssertionError("cantools refuses more than 50 parts")


def check(path: Path) -> tuple[dict, str]:
    r = run("can", "check", "--dbc", str(path))
    assert r.returncode == 0, f"{path.name}: {r.stderr}"
    return json.loads(r.stdout), r.stderr


def test_there_are_many(dbc_dir: Path):
    assert len(DBCS) >= 90, sorted(DBCS)


@pytest.mark.parametrize("name", list(DBCS))
def test_every_dbc_loads_or_warns_with_a_listed_reason(name: str, dbc_dir: Path):
    report, stderr = check(dbc_dir / f"{name}.dbc")
    for s in report["skipped"]:
        assert s["reason"] in LISTED, s
        # Each left-out message is a warning on stderr, naming it.
        assert f"message {s['message']}" in stderr, (s, stderr)
    loaded = {m["message"] for m in report["messages"]}
    assert not loaded & {s["message"] for s in report["skipped"] if s["reason"] != "duplicate_name"}


def log_line(i: int, frame_id: int, extended: bool, fd: bool, data: bytes) -> str:
    ident = f"{frame_id:08X}" if extended else f"{frame_id:03X}"
    sep = "##1" if fd else "#"
    return f"(1700000000.{i:06d}) vcan0 {ident}{sep}{data.hex().upper()}"


@pytest.mark.parametrize("name", list(DBCS))
def test_decoding_equals_cantools_on_random_frames(name: str, dbc_dir: Path, tmp_path: Path):
    path = dbc_dir / f"{name}.dbc"
    report, _ = check(path)
    ours = {(int(m["id"], 16), m["extended"]): m for m in report["messages"]}
    db = cantools_db(DBCS[name])
    rng = random.Random(name)
    lines, frames = [], []
    for msg in db.messages:
        key = (msg.frame_id, msg.is_extended_frame)
        if key not in ours or ours[key]["message"] != msg.name:
            continue
        for _ in range(5):
            try:
                data = random_payload(rng, msg)
            except Exception:  # noqa: BLE001 - cantools refuses some pages' raw values
                data = bytes(rng.getrandbits(8) for _ in range(msg.length))
            lines.append(log_line(len(lines), msg.frame_id, msg.is_extended_frame, ours[key]["fd"], data))
            frames.append((msg, data))
    if not frames:
        pytest.skip(f"{name}: no message loads in both")
    log = tmp_path / "frames.log"
    log.write_text("\n".join(lines) + "\n")
    r = run("can", "log", "--dbc", str(path), "--e2e", "none", str(log))
    assert r.returncode == 0, r.stderr
    decoded = [json.loads(x) for x in r.stdout.splitlines()]
    assert len(decoded) == len(frames)
    compared = 0
    for (msg, data), got in zip(frames, decoded):
        try:
            want = msg.decode(data, decode_choices=False, allow_truncated=False)
        except Exception:  # noqa: BLE001 - a multiplexor value cantools has no page for
            continue
        assert got["message"] == msg.name
        for sig, value in want.items():
            s = msg.get_signal_by_name(sig)
            tol = 1e-9 * max(1.0, abs(value)) + (1e-6 * abs(s.scale) if s.is_float else 0.0)
            if s.is_float and (math.isnan(value) or math.isinf(value)):
                continue
            assert sig in got["signals"], (msg.name, sig, got)
            assert close(value, got["signals"][sig], tol), (msg.name, sig, data.hex(), value, got["signals"][sig])
        compared += 1
    assert compared >= len(frames) // 2, f"{name}: only {compared} of {len(frames)} frames compared"


# (DBC, message, our scheme, the [e2e.messages] entry's extra keys)
def vw_magic(address: int) -> list[int]:
    from opendbc.car.volkswagen.mqbcan import VOLKSWAGEN_MQB_MEB_CONSTANTS

    return list(VOLKSWAGEN_MQB_MEB_CONSTANTS[address])


SCHEMES = [
    ("toyota_nodsu_pt_generated", "STEERING_LKA", "toyota", {}),
    ("toyota_nodsu_pt_generated", "ACC_CONTROL", "toyota", {}),
    ("honda_civic_touring_2016_can_generated", "STEERING_CONTROL", "honda", {}),
    ("honda_civic_touring_2016_can_generated", "ACC_HUD", "honda", {}),
    ("vw_mqb", "HCA_01", "vw_mqb", {"magic": True}),
    ("vw_mqb", "LH_EPS_03", "vw_mqb", {"magic": True}),
    ("vw_pq", "HCA_1", "xor", {}),
    ("hyundai_canfd_generated", "LKAS", "hyundai_canfd", {}),
    ("hyundai_canfd_generated", "ADRV_0x51", "hyundai_canfd", {}),
    ("subaru_global_2017_generated", "ES_LKAS", "subaru", {}),
    ("tesla_model3_party", "DAS_steeringControl", "tesla", {}),
    ("chrysler_pacifica_2017_hybrid_generated", "LKAS_COMMAND", "chrysler", {}),
]


def e2e_file(tmp_path: Path, message: str, scheme: str, extra: dict, address: int) -> Path:
    lines = ["[e2e]", 'scheme = "none"', "", f"[e2e.messages.{message}]", f'scheme = "{scheme}"']
    if "magic" in extra:
        lines.append(f"magic = {vw_magic(address)}")
    for k, v in extra.items():
        if k != "magic":
            lines.append(f"{k} = {json.dumps(v)}")
    p = tmp_path / "e2e.toml"
    p.write_text("\n".join(lines) + "\n")
    return p


def random_values(rng: random.Random, msg, skip: set[str]) -> dict[str, float]:
    """Random physical values on each signal's raw grid, inside its DBC range
    when it gives one (our encoder clamps to it, opendbc's packer does not)."""
    out = {}
    for s in msg.signals:
        if s.name in skip:
            continue
        lo, hi = (-(1 << (s.length - 1)), (1 << (s.length - 1)) - 1) if s.is_signed else (0, (1 << min(s.length, 52)) - 1)
        if s.minimum is not None and s.maximum is not None and s.minimum < s.maximum:
            a, b = sorted(((s.minimum - s.offset) / s.scale, (s.maximum - s.offset) / s.scale))
            lo, hi = max(lo, math.ceil(a - 1e-9)), min(hi, math.floor(b + 1e-9))
        raw = rng.randint(lo, hi) if lo <= hi else 0
        out[s.name] = raw * s.scale + s.offset
    return out


@pytest.mark.parametrize(("dbc", "message", "scheme", "extra"), SCHEMES, ids=lambda x: x if isinstance(x, str) else "")
def test_scheme_agrees_with_opendbcs_packer(dbc: str, message: str, scheme: str, extra: dict, dbc_dir: Path, tmp_path: Path):
    path = dbc_dir / f"{dbc}.dbc"
    report, _ = check(path)
    ours = {m["message"]: m for m in report["messages"]}
    assert message in ours, f"{dbc}: {message} left out: {report['skipped']}"
    cs_name, ctr_name = ours[message]["checksum"], ours[message]["counter"]
    assert cs_name, f"{message} has no checksum signal"
    db = cantools_db(DBCS[dbc])
    msg = db.get_message_by_name(message)
    address = msg.frame_id
    e2e = e2e_file(tmp_path, message, scheme, extra, address)
    packer = CANPacker(dbc)
    rng = random.Random(f"{dbc}/{message}")
    frames = []
    for i in range(40):
        values = random_values(rng, msg, {cs_name})
        if ctr_name:
            values[ctr_name] = i % (1 << msg.get_signal_by_name(ctr_name).length)
        _, data, _ = packer.make_can_msg(message, 0, values)
        frames.append((values, bytes(data)))
    # Our verdict on its frames, and on them with one data bit flipped.
    cs = msg.get_signal_by_name(cs_name)
    cs_bits = set()
    probe = bytearray(len(frames[0][1]))
    for bit in range(8 * len(probe)):
        b = bytearray(probe)
        b[bit // 8] |= 1 << (bit % 8)
        if msg.decode(bytes(b), decode_choices=False, scaling=False, allow_truncated=True).get(cs_name, 0):
            cs_bits.add(bit)
    assert len(cs_bits) == cs.length
    lines, expect = [], []
    fd = ours[message]["fd"]
    for _values, data in frames:
        lines.append(log_line(len(lines), address, msg.is_extended_frame, fd, data))
        expect.append(True)
        bit = rng.choice([b for b in range(8 * len(data)) if b not in cs_bits])
        bad = bytearray(data)
        bad[bit // 8] ^= 1 << (bit % 8)
        lines.append(log_line(len(lines), address, msg.is_extended_frame, fd, bytes(bad)))
        expect.append(False)
    log = tmp_path / "frames.log"
    log.write_text("\n".join(lines) + "\n")
    r = run("can", "log", "--dbc", str(path), "--e2e", str(e2e), str(log))
    assert r.returncode == 0, r.stderr
    got = [json.loads(x)["checksum_ok"] for x in r.stdout.splitlines()]
    assert got == expect, [i for i, (g, e) in enumerate(zip(got, expect)) if g != e]
    # Our encoder writes the packer's bytes.
    for values, data in frames[:12]:
        args = ["can", "encode", "--dbc", str(path), "--e2e", str(e2e), "--message", message]
        for k, v in values.items():
            args += ["--set", f"{k}={v!r}"]
        r = run(*args)
        assert r.returncode == 0, r.stderr
        assert r.stdout.strip() == data.hex().upper(), (values, r.stdout, data.hex())


def test_hyundai_classic_crc8_agrees_with_opendbc():
    """LKAS11 on newer Hyundai cars: opendbc's own CRC-8 over bytes 0-5 and 7."""
    from opendbc.car.hyundai.hyundaican import hyundai_checksum

    _hyundai_classic("hyundai_kia_generic", "LKAS11", "hyundai_crc8", lambda addr, dat: hyundai_checksum(dat[:6] + dat[7:8]))


def _nibble_reference(addr: int, dat: bytes) -> int:
    """opendbc's safety test's 4-bit Hyundai checksum (EMS16 0x260, SCC12 0x421)."""
    chksum = 0
    for i, b in enumerate(dat):
        if addr in (0x260, 0x421) and i == 7:
            b &= 0x0F if addr == 0x421 else 0xF0
        chksum += sum(divmod(b, 16))
    return (16 - chksum) % 16


@pytest.mark.parametrize("message", ["EMS16", "SCC12"])
def test_hyundai_classic_nibble_sum_agrees_with_opendbc(message: str):
    _hyundai_classic("hyundai_kia_generic", message, "hyundai_nibble", _nibble_reference)


def _hyundai_classic(dbc: str, message: str, scheme: str, reference, tmp_path_factory=None):
    import tempfile

    with tempfile.TemporaryDirectory() as d:
        d = Path(d)
        path = d / f"{dbc}.dbc"
        path.write_text(DBCS[dbc])
        report, _ = check(path)
        ours = {m["message"]: m for m in report["messages"]}
        cs_name = ours[message]["checksum"]
        db = cantools_db(DBCS[dbc])
        msg = db.get_message_by_name(message)
        e2e = e2e_file(d, message, scheme, {}, msg.frame_id)
        packer = CANPacker(dbc)
        rng = random.Random(message)
        lines, expect = [], []
        for _ in range(60):
            values = random_values(rng, msg, {cs_name})
            _, data, _ = packer.make_can_msg(message, 0, values)
            data = bytearray(data)
            good = reference(msg.frame_id, bytes(data))
            cs = msg.get_signal_by_name(cs_name)
            for wrong in (False, True):
                value = (good + wrong) % (1 << cs.length)
                raw = msg.decode(bytes(data), decode_choices=False, scaling=False)
                raw[cs_name] = value
                framed = msg.encode(raw, scaling=False, strict=False)
                lines.append(log_line(len(lines), msg.frame_id, False, False, framed))
                expect.append(not wrong)
        log = d / "frames.log"
        log.write_text("\n".join(lines) + "\n")
        r = run("can", "log", "--dbc", str(path), "--e2e", str(e2e), str(log))
        assert r.returncode == 0, r.stderr
        got = [json.loads(x)["checksum_ok"] for x in r.stdout.splitlines()]
        assert got == expect


def test_python_can_reads_our_logs_frame_for_frame(dbc_dir: Path, tmp_path: Path):
    """The golden replay log (the runtime's TX, classic CAN) and frames our
    encoder writes as candump lines, CAN FD ones included."""
    lines = []
    for dbc, message in [
        ("hyundai_canfd_generated", "LKAS"),
        ("hyundai_canfd_generated", "ADRV_0x51"),
        ("vw_mqb", "HCA_01"),
        ("toyota_nodsu_pt_generated", "STEERING_LKA"),
    ]:
        r = run("can", "encode", "--dbc", str(dbc_dir / f"{dbc}.dbc"), "--message", message, "--candump")
        assert r.returncode == 0, r.stderr
        lines.append(r.stdout.strip())
    assert any("##" in x for x in lines) and any("##" not in x for x in lines), lines
    encoded = tmp_path / "encoded.log"
    encoded.write_text("\n".join(lines) + "\n")
    for path in (ROOT / "tests" / "golden" / "replay_can.log", encoded):
        ours = [json.loads(x) for x in run("can", "log", "--dbc", str(ROOT / "can-dbc" / "statedrive.dbc"), str(path)).stdout.splitlines()]
        theirs = list(can.CanutilsLogReader(str(path)))
        assert len(theirs) == len(ours) == len(path.read_text().splitlines()) > 0
        for line, m, o in zip(path.read_text().splitlines(), theirs, ours):
            head, frame = line.rsplit(" ", 1)
            ident, _, rest = frame.partition("#")
            is_fd = rest.startswith("#")
            data = bytes.fromhex(rest[2:] if is_fd else rest)
            assert (m.arbitration_id, m.is_extended_id, m.is_fd, bytes(m.data)) == (
                int(ident, 16),
                len(ident) == 8,
                is_fd,
                data,
            ), line
            assert abs(m.timestamp - o["time"]) < 1e-6
            assert int(o["id"], 16) == m.arbitration_id


VEHICLES = [
    ("toyota_nodsu.toml", "toyota_nodsu_pt", "toyota_nodsu_pt_generated", ["SPEED", "PCM_CRUISE", "STEER_TORQUE_SENSOR"]),
    ("vw_mqb.toml", "vw_mqb", "vw_mqb", ["ESP_21", "ESP_05", "Motor_20", "LH_EPS_03", "GRA_ACC_01"]),
]


def test_the_shipped_vehicle_dbcs_are_opendbcs_with_the_gateway_messages():
    import sys

    r = subprocess.run([sys.executable, str(ROOT / "scripts" / "vehicle-dbcs.py"), "--check"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr


@pytest.mark.parametrize(("mapping", "dbc", "source", "messages"), VEHICLES, ids=[v[0] for v in VEHICLES])
def test_the_shipped_mappings_accept_the_cars_own_frames(mapping: str, dbc: str, source: str, messages: list[str], tmp_path: Path):
    """Frames of the messages each mapping reads, packed by opendbc's packer
    (its checksums, counters and, for VW, magic values), pass the checks the
    mapping's [e2e] table chooses; with a data bit flipped they do not."""
    path = ROOT / "can-dbc" / "vehicles" / f"{dbc}.dbc"
    db = cantools_db(DBCS[source])
    packer = CANPacker(source)
    rng = random.Random(mapping)
    lines, expect = [], []
    for name in messages:
        msg = db.get_message_by_name(name)
        checked = [s.name for s in msg.signals if s.name == "CHECKSUM"]
        for i in range(16):
            values = random_values(rng, msg, {"CHECKSUM"})
            if "COUNTER" in values:
                values["COUNTER"] = i % (1 << msg.get_signal_by_name("COUNTER").length)
            _, data, _ = packer.make_can_msg(name, 0, values)
            lines.append(log_line(len(lines), msg.frame_id, False, False, bytes(data)))
            expect.append(True if checked else None)
            bad = bytearray(data)
            bad[-1 if source.startswith("toyota") else 2] ^= 0x10
            lines.append(log_line(len(lines), msg.frame_id, False, False, bytes(bad)))
            expect.append(False if checked else None)
    log = tmp_path / "car.log"
    log.write_text("\n".join(lines) + "\n")
    m = ROOT / "can-dbc" / "mappings" / mapping
    r = run("can", "log", "--dbc", str(path), "--e2e", str(m), str(log))
    assert r.returncode == 0, r.stderr
    got = [json.loads(x).get("checksum_ok") for x in r.stdout.splitlines()]
    assert got == expect
