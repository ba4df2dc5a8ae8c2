"""Cross-check of the Rust CAN codec against cantools, the reference decoder.

For every message of statedrive.dbc and of the hard-case DBC (Motorola
signals crossing bytes, signed fields from 1 to 64 bits, negative factors,
offsets, floats, multiplexing):

- decode: random payloads go into a candump log, `statedrive can log`
  decodes them, cantools decodes the same bytes; every signal must agree
  (same multiplexed set, values within 1e-9 relative);
- encode: random physical values on each signal's raw grid go through
  `statedrive can encode`; cantools decodes the payload; every value must
  come back within half a resolution step (the rounding rules differ only
  on exact halves, which the values avoid).

Needs $STATEDRIVE_BIN (the built `statedrive`), which scripts/test.sh sets.
"""

from __future__ import annotations

import json
import math
import os
import random
import struct
import subprocess
from pathlib import Path

import cantools
import pytest

ROOT = Path(__file__).resolve().parent.parent
DBCS = [ROOT / "can-dbc" / name for name in ("statedrive.dbc", "tests_hard_cases.dbc", "production_example.dbc")]


def statedrive() -> str:
    path = os.environ.get("STATEDRIVE_BIN")
    if not path:
        pytest.fail("STATEDRIVE_BIN is not set: run scripts/test.sh (it builds the runtime and sets it)")
    return path


def run(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([statedrive(), *args], capture_output=True, text=True, timeout=120)


def close(a: float, b: float, tol: float) -> bool:
    if isinstance(a, float) and math.isnan(a):
        return b is None or (isinstance(b, float) and math.isnan(b))
    return b is not None and abs(a - b) <= tol


def random_pages(rng: random.Random, msg) -> tuple[dict[str, int], set[str]]:
    """A random page of each multiplexor (one of the values its signals are
    selected by; cascaded and independent multiplexors too), and the names of
    the signals present on them (every multiplexor up the chain selects)."""
    pages: dict[str, set[int]] = {}
    for s in msg.signals:
        if s.multiplexer_signal:
            pages.setdefault(s.multiplexer_signal, set()).update(s.multiplexer_ids or [])
    chosen = {s.name: rng.choice(sorted(pages.get(s.name) or {0})) for s in msg.signals if s.is_multiplexer}
    by_name = {s.name: s for s in msg.signals}

    def present(s) -> bool:
        for _ in range(len(msg.signals) + 1):
            if s.multiplexer_signal is None:
                return True
            if chosen.get(s.multiplexer_signal) not in (s.multiplexer_ids or []):
                return False
            s = by_name[s.multiplexer_signal]
        return False

    return chosen, {s.name for s in msg.signals if present(s)}


def random_payload(rng: random.Random, msg) -> bytes:
    """Random bytes; for a multiplexed message, random raw values on a random
    page of each multiplexor (cascaded and independent ones too: each
    multiplexor takes one of the values its signals are selected by)."""
    if not msg.is_multiplexed():
        return bytes(rng.getrandbits(8) for _ in range(msg.length))
    chosen, present = random_pages(rng, msg)
    raw = {}
    for s in msg.signals:
        if s.name not in present:
            continue
        if s.is_multiplexer:
            raw[s.name] = chosen[s.name]
        elif s.is_float:
            raw[s.name] = rng.uniform(-1e6, 1e6)
        elif s.is_signed:
            raw[s.name] = rng.randint(-(1 << (s.length - 1)), (1 << (s.length - 1)) - 1)
        else:
            raw[s.name] = rng.randint(0, (1 << s.length) - 1)
    return msg.encode(raw, scaling=False, strict=False)


@pytest.mark.parametrize("dbc", DBCS, ids=lambda p: p.name)
def test_decode_agrees_with_cantools(dbc: Path, tmp_path: Path):
    db = cantools.database.load_file(str(dbc), strict=False)
    rng = random.Random(1234)
    lines, frames = [], []
    for msg in db.messages:
        for _ in range(40):
            data = random_payload(rng, msg)
            ident = f"{msg.frame_id:08X}" if msg.is_extended_frame else f"{msg.frame_id:03X}"
            lines.append(f"(1700000000.{len(lines):06d}) vcan0 {ident}#{data.hex().upper()}")
            frames.append((msg, data))
    log = tmp_path / "random.log"
    log.write_text("\n".join(lines) + "\n")
    r = run("can", "log", "--dbc", str(dbc), str(log))
    assert r.returncode == 0, r.stderr
    outputs = [json.loads(line) for line in r.stdout.splitlines()]
    assert len(outputs) == len(frames)
    compared = 0
    for (msg, data), out in zip(frames, outputs):
        want = msg.decode(data, decode_choices=False, scaling=True)
        got = out["signals"]
        assert set(got) == set(want), f"{msg.name}: signals {sorted(got)} vs cantools {sorted(want)}"
        for name, w in want.items():
            w = float(w)
            tol = 1e-9 * max(1.0, abs(w))
            assert close(w, got[name], tol), f"{msg.name}.{name} of {data.hex()}: {got[name]} vs cantools {w}"
            compared += 1
    assert compared > 500


def grid_value(rng: random.Random, sig) -> float:
    if sig.is_float:
        raw = rng.uniform(-1000, 1000)
        if sig.length == 32:  # a value a 32-bit float holds exactly
            raw = struct.unpack("f", struct.pack("f", raw))[0]
        return raw * sig.scale + sig.offset
    lo, hi = (-(1 << (sig.length - 1)), (1 << (sig.length - 1)) - 1) if sig.is_signed else (0, (1 << sig.length) - 1)
    if sig.minimum is not None and sig.maximum is not None and sig.minimum < sig.maximum:
        a = (sig.minimum - sig.offset) / sig.scale
        b = (sig.maximum - sig.offset) / sig.scale
        lo, hi = max(lo, math.ceil(min(a, b))), min(hi, math.floor(max(a, b)))
    lo, hi = max(lo, -(2**52)), min(hi, 2**52)
    raw = rng.randint(lo, hi)
    # A quarter step off the grid: both rounding rules give the same raw value.
    return (raw + rng.uniform(-0.25, 0.25)) * sig.scale + sig.offset


@pytest.mark.parametrize("dbc", DBCS, ids=lambda p: p.name)
def test_encode_agrees_with_cantools(dbc: Path):
    db = cantools.database.load_file(str(dbc), strict=False)
    rng = random.Random(99)
    checked = 0
    for msg in db.messages:
        pages = sorted({p for s in msg.signals for p in (s.multiplexer_ids or [])}) or [None]
        for _ in pages:
            for _ in range(10):
                chosen, present = random_pages(rng, msg)
                values = {}
                for sig in msg.signals:
                    name = sig.name.lower()
                    if name.endswith(("counter", "checksum", "crc")) or sig.name not in present:
                        continue
                    if sig.is_multiplexer:
                        values[sig.name] = float(chosen[sig.name])
                    else:
                        values[sig.name] = grid_value(rng, sig)
                args = ["can", "encode", "--dbc", str(dbc), "--message", msg.name]
                for k, v in values.items():
                    args += ["--set", f"{k}={v!r}"]
                r = run(*args)
                assert r.returncode == 0, r.stderr
                data = bytes.fromhex(r.stdout.strip())
                back = msg.decode(data, decode_choices=False, scaling=True)
                for k, v in values.items():
                    sig = msg.get_signal_by_name(k)
                    tol = abs(sig.scale) * 0.5 + 1e-9 * abs(v) if not sig.is_float else 1e-6 * max(1.0, abs(v))
                    assert abs(float(back[k]) - v) <= tol, f"{msg.name}.{k}: wrote {v}, cantools reads {back[k]}"
                    checked += 1
    assert checked > 100
