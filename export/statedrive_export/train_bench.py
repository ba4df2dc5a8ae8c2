"""Training throughput, side by side: today's step against its compute variants.

Owns `VARIANTS` (named ``[compute]`` settings: bf16 autocast, channels_last,
``torch.compile``, thread counts, and their mixes), `bench` (each variant's
samples/s over the same batches, in alternating rounds, and its quality:
the float32 validation loss after the same steps from the same weights) and
`table` (the Markdown the command prints). ``statedrive-export
train-bench`` runs it.

**How it times.** One run of the data layer, then per round, per variant in
turn: a fresh agent from the config's seed, Adam (`train.optimizer`), ``warmup`` untimed steps
(compilation happens there), then ``steps`` timed steps of the real training
step (`train.losses`, `train._total` with its ``0 · Σp`` term, backward,
the optimizer), on the same batches for every variant, their images paged
in before the first round. The figure is the median over rounds of each round's
samples/s, and its ratio to ``base`` (today's loop: float32, contiguous,
eager, the process's default threads) measured in the same rounds, so that
the machine's load moves both alike.

**Quality.** Each variant trains ``quality_steps`` steps from the same
initial weights on the same batches, and its float32 L_c on a fixed set of
validation rows is compared with ``base``'s; the noise scale is the
difference between ``base`` and ``base`` trained on another batch order
(`NOISE_VARIANT`), so "within noise" is measured, not assumed.

Reads the training data, writes nothing.
"""

from __future__ import annotations

import dataclasses
import statistics
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from . import train
from .model import build
from .train_config import ComputeConfig, TrainConfig

#: The variants a run may name: ``[compute]`` settings over today's defaults.
VARIANTS: dict[str, dict[str, Any]] = {
    "base": {},
    "threads1": {"threads": 1},
    "threads2": {"threads": 2},
    "interop1": {"interop_threads": 1},
    "bf16": {"autocast": "bf16"},
    "channels_last": {"channels_last": True},
    "compile": {"compile": True},
    "bf16+channels_last": {"autocast": "bf16", "channels_last": True},
    "compile+channels_last": {"compile": True, "channels_last": True},
    "compile+bf16": {"compile": True, "autocast": "bf16"},
    "fused_adam": {"fused_optimizer": True},
    "compile+channels_last+fused_adam": {"compile": True, "channels_last": True, "fused_optimizer": True},
}
#: The variant whose batch order differs from base's: the quality noise scale.
NOISE_VARIANT = "base (other order)"


@dataclasses.dataclass
class Result:
    """One variant's figures."""

    name: str
    samples_per_s: list[float]
    val_loss: float | None = None

    @property
    def median(self) -> float:
        return statistics.median(self.samples_per_s) if self.samples_per_s else float("nan")


def _batches(d: train.RunData, n: int, size: int, seed: int) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    return [np.sort(rng.choice(d.train, size=min(size, len(d.train)), replace=False)) for _ in range(n)]


def _variant(cfg: TrainConfig, name: str) -> TrainConfig:
    if name not in VARIANTS:
        raise ValueError(f"unknown variant {name!r}; known: {', '.join(VARIANTS)}")
    return dataclasses.replace(cfg, compute=dataclasses.replace(ComputeConfig(), **VARIANTS[name]))


def _steps(cfg: TrainConfig, d: train.RunData, batches: Sequence[np.ndarray], device: torch.device) -> tuple[torch.nn.Module, list[float]]:
    """Train a fresh agent on ``batches``; the wall time of each step."""
    torch.set_num_threads(_default_threads)
    agent = build(cfg.model, cfg.seed).train()
    for p in agent.ccm.parameters():
        p.requires_grad_(False)
    ccm = agent.ccm.eval()
    train.apply_compute(cfg, agent)
    forward = train.training_forward(cfg, agent)
    params = [p for p in agent.parameters() if p.requires_grad]
    opt = train.optimizer(cfg, params)
    times = []
    for rows in batches:
        t0 = time.perf_counter()
        terms, _ = train.losses(cfg, forward, ccm, d, rows, 0, True, device)
        n = terms.n
        counts = torch.tensor([n, terms.n_ccm, terms.n_stop], dtype=torch.float64)
        loss = train._total(cfg, terms, counts, 1) + 0.0 * sum(p.sum() for p in params)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        times.append(time.perf_counter() - t0)
    return agent, times


def _val_loss(cfg: TrainConfig, agent: torch.nn.Module, d: train.RunData, rows: np.ndarray, device: torch.device) -> float:
    fp32 = dataclasses.replace(cfg, compute=ComputeConfig())
    agent.eval()
    total, n = 0.0, 0.0
    with torch.no_grad():
        for i in range(0, len(rows), 256):
            terms, _ = train.losses(fp32, agent, None, d, rows[i : i + 256], 0, False, device)
            total += float(terms.controls)
            n += terms.n
    agent.train()
    return total / max(n, 1.0)


_default_threads = torch.get_num_threads()


def bench(
    cfg: TrainConfig,
    paths: Sequence[Path],
    variants: Sequence[str],
    steps: int = 20,
    warmup: int = 3,
    rounds: int = 3,
    quality_steps: int = 0,
    log: Callable[[str], None] = print,
) -> tuple[list[Result], dict[str, Any]]:
    """Time ``variants`` (``base`` first, added if missing) side by side."""
    names = ["base", *[v for v in variants if v != "base"]]
    for v in names:
        _variant(cfg, v)
    d = train.load_data(cfg, paths)
    device = torch.device("cpu")
    size = cfg.optim.batch_size
    timed = _batches(d, warmup + steps, size, cfg.seed)
    for rows in timed:  # page the memory-mapped images in before any variant is timed
        _ = int(d.samples.images[rows].sum())
    results = {v: Result(v, []) for v in names}
    for r in range(rounds):
        for v in names:
            _, times = _steps(_variant(cfg, v), d, timed, device)
            rate = size * steps / sum(times[warmup:])
            results[v].samples_per_s.append(rate)
            log(f"train-bench: round {r + 1}/{rounds} {v}: {rate:.1f} samples/s")
    info: dict[str, Any] = {
        "batch": size,
        "steps": steps,
        "warmup": warmup,
        "rounds": rounds,
        "threads": _default_threads,
        "train_samples": len(d.train),
    }
    if quality_steps:
        val = d.val if len(d.val) else d.train
        val = np.sort(np.random.default_rng(cfg.seed + 1).choice(val, size=min(1024, len(val)), replace=False))
        fit = _batches(d, quality_steps, size, cfg.seed + 2)
        for v in names:
            agent, _ = _steps(_variant(cfg, v), d, fit, device)
            results[v].val_loss = _val_loss(cfg, agent, d, val, device)
            log(f"train-bench: {v}: validation L_c {results[v].val_loss:.4f} after {quality_steps} steps")
        agent, _ = _steps(_variant(cfg, "base"), d, _batches(d, quality_steps, size, cfg.seed + 3), device)
        noise = Result(NOISE_VARIANT, [], _val_loss(cfg, agent, d, val, device))
        results[NOISE_VARIANT] = noise
        info["quality_steps"] = quality_steps
        info["val_rows"] = len(val)
    return list(results.values()), info


def table(results: Sequence[Result], info: dict[str, Any]) -> str:
    """The Markdown table: samples/s (median of rounds, min–max), ratio to base, quality."""
    base = next(r for r in results if r.name == "base")
    quality = any(r.val_loss is not None for r in results)
    head = "| variant | samples/s median (min–max) | × base (median of rounds) |"
    rule = "|---|---:|---:|"
    if quality:
        head += f" validation L_c after {info.get('quality_steps')} steps | Δ vs base |"
        rule += "---:|---:|"
    lines = [head, rule]
    for r in results:
        if r.samples_per_s:
            # The ratio is the median of each round's, measured side by side.
            ratio = statistics.median(a / b for a, b in zip(r.samples_per_s, base.samples_per_s))
            row = f"| {r.name} | {r.median:.1f} ({min(r.samples_per_s):.1f}–{max(r.samples_per_s):.1f}) | {ratio:.2f} |"
        else:
            row = f"| {r.name} | – | – |"
        if quality:
            if r.val_loss is None or base.val_loss is None:
                row += " – | – |"
            else:
                row += f" {r.val_loss:.4f} | {r.val_loss - base.val_loss:+.4f} |"
        lines.append(row)
    lines.append("")
    lines.append(
        f"batch {info['batch']}, {info['steps']} timed steps after {info['warmup']} warm-up steps, {info['rounds']} alternating rounds, "
        f"torch {torch.__version__}, {info['threads']} threads by default; the last row's Δ is the noise scale (another batch order)."
        if quality
        else f"batch {info['batch']}, {info['steps']} timed steps after {info['warmup']} warm-up steps, {info['rounds']} alternating rounds, "
        f"torch {torch.__version__}, {info['threads']} threads by default."
    )
    return "\n".join(lines)
