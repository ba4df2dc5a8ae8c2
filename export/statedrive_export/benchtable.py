"""The side-by-side latency table of ``scripts/bench.sh``: onnxruntime and
tract timed on the same bundle and frame, alternating in rounds.

Reads ``WORK/ort-R.json`` and ``WORK/tract-R.json`` for rounds R = 1..N (the
JSON ``statedrive-export bench`` and ``statedrive bench`` print: per part a
list of microsecond samples), pools the rounds per engine and prints p50,
p99 and the tract / onnxruntime ratio of the p50s per part. Each file is
read as strict JSON of at most `LIMIT` bytes (`files`); a malformed one is an
``error:`` line naming it.

With OPS names after ROUNDS, it also reads ``WORK/tract-ops-NAME-R.json``
(``statedrive bench --ops NAME``: the plan with only some of statedrive's
own ops) and prints a second table: per variant the p50 of each part, the
pipeline's p99, and the pipeline's p50 against onnxruntime's and against
the first variant's (``none``, tract's ops only, in ``scripts/bench.sh``).

With ``--peak FILE`` (``statedrive bench --peak``'s JSON: the core's clock
and its multiply-add peak) it also prints where each part sits against the
peak: its FLOPs (`part_flops`, from the paper's model config), each
engine's p50 as GFLOP/s and as a share of the peak.

With ``--threads N`` it also reads ``WORK/ort-tN-R.json`` and
``WORK/tract-tN-R.json`` (both engines with N intra-op threads) and prints
a third table: each engine at one thread and at N, p50 per part and the
pipeline's p99.

    python -m statedrive_export.benchtable WORK ROUNDS [OPS...] [--threads N] [--peak FILE]
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np

from . import files
from .config import ModelConfig
from .errors import ExportError, describe

COMPARED = ("backbone", "stage1", "stage2", "pipeline")
"""Parts both engines time."""
TRACT_ONLY = ("preprocess", "step")
"""Parts only the runtime times (preprocessing is not part of the bundle)."""
LIMIT = 256 * files.MIB
"""The largest bench result read (a million frames of six parts is about 60 MB)."""
MAX_ROUNDS = 1000


def load(work: Path, engine: str, rounds: int) -> dict[str, np.ndarray]:
    """Every round's samples of one engine, pooled per part."""
    pooled: dict[str, list[float]] = {}
    for r in range(1, rounds + 1):
        path = work / f"{engine}-{r}.json"
        try:
            samples = files.read_json(path, LIMIT)["samples"]
        except (ExportError, KeyError, TypeError) as e:
            raise ValueError(f"{path}: not a bench result ({e})") from None
        if not isinstance(samples, dict):
            raise ValueError(f"{path}: field 'samples' is {describe(samples)}, expected an object")
        for part, values in samples.items():
            ok = isinstance(values, list) and all(
                type(v) is float and math.isfinite(v) or type(v) is int and abs(v) < 2**53 for v in values
            )
            if not ok or not values:
                raise ValueError(f"{path}: samples[{describe(part)}] is not a non-empty list of microseconds")
            pooled.setdefault(part, []).extend(values)
    return {part: np.asarray(v, dtype=float) for part, v in pooled.items()}


def table(ort: dict[str, np.ndarray], tract: dict[str, np.ndarray]) -> list[str]:
    """The table's lines (microseconds)."""
    lines = [f"{'part':<12} {'ort p50':>9} {'ort p99':>9} {'tract p50':>10} {'tract p99':>10} {'tract/ort p50':>14}"]
    for part in COMPARED:
        o, t = ort[part], tract[part]
        po, pt = np.percentile(o, 50), np.percentile(t, 50)
        lines.append(f"{part:<12} {po:9.0f} {np.percentile(o, 99):9.0f} {pt:10.0f} {np.percentile(t, 99):10.0f} {pt / po:14.2f}")
    for part in TRACT_ONLY:
        t = tract[part]
        lines.append(f"{part:<12} {'':>9} {'':>9} {np.percentile(t, 50):10.0f} {np.percentile(t, 99):10.0f}")
    lines.append("(microseconds; 'pipeline' = backbone + stage 1 + stage 2; 'step' adds preprocessing of the camera frame)")
    return lines


def ops_table(ort: dict[str, np.ndarray], variants: list[tuple[str, dict[str, np.ndarray]]]) -> list[str]:
    """Per plan variant: each part's p50, the pipeline's p99, the pipeline
    p50 over onnxruntime's and over the first variant's (microseconds)."""
    head = "".join(f" {p + ' p50':>13}" for p in COMPARED)
    lines = [f"{'ops':<10}{head} {'pipeline p99':>13} {'/ ort':>7} {'/ ' + variants[0][0]:>8}"]
    base = np.percentile(variants[0][1]["pipeline"], 50)
    ort_p50 = np.percentile(ort["pipeline"], 50)
    for name, t in variants:
        cells = "".join(f" {np.percentile(t[p], 50):13.0f}" for p in COMPARED)
        p50 = np.percentile(t["pipeline"], 50)
        lines.append(f"{name:<10}{cells} {np.percentile(t['pipeline'], 99):13.0f} {p50 / ort_p50:7.2f} {p50 / base:8.2f}")
    return lines


def part_flops(cfg: ModelConfig | None = None) -> dict[str, int]:
    """FLOPs (2 per multiply-add) of each part at batch 1: the backbone's
    convolutions; each stage's linear layers and attention products over
    N + 1 tokens (stage 1 also projects the N visual tokens), its head on
    token 0; element-wise work not counted."""
    cfg = cfg or ModelConfig()
    h, w, c_in = cfg.image_height, cfg.image_width, 3
    backbone = 0
    for c, k, s in zip(cfg.conv_channels, cfg.conv_kernels, cfg.conv_strides):
        h, w = (h - k) // s + 1, (w - k) // s + 1
        backbone += h * w * c * c_in * k * k
        c_in = c
    t, d, inner = cfg.num_tokens + 1, cfg.dim, cfg.inner_dim
    layer = t * d * 3 * inner + 2 * cfg.heads * t * t * cfg.dim_head + t * inner * d + 2 * t * d * cfg.mlp_dim
    head = d * cfg.head_hidden + cfg.head_hidden * 3
    stage2 = cfg.depth * layer + head
    stage1 = stage2 + cfg.num_tokens * cfg.feature_channels * d
    macs = {"backbone": backbone, "stage1": stage1, "stage2": stage2}
    macs["pipeline"] = sum(macs.values())
    return {k: 2 * v for k, v in macs.items()}


def peak_table(ort: dict[str, np.ndarray], tract: dict[str, np.ndarray], peak: dict) -> list[str]:
    """Per part: MFLOP, and each engine's p50 as GFLOP/s and % of the peak."""
    gf = float(peak["peak_gflops"])
    lines = [f"{'part':<12} {'MFLOP':>7} {'ort GFLOP/s':>12} {'% peak':>7} {'tract GFLOP/s':>14} {'% peak':>7}"]
    for part, flops in part_flops().items():
        o = flops / np.percentile(ort[part], 50) / 1e3
        t = flops / np.percentile(tract[part], 50) / 1e3
        lines.append(f"{part:<12} {flops / 1e6:7.1f} {o:12.1f} {100 * o / gf:7.0f} {t:14.1f} {100 * t / gf:7.0f}")
    lines.append(
        f"(peak {gf:.1f} GFLOP/s: {peak['isa']}, {peak['flops_per_cycle']:.0f} FLOP a cycle at {peak['clock_ghz']} GHz, "
        f"the clock from dependent FMAs; independent FMAs reached {peak['achieved_gflops']} GFLOP/s)"
    )
    return lines


def threads_table(rows: list[tuple[str, dict[str, np.ndarray]]]) -> list[str]:
    """Per engine and thread count: each part's p50, the pipeline's p99 and
    its p99 / p50 (microseconds)."""
    head = "".join(f" {p + ' p50':>13}" for p in COMPARED)
    lines = [f"{'engine':<12}{head} {'pipeline p99':>13} {'p99/p50':>8}"]
    for name, t in rows:
        cells = "".join(f" {np.percentile(t[p], 50):13.0f}" for p in COMPARED)
        p50, p99 = np.percentile(t["pipeline"], 50), np.percentile(t["pipeline"], 99)
        lines.append(f"{name:<12}{cells} {p99:13.0f} {p99 / p50:8.2f}")
    return lines


def main(argv: list[str]) -> int:
    usage = "usage: python -m statedrive_export.benchtable WORK ROUNDS [OPS...] [--threads N] [--peak FILE]"
    args = list(argv)
    peak = None
    if "--peak" in args:
        i = args.index("--peak")
        try:
            peak = files.read_json(Path(args[i + 1]), files.MIB)
            float(peak["peak_gflops"])
        except (IndexError, ExportError, KeyError, TypeError, ValueError) as e:
            print(f"error: --peak wants the JSON of statedrive bench --peak ({e})\n{usage}", file=sys.stderr)
            return 2
        del args[i : i + 2]
    threads = None
    if "--threads" in args:
        i = args.index("--threads")
        try:
            threads = int(args[i + 1])
        except (IndexError, ValueError):
            threads = 0
        if not 2 <= threads <= 64:
            print(f"error: --threads wants a whole number in 2..64\n{usage}", file=sys.stderr)
            return 2
        del args[i : i + 2]
    argv = args
    if len(argv) < 3:
        print(usage, file=sys.stderr)
        return 2
    work = Path(argv[1])
    try:
        rounds = int(argv[2])
    except ValueError:
        rounds = 0
    if not 1 <= rounds <= MAX_ROUNDS:
        print(f"error: ROUNDS: {describe(argv[2])} is not a whole number in 1..{MAX_ROUNDS}", file=sys.stderr)
        return 2
    try:
        ort, tract = load(work, "ort", rounds), load(work, "tract", rounds)
        print("\n".join(table(ort, tract)))
        if peak is not None:
            print()
            print("against the core's peak (statedrive bench --peak):")
            print("\n".join(peak_table(ort, tract, peak)))
        if argv[3:]:
            variants = [(name, load(work, f"tract-ops-{name}", rounds)) for name in argv[3:]]
            print()
            print("statedrive's own ops in tract's plan, each alone (same rounds, alternating):")
            print("\n".join(ops_table(ort, variants)))
        if threads:
            rows = [
                ("ort 1", ort),
                (f"ort {threads}", load(work, f"ort-t{threads}", rounds)),
                ("tract 1", tract),
                (f"tract {threads}", load(work, f"tract-t{threads}", rounds)),
            ]
            print()
            print(f"threads: each engine at 1 and {threads} intra-op threads (same rounds, alternating; tract's not pinned):")
            print("\n".join(threads_table(rows)))
    except (ValueError, KeyError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
