"""From the simulated vehicle trace to what the sensors record.

The trace (vehicle.py, 500 Hz) holds the multi-body state. Here it becomes:

* truth at 100 Hz: CoG position (ENU), body-to-ENU attitude, ENU velocity and the
  horizontal-frame CoG velocity (the learning target);
* the IMU at 100 Hz at its mounting point (lever arm, mounting rotation), with
  Earth rotation and Coriolis as a real IMU senses them, and its errors (imu.py);
* the onboard CAN channels at 50 Hz with per-channel latency, receive jitter,
  sensor errors and the quantisation seen in ReV-StED's OBD_Sample.csv;
* RTK GNSS at 10 Hz at the antenna (absent where the route has no sky), and the
  Correvit-class optical velocity sensor at 100 Hz, transformed to the CoG.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
from scipy.spatial.transform import Rotation

from . import imu as imu_model
from .vehicle import TRACE_INDEX as TI

G = 9.81  # the same gravity as the vehicle model (vehicle.G)
EARTH_RATE = 7.2921150e-5  # rad/s, WGS84
KMH = 1.0 / 3.6
DEG = math.pi / 180.0

# Resolution of the ReV-StED CAN channels, read off OBD_Sample.csv (smallest step between values).
QUANT = {
    "wheel_speed": 0.05 * KMH,
    "speedometer": 0.0625 * KMH,
    "steering_wheel_angle": 0.481 * DEG,
    "yaw_rate": 1.28 * DEG,
    "lateral_acceleration": 0.075,
    "brake_pressure": 182.0,  # Pa (0.182 kPa)
}

# CAN latency per channel group (s): time from the physical quantity to the frame on the bus.
LATENCY = {
    "wheel_speed": 0.012,
    "speedometer": 0.030,
    "steering_wheel_angle": 0.010,
    "yaw_rate": 0.016,
    "lateral_acceleration": 0.016,
    "brake_pressure": 0.014,
}


LOAD_RADIUS = 0.1  # effective-radius change per unit of extra tyre deflection (radial tyres)


@dataclasses.dataclass(frozen=True)
class Mounts:
    imu_position: np.ndarray
    imu_rpy: np.ndarray
    correvit_position: np.ndarray
    antenna_position: np.ndarray


def _q(x, step):
    return np.round(x / step) * step


def _rot_z(yaw):
    return Rotation.from_euler("z", np.asarray(yaw)[:, None])


def kinematics(trace: np.ndarray, veh_raw, origin_lat_deg: float) -> dict:
    """Truth kinematics of the CoG on the trace's time base (500 Hz)."""
    t = trace[:, TI["t"]]
    dt = t[1] - t[0]
    vx = trace[:, TI["vx"]]
    vy = trace[:, TI["vy"]]
    delta = trace[:, TI["delta"]]
    yaw = trace[:, TI["yaw"]]
    # The package switches to a kinematic single-track model below |vx| = 0.1 m/s; the
    # velocity that moves the car there is vx along the kinematic slip angle.
    lwb = veh_raw.a + veh_raw.b
    kin = np.abs(vx) < 0.1
    beta_ks = np.arctan(np.tan(delta) * veh_raw.b / lwb)
    vxm = np.where(kin, vx * np.cos(beta_ks), vx)
    vym = np.where(kin, vx * np.sin(beta_ks), vy)
    hold = trace[:, TI["hold"]] > 0.5
    vxm[hold] = 0.0
    vym[hold] = 0.0
    c, s = np.cos(yaw), np.sin(yaw)
    ve = vxm * c - vym * s
    vn = vxm * s + vym * c
    slope = trace[:, TI["slope"]]
    bank = trace[:, TI["bank"]]
    path_yaw = trace[:, TI["path_yaw"]]
    # The road surface rises along the path by `slope` and to the left of it by tan(bank):
    # the car's vertical velocity is that gradient times its horizontal velocity.
    cp, sp = np.cos(path_yaw), np.sin(path_yaw)
    grad_e = slope * cp - np.tan(bank) * sp
    grad_n = slope * sp + np.tan(bank) * cp
    vz_road = grad_e * ve + grad_n * vn
    # heave of the sprung mass: the package's z points down
    heave = -(trace[:, TI["z"]] - trace[0, TI["z"]])
    vz = vz_road - trace[:, TI["vz"]]
    z_road = np.concatenate([[0.0], np.cumsum(0.5 * (vz_road[1:] + vz_road[:-1]) * dt)])
    pos = np.column_stack([trace[:, TI["sx"]], trace[:, TI["sy"]], z_road + veh_raw.h_cg + heave])
    vel = np.column_stack([ve, vn, vz])
    # Attitude: the road plane along the path (path heading, grade, bank), the car's heading
    # on that plane, then the body on its suspension. The package's roll and pitch are
    # opposite to ISO 8855 (in a left turn its body rolls to the outside with negative
    # package roll; braking pitches it negative); tests/test_sim.py checks the ISO signs.
    att = (
        _rot_z(path_yaw)
        * Rotation.from_euler("y", -np.arctan(slope)[:, None])
        * Rotation.from_euler("x", bank[:, None])
        * _rot_z(yaw - path_yaw)
        * Rotation.from_euler("y", -trace[:, TI["pitch"], None])
        * Rotation.from_euler("x", -trace[:, TI["roll"], None])
    )
    # The horizontal vehicle frame is the body frame levelled: its heading is that of the
    # body x axis projected on the horizontal plane.
    m = att.as_matrix()
    heading = np.arctan2(m[:, 1, 0], m[:, 0, 0])
    ch, sh = np.cos(heading), np.sin(heading)
    vxh = ch * ve + sh * vn
    vyh = -sh * ve + ch * vn
    speed_h = np.hypot(ve, vn)
    # body angular rate from the attitude sequence (central differences on SO(3))
    omega = np.zeros((len(t), 3))
    rel = (att[:-2].inv() * att[2:]).as_rotvec() / (2 * dt)
    omega[1:-1] = rel
    omega[0] = (att[0].inv() * att[1]).as_rotvec() / dt
    omega[-1] = (att[-2].inv() * att[-1]).as_rotvec() / dt
    lat = origin_lat_deg * DEG
    earth_enu = EARTH_RATE * np.array([0.0, math.cos(lat), math.sin(lat)])
    return {
        "t": t, "dt": dt, "pos": pos, "vel": vel, "att": att, "omega": omega,
        "vxh": vxh, "vyh": vyh, "heading": heading, "hold": hold, "slope": slope, "speed_h": speed_h,
        "earth_enu": earth_enu,
    }


def point_motion(k: dict, r_body: np.ndarray):
    """ENU velocity and acceleration of a point fixed to the body at `r_body` (vehicle frame)."""
    v = k["vel"] + k["att"].apply(np.cross(k["omega"], r_body))
    a = np.gradient(v, k["dt"], axis=0)
    return v, a


def specific_force_body(k: dict, r_body: np.ndarray, earth_rotation: bool) -> np.ndarray:
    """Specific force at a body point, in the vehicle frame (what an accelerometer there senses)."""
    v, a = point_motion(k, r_body)
    f_enu = a + np.array([0.0, 0.0, G])
    if earth_rotation:
        f_enu = f_enu + 2.0 * np.cross(k["earth_enu"], v)
    return k["att"].inv().apply(f_enu)


def interval_mean(x: np.ndarray, every: int) -> np.ndarray:
    """Mean over (t - every*dt, t] at the rows `::every` (trapezoid on the fine grid).

    A strapdown IMU integrates internally at kHz rates and outputs delta-angles and
    delta-velocities; their rate is this mean. (The first row has no interval: its value.)
    """
    n = (x.shape[0] - 1) // every + 1
    out = np.empty((n,) + x.shape[1:])
    out[0] = x[0]
    c = np.concatenate([np.zeros((1,) + x.shape[1:]), np.cumsum(0.5 * (x[1:] + x[:-1]), axis=0)])
    idx = np.arange(1, n) * every
    out[1:] = (c[idx] - c[idx - every]) / every
    return out


def imu_samples(k, mounts: Mounts, spec: imu_model.ImuSpec, rng, every: int, earth_rotation: bool):
    """IMU readings in the sensor frame at the trace rows `::every`: interval means (see interval_mean)."""
    w_fine = k["omega"]
    if earth_rotation:
        w_fine = w_fine + k["att"].inv().apply(k["earth_enu"])
    f_body = interval_mean(specific_force_body(k, mounts.imu_position, earth_rotation), every)
    w_body = interval_mean(w_fine, every)
    mount = Rotation.from_euler("ZYX", mounts.imu_rpy[::-1])  # R = Rz(yaw) Ry(pitch) Rx(roll)
    f_s = mount.inv().apply(f_body)
    w_s = mount.inv().apply(w_body)
    n = f_s.shape[0]
    fs = 1.0 / (k["dt"] * every)
    acc_err = imu_model.triad_errors(rng, spec.accel, n, fs)
    gyr_err = imu_model.triad_errors(rng, spec.gyro, n, fs)
    return acc_err.apply(f_s), gyr_err.apply(w_s), {"accel": acc_err, "gyro": gyr_err, "true_f": f_s, "true_w": w_s}


def truth_samples(k, every: int) -> np.ndarray:
    q = k["att"][::every].as_quat()  # scipy: x, y, z, w
    return np.column_stack([
        k["t"][::every], k["pos"][::every], q[:, 3], q[:, 0], q[:, 1], q[:, 2],
        k["vel"][::every], k["vxh"][::every], k["vyh"][::every],
    ])


@dataclasses.dataclass(frozen=True)
class OsdConfig:
    steering_ratio: float
    steering_offset: float  # rad at the steering wheel
    speedo_gain: float  # speedometer reads (1 + gain) x true
    radius_error: np.ndarray  # (4,) fl, fr, rl, rr: relative effective-radius error (r / r_nominal - 1)
    yaw_bias: float
    lat_bias: float
    brake_gain: float  # Pa per m/s^2 of brake deceleration demand
    hold_pressure: float  # Pa while held at standstill
    latency: float = 0.0  # s added to every channel's LATENCY (a slower gateway)
    yaw_rate_step: float | None = None  # rad/s, the yaw-rate signal's resolution (None: QUANT's)


def osd_samples(trace, k, veh_raw, cfg: OsdConfig, rng, t_start: float, t_end: float):
    """The nine CAN channels at 50 Hz: receive times with jitter, values with latency and errors."""
    t = k["t"]
    n = int((t_end - t_start) / 0.02)
    t_nom = t_start + 0.02 * np.arange(n)
    jitter = np.clip(rng.normal(0.0, 0.0008, n), -0.003, 0.003)
    t_rx = t_nom + jitter

    def at(signal, channel):
        return np.interp(t_nom - LATENCY[channel] - cfg.latency, t, signal)

    # Wheel speeds. The package's "left" wheels are at y = -T/2 (ISO right), so map:
    # ISO fl <- package RF, fr <- LF, rl <- RR, rr <- LR.
    om = {
        "fl": trace[:, TI["omega_rf"]], "fr": trace[:, TI["omega_lf"]],
        "rl": trace[:, TI["omega_rr"]], "rr": trace[:, TI["omega_lr"]],
    }
    # vertical tyre loads (package formula) -> dynamic change of the effective rolling radius,
    # a fraction of the tyre's extra deflection (radial tyres: far less than the bias-ply 1/3),
    # and the tread's growth with speed (~0.5 % at 40 m/s)
    rf, zf = trace[:, TI["roll_f"]], trace[:, TI["z_f"]]
    rr_, zr = trace[:, TI["roll_r"]], trace[:, TI["z_r"]]
    rw = veh_raw.R_w
    defl = {
        "fr": zf + rw * (np.cos(rf) - 1) - 0.5 * veh_raw.T_f * np.sin(rf),
        "fl": zf + rw * (np.cos(rf) - 1) + 0.5 * veh_raw.T_f * np.sin(rf),
        "rr": zr + rw * (np.cos(rr_) - 1) - 0.5 * veh_raw.T_r * np.sin(rr_),
        "rl": zr + rw * (np.cos(rr_) - 1) + 0.5 * veh_raw.T_r * np.sin(rr_),
    }
    surface = np.sqrt(1.0 + k["slope"] ** 2)  # wheels roll along the road, not its horizontal projection
    speed = np.hypot(k["vxh"], k["vyh"])
    out = {}
    wheel = {}
    for i, w in enumerate(("fl", "fr", "rl", "rr")):
        d0 = defl[w][0]
        radius = 1.0 + cfg.radius_error[i] - LOAD_RADIUS * (defl[w] - d0) / rw + 3.1e-6 * speed**2
        # a smaller effective radius spins the wheel faster at the same ground speed
        wheel[w] = om[w] * rw * surface / radius
        v = at(wheel[w], "wheel_speed") + rng.normal(0.0, 0.01, n)
        v = np.where(v < 0.1, 0.0, v)
        out[f"wheel_speed_{w}"] = _q(v, QUANT["wheel_speed"])
    # Speedometer: from the same (front, non-driven) wheel-speed sensors, so it shares their
    # tyre-radius error; low-passed by the cluster and reading high.
    front = 0.5 * (wheel["fl"] + wheel["fr"])
    alpha = k["dt"] / 0.3
    spd = _lowpass(front, alpha) * (1.0 + cfg.speedo_gain)
    out["speedometer"] = _q(np.maximum(at(spd, "speedometer"), 0.0), QUANT["speedometer"])
    sw = cfg.steering_ratio * trace[:, TI["delta"]] + cfg.steering_offset
    out["steering_wheel_angle"] = _q(at(sw, "steering_wheel_angle"), QUANT["steering_wheel_angle"])
    # ESC yaw rate and lateral acceleration: a MEMS cluster near the CoG, in the body frame.
    yaw_rate = k["omega"][:, 2]
    out["yaw_rate"] = _q(at(yaw_rate, "yaw_rate") + cfg.yaw_bias + rng.normal(0.0, 0.1 * DEG, n),
                         cfg.yaw_rate_step or QUANT["yaw_rate"])
    f_cog = specific_force_body(k, np.zeros(3), earth_rotation=False)[:, 1]
    out["lateral_acceleration"] = _q(at(f_cog, "lateral_acceleration") + cfg.lat_bias + rng.normal(0.0, 0.03, n),
                                     QUANT["lateral_acceleration"])
    # Brake pressure from the brake-torque demand (the engine's drag covers the first 0.3 m/s^2),
    # through the hydraulics' lag; the brake is held at standstill.
    brake = np.maximum(trace[:, TI["brake_cmd"]] - 0.3, 0.0) * cfg.brake_gain
    brake = np.where(k["hold"], cfg.hold_pressure, brake)
    brake = _lowpass(brake, k["dt"] / 0.06)
    p = at(brake, "brake_pressure") + 1.9e3 + rng.normal(0.0, 100.0, n)
    out["brake_pressure"] = _q(np.maximum(p, 0.0), QUANT["brake_pressure"])
    return t_rx, out


def _lowpass(x, alpha):
    from scipy.signal import lfilter

    alpha = min(alpha, 1.0)
    y, _ = lfilter([alpha], [1.0, alpha - 1.0], x, zi=[x[0] * (1.0 - alpha)])
    return y


def gnss_samples(k, mounts: Mounts, sky: np.ndarray, rng, every: int, white_only: bool = False):
    """RTK fixes at the antenna: cm-level white noise plus a slowly correlated part.

    `white_only`: white noise with exactly the reported sigma (for filter consistency tests).
    """
    if white_only:
        t = k["t"][::every]
        p = k["pos"][::every] + k["att"][::every].apply(mounts.antenna_position)
        sigma = np.tile([0.01, 0.01, 0.02], (len(t), 1))
        meas = p + rng.standard_normal((len(t), 3)) * sigma
        return np.column_stack([t, meas, sigma])[sky[::every]]
    t = k["t"][::every]
    p = k["pos"][::every] + k["att"][::every].apply(mounts.antenna_position)
    n = len(t)
    dt = t[1] - t[0]
    tau = 60.0
    phi = math.exp(-dt / tau)
    corr = np.zeros((n, 3))
    sig_c = np.array([0.008, 0.008, 0.015])
    e = rng.standard_normal((n, 3)) * sig_c * math.sqrt(1 - phi * phi)
    corr[0] = rng.standard_normal(3) * sig_c
    for i in range(1, n):
        corr[i] = phi * corr[i - 1] + e[i]
    white = rng.standard_normal((n, 3)) * np.array([0.01, 0.01, 0.02])
    sigma = np.array([0.013, 0.013, 0.025]) * (1.0 + 0.1 * rng.random((n, 1)))
    meas = p + corr + white
    keep = sky[::every]
    return np.column_stack([t, meas, sigma])[keep]


def correvit_samples(k, mounts: Mounts, rng, every: int, scale_err: float, angle_err: float):
    """Optical over-ground velocity at the sensor, tilt-corrected, transformed to the CoG.

    Below 0.3 m/s the optical sensor gives no velocity: those rows are absent.
    """
    v_poi, _ = point_motion(k, mounts.correvit_position)
    v_poi = v_poi[::every]
    heading = k["heading"][::every]
    c, s = np.cos(heading), np.sin(heading)
    # horizontal frame of the vehicle
    vx = c * v_poi[:, 0] + s * v_poi[:, 1]
    vy = -s * v_poi[:, 0] + c * v_poi[:, 1]
    n = len(vx)
    speed = np.hypot(vx, vy)
    ang = angle_err + rng.normal(0.0, 0.02 * DEG, n)
    gain = 1.0 + scale_err + rng.normal(0.0, 0.0005, n)
    mx = gain * (np.cos(ang) * vx - np.sin(ang) * vy) + rng.normal(0.0, 0.003, n)
    my = gain * (np.sin(ang) * vx + np.cos(ang) * vy) + rng.normal(0.0, 0.003, n)
    # To the CoG with the reference IMU's rates (the ADMA does this): subtract the rigid-body
    # term R (omega x r), all three rate components, seen in the horizontal frame.
    lever = k["att"][::every].apply(np.cross(k["omega"][::every], mounts.correvit_position))
    mx = mx - (c * lever[:, 0] + s * lever[:, 1])
    my = my - (-s * lever[:, 0] + c * lever[:, 1])
    seen = speed >= 0.3
    return np.column_stack([k["t"][::every], mx, my])[seen]
