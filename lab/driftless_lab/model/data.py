"""Training data: the 9 OSD channels (raw SI) and the target (vx_h, vy_h) at every OSD sample."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np

from ..drive import OSD_CHANNELS, SCHEMA, read_drive

TARGET = ["vx_h", "vy_h"]
UNITS = [u for _, u in SCHEMA["osd"][1:]]


def drive_arrays(directory) -> tuple[np.ndarray, np.ndarray]:
    """(osd [N, 9] float32 raw SI in OSD_CHANNELS order, target [N, 2] float32).

    The target is the truth (100 Hz) linearly interpolated to each OSD row's time stamp."""
    drv = read_drive(directory)
    osd = drv.tables["osd"]
    t = osd[:, 0]
    tt = drv.column("truth", "t")
    tgt = np.stack([np.interp(t, tt, drv.column("truth", c)) for c in TARGET], axis=1)
    return osd[:, 1:].astype(np.float32), tgt.astype(np.float32)


def osd_array(directory) -> np.ndarray:
    """The OSD [N, 9] float32 raw SI in OSD_CHANNELS order (no truth needed)."""
    return read_drive(directory).tables["osd"][:, 1:].astype(np.float32)


def sha256(path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def load_dataset(data_dir, cache_dir=None, splits=("train", "validation", "test")):
    """{split: [(name, osd, target), ...]} by split.json; cached as .npz per drive in cache_dir."""
    data_dir = Path(data_dir)
    split = json.loads((data_dir / "split.json").read_text())
    out = {}
    for s in splits:
        items = []
        for name in split[s]:
            cache = Path(cache_dir) / f"{name}.npz" if cache_dir else None
            if cache is not None and cache.is_file() and cache.stat().st_mtime >= (data_dir / name / "osd.csv").stat().st_mtime:
                z = np.load(cache)
                osd, tgt = z["osd"], z["target"]
            else:
                osd, tgt = drive_arrays(data_dir / name)
                if cache is not None:
                    cache.parent.mkdir(parents=True, exist_ok=True)
                    np.savez(cache, osd=osd, target=tgt)
            items.append((name, osd, tgt))
        out[s] = items
    return out


def dataset_info(data_dir) -> dict:
    data_dir = Path(data_dir)
    split = json.loads((data_dir / "split.json").read_text())
    info = {"path": str(data_dir), "split_sha256": sha256(data_dir / "split.json"),
            "drives": {k: split[k] for k in ("train", "validation", "test")}}
    if (data_dir / "dataset.json").is_file():
        info["dataset_sha256"] = sha256(data_dir / "dataset.json")
    return info


def statistics(items):
    """Per-channel mean/std of the inputs and per-axis mean/std of the targets (float64)."""
    osd = np.concatenate([o for _, o, _ in items]).astype(np.float64)
    tgt = np.concatenate([t for _, _, t in items]).astype(np.float64)
    std = osd.std(0)
    std[std < 1e-6] = 1.0
    tstd = tgt.std(0)
    tstd[tstd < 1e-6] = 1.0
    return {"mean": osd.mean(0), "std": std, "out_offset": tgt.mean(0), "out_scale": tstd}


class Sampler:
    """Random sub-sequences of `length` samples, uniform over all valid start positions."""

    def __init__(self, items, length: int, seed: int):
        self.osd = [o for _, o, _ in items]
        self.tgt = [t for _, _, t in items]
        self.length = length
        counts = np.array([max(0, len(o) - length + 1) for o in self.osd], dtype=np.float64)
        self.p = counts / counts.sum()
        self.counts = counts.astype(np.int64)
        self.rng = np.random.default_rng(seed)

    def batch(self, n: int):
        drives = self.rng.choice(len(self.osd), size=n, p=self.p)
        xs, ys = [], []
        for d in drives:
            s = int(self.rng.integers(0, self.counts[d]))
            xs.append(self.osd[d][s:s + self.length])
            ys.append(self.tgt[d][s:s + self.length])
        return np.stack(xs), np.stack(ys)


def windows(osd: np.ndarray, ends: np.ndarray, window: int) -> np.ndarray:
    """[len(ends), window, 9]: the windows ending at (and including) each index in `ends`."""
    idx = ends[:, None] + np.arange(-window + 1, 1)[None, :]
    return osd[idx]
