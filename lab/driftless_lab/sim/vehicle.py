"""The vehicle: commonroad's multi-body model (its three passenger cars and variants of them), compiled with numba.

The dynamics are the package's own functions (`vehicle_dynamics_mb` and the tyre,
steering and acceleration helpers it calls), unchanged: we only hand them to
numba so that a 1 kHz RK4 integration of hours of driving takes minutes instead
of hours (about 9 us a call in CPython, well under 1 us compiled). Around them
this module adds what the package does not model and a drive needs:

* road grade and bank (gravity along and across the road plane),
* a driver (pure-pursuit steering, speed tracking with feed-forward),
* ABS and traction control (a slip limiter, as every current car has),
* a brake hold at standstill (the package's low-speed switch is kinematic and
  would otherwise creep).

Conventions of the package that matter downstream (checked in tests/test_sim.py):
its "left" wheels sit at y = -T/2 (`u_w_lf = v_x + T_f/2 * yaw_rate`), i.e. on the
ISO 8855 *right*; its roll and pitch angles are mapped to ISO in `sensors.py`.
"""

from __future__ import annotations

import collections
import dataclasses
import math

import numba
import numpy as np

import vehiclemodels.utils.acceleration_constraints as _acc
import vehiclemodels.utils.steering_constraints as _steer
import vehiclemodels.utils.tire_model as _tire
import vehiclemodels.utils.vehicle_dynamics_ks_cog as _ks
import vehiclemodels.vehicle_dynamics_mb as _mb
from vehiclemodels.init_mb import init_mb
from vehiclemodels.parameters_vehicle1 import parameters_vehicle1
from vehiclemodels.parameters_vehicle2 import parameters_vehicle2
from vehiclemodels.parameters_vehicle3 import parameters_vehicle3

G = 9.81  # the package's gravity constant; used for road forces to stay consistent

# Indices into the multi-body state (the package's x1..x29, zero-based).
SX, SY, DELTA, VX, YAW, YAW_RATE = 0, 1, 2, 3, 4, 5
ROLL, ROLL_RATE, PITCH, PITCH_RATE, VY, Z, VZ = 6, 7, 8, 9, 10, 11, 12
ROLL_F, VY_F, Z_F, ROLL_R, VY_R, Z_R = 13, 15, 16, 18, 20, 21
OMEGA_LF, OMEGA_RF, OMEGA_LR, OMEGA_RR = 23, 24, 25, 26
N_STATE = 29


def _compile_package():
    """Compile the package's functions in place so that the MB model calls compiled helpers."""
    if getattr(_mb, "_driftless_compiled", False):
        return _mb.vehicle_dynamics_mb
    for name in (
        "sign",
        "formula_longitudinal",
        "formula_lateral",
        "formula_longitudinal_comb",
        "formula_lateral_comb",
    ):
        setattr(_tire, name, numba.njit(cache=False, error_model="numpy")(getattr(_tire, name)))
    steer = numba.njit(_steer.steering_constraints, error_model="numpy")
    acc = numba.njit(_acc.acceleration_constraints, error_model="numpy")
    _ks.steering_constraints = steer
    _ks.acceleration_constraints = acc
    ks_cog = numba.njit(_ks.vehicle_dynamics_ks_cog, error_model="numpy")
    _mb.steering_constraints = steer
    _mb.acceleration_constraints = acc
    _mb.vehicle_dynamics_ks_cog = ks_cog
    _mb.vehicle_dynamics_mb = numba.njit(_mb.vehicle_dynamics_mb, error_model="numpy")
    _mb._driftless_compiled = True
    return _mb.vehicle_dynamics_mb


mb_dynamics = _compile_package()


def _as_namedtuple(obj, name: str):
    """The package's parameters are (OmegaConf) dataclasses; numba needs plain named tuples."""
    values = {}
    for f in dataclasses.fields(obj):
        v = getattr(obj, f.name)
        if dataclasses.is_dataclass(v):
            v = _as_namedtuple(v, name + "_" + f.name)
        elif v is None:
            v = 0.0
        else:
            v = float(v)
        values[f.name] = v
    return collections.namedtuple(name, list(values))(**values)


@dataclasses.dataclass(frozen=True)
class Vehicle:
    """One vehicle: the package's parameter set with this drive's friction."""

    params: object  # named tuple for numba
    raw: object  # the package's parameter object
    friction: float

    @property
    def wheelbase(self) -> float:
        return self.raw.a + self.raw.b


# The package's three passenger cars: make -> (parameter set, what drive.json calls it).
MAKES = {
    "ford-escort": (parameters_vehicle1, "parameters_vehicle1 (Ford Escort)"),
    "bmw-320i": (parameters_vehicle2, "parameters_vehicle2 (BMW 320i)"),
    "vw-vanagon": (parameters_vehicle3, "parameters_vehicle3 (VW Vanagon)"),
}

# Masses and inertias a variant's mass factor scales (the yaw and pitch inertias also
# scale with the wheelbase squared).
_MASSES = ("m", "m_s", "m_uf", "m_ur", "I_Phi_s", "I_xz_s", "I_uf", "I_ur")


def variant(rng: np.random.Generator) -> dict:
    """A randomized variant of a make: mass and its distribution, wheelbase and track within
    10 %, tyre stiffness, rolling radius (another trim, load, tyre size)."""
    return {
        "mass_scale": float(rng.uniform(0.9, 1.1)),
        "cog_shift": float(rng.uniform(-0.03, 0.03)),  # of the wheelbase, towards the front axle
        "wheelbase_scale": float(rng.uniform(0.9, 1.1)),
        "track_scale": float(rng.uniform(0.9, 1.1)),
        "tyre_stiffness_scale": float(rng.uniform(0.85, 1.15)),
        "wheel_radius_scale": float(rng.uniform(0.93, 1.07)),
    }


def passenger_car(make: str = "bmw-320i", friction: float = 1.0, changes: dict | None = None) -> Vehicle:
    """One of the package's passenger cars (`MAKES`), changed by a `variant` if given;
    `friction` scales the tyres' peak friction (dry 1.0, wet ~0.7)."""
    raw = MAKES[make][0]()
    if changes:
        ms, ls = changes["mass_scale"], changes["wheelbase_scale"]
        for name in _MASSES:
            setattr(raw, name, getattr(raw, name) * ms)
        raw.I_z = raw.I_z * ms * ls**2
        raw.I_y_s = raw.I_y_s * ms * ls**2
        wheelbase = (raw.a + raw.b) * ls
        front = raw.b / (raw.a + raw.b) + changes["cog_shift"]  # share of the load on the front axle
        raw.a, raw.b = (1.0 - front) * wheelbase, front * wheelbase
        raw.T_f = raw.T_f * changes["track_scale"]
        raw.T_r = raw.T_r * changes["track_scale"]
        raw.tire.p_kx1 = raw.tire.p_kx1 * changes["tyre_stiffness_scale"]
        raw.tire.p_ky1 = raw.tire.p_ky1 * changes["tyre_stiffness_scale"]
        raw.R_w = raw.R_w * changes["wheel_radius_scale"]
    raw.tire.p_dx1 = raw.tire.p_dx1 * friction
    raw.tire.p_dy1 = raw.tire.p_dy1 * friction
    return Vehicle(params=_as_namedtuple(raw, "P"), raw=raw, friction=friction)


def bmw_320i(friction: float = 1.0) -> Vehicle:
    """The package's vehicle 2 (BMW 320i), as it is."""
    return passenger_car("bmw-320i", friction)


def initial_state(vehicle: Vehicle, x: float, y: float, yaw: float) -> np.ndarray:
    """State at rest, settled on its suspension (the package's initial state still bounces)."""
    x0 = np.array(init_mb([x, y, 0.0, 0.0, yaw, 0.0, 0.0], vehicle.raw), dtype=np.float64)
    return _settle(x0, vehicle.params, 0.001, 10.0)


@numba.njit(cache=False, error_model="numpy")
def _settle(x, p, dt, seconds):
    u = np.zeros(2)
    keep = (x[SX], x[SY], x[YAW])
    for _ in range(int(seconds / dt)):
        x = _rk4(x, u, p, 0.0, 0.0, x[YAW], dt)
        for i in (VX, VY, YAW_RATE, VY_F, VY_R, OMEGA_LF, OMEGA_RF, OMEGA_LR, OMEGA_RR):
            x[i] = 0.0
        x[SX], x[SY], x[YAW] = keep
    return x


# Columns of the recorded trace (one row per recorded step).
TRACE = (
    "t", "s", "slope", "bank", "path_yaw", "hold", "accel_cmd", "brake_cmd",
    "sx", "sy", "delta", "vx", "yaw", "yaw_rate", "roll", "roll_rate", "pitch", "pitch_rate",
    "vy", "z", "vz", "roll_f", "z_f", "roll_r", "z_r",
    "omega_lf", "omega_rf", "omega_lr", "omega_rr",
)
_TRACE_STATE = (SX, SY, DELTA, VX, YAW, YAW_RATE, ROLL, ROLL_RATE, PITCH, PITCH_RATE, VY, Z, VZ,
                ROLL_F, Z_F, ROLL_R, Z_R, OMEGA_LF, OMEGA_RF, OMEGA_LR, OMEGA_RR)
TRACE_INDEX = {name: i for i, name in enumerate(TRACE)}
N_TRACE = len(TRACE)


@numba.njit(cache=False, error_model="numpy")
def _rhs(x, u, p, slope, bank, path_yaw):
    f = np.array(mb_dynamics(x.copy(), u, p))
    # Road plane tilted by grade (slope = dz/ds along the path, rise over horizontal run)
    # and bank (angle, left side up): gravity's components in the road plane, along and
    # across the path, turned into the car's heading on that plane, act on every mass.
    pitch_road = -math.atan(slope)
    ax = G * math.sin(pitch_road)
    ay = -G * math.cos(pitch_road) * math.sin(bank)
    rel = x[YAW] - path_yaw
    c = math.cos(rel)
    s = math.sin(rel)
    gx = c * ax + s * ay
    gy = -s * ax + c * ay
    f[VX] += gx
    f[VY] += gy
    f[VY_F] += gy
    f[VY_R] += gy
    return f


@numba.njit(cache=False, error_model="numpy")
def _rk4(x, u, p, slope, bank, path_yaw, dt):
    k1 = _rhs(x, u, p, slope, bank, path_yaw)
    k2 = _rhs(x + 0.5 * dt * k1, u, p, slope, bank, path_yaw)
    k3 = _rhs(x + 0.5 * dt * k2, u, p, slope, bank, path_yaw)
    k4 = _rhs(x + dt * k3, u, p, slope, bank, path_yaw)
    out = x + dt / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    for i in range(OMEGA_LF, OMEGA_RR + 1):
        if out[i] < 0.0:
            out[i] = 0.0
    return out


@numba.njit(cache=False, error_model="numpy")
def _wheel_slip(x, p):
    """Largest longitudinal slip magnitude of the four wheels (package definition)."""
    if abs(x[VX]) < 0.5:
        return 0.0, 0.0
    c, s = math.cos(x[DELTA]), math.sin(x[DELTA])
    u_lf = (x[VX] + 0.5 * p.T_f * x[YAW_RATE]) * c + (x[VY] + p.a * x[YAW_RATE]) * s
    u_rf = (x[VX] - 0.5 * p.T_f * x[YAW_RATE]) * c + (x[VY] + p.a * x[YAW_RATE]) * s
    u_lr = x[VX] + 0.5 * p.T_r * x[YAW_RATE]
    u_rr = x[VX] - 0.5 * p.T_r * x[YAW_RATE]
    brake = 0.0
    drive = 0.0
    for uw, om in ((u_lf, x[OMEGA_LF]), (u_rf, x[OMEGA_RF]), (u_lr, x[OMEGA_LR]), (u_rr, x[OMEGA_RR])):
        if uw > 0.1:
            slip = 1.0 - p.R_w * om / uw
            if slip > brake:
                brake = slip
            if -slip > drive:
                drive = -slip
    return brake, drive


@numba.njit(cache=False, error_model="numpy")
def simulate_route(x0, p, path_x, path_y, path_s, path_yaw, path_kappa, v_ref, a_ref, slope, bank, stop_s, stop_dwell,
                   initial_hold, final_hold, dt, record_every, t_max, wheelbase):
    """Drive a route with the driver model; returns the recorded trace (rows x TRACE).

    The route is sampled every `ds` metres (`path_*`, `v_ref`, `a_ref`, `slope`, `bank`
    per point). `stop_s`/`stop_dwell`: where the driver stops and for how long.
    """
    n_path = path_x.shape[0]
    ds = path_s[1] - path_s[0]
    n_steps = int(t_max / dt)
    n_rec = n_steps // record_every + 2
    trace = np.zeros((n_rec, N_TRACE))
    x = x0.copy()
    idx = 0
    stop_i = 0
    hold = True
    moving = False
    hold_x, hold_y, hold_yaw = x0[SX], x0[SY], x0[YAW]
    hold_until = initial_hold
    finished = False
    brake_limit = 11.5
    drive_limit = 6.0
    rec = 0
    u = np.zeros(2)
    for step in range(n_steps + 1):
        t = step * dt
        # --- progress along the path (local nearest-point search) ---
        best = idx
        bd = 1e18
        lo = max(0, idx - 20)
        hi = min(n_path, idx + 80)
        for j in range(lo, hi):
            d = (path_x[j] - x[SX]) ** 2 + (path_y[j] - x[SY]) ** 2
            if d < bd:
                bd = d
                best = j
        idx = best
        # continuous progress along the path (the projection onto the local tangent), so that
        # grade and bank change smoothly under the car rather than in 0.5 m steps
        along = (x[SX] - path_x[idx]) * math.cos(path_yaw[idx]) + (x[SY] - path_y[idx]) * math.sin(path_yaw[idx])
        s_here = min(max(path_s[idx] + along, path_s[0]), path_s[n_path - 1])
        fi = (s_here - path_s[0]) / ds
        i0 = min(int(fi), n_path - 2)
        w1 = fi - i0
        sl = slope[i0] * (1.0 - w1) + slope[i0 + 1] * w1
        bk = bank[i0] * (1.0 - w1) + bank[i0 + 1] * w1
        dyaw = path_yaw[i0 + 1] - path_yaw[i0]
        py = path_yaw[i0] + w1 * math.atan2(math.sin(dyaw), math.cos(dyaw))
        # --- stop handling: the car is held by its brakes whenever it comes to rest ---
        v_now = x[VX]
        near_stop = stop_i < stop_s.shape[0] and stop_s[stop_i] - s_here < 6.0
        at_end = idx >= n_path - 12
        if v_now > 0.3:
            moving = True
        if not hold and moving and v_now < 0.001 and (v_ref[idx] < 0.05 or near_stop or at_end):
            hold = True
            moving = False
            hold_x, hold_y, hold_yaw = x[SX], x[SY], x[YAW]
            if at_end:
                hold_until = t + final_hold
                finished = True
            elif near_stop:
                hold_until = t + stop_dwell[stop_i]
            else:
                hold_until = t + 0.5  # stopped short of the mark: pause, then creep on
        if hold and t >= hold_until:
            if finished:
                break
            hold = False
            # every stop at or behind the car is done
            while stop_i < stop_s.shape[0] and stop_s[stop_i] < s_here + 6.0:
                stop_i += 1
        # --- driver ---
        accel_cmd = 0.0
        if hold:
            # brake hold: wheels locked, the body settles on its suspension; the package's
            # low-speed mode does not damp the lateral states, so they are held at rest
            u[0] = 0.0
            u[1] = 0.0
            x = _rk4(x, u, p, sl, bk, py, dt)
            for i in (VX, VY, YAW_RATE, VY_F, VY_R, OMEGA_LF, OMEGA_RF, OMEGA_LR, OMEGA_RR):
                x[i] = 0.0
            x[SX] = hold_x
            x[SY] = hold_y
            x[YAW] = hold_yaw
        else:
            v = x[VX]
            # Steering: curvature feed-forward (previewed over the steering lag) plus a
            # second-order correction of cross-track and heading error, scaled by speed so the
            # closed loop keeps the same bandwidth (about 1 rad/s) from garages to highways.
            jp = min(idx + int((0.15 * abs(v) + 0.5) / ds), n_path - 1)
            cy = math.cos(x[YAW])
            sy = math.sin(x[YAW])
            ex = path_x[idx] - x[SX]
            ey = path_y[idx] - x[SY]
            lat_err = -sy * ex + cy * ey  # > 0: the path is to the left
            beta = math.atan2(x[VY], v) if v > 1.0 else 0.0
            head_err = path_yaw[idx] - (x[YAW] + beta)
            head_err = math.atan2(math.sin(head_err), math.cos(head_err))
            vs = max(abs(v), 2.0)
            wn = max(0.8, 3.0 / vs)
            corr = (wn * wn * lat_err + 2.0 * 0.9 * wn * vs * head_err) / (vs * vs)
            lim = 3.0 / (vs * vs)
            corr = min(max(corr, -lim), lim)
            delta_des = math.atan(wheelbase * (path_kappa[jp] + corr))
            u[0] = (delta_des - x[DELTA]) / 0.08
            # speed: feed-forward from the profile, grade compensation, proportional feedback
            v_des = v_ref[idx]
            ahead = stop_s[stop_i] - s_here if stop_i < stop_s.shape[0] else 1e9
            if v_des < 0.8 and ahead >= 3.0 and not at_end:
                v_des = 0.8  # creep on towards the next mark
            accel_cmd = a_ref[idx] + 1.2 * (v_des - v) + G * math.sin(math.atan(sl))
            if v_des < 0.8 and v < 1.0 and (ahead < 3.0 or at_end):
                # last metre of a stop: brake proportionally down to rest, never into reverse
                accel_cmd = -(1.5 * v + 0.02) + G * math.sin(math.atan(sl))
            # ABS / traction control: limit the demand while slip is excessive
            brake_slip, drive_slip = _wheel_slip(x, p)
            if brake_slip > 0.12:
                brake_limit = max(1.0, brake_limit * 0.995)
            else:
                brake_limit = min(11.5, brake_limit * 1.0005 + 0.001)
            if drive_slip > 0.10:
                drive_limit = max(0.5, drive_limit * 0.995)
            else:
                drive_limit = min(6.0, drive_limit * 1.0005 + 0.001)
            accel_cmd = min(max(accel_cmd, -brake_limit), drive_limit)
            u[1] = accel_cmd
            x = _rk4(x, u, p, sl, bk, py, dt)
            if abs(x[VX]) < 0.1:
                # The package moves the car kinematically below 0.1 m/s but lets the lateral
                # states wander; keep them on the kinematic solution so that the velocity is
                # continuous when the dynamic model takes over (the IMU must see every change).
                lr = p.b
                beta_k = math.atan(math.tan(x[DELTA]) * lr / wheelbase)
                x[VY] = x[VX] * math.tan(beta_k)
                x[YAW_RATE] = x[VX] * math.cos(beta_k) * math.tan(x[DELTA]) / wheelbase
                x[VY_F] = x[VY] + p.a * x[YAW_RATE]
                x[VY_R] = x[VY] - p.b * x[YAW_RATE]
        if step % record_every == 0:
            row = trace[rec]
            row[0] = t
            row[1] = s_here
            row[2] = sl
            row[3] = bk
            row[4] = py
            row[5] = 1.0 if hold else 0.0
            row[6] = u[1]
            row[7] = -u[1] if u[1] < 0.0 else 0.0
            for k in range(21):
                row[8 + k] = x[_TRACE_STATE_ARR[k]]
            rec += 1
            if rec >= n_rec:
                break
    return trace[:rec]


_TRACE_STATE_ARR = np.array(_TRACE_STATE, dtype=np.int64)
