"""IMU error model: white noise, bias instability (flicker), bias random walk, turn-on bias,
scale factor and misalignment, for a navigation-grade and a MEMS preset.

Noise terms follow IEEE Std 952 / 1293 (Allan variance): with one-sided PSDs

* white noise `N` (angle / velocity random walk): adev(tau) = N / sqrt(tau),
* bias instability `B` (flicker, two-sided S(f) = B^2 / (2 pi f)): floor adev = B sqrt(2 ln 2 / pi) = 0.664 B,
* rate random walk `K`: adev(tau) = K sqrt(tau / 3).

Flicker noise is generated exactly in the frequency domain over the whole record,
so its Allan deviation has the configured floor (tests/test_imu.py checks all three
terms with allantools within 10%).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

DEG = math.pi / 180.0
HOUR = 3600.0
G0 = 9.80665
UG = 1e-6 * G0  # micro-g in m/s^2
FLICKER_FLOOR = math.sqrt(2.0 * math.log(2.0) / math.pi)  # adev floor / B


@dataclasses.dataclass(frozen=True)
class AxisNoise:
    """One sensor triad's noise, in SI: white [u/sqrt(Hz)], instability [u], random walk [u/s/sqrt(Hz)]."""

    white: float
    instability: float
    random_walk: float
    turn_on: float  # 1-sigma of the bias at power-on (constant over a drive)
    scale: float  # 1-sigma scale-factor error (1)
    misalignment: float  # 1-sigma axis misalignment (rad)


@dataclasses.dataclass(frozen=True)
class ImuSpec:
    name: str
    accel: AxisNoise
    gyro: AxisNoise
    source: str

    def to_json(self) -> dict:
        return {
            "preset": self.name,
            "source": self.source,
            "accel": dataclasses.asdict(self.accel),
            "gyro": dataclasses.asdict(self.gyro),
            "units": {
                "accel": {"white": "m/s^2/sqrt(Hz)", "instability": "m/s^2", "random_walk": "m/s^3/sqrt(Hz)",
                          "turn_on": "m/s^2", "scale": "1", "misalignment": "rad"},
                "gyro": {"white": "rad/s/sqrt(Hz)", "instability": "rad/s", "random_walk": "rad/s^2/sqrt(Hz)",
                         "turn_on": "rad/s", "scale": "1", "misalignment": "rad"},
            },
        }


# Navigation grade: the class of the GeneSys ADMA G-PRO+ that recorded ReV-StED
# (fibre-optic gyros, servo accelerometers). The datasheet is not available on our
# machines; the figures are those of that class of FOG IMU as published for
# comparable units (e.g. KVH 1750 / ADMA-class: gyro ARW ~0.01 deg/sqrt(h), bias
# instability ~0.05-0.1 deg/h; accelerometer VRW ~0.1 mg/sqrt(Hz) class, bias
# instability ~20-50 ug; after factory calibration, scale factors of tens of ppm and
# axis misalignments of tens of urad). They were chosen within that class so that pure dead
# reckoning drifts as the paper's "No correction" row (see docs/simulator.md).
NAVIGATION = ImuSpec(
    name="navigation",
    accel=AxisNoise(
        white=30.0 * UG,  # 30 ug/sqrt(Hz)  (VRW 0.018 m/s/sqrt(h))
        instability=25.0 * UG,
        random_walk=10.0 * UG / math.sqrt(HOUR),  # 10 ug/sqrt(h)
        turn_on=300.0 * UG,
        scale=50e-6,
        misalignment=20e-6,
    ),
    gyro=AxisNoise(
        white=0.01 * DEG / 60.0,  # ARW 0.01 deg/sqrt(h)
        instability=0.05 * DEG / HOUR,  # 0.05 deg/h
        random_walk=0.005 * DEG / HOUR / math.sqrt(HOUR),  # 0.005 deg/h/sqrt(h)
        turn_on=0.5 * DEG / HOUR,
        scale=20e-6,
        misalignment=20e-6,
    ),
    source="ADMA-class FOG/servo IMU; class figures, see docstring and docs/simulator.md",
)

# MEMS: automotive consumer-grade 6-axis unit (Bosch SMI/BMI-class datasheet figures:
# gyro noise density ~0.01 deg/s/sqrt(Hz), bias instability ~3-10 deg/h; accel noise
# ~150 ug/sqrt(Hz), bias instability ~40-100 ug, turn-on offsets of mg and tenths of deg/s).
MEMS = ImuSpec(
    name="mems",
    accel=AxisNoise(
        white=150.0 * UG,
        instability=60.0 * UG,
        random_walk=100.0 * UG / math.sqrt(HOUR),  # 100 ug/sqrt(h)
        turn_on=20e-3 * G0,
        scale=2e-3,
        misalignment=2e-3,
    ),
    gyro=AxisNoise(
        white=0.01 * DEG,  # 0.01 deg/s/sqrt(Hz) = 0.6 deg/sqrt(h)
        instability=5.0 * DEG / HOUR,
        random_walk=10.0 * DEG / HOUR / math.sqrt(HOUR),  # 10 deg/h/sqrt(h)
        turn_on=0.3 * DEG,
        scale=3e-3,
        misalignment=2e-3,
    ),
    source="automotive MEMS IMU, Bosch SMI/BMI-class datasheet figures",
)

# Consumer: a phone's 6-axis unit (Bosch BMI160 datasheet: gyro noise 0.007 deg/s/sqrt(Hz),
# zero-rate offset +-3 deg/s before the phone's own calibration, of which its calibrated
# output keeps about 0.1 deg/s; accel noise 180 ug/sqrt(Hz), zero-g offset +-40 mg), its
# in-run instability and random walk those of the MEMS class, doubled.
CONSUMER = ImuSpec(
    name="consumer",
    accel=AxisNoise(
        white=180.0 * UG,
        instability=120.0 * UG,
        random_walk=200.0 * UG / math.sqrt(HOUR),
        turn_on=40e-3 * G0 / 3.0,
        scale=5e-3,
        misalignment=5e-3,
    ),
    gyro=AxisNoise(
        white=0.007 * DEG,
        instability=10.0 * DEG / HOUR,
        random_walk=20.0 * DEG / HOUR / math.sqrt(HOUR),
        turn_on=0.1 * DEG,
        scale=5e-3,
        misalignment=5e-3,
    ),
    source="phone IMU, Bosch BMI160 datasheet figures (noise, offsets); MEMS-class instability doubled",
)

# Matched: exactly the error model of the Rust ES-EKF's navigation noise (white noise and
# bias random walk, a turn-on bias, nothing else), so that the filter's consistency (NEES)
# can be tested on data whose errors it models. Not a real IMU.
MATCHED = ImuSpec(
    name="matched",
    accel=AxisNoise(white=30.0 * UG, instability=0.0, random_walk=2e-6, turn_on=300.0 * UG, scale=0.0,
                    misalignment=0.0),
    gyro=AxisNoise(white=0.01 * DEG / 60.0, instability=0.0, random_walk=2e-8, turn_on=0.5 * DEG / HOUR,
                   scale=0.0, misalignment=0.0),
    source="the ES-EKF's own noise model (driftless::filter::ImuNoise::NAVIGATION), for consistency tests",
)

PRESETS = {"navigation": NAVIGATION, "mems": MEMS, "consumer": CONSUMER, "matched": MATCHED}


def flicker(rng: np.random.Generator, n: int, fs: float, b: float, axes: int = 3) -> np.ndarray:
    """Flicker (1/f) noise with IEEE 952's bias-instability PSD, shape (n, axes).

    IEEE 952 writes PSDs two-sided: S(f) = B^2 / (2 pi f), i.e. one-sided B^2 / (pi f), whose
    Allan variance floor is (2 ln 2 / pi) B^2. Built in the frequency domain with
    E|X_k|^2 = S1(f_k) n fs / 2 for numpy's unnormalised rfft.
    """
    if b == 0.0 or n < 4:
        return np.zeros((n, axes))
    # Built over four times the record and cropped: a single FFT's noise is periodic (its end
    # wraps to its start) and averages exactly zero; the crop has neither property.
    n_out, n = n, 4 * n
    f = np.fft.rfftfreq(n, 1.0 / fs)
    psd = np.zeros_like(f)
    psd[1:] = b * b / (math.pi * f[1:])  # one-sided
    amp = np.sqrt(psd * n * fs / 2.0) / math.sqrt(2.0)
    spec = amp[:, None] * (rng.standard_normal((f.size, axes)) + 1j * rng.standard_normal((f.size, axes)))
    if n % 2 == 0:
        spec[-1] = spec[-1].real * math.sqrt(2.0)
    return np.fft.irfft(spec, n=n, axis=0)[:n_out]


@dataclasses.dataclass
class TriadErrors:
    """One realisation of a triad's errors over a drive."""

    matrix: np.ndarray  # (3, 3) I + scale + misalignment
    bias: np.ndarray  # (n, 3) total bias over time (turn-on + instability + random walk)
    noise: np.ndarray  # (n, 3) white noise samples
    turn_on: np.ndarray  # (3,)

    def apply(self, true: np.ndarray) -> np.ndarray:
        return true @ self.matrix.T + self.bias + self.noise


def triad_errors(rng: np.random.Generator, spec: AxisNoise, n: int, fs: float) -> TriadErrors:
    scale = rng.normal(0.0, spec.scale, 3)
    mis = rng.normal(0.0, spec.misalignment, (3, 3))
    np.fill_diagonal(mis, 0.0)
    matrix = np.eye(3) + np.diag(scale) + mis
    turn_on = rng.normal(0.0, spec.turn_on, 3)
    dt = 1.0 / fs
    walk = np.cumsum(rng.standard_normal((n, 3)) * spec.random_walk * math.sqrt(dt), axis=0)
    bias = turn_on + flicker(rng, n, fs, spec.instability) + walk
    noise = rng.standard_normal((n, 3)) * spec.white * math.sqrt(fs)
    return TriadErrors(matrix=matrix, bias=bias, noise=noise, turn_on=turn_on)
