"""Training of EVC-Mamba and the Transformer baseline (CPU), model selection on validation, test metrics.

A checkpoint folder holds `config.json` (architecture, hyper-parameters, every training choice),
`best.pt` (state_dict of the best validation checkpoint), `record.json` (curves, metrics, wall
time) and `test_predictions.npz` (window-mode NIG on test, for the calibration plot).
"""

from __future__ import annotations

import json
import math
import platform
import time
from pathlib import Path

import numpy as np
import torch

from ..drive import OSD_CHANNELS
from .data import Sampler, dataset_info, load_dataset, statistics, windows
from .mamba import EVCMamba
from .nig import evidential_loss, nig_from_raw, predictive
from .transformer import TransformerVS

WINDOW = 250
RATE_HZ = 50


def build_model(arch: str, hyper: dict):
    if arch == "evc-mamba":
        keys = ("d_model", "n_layers", "d_state", "d_conv", "expand", "dt_rank", "n_inputs")
        return EVCMamba(**{k: hyper[k] for k in keys if k in hyper})
    if arch == "transformer":
        keys = ("d_model", "n_layers", "n_heads", "d_ff", "dropout", "n_inputs")
        return TransformerVS(window=WINDOW, **{k: hyper[k] for k in keys if k in hyper})
    raise ValueError(f"unknown architecture {arch!r}")


def set_statistics(model, stats):
    with torch.no_grad():
        model.norm_mean.copy_(torch.as_tensor(stats["mean"], dtype=torch.float32))
        model.norm_std.copy_(torch.as_tensor(stats["std"], dtype=torch.float32))
        model.out_scale.copy_(torch.as_tensor(stats["out_scale"], dtype=torch.float32))
        model.out_offset.copy_(torch.as_tensor(stats["out_offset"], dtype=torch.float32))


def normalized_nig(model, nig):
    """Physical NIG -> the same distribution in normalized target units."""
    s, o = model.out_scale, model.out_offset
    return torch.cat([(nig[..., 0:2] - o) / s, nig[..., 2:6], nig[..., 6:8] / (s * s)], dim=-1)


def _axis_metrics(err):
    return {"mae": float(np.mean(np.abs(err))), "rmse": float(np.sqrt(np.mean(err ** 2)))}


def metrics_from(nig: np.ndarray, target: np.ndarray, loss: float | None = None) -> dict:
    err = nig[:, 0:2] - target
    m = {"vx": _axis_metrics(err[:, 0]), "vy": _axis_metrics(err[:, 1]), "samples": int(len(err))}
    if loss is not None:
        m["loss"] = loss
    return m


@torch.no_grad()
def predict_windows(model, items, every: int, batch: int = 128, progress=False, desc="windows"):
    """Window mode: NIG [n, 8] and target [n, 2] for windows ending at every `every`-th sample."""
    from tqdm import tqdm

    preds, tgts = [], []
    jobs = []
    for _, osd, tgt in items:
        ends = np.arange(WINDOW - 1, len(osd), every)
        for i in range(0, len(ends), batch):
            jobs.append((osd, tgt, ends[i:i + batch]))
    for osd, tgt, e in tqdm(jobs, desc=desc, disable=not progress, mininterval=10):
        preds.append(model(torch.from_numpy(windows(osd, e, WINDOW))).numpy())
        tgts.append(tgt[e])
    return np.concatenate(preds), np.concatenate(tgts)


@torch.no_grad()
def predict_streaming(model, items, segment: int = 3000, skip: int = WINDOW):
    """Streaming: each whole drive from zero state (parallel scan, state carried over segments of
    `segment` samples); NIG and target for every sample after the first `skip`."""
    preds, tgts = [], []
    for _, osd, tgt in items:
        x = torch.from_numpy(osd).unsqueeze(0)
        state = None
        outs = []
        for s in range(0, len(osd), segment):
            nig, state = model.forward_seq(x[:, s:s + segment], state)
            outs.append(nig[0].numpy())
        preds.append(np.concatenate(outs)[skip:])
        tgts.append(tgt[skip:])
    return np.concatenate(preds), np.concatenate(tgts)


def loss_np(model, nig, tgt, lam):
    with torch.no_grad():
        nig_t = torch.from_numpy(nig)
        v = (torch.from_numpy(tgt) - model.out_offset) / model.out_scale
        return float(evidential_loss(v, normalized_nig(model, nig_t), lam)[0])


def calibration(nig: np.ndarray, target: np.ndarray, levels=None) -> dict:
    """Expected vs empirical coverage per axis (central intervals of the Student-t predictive),
    and Pearson r of the predicted total sigma vs |error|."""
    from scipy import stats

    levels = np.arange(0.1, 0.91, 0.1) if levels is None else np.asarray(levels)
    g, nu, al, be = nig[:, 0:2], nig[:, 2:4], nig[:, 4:6], nig[:, 6:8]
    df = 2 * al
    scale = np.sqrt(be * (1 + nu) / (nu * al))
    total_sigma = np.sqrt(be / (al - 1) * (1 + 1 / nu))
    err = np.abs(target - g)
    out = {"levels": [round(float(p), 2) for p in levels]}
    for k, ax in enumerate(("vx", "vy")):
        cov = []
        for p in levels:
            half = stats.t.ppf(0.5 + p / 2, df[:, k]) * scale[:, k]
            cov.append(float(np.mean(err[:, k] <= half)))
        r = float(np.corrcoef(total_sigma[:, k], err[:, k])[0, 1])
        out[ax] = {"empirical": cov, "pearson_r_sigma_abs_error": r,
                   "mean_sigma": float(total_sigma[:, k].mean()),
                   "rms_error": float(np.sqrt(np.mean(err[:, k] ** 2)))}
    return out


def train(args) -> Path:
    from tqdm import tqdm

    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t_start = time.time()
    derived = tuple(getattr(args, "derived", None) or ())
    data = load_dataset(args.data, cache_dir=args.cache, derived=derived)
    stats = statistics(data["train"])
    arch = args.arch
    if arch == "evc-mamba":
        hyper = {"d_model": args.d_model, "n_layers": args.layers, "d_state": 16, "d_conv": 4, "expand": 2}
        seq_len = args.seq_len
    else:
        hyper = {"d_model": args.d_model, "n_layers": args.layers, "n_heads": args.heads,
                 "d_ff": args.d_ff or 2 * args.d_model, "dropout": args.dropout}
        seq_len = WINDOW
    if derived:
        hyper["n_inputs"] = len(OSD_CHANNELS) + len(derived)
    model = build_model(arch, hyper)
    hyper = dict(model.hyper)
    if derived:
        hyper["n_inputs"] = len(OSD_CHANNELS) + len(derived)
    set_statistics(model, stats)
    if arch == "evc-mamba":
        sup = list(range(args.warmup - 1, seq_len, args.stride))
        if WINDOW - 1 not in sup and WINDOW - 1 < seq_len:
            sup.append(WINDOW - 1)
        sup = sorted(set(sup))
    else:
        sup = [WINDOW - 1]
    n_params = sum(p.numel() for p in model.parameters())
    config = {
        "architecture": arch, "hyper": hyper, "window": WINDOW, "sample_rate_hz": RATE_HZ,
        "channels": OSD_CHANNELS + list(derived), "parameters": n_params,
        "training": {
            "budget_minutes": args.minutes, "batch": args.batch, "seq_len": seq_len,
            "supervised_steps": sup if arch == "evc-mamba" else [WINDOW - 1],
            "warmup_steps_unsupervised": args.warmup if arch == "evc-mamba" else None,
            "supervision_stride": args.stride if arch == "evc-mamba" else None,
            "start_state": "zero state at the start of every training sequence",
            "optimizer": "Adam", "lr": args.lr, "betas": [0.9, 0.999], "weight_decay": 0.0,
            "schedule": f"linear warm-up over {args.lr_warmup} steps, then cosine from lr to 0 over the wall-time "
                        "budget (progress = elapsed / budget)",
            "lr_warmup_steps": args.lr_warmup, "grad_clip_norm": args.clip,
            "loss": "mean over supervised steps and both axes of NIG NLL + lambda*|v-gamma|*(2nu+alpha), "
                    "in normalized target units (head with scale 1, offset 0; v normalized by the train "
                    "split's target mean/std)",
            "lambda": args.lam, "seed": args.seed, "threads": args.threads,
            "selection": "best validation window-mode loss (same objective) among the periodic evaluations",
            "eval_every_minutes": args.eval_minutes,
            "validation_windows_every": args.val_every,
            "test_windows_every": args.test_every,
            "sampling": "sub-sequences uniform over all start positions of all train drives",
            "target": "truth vx_h, vy_h linearly interpolated to each OSD row's time stamp",
            "torch": torch.__version__, "python": platform.python_version(),
        },
        "dataset": dataset_info(args.data),
        "statistics": {k: [float(x) for x in v] for k, v in stats.items()},
    }
    (out / "config.json").write_text(json.dumps(config, indent=2) + "\n")
    print(f"{arch}: {n_params} parameters, hyper {hyper}, supervised steps {sup}", flush=True)

    sampler = Sampler(data["train"], seq_len, args.seed)
    opt = torch.optim.Adam(model.parameters(), lr=args.lr)
    sup_t = torch.tensor(sup)
    budget = args.minutes * 60.0
    curve, evals = [], []
    best = (math.inf, None)
    t0 = time.time()
    next_eval = args.eval_minutes * 60.0
    step = 0
    run_loss, run_n = 0.0, 0
    bar = tqdm(total=int(budget), desc=f"train {arch}", unit="s", mininterval=30, smoothing=0)

    def evaluate(final=False):
        model.eval()
        nig, tgt = predict_windows(model, data["validation"], args.val_every)
        vloss = loss_np(model, nig, tgt, args.lam)
        e = {"step": step, "elapsed_s": round(time.time() - t0, 1),
             "train_loss": run_loss / max(run_n, 1), "validation": metrics_from(nig, tgt, vloss)}
        if arch == "evc-mamba":
            snig, stgt = predict_streaming(model, data["validation"])
            e["validation_streaming"] = metrics_from(snig, stgt, loss_np(model, snig, stgt, args.lam))
        model.train()
        return e, vloss

    model.train()
    while True:
        elapsed = time.time() - t0
        if elapsed >= budget:
            break
        prog = elapsed / budget
        lr = args.lr * min(1.0, (step + 1) / args.lr_warmup) * 0.5 * (1 + math.cos(math.pi * prog))
        for g in opt.param_groups:
            g["lr"] = lr
        x, y = sampler.batch(args.batch)
        x = torch.from_numpy(x)
        y = torch.from_numpy(y)
        if arch == "evc-mamba":
            h, _ = model.hidden(x)
            raw = model.raw(h[:, sup_t])
            v = y[:, sup_t]
        else:
            raw = model.head(model.hidden(x)[:, -1])
            v = y[:, -1]
        nig = nig_from_raw(raw, torch.ones(2), torch.zeros(2))
        vn = (v - model.out_offset) / model.out_scale
        loss, nll, reg = evidential_loss(vn, nig, args.lam)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        gn = torch.nn.utils.clip_grad_norm_(model.parameters(), args.clip)
        opt.step()
        step += 1
        run_loss += loss.item()
        run_n += 1
        bar.n = int(min(time.time() - t0, budget))
        bar.set_postfix(step=step, loss=f"{run_loss / run_n:.3f}", lr=f"{lr:.2e}", refresh=False)
        bar.refresh() if step % 20 == 0 else None
        if time.time() - t0 >= next_eval:
            e, vloss = evaluate()
            e["lr"] = lr
            evals.append(e)
            print(f"\n[eval] step {step} train {e['train_loss']:.4f} val {vloss:.4f} "
                  f"vx mae {e['validation']['vx']['mae']:.4f} vy mae {e['validation']['vy']['mae']:.4f}", flush=True)
            curve.append({"step": step, "train_loss": e["train_loss"], "validation_loss": vloss})
            run_loss, run_n = 0.0, 0
            if vloss < best[0]:
                best = (vloss, step)
                torch.save(model.state_dict(), out / "best.pt")
            next_eval += args.eval_minutes * 60.0
            (out / "record.json").write_text(json.dumps({"evaluations": evals}, indent=2) + "\n")
    bar.close()
    train_wall = time.time() - t0
    if run_n:
        e, vloss = evaluate()
        evals.append(e)
        curve.append({"step": step, "train_loss": e["train_loss"], "validation_loss": vloss})
        if vloss < best[0]:
            best = (vloss, step)
            torch.save(model.state_dict(), out / "best.pt")
    torch.save(model.state_dict(), out / "last.pt")
    model.load_state_dict(torch.load(out / "best.pt"))
    model.eval()
    t1 = time.time()
    val_nig, val_tgt = predict_windows(model, data["validation"], args.val_every)
    metrics = {"validation": {"window": metrics_from(val_nig, val_tgt, loss_np(model, val_nig, val_tgt, args.lam))}}
    nig, tgt = predict_windows(model, data["test"], args.test_every, progress=True, desc="test windows")
    metrics["test"] = {"window": metrics_from(nig, tgt, loss_np(model, nig, tgt, args.lam))}
    metrics["test"]["window"]["windows_every"] = args.test_every
    metrics["test"]["calibration"] = calibration(nig, tgt)
    np.savez(out / "test_predictions.npz", nig=nig, target=tgt)
    if arch == "evc-mamba":
        snig, stgt = predict_streaming(model, data["validation"])
        metrics["validation"]["streaming"] = metrics_from(snig, stgt, loss_np(model, snig, stgt, args.lam))
        snig, stgt = predict_streaming(model, data["test"])
        metrics["test"]["streaming"] = metrics_from(snig, stgt, loss_np(model, snig, stgt, args.lam))
        metrics["test"]["streaming"]["skip_first_samples"] = WINDOW
    record = {"best_step": best[1], "best_validation_loss": best[0], "steps": step,
              "train_wall_s": round(train_wall, 1), "eval_wall_s": round(time.time() - t1, 1),
              "total_wall_s": round(time.time() - t_start, 1), "sequences_seen": step * args.batch,
              "curve": curve, "evaluations": evals, "metrics": metrics}
    (out / "record.json").write_text(json.dumps(record, indent=2) + "\n")
    print(json.dumps({"best_step": best[1], "steps": step, "metrics": {k: v for k, v in metrics["test"].items()
                                                                       if k != "calibration"}}, indent=2))
    return out
