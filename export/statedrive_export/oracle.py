"""The onnxruntime oracle: run a bundle's parts exactly as the runtime must.

Owns the reference execution of a bundle (one thread, all graph
optimisations), used by ``statedrive-export verify`` and ``reference`` and so
by the Rust runtime's parity tests. It chains the parts the way the vehicle
does: backbone → the commanded branch's stage 1 → its stage 2, and the CCM on
the proposed controls with the current speed. A part onnxruntime cannot load
or run is a `BundleError` naming the file.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import onnxruntime as ort

from .bundle import Bundle
from .errors import BundleError, CommandError, describe, one_line


def session(path: Path, threads: int = 1) -> ort.InferenceSession:
    """One CPU session with every graph optimisation on, ``threads``
    intra-op threads (1: the caller's only) and one inter-op thread."""
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = threads
    opts.inter_op_num_threads = 1
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    try:
        sess = ort.InferenceSession(str(path), sess_options=opts, providers=["CPUExecutionProvider"])
    except Exception as e:  # onnxruntime's own exception types
        raise BundleError(f"{path}: onnxruntime cannot load it ({one_line(e, 300)})") from None
    sess.path = path  # named in the errors of _run
    return sess


def _run(sess: ort.InferenceSession, names: list[str], inputs: dict[str, np.ndarray]) -> list[np.ndarray]:
    try:
        return sess.run(names, inputs)
    except Exception as e:
        raise BundleError(f"{getattr(sess, 'path', 'a part')}: onnxruntime failed to run it ({one_line(e, 300)})") from None


class Oracle:
    """onnxruntime sessions for every part of a bundle."""

    def __init__(self, bundle: Bundle, threads: int = 1) -> None:
        self.bundle = bundle
        m = bundle.manifest
        self.backbone = session(bundle.path(m["backbone"]), threads)
        self.ccm = session(bundle.path(m["ccm"]["file"]), threads)
        self.stage1 = {c["name"]: session(bundle.path(c["stage1"]), threads) for c in m["commands"]}
        self.stage2 = {c["name"]: session(bundle.path(c["stage2"]), threads) for c in m["commands"]}

    def run_part(self, rel: str, inputs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """Run one file of the bundle by its relative path."""
        m = self.bundle.manifest
        if rel == m["backbone"]:
            sess = self.backbone
        elif rel == m["ccm"]["file"]:
            sess = self.ccm
        else:
            name, stage = rel.split("/")
            sess = (self.stage1 if stage == "stage1.onnx" else self.stage2)[name]
        names = [o.name for o in sess.get_outputs()]
        return dict(zip(names, _run(sess, names, inputs)))

    def run(self, image: np.ndarray, state: np.ndarray, command: str) -> dict[str, Any]:
        """image float32 [3, H, W] (preprocessed), state [speed, steer, throttle, brake]."""
        if command not in self.stage1:
            raise CommandError(f"unknown command {describe(command)}; this bundle has {sorted(self.stage1)}")
        image = np.ascontiguousarray(image, dtype=np.float32)[None]
        state = np.asarray(state, dtype=np.float32).reshape(1, 4)
        (features,) = _run(self.backbone, ["features"], {"image": image})
        seq, stop, att1 = _run(self.stage1[command], ["seq", "stop", "attention"], {"features": features, "state": state})
        controls, att2 = _run(self.stage2[command], ["controls", "attention"], {"seq": seq})
        steer, throttle, brake = (float(v) for v in controls[0])
        ccm_in = np.array([[steer, throttle, brake, state[0, 0]]], dtype=np.float32)
        (next_speed,) = _run(self.ccm, ["next_speed"], {"ccm_input": ccm_in})
        return {
            "command": command,
            "code": self.bundle.command_code(command),
            "state": [float(v) for v in state[0]],
            "stop": [float(v) for v in stop[0]],
            "steer": steer,
            "throttle": throttle,
            "brake": brake,
            "attention1": [float(v) for v in att1[0]],
            "attention2": [float(v) for v in att2[0]],
            "ccm_next_speed": float(next_speed[0, 0]),
            "features": [float(v) for v in features.reshape(-1)],
            "seq": [float(v) for v in seq.reshape(-1)],
        }


def time_pipeline(oracle: Oracle, image: np.ndarray, state: np.ndarray, command: str, frames: int, warmup: int) -> dict[str, list[float]]:
    """Per-frame wall time (µs) of backbone, stage 1, stage 2 and their sum.

    The same chain as `Oracle.run`, timed with ``perf_counter_ns`` around each
    ``InferenceSession.run`` (so it includes onnxruntime's Python binding
    overhead, a few µs per call).
    """
    import time

    if command not in oracle.stage1:
        raise CommandError(f"unknown command {describe(command)}; this bundle has {sorted(oracle.stage1)}")
    image = np.ascontiguousarray(image, dtype=np.float32)[None]
    state = np.asarray(state, dtype=np.float32).reshape(1, 4)
    s1, s2 = oracle.stage1[command], oracle.stage2[command]
    out: dict[str, list[float]] = {"backbone": [], "stage1": [], "stage2": [], "pipeline": []}
    for i in range(warmup + frames):
        t0 = time.perf_counter_ns()
        (features,) = _run(oracle.backbone, ["features"], {"image": image})
        t1 = time.perf_counter_ns()
        seq, _stop, _a1 = _run(s1, ["seq", "stop", "attention"], {"features": features, "state": state})
        t2 = time.perf_counter_ns()
        _run(s2, ["controls", "attention"], {"seq": seq})
        t3 = time.perf_counter_ns()
        if i >= warmup:
            out["backbone"].append((t1 - t0) / 1e3)
            out["stage1"].append((t2 - t1) / 1e3)
            out["stage2"].append((t3 - t2) / 1e3)
            out["pipeline"].append((t3 - t0) / 1e3)
    return out


def profile_pipeline(
    bundle: Bundle, image: np.ndarray, state: np.ndarray, command: str, frames: int, warmup: int
) -> list[tuple[str, list[tuple[str, str, float]]]]:
    """onnxruntime's own per-node profile of backbone, stage 1 and stage 2
    (one thread, every graph optimisation): per part, each node of the
    optimised graph with its op and its median kernel time (µs) over the
    last ``frames`` runs, slowest first. Sessions are built with
    ``enable_profiling``; the profile files go to a temporary folder.
    """
    import json
    import tempfile

    m = bundle.manifest
    names = [c["name"] for c in m["commands"]]
    if command not in names:
        raise CommandError(f"unknown command {describe(command)}; this bundle has {sorted(names)}")
    branch = next(c for c in m["commands"] if c["name"] == command)
    parts = [("backbone", m["backbone"]), ("stage1", branch["stage1"]), ("stage2", branch["stage2"])]
    image = np.ascontiguousarray(image, dtype=np.float32)[None]
    state = np.asarray(state, dtype=np.float32).reshape(1, 4)
    with tempfile.TemporaryDirectory() as tmp:
        sessions = {}
        for name, rel in parts:
            opts = ort.SessionOptions()
            opts.intra_op_num_threads = 1
            opts.inter_op_num_threads = 1
            opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
            opts.enable_profiling = True
            opts.profile_file_prefix = str(Path(tmp) / name)
            path = bundle.path(rel)
            try:
                sessions[name] = ort.InferenceSession(str(path), sess_options=opts, providers=["CPUExecutionProvider"])
            except Exception as e:  # onnxruntime's own exception types
                raise BundleError(f"{path}: onnxruntime cannot load it ({one_line(e, 300)})") from None
            sessions[name].path = path
        for _ in range(warmup + frames):
            (features,) = _run(sessions["backbone"], ["features"], {"image": image})
            seq, _stop, _a1 = _run(sessions["stage1"], ["seq", "stop", "attention"], {"features": features, "state": state})
            _run(sessions["stage2"], ["controls", "attention"], {"seq": seq})
        out = []
        for name, rel in parts:
            events = json.loads(Path(sessions[name].end_profiling()).read_text())
            times: dict[str, list[float]] = {}
            ops: dict[str, str] = {}
            for e in events:
                if e.get("cat") == "Node" and str(e.get("name", "")).endswith("_kernel_time"):
                    node = e["name"][: -len("_kernel_time")]
                    times.setdefault(node, []).append(float(e["dur"]))
                    ops[node] = e.get("args", {}).get("op_name", "?")
            nodes = [(node, ops[node], float(np.median(v[-frames:]))) for node, v in times.items()]
            nodes.sort(key=lambda n: -n[2])
            out.append((rel, nodes))
    return out
