//! One vehicle: its filter, its velocity source, its initialisation; fed sample by
//! sample in time order. The same code runs in `driftless eval` (and, later, the server
//! and `driftless replay`), so offline and served numbers are the same numbers.

mod feed;
mod init;
mod manager;

use nalgebra::{Matrix2, Matrix3, Vector3};

use crate::drive::{CorrevitSample, GnssSample, ImuSample, OsdSample};
use crate::filter::{
    Cov, ErrorIndex as I, Eskf, Gate, ImuMount, ImuNoise, Measurement, Nominal, UpdateOutcome,
};
use crate::velocity::{VelocityEstimate, VelocityFrame, VelocitySource};

pub use feed::{BatchError, Feed, FeedLimits, Sample, drive_samples, in_order};
pub use init::Initializer;
pub use manager::{
    Health, Managed, ManagerError, ManagerLimits, OpenSpec, PoseReport, SessionInfo, SessionManager,
};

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
    /// walk. The server and `driftless eval` both build sessions
    /// with it, so that their poses agree.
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

/// Everything of a session that changes as it runs, for a snapshot; with the same
/// configuration and source it continues exactly where it was taken.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct SessionSnapshot {
    init: Initializer,
    mount_previous: Option<(f64, Vector3<f64>)>,
    filter: Option<crate::filter::EskfState>,
    last_imu: Option<f64>,
    gnss_enabled: bool,
    standstill: bool,
    last_velocity: Option<VelocityEstimate>,
    gnss_gated_run: u32,
    recoveries: u32,
    source: String,
    source_state: serde_json::Value,
}

/// One vehicle's estimator.
pub struct Session {
    config: SessionConfig,
    mount: ImuMount,
    source: Box<dyn VelocitySource>,
    init: Initializer,
    filter: Option<Eskf>,
    last_imu: Option<f64>,
    gnss_enabled: bool,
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
            gnss_enabled: true,
            standstill: false,
            last_velocity: None,
            gnss_gated_run: 0,
            recoveries: 0,
        }
    }

    /// The session's changing state.
    pub fn snapshot(&self) -> SessionSnapshot {
        SessionSnapshot {
            init: self.init.clone(),
            mount_previous: self.mount.previous(),
            filter: self.filter.as_ref().map(Eskf::state),
            last_imu: self.last_imu,
            gnss_enabled: self.gnss_enabled,
            standstill: self.standstill,
            last_velocity: self.last_velocity,
            gnss_gated_run: self.gnss_gated_run,
            recoveries: self.recoveries,
            source: self.source.name().to_string(),
            source_state: self.source.save(),
        }
    }

    /// Continues from a snapshot of a session with the same configuration and source.
    pub fn restore(&mut self, s: &SessionSnapshot) -> Result<(), String> {
        if s.source != self.source.name() {
            return Err(format!(
                "the snapshot is of a {} session, this one runs {}",
                s.source,
                self.source.name()
            ));
        }
        self.source.load(&s.source_state)?;
        self.filter = match &s.filter {
            Some(st) => {
                let mut f = self.start(st.x, Cov::zeros());
                f.set_state(st)?;
                Some(f)
            }
            None => None,
        };
        self.init = s.init.clone();
        self.mount.set_previous(s.mount_previous);
        self.last_imu = s.last_imu;
        self.gnss_enabled = s.gnss_enabled;
        self.standstill = s.standstill;
        self.last_velocity = s.last_velocity;
        self.gnss_gated_run = s.gnss_gated_run;
        self.recoveries = s.recoveries;
        Ok(())
    }

    /// The velocity source's name.
    pub fn method(&self) -> &'static str {
        self.source.name()
    }

    /// Use GNSS fixes (true) or ignore them, as in an outage (false).
    pub fn set_gnss_enabled(&mut self, enabled: bool) {
        self.gnss_enabled = enabled;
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
            state: f.x,
            position_cov: f.p.fixed_view::<2, 2>(I::P, I::P).into_owned(),
        })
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
                if let Some((x, p)) = self.init.on_imu(s.t, &accel, &gyro) {
                    self.filter = Some(self.start(x, p));
                }
            }
            _ => {}
        }
    }

    /// One onboard sample: standstill detection and the velocity source.
    pub fn on_osd(&mut self, s: &OsdSample) {
        self.standstill = s.mean_wheel_speed() == 0.0;
        self.init.on_osd(s);
        if let Some(e) = self.source.on_osd(s) {
            self.apply_velocity(e);
        }
    }

    /// One external velocity reading (used by sources built on it).
    pub fn on_external(&mut self, s: &CorrevitSample) {
        if let Some(e) = self.source.on_external(s) {
            self.apply_velocity(e);
        }
    }

    /// One GNSS fix (ignored while GNSS is disabled).
    pub fn on_gnss(&mut self, s: &GnssSample) {
        if !self.gnss_enabled {
            return;
        }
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
                for i in I::P..I::V + 3 {
                    f.p[(i, i)] += if i < I::V { 1.0 } else { 0.25 };
                }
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

    /// A filter from the initializer's navigation state and covariance, with the scale
    /// factor's prior.
    fn start(&self, x: Nominal, mut p: Cov) -> Eskf {
        let std = (self.config.velocity_scale_std).unwrap_or_else(|| self.source.scale_std());
        p[(I::SCALE, I::SCALE)] = std.powi(2);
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
