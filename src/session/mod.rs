//! One vehicle: its filter, its velocity source, its initialisation; fed sample by
//! sample in time order through its [`Feed`]. The same code runs in the server, in
//! `driftless eval` and in `driftless replay`, so offline and served numbers are the
//! same numbers.

mod calibrate;
mod carry;
mod feed;
mod freeze;
mod gnss;
mod init;
mod integrity;
mod manager;
mod metrics;
mod monitor;
mod report;
mod rollback;
mod snapshot;
mod spec;
mod stored;
mod trace;
mod vehicle;

use nalgebra::{Matrix2, Matrix3, Vector3};

use crate::filter::{
    Cov, Eskf, Gate, GaussMarkov, ImuGrade, ImuMount, ImuNoise, Measurement, Nominal, Prior,
    ReceiverError, UpdateOutcome,
};
use crate::sensors::{ExternalVelocitySample, GnssSample, ImuSample, OnboardSample, Sample};
use crate::velocity::{VelocityEstimate, VelocityFrame, VelocitySource};

pub use calibrate::Calibration;
use carry::AccelHistory;
pub use feed::{BatchError, Feed, FeedLimits, MAX_TIME_JUMP_S};
use freeze::WheelFreeze;
pub use gnss::{GNSS_ERRORS, GnssMonitor, HEALTHY_AFTER, INFLATE_AFTER, RESET_AFTER, Recovery};
pub use init::{Initializer, Start};
pub use integrity::{Integrity, exceeds};
pub use manager::{
    Managed, ManagerError, ManagerLimits, Pushed, SessionInfo, SessionManager, TryPush,
};
pub use metrics::describe as describe_metrics;
pub use monitor::{SourceMonitor, SourceState};
pub use report::{Health, MonitorReport, PoseReport};
pub use rollback::SessionMark;
pub use snapshot::{SNAPSHOT_FORMAT, SessionSnapshot, SnapshotKeys, TakenSnapshot};
pub use spec::{
    DEFAULT_FALLBACK, MAX_VEHICLE_ID, OpenSpec, SessionDefaults, check_vehicle_id, fallback_chain,
};
pub use stored::{LOG_NAMES, LOGS, LogMarks, StoredWrite};
pub use trace::{Glance, Now, Posted, TRACE_EVERY_S, TRACE_KEEP_S, Trace, TraceFix, TracePoint};
use vehicle::Learner;
pub use vehicle::{BETWEEN_SESSIONS_S, MIN_SECONDS, SourceCalibration, VehicleCalibration};

/// What a session needs to know about its vehicle and sensors.
#[derive(Debug, Clone)]
pub struct SessionConfig {
    /// IMU position (m, vehicle frame from the CoG) and mounting rotation (rad, roll pitch yaw).
    pub imu_position: [f64; 3],
    /// See `imu_position`.
    pub imu_rpy: [f64; 3],
    /// Estimate the mounting rotation from the data instead (`mount: auto`); `imu_rpy`
    /// is then ignored.
    pub mount_auto: bool,
    /// The IMU's class: its bias priors (and, through `noise`, its process noise).
    pub grade: ImuGrade,
    /// GNSS antenna lever arm (m, vehicle frame from the CoG).
    pub antenna: Vector3<f64>,
    /// Latitude of the ENU origin (rad), for the Earth rate.
    pub latitude: f64,
    /// Gravity magnitude (m/s²).
    pub gravity: f64,
    /// IMU noise for the process model.
    pub noise: ImuNoise,
    /// Variance of the body-frame `v_z = 0` constraint that comes with every velocity
    /// (m²/s²), at rest.
    pub vz_var: f64,
    /// The body's pitch against its velocity the constraint allows (rad): its sigma grows
    /// by this times the speed.
    pub vz_pitch: f64,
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
    /// Model the sources' and the receiver's correlated errors in the actual covariance
    /// (their Gauss-Markov states, from each source's
    /// [`ErrorModel`](crate::velocity::ErrorModel) and [`SessionConfig::gnss_errors`]);
    /// false takes all of their error as white (the ablation). The gain never depends
    /// on it.
    pub correlated_errors: bool,
    /// The GNSS receiver's error model (its correlated part only where
    /// `correlated_errors`).
    pub gnss_errors: crate::velocity::AxisError,
}

impl SessionConfig {
    /// A vehicle's configuration with the filter's standard settings: an IMU of `grade`
    /// (its noise and bias priors), a body-frame `v_z = 0` constraint of 5 cm/s plus 0.01 rad times the speed, 1 mm/s zero-velocity updates,
    /// a 99.99 % innovation gate, the source's prior on its scale factor and a 3e-5/√s
    /// walk. Sessions are built with it through [`OpenSpec::config`], in the server and
    /// in `driftless eval` alike, so that their poses agree.
    pub fn vehicle(
        imu_position: [f64; 3],
        imu_rpy: [f64; 3],
        antenna: [f64; 3],
        latitude: f64,
        gravity: f64,
        grade: ImuGrade,
    ) -> SessionConfig {
        SessionConfig {
            imu_position,
            imu_rpy,
            mount_auto: false,
            grade,
            noise: grade.spec().noise,
            antenna: Vector3::from(antenna),
            latitude,
            gravity,
            vz_var: 0.05 * 0.05,
            vz_pitch: VZ_PITCH,
            zupt_var: 1e-6,
            gate: 0.9999,
            velocity_scale_std: None,
            velocity_scale_walk: VELOCITY_SCALE_WALK,
            correlated_errors: true,
            gnss_errors: GNSS_ERRORS,
        }
    }
}

/// A navigation-grade vehicle with everything at the CoG, for the tests of the session's
/// parts.
#[cfg(test)]
pub(crate) fn test_config() -> SessionConfig {
    SessionConfig::vehicle(
        [0.0; 3],
        [0.0; 3],
        [0.0; 3],
        0.8,
        9.81,
        ImuGrade::Navigation,
    )
}

/// The body's pitch against its velocity that the `v_z = 0` constraint allows (rad): a
/// car pitches by about a degree on its suspension when braking or accelerating hard, and
/// a mount estimated from gravity carries the road's mean grade (half a degree on the
/// real drive, `docs/real-drives.md`). Without it, at highway speed the constraint refused
/// every velocity of a simulated drive and the filter dead-reckoned on the IMU alone.
pub const VZ_PITCH: f64 = 0.01;

/// The sigma of an onboard delay not measured yet (s): half the largest the session
/// compensates, about the RMS distance of a delay anywhere in it from a source's
/// allowance.
const UNMEASURED_DELAY_SIGMA: f64 = 0.5 * crate::sensors::MAX_ONBOARD_DELAY;

/// How well the filter's acceleration is known over the span a late standstill is
/// carried (m/s²): its tilt and accelerometer bias, generously for a consumer IMU.
const ZUPT_CARRY_SIGMA: f64 = 0.02;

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

/// One velocity source of a session's chain and its monitor.
struct Link {
    source: Box<dyn VelocitySource>,
    monitor: SourceMonitor,
    /// Its `v_x` scale against the filter's while it waits with GNSS there.
    scale: StandbyScale,
    /// What it learns about itself on this vehicle, from what earlier sessions did.
    learner: Learner,
}

impl Link {
    fn new(source: Box<dyn VelocitySource>) -> Link {
        Link {
            source,
            monitor: SourceMonitor::default(),
            scale: StandbyScale::default(),
            learner: Learner::default(),
        }
    }
}

/// A standby source's scale factor: the least-squares ratio of its `v_x` to the
/// filter's, forgetting over [`StandbyScale::MEMORY_S`], so that it takes over calibrated
/// (the filter's scale state is the source in use's).
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct StandbyScale {
    zv: f64,
    vv: f64,
    t: Option<f64>,
}

impl StandbyScale {
    /// Seconds of memory.
    const MEMORY_S: f64 = 60.0;
    /// Fewest (m/s)² of `v_x` seen before the estimate counts (a few seconds of driving).
    const MIN_VV: f64 = 1000.0;

    fn observe(&mut self, t: f64, measured: f64, filter: f64) {
        let keep = self
            .t
            .map_or(1.0, |t0| (-(t - t0).max(0.0) / Self::MEMORY_S).exp());
        self.zv = self.zv * keep + measured * filter;
        self.vv = self.vv * keep + filter * filter;
        self.t = Some(t);
    }

    /// `s` with the source reading `(1 + s)` times the filter's `v_x`, once known.
    fn scale(&self) -> Option<f64> {
        (self.vv >= Self::MIN_VV).then(|| self.zv / self.vv - 1.0)
    }
}

/// The scale factor and mounting angle a source starts with and their variances: its
/// priors (`scale_std`: the scale's), centred on the vehicle's calibration where it has
/// one, the scale's variance then its calibration's grown by
/// [`BETWEEN_SESSIONS_S`] of the scale's walk (`walk`, 1/√s). Never surer than the prior;
/// a scale held fixed (`scale_std` 0) or a source without an angle stays so, and a value
/// beyond 3 prior sigmas is not taken.
fn start_states(link: &Link, scale_std: f64, walk: f64) -> (f64, f64, f64, f64) {
    let (scale_prior, angle_prior) = (scale_std.powi(2), link.source.boresight_std().powi(2));
    match link.learner.start() {
        Some(c) => {
            let between = walk.powi(2) * BETWEEN_SESSIONS_S;
            let scale_var = (c.scale_std.powi(2) + between).min(scale_prior);
            // a value beyond 3 sigmas of the prior is a session that went astray (or a
            // client's doing), not the vehicle: it starts from the prior's centre (and a
            // state held fixed, prior 0, stays at 0)
            let within = |v: f64, prior: f64| {
                if v.abs() <= 3.0 * prior.sqrt() {
                    v
                } else {
                    0.0
                }
            };
            let scale = within(c.scale, scale_prior);
            let angle = within(c.boresight_rad, angle_prior);
            (scale, scale_var, angle, angle_prior)
        }
        None => (0.0, scale_prior, 0.0, angle_prior),
    }
}

/// Seconds without a fix after which a car that moves is levelled and dead reckoned in a
/// frame of its own until its first course (a start in a parking garage).
const GNSS_ABSENT: f64 = 1.0;
/// Seconds a filter in a frame of its own journals at most (about 14 kB a second): a
/// longer wait starts its journal again from its state then.
const JOURNAL_SPAN: f64 = 120.0;

/// A filter that runs in a frame of the car's own heading before its first course.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Provisional {
    /// When it started (s).
    since: f64,
    /// Whether its journal starts at the filter's start, whose gyro bias a standstill
    /// measured (if the car stood).
    measured_gyro: bool,
}

/// One vehicle's estimator.
pub struct Session {
    config: SessionConfig,
    mount: ImuMount,
    /// The velocity sources, the session's own first, then its fallbacks: the first
    /// that is not suspended is applied, the others are tested (none left: no
    /// correction).
    chain: Vec<Link>,
    /// The link the filter took its last velocity from.
    in_use: Option<usize>,
    init: Initializer,
    filter: Option<Eskf>,
    /// While the car moves before its first course: `filter` runs in a frame of the
    /// car's own heading and journals what it is told, to be told again in the
    /// navigation frame ([`Provisional`]).
    provisional: Option<Provisional>,
    start: Option<Start>,
    last_imu: Option<f64>,
    /// The last IMU reading at the CoG (vehicle frame): the delay compensation's
    /// acceleration.
    last_reading: Option<(Vector3<f64>, Vector3<f64>)>,
    standstill: bool,
    last_velocity: Option<VelocityEstimate>,
    gnss: GnssMonitor,
    calibration: Calibration,
    /// Whether the wheel speeds froze under a car the IMU says changes speed.
    wheels: WheelFreeze,
    /// The body's recent acceleration, for velocities stamped late.
    accel: AccelHistory,
    /// The newest onboard sample's stamp.
    last_onboard: Option<f64>,
    /// Every so many seconds a mark in the filter's recorded history, for a smoother
    /// ([`Session::record_history`]); `None`: nothing recorded.
    history_every: Option<f64>,
    /// The time of the next mark.
    next_mark: f64,
}

impl Session {
    /// A session that will initialise itself from GNSS, at standstill or in motion.
    pub fn new(config: SessionConfig, source: Box<dyn VelocitySource>) -> Session {
        let mount = ImuMount::new(config.imu_position, config.imu_rpy);
        let init = Initializer::new(config.antenna, config.latitude, &config.grade.spec());
        let calibration = Calibration::new(config.mount_auto);
        Session {
            config,
            mount,
            chain: vec![Link::new(source)],
            in_use: Some(0),
            init,
            filter: None,
            provisional: None,
            start: None,
            last_imu: None,
            last_reading: None,
            standstill: false,
            last_velocity: None,
            gnss: GnssMonitor::default(),
            calibration,
            wheels: WheelFreeze::default(),
            accel: AccelHistory::default(),
            last_onboard: None,
            history_every: None,
            next_mark: f64::NEG_INFINITY,
        }
    }

    /// Records the filter's forward pass from its start, with a mark at the first IMU
    /// sample of every `every` seconds, for [`Session::smoothed`] (offline: the record
    /// grows with the drive; a few kB per update and mark).
    pub fn record_history(&mut self, every: f64) {
        self.history_every = Some(every);
        if let Some(f) = &mut self.filter {
            f.record_history();
        }
    }

    /// The Rauch-Tung-Striebel smoothed state at each mark so far (empty unless
    /// [`Session::record_history`] was asked for before the filter started).
    pub fn smoothed(&self) -> Vec<crate::filter::smoother::Smoothed> {
        self.filter
            .as_ref()
            .and_then(|f| f.history())
            .map_or_else(Vec::new, |h| h.smooth())
    }

    /// Falls back to `sources`, in order, when the ones before are suspended.
    pub fn with_fallback(mut self, sources: Vec<Box<dyn VelocitySource>>) -> Session {
        self.chain.extend(sources.into_iter().map(Link::new));
        self
    }

    /// The velocity source's name.
    pub fn method(&self) -> &'static str {
        self.chain[0].source.name()
    }

    /// The source whose estimates the filter takes now (`none`: every one suspended).
    pub fn source_in_use(&self) -> &'static str {
        self.active()
            .map_or("none", |i| self.chain[i].source.name())
    }

    /// Each source of the chain, in order, with its monitor.
    pub fn monitors(&self) -> impl Iterator<Item = (&'static str, &SourceMonitor)> {
        self.chain.iter().map(|l| (l.source.name(), &l.monitor))
    }

    fn active(&self) -> Option<usize> {
        self.chain
            .iter()
            .position(|l| l.monitor.state() != SourceState::Suspended)
    }

    /// The filter, once initialised (not while it runs in a frame of its own).
    pub fn filter(&self) -> Option<&Eskf> {
        self.filter.as_ref().filter(|_| self.provisional.is_none())
    }

    /// Whether the filter runs in the navigation frame: the initializer is done.
    fn started(&self) -> bool {
        self.filter.is_some() && self.provisional.is_none()
    }

    /// Since when the car has been levelled and dead reckoned before its first course
    /// (s), while it is.
    pub fn aligning_since(&self) -> Option<f64> {
        self.provisional.map(|p| p.since)
    }

    /// How often the filter was reset to GNSS after refusing consistent fixes.
    pub fn recoveries(&self) -> u32 {
        self.gnss.resets()
    }

    /// The GNSS record: last accepted fix, resets, recovery.
    pub fn gnss(&self) -> &GnssMonitor {
        &self.gnss
    }

    /// What the session estimated about its sensors (mount, onboard delay).
    pub fn calibration(&self) -> &Calibration {
        &self.calibration
    }

    /// What this session learned about its velocity sources on this vehicle, with what
    /// it started from ([`Session::start_calibrated`]) carried in: the sources that ran
    /// [`MIN_SECONDS`] with GNSS, and those it was given.
    pub fn vehicle_calibration(&self) -> VehicleCalibration {
        let mut out = VehicleCalibration::default();
        for link in &self.chain {
            let learned = link
                .learner
                .learned(link.source.error_model().tau())
                .or(link.learner.start().copied());
            if let Some(c) = learned {
                out.sources.insert(link.source.name().to_string(), c);
            }
        }
        out
    }

    /// Starts from what the vehicle's earlier sessions learned: each source of the
    /// chain with an entry has its bias subtracted and its variance inflated by its
    /// noise ratio from now on, and the filter's scale and mounting angle start from
    /// its values (under the source's own prior variance at most: never surer than a
    /// session that knows nothing). For a session not yet initialised; an entry that
    /// fails [`SourceCalibration::check`] is ignored.
    pub fn start_calibrated(&mut self, calibration: &VehicleCalibration) {
        for link in &mut self.chain {
            if let Some(c) = calibration.sources.get(link.source.name())
                && c.check().is_ok()
            {
                link.learner = Learner::from(Some(*c));
            }
        }
    }

    /// Whether a source of the chain started from the vehicle's calibration.
    pub fn started_calibrated(&self) -> bool {
        self.chain.iter().any(|l| l.learner.start().is_some())
    }

    /// How the filter was started, once it was.
    pub fn start(&self) -> Option<Start> {
        self.start
    }

    /// The IMU grade the session filters with.
    pub fn grade(&self) -> ImuGrade {
        self.config.grade
    }

    /// The last velocity the source gave.
    pub fn last_velocity(&self) -> Option<&VelocityEstimate> {
        self.last_velocity.as_ref()
    }

    /// The current pose, once initialised.
    pub fn pose(&self) -> Option<Pose> {
        let f = self.filter()?;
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
        self.calibration.on_imu(s);
        let (accel, gyro) = self.mount.to_cog(s.t, &s.accel, &s.gyro);
        let dt = self.last_imu.map(|t0| s.t - t0);
        self.last_imu = Some(s.t);
        self.last_reading = Some((accel, gyro));
        if self.calibration.waiting_for_mount() {
            return; // nothing is known in the vehicle frame yet
        }
        self.calibration.on_vehicle_imu(s.t, &accel, &gyro);
        // where a filter that ran in a frame of its own learns its position
        let mut at_fix = None;
        if self.filter.is_none() || self.provisional.is_some() {
            if let Some((x, prior, start)) = self.init.on_imu(s.t, &accel, &gyro) {
                self.start = Some(start);
                // its samples are of no use from here on: a smaller snapshot and mark
                self.init.forget_samples();
                match self.aligned(&x, &prior) {
                    Some(f) => {
                        // at the last sample: this one is predicted below
                        at_fix = Some((x.p, prior.position));
                        self.filter = Some(f);
                    }
                    None => {
                        // the filter starts at this sample
                        let mut f = self.open_filter(x, prior);
                        if self.history_every.is_some() {
                            f.record_history();
                        }
                        self.filter = Some(f);
                        self.provisional = None;
                        return;
                    }
                }
                self.provisional = None;
            } else if self.filter.is_none() {
                if !self.init.fix_within(s.t, GNSS_ABSENT)
                    && let Some((x, prior)) = self.init.provisional(s.t)
                {
                    let mut f = self.open_filter(x, prior);
                    f.keep_journal(s.t);
                    self.filter = Some(f);
                    self.init.freeze_means();
                    self.provisional = Some(Provisional {
                        since: s.t,
                        measured_gyro: true,
                    });
                }
                return;
            } else if let Some(p) = self.provisional {
                self.restart_journal(s.t, p);
            }
        }
        match (&mut self.filter, dt) {
            (Some(f), Some(dt)) if dt > 0.0 => {
                if let (true, Some((a, g))) =
                    (self.config.grade.spec().vibration, self.calibration.noise())
                {
                    f.set_measured_noise(&a, &g);
                }
                let a = f.body_acceleration(&accel, &gyro);
                f.predict(&accel, &gyro, dt);
                self.wheels.on_acceleration(s.t, a.x, dt);
                self.accel.push(s.t - dt, s.t, a.xy());
                if self.standstill {
                    // the wheels said still at their stamp less the onboard delay: the
                    // car's velocity now is what the IMU sensed since (nothing while it
                    // stands; the move-off while late wheel speeds still read zero)
                    let since = self
                        .last_onboard
                        .zip(self.calibration.onboard_delay())
                        .map(|(t, d)| t - d);
                    // older than the history (a stale stream): taken as standing now
                    let (moved, var) =
                        match since.and_then(|t| Some((t, self.accel.change_since(t)?))) {
                            Some((t0, dv)) => (
                                f.nominal().q * Vector3::new(dv.x, dv.y, 0.0),
                                self.config.zupt_var + (ZUPT_CARRY_SIGMA * (s.t - t0)).powi(2),
                            ),
                            None => (Vector3::zeros(), self.config.zupt_var),
                        };
                    f.update(&Measurement::ZeroVelocity { var, moved });
                }
                if let Some(every) = self.history_every
                    && s.t >= self.next_mark
                {
                    f.mark(s.t);
                    self.next_mark = if s.t - self.next_mark < every {
                        self.next_mark + every
                    } else {
                        s.t + every
                    };
                }
            }
            _ => {}
        }
        if let (Some((p, var)), Some(f)) = (at_fix, &mut self.filter) {
            f.reset_position(p, var);
        }
    }

    /// A journal of at most `JOURNAL_SPAN`: past it, the filter in its own frame starts
    /// its journal again from its state then. What the Earth's rate taken out in that
    /// frame did to its attitude and gyro bias, no replay will take out any more, so the
    /// filter is levelled again in motion first (a garage left after 3 min would
    /// otherwise come out with its heading 0.1 rad off and drift 6 m in a 30 s outage,
    /// against 0.3 m for a session that joins at the exit; `tests/garage_start.rs`).
    /// Levelling waits while the car turns or speeds up, and where it never can, the
    /// filter admits the error instead ([`Eskf::admit_frame_rate_error`]).
    fn restart_journal(&mut self, t: f64, p: Provisional) {
        let Some(f) = &self.filter else { return };
        let since = f.journal().map_or(p.since, |j| j.t0());
        if f.journal().is_some() && t - since <= JOURNAL_SPAN {
            return;
        }
        let level = self.init.level_in_motion(t);
        let Some(f) = &mut self.filter else { return };
        match level {
            Some(level) => f.relevel(&level),
            None if f.journal().is_none() || t - since > 1.5 * JOURNAL_SPAN => {
                f.admit_frame_rate_error(t - since)
            }
            None => return,
        }
        f.keep_journal(t);
        self.provisional = Some(Provisional {
            measured_gyro: false,
            ..p
        });
    }

    /// The filter that ran in a frame of its own, told everything again from its start
    /// in the navigation frame of `x` (the first course's state, prior `prior`): turned
    /// by the heading between the two frames now, a standstill's gyro bias with the
    /// Earth's rate taken out in the right frame, then the course's heading variance.
    /// None: no such filter, or its replay failed.
    fn aligned(&self, x: &Nominal, prior: &Prior) -> Option<Eskf> {
        let provisional = self.provisional?;
        let f = self.filter.as_ref()?;
        let journal = f.journal()?;
        let heading = crate::filter::measurement::heading;
        let psi = heading(x) - heading(f.nominal());
        let turn = nalgebra::Rotation3::from_axis_angle(&Vector3::z_axis(), psi);
        let shift = x.p - turn * f.nominal().p;
        let start = journal.start();
        let measured = provisional
            .measured_gyro
            .then(|| {
                let q = nalgebra::UnitQuaternion::from_rotation_matrix(&turn) * start.nominal().q;
                self.init.gyro_bias_at(&q)
            })
            .flatten();
        let mut replayed = journal
            .replay(|g| {
                g.turn(psi, shift);
                if let Some(b) = measured {
                    g.reset_gyro_bias(b);
                }
            })
            .ok()?;
        // the frame's heading was taken as known, and the gyro bias about z took what
        // turned it: the course knows the heading this well, and of the bias nothing is
        // known but what the start knew
        let bz = crate::filter::ErrorIndex::BW + 2;
        replayed.reset_heading(
            prior.attitude.z,
            measured.unwrap_or(start.nominal().b_w).z,
            start.design_covariance()[(bz, bz)],
        );
        if !replayed.is_finite() {
            return None;
        }
        if self.history_every.is_some() {
            replayed.record_history();
        }
        Some(replayed)
    }

    /// One onboard sample: standstill detection, calibration and the velocity source.
    pub fn on_onboard(&mut self, s: &OnboardSample) {
        self.standstill = s.mean_wheel_speed() == 0.0;
        self.last_onboard = Some(s.t);
        if let Some(fit) = self.calibration.on_onboard(s) {
            // the estimate moved on: the filter follows it (changes shrink as it converges)
            let previous = self.mount.previous();
            self.mount = ImuMount::new(self.config.imu_position, fit.rpy);
            self.mount.set_previous(previous);
        }
        if !self.started() {
            self.init.on_onboard(s);
        }
        let frozen = self.wheels.on_wheels(
            s.t,
            [
                s.wheel_speed_fl,
                s.wheel_speed_fr,
                s.wheel_speed_rl,
                s.wheel_speed_rr,
            ],
        );
        for i in 0..self.chain.len() {
            if let Some(e) = self.chain[i].source.on_onboard(s) {
                if frozen {
                    // every onboard source reads the wheel speeds (the learned ones
                    // through their window): none of them may be applied
                    self.chain[i].monitor.fault(e.t);
                }
                let allowed = self.chain[i].source.onboard_delay_allowed();
                self.apply_velocity(i, e, allowed);
            }
        }
    }

    /// One external velocity reading (used by sources built on it).
    pub fn on_external_velocity(&mut self, s: &ExternalVelocitySample) {
        for i in 0..self.chain.len() {
            if let Some(e) = self.chain[i].source.on_external_velocity(s) {
                self.apply_velocity(i, e, None);
            }
        }
    }

    /// One GNSS fix of the antenna.
    pub fn on_gnss(&mut self, s: &GnssSample) {
        self.calibration.on_gnss(s.t, s.position.z);
        if !self.started() {
            self.init.on_gnss(s);
        }
        if self.provisional.is_some() {
            return; // its frame is not the fixes' until a course turns it
        }
        let Some(f) = &mut self.filter else { return };
        let cov = Matrix3::from_diagonal(&s.sigma.component_mul(&s.sigma));
        // a fix stamped after the filter's last IMU sample: where the antenna was then
        // (first order; at 30 m/s one 10 ms IMU interval is 0.3 m)
        let ahead = self.last_imu.map_or(0.0, |t| (s.t - t).max(0.0));
        let m = Measurement::Gnss {
            z: s.position - f.nominal().v * ahead,
            cov,
            lever: self.config.antenna,
        };
        // the gain takes the fix as white with its sigma; the actual covariance takes the
        // receiver's model: a white part and a part the receiver's error states carry
        let model = self.config.gnss_errors;
        let actual = s.sigma.component_mul(&s.sigma) * model.variance_scale;
        let rho = if self.config.correlated_errors {
            model.correlated
        } else {
            0.0
        };
        f.set_receiver_error(ReceiverError {
            tau: model.tau_s,
            var: actual * rho,
        });
        let white = Matrix3::from_diagonal(&(actual * (1.0 - rho)));
        match f.update_gnss(&m, &white) {
            UpdateOutcome::Applied { .. } => self.gnss.accepted(s.t),
            UpdateOutcome::Gated { .. } | UpdateOutcome::NotPositiveDefinite => {
                match self.gnss.refused(s) {
                    Recovery::Wait => {}
                    Recovery::Inflate => {
                        // refused in a row: the filter is less sure than it says; offer
                        // the fix again
                        f.inflate_position_velocity(1.0, 0.25);
                        if let UpdateOutcome::Applied { .. } = f.update_gnss(&m, &white) {
                            self.gnss.accepted(s.t);
                        }
                    }
                    Recovery::Reset(r) => {
                        // the fixes agree with each other and not with the filter: GNSS
                        // outranks dead reckoning
                        let lever = f.nominal().q * self.config.antenna;
                        f.reset_position_velocity(
                            r.position - lever,
                            r.velocity,
                            r.position_var,
                            r.velocity_var,
                        );
                    }
                }
            }
        }
    }

    /// A velocity of source `i` of the chain; `allowed`: from onboard samples, of the car
    /// the onboard channels' delay less this much ago (`None`: at its stamp). The source
    /// in use updates the filter (its variance scaled by its monitor); every source's
    /// innovation is tested.
    fn apply_velocity(&mut self, i: usize, mut e: VelocityEstimate, allowed: Option<f64>) {
        // the vehicle's calibration of the source: its bias out, its variance as noisy as
        // it was on this vehicle (none: zero and one)
        let learner = &self.chain[i].learner;
        let inflation = learner.inflation();
        e.v -= learner.bias();
        e.var = e.var.component_mul(&inflation);
        if let Some(p) = &mut e.parts {
            p.aleatoric = p.aleatoric.component_mul(&inflation);
            p.epistemic = p.epistemic.component_mul(&inflation);
        }
        let now = self.active();
        if now != self.in_use {
            self.switch_to(now);
        }
        let active = now == Some(i);
        if active {
            self.last_velocity = Some(e);
        }
        if self.standstill {
            return; // the zero-velocity update already holds the filter
        }
        let Some(f) = &mut self.filter else { return };
        // the estimate describes the car at its stamp less the onboard channels' delay
        // (what the source does not allow for already); the filter is at its last IMU
        // sample: carry the velocity to the filter's time by what the IMU sensed in
        // between (`carry.rs`; first order by the acceleration sensed now where there is
        // no history yet)
        let delay = match (allowed, self.calibration.onboard_delay()) {
            (Some(allowed), Some(measured)) => measured - allowed,
            _ => 0.0,
        };
        let ahead = self.last_imu.map_or(0.0, |t| e.t - t);
        let shift = delay - ahead;
        if shift != 0.0 {
            if let Some(dv) = self.accel.change_since(e.t - delay) {
                e.v += dv;
            } else if let Some((accel, gyro)) = self.last_reading {
                e.v += f.body_acceleration(&accel, &gyro).xy() * shift;
            }
        }
        // the gain takes the source's own sigma as white (the design: what the drift
        // figures are tuned with); the actual covariance takes its error model, a
        // calibrated white part for this update and a correlated part in the filter's
        // Gauss-Markov states
        // a delay not measured yet (its estimator needs the car to turn): the velocity is
        // of the car up to `MAX_ONBOARD_DELAY` before its stamp, off by the acceleration
        // times that, white in both covariances; without it a car moving off at 1.6 m/s²
        // with its onboard stream 0.1 s late put -2.9 % into the scale state
        let unmeasured = match (allowed, self.calibration.onboard_delay()) {
            (Some(_), None) => self
                .accel
                .latest()
                .map_or_else(nalgebra::Vector2::zeros, |a| {
                    (a * UNMEASURED_DELAY_SIGMA).map(|x| x * x)
                }),
            _ => nalgebra::Vector2::zeros(),
        };
        let link = &mut self.chain[i];
        let model = link.source.error_model();
        let reported = e.var.component_div(&model.reported_variance_scale());
        let own = reported + unmeasured;
        let actual = reported.component_mul(&model.variance_scale());
        let rho = if self.config.correlated_errors {
            model.correlated()
        } else {
            nalgebra::Vector2::zeros()
        };
        let white = actual.component_mul(&rho.map(|r| 1.0 - r)) + unmeasured;
        // v_z = 0 holds for the road plane; the body pitches against its velocity on the
        // suspension (braking, accelerating) and the IMU's mount is known to a fraction
        // of a degree: the constraint's sigma grows with the speed
        let vz_var = (self.config.vz_var.sqrt() + self.config.vz_pitch * e.v.x.abs()).powi(2);
        let measurement = |scale: f64| {
            let cov = Matrix2::from_diagonal(&(own * scale));
            match e.frame {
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
            }
        };
        let tested = f.nis(&measurement(1.0));
        let with_gnss = self
            .gnss
            .last_accepted()
            .zip(self.last_imu)
            .is_some_and(|(fix, t)| t - fix <= 1.0);
        if !active && with_gnss {
            let x = f.nominal();
            let v_x = match e.frame {
                VelocityFrame::Horizontal => crate::filter::measurement::horizontal_velocity(x).x,
                VelocityFrame::Body => crate::filter::measurement::body_velocity(x).x,
            };
            link.scale.observe(e.t, e.v.x, v_x);
        }
        if active && with_gnss {
            // what the vehicle's next session starts from
            let (residual, var) = f.residual(&measurement(1.0));
            let (m, m_std) = f.boresight();
            let states = [f.nominal().s, f.scale_std(), m, m_std];
            link.learner.observe(e.t, &residual, &var, states);
        }
        if active {
            // a source the monitor de-weights has larger errors than its model says: the
            // actual noise grows with the design's
            let inflation = link.monitor.inflation();
            f.set_correlated_error(GaussMarkov {
                tau: model.tau(),
                var: actual.component_mul(&rho) * inflation,
            });
            f.update_velocity(
                &measurement(inflation),
                &Matrix2::from_diagonal(&(white * inflation)),
            );
        }
        if let Some((nis, dof)) = tested {
            link.monitor.observe(e.t, nis, dof);
        }
    }

    /// Another link of the chain takes over (or none): the filter's scale state becomes
    /// the new source's, as it showed while waiting, under its prior's variance.
    fn switch_to(&mut self, next: Option<usize>) {
        self.in_use = next;
        let (Some(i), Some(f)) = (next, &mut self.filter) else {
            return;
        };
        let link = &self.chain[i];
        let std = (self.config.velocity_scale_std).unwrap_or_else(|| link.source.scale_std());
        let (scale, scale_var, angle, angle_var) =
            start_states(link, std, self.config.velocity_scale_walk);
        // what it showed while waiting is of this session: it outranks an earlier one's
        f.reset_scale(link.scale.scale().unwrap_or(scale), scale_var);
        f.reset_boresight(angle, angle_var);
        f.forget_correlated_error();
    }

    /// A filter from the initializer's navigation state and prior, with the scale
    /// factor's prior put in.
    fn open_filter(&self, mut x: Nominal, mut prior: Prior) -> Eskf {
        let link = &self.chain[0];
        let std = (self.config.velocity_scale_std).unwrap_or_else(|| link.source.scale_std());
        let (scale, scale_var, angle, angle_var) =
            start_states(link, std, self.config.velocity_scale_walk);
        (x.s, prior.scale, x.m, prior.boresight) = (scale, scale_var, angle, angle_var);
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
