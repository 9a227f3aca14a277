"""Reader and writer of the drive format `driftless-drive/1` (docs/drive-format.md).

Strict like the Rust reader: a missing or unknown column, a bad unit in drive.json, an
empty, non-numeric or non-finite value, or a `t` that does not strictly increase is a
`DriveError` naming the file, and the row and column where they apply.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import math
import re
from pathlib import Path

import numpy as np

FORMAT = "driftless-drive/1"

#: Every file of the format: its columns in canonical order with their SI units.
SCHEMA: dict[str, list[tuple[str, str]]] = {
    "imu": [("t", "s"), ("ax", "m/s^2"), ("ay", "m/s^2"), ("az", "m/s^2"),
            ("wx", "rad/s"), ("wy", "rad/s"), ("wz", "rad/s")],
    "osd": [("t", "s"), ("speedometer", "m/s"), ("steering_wheel_angle", "rad"), ("yaw_rate", "rad/s"),
            ("lateral_acceleration", "m/s^2"), ("brake_pressure", "Pa"),
            ("wheel_speed_fl", "m/s"), ("wheel_speed_fr", "m/s"), ("wheel_speed_rl", "m/s"),
            ("wheel_speed_rr", "m/s")],
    "gnss": [("t", "s"), ("x", "m"), ("y", "m"), ("z", "m"), ("sx", "m"), ("sy", "m"), ("sz", "m")],
    "correvit": [("t", "s"), ("vx", "m/s"), ("vy", "m/s")],
    "truth": [("t", "s"), ("x", "m"), ("y", "m"), ("z", "m"), ("qw", "1"), ("qx", "1"), ("qy", "1"),
              ("qz", "1"), ("vx", "m/s"), ("vy", "m/s"), ("vz", "m/s"), ("vx_h", "m/s"), ("vy_h", "m/s")],
}

#: The nine onboard channels in canonical order (model bundles still name theirs).
OSD_CHANNELS = [c for c, _ in SCHEMA["osd"][1:]]

#: printf formats per column when writing: enough digits for the sensors' resolution.
_FMT = {
    "t": "%.6f",
    "imu": "%.9g",
    "osd": "%.7g",
    "gnss": "%.4f",
    "correvit": "%.6f",
    "truth": {"x": "%.5f", "y": "%.5f", "z": "%.5f", "qw": "%.10f", "qx": "%.10f", "qy": "%.10f",
              "qz": "%.10f"},
    "truth_default": "%.6f",
}

IMU_GRADES = {"navigation", "tactical", "mems", "consumer", "unknown"}

#: A plain decimal number, as the format allows (no spaces, underscores, nan or inf).
_NUMBER = re.compile(r"[+-]?(?:[0-9]+\.?[0-9]*|\.[0-9]+)(?:[eE][+-]?[0-9]+)?\Z")

#: which mount each file needs, and whether it needs a mounting rotation
_MOUNT_FOR = {"imu": ("imu", True), "correvit": ("correvit", True), "gnss": ("gnss_antenna", False)}


class DriveError(ValueError):
    """An invalid drive; the message names the file and, where it applies, row and column."""


@dataclasses.dataclass
class Drive:
    meta: dict
    tables: dict[str, np.ndarray]  # stem -> (rows, columns) in SCHEMA order

    def column(self, stem: str, name: str) -> np.ndarray:
        cols = [c for c, _ in SCHEMA[stem]]
        return self.tables[stem][:, cols.index(name)]


def units_for(stems) -> dict:
    return {f"{s}.csv": {c: u for c, u in SCHEMA[s]} for s in stems}


def write_drive(directory: str | Path, drive: Drive) -> None:
    """Write drive.json and one CSV per table (canonical column order)."""
    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    meta = dict(drive.meta)
    meta["format"] = FORMAT
    meta["units"] = units_for(drive.tables)
    for stem, data in drive.tables.items():
        cols = [c for c, _ in SCHEMA[stem]]
        if data.ndim != 2 or data.shape[1] != len(cols):
            raise DriveError(f"{stem}.csv: table has shape {data.shape}, expected {len(cols)} columns")
        if not np.all(np.isfinite(data)):
            r, c = np.argwhere(~np.isfinite(data))[0]
            raise DriveError(f"{stem}.csv: row {r + 1}, column {cols[c]}: value is not finite")
        fmts = []
        for c in cols:
            if c == "t":
                fmts.append(_FMT["t"])
            elif stem == "truth":
                fmts.append(_FMT["truth"].get(c, _FMT["truth_default"]))
            else:
                fmts.append(_FMT[stem])
        buf = io.StringIO()
        np.savetxt(buf, data, fmt=fmts, delimiter=",", header=",".join(cols), comments="")
        (d / f"{stem}.csv").write_text(buf.getvalue())
    (d / "drive.json").write_text(json.dumps(meta, indent=2) + "\n")


def read_drive(directory: str | Path) -> Drive:
    """Read and validate a drive folder."""
    d = Path(directory)
    meta_path = d / "drive.json"
    if not meta_path.is_file():
        raise DriveError(f"{meta_path}: missing drive.json")
    try:
        meta = json.loads(meta_path.read_text(encoding="utf-8-sig"), parse_constant=_no_constant)
    except (json.JSONDecodeError, UnicodeDecodeError, ValueError) as e:
        raise DriveError(f"{meta_path}: invalid JSON: {e}") from None
    _check_meta(meta_path, meta)
    present = [s for s in SCHEMA if (d / f"{s}.csv").is_file()]
    if not present:
        raise DriveError(f"{d}: no sensor file (expected one of {', '.join(s + '.csv' for s in SCHEMA)})")
    rates = meta["rates_hz"]
    if not isinstance(rates, dict):
        raise DriveError(f"{meta_path}: rates_hz must be an object")
    for s in present:
        if s not in rates:
            raise DriveError(f"{meta_path}: rates_hz has no entry for {s}.csv")
    for s, rate in rates.items():
        if s not in present:
            raise DriveError(f"{meta_path}: rates_hz names {s} but {s}.csv is missing")
        if not _is_number(rate) or not rate > 0:
            raise DriveError(f"{meta_path}: rates_hz.{s} must be a positive number (Hz)")
    _check_mounts(meta_path, meta["mounts"], present)
    units = meta["units"]
    if not isinstance(units, dict):
        raise DriveError(f"{meta_path}: units must be an object")
    for f in units:
        if f.removesuffix(".csv") not in present or not f.endswith(".csv"):
            raise DriveError(f"{meta_path}: units.{f}: not a file of this drive")
    tables = {}
    for s in present:
        file_units = units.get(f"{s}.csv")
        if not isinstance(file_units, dict):
            raise DriveError(f"{meta_path}: units has no entry for {s}.csv")
        for col, unit in SCHEMA[s]:
            got = file_units.get(col)
            if got != unit:
                raise DriveError(f"{meta_path}: {s}.csv column {col}: unit {got!r}, expected {unit!r}")
        extra = [c for c in file_units if c not in dict(SCHEMA[s])]
        if extra:
            raise DriveError(f"{meta_path}: units.{s}.csv.{extra[0]}: {s}.csv has no column {extra[0]!r}")
        tables[s] = _read_csv(d / f"{s}.csv", [c for c, _ in SCHEMA[s]])
    if "truth" in tables:
        norm = np.linalg.norm(tables["truth"][:, 4:8], axis=1)
        bad = np.nonzero(np.abs(norm - 1.0) > 1e-6)[0]
        if bad.size:
            raise DriveError(f"{d / 'truth.csv'}: row {bad[0] + 1}, columns qw..qz: quaternion norm {norm[bad[0]]!r}, "
                             "expected 1 within 1e-6")
    return Drive(meta=meta, tables=tables)


def _check_meta(path: Path, meta) -> None:
    if not isinstance(meta, dict):
        raise DriveError(f"{path}: top level must be an object")
    if meta.get("format") != FORMAT:
        raise DriveError(f"{path}: format is {meta.get('format')!r}, expected {FORMAT!r}")
    for key in ("name", "source", "vehicle", "mounts", "rates_hz", "imu_grade", "units"):
        if key not in meta:
            raise DriveError(f"{path}: missing key {key!r}")
    if not isinstance(meta["name"], str) or not meta["name"].strip():
        raise DriveError(f"{path}: name must be a non-empty string")
    if not isinstance(meta["imu_grade"], str) or meta["imu_grade"] not in IMU_GRADES:
        raise DriveError(f"{path}: imu_grade {meta['imu_grade']!r} is not one of {sorted(IMU_GRADES)}")
    src = meta["source"]
    if not isinstance(src, dict) or src.get("kind") not in ("simulator", "import"):
        raise DriveError(f"{path}: source.kind must be 'simulator' or 'import'")
    for key in ("seed",) if src["kind"] == "simulator" else ("importer", "file"):
        if key not in src:
            raise DriveError(f"{path}: missing key 'source.{key}'")
    veh = meta["vehicle"]
    if not isinstance(veh, dict):
        raise DriveError(f"{path}: vehicle must be an object")
    for key in ("wheelbase_m", "track_front_m", "track_rear_m", "cog_to_front_axle_m"):
        v = veh.get(key)
        if not _is_number(v) or not v > 0:
            raise DriveError(f"{path}: vehicle.{key} must be a positive number (m)")
    for key in ("steering_ratio", "mass_kg", "wheel_radius_m"):
        if key in veh and (not _is_number(veh[key]) or not veh[key] > 0):
            raise DriveError(f"{path}: vehicle.{key} must be a positive number")
    origin = meta.get("origin")
    if origin is not None:
        if not isinstance(origin, dict) or not all(_is_number(origin.get(k)) for k in ("lat_deg", "lon_deg", "alt_m")):
            raise DriveError(f"{path}: origin needs lat_deg, lon_deg, alt_m as finite numbers")
        if not -90.0 <= origin["lat_deg"] <= 90.0 or not -180.0 <= origin["lon_deg"] <= 180.0:
            raise DriveError(f"{path}: origin lat_deg/lon_deg out of range")
        if "alt_ref" in origin and origin["alt_ref"] != "msl":
            raise DriveError(f"{path}: origin.alt_ref must be 'msl' (or absent: WGS84 ellipsoid)")


def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _no_constant(name):
    raise ValueError(f"{name} is not a JSON number")


def _check_mounts(path: Path, mounts, present) -> None:
    if not isinstance(mounts, dict):
        raise DriveError(f"{path}: mounts must be an object")
    for stem in present:
        if stem not in _MOUNT_FOR:
            continue
        key, needs_rpy = _MOUNT_FOR[stem]
        m = mounts.get(key)
        if not isinstance(m, dict):
            raise DriveError(f"{path}: {stem}.csv is present but mounts.{key} is missing")
        fields = ["position_m"] + (["rpy_rad"] if needs_rpy else [])
        for f in fields:
            v = m.get(f)
            if not (isinstance(v, list) and len(v) == 3 and all(_is_number(c) for c in v)):
                raise DriveError(f"{path}: mounts.{key}.{f} must be 3 finite numbers")


def _read_csv(path: Path, expected: list[str]) -> np.ndarray:
    try:
        text = path.read_text(encoding="utf-8-sig")  # a UTF-8 byte-order mark is tolerated, as in Rust
    except UnicodeDecodeError as e:
        raise DriveError(f"{path}: not UTF-8: {e}") from None
    reader = csv.reader(io.StringIO(text))
    try:
        header = next(reader)
    except StopIteration:
        raise DriveError(f"{path}: empty file, expected a header row") from None
    seen = set()
    for h in header:
        if h in seen:
            raise DriveError(f"{path}: duplicate column {h!r}")
        seen.add(h)
        if h not in expected:
            raise DriveError(f"{path}: unknown column {h!r}")
    for col in expected:
        if col not in seen:
            raise DriveError(f"{path}: missing column {col!r}")
    order = [header.index(c) for c in expected]
    t_col = header.index("t")
    rows = []
    for i, row in enumerate(reader, start=1):
        if len(row) != len(header):
            raise DriveError(f"{path}: row {i}: {len(row)} fields, header has {len(header)}")
        vals = []
        for j, cell in enumerate(row):
            if not _NUMBER.match(cell):
                what = "is not finite" if cell.strip().lower().lstrip("+-") in ("nan", "inf", "infinity") else \
                    "is not a number"
                raise DriveError(f"{path}: row {i}, column {header[j]}: {cell!r} {what}")
            v = float(cell)
            if not math.isfinite(v):  # e.g. 1e400
                raise DriveError(f"{path}: row {i}, column {header[j]}: {cell!r} is not finite")
            vals.append(v)
        t = vals[t_col]
        if rows and not t > rows[-1][t_col]:
            raise DriveError(f"{path}: row {i}, column t: {t!r} does not increase (previous {rows[-1][t_col]!r})")
        rows.append(vals)
    if not rows:
        raise DriveError(f"{path}: no data rows")
    return np.asarray(rows, dtype=np.float64)[:, order]
