//! A session's calibration from its own data: the IMU's mount when the vehicle says
//! `mount: auto`, and the delay of its onboard channels behind the IMU.

use nalgebra::Vector3;
use serde::{Deserialize, Serialize};

use crate::calibration::{DelayEstimator, DelayMark, MountEstimator};
use crate::sensors::{ImuSample, OnboardSample};

/// 1-sigma (rad) the mount's roll and pitch need before the filter starts on it.
const START_TILT: f64 = 0.5 * std::f64::consts::PI / 180.0;
/// 1-sigma (rad) the mount's yaw needs before the filter starts on it.
const START_YAW: f64 = 1.0 * std::f64::consts::PI / 180.0;
/// 1-sigma (rad) of the yaw at which the mount is final and the estimator stops.
const FINAL_YAW: f64 = 0.05 * std::f64::consts::PI / 180.0;

/// The mount as the session uses it: angles and their 1-sigma (rad).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct MountFit {
    /// Roll, pitch, yaw (rad), `R = Rz(yaw) Ry(pitch) Rx(roll)`, sensor to vehicle.
    pub rpy: [f64; 3],
    /// Their 1-sigma (rad).
    pub sigma: [f64; 3],
    /// Windows of data behind it.
    pub windows: u32,
}

/// Seconds over which the IMU's noise is averaged.
const NOISE_TIME: f64 = 10.0;

/// The white noise the IMU shows in the vehicle, from the differences of consecutive
/// samples: `Var(x_k - x_{k-1}) = 2 σ²` for white noise of per-sample sigma σ, density
/// `σ √dt`. The car's own motion changes little between two samples at 100 Hz; the
/// engine's and the road's vibration does, and to the filter it is noise.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct NoiseMonitor {
    previous: Option<(f64, Vector3<f64>, Vector3<f64>)>,
    /// Averages of the squared differences (accelerometer, gyro) and of `dt`.
    accel: Vector3<f64>,
    gyro: Vector3<f64>,
    dt: f64,
    weight: f64,
}

impl NoiseMonitor {
    /// One reading at the CoG in the vehicle frame.
    pub fn on_imu(&mut self, t: f64, accel: &Vector3<f64>, gyro: &Vector3<f64>) {
        if let Some((t0, a0, g0)) = self.previous
            && t > t0
        {
            let dt = t - t0;
            let alpha = (dt / NOISE_TIME).min(1.0);
            let da = (accel - a0).map(|x| x * x);
            let dg = (gyro - g0).map(|x| x * x);
            self.accel += (da - self.accel) * alpha;
            self.gyro += (dg - self.gyro) * alpha;
            self.dt += (dt - self.dt) * alpha;
            self.weight += (1.0 - self.weight) * alpha;
        }
        self.previous = Some((t, *accel, *gyro));
    }

    /// The densities per axis (accelerometer m/s²/√Hz, gyro rad/s/√Hz), once a second
    /// of samples has been seen.
    pub fn densities(&self) -> Option<(Vector3<f64>, Vector3<f64>)> {
        if self.weight < 1.0 - (-1.0 / NOISE_TIME).exp() {
            return None;
        }
        // the running averages start from zero: divide by the weight they have gathered
        let density =
            |m: &Vector3<f64>| m.map(|v| (v / self.weight * 0.5 * self.dt / self.weight).sqrt());
        Some((density(&self.accel), density(&self.gyro)))
    }
}

/// A [`Calibration`] as it was at [`Calibration::mark`].
pub struct CalibrationMark {
    aligner: Option<MountEstimator>,
    mount: Option<MountFit>,
    delay: DelayMark,
    noise: NoiseMonitor,
}

/// What a session learns about its sensors as it runs.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct Calibration {
    aligner: Option<MountEstimator>,
    mount: Option<MountFit>,
    delay: DelayEstimator,
    #[serde(default)]
    noise: NoiseMonitor,
}

impl Calibration {
    /// With `auto_mount`, the mount is estimated from the data.
    pub fn new(auto_mount: bool) -> Calibration {
        Calibration {
            aligner: auto_mount.then(MountEstimator::new),
            mount: None,
            delay: DelayEstimator::new(),
            noise: NoiseMonitor::default(),
        }
    }

    /// What [`Calibration::rewind`] goes back to; the delay's histories are not copied
    /// (see [`DelayEstimator::mark`]).
    pub fn mark(&mut self) -> CalibrationMark {
        CalibrationMark {
            aligner: self.aligner.clone(),
            mount: self.mount,
            delay: self.delay.mark(),
            noise: self.noise.clone(),
        }
    }

    /// Back to the state of `m`, a mark of this calibration not committed since.
    pub fn rewind(&mut self, m: CalibrationMark) {
        self.aligner = m.aligner;
        self.mount = m.mount;
        self.delay.rewind(m.delay);
        self.noise = m.noise;
    }

    /// Keeps what came since the mark.
    pub fn commit(&mut self) {
        self.delay.commit();
    }

    /// The onboard delay's estimator.
    pub fn delay_mut(&mut self) -> &mut DelayEstimator {
        &mut self.delay
    }

    /// True while the mount is estimated and not yet good enough to start the filter on.
    pub fn waiting_for_mount(&self) -> bool {
        self.aligner.is_some() && self.mount.is_none()
    }

    /// The estimated mount, once good enough to use (None for a configured mount).
    pub fn mount(&self) -> Option<&MountFit> {
        self.mount.as_ref()
    }

    /// The onboard channels' delay behind the IMU (s), once observed.
    pub fn onboard_delay(&self) -> Option<f64> {
        self.delay.estimate().map(|e| e.delay)
    }

    /// A raw IMU sample (sensor frame).
    pub fn on_imu(&mut self, s: &ImuSample) {
        if let Some(a) = &mut self.aligner {
            a.on_imu(s);
        }
    }

    /// An IMU reading at the CoG in the vehicle frame at `t`: the onboard delay's gyro
    /// yaw rate and the noise.
    pub fn on_vehicle_imu(&mut self, t: f64, accel: &Vector3<f64>, gyro: &Vector3<f64>) {
        self.delay.on_gyro(t, gyro.z);
        self.noise.on_imu(t, accel, gyro);
    }

    /// The IMU's noise densities in the vehicle, once measured.
    pub fn noise(&self) -> Option<(Vector3<f64>, Vector3<f64>)> {
        self.noise.densities()
    }

    /// A GNSS height (m, up).
    pub fn on_gnss(&mut self, t: f64, up: f64) {
        if let Some(a) = &mut self.aligner {
            a.on_gnss(t, up);
        }
    }

    /// An onboard sample; returns a new mount to use when the estimate moved on.
    pub fn on_onboard(&mut self, s: &OnboardSample) -> Option<MountFit> {
        self.delay.on_onboard(s.t, s.yaw_rate);
        let a = self.aligner.as_mut()?;
        let before = a.windows();
        a.on_onboard(s);
        if a.windows() == before {
            return None; // the estimate changes when a window closes
        }
        let e = a.estimate()?;
        let usable = self.mount.is_some() || (e.sigma[0] <= START_TILT && e.sigma[2] <= START_YAW);
        if !usable {
            return None;
        }
        let fit = MountFit {
            rpy: e.rpy,
            sigma: e.sigma,
            windows: e.windows,
        };
        self.mount = Some(fit);
        if e.sigma[2] <= FINAL_YAW {
            self.aligner = None; // final
        }
        Some(fit)
    }
}
