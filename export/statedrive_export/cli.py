"""``statedrive-export``: make, check and query model bundles; generate drives.

Owns argument parsing and error reporting only; the work is in the modules.
Every failure is one ``error: ...`` line on stderr naming the file, field or
flag, and exit status 1 (2 for a malformed command line); ``--debug`` shows
the traceback instead. Numbers are range-checked where they are parsed, the
range in the error: seeds 0..2**32-1, ``synth --frames`` 1..100000, ``bench
--frames`` 1..1000000 and ``--warmup`` 0..100000, the state within the ranges
``statedrive infer`` takes (`config.STATE_RANGES`). Every output is strict
JSON: a model output that is not finite is an error naming it.

    statedrive-export [--debug] COMMAND ...
    statedrive-export init --seed N --out DIR [--save-checkpoint PATH]
    statedrive-export export --checkpoint PATH --out DIR
    statedrive-export train-ccm [--config FILE] --data PATH... --out FILE.pt
    statedrive-export train [--config FILE] --data PATH... --out RUN [--resume] [--ccm FILE.pt] [--device auto|cpu|cuda]
    statedrive-export train-bench [--config FILE] --data PATH... [--variants NAME...] [--steps N] [--rounds R] [--quality-steps N]
    statedrive-export diagnose [EPISODE|AGENT_DIR...] [--data PATH...] [--checkpoint CK] [--ticks N]
    statedrive-export runs RUN... [--into FILE... --block NAME [--note TEXT]]
    statedrive-export verify DIR [--checkpoint CK]
    statedrive-export reference --bundle DIR --image PNG --command NAME --state SPEED,STEER,THROTTLE,BRAKE
    statedrive-export reference --bundle DIR --requests FILE.jsonl
    statedrive-export bench --bundle DIR [--image PNG] [--frames N]
    statedrive-export synth --out DIR --frames N --seed S
    statedrive-export explain build-index --data PATH... --bundle DIR --out INDEX [--every N] [--kind auto|flat|ivf|hnsw]
    statedrive-export explain query --index INDEX --bundle DIR --image PNG --command C --state S,S,T,B
        [--location I | --stage 1|2] [--k K] [--report OUT.html]
    statedrive-export explain compare-index --index INDEX [--queries N] [--k K]
    statedrive-export explain analyze --index INDEX --bundle DIR DRIVES... [--stage 1|2] [--k K] [--markdown]
    statedrive-export world collect --town T --weather W --density D --episodes N --seed S
        --format carla100|corl2017 --out DIR [--frames N] [--compact] [--noise [--noise-share P]] [--lateral] [--actuation direct|runtime]
        [--jobs N] [--shard I/N]
    statedrive-export world show --town T --weather W --density D --seed S --seconds T --out PNG
    statedrive-export world plot EPISODE_DIR [--out PNG]
    statedrive-export world score EPISODE_DIR
    statedrive-export world plot-examples OUT
    statedrive-export world tables OUT --into FILE... --block NAME [--note TEXT]

``world`` runs the ``statedrive`` binary built with its ``world`` feature
(``$STATEDRIVE_BIN`` or ``PATH``) and, for ``--format corl2017``, packs its
compact episodes into HDF5 with h5py (`world`).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import signal
import sys
import threading
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, NoReturn

from . import files
from .config import MAX_SEED, STATE_ORDER, STATE_RANGES
from .errors import CommandError, ExportError, describe, one_line

BENCH_FRAMES = (1, 1_000_000)
WARMUP = (0, 100_000)
#: The largest ``--requests`` file read, and the longest line in it.
REQUESTS_LIMIT = 64 * files.MIB
REQUEST_LINE_LIMIT = 64 * files.KIB
_REQUEST_FIELDS = ("image", "command", "state")


class _Parser(argparse.ArgumentParser):
    """argparse whose errors are one ``error: ...`` line (exit status 2), like every other failure."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"error: {one_line(message)} (see {self.prog} --help)\n")


def _share(text: str) -> float:
    """An argparse type: a share from 0 to 1 (never NaN)."""
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{describe(text)} is not a share from 0 to 1") from None
    if not 0.0 <= v <= 1.0:
        raise argparse.ArgumentTypeError(f"{describe(text)} is not a share from 0 to 1")
    return v


def _int_in(lo: int, hi: int) -> Callable[[str], int]:
    """An argparse type: a whole number in ``lo..hi``, the range named in the error."""

    def whole_number(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{describe(text)} is not a whole number in {lo}..{hi}") from None
        if not lo <= v <= hi:
            raise argparse.ArgumentTypeError(f"{describe(v)} is outside {lo}..{hi}")
        return v

    return whole_number


def state_problem(values: Any) -> str | None:
    """What is wrong with a state [speed, steer, throttle, brake], or None."""
    if not isinstance(values, list) or len(values) != len(STATE_ORDER):
        return f"{describe(values)}, expected 4 numbers (speed, steer, throttle, brake)"
    for name, v, (lo, hi) in zip(STATE_ORDER, values, STATE_RANGES):
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            return f"{name} is {describe(v)}, not a number"
        if not lo <= v <= hi:
            return f"{name} {describe(v)} is outside [{lo:g}, {hi:g}]"
    return None


def _state(text: str) -> list[float]:
    parts = text.split(",")
    if len(parts) != 4:
        raise argparse.ArgumentTypeError(f"needs 4 comma-separated numbers (speed,steer,throttle,brake), got {describe(text)}")
    try:
        values = [float(p) for p in parts]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{describe(text)} holds a value that is not a number") from None
    problem = state_problem(values)
    if problem:
        raise argparse.ArgumentTypeError(problem)
    return values


def _check_out(path: Path, flag: str, folder: bool = True) -> None:
    """Refuse an output path below something that is not a folder, or one that
    exists as something the command does not write (a device, a FIFO, a
    link; a file where a folder is written, or the reverse), before any work
    is done."""
    from .files import check_target

    for parent in Path(path).absolute().parents:
        if parent.exists():
            if not parent.is_dir():
                raise ExportError(f"{flag} {path}: {parent} is not a folder")
            break
    try:
        check_target(Path(path), ExportError, folder=folder)
    except ExportError as e:
        raise ExportError(f"{flag} {e}") from None


def _provenance_init(seed: int) -> dict[str, Any]:
    from .bundle import versions

    return {"source": "init", "seed": seed, "versions": versions()}


def cmd_init(args: argparse.Namespace) -> int:
    from . import checkpoint
    from .bundle import write_bundle
    from .config import ModelConfig
    from .model import build

    _check_out(args.out, "--out")
    if args.save_checkpoint:
        _check_out(args.save_checkpoint, "--save-checkpoint", folder=False)
    agent = build(ModelConfig(), args.seed)
    manifest = write_bundle(agent, args.out, _provenance_init(args.seed))
    if args.save_checkpoint:
        checkpoint.save(agent, args.save_checkpoint, {"seed": args.seed})
    print(f"bundle {args.out}: {len(manifest['files'])} parts, seed {args.seed}")
    return 0


def cmd_export(args: argparse.Namespace) -> int:
    from . import checkpoint
    from .bundle import versions, write_bundle
    from .errors import CheckpointError

    _check_out(args.out, "--out")
    from .train import run_provenance

    agent = checkpoint.load(args.checkpoint)
    prov = {
        "source": "checkpoint",
        # Its name and hash, never a machine's path.
        "checkpoint": Path(args.checkpoint).name,
        "checkpoint_sha256": files.sha256(Path(args.checkpoint), checkpoint.LIMIT, CheckpointError),
        "versions": versions(),
    }
    trained = run_provenance(Path(args.checkpoint))
    if trained is not None:
        prov["training"] = trained
    manifest = write_bundle(agent, args.out, prov)
    print(f"bundle {args.out}: {len(manifest['files'])} parts from {args.checkpoint}")
    return 0


def cmd_import_bundle(args: argparse.Namespace) -> int:
    from . import checkpoint
    from .weights import agent_from_bundle

    _check_out(args.out, "--out", folder=False)
    agent, bundle, diffs = agent_from_bundle(args.bundle)
    manifest_sha = files.sha256(bundle.path("manifest.json"), files.MIB, CommandError)
    checkpoint.save(
        agent, args.out, {"imported_from_bundle": {"manifest_sha256": manifest_sha, "provenance": bundle.manifest["provenance"]}}
    )
    worst = max(diffs.values()) if diffs else 0.0
    print(f"checkpoint {args.out}: the weights of bundle {args.bundle}, {len(diffs)} parts, torch vs onnxruntime at most {worst:.2g}")
    return 0


def cmd_train_ccm(args: argparse.Namespace) -> int:
    from .train import load_config, load_data, train_ccm

    cfg = load_config(args.config)
    _check_out(args.out, "--out", folder=False)
    _, report = train_ccm(cfg, load_data(cfg, args.data), args.out, log=lambda m: print(m, file=sys.stderr))
    print(json.dumps(report, allow_nan=False))
    return 0


def cmd_train(args: argparse.Namespace) -> int:
    from .train import load_config, train

    cfg = load_config(args.config)
    _check_out(args.out, "--out")
    metrics = train(cfg, args.data, args.out, resume=args.resume, ccm_path=args.ccm, device=args.device, init=args.init)
    if int(os.environ.get("RANK", "0")) == 0:
        print(json.dumps(metrics, allow_nan=False))
    return 0


def cmd_train_bench(args: argparse.Namespace) -> int:
    from .train import load_config
    from .train_bench import VARIANTS, bench, table

    unknown = [v for v in args.variants if v not in VARIANTS]
    if unknown:
        raise CommandError(f"--variants: unknown {unknown[0]!r}; known: {', '.join(VARIANTS)}")
    cfg = load_config(args.config)
    results, info = bench(
        cfg,
        args.data,
        args.variants,
        steps=args.steps,
        warmup=args.warmup,
        rounds=args.rounds,
        quality_steps=args.quality_steps,
        log=lambda m: print(m, file=sys.stderr, flush=True),
    )
    print(table(results, info))
    return 0


def cmd_diagnose(args: argparse.Namespace) -> int:
    from .diagnose import report, scores

    episodes: list[Path] = []
    for p in args.episodes:
        episodes += [p] if (p / "score.json").is_file() else scores(p)
    samples = None
    if args.data:
        from .train import load_config, load_data

        samples = load_data(load_config(args.config), args.data).samples
    if not episodes and samples is None:
        raise CommandError("give closed-loop episodes (EPISODE or AGENT folders) or --data")
    agent = None
    if args.checkpoint is not None:
        if samples is None:
            raise CommandError("--checkpoint needs --data (the frames the model is run on)")
        from .checkpoint import load

        agent = load(args.checkpoint)
    print(report(episodes, samples, args.ticks, agent))
    return 0


def cmd_runs(args: argparse.Namespace) -> int:
    from .closed_loop import splice_files
    from .drive_eval import runs_table

    text = runs_table(args.runs)
    print(text)
    if args.into:
        if not args.block:
            raise CommandError("--into needs --block")
        splice_files(args.into, args.block, f"{args.note.strip()}\n\n{text}" if args.note else text)
    return 0


def cmd_verify(args: argparse.Namespace) -> int:
    from .verify import verify

    report = verify(args.bundle, args.checkpoint)
    if args.json:
        print(json.dumps(report, indent=2, allow_nan=False))
        return 0
    print(f"bundle {report['bundle']}: format {report['format_version']}, {report['files']} files, hashes ok")
    for rel, outputs in report["outputs"].items():
        diff = report["max_abs_diff"].get(rel)
        tail = f"  torch vs onnxruntime {diff:.2e}" if diff is not None else ""
        print(f"  {rel:24} {outputs}{tail}")
    print(f"torch reference: {report['torch_reference']} (tolerance {report['tolerance']})")
    return 0


def _finite(v: Any) -> bool:
    if isinstance(v, float):
        return math.isfinite(v)
    if isinstance(v, list):
        return all(_finite(x) for x in v)
    return True


def _model_input(bundle: Any, image_path: Path) -> Any:
    """The preprocessed model input of a PNG, or an error naming the file."""
    from .episode import load_rgb
    from .preprocess import PreprocessError

    rgb = load_rgb(image_path)
    try:
        return bundle.preprocessing.apply(rgb)
    except PreprocessError as e:
        raise ExportError(f"{image_path}: {e}") from None


def _reference_one(bundle: Any, oracle: Any, image_path: Path, command: str, state: list[float], with_input: bool) -> dict[str, Any]:
    names = [c["name"] for c in bundle.manifest["commands"]]
    if command not in names:
        raise CommandError(f"--command: unknown command {describe(command)}; this bundle has {names}")
    image = _model_input(bundle, image_path)
    out = oracle.run(image, state, command)
    for key, value in out.items():
        if not _finite(value):
            raise ExportError(f"{image_path}: output {key!r} of the {command} branch is not finite (NaN or infinity)")
    out["image"] = str(image_path)
    if with_input:
        out["input"] = [float(v) for v in image.reshape(-1)]
    return out


def _read_requests(path: Path) -> list[tuple[str, Path, str, list[float]]]:
    """(where, image, command, state) of every non-blank line of a requests file."""
    out = []
    for n, line in files.read_lines(path, REQUESTS_LIMIT, REQUEST_LINE_LIMIT, ExportError):
        if not line.strip():
            continue
        where = f"{path}:{n}"
        r = files.loads(line, where, ExportError)
        if not isinstance(r, dict):
            raise ExportError(f"{where}: {describe(r)} is not a request {{image, command, state}}")
        missing = [k for k in _REQUEST_FIELDS if k not in r]
        unknown = [describe(k) for k in r if k not in _REQUEST_FIELDS]
        if missing or unknown:
            raise ExportError(
                f"{where}: not a request {{image, command, state}} (missing {missing}, unknown {', '.join(unknown) or 'none'})"
            )
        image, command, state = r["image"], r["command"], r["state"]
        if not isinstance(image, str) or not image:
            raise ExportError(f"{where}: field 'image' is {describe(image)}, expected the path of a PNG")
        if not isinstance(command, str):
            raise ExportError(f"{where}: field 'command' is {describe(command)}, expected a command name")
        problem = state_problem(state)
        if problem:
            raise ExportError(f"{where}: field 'state': {problem}")
        out.append((where, Path(image), command, [float(v) for v in state]))
    return out


def cmd_reference(args: argparse.Namespace) -> int:
    from .bundle import check_files, load_manifest
    from .oracle import Oracle

    single = (args.image, args.command, args.state)
    if args.requests is None:
        if any(v is None for v in single):
            raise ExportError("reference: give --image, --command and --state, or --requests FILE")
        requests = [("", args.image, args.command, args.state)]
    else:
        if any(v is not None for v in single):
            raise ExportError("reference: --requests FILE takes no --image, --command or --state")
        requests = _read_requests(args.requests)
    bundle = load_manifest(args.bundle)
    check_files(bundle)
    oracle = Oracle(bundle)
    for where, image, command, state in requests:
        try:
            out = _reference_one(bundle, oracle, image, command, state, args.with_input)
        except ExportError as e:
            raise ExportError(f"{where}: {e}" if where else str(e)) from None
        sys.stdout.write(json.dumps(out, allow_nan=False) + "\n")
    return 0


def cmd_bench(args: argparse.Namespace) -> int:
    import numpy as np

    from .bundle import check_files, load_manifest
    from .oracle import Oracle, time_pipeline

    bundle = load_manifest(args.bundle)
    check_files(bundle)
    image = _model_input(bundle, args.image) if args.image else np.full((3, 88, 200), 0.5, np.float32)
    if args.profile:
        from .oracle import profile_pipeline

        print(
            f"onnxruntime profile: {args.command} branch, 1 thread, {args.frames} frames after {args.warmup} warm-up, median kernel time per node (µs)"
        )
        for rel, nodes in profile_pipeline(bundle, image, args.state, args.command, args.frames, args.warmup):
            total = sum(t for _, _, t in nodes)
            print(f"\n== {rel}: {len(nodes)} nodes, {total:.0f} µs summed over nodes")
            print(f"{'µs':>9} {'share':>6}  {'op':<22} node")
            for node, op, t in nodes[: args.top or None]:
                print(f"{t:9.1f} {100 * t / max(total, 1e-9):5.1f}%  {op:<22} {node}")
        return 0
    samples = time_pipeline(Oracle(bundle, args.threads), image, args.state, args.command, args.frames, args.warmup)
    result = {"engine": "onnxruntime", "unit": "us", "threads": args.threads, "samples": samples}
    sys.stdout.write(json.dumps(result, allow_nan=False) + "\n")
    return 0


def cmd_synth(args: argparse.Namespace) -> int:
    from .synth import synthesize

    _check_out(args.out, "--out")
    n = synthesize(args.out, args.frames, args.seed)
    print(f"episode {args.out}: {n} frames, seed {args.seed} (Town01, ClearNoon, regular traffic)")
    return 0


def _block(text: str) -> str:
    """An argparse type: a tables block's name."""
    import re

    if not re.fullmatch(r"[a-z0-9][a-z0-9-]{0,63}", text):
        raise argparse.ArgumentTypeError(f"{text!r} is not a block name (lower-case letters, digits and -, at most 64)")
    return text


def _shard(text: str) -> tuple[int, int]:
    """An argparse type: ``I/N`` with ``0 <= I < N``."""
    try:
        i, n = (int(v) for v in text.split("/"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{describe(text)} is not I/N") from None
    if not 0 <= i < n:
        raise argparse.ArgumentTypeError(f"shard {i}/{n}: want 0 <= I < N")
    return i, n


def _world_scene(args: argparse.Namespace) -> list[str]:
    return ["--town", args.town, "--weather", args.weather, "--density", args.density, "--seed", str(args.seed)]


def cmd_world_collect(args: argparse.Namespace) -> int:
    import shutil

    from .world import pack_corl2017, run_world

    forward = [*_world_scene(args), "--episodes", str(args.episodes), "--frames", str(args.frames), "--jobs", str(args.jobs)]
    forward += ["--noise"] * args.noise + ["--lateral"] * args.lateral + ["--actuation", args.actuation]
    if args.noise_share is not None:
        if not args.noise:
            raise CommandError("--noise-share: without --noise there is no noise to share out")
        forward += ["--noise-share", repr(args.noise_share)]
    if args.shard:
        forward += ["--shard", f"{args.shard[0]}/{args.shard[1]}"]
    if args.format == "carla100":
        return run_world(["collect", *forward, *(["--compact"] * args.compact), "--out", str(args.out)])
    if args.lateral:
        raise CommandError("--lateral: CoRL2017 files hold the central camera only")
    existing = sorted(args.out.glob("data_*.h5")) if args.out.is_dir() else []
    if existing:
        raise CommandError(f"--out {args.out}: already holds {existing[0].name}; CoRL2017 files are never overwritten")
    tmp = args.out / f".compact-{os.getpid()}"
    try:
        status = run_world(["collect", *forward, "--compact", "--out", str(tmp)])
        if status != 0:
            return status
        summary = pack_corl2017(sorted(tmp.glob("episode_*")), args.out, args.shard or (0, 1))
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    print(json.dumps({"format": "corl2017", "out": str(args.out), **summary}))
    return 0


def cmd_world_plot(args: argparse.Namespace) -> int:
    from .closed_loop import plot_episode

    if args.out is not None:
        _check_out(args.out, "--out", folder=False)
    print(json.dumps({"plot": str(plot_episode(args.episode, args.out))}))
    return 0


def cmd_world_score(args: argparse.Namespace) -> int:
    from .closed_loop import summary

    print(summary(args.episode))
    return 0


def cmd_world_plot_examples(args: argparse.Namespace) -> int:
    from .closed_loop import examples, plot_episode

    plots = [str(plot_episode(ep)) for ep in examples(args.out)]
    print(json.dumps({"plots": plots}))
    return 0


def cmd_world_tables(args: argparse.Namespace) -> int:
    from .closed_loop import splice_files, tables

    text = tables(args.out / "report.md", args.note or "")
    splice_files(args.into, args.block, text)
    for doc in args.into:
        print(f"tables {args.block}: {args.out / 'report.md'} into {doc}", file=sys.stderr)
    return 0


def _explain_setup(args: argparse.Namespace) -> tuple[Any, Any, Any]:
    """The bundle (hashes checked), its onnxruntime oracle and the index built for it."""
    from .bundle import check_files, load_manifest
    from .explain import load_index
    from .oracle import Oracle

    bundle = load_manifest(args.bundle)
    check_files(bundle)
    return bundle, Oracle(bundle), load_index(args.index, bundle)


def cmd_explain_build_index(args: argparse.Namespace) -> int:
    from .explain import build_index

    _check_out(args.out, "--out")
    m = build_index(args.data, args.bundle, args.out, every=args.every, kind=args.kind, progress=sys.stderr.isatty())
    frames = len(m["frames"])
    summary = {k: m[k] for k in ("kind", "vectors", "timing_s", "bytes")}
    print(json.dumps({"index": str(args.out), "frames": frames, "episodes": len(m["episodes"]), **summary}))
    return 0


def cmd_explain_query(args: argparse.Namespace) -> int:
    from .explain import query, write_report

    bundle, oracle, index = _explain_setup(args)
    names = [c["name"] for c in bundle.manifest["commands"]]
    if args.command not in names:
        raise CommandError(f"--command: unknown command {describe(args.command)}; this bundle has {names}")
    if args.report is not None:
        _check_out(args.report, "--report", folder=False)
    r = query(index, bundle, oracle, args.image, args.command, args.state, location=args.location, stage=args.stage, k=args.k)
    if args.report is not None:
        write_report(r, index, bundle, args.report)
        r["report"] = str(args.report)
    print(json.dumps(r, allow_nan=False))
    return 0


def cmd_explain_compare_index(args: argparse.Namespace) -> int:
    from .explain import compare_kinds, load_index

    rows = compare_kinds(load_index(args.index), queries=args.queries, k=args.k)
    print(f"| kind | vectors | build s | MB | query ms (median, 1 thread) | recall@{args.k} vs flat |")
    print("|---|---:|---:|---:|---:|---:|")
    for r in rows:
        print(f"| {r['kind']} | {r['vectors']} | {r['build_s']:.2f} | {r['bytes'] / 2**20:.1f} | {r['query_ms']:.3f} | {r['recall']:.3f} |")
    return 0


def cmd_explain_analyze(args: argparse.Namespace) -> int:
    from .explain import analyze

    bundle, oracle, index = _explain_setup(args)
    from .explain import analysis_table

    result = analyze(index, bundle, oracle, args.drives, k=args.k, stage=args.stage)
    print(analysis_table(result) if args.markdown else json.dumps(result, allow_nan=False), end="" if args.markdown else "\n")
    return 0


def cmd_world_show(args: argparse.Namespace) -> int:
    from .world import run_world

    return run_world(["show", *_world_scene(args), "--seconds", str(args.seconds), "--out", str(args.out)])


def parser() -> argparse.ArgumentParser:
    from .synth import MAX_FRAMES

    p = _Parser(prog="statedrive-export", description=__doc__.split("\n\n")[0])
    p.add_argument("--debug", action="store_true", help="on failure, show the traceback instead of one error line")
    sub = p.add_subparsers(dest="cmd", required=True)
    seed = _int_in(0, MAX_SEED)

    def command(name: str, help: str) -> argparse.ArgumentParser:
        s = sub.add_parser(name, help=help)
        s.add_argument("--debug", action="store_true", default=argparse.SUPPRESS, help="show the traceback on failure")
        return s

    s = command("init", "export a randomly initialised model (deterministic per seed)")
    s.add_argument("--seed", type=seed, required=True, help=f"0..{MAX_SEED}")
    s.add_argument("--out", type=Path, required=True)
    s.add_argument("--save-checkpoint", type=Path, help="also save the weights as a checkpoint")
    s.set_defaults(func=cmd_init)

    s = command("export", "export a trained checkpoint")
    s.add_argument("--checkpoint", type=Path, required=True)
    s.add_argument("--out", type=Path, required=True)
    s.set_defaults(func=cmd_export)

    s = command("import-bundle", "a bundle's weights back into a checkpoint (to fine-tune a model whose checkpoint is gone)")
    s.add_argument("--bundle", type=Path, required=True)
    s.add_argument("--out", type=Path, required=True, help="the checkpoint file to write")
    s.set_defaults(func=cmd_import_bundle)

    def data_args(s: argparse.ArgumentParser) -> None:
        s.add_argument("--config", type=Path, help="a TOML training config (default: the paper's recipe)")
        s.add_argument("--data", type=Path, nargs="+", required=True, help="CARLA100 episode folders or HDF5 files, or folders of them")

    s = command("train-ccm", "pretrain the command coherency module on measurements alone")
    data_args(s)
    s.add_argument("--out", type=Path, required=True, help="the CCM file to write")
    s.set_defaults(func=cmd_train_ccm)

    s = command("train", "train the agent (the paper's recipe or an ablation); torchrun runs it on many processes")
    data_args(s)
    s.add_argument("--out", type=Path, required=True, help="the run folder: checkpoints, metrics, plot, TensorBoard")
    s.add_argument("--resume", action="store_true", help="continue the run in --out from its last checkpoint")
    s.add_argument("--ccm", type=Path, help="a CCM from train-ccm (default: fit one first, into RUN/ccm.pt)")
    s.add_argument(
        "--init", type=Path, help="start from this checkpoint's weights and CCM, with a fresh optimizer (a fine-tune: DAgger's rounds)"
    )
    s.add_argument("--device", choices=("auto", "cpu", "cuda"), default="auto")
    s.set_defaults(func=cmd_train)

    s = command("train-bench", "training samples/s of today's step against its [compute] variants, side by side")
    data_args(s)
    s.add_argument(
        "--variants", nargs="+", default=["base", "bf16", "channels_last", "compile", "threads1"], help="names from train_bench.VARIANTS"
    )
    s.add_argument("--steps", type=_int_in(1, 100000), default=20, help="timed steps per variant and round")
    s.add_argument("--warmup", type=_int_in(0, 100000), default=3, help="untimed steps first (compilation)")
    s.add_argument("--rounds", type=_int_in(1, 1000), default=3)
    s.add_argument(
        "--quality-steps",
        type=_int_in(0, 1000000),
        default=0,
        help="also train each variant this many steps and compare its validation L_c",
    )
    s.set_defaults(func=cmd_train_bench)

    s = command("diagnose", "what the state token holds in closed-loop episodes and in training data; the policy against the shadow expert")
    s.add_argument("episodes", type=Path, nargs="*", help="closed-loop episode folders, or agent folders of them (OUT/AGENT)")
    s.add_argument("--data", type=Path, nargs="+", help="training data (as train takes it)")
    s.add_argument("--config", type=Path, help="the training config the data is read with")
    s.add_argument(
        "--checkpoint",
        type=Path,
        help="a trained model: its pedals where the expert starts braking or moving off, against where it already does",
    )
    s.add_argument("--ticks", type=_int_in(1, 1000), default=12, help="ticks and frames per table")
    s.set_defaults(func=cmd_diagnose)

    s = command("runs", "training runs side by side: the last driven epoch's offline and closed-loop figures (Markdown)")
    s.add_argument("runs", type=Path, nargs="+", help="run folders (their metrics.jsonl)")
    s.add_argument("--into", type=Path, nargs="+", help="also put the table between these files' <!-- tables:BLOCK --> markers")
    s.add_argument("--block", type=_block, help="the block's name")
    s.add_argument("--note", help="a line put before the table")
    s.set_defaults(func=cmd_runs)

    s = command("verify", "check hashes, names, shapes, and onnxruntime against torch")
    s.add_argument("bundle", type=Path)
    s.add_argument(
        "--checkpoint",
        type=Path,
        help="the checkpoint it was exported from (its sha256 must match the provenance's): torch is compared with it",
    )
    s.add_argument("--json", action="store_true", help="print the report as JSON")
    s.set_defaults(func=cmd_verify)

    s = command("reference", "onnxruntime outputs of every part for one frame, as JSON")
    s.add_argument("--bundle", type=Path, required=True)
    s.add_argument("--image", type=Path)
    s.add_argument("--command")
    s.add_argument("--state", type=_state, help="SPEED,STEER,THROTTLE,BRAKE (m/s in [0,100], then [-1,1], [0,1], [0,1])")
    s.add_argument("--requests", type=Path, help="JSON lines of {image, command, state}: one output line each")
    s.add_argument("--with-input", action="store_true", help="include the preprocessed input tensor")
    s.set_defaults(func=cmd_reference)

    s = command("bench", "time backbone + stage 1 + stage 2 under onnxruntime (1 thread by default), JSON samples")
    s.add_argument("--bundle", type=Path, required=True)
    s.add_argument("--image", type=Path)
    s.add_argument("--command", default="follow_lane")
    s.add_argument("--state", type=_state, default=[5.0, 0.0, 0.3, 0.0])
    s.add_argument("--frames", type=_int_in(*BENCH_FRAMES), default=500, help=f"{BENCH_FRAMES[0]}..{BENCH_FRAMES[1]}")
    s.add_argument("--warmup", type=_int_in(*WARMUP), default=50, help=f"{WARMUP[0]}..{WARMUP[1]}")
    s.add_argument("--threads", type=_int_in(1, 64), default=1, help="onnxruntime's intra-op threads, 1..64")
    s.add_argument(
        "--profile", action="store_true", help="instead of the samples, onnxruntime's per-node profile (1 thread), slowest first"
    )
    s.add_argument("--top", type=_int_in(1, 10000), help="with --profile: only the N slowest nodes of each part")
    s.set_defaults(func=cmd_bench)

    s = command("synth", "write one generated CARLA100 episode: the world's Town01, ClearNoon, regular traffic, the expert")
    s.add_argument("--out", type=Path, required=True)
    s.add_argument("--frames", type=_int_in(1, MAX_FRAMES), required=True, help=f"1..{MAX_FRAMES}")
    s.add_argument("--seed", type=seed, default=0, help=f"0..{MAX_SEED}")
    s.set_defaults(func=cmd_synth)

    explain = command("explain", "the ex-post explanation: the k nearest training locations of a frame's most attended one")
    esub = explain.add_subparsers(dest="explain_cmd", required=True)

    def ecommand(name: str, help: str) -> argparse.ArgumentParser:
        e = esub.add_parser(name, help=help)
        e.add_argument("--debug", action="store_true", default=argparse.SUPPRESS, help="show the traceback on failure")
        return e

    e = ecommand("build-index", "the backbone's features at every location of the data's frames, labelled by their segmentation")
    e.add_argument("--data", type=Path, nargs="+", required=True, help="CARLA100 episodes or folders of them, with SegCentral_*.png")
    e.add_argument("--bundle", type=Path, required=True)
    e.add_argument("--out", type=Path, required=True, help="the index folder (must not exist)")
    e.add_argument("--every", type=_int_in(1, 1_000_000), default=1, help="index one frame in N of each episode (default 1)")
    e.add_argument("--kind", choices=("auto", "flat", "ivf", "hnsw"), default="auto", help="auto: exact up to 2M vectors, IVF above")
    e.set_defaults(func=cmd_explain_build_index)

    def query_args(e: argparse.ArgumentParser) -> None:
        e.add_argument("--index", type=Path, required=True)
        e.add_argument("--bundle", type=Path, required=True, help="the bundle the index was built with")
        e.add_argument("--k", type=_int_in(1, 1000), default=10, help="neighbours (default 10)")
        e.add_argument("--stage", type=int, choices=(1, 2), default=1, help="whose attention picks the location (default 1)")

    e = ecommand("query", "explain one frame: its most attended location's nearest training locations and their classes")
    query_args(e)
    e.add_argument("--image", type=Path, required=True, help="a camera frame (800x600) or a model input (200x88)")
    e.add_argument("--command", required=True, help="the branch: follow_lane, left, right or straight")
    e.add_argument("--state", type=_state, required=True, help="SPEED,STEER,THROTTLE,BRAKE (m/s and the previous controls)")
    e.add_argument("--location", type=_int_in(0, 71), help="query this location (0..71) instead of the most attended")
    e.add_argument("--report", type=Path, help="also write an HTML page: the frame, its heatmaps, the neighbours")
    e.set_defaults(func=cmd_explain_query)

    e = ecommand("compare-index", "build each index kind on a flat index's vectors: build time, size, query time, recall")
    e.add_argument("--index", type=Path, required=True)
    e.add_argument("--queries", type=_int_in(1, 100_000), default=500)
    e.add_argument("--k", type=_int_in(1, 1000), default=10)
    e.set_defaults(func=cmd_explain_compare_index)

    e = ecommand("analyze", "the paper's Tab. 7: of the frames where a driven car stands, the share whose neighbours hold each cause")
    query_args(e)
    e.add_argument("drives", type=Path, nargs="+", help="folders of `statedrive world benchmark --record-data` drives")
    e.add_argument("--markdown", action="store_true", help="print the table instead of JSON")
    e.set_defaults(func=cmd_explain_analyze)

    world = command("world", "the driving world (the statedrive binary's world feature): collect datasets, show frames")
    wsub = world.add_subparsers(dest="world_cmd", required=True)

    def scene(w: argparse.ArgumentParser) -> None:
        w.add_argument("--debug", action="store_true", default=argparse.SUPPRESS, help="show the traceback on failure")
        w.add_argument("--town", default="Town01", help="Town01 (training) or Town02 (new)")
        w.add_argument("--weather", default="ClearNoon", help="a CARLA weather id or name (1, 3, 6, 8 training; 10, 14 new)")
        w.add_argument("--density", default="regular", help="empty, regular or dense (NoCrash's counts)")
        w.add_argument("--seed", type=seed, default=1, help=f"0..{MAX_SEED}")
        w.add_argument("--out", type=Path, required=True)

    w = wsub.add_parser("collect", help="drive the expert through episodes and write a dataset")
    scene(w)
    w.add_argument("--episodes", type=_int_in(1, 100_000), default=1, help="1..100000")
    w.add_argument("--frames", type=_int_in(1, 100_000), default=3000, help="the most frames per episode, at 10 Hz")
    w.add_argument("--format", choices=("carla100", "corl2017"), default="carla100")
    w.add_argument("--compact", action="store_true", help="carla100: frames preprocessed to 200 x 88")
    w.add_argument("--noise", action="store_true", help="the data collector's noise on its share of episodes")
    w.add_argument(
        "--noise-share",
        type=_share,
        metavar="P",
        help="with --noise: the share of episodes with lateral (and apart, longitudinal) noise; CARLA100's is 20/102",
    )
    w.add_argument("--lateral", action="store_true", help="carla100: also the +-30 degree cameras")
    w.add_argument(
        "--actuation",
        choices=("direct", "runtime"),
        default="direct",
        help="the expert's controls reach the car as they are, or shaped as the runtime's guard shapes a policy's",
    )
    w.add_argument("--jobs", type=_int_in(1, 256), default=1, help="threads on this machine")
    w.add_argument("--shard", type=_shard, help="I/N: only the episodes numbered I modulo N")
    w.set_defaults(func=cmd_world_collect)

    w = wsub.add_parser("show", help="write a PNG: a camera frame, its segmentation and the town's map")
    scene(w)
    w.add_argument("--seconds", type=float, default=20.0, help="seconds the expert drives first (0..600)")
    w.set_defaults(func=cmd_world_show)

    w = wsub.add_parser("plot", help="plot a closed-loop episode of `statedrive world benchmark` over time")
    w.add_argument("--debug", action="store_true", default=argparse.SUPPRESS, help="show the traceback on failure")
    w.add_argument("episode", type=Path, help="an episode folder: OUT/AGENT/EPISODE")
    w.add_argument("--out", type=Path, help="the PNG (default: EPISODE/plot.png)")
    w.set_defaults(func=cmd_world_plot)

    w = wsub.add_parser("score", help="a closed-loop episode's score in a few lines")
    w.add_argument("--debug", action="store_true", default=argparse.SUPPRESS, help="show the traceback on failure")
    w.add_argument("episode", type=Path, help="an episode folder: OUT/AGENT/EPISODE")
    w.set_defaults(func=cmd_world_score)

    w = wsub.add_parser("plot-examples", help="plot one episode of each outcome per agent of a benchmark's folder")
    w.add_argument("--debug", action="store_true", default=argparse.SUPPRESS, help="show the traceback on failure")
    w.add_argument("out", type=Path, help="the benchmark's --out")
    w.set_defaults(func=cmd_world_plot_examples)

    w = wsub.add_parser("tables", help="put a benchmark's tables (OUT/report.md) between a document's markers")
    w.add_argument("--debug", action="store_true", default=argparse.SUPPRESS, help="show the traceback on failure")
    w.add_argument("out", type=Path, help="the benchmark's --out (its report.md)")
    w.add_argument(
        "--into", type=Path, nargs="+", required=True, help="Markdown files holding <!-- tables:BLOCK --> ... <!-- /tables:BLOCK -->"
    )
    w.add_argument("--block", type=_block, required=True, help="the block's name: lower-case letters, digits and -")
    w.add_argument("--note", help="a line put before the tables (the command, the date, the machine)")
    w.set_defaults(func=cmd_world_tables)
    return p


def _fail(message: str, status: int = 1) -> int:
    print(f"error: {one_line(message)}", file=sys.stderr)
    return status


def main(argv: Sequence[str] | None = None) -> int:
    from .child import Terminated, terminate_on_sigterm

    args = parser().parse_args(argv)
    # SIGTERM becomes an exception while a command runs: its clean-up runs and
    # its children are killed, as on Ctrl-C. The caller's handler comes back after.
    previous = signal.getsignal(signal.SIGTERM) if threading.current_thread() is threading.main_thread() else None
    if previous is not None:
        terminate_on_sigterm()
    try:
        if args.debug:
            return int(args.func(args))
        return _run(args)
    except Terminated:
        return _fail("terminated (SIGTERM)", 143)
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)


def _run(args: argparse.Namespace) -> int:
    try:
        return int(args.func(args))
    except ExportError as e:
        return _fail(str(e))
    except KeyboardInterrupt:
        return _fail("interrupted", 130)
    except BrokenPipeError:  # stdout closed early (`| head`): nothing more goes there
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 1
    except Exception as e:  # the backstop: a failure no check above names
        return _fail(f"{type(e).__name__}: {e} (unexpected: --debug shows the traceback)")


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
