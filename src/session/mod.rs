//! One vehicle: its filter, its velocity source, its initialisation; fed sample by
//! sample in time order through its [`Feed`]. The same code runs in the server, in
//! `driftless eval` and in `driftless replay`, so offline and served numbers are the
//! same numbers.

mod feed;
mod init;
mod manager;
mod metrics;
mod report;
mod snapshot;
mod spec;

use nalgebra::{Matrix2, Matrix3, Vector3};

use crate::filter::{
    Cov, Eskf, Gate, ImuMount, ImuNoise, Measurement, Nominal, Prior, UpdateOutcome,
};
use crate::sensors::{ExternalVelocitySample, GnssSample, ImuSample, OnboardSample, Sample};
use crate::velocity::{VelocityEstimate, VelocityFrame, VelocitySource};

pub use feed::{BatchError, Feed, FeedLimits};
pub use init::Initializer;
pub use manager::{Managed, ManagerError, ManagerLimits, SessionInfo, SessionManager};
pub use report::{Health, PoseReport};
pub use snapshot::{SNAPSHOT_FORMAT, SessionSnapshot};
pub use spec::OpenSpec;

/// What a session needs to know about its vehicle and sensors.
#[derive(Debug, Clone)]
pub struct SessionConfig {
    /// IMU position (m, vehicle frame from the CoG) and mounting rotation (rad, roll pitch yaw).
    pub imu_position: [f64; 3],
    /// See `imu_position`.
    pub imu_rpy: [f64; 3],
    /// GNSS antenna lever arm (m, vehicle frame from the CoG).
    pub antenna: Vector3<f64>,
    /// Latitude of the ENU origin (rad), for the Earth rate.
    pub latitude: f64,
    /// Gravity magnitude (m/s²).
    pub gravity: f64,
    /// IMU noise for the process model.
    pub noise: ImuNoise,
    /// Variance of the body-frame `v_z = 0` constraint that comes with every velocity (m²/s²).
    pub vz_var: f64,
    /// Variance of a zero-velocity update at standstill (m²/s²).
    pub zupt_var: f64,
    /// Probability of the innovation gate.
    pub gate: f64,
    /// Prior standard deviation of the velocity source's scale factor (1), learned while
    /// GNSS is there and held through an outage; `None`: the source's own
    /// ([`VelocitySource::scale_std`]); 0 turns the scale state off.
    pub velocity_scale_std: Option<f64>,
    /// Random walk of that scale factor (1/√s).
    pub velocity_scale_walk: f64,
}

impl SessionConfig {
    /// A vehicle's configuration with the filter's standard settings: IMU noise
    /// `noise`, a 5 cm/s body-frame `v_z = 0` constraint, 1 mm/s zero-velocity updates,
    /// a 99.99 % innovation gate, the source's prior on its scale factor and a 3e-5/√s
    /// walk. Sessions are built with it through [`OpenSpec::config`], in the server and
    /// in `driftless eval` alike, so that their poses agree.
    pub fn vehicle(
        imu_position: [f64; 3],
        imu_rpy: [f64; 3],
        antenna: [f64; 3],
        latitude: f64,
        gravity: f64,
        noise: ImuNoise,
    ) -> SessionConfig {
        SessionConfig {
            imu_position,
            imu_rpy,
            antenna: Vector3::from(antenna),
            latitude,
            gravity,
            noise,
            vz_var: 0.05 * 0.05,
            zupt_var: 1e-6,
            gate: 0.9999,
            velocity_scale_std: None,
            velocity_scale_walk: VELOCITY_SCALE_WALK,
        }
    }
}

/// The random walk of the velocity scale factor (1/√s): 0.07 % over ten minutes (chosen
/// on the validation split from 1e-5, 3e-5, 1e-4 and 3e-4).
pub const VELOCITY_SCALE_WALK: f64 = 3e-5;

/// The pose a session reports.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pose {
    /// Time (s).
    pub t: f64,
    /// The filter's nominal state.
    pub state: Nominal,
    /// Horizontal position covariance (m², ENU x and y).
    pub position_cov: Matrix2<f64>,
}

/// One vehicle's estimator.
pub struct Session {
    config: SessionConfig,
    mount: ImuMount,
    source: Box<dyn VelocitySource>,
    init: Initializer,
    filter: Option<Eskf>,
    last_imu: Option<f64>,
    standstill: bool,
    last_velocity: Option<VelocityEstimate>,
    gnss_gated_run: u32,
    recoveries: u32,
}

/// Consecutive gated GNSS fixes after which the filter is taken to have lost itself.
const GNSS_LOCKOUT: u32 = 10;

impl Session {
    /// A session that will initialise itself from standstill and GNSS.
    pub fn new(config: SessionConfig, source: Box<dyn VelocitySource>) -> Session {
        let mount = ImuMount::new(config.imu_position, config.imu_rpy);
        let init = Initializer::new(config.antenna, config.latitude);
        Session {
            config,
            mount,
            source,
            init,
            filter: None,
            last_imu: None,
            standstill: false,
            last_velocity: None,
            gnss_gated_run: 0,
            recoveries: 0,
        }
    }

    /// The velocity source's name.
    pub fn method(&self) -> &'static str {
        self.source.name()
    }

    /// The filter, once initialised.
    pub fn filter(&self) -> Option<&Eskf> {
        self.filter.as_ref()
    }

    /// How often the filter had to be reopened after refusing GNSS fixes in a row.
    pub fn recoveries(&self) -> u32 {
        self.recoveries
    }

    /// The last velocity the source gave.
    pub fn last_velocity(&self) -> Option<&VelocityEstimate> {
        self.last_velocity.as_ref()
    }

    /// The current pose, once initialised.
    pub fn pose(&self) -> Option<Pose> {
        let f = self.filter.as_ref()?;
        Some(Pose {
            t: self.last_imu.unwrap_or(0.0),
            state: *f.nominal(),
            position_cov: f.horizontal_position_covariance(),
        })
    }

    /// One sample of any stream; samples must come in [`crate::sensors::in_order`].
    pub fn apply(&mut self, sample: &Sample) {
        match sample {
            Sample::Onboard(s) => self.on_onboard(s),
            Sample::ExternalVelocity(s) => self.on_external_velocity(s),
            Sample::Gnss(s) => self.on_gnss(s),
            Sample::Imu(s) => self.on_imu(s),
        }
    }

    /// One IMU sample (sensor frame, interval mean).
    pub fn on_imu(&mut self, s: &ImuSample) {
        let (accel, gyro) = self.mount.to_cog(s.t, &s.accel, &s.gyro);
        let dt = self.last_imu.map(|t0| s.t - t0);
        self.last_imu = Some(s.t);
        match (&mut self.filter, dt) {
            (Some(f), Some(dt)) if dt > 0.0 => {
                f.predict(&accel, &gyro, dt);
                if self.standstill {
                    f.update(&Measurement::ZeroVelocity {
                        var: self.config.zupt_var,
                    });
                }
            }
            (None, _) => {
                if let Some((x, prior)) = self.init.on_imu(s.t, &accel, &gyro) {
                    self.filter = Some(self.start(x, prior));
                }
            }
            _ => {}
        }
    }

    /// One onboard sample: standstill detection and the velocity source.
    pub fn on_onboard(&mut self, s: &OnboardSample) {
        self.standstill = s.mean_wheel_speed() == 0.0;
        self.init.on_onboard(s);
        if let Some(e) = self.source.on_onboard(s) {
            self.apply_velocity(e);
        }
    }

    /// One external velocity reading (used by sources built on it).
    pub fn on_external_velocity(&mut self, s: &ExternalVelocitySample) {
        if let Some(e) = self.source.on_external_velocity(s) {
            self.apply_velocity(e);
        }
    }

    /// One GNSS fix of the antenna.
    pub fn on_gnss(&mut self, s: &GnssSample) {
        self.init.on_gnss(s);
        if let Some(f) = &mut self.filter {
            let cov = Matrix3::from_diagonal(&s.sigma.component_mul(&s.sigma));
            let m = Measurement::Gnss {
                z: s.position,
                cov,
                lever: self.config.antenna,
            };
            match f.update(&m) {
                UpdateOutcome::Gated { .. } => self.gnss_gated_run += 1,
                _ => self.gnss_gated_run = 0,
            }
            if self.gnss_gated_run >= GNSS_LOCKOUT {
                // A filter that refuses every fix is overconfident, not right: open up
                // position and velocity and take the fix (GNSS outranks dead reckoning).
                f.inflate_position_velocity(1.0, 0.25);
                f.update(&m);
                self.gnss_gated_run = 0;
                self.recoveries += 1;
            }
        }
    }

    fn apply_velocity(&mut self, e: VelocityEstimate) {
        self.last_velocity = Some(e);
        if self.standstill {
            return; // the zero-velocity update already holds the filter
        }
        let Some(f) = &mut self.filter else { return };
        let cov = Matrix2::from_diagonal(&e.var);
        let vz_var = self.config.vz_var;
        f.update(&match e.frame {
            VelocityFrame::Horizontal => Measurement::HorizontalVelocity {
                z: e.v,
                cov,
                vz_var,
            },
            VelocityFrame::Body => Measurement::BodyVelocity {
                z: e.v,
                cov,
                vz_var,
            },
        });
    }

    /// A filter from the initializer's navigation state and prior, with the scale
    /// factor's prior put in.
    fn start(&self, x: Nominal, mut prior: Prior) -> Eskf {
        let std = (self.config.velocity_scale_std).unwrap_or_else(|| self.source.scale_std());
        prior.scale = std.powi(2);
        self.filter_at(x, prior.covariance())
    }

    /// A filter with this session's noise, gravity, Earth rate, gate and scale walk.
    fn filter_at(&self, x: Nominal, p: Cov) -> Eskf {
        Eskf::new(
            x,
            p,
            self.config.noise,
            self.config.gravity,
            Eskf::earth_rate_enu(self.config.latitude),
            Gate::new(self.config.gate),
        )
        .with_scale_walk(self.config.velocity_scale_walk)
    }
}
