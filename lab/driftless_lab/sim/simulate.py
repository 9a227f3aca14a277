"""Simulate drives and data sets in the drive format, deterministically from a seed."""

from __future__ import annotations

import json
import math
import os
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from .. import __version__
from ..drive import OSD_CHANNELS, Drive, write_drive
from . import imu as imu_model
from . import scenarios, sensors
from . import vehicle as veh_mod

TRACE_HZ = 500
DT = 0.001  # integration step (RK4); the wheel dynamics need about 1 ms
RECORD_EVERY = 2  # -> 500 Hz trace
IMU_EVERY = 5  # 100 Hz
GNSS_EVERY = 50  # 10 Hz
ORIGIN = {"lat_deg": 48.7665, "lon_deg": 11.4258, "alt_m": 370.0}  # near Ingolstadt, where ReV-StED was recorded
SPLIT_RULE = "index % 10 in (3, 8) -> test; index % 10 == 5 -> validation; else train (70:10:20)"


def split_of(index: int) -> str:
    r = index % 10
    if r in (3, 8):
        return "test"
    if r == 5:
        return "validation"
    return "train"


def vehicle_setup(seed: int) -> dict:
    """The test car of a data set: mounting of its sensors, fixed for all its drives."""
    rng = np.random.default_rng([seed, 0xCA7])
    return {
        "imu_position": [float(rng.uniform(-0.3, 0.5)), float(rng.uniform(-0.2, 0.2)), float(rng.uniform(0.0, 0.3))],
        "imu_rpy": [float(v) for v in rng.uniform(-0.5, 0.5, 3) * math.pi / 180],
        "correvit_position": [-1.8, -0.85, -0.3],
        "antenna_position": [-0.4, 0.0, 0.95],
        "steering_ratio": 15.5,
    }


# A fleet (`simulate --fleet N`): the package's three passenger cars, the first vehicle of
# each make as the package gives it, the others randomized variants; each vehicle its own
# sensors' mounts, IMU grade and onboard profile. The whole of UNSEEN_MAKE and the first
# variant of every other make drive only in `test_unseen`.
FLEET_MAKES = ("ford-escort", "bmw-320i", "vw-vanagon")
UNSEEN_MAKE = "vw-vanagon"
# Yaw-rate resolutions of real cars' CAN: the ReV-StED sample's 1.28 deg/s, the Toyota's 0.244.
YAW_RATE_STEPS_DEG = (0.244, 1.28)
# IMU grades of a fleet and their shares.
FLEET_GRADES = (("navigation", 0.4), ("mems", 0.4), ("consumer", 0.2))
# Share of a fleet's drives whose recording begins in motion (the vehicle joins mid-drive).
IN_MOTION_SHARE = 0.3
FLEET_MIN_VEHICLES = len(FLEET_MAKES) * 2


def fleet_setup(seed: int, n_vehicles: int) -> list[dict]:
    """The vehicles of a fleet data set, each fixed for all its drives."""
    if n_vehicles < FLEET_MIN_VEHICLES:
        raise ValueError(f"a fleet needs at least {FLEET_MIN_VEHICLES} vehicles (a stock car and a variant of each make)")
    rng = np.random.default_rng([seed, 0xF1EE7])
    vehicles = []
    for i in range(n_vehicles):
        make = FLEET_MAKES[i % len(FLEET_MAKES)]
        stock = i < len(FLEET_MAKES)
        grade = str(rng.choice([g for g, _ in FLEET_GRADES], p=[p for _, p in FLEET_GRADES]))
        # a navigation unit is installed with care; a MEMS box or a phone holder anyhow
        mount_deg = 0.5 if grade == "navigation" else 5.0
        vehicles.append({
            "vehicle_id": f"fleet-s{seed}-v{i:02d}",
            "make": make,
            "variant": None if stock else veh_mod.variant(rng),
            "unseen": make == UNSEEN_MAKE or i in (len(FLEET_MAKES), len(FLEET_MAKES) + 1),
            "imu_grade": grade,
            "imu_position": [float(rng.uniform(-0.3, 0.5)), float(rng.uniform(-0.2, 0.2)), float(rng.uniform(0.0, 0.3))],
            "imu_rpy": [float(v) for v in rng.uniform(-mount_deg, mount_deg, 3) * math.pi / 180],
            "correvit_position": [-1.8, -0.85, -0.3],
            "antenna_position": [-0.4, 0.0, 0.95],
            "steering_ratio": 15.5 if stock else float(rng.uniform(13.0, 18.0)),
            # what the vehicle's onboard network does to every drive of it
            "profile": {
                "yaw_rate_step_rad_s": float(rng.choice(YAW_RATE_STEPS_DEG)) * math.pi / 180,
                # wheel speeds 10-40 ms behind the car, every channel by as much more
                "can_latency_s": float(rng.uniform(0.010, 0.040)) - sensors.LATENCY["wheel_speed"],
                "speedometer_gain": float(rng.uniform(0.01, 0.05)),
                "wheel_radius_error": [float(v) for v in rng.uniform(-0.03, 0.01) + rng.normal(0.0, 0.005, 4)],
                "yaw_rate_bias_rad_s": float(rng.uniform(-0.5, 0.5)) * math.pi / 180,
                "steering_offset_rad": float(rng.normal(0.0, 0.5 * math.pi / 180)),
                "lateral_acceleration_bias_mps2": float(rng.normal(0.0, 0.08)),
            },
        })
    return vehicles


def fleet_drive_settings(settings: dict, car: dict) -> dict:
    """A fleet drive's settings: the vehicle's profile over the drive's own draws, tyre
    pressure and temperature a little different every drive, and a recording that begins in
    motion for some drives."""
    rng = np.random.default_rng([settings["seed"], settings["index"], 0xF1EE7])
    p = car["profile"]
    out = dict(settings)
    out.update(
        vehicle_id=car["vehicle_id"],
        imu_grade=car["imu_grade"],
        steering_offset_rad=p["steering_offset_rad"],
        speedometer_gain=p["speedometer_gain"],
        wheel_radius_error=[float(r + e) for r, e in zip(p["wheel_radius_error"], rng.normal(0.0, 0.002, 4))],
        yaw_rate_bias_rad_s=p["yaw_rate_bias_rad_s"],
        lateral_acceleration_bias_mps2=p["lateral_acceleration_bias_mps2"],
        can_latency_s=p["can_latency_s"],
        yaw_rate_step_rad_s=p["yaw_rate_step_rad_s"],
        # the recording starts this long after the standstill ends (None: with the standstill)
        start_in_motion_s=float(rng.uniform(20.0, 60.0)) if rng.random() < IN_MOTION_SHARE else None,
    )
    return out


def drive_settings(seed: int, index: int, minutes: float, imu_grade: str) -> dict:
    """Every random choice of one drive, drawn from (seed, index) alone."""
    rng = np.random.default_rng([seed, index])
    wet = bool(rng.random() < 0.3)
    return {
        "seed": seed,
        "index": index,
        "theme": scenarios.THEMES[index % len(scenarios.THEMES)],
        "planned_duration_s": minutes * 60.0,
        "standstill_s": float(rng.uniform(30.0, 60.0)),
        "road": "wet" if wet else "dry",
        "friction": float(rng.uniform(0.6, 0.75) if wet else rng.uniform(0.95, 1.1)),
        "initial_yaw_rad": float(rng.uniform(-math.pi, math.pi)),
        "imu_grade": imu_grade,
        "earth_rotation": True,
        "steering_offset_rad": float(rng.normal(0.0, 0.5 * math.pi / 180)),
        "speedometer_gain": float(0.045 + rng.normal(0.0, 0.004)),
        # tyre wear and pressure: all four a little small (worn) or large, each wheel its own
        "wheel_radius_error": [float(v) for v in rng.uniform(-0.025, 0.005) + rng.normal(0.0, 0.005, 4)],
        "yaw_rate_bias_rad_s": float(rng.normal(0.0, 0.2 * math.pi / 180)),
        "lateral_acceleration_bias_mps2": float(rng.normal(0.0, 0.08)),
        "brake_gain_pa_per_mps2": float(1.0e6 * rng.uniform(0.9, 1.1)),
        "brake_hold_pa": float(rng.uniform(1.5e6, 3.5e6)),
        "correvit_scale_error": float(rng.normal(0.0, 0.001)),
        "correvit_angle_error_rad": float(rng.normal(0.0, 0.1 * math.pi / 180)),
        "route_seed": int(rng.integers(0, 2**31)),
        "noise_seed": int(rng.integers(0, 2**31)),
    }


def simulate_drive(settings: dict, car: dict, name: str) -> tuple[Drive, dict]:
    """One drive: route, vehicle dynamics, sensors. Returns the drive and diagnostics."""
    make = car.get("make", "bmw-320i")
    vehicle = veh_mod.passenger_car(make, settings["friction"], car.get("variant"))
    raw = vehicle.raw
    attempts = []
    for attempt in range(6):
        rng = np.random.default_rng([settings["route_seed"], attempt])
        # plan a little more road than time, then record exactly the planned duration: a real
        # recording also ends wherever the car is
        builder = scenarios.compose(rng, settings["theme"], settings["friction"] * (1.0 - 0.1 * attempt),
                                    settings["planned_duration_s"] * 1.4, settings["standstill_s"])
        route = builder.build(0.0, 0.0, settings["initial_yaw_rad"])
        x0 = veh_mod.initial_state(vehicle, 0.0, 0.0, settings["initial_yaw_rad"])
        t_max = settings["planned_duration_s"]
        trace = veh_mod.simulate_route(
            x0, vehicle.params, route.x, route.y, route.s, route.yaw, route.kappa, route.v_ref, route.a_ref, route.slope, route.bank,
            route.stop_s, route.stop_dwell, settings["standstill_s"], 10.0, DT, RECORD_EVERY, t_max,
            vehicle.wheelbase,
        )
        ok, why = _plausible(trace, route, raw.b / (raw.a + raw.b), t_max, settings["friction"])
        attempts.append(why)
        if ok:
            break
    else:
        raise RuntimeError(f"{name}: no plausible drive after {len(attempts)} attempts: {attempts}")
    trace = trace[: (len(trace) // GNSS_EVERY) * GNSS_EVERY + 1]
    k = sensors.kinematics(trace, raw, ORIGIN["lat_deg"])
    mounts = sensors.Mounts(
        imu_position=np.asarray(car["imu_position"]),
        imu_rpy=np.asarray(car["imu_rpy"]),
        correvit_position=np.asarray(car["correvit_position"]),
        antenna_position=np.asarray(car["antenna_position"]),
    )
    nrng = np.random.default_rng(settings["noise_seed"])
    spec = imu_model.PRESETS[settings["imu_grade"]]
    acc, gyr, imu_err = sensors.imu_samples(k, mounts, spec, nrng, IMU_EVERY, settings["earth_rotation"])
    t_imu = k["t"][::IMU_EVERY]
    imu = np.column_stack([t_imu, acc, gyr])
    truth = sensors.truth_samples(k, IMU_EVERY)
    osd_cfg = sensors.OsdConfig(
        steering_ratio=car["steering_ratio"],
        steering_offset=settings["steering_offset_rad"],
        speedo_gain=settings["speedometer_gain"],
        radius_error=np.asarray(settings["wheel_radius_error"]),
        yaw_bias=settings["yaw_rate_bias_rad_s"],
        lat_bias=settings["lateral_acceleration_bias_mps2"],
        brake_gain=settings["brake_gain_pa_per_mps2"],
        hold_pressure=settings["brake_hold_pa"],
        latency=settings.get("can_latency_s", 0.0),
        yaw_rate_step=settings.get("yaw_rate_step_rad_s"),
    )
    t_end = float(k["t"][-1])
    t_osd, osd = sensors.osd_samples(trace, k, raw, osd_cfg, nrng, 0.03, t_end)
    osd_table = np.column_stack([t_osd] + [osd[c] for c in OSD_CHANNELS])
    sky = np.interp(trace[:, veh_mod.TRACE_INDEX["s"]], route.s, route.gnss.astype(float)) > 0.5
    gnss = sensors.gnss_samples(k, mounts, sky, nrng, GNSS_EVERY, white_only=settings["imu_grade"] == "matched")
    correvit = sensors.correvit_samples(k, mounts, nrng, IMU_EVERY, settings["correvit_scale_error"],
                                        settings["correvit_angle_error_rad"])
    meta = {
        "name": name,
        "source": {
            "kind": "simulator",
            "generator": f"driftless_lab.sim {__version__}",
            "vehicle_model": "commonroad-vehicle-models 3.0.2, multi-body (vehicle_dynamics_mb), "
                             + veh_mod.MAKES[make][1] + (", a variant (car.variant)" if car.get("variant") else ""),
            "seed": settings["seed"],
            "index": settings["index"],
            "settings": settings,
            "car": car,
            "imu_spec": spec.to_json(),
            "imu_turn_on_bias": {"accel_mps2": imu_err["accel"].turn_on.tolist(),
                                 "gyro_rad_s": imu_err["gyro"].turn_on.tolist()},
            # measured = matrix @ true + bias + noise, per triad (scale factor and misalignment)
            "imu_error_matrix": {"accel": imu_err["accel"].matrix.tolist(),
                                 "gyro": imu_err["gyro"].matrix.tolist()},
            "gravity_mps2": sensors.G,
            "pieces": [{"kind": kd, "start_m": a, "end_m": e} for kd, a, e in route.pieces],
            "attempts": attempts,
            "route_length_m": route.length,
            "software": _software(),
        },
        "vehicle": {
            "wheelbase_m": raw.a + raw.b,
            "track_front_m": raw.T_f,
            "track_rear_m": raw.T_r,
            "cog_to_front_axle_m": raw.a,
            "steering_ratio": car["steering_ratio"],
            "mass_kg": raw.m,
            "wheel_radius_m": raw.R_w,
            **({"id": car["vehicle_id"], "model": make} if "vehicle_id" in car else {}),
        },
        "mounts": {
            "imu": {"position_m": car["imu_position"], "rpy_rad": car["imu_rpy"]},
            "correvit": {"position_m": car["correvit_position"], "rpy_rad": [0.0, 0.0, 0.0]},
            "gnss_antenna": {"position_m": car["antenna_position"]},
        },
        "rates_hz": {"imu": 100, "osd": 50, "gnss": 10, "correvit": 100, "truth": 100},
        # the matched preset is a navigation-grade IMU that has only the filter's own errors
        "imu_grade": "navigation" if settings["imu_grade"] == "matched" else settings["imu_grade"],
        "origin": ORIGIN,
    }
    tables = {"imu": imu, "osd": osd_table, "gnss": gnss, "correvit": correvit, "truth": truth}
    # Simulator-only ground truth of the IMU's errors (not part of the format): the total bias
    # at 1 Hz in the sensor frame, for filter consistency checks and the realism estimate.
    bias = np.column_stack([t_imu, imu_err["accel"].bias, imu_err["gyro"].bias])[::100]
    cut = settings["standstill_s"] + (settings.get("start_in_motion_s") or math.inf)
    # a vehicle that joins mid-drive: its recording begins in motion (unless the rest of
    # the drive has no fix, as a short drive whose garage follows the cut)
    if np.count_nonzero(gnss[:, 0] >= cut) >= 100:
        tables = {name: v[v[:, 0] >= cut] for name, v in tables.items()}
        bias = bias[bias[:, 0] >= cut]
        meta["source"]["recording_starts_s"] = cut
    drive_extra = {"imu_bias": bias}
    if correvit.shape[0] == 0:  # never fast enough for the optical sensor
        del tables["correvit"], meta["rates_hz"]["correvit"], meta["mounts"]["correvit"]
    step = np.diff(truth[:, 1:3], axis=0)
    driven = float(np.hypot(step[:, 0], step[:, 1]).sum())
    diag = {"duration_s": t_end, "distance_m": driven, "attempts": len(attempts)}
    diag["extra"] = drive_extra
    return Drive(meta=meta, tables=tables), diag


def _software() -> dict:
    """Versions that the bytes of a drive depend on (same seed, same versions, same bytes)."""
    from importlib.metadata import version

    return {name: version(name) for name in ("numpy", "scipy", "numba", "llvmlite", "commonroad-vehicle-models")}


SIM_EXTRA_HEADER = "t,bax,bay,baz,bgx,bgy,bgz"


def write_sim_extra(directory: Path, extra: dict) -> None:
    """`sim/imu_bias.csv`: true IMU bias (sensor frame, SI) at 1 Hz; simulated drives only."""
    d = Path(directory) / "sim"
    d.mkdir(parents=True, exist_ok=True)
    np.savetxt(d / "imu_bias.csv", extra["imu_bias"], fmt="%.6f," + ",".join(["%.6e"] * 6), delimiter="",
               header=SIM_EXTRA_HEADER, comments="")


def read_sim_bias(directory: Path) -> np.ndarray | None:
    f = Path(directory) / "sim" / "imu_bias.csv"
    if not f.is_file():
        return None
    return np.loadtxt(f, delimiter=",", skiprows=1, ndmin=2)


def _plausible(trace, route, rear_share: float, t_max: float, friction: float) -> tuple[bool, str]:
    """A drive where the car spun or left its path is discarded (a real test driver would retry)."""
    ti = veh_mod.TRACE_INDEX
    vx = trace[:, ti["vx"]]
    vy = trace[:, ti["vy"]]
    moving = vx > 2.0
    # sideslip beyond the kinematic (low-speed) slip angle: a car that spins or drifts
    delta = trace[:, ti["delta"]]
    beta_kin = np.arctan(np.tan(delta) * rear_share)
    beta = np.abs(np.arctan2(vy, vx) - beta_kin)[moving] if moving.any() else np.zeros(1)
    idx = np.clip(np.searchsorted(route.s, trace[:, ti["s"]]), 0, len(route.s) - 1)
    dev = np.hypot(trace[:, ti["sx"]] - route.x[idx], trace[:, ti["sy"]] - route.y[idx])
    if not np.all(np.isfinite(trace)):
        return False, "non-finite state"
    if beta.max() > math.radians(8.0):
        return False, f"sideslip {math.degrees(beta.max()):.1f} deg"
    # lateral acceleration beyond the tyres' grip: a transient of the model, not a car
    dt = trace[1, ti["t"]] - trace[0, ti["t"]]
    a_lat = np.gradient(vy, dt) + trace[:, ti["yaw_rate"]] * vx
    if np.abs(a_lat).max() > 1.2 * friction * veh_mod.G:
        return False, f"lateral acceleration {np.abs(a_lat).max():.1f} m/s^2 beyond the tyre limit"
    if dev.max() > 6.0:
        return False, f"left the path by {dev.max():.1f} m"
    if trace[-1, ti["t"]] < t_max - 0.01 and trace[-1, ti["s"]] < 0.95 * route.length:
        return False, f"stuck at {trace[-1, ti['s']]:.0f} of {route.length:.0f} m"
    return True, "ok"


def _one(args):
    seed, index, minutes, imu_grade, out, car = args
    name = f"sim-s{seed}-{index:03d}"
    t0 = time.time()
    settings = drive_settings(seed, index, minutes, imu_grade)
    if "vehicle_id" in car:
        settings = fleet_drive_settings(settings, car)
    drive, diag = simulate_drive(settings, car, name)
    write_drive(Path(out) / name, drive)
    write_sim_extra(Path(out) / name, diag.pop("extra"))
    diag.update(name=name, index=index, wall_s=time.time() - t0)
    if "vehicle_id" in car:
        diag.update(vehicle_id=car["vehicle_id"], unseen=bool(car["unseen"]))
    return diag


def simulate_dataset(out: str | Path, hours: float, seed: int, drive_minutes: float = 12.0,
                     imu_grade: str = "navigation", jobs: int | None = None, progress: bool = True,
                     n_drives: int | None = None, fleet: int | None = None) -> dict:
    """A data set of drives with a fixed 70:10:20 split by drive, written to `out/split.json`.

    With `fleet` vehicles (`fleet_setup`) drive i is of vehicle i % fleet; the drives of the
    vehicles set aside (`unseen`) form `test_unseen`, the others split by the same rule."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    if n_drives is None:
        n_drives = max(20, 10 * math.ceil(hours * 60.0 / drive_minutes / 10.0))
    car = vehicle_setup(seed)
    if imu_grade == "matched":
        car["imu_position"] = [0.0, 0.0, 0.0]  # no lever arm: its angular-acceleration noise is unmodelled
    jobs = jobs or min(os.cpu_count() or 1, 2)
    cars = fleet_setup(seed, fleet) if fleet else [car]
    work = [(seed, i, drive_minutes, imu_grade, str(out), cars[i % len(cars)]) for i in range(n_drives)]
    t0 = time.time()
    results = []
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=n_drives, unit="drive", desc="simulate")
    if jobs == 1:
        for w in work:
            results.append(_one(w))
            bar and bar.update(1)
    else:
        with ProcessPoolExecutor(max_workers=jobs) as pool:
            for r in pool.map(_one, work):
                results.append(r)
                bar and bar.update(1)
    if bar:
        bar.close()
    results.sort(key=lambda r: r["index"])
    split = {"format": "driftless-split/1", "rule": SPLIT_RULE, "train": [], "validation": [], "test": []}
    if fleet:
        split["rule"] = SPLIT_RULE + "; every drive of a vehicle set aside (a whole make and a variant of each other) -> test_unseen"
        split["test_unseen"] = []
        split["vehicles"] = {c["vehicle_id"]: {k: c[k] for k in ("make", "unseen", "imu_grade")} for c in cars}
    for r in results:
        split["test_unseen" if r.get("unseen") else split_of(r["index"])].append(r["name"])
    (out / "split.json").write_text(json.dumps(split, indent=2) + "\n")
    summary = {
        "drives": len(results),
        "hours": sum(r["duration_s"] for r in results) / 3600.0,
        "km": sum(r["distance_m"] for r in results) / 1000.0,
        "wall_s": time.time() - t0,
        "seed": seed,
        "split": {k: len(v) for k, v in split.items() if isinstance(v, list)},
        **({"fleet": cars} if fleet else {}),
    }
    # dataset.json depends on the seed alone (no wall-clock times), like the drives
    record = {"summary": {k: v for k, v in summary.items() if k != "wall_s"},
              "drives": [{k: v for k, v in r.items() if k != "wall_s"} for r in results]}
    (out / "dataset.json").write_text(json.dumps(record, indent=2) + "\n")
    return summary
