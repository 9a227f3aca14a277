"""Fine-tuning a bundle on a customer's own drives, self-supervised.

The targets are the GNSS-aided filter's smoothed velocity (`driftless drive smooth`: the
IMU, every GNSS fix and the standstills, no velocity source, a Rauch-Tung-Striebel pass
backwards), never a truth: what a customer's car records is enough. Samples whose smoothed
sigma exceeds `max_sigma` (a GNSS gap, a filter not converged yet) are not supervised.
The last `validation_fraction` of every drive is held out: the checkpoint kept is the one
with the lowest held-out loss among the periodic evaluations, the starting bundle included,
so a fine-tuning that does not help leaves the bundle's weights as they were.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import subprocess
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from ..drive import OSD_CHANNELS, read_drive
from .data import Sampler, derived_channels, sha256, windows
from .export import export, load_bundle
from .nig import evidential_loss, nig_from_raw, nig_nll
from .train import WINDOW, metrics_from

SMOOTH_EVERY_S = 0.02
"""Seconds between two smoothed velocities: one per OSD sample at 50 Hz."""


def find_binary(explicit: str | None = None) -> str:
    """The driftless binary: `explicit`, $DRIFTLESS, the repository's newer build (release or debug),
    or PATH."""
    for cand in (explicit, os.environ.get("DRIFTLESS")):
        if cand:
            return cand
    repo = Path(__file__).resolve().parents[3]
    builds = [p for p in (repo / "target" / b / "driftless" for b in ("release", "debug")) if p.is_file()]
    if builds:
        return str(max(builds, key=lambda p: p.stat().st_mtime))
    found = shutil.which("driftless")
    if found:
        return found
    raise FileNotFoundError("the driftless binary (cargo build --release, or --driftless PATH)")


def drive_dirs(folder) -> list[Path]:
    """The drive folders (holding drive.json) in `folder`, by name; `folder` itself if it is one."""
    folder = Path(folder)
    if (folder / "drive.json").is_file():
        return [folder]
    dirs = sorted(p for p in folder.iterdir() if (p / "drive.json").is_file())
    if not dirs:
        raise FileNotFoundError(f"{folder}: no drive folders (with drive.json)")
    return dirs


def smoothed_velocity(drive, binary: str, cache: Path) -> dict:
    """`driftless drive smooth` of a drive (cached): columns t, vx_h, vy_h, sigma_vx, sigma_vy, ..."""
    out = cache / f"{Path(drive).name}.smooth.csv"
    src = Path(drive) / "imu.csv"
    if not (out.is_file() and out.stat().st_mtime >= src.stat().st_mtime):
        cache.mkdir(parents=True, exist_ok=True)
        subprocess.run([binary, "drive", "smooth", str(drive), "--out", str(out), "--every", str(SMOOTH_EVERY_S)],
                       check=True, stdout=subprocess.DEVNULL)
    a = np.genfromtxt(out, delimiter=",", names=True)
    return {k: np.atleast_1d(a[k]) for k in a.dtype.names}


def drive_targets(drive, binary: str, cache: Path, max_sigma: float, derived=()):
    """(inputs [N, 9 + len(derived)] float32: the OSD channels, then the `derived` ones of the
    drive's vehicle; target [N, 3] float32): the smoothed vx_h, vy_h at each OSD stamp and
    a mask column (1 where it is supervised: inside the smoothed span, no gap between two smoothed
    rows longer than 3 of their intervals, both sigmas <= max_sigma)."""
    drv = read_drive(drive)
    osd = drv.tables["osd"]
    t = osd[:, 0]
    s = smoothed_velocity(drive, binary, cache)
    ts = s["t"]
    v = np.stack([np.interp(t, ts, s["vx_h"]), np.interp(t, ts, s["vy_h"])], axis=1)
    sigma = np.maximum(np.interp(t, ts, s["sigma_vx"]), np.interp(t, ts, s["sigma_vy"]))
    i = np.clip(np.searchsorted(ts, t), 1, len(ts) - 1)
    gap = ts[i] - ts[i - 1]
    mask = (t >= ts[0]) & (t <= ts[-1]) & (gap <= 3 * SMOOTH_EVERY_S) & (sigma <= max_sigma)
    tgt = np.concatenate([v, mask[:, None].astype(np.float64)], axis=1)
    x = osd[:, 1:]
    if derived:
        x = np.concatenate([x, derived_channels(x, drv.meta["vehicle"], derived)], axis=1)
    return x.astype(np.float32), tgt.astype(np.float32)


def masked_loss(v, nig, mask, lam: float):
    """The training objective (NIG NLL + lam |v - gamma| (2 nu + alpha)) averaged over the
    supervised elements only."""
    gamma, nu, alpha, beta = nig[..., 0:2], nig[..., 2:4], nig[..., 4:6], nig[..., 6:8]
    per = nig_nll(v, gamma, nu, alpha, beta) + lam * (v - gamma).abs() * (2.0 * nu + alpha)
    m = mask.unsqueeze(-1).expand_as(per)
    n = m.sum()
    return (per * m).sum() / n.clamp(min=1.0), n


def normalized(model, nig):
    s, o = model.out_scale, model.out_offset
    return torch.cat([(nig[..., 0:2] - o) / s, nig[..., 2:6], nig[..., 6:8] / (s * s)], dim=-1)


@torch.no_grad()
def held_out(model, items, lam: float, every: int = 10, batch: int = 128):
    """Window-mode NIG, targets and the masked loss over the supervised window ends of `items`."""
    preds, tgts = [], []
    for _, osd, tgt in items:
        ends = np.arange(WINDOW - 1, len(osd), every)
        ends = ends[tgt[ends, 2] > 0.5]
        for k in range(0, len(ends), batch):
            e = ends[k:k + batch]
            preds.append(model(torch.from_numpy(windows(osd, e, WINDOW))).numpy())
            tgts.append(tgt[e, :2])
    if not preds:
        raise ValueError("no supervised held-out window: longer drives, or a larger --max-sigma")
    nig, tgt = np.concatenate(preds), np.concatenate(tgts)
    v = (torch.from_numpy(tgt) - model.out_offset) / model.out_scale
    loss, _, _ = evidential_loss(v, normalized(model, torch.from_numpy(nig)), lam)
    return nig, tgt, float(loss)


def finetune(args) -> Path:
    from tqdm import tqdm

    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    t_start = time.time()
    model, mj = load_bundle(args.bundle)
    arch = mj["architecture"]
    binary = find_binary(args.driftless)
    dirs = drive_dirs(args.drives)
    cache = Path(args.cache) if args.cache else Path(args.out).with_name(Path(args.out).name + ".smoothed")
    train_items, val_items, drives_info = [], [], []
    t_smooth = time.time()
    channels = list(mj["inputs"]["channels"])
    derived = tuple(channels[len(OSD_CHANNELS):])
    if channels[:len(OSD_CHANNELS)] != OSD_CHANNELS:
        raise ValueError(f"{args.bundle}: inputs.channels must begin with the nine OSD channels, got {channels}")
    for d in dirs:
        osd, tgt = drive_targets(d, binary, cache, args.max_sigma, derived)
        cut = int(len(osd) * (1.0 - args.validation_fraction))
        if cut < args.seq_len or len(osd) - cut < WINDOW:
            raise ValueError(f"{d}: {len(osd)} OSD samples, too short to hold out {args.validation_fraction:.0%}")
        train_items.append((d.name, osd[:cut], tgt[:cut]))
        val_items.append((d.name, osd[cut:], tgt[cut:]))
        drives_info.append({"drive": d.name, "samples": int(len(osd)), "minutes": round(len(osd) / 50 / 60, 2),
                            "supervised": round(float(tgt[:, 2].mean()), 4), "held_out_from_sample": cut})
    smooth_wall = time.time() - t_smooth
    minutes_of_driving = sum(d["minutes"] for d in drives_info)
    print(f"{len(dirs)} drives, {minutes_of_driving:.1f} min; smoothed targets in {smooth_wall:.0f} s; "
          f"supervised {np.mean([d['supervised'] for d in drives_info]):.0%}", flush=True)

    if arch == "evc-mamba":
        sup = list(range(args.warmup - 1, args.seq_len, args.stride))
        seq_len = args.seq_len
    else:
        sup = [WINDOW - 1]
        seq_len = WINDOW
    sup_t = torch.tensor(sup)
    sampler = Sampler(train_items, seq_len, args.seed)
    opt = torch.optim.Adam(model.parameters(), lr=args.lr)
    budget = args.minutes * 60.0
    evals = []

    def evaluate(step):
        model.eval()
        _, _, vloss = held_out(model, val_items, args.lam)
        model.train()
        evals.append({"step": step, "elapsed_s": round(time.time() - t0, 1), "held_out_loss": vloss})
        return vloss

    work = Path(tempfile.mkdtemp(prefix="driftless-finetune-"))
    t0 = time.time()
    best = (evaluate(0), 0)
    torch.save(model.state_dict(), work / "best.pt")
    print(f"[eval] step 0 (the bundle) held-out loss {best[0]:.4f}", flush=True)
    step, next_eval = 0, args.eval_minutes * 60.0
    bar = tqdm(total=int(budget), desc=f"finetune {arch}", unit="s", mininterval=30, smoothing=0)
    model.train()
    while time.time() - t0 < budget:
        prog = (time.time() - t0) / budget
        lr = args.lr * 0.5 * (1 + math.cos(math.pi * prog))
        for g in opt.param_groups:
            g["lr"] = lr
        x, y = sampler.batch(args.batch)
        x, y = torch.from_numpy(x), torch.from_numpy(y)
        if arch == "evc-mamba":
            h, _ = model.hidden(x)
            raw, v = model.raw(h[:, sup_t]), y[:, sup_t]
        else:
            raw, v = model.head(model.hidden(x)[:, -1]), y[:, -1]
        nig = nig_from_raw(raw, torch.ones(2), torch.zeros(2))
        vn = (v[..., :2] - model.out_offset) / model.out_scale
        loss, n = masked_loss(vn, nig, v[..., 2], args.lam)
        step += 1
        if n > 0:
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), args.clip)
            opt.step()
        bar.n = int(min(time.time() - t0, budget))
        bar.refresh() if step % 20 == 0 else None
        if time.time() - t0 >= next_eval or time.time() - t0 >= budget:
            vloss = evaluate(step)
            print(f"\n[eval] step {step} held-out loss {vloss:.4f}", flush=True)
            if vloss < best[0]:
                best = (vloss, step)
                torch.save(model.state_dict(), work / "best.pt")
            next_eval += args.eval_minutes * 60.0
    bar.close()
    train_wall = time.time() - t0
    model.load_state_dict(torch.load(work / "best.pt"))
    model.eval()
    nig, tgt, vloss = held_out(model, val_items, args.lam)

    base_name = mj.get("name", Path(args.bundle).name)
    stats = {"mean": mj["inputs"]["mean"], "std": mj["inputs"]["std"],
             "out_offset": mj["output"]["offset"], "out_scale": mj["output"]["scale"]}
    training = dict(mj.get("training", {}))
    training["finetune"] = {
        "from_bundle": str(args.bundle), "from_name": base_name,
        "from_weights_sha256": sha256(Path(args.bundle) / mj.get("files", {}).get("weights", "weights.safetensors")),
        "target": "the GNSS-aided filter's smoothed velocity (driftless drive smooth: IMU, GNSS, standstills, "
                  "no velocity source, Rauch-Tung-Striebel), interpolated to each OSD stamp; no truth",
        "max_sigma_m_s": args.max_sigma, "validation_fraction": args.validation_fraction,
        "minutes": args.minutes, "lr": args.lr, "schedule": "cosine from lr to 0 over the wall-time budget",
        "batch": args.batch, "seq_len": seq_len, "supervised_steps": sup, "lambda": args.lam,
        "seed": args.seed, "threads": args.threads, "steps": step, "best_step": best[1],
        "selection": "lowest held-out loss (smoothed targets of each drive's last part) among the "
                     "evaluations, the starting bundle (step 0) included",
        "evaluations": evals, "drives": drives_info, "minutes_of_driving": round(minutes_of_driving, 2),
        "smooth_wall_s": round(smooth_wall, 1), "train_wall_s": round(train_wall, 1),
        "total_wall_s": round(time.time() - t_start, 1),
    }
    config = {"architecture": arch, "hyper": mj["hyper"], "window": WINDOW, "channels": channels,
              "parameters": sum(p.numel() for p in model.parameters()), "training": training,
              "dataset": {"path": str(args.drives), "drives": {"finetune": [d.name for d in dirs]}},
              "statistics": stats}
    (work / "config.json").write_text(json.dumps(config, indent=2) + "\n")
    held = metrics_from(nig, tgt, vloss)
    held["against"] = "smoothed targets"
    (work / "record.json").write_text(json.dumps({"metrics": {"held_out": held}}, indent=2) + "\n")
    out = Path(args.out)
    export(work, out, name=args.name or out.name, parity_drives=[str(d) for d in dirs[:2]],
           weights=mj.get("weights", {}).get("matrices", "f32"))
    # what the bundle's sigmas are recalibrated and modelled with comes from its base: the
    # customer's drives have no truth to identify them on
    new = json.loads((out / "model.json").read_text())
    for k in ("error_model", "onboard_delay_s"):
        if k in mj:
            new[k] = mj[k]
    if "error_model" in mj:
        new["error_model"]["inherited_from"] = base_name
    (out / "model.json").write_text(json.dumps(new, indent=2) + "\n")
    shutil.rmtree(work, ignore_errors=True)
    print(json.dumps({"bundle": str(out), "best_step": best[1], "steps": step,
                      "held_out_loss": {"bundle": evals[0]["held_out_loss"], "finetuned": vloss},
                      "held_out_vs_smoothed": {k: held[k] for k in ("vx", "vy")},
                      "minutes_of_driving": round(minutes_of_driving, 2),
                      "total_wall_s": training["finetune"]["total_wall_s"]}, indent=2))
    return out
