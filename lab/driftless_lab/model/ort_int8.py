"""ONNX Runtime's own int8 for a bundle's `step.onnx`, timed against the f32 graph.

`cargo bench --bench inference` compares the native step with ONNX Runtime running the
bundle's f32 graphs. For an int8 bundle the fairer comparison is ONNX Runtime's own
int8: `quantize_dynamic` turns every MatMul into MatMulInteger with int8 weights and
activations quantized per call (less exact than the native backend's integer products,
which keep 24 bits of every input). This module makes that graph, checks it against the
f32 graph on the bundle's parity inputs, and times both in one process, one thread each,
so that the ratio can be carried over to the Rust benchmark's numbers.
"""

from __future__ import annotations

import json
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np


def _session(path: Path):
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 1
    opts.inter_op_num_threads = 1
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    return ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])


def _stream(sess, rows: np.ndarray) -> np.ndarray:
    """NIG outputs of stepping `rows` (`[L, m]`) from zero state, one row at a time."""
    shapes = {i.name: i.shape for i in sess.get_inputs()}
    state = {name: np.zeros([1 if isinstance(d, str) else d for d in shapes[name]], np.float32)
             for name in ("conv_state", "ssm_state")}
    out = []
    for row in rows:
        nig, conv, ssm = sess.run(None, {"osd": row[None, :].astype(np.float32), **state})
        state = {"conv_state": conv, "ssm_state": ssm}
        out.append(nig[0])
    return np.stack(out)


def _per_step(sess, rows: np.ndarray, reps: int) -> float:
    """Median over `reps` passes of the seconds per step over `rows`."""
    _stream(sess, rows[:20])
    times = []
    for _ in range(reps):
        t = time.perf_counter()
        _stream(sess, rows)
        times.append((time.perf_counter() - t) / len(rows))
    return statistics.median(times)


def compare(bundle: str | Path, reps: int = 5, keep: str | Path | None = None) -> dict:
    """Quantizes `bundle/step.onnx` dynamically to int8 and compares it with the f32 graph."""
    from onnxruntime.quantization import QuantType, quantize_dynamic

    bundle = Path(bundle)
    rows = np.asarray(json.loads((bundle / "parity.json").read_text())["inputs"][0], np.float32)
    with tempfile.TemporaryDirectory() as tmp:
        q_path = Path(keep) if keep else Path(tmp) / "step.int8.onnx"
        quantize_dynamic(str(bundle / "step.onnx"), str(q_path), weight_type=QuantType.QInt8)
        import onnx

        ops = sorted({n.op_type for n in onnx.load(str(q_path)).graph.node})
        f32, int8 = _session(bundle / "step.onnx"), _session(q_path)
        a, b = _stream(f32, rows), _stream(int8, rows)
        # the timings alternate, so that both see the same load on the host
        t_f32, t_int8 = [], []
        for _ in range(2):
            t_f32.append(_per_step(f32, rows, reps))
            t_int8.append(_per_step(int8, rows, reps))
    return {
        "bundle": str(bundle),
        "steps": int(len(rows)),
        "int8_ops": [op for op in ops if "Integer" in op or "Quantize" in op],
        "max_abs_nig_change": float(np.abs(a - b).max()),
        "f32_step_us": 1e6 * min(t_f32),
        "int8_step_us": 1e6 * min(t_int8),
        "f32_over_int8": min(t_f32) / min(t_int8),
    }
