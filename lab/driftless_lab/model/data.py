"""Training data: the 9 OSD channels (raw SI) and the target (vx_h, vy_h) at every OSD sample."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np

from ..drive import OSD_CHANNELS, SCHEMA, read_drive

TARGET = ["vx_h", "vy_h"]
UNITS = [u for _, u in SCHEMA["osd"][1:]]


#: Channels derived from the OSD and the vehicle's geometry (drive.json `vehicle`), which a model
#: conditioned on the vehicle reads after the nine OSD channels (docs/model-bundle.md): name, unit.
DERIVED = {
    # the road-wheel angle over the wheelbase: the path's curvature of a car without slip
    "steer_curvature": "1/m",
    # the rear wheels' speed difference over the rear track: a yaw rate with the car's own track
    "wheel_yaw_rate": "rad/s",
    # the yaw rate times the CoG's distance to the rear axle: the CoG's lateral velocity without slip
    "kinematic_vy": "m/s",
}


def derived_channels(osd: np.ndarray, vehicle: dict, names) -> np.ndarray:
    """[N, len(names)] float32: the DERIVED channels `names` of raw OSD rows [N, 9] (OSD_CHANNELS order)
    for a vehicle (drive.json `vehicle`: wheelbase_m, cog_to_front_axle_m, steering_ratio, track_rear_m)."""
    ch = {c: osd[:, i].astype(np.float64) for i, c in enumerate(OSD_CHANNELS)}
    out = []
    for n in names:
        if n == "steer_curvature":
            v = np.tan(ch["steering_wheel_angle"] / vehicle["steering_ratio"]) / vehicle["wheelbase_m"]
        elif n == "wheel_yaw_rate":
            v = (ch["wheel_speed_rr"] - ch["wheel_speed_rl"]) / vehicle["track_rear_m"]
        elif n == "kinematic_vy":
            v = ch["yaw_rate"] * (vehicle["wheelbase_m"] - vehicle["cog_to_front_axle_m"])
        else:
            raise ValueError(f"unknown derived channel {n!r} (known: {', '.join(DERIVED)})")
        out.append(v)
    return np.stack(out, axis=1).astype(np.float32) if out else np.zeros((len(osd), 0), np.float32)


def drive_arrays(directory, derived=()) -> tuple[np.ndarray, np.ndarray]:
    """(inputs [N, 9 + len(derived)] float32 raw SI: OSD_CHANNELS then `derived`, target [N, 2] float32).

    The target is the truth (100 Hz) linearly interpolated to each OSD row's time stamp."""
    drv = read_drive(directory)
    osd = drv.tables["osd"]
    t = osd[:, 0]
    tt = drv.column("truth", "t")
    tgt = np.stack([np.interp(t, tt, drv.column("truth", c)) for c in TARGET], axis=1)
    x = osd[:, 1:].astype(np.float32)
    if derived:
        x = np.concatenate([x, derived_channels(osd[:, 1:], drv.meta["vehicle"], derived)], axis=1)
    return x, tgt.astype(np.float32)


def osd_array(directory) -> np.ndarray:
    """The OSD [N, 9] float32 raw SI in OSD_CHANNELS order (no truth needed)."""
    return read_drive(directory).tables["osd"][:, 1:].astype(np.float32)


def sha256(path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def load_dataset(data_dir, cache_dir=None, splits=("train", "validation", "test"), derived=()):
    """{split: [(name, inputs, target), ...]} by split.json; cached as .npz per drive in cache_dir
    (the derived channels' names in the file name)."""
    data_dir = Path(data_dir)
    split = json.loads((data_dir / "split.json").read_text())
    out = {}
    for s in splits:
        items = []
        for name in split[s]:
            tag = "".join(f"+{d}" for d in derived)
            cache = Path(cache_dir) / f"{name}{tag}.npz" if cache_dir else None
            if cache is not None and cache.is_file() and cache.stat().st_mtime >= (data_dir / name / "osd.csv").stat().st_mtime:
                z = np.load(cache)
                osd, tgt = z["osd"], z["target"]
            else:
                osd, tgt = drive_arrays(data_dir / name, derived)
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
