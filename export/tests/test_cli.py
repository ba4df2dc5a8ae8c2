"""``statedrive-export`` end to end, as a user runs it."""

from __future__ import annotations

import argparse
import json
import re
from pathlib import Path

from conftest import run_cli
from statedrive_export import cli


def test_init_verify_reference(tmp_path, episode_dir):
    out = tmp_path / "bundle"
    r = run_cli("init", "--seed", "5", "--out", str(out), "--save-checkpoint", str(tmp_path / "w.pt"))
    assert r.returncode == 0, r.stderr
    r = run_cli("verify", str(out))
    assert r.returncode == 0, r.stderr
    assert "hashes ok" in r.stdout and "init seed 5" in r.stdout
    r = run_cli(
        "reference",
        "--bundle",
        str(out),
        "--image",
        str(episode_dir / "CentralRGB_00010.png"),
        "--command",
        "right",
        "--state",
        "5.0,0.1,0.4,0.0",
    )
    assert r.returncode == 0, r.stderr
    ref = json.loads(r.stdout)
    assert len(ref["stop"]) == 3 and len(ref["attention1"]) == 72 and len(ref["attention2"]) == 72
    assert {"steer", "throttle", "brake"} <= set(ref) and ref["code"] == 4
    assert len(ref["features"]) == 72 * 64 and len(ref["seq"]) == 73 * 64


def test_export_from_checkpoint_and_verify_against_it(tmp_path):
    ckpt = tmp_path / "w.pt"
    assert run_cli("init", "--seed", "2", "--out", str(tmp_path / "a"), "--save-checkpoint", str(ckpt)).returncode == 0
    r = run_cli("export", "--checkpoint", str(ckpt), "--out", str(tmp_path / "b"))
    assert r.returncode == 0, r.stderr
    r = run_cli("verify", "--json", str(tmp_path / "b"))
    assert r.returncode == 0, r.stderr
    assert "not given (--checkpoint FILE)" in json.loads(r.stdout)["torch_reference"]
    r = run_cli("verify", "--json", str(tmp_path / "b"), "--checkpoint", str(ckpt))
    assert r.returncode == 0, r.stderr
    report = json.loads(r.stdout)
    assert report["torch_reference"].startswith("checkpoint ") and max(report["max_abs_diff"].values()) <= 1e-5
    a = json.loads((tmp_path / "a" / "manifest.json").read_text())["files"]
    b = json.loads((tmp_path / "b" / "manifest.json").read_text())["files"]
    assert {k: v["sha256"] for k, v in a.items()} == {k: v["sha256"] for k, v in b.items()}


def test_bad_input_exits_non_zero_with_a_named_error(tmp_path, bundle_dir, episode_dir):
    image = str(episode_dir / "CentralRGB_00000.png")
    r = run_cli("reference", "--bundle", str(bundle_dir), "--image", image, "--command", "u_turn", "--state", "1,0,0,0")
    assert r.returncode == 1 and "unknown command 'u_turn'" in r.stderr
    r = run_cli("reference", "--bundle", str(bundle_dir), "--image", image, "--command", "left", "--state", "1,0,0")
    assert r.returncode == 2 and "argument --state: needs 4" in r.stderr
    r = run_cli("reference", "--bundle", str(bundle_dir), "--image", str(tmp_path / "nope.png"), "--command", "left", "--state", "1,0,0,0")
    assert r.returncode == 1 and "nope.png" in r.stderr
    (tmp_path / "junk.pt").write_bytes(b"junk")
    r = run_cli("export", "--checkpoint", str(tmp_path / "junk.pt"), "--out", str(tmp_path / "x"))
    assert r.returncode == 1 and "junk.pt" in r.stderr and not (tmp_path / "x").exists()
    r = run_cli("verify", str(tmp_path))
    assert r.returncode == 1 and "manifest.json: missing" in r.stderr
    r = run_cli("synth", "--out", str(episode_dir), "--frames", "3")
    assert r.returncode == 1 and "exists" in r.stderr
    assert "Traceback" not in r.stderr


def test_synth_writes_a_readable_episode(tmp_path):
    r = run_cli("synth", "--out", str(tmp_path / "ep"), "--frames", "12", "--seed", "1")
    assert r.returncode == 0, r.stderr
    from statedrive_export.episode import Episode

    assert len(Episode(tmp_path / "ep")) == 12


def test_bench_samples_threads_and_the_onnxruntime_profile(bundle_dir):
    r = run_cli("bench", "--bundle", str(bundle_dir), "--frames", "3", "--warmup", "1", "--threads", "2")
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["threads"] == 2 and len(out["samples"]["pipeline"]) == 3
    r = run_cli("bench", "--bundle", str(bundle_dir), "--frames", "3", "--warmup", "1", "--profile", "--top", "4")
    assert r.returncode == 0, r.stderr
    parts = [line for line in r.stdout.splitlines() if line.startswith("== ")]
    assert [p.split(":")[0] for p in parts] == ["== backbone.onnx", "== follow_lane/stage1.onnx", "== follow_lane/stage2.onnx"]
    rows = [line.split() for line in r.stdout.splitlines() if line.strip() and line.strip()[0].isdigit()]
    assert len(rows) == 12 and all(float(row[0]) >= 0 for row in rows)
    assert "Conv" in {row[2] for row in rows}
    r = run_cli("bench", "--bundle", str(bundle_dir), "--profile", "--command", "reverse")
    assert r.returncode != 0 and "reverse" in r.stderr


# --- the usage text -------------------------------------------------------------

DOCS = Path(__file__).resolve().parents[2] / "docs" / "cli.md"
README = DOCS.parents[1] / "README.md"


def _argparse_flags() -> dict[tuple[str, ...], set[str]]:
    """Every leaf subcommand of ``statedrive-export`` and its long flags."""
    out: dict[tuple[str, ...], set[str]] = {}

    def walk(p: argparse.ArgumentParser, path: tuple[str, ...]) -> None:
        subs = [a for a in p._actions if isinstance(a, argparse._SubParsersAction)]
        if not subs:
            out[path] = {s for a in p._actions for s in a.option_strings if s.startswith("--")}
            return
        for name, child in subs[0].choices.items():
            walk(child, (*path, name))

    walk(cli.parser(), ())
    return out


def _command_lines(text: str) -> list[str]:
    """The ``statedrive-export …`` lines of the indented blocks, with their
    continuation lines; comments dropped."""
    lines: list[str] = []
    ours = False  # whether the last command line was statedrive-export's
    for line in text.splitlines():
        if not line.startswith("    "):
            ours = False
            continue
        code = line[4:].split(" # ")[0].rstrip()
        start = code.lstrip()
        if code.startswith("  ") and start[:1] in ("[", "-"):
            if ours:
                lines[-1] += " " + start
        elif start:
            ours = start.startswith("statedrive-export ")
            if ours:
                lines.append(start)
    return lines


def _parse(line: str) -> tuple[list[tuple[str, ...]], set[str]]:
    paths: list[tuple[str, ...]] = [()]
    for w in line.split()[1:]:
        alts = w.split("|")
        if w.startswith("-") or not all(re.fullmatch(r"[a-z][a-z0-9-]*", a) for a in alts):
            break
        paths = [(*p, a) for p in paths for a in alts]
    return paths, set(re.findall(r"(?<![\w-])--[a-z][a-z0-9-]*", line))


def _check(path: Path, known: dict[tuple[str, ...], set[str]], complete: bool) -> list[str]:
    errors, seen = [], {}
    lines = _command_lines(path.read_text())
    assert lines, f"{path}: no statedrive-export command lines"
    for line in lines:
        cmds, flags = _parse(line)
        for cmd in cmds:
            if cmd not in known:
                # A group ("world …") names no flags of its own.
                group = any(k[: len(cmd)] == cmd for k in known) and not flags
                if not group:
                    errors.append(f"`{line}`: no subcommand {' '.join(cmd)!r}")
                continue
            errors += [f"`{line}`: `{' '.join(cmd)}` has no {f}" for f in sorted(flags - known[cmd] - {"--help"})]
            seen.setdefault(cmd, set()).update(flags)
    if complete:
        for cmd, flags in known.items():
            errors += [f"`{' '.join(cmd)}` {f}: not in {path.name}" for f in sorted(flags - seen.get(cmd, set()) - {"--help", "--debug"})]
    return errors


def test_docs_cli_names_every_subcommand_and_flag_of_statedrive_export_and_nothing_else():
    known = _argparse_flags()
    assert ("world", "collect") in known and "--noise-share" in known[("world", "collect")]
    assert _check(DOCS, known, complete=True) == []


def test_the_readme_names_only_real_statedrive_export_subcommands_and_flags():
    assert _check(README, _argparse_flags(), complete=False) == []


def test_the_readme_is_a_map_of_at_most_150_lines():
    # Everything else goes to docs/: the README says what it is, the two
    # commands, the layers, the CLI in short, the headline figures, the limits.
    assert len(README.read_text().splitlines()) <= 150


def test_a_wrong_flag_in_a_doc_line_is_found(tmp_path):
    doc = tmp_path / "cli.md"
    doc.write_text("    statedrive-export verify DIR --no-such-flag\n    statedrive-export nope --x\n")
    errors = _check(doc, _argparse_flags(), complete=False)
    assert any("has no --no-such-flag" in e for e in errors) and any("no subcommand 'nope'" in e for e in errors)
