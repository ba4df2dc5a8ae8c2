"""``statedrive-export``: make, check and query model bundles; generate drives.

Owns argument parsing and error reporting only; the work is in the modules.
Every failure is one ``error: ...`` line on stderr naming the file and field,
and exit status 1 (2 for a malformed command line).

    statedrive-export init --seed N --out DIR [--save-checkpoint PATH]
    statedrive-export export --checkpoint PATH --out DIR
    statedrive-export verify DIR
    statedrive-export reference --bundle DIR --image PNG --command NAME --state SPEED,STEER,THROTTLE,BRAKE
    statedrive-export reference --bundle DIR --requests FILE.jsonl
    statedrive-export bench --bundle DIR [--image PNG] [--frames N]
    statedrive-export synth --out DIR --frames N --seed S
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from .errors import CommandError, ExportError


def _state(text: str) -> list[float]:
    parts = text.split(",")
    if len(parts) != 4:
        raise argparse.ArgumentTypeError(f"--state needs 4 comma-separated numbers (speed,steer,throttle,brake), got {text!r}")
    try:
        values = [float(p) for p in parts]
    except ValueError:
        raise argparse.ArgumentTypeError(f"--state: {text!r} holds a value that is not a number") from None
    if not all(math.isfinite(v) for v in values):
        raise argparse.ArgumentTypeError(f"--state: {text!r} holds a non-finite value")
    return values


def _provenance_init(seed: int) -> dict[str, Any]:
    from .bundle import versions

    return {"source": "init", "seed": seed, "versions": versions()}


def cmd_init(args: argparse.Namespace) -> int:
    from . import checkpoint
    from .bundle import write_bundle
    from .config import ModelConfig
    from .model import build

    agent = build(ModelConfig(), args.seed)
    manifest = write_bundle(agent, args.out, _provenance_init(args.seed))
    if args.save_checkpoint:
        checkpoint.save(agent, args.save_checkpoint, {"seed": args.seed})
    print(f"bundle {args.out}: {len(manifest['files'])} parts, seed {args.seed}")
    return 0


def cmd_export(args: argparse.Namespace) -> int:
    from . import checkpoint
    from .bundle import sha256_file, versions, write_bundle

    agent = checkpoint.load(args.checkpoint)
    prov = {
        "source": "checkpoint",
        "checkpoint": str(Path(args.checkpoint).resolve()),
        "checkpoint_sha256": sha256_file(Path(args.checkpoint)),
        "versions": versions(),
    }
    manifest = write_bundle(agent, args.out, prov)
    print(f"bundle {args.out}: {len(manifest['files'])} parts from {args.checkpoint}")
    return 0


def cmd_verify(args: argparse.Namespace) -> int:
    from .verify import verify

    report = verify(args.bundle)
    if args.json:
        print(json.dumps(report, indent=2))
        return 0
    print(f"bundle {report['bundle']}: format {report['format_version']}, {report['files']} files, hashes ok")
    for rel, outputs in report["outputs"].items():
        diff = report["max_abs_diff"].get(rel)
        tail = f"  torch vs onnxruntime {diff:.2e}" if diff is not None else ""
        print(f"  {rel:24} {outputs}{tail}")
    print(f"torch reference: {report['torch_reference']} (tolerance {report['tolerance']})")
    return 0


def _reference_one(bundle: Any, oracle: Any, image_path: Path, command: str, state: list[float], with_input: bool) -> dict[str, Any]:
    from .episode import load_rgb

    names = [c["name"] for c in bundle.manifest["commands"]]
    if command not in names:
        raise CommandError(f"--command: unknown command {command!r}; this bundle has {names}")
    image = bundle.preprocessing.apply(load_rgb(image_path))
    out = oracle.run(image, state, command)
    out["image"] = str(image_path)
    if with_input:
        out["input"] = [float(v) for v in image.reshape(-1)]
    return out


def cmd_reference(args: argparse.Namespace) -> int:
    from .bundle import check_files, load_manifest
    from .oracle import Oracle

    bundle = load_manifest(args.bundle)
    check_files(bundle)
    oracle = Oracle(bundle)
    if args.requests is None:
        if args.image is None or args.command is None or args.state is None:
            raise ExportError("reference: give --image, --command and --state, or --requests FILE")
        requests = [(args.image, args.command, args.state)]
    else:
        requests = []
        try:
            lines = Path(args.requests).read_text().splitlines()
        except OSError as e:
            raise ExportError(f"{args.requests}: cannot read ({e})") from None
        for n, line in enumerate(lines, 1):
            if not line.strip():
                continue
            try:
                r = json.loads(line)
                requests.append((Path(r["image"]), str(r["command"]), _state(",".join(str(v) for v in r["state"]))))
            except (json.JSONDecodeError, KeyError, TypeError, argparse.ArgumentTypeError) as e:
                raise ExportError(f"{args.requests}:{n}: not a request {{image, command, state}} ({e})") from None
    for image, command, state in requests:
        json.dump(_reference_one(bundle, oracle, image, command, state, args.with_input), sys.stdout)
        sys.stdout.write("\n")
    return 0


def cmd_bench(args: argparse.Namespace) -> int:
    import numpy as np

    from .bundle import check_files, load_manifest
    from .episode import load_rgb
    from .oracle import Oracle, time_pipeline

    bundle = load_manifest(args.bundle)
    check_files(bundle)
    image = bundle.preprocessing.apply(load_rgb(args.image)) if args.image else np.full((3, 88, 200), 0.5, np.float32)
    samples = time_pipeline(Oracle(bundle), image, args.state, args.command, args.frames, args.warmup)
    json.dump({"engine": "onnxruntime", "unit": "us", "samples": samples}, sys.stdout)
    sys.stdout.write("\n")
    return 0


def cmd_synth(args: argparse.Namespace) -> int:
    from .synth import synthesize

    n = synthesize(args.out, args.frames, args.seed)
    print(f"episode {args.out}: {n} frames, seed {args.seed}")
    return 0


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="statedrive-export", description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="cmd", required=True)

    s = sub.add_parser("init", help="export a randomly initialised model (deterministic per seed)")
    s.add_argument("--seed", type=int, required=True)
    s.add_argument("--out", type=Path, required=True)
    s.add_argument("--save-checkpoint", type=Path, help="also save the weights as a checkpoint")
    s.set_defaults(func=cmd_init)

    s = sub.add_parser("export", help="export a trained checkpoint")
    s.add_argument("--checkpoint", type=Path, required=True)
    s.add_argument("--out", type=Path, required=True)
    s.set_defaults(func=cmd_export)

    s = sub.add_parser("verify", help="check hashes, names, shapes, and onnxruntime against torch")
    s.add_argument("bundle", type=Path)
    s.add_argument("--json", action="store_true", help="print the report as JSON")
    s.set_defaults(func=cmd_verify)

    s = sub.add_parser("reference", help="onnxruntime outputs of every part for one frame, as JSON")
    s.add_argument("--bundle", type=Path, required=True)
    s.add_argument("--image", type=Path)
    s.add_argument("--command")
    s.add_argument("--state", type=_state, help="SPEED,STEER,THROTTLE,BRAKE (m/s, then [-1,1], [0,1], [0,1])")
    s.add_argument("--requests", type=Path, help="JSON lines of {image, command, state}: one output line each")
    s.add_argument("--with-input", action="store_true", help="include the preprocessed input tensor")
    s.set_defaults(func=cmd_reference)

    s = sub.add_parser("bench", help="time backbone + stage 1 + stage 2 under onnxruntime (1 thread), JSON samples")
    s.add_argument("--bundle", type=Path, required=True)
    s.add_argument("--image", type=Path)
    s.add_argument("--command", default="follow_lane")
    s.add_argument("--state", type=_state, default=[5.0, 0.0, 0.3, 0.0])
    s.add_argument("--frames", type=int, default=500)
    s.add_argument("--warmup", type=int, default=50)
    s.set_defaults(func=cmd_bench)

    s = sub.add_parser("synth", help="write a generated CARLA100-format episode")
    s.add_argument("--out", type=Path, required=True)
    s.add_argument("--frames", type=int, required=True)
    s.add_argument("--seed", type=int, default=0)
    s.set_defaults(func=cmd_synth)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = parser().parse_args(argv)
    try:
        return int(args.func(args))
    except ExportError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
