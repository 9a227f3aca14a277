"""Model bundles (docs/model-bundle.md): model.json, weights.safetensors, window.onnx, step.onnx
(Mamba), parity.json and calibration.png, from a checkpoint folder written by `train`."""

from __future__ import annotations

import json
import math
import time
from pathlib import Path

import numpy as np
import torch

from ..drive import OSD_CHANNELS
from .data import DERIVED as DERIVED_CHANNELS, UNITS, TARGET, derived_channels
from .mamba import StepModule
from .nig import ORDER
from .train import RATE_HZ, WINDOW, build_model

FORMAT = "driftless-model/1"
OPSET = 17


def load_checkpoint(ckpt, which="best"):
    ckpt = Path(ckpt)
    config = json.loads((ckpt / "config.json").read_text())
    model = build_model(config["architecture"], config["hyper"])
    model.load_state_dict(torch.load(ckpt / f"{which}.pt", map_location="cpu"))
    model.eval()
    return model, config


def export_window_onnx(model, path, batch: int = 2):
    x = torch.zeros(batch, WINDOW, model.up.in_features)
    with torch.no_grad():
        torch.onnx.export(model, (x,), str(path), input_names=["osd"], output_names=["nig"],
                          dynamic_axes={"osd": {0: "batch"}, "nig": {0: "batch"}},
                          opset_version=OPSET, dynamo=False, do_constant_folding=True)


def export_step_onnx(model, path, batch: int = 2):
    cs, ss = model.zero_state(batch)
    x = torch.zeros(batch, model.up.in_features)
    with torch.no_grad():
        torch.onnx.export(StepModule(model), (x, cs, ss), str(path),
                          input_names=["osd", "conv_state", "ssm_state"],
                          output_names=["nig", "conv_state_out", "ssm_state_out"],
                          dynamic_axes={"osd": {0: "batch"}, "conv_state": {1: "batch"}, "ssm_state": {1: "batch"},
                                        "nig": {0: "batch"}, "conv_state_out": {1: "batch"},
                                        "ssm_state_out": {1: "batch"}},
                          opset_version=OPSET, dynamo=False, do_constant_folding=True)


@torch.no_grad()
def step_sequence(model, seq: torch.Tensor) -> torch.Tensor:
    """PyTorch: step through seq [B, L, 9] from zero state; NIG at every step [B, L, 8]."""
    cs, ss = model.zero_state(seq.shape[0])
    outs = []
    for t in range(seq.shape[1]):
        nig, cs, ss = model.step(seq[:, t], cs, ss)
        outs.append(nig)
    return torch.stack(outs, dim=1)


def _diff(a, b):
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return {"max_abs": float(np.max(np.abs(a - b))),
            "max_rel": float(np.max(np.abs(a - b) / np.maximum(np.abs(b), 1e-6)))}


def check_onnx(model, bundle: Path, seqs: np.ndarray) -> dict:
    """onnxruntime vs PyTorch on seqs [B, 250, 9]: window graph, step graph, 250 steps vs window."""
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 1
    x = torch.from_numpy(seqs.astype(np.float32))
    with torch.no_grad():
        ref = model(x).numpy()
    sess = ort.InferenceSession(str(bundle / "window.onnx"), opts, providers=["CPUExecutionProvider"])
    got = sess.run(["nig"], {"osd": seqs.astype(np.float32)})[0]
    out = {"window_onnx_vs_torch": _diff(got, ref)}
    if (bundle / "step.onnx").is_file():
        st = ort.InferenceSession(str(bundle / "step.onnx"), opts, providers=["CPUExecutionProvider"])
        cs, ss = (t.numpy() for t in model.zero_state(len(seqs)))
        ref_steps = step_sequence(model, x).numpy()
        outs = []
        for t in range(seqs.shape[1]):
            nig, cs, ss = st.run(None, {"osd": seqs[:, t].astype(np.float32), "conv_state": cs, "ssm_state": ss})
            outs.append(nig)
        outs = np.stack(outs, axis=1)
        out["step_onnx_vs_torch_step"] = _diff(outs, ref_steps)
        out["step_onnx_250_vs_torch_window"] = _diff(outs[:, -1], ref)
        out["torch_step_250_vs_torch_window"] = _diff(ref_steps[:, -1], ref)
    return out


def parity_sequences(drives, window=WINDOW, derived=()) -> np.ndarray:
    """Two raw input sequences of `window` rows taken while driving (moving at > 3 m/s throughout):
    the OSD channels, then the `derived` ones of each drive's vehicle."""
    from ..drive import read_drive

    seqs = []
    for k, d in enumerate(drives):
        drv = read_drive(d)
        raw = drv.tables["osd"][:, 1:]
        # derived from the f64 values, as training (data.drive_arrays) and the Rust inputs do
        osd = np.concatenate([raw, derived_channels(raw, drv.meta["vehicle"], derived)], axis=1).astype(np.float32)
        moving = osd[:, 0] > 3.0
        ok = np.array([moving[s:s + window].all() for s in range(0, len(osd) - window)])
        starts = np.flatnonzero(ok)
        if len(starts) == 0:
            raise ValueError(f"{d}: no {window}-sample stretch of driving for the parity sequence")
        # the first drive: the first stretch of driving; the second: the one with the most yaw rate
        if k % 2 == 0:
            s = int(starts[0])
        else:
            yaw = np.convolve(np.abs(osd[:, 2]), np.ones(window), mode="valid")[:len(ok)]
            s = int(starts[np.argmax(yaw[starts])])
        seqs.append(osd[s:s + window])
    return np.stack(seqs).astype(np.float32)


BOUND_DIGITS = 4
DERIVED = ("window_ref", "window_bound", "step_ref", "step_bound", "step_checkpoints", "state_ref", "state_bound")


def _round_up(a) -> list:
    """Bounds as nested lists, each rounded UP to BOUND_DIGITS significant digits (still rigorous)."""
    from decimal import ROUND_CEILING, Decimal

    def up(v: float) -> float:
        if v <= 0 or not math.isfinite(v):
            return v
        d = Decimal(v)  # exact
        q = d.quantize(Decimal(1).scaleb(d.adjusted() - BOUND_DIGITS + 1), rounding=ROUND_CEILING)
        r = float(q)  # the nearest double to q >= v is >= v
        assert r >= v
        return r

    a = np.asarray(a, np.float64)
    return np.vectorize(up, otypes=[np.float64])(a).tolist() if a.size else a.tolist()


def parity_bounds(model, seqs: np.ndarray, streaming: bool, fixed=()) -> dict:
    """The derived parity fields (docs/model-bundle.md) for raw seqs [B, L, 9]: the float64 reference
    and the bound on |any fp32 evaluation - reference| (fp_bounds) of the window output, and for Mamba
    of every step (the smaller of the tight and the forward bound) and of the states after the last
    step (forward bound), flattened per sequence as the step graph's [layers, 1, di, N | K-1].
    `fixed`: the int8 matrices (the native backend's fixed-point rounding included)."""
    from . import fp_bounds as fb

    x = np.asarray(seqs, np.float32).astype(np.float64)
    B = x.shape[0]
    if not streaming:
        ref = fb.TransformerBounds(model, x)
        return {"window_ref": ref.tight.v.tolist(), "window_bound": _round_up(ref.tight.e)}
    ref = fb.MambaBounds(model, x, fixed=fixed)
    step_bound = ref.nig.e.clone()
    step_bound[:, ref.steps] = torch.minimum(step_bound[:, ref.steps], ref.tight.e)
    flat = lambda t: t.transpose(0, 1).reshape(B, -1)  # [layers, B, di, n] -> [B, layers * di * n]
    return {"window_ref": ref.tight.v[:, -1].tolist(), "window_bound": _round_up(ref.tight.e[:, -1]),
            "step_ref": ref.nig.v.tolist(), "step_bound": _round_up(step_bound), "step_checkpoints": ref.steps,
            "state_ref": {"ssm": flat(ref.ssm.v).tolist(), "conv": flat(ref.conv.v).tolist()},
            "state_bound": {"ssm": _round_up(flat(ref.ssm.e)), "conv": _round_up(flat(ref.conv.e))}}


def check_parity_bounds(par: dict, what: str):
    """Raises ValueError unless parity.json's `window_nig` (and `step_nig`) lie within its bounds of its
    reference: the bundle and the model code (or the bound's formulas) disagree."""
    pairs = [("window_nig", "window_ref", "window_bound")]
    if "step_nig" in par:
        pairs.append(("step_nig", "step_ref", "step_bound"))
    for got, ref, bound in pairs:
        g, r, b = (np.asarray(par[k], np.float64) for k in (got, ref, bound))
        if not (g.shape == r.shape == b.shape):
            raise ValueError(f"{what}: {got} {g.shape}, {ref} {r.shape}, {bound} {b.shape}")
        dev = np.abs(g - r)
        if not np.all(dev <= b):
            i = np.unravel_index(int(np.argmax(dev - b)), dev.shape)
            raise ValueError(f"{what}: {got} outside the derived bound of {ref} at {tuple(int(j) for j in i)}: "
                             f"|diff| {dev[i]:.3g} > bound {b[i]:.3g} (got {g[i]!r}, reference {r[i]!r}); "
                             f"the bundle and the model code disagree")


def write_parity(model, path: Path, seqs: np.ndarray, streaming: bool, fixed=()):
    x = torch.from_numpy(seqs)
    with torch.no_grad():
        win = model(x).numpy().astype(np.float64)
    par = {"inputs": seqs.astype(np.float64).tolist(), "window_nig": win.tolist()}
    if streaming:
        par["step_nig"] = step_sequence(model, x).numpy().astype(np.float64).tolist()
    par.update(parity_bounds(model, seqs, streaming, fixed))
    check_parity_bounds(par, str(path))
    path.write_text(json.dumps(par) + "\n")


def load_bundle(bundle):
    """A bundle's model.json and its weights in the PyTorch model (eval mode): (model, model.json)."""
    bundle = Path(bundle)
    mj = json.loads((bundle / "model.json").read_text())
    model = build_model(mj["architecture"], mj["hyper"])
    model.load_state_dict(read_weights(bundle / mj.get("files", {}).get("weights", "weights.safetensors")))
    model.eval()
    return model, mj


def fixed_point_matrices(mj: dict) -> list[str]:
    """The matrices the native backend multiplies in fixed point: model.json `weights.int8_tensors`."""
    return list(mj.get("weights", {}).get("int8_tensors", []))


def update_parity(bundle) -> dict:
    """Recomputes the derived fields of an existing bundle's parity.json from its weights, keeping
    `inputs`, `window_nig`, `step_nig` (the exporting machine's PyTorch outputs) as they are, checks
    that those lie within the new bounds (ValueError if not) and writes parity.json back."""
    bundle = Path(bundle)
    model, mj = load_bundle(bundle)
    path = bundle / "parity.json"
    par = json.loads(path.read_text())
    streaming = mj["architecture"] == "evc-mamba"
    seqs = np.asarray(par["inputs"], np.float32)
    if not np.array_equal(seqs.astype(np.float64), np.asarray(par["inputs"], np.float64)):
        raise ValueError(f"{path}: inputs are not float32 values")
    for k in DERIVED:
        par.pop(k, None)
    par.update(parity_bounds(model, seqs, streaming, fixed_point_matrices(mj)))
    check_parity_bounds(par, str(path))
    path.write_text(json.dumps(par) + "\n")
    wb = np.asarray(par["window_bound"])
    out = {"bundle": str(bundle), "bytes": path.stat().st_size, "max_window_bound": wb.max(0).tolist()}
    if streaming:
        out["max_step_bound"] = np.asarray(par["step_bound"]).max((0, 1)).tolist()
        out["max_state_bound"] = {k: float(np.max(v)) for k, v in par["state_bound"].items()}
    return out


def calibration_plot(cal: dict, path: Path, title: str):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    levels = cal["levels"]
    fig, ax = plt.subplots(figsize=(4.6, 4.2), dpi=110)
    ax.plot([0, 1], [0, 1], "k--", lw=1, label="ideal")
    for axis, c in (("vx", "C0"), ("vy", "C1")):
        r = cal[axis]["pearson_r_sigma_abs_error"]
        ax.plot(levels, cal[axis]["empirical"], "o-", color=c, label=f"$v_{axis[1]}$ (r(σ,|e|) = {r:.2f})")
    ax.set_xlabel("expected coverage (Student-t predictive)")
    ax.set_ylabel("empirical coverage (test)")
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1)
    ax.grid(alpha=0.3)
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=8, loc="upper left")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def f16_weights(model) -> list[str]:
    """Rounds the model's matrices (2-D `...weight` tensors: every projection) to the nearest f16 in place,
    so that the f16 tensors of `weights.safetensors` and the f32 ONNX graphs hold the same values; returns
    their names."""
    names = []
    with torch.no_grad():
        for n, p in model.named_parameters():
            if p.ndim == 2 and n.endswith("weight"):
                p.copy_(p.half().float())
                names.append(n)
    return names


INT8_MATRICES = ("mixer.in_proj.weight", "mixer.out_proj.weight")


def int8_weights(model) -> dict:
    """Quantizes the Mamba blocks' in- and out-projections (nine tenths of the weights) to int8 with one
    power-of-two scale per row (symmetric: the smallest 2^k with max |w| <= 127 * 2^k), in place: each
    weight becomes `q * scale` (exact in f32), the value the ONNX graphs hold. A power of two makes
    `scale * (q . x)` the same bits as `(q * scale) . x`. Returns {name: (q int8, scale f32)}."""
    out = {}
    with torch.no_grad():
        for n, p in model.named_parameters():
            if p.ndim == 2 and n.endswith(INT8_MATRICES):
                amax = p.abs().amax(dim=1)
                scale = torch.exp2(torch.ceil(torch.log2(torch.where(amax > 0, amax / 127.0,
                                                                     torch.ones_like(amax))))).float()
                q = torch.clamp(torch.round(p / scale[:, None]), -127, 127).to(torch.int8)
                p.copy_(q.float() * scale[:, None])
                out[n] = (q, scale)
    return out


def read_weights(path) -> dict:
    """`weights.safetensors` as a float32 state_dict: F16 widened, int8 matrices times their `_scale`."""
    from safetensors.torch import load_file

    raw = load_file(str(path))
    sd = {}
    for k, v in raw.items():
        base = k[:-len("_scale")]
        if k.endswith("_scale") and base in raw and raw[base].dtype == torch.int8:
            continue
        if v.dtype == torch.int8:
            sd[k] = v.float() * raw[k + "_scale"][:, None]
        else:
            sd[k] = v.float()
    return sd


def export(ckpt, out, name=None, which="best", parity_drives=(), weights="f32") -> Path:
    from safetensors.torch import save_file

    t0 = time.time()
    ckpt, out = Path(ckpt), Path(out)
    out.mkdir(parents=True, exist_ok=True)
    model, config = load_checkpoint(ckpt, which)
    record = json.loads((ckpt / "record.json").read_text()) if (ckpt / "record.json").is_file() else {}
    arch = config["architecture"]
    is_mamba = arch == "evc-mamba"
    name = name or out.name
    derived = tuple(config["channels"][len(OSD_CHANNELS):])
    seqs = parity_sequences(parity_drives, derived=derived)
    precision = {"matrices": weights, "f16_tensors": []}
    quantized = {}
    if weights in ("f16", "int8"):
        with torch.no_grad():
            before = model(torch.from_numpy(seqs))
        if weights == "int8":
            quantized = int8_weights(model)
            precision["int8_tensors"] = sorted(quantized)
        precision["f16_tensors"] = [n for n in f16_weights(model) if n not in quantized]
        with torch.no_grad():
            after = model(torch.from_numpy(seqs))
        precision["rounding_effect_on_parity_nig"] = _diff(after, before)
    half = set(precision["f16_tensors"])
    tensors = {}
    for k, v in model.state_dict().items():
        if k in quantized:
            tensors[k] = quantized[k][0].contiguous()
            tensors[k + "_scale"] = quantized[k][1].contiguous()
        else:
            tensors[k] = (v.detach().half() if k in half else v.detach().float()).contiguous()
    save_file(tensors, str(out / "weights.safetensors"), metadata={"format": FORMAT, "architecture": arch})
    export_window_onnx(model, out / "window.onnx")
    if is_mamba:
        export_step_onnx(model, out / "step.onnx")
    elif (out / "step.onnx").exists():
        (out / "step.onnx").unlink()
    write_parity(model, out / "parity.json", seqs, streaming=is_mamba, fixed=sorted(quantized))
    onnx_check = check_onnx(model, out, seqs)
    metrics = record.get("metrics", {})
    cal = metrics.get("test", {}).get("calibration")
    if cal:
        calibration_plot(cal, out / "calibration.png", f"{name} ({arch}), test split, window mode")
    training = dict(config["training"])
    training.update({k: record[k] for k in ("steps", "best_step", "best_validation_loss", "train_wall_s",
                                            "eval_wall_s", "total_wall_s", "sequences_seen") if k in record})
    training["parameters"] = config.get("parameters")
    training["curve"] = record.get("curve", [])
    training["evaluations"] = record.get("evaluations", [])
    training["checkpoint"] = which
    stats = config["statistics"]
    mj = {
        "format": FORMAT,
        "name": name,
        "architecture": arch,
        "hyper": config["hyper"],
        "inputs": {"channels": config["channels"], "units": UNITS + [DERIVED_CHANNELS[d] for d in derived],
                   "mean": stats["mean"], "std": stats["std"],
                   "normalization": "(o - mean) / std, inside the graphs (raw SI values in)"},
        "output": {"frame": "horizontal", "target": TARGET, "head": "nig", "order": ORDER,
                   "scale": [float(v) for v in model.out_scale], "offset": [float(v) for v in model.out_offset],
                   "constraints": "gamma = offset + scale*r0; nu = softplus(r1); alpha = softplus(r2) + 1; "
                                  "beta = softplus(r3) * scale^2 (per axis, physical units)"},
        "sample_rate_hz": RATE_HZ,
        "window": WINDOW,
        "weights": precision,
        "files": {"weights": "weights.safetensors", "window_onnx": "window.onnx",
                  **({"step_onnx": "step.onnx"} if is_mamba else {}), "parity": "parity.json",
                  "calibration": "calibration.png"},
        "onnx": {"opset": OPSET, "exporter": "torch.onnx legacy (TorchScript)", "check": onnx_check},
        "training": training,
        "metrics": metrics,
        "dataset": config["dataset"],
    }
    (out / "model.json").write_text(json.dumps(mj, indent=2) + "\n")
    print(json.dumps({"bundle": str(out), "onnx_check": onnx_check, "seconds": round(time.time() - t0, 1)},
                     indent=2))
    return out
