//! The paper's evaluation (section V): velocity accuracy per source (Table I), maximum
//! horizontal drift in GNSS outages (Table II) and the calibration of sources with a
//! variance (Fig. 2), run through the same [`Session`] and [`Feed`] the service uses.

mod plot;
mod smooth;

pub use smooth::{SmoothedVelocity, SmootherCheck, check_against_truth, smooth_drive};

pub use plot::write_report;

use std::collections::BTreeMap;
use std::path::Path;

use nalgebra::Vector2;
use serde::Serialize;
use statrs::distribution::{ContinuousCDF, Normal};

use crate::drive::{Drive, DriveError, DriveMeta, ImuGrade as ImuGradeOfDrive, TruthSample};
use crate::filter::ImuGrade;
use crate::geo::Geodetic;
use crate::sensors::Sample;
use crate::session::{
    BatchError, Feed, FeedLimits, Integrity, OpenSpec, Pose, Session, exceeds, fallback_chain,
};
use crate::velocity::learned::ModelError;
pub use crate::velocity::registry::{Backend, LearnedOptions};
use crate::velocity::registry::{Geometry, SourceError, SourceRegistry};
use crate::velocity::{
    AxisError, ErrorModel, ErrorSample, VelocityFrame, VelocitySource, fit_sigma_scale, identify,
};

/// Errors of an evaluation.
#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    /// A drive could not be read.
    #[error(transparent)]
    Drive(#[from] DriveError),
    /// The data set or a drive lacks something the evaluation needs.
    #[error("{0}")]
    Missing(String),
    /// A setting of the evaluation is out of range.
    #[error("{0}")]
    Config(String),
    /// A report file could not be written.
    #[error("writing the report: {0}")]
    Io(String),
    /// A figure could not be drawn.
    #[error("drawing {0}")]
    Plot(String),
    /// A learned model could not be loaded or run.
    #[error(transparent)]
    Model(#[from] ModelError),
    /// A velocity source could not be made.
    #[error(transparent)]
    Source(#[from] SourceError),
    /// The session's feed refused a drive's samples, as the server would have.
    #[error("{drive}: {error}")]
    Rejected {
        /// The drive.
        drive: String,
        /// What the feed said.
        error: BatchError,
    },
}

/// Mean absolute and root-mean-square error (m/s).
#[derive(Debug, Clone, Copy, Serialize)]
pub struct ErrorStats {
    /// MAE.
    pub mae: f64,
    /// RMSE.
    pub rmse: f64,
    /// For a source that splits its variance (the evidential models): the mean
    /// aleatoric variance (m²/s²), the noise in the data.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub mean_aleatoric_var: Option<f64>,
    /// And the mean epistemic variance (m²/s²): the model's own uncertainty, which an
    /// unseen vehicle should raise.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub mean_epistemic_var: Option<f64>,
}

/// Drift over the windows of one outage duration.
#[derive(Debug, Clone, Serialize)]
pub struct DriftStats {
    /// Mean of the maximum horizontal error (m).
    pub mean: f64,
    /// Its standard deviation (m).
    pub std: f64,
    /// Number of windows.
    pub n: usize,
    /// Fraction of outage samples with the true position inside the filter's 2-sigma ellipse.
    pub containment_2sigma: f64,
    /// Fraction of outage poses whose error exceeded their protection level (the
    /// misleading-information rate; the integrity risk bounds it if the covariance is
    /// honest).
    pub misleading_rate: f64,
    /// Fraction of outage poses whose protection level was below the alert limit.
    pub availability: f64,
    /// Windows in which the source monitor suspended the method's own source (and the
    /// session fell back), from the session's start to the window's end.
    pub windows_suspended: usize,
}

/// The horizontal error while GNSS is there.
#[derive(Debug, Clone, Serialize)]
pub struct Tracking {
    /// Root mean square (m).
    pub rms_m: f64,
    /// Maximum (m).
    pub max_m: f64,
    /// Poses (one per IMU sample).
    pub n: usize,
}

/// Calibration of a source's variance.
#[derive(Debug, Clone, Serialize)]
pub struct Calibration {
    /// Expected coverage levels.
    pub levels: Vec<f64>,
    /// Empirical coverage at each level.
    pub coverage: Vec<f64>,
    /// Pearson correlation of the predicted sigma with the absolute error.
    pub pearson_r: f64,
}

/// The whole report; its JSON is the contract of `driftless eval --json`.
#[derive(Debug, Clone, Serialize, Default)]
pub struct Report {
    /// `velocity.<method>.<vx|vy>`.
    pub velocity: BTreeMap<String, BTreeMap<String, ErrorStats>>,
    /// `drift.<method>.<seconds>`.
    pub drift: BTreeMap<String, BTreeMap<String, DriftStats>>,
    /// `calibration.<method>.<vx|vy>`.
    pub calibration: BTreeMap<String, BTreeMap<String, Calibration>>,
    /// `tracking.<method>`: the horizontal error while GNSS is there, from each session's
    /// initialisation to its outage.
    pub tracking: BTreeMap<String, Tracking>,
    /// With a skip: `drift_from_start.<method>.<seconds>`, the same windows with the
    /// sessions started at the drive's beginning (`containment_2sigma` not computed).
    #[serde(skip_serializing_if = "BTreeMap::is_empty")]
    pub drift_from_start: BTreeMap<String, BTreeMap<String, DriftStats>>,
    /// Seconds into each drive the sessions started.
    pub skip_s: f64,
    /// Whether they started with the calibration of a session over the drive before.
    pub calibrated: bool,
    /// With `calibrated_by_vehicle`: each drive and the drive of its vehicle whose
    /// calibration its sessions started from (none: the vehicle's first drive here).
    #[serde(skip_serializing_if = "BTreeMap::is_empty")]
    pub calibrated_from: BTreeMap<String, Option<String>>,
    /// `drift_curve.<method>.<seconds>`: the mean horizontal error over the windows at
    /// each whole second into the outage, `[s, m]`.
    pub drift_curve: BTreeMap<String, BTreeMap<String, Vec<[f64; 2]>>>,
    /// `nees_curve.<method>.<seconds>`: the mean position NEES (2 degrees of freedom;
    /// 2 for a consistent filter) over the windows at each whole second, `[s, NEES]`.
    pub nees_curve: BTreeMap<String, BTreeMap<String, Vec<[f64; 2]>>>,
    /// `stanford.<method>`: `[error, protection level]` (m) of the outage poses once a
    /// second, every duration: the Stanford diagram.
    pub stanford: BTreeMap<String, Vec<[f64; 2]>>,
    /// The integrity risk and alert limit of the protection levels.
    pub integrity: Integrity,
    /// The outage windows, the same for every method.
    pub windows: Vec<OutageWindow>,
    /// The drives evaluated.
    pub drives: Vec<String>,
    /// Per method, the track of the first window closest to 5 minutes (Fig. 3); not in
    /// the JSON.
    #[serde(skip)]
    pub trajectories: BTreeMap<String, Trajectory>,
}

/// One GNSS outage of the evaluation.
#[derive(Debug, Clone, Serialize)]
pub struct OutageWindow {
    /// Drive name.
    pub drive: String,
    /// GNSS off from here (s, drive clock).
    pub start: f64,
    /// Outage length (s).
    pub duration: f64,
}

/// Estimated and true horizontal CoG track (ENU, m) through one outage.
#[derive(Debug, Clone, Default)]
pub struct Trajectory {
    /// Which outage.
    pub window: Option<OutageWindow>,
    /// Seconds into the outage of each point.
    pub t: Vec<f64>,
    /// The filter's track.
    pub estimate: Vec<[f64; 2]>,
    /// The truth.
    pub truth: Vec<[f64; 2]>,
}

/// What to evaluate.
#[derive(Debug, Clone)]
pub struct EvalConfig {
    /// Method names: `none`, `kinematic`, `correvit`.
    pub methods: Vec<String>,
    /// Outage durations (s).
    pub outages: Vec<f64>,
    /// Windows per duration, over all drives.
    pub scenarios: usize,
    /// Seconds of GNSS before each outage (after the standstill, or after the skip).
    pub converge: f64,
    /// Factors on the IMU grade's accelerometer and gyro white noise.
    pub noise_scale: [f64; 2],
    /// Every session starts this many seconds into its drive (in motion, for most
    /// drives); the outage windows are planned from there. With a skip the drift of the
    /// same windows from sessions started at the beginning is reported beside it.
    pub skip: f64,
    /// With a skip, each session starts with the calibration (`session::VehicleCalibration`)
    /// a session over the drive before the skip learned, as the server starts a
    /// vehicle's next session from its last one's.
    pub calibrated: bool,
    /// Each drive's sessions start with the calibration a session over the whole of
    /// the previous drive of its vehicle (`vehicle.id`, the data set's drive before it
    /// by name) learned: the vehicle's second drive as the server would start it.
    pub calibrated_by_vehicle: bool,
    /// At most this many outage windows per drive and duration (`None`: as many as fit):
    /// 1 keeps the outages to the start of each drive.
    pub windows_per_drive: Option<usize>,
    /// Prior of the velocity scale-factor state (`None`: each source's own; 0: off).
    pub velocity_scale_std: Option<f64>,
    /// How the sources' errors reach the filter.
    pub errors: Errors,
    /// Compute Table I and the calibration (the sources alone against the truth); off
    /// where only the outages matter.
    pub velocity_table: bool,
    /// The sources each method's sessions fall back to when the monitor suspends it, as
    /// the server's (`fallback`).
    pub fallback: Vec<String>,
    /// The learned models.
    pub learned: LearnedOptions,
}

/// How the velocity sources' errors reach the filter: the ablation of `docs/filter.md`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Errors {
    /// Each source's identified error model: recalibrated variances, the correlated
    /// part in the filter's Gauss-Markov states (what the server does).
    #[default]
    Identified,
    /// Recalibrated variances, all of the error taken as white.
    White,
    /// The sources' sigmas as built, white (before the error models).
    Raw,
}

impl Errors {
    const ALL: [Errors; 3] = [Errors::Identified, Errors::White, Errors::Raw];

    /// Its name on the command line and in reports.
    pub fn name(self) -> &'static str {
        match self {
            Errors::Identified => "identified",
            Errors::White => "white",
            Errors::Raw => "raw",
        }
    }
}

impl std::fmt::Display for Errors {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for Errors {
    type Err = String;

    fn from_str(s: &str) -> Result<Errors, String> {
        Errors::ALL
            .into_iter()
            .find(|e| e.name() == s)
            .ok_or_else(|| format!("unknown error handling {s:?}: identified, white or raw"))
    }
}

impl EvalConfig {
    /// Whether the settings make an evaluation: outages finite, positive and each once
    /// (the report keys them by whole seconds), at least one window per duration and at
    /// most a million, the GNSS before each, the skip and the noise factors finite and not
    /// negative.
    pub fn check(&self) -> Result<(), EvalError> {
        let bad = |what: String| Err(EvalError::Config(what));
        let mut keys = std::collections::BTreeSet::new();
        for &d in &self.outages {
            if !(d.is_finite() && d >= 1.0) {
                return bad(format!("outages: {d} s is not a duration of 1 s or more"));
            }
            if !keys.insert(format!("{d:.0}")) {
                return bad(format!("outages: {d:.0} s given twice"));
            }
        }
        if !(1..=1_000_000).contains(&self.scenarios) {
            return bad(format!(
                "scenarios: {} is not within 1 .. 1000000",
                self.scenarios
            ));
        }
        if !(self.converge.is_finite() && self.converge >= 0.0) {
            return bad(format!("converge: {} s must be >= 0", self.converge));
        }
        if !(self.skip.is_finite() && self.skip >= 0.0) {
            return bad(format!("skip: {} s must be >= 0", self.skip));
        }
        if self
            .noise_scale
            .iter()
            .any(|f| !(f.is_finite() && *f > 0.0))
        {
            return bad(format!(
                "noise scales: {:?} must be finite and above 0",
                self.noise_scale
            ));
        }
        Ok(())
    }

    /// The evaluation's standard settings for `methods`: outages of 2, 5 and 10 min, five
    /// windows each after 60 s of GNSS, the grade's noise, identified error models.
    pub fn standard(methods: Vec<String>) -> EvalConfig {
        EvalConfig {
            methods,
            outages: vec![120.0, 300.0, 600.0],
            scenarios: 5,
            converge: 60.0,
            noise_scale: [1.0, 1.0],
            skip: 0.0,
            calibrated: false,
            calibrated_by_vehicle: false,
            windows_per_drive: None,
            velocity_scale_std: None,
            errors: Errors::Identified,
            velocity_table: true,
            fallback: default_fallback(),
            learned: LearnedOptions::default(),
        }
    }
}

/// A method's source name without its bundle or backend (`evc-mamba:b@onnx`).
fn method_name(method: &str) -> &str {
    method.split(['@', ':']).next().unwrap_or(method)
}

/// The server's default fallback chain.
pub fn default_fallback() -> Vec<String> {
    crate::session::DEFAULT_FALLBACK
        .iter()
        .map(|s| s.to_string())
        .collect()
}

/// The open request for a recorded drive's vehicle: its mounts (absent: at the CoG,
/// unrotated), geometry, origin and gravity (absent: [`crate::units::G`]). The one
/// conversion from drive metadata to a session: the evaluation, `driftless replay` and
/// the server's tests all open sessions with it.
pub fn open_spec(meta: &DriveMeta, vehicle_id: &str, source: &str) -> OpenSpec {
    let (imu, antenna) = (meta.mounts.imu.as_ref(), meta.mounts.gnss_antenna.as_ref());
    let v = &meta.vehicle;
    OpenSpec {
        imu_grade: Some(grade(meta.imu_grade)),
        mount_auto: Some(false),
        imu_position: imu.map_or([0.0; 3], |m| m.position_m),
        imu_rpy: imu.and_then(|m| m.rpy_rad).unwrap_or([0.0; 3]),
        antenna: antenna.map_or([0.0; 3], |m| m.position_m),
        geometry: Geometry {
            wheelbase_m: v.wheelbase_m,
            cog_to_front_axle_m: v.cog_to_front_axle_m,
            steering_ratio: v.steering_ratio,
            track_rear_m: Some(v.track_rear_m),
        },
        origin: meta.origin.as_ref().map(|o| Geodetic {
            lat_deg: o.lat_deg,
            lon_deg: o.lon_deg,
            alt_m: o.alt_m,
        }),
        gravity: meta
            .source
            .details
            .get("gravity_mps2")
            .and_then(|g| g.as_f64())
            .unwrap_or(crate::units::G),
        ..OpenSpec::new(vehicle_id, source)
    }
}

/// The filter's grade for a drive's `imu_grade`: an unknown IMU is filtered as the
/// noisiest class, so that the filter is never more confident than the sensor.
pub fn grade(g: ImuGradeOfDrive) -> ImuGrade {
    match g {
        ImuGradeOfDrive::Navigation => ImuGrade::Navigation,
        ImuGradeOfDrive::Tactical => ImuGrade::Tactical,
        ImuGradeOfDrive::Mems => ImuGrade::Automotive,
        ImuGradeOfDrive::Consumer | ImuGradeOfDrive::Unknown => ImuGrade::Consumer,
    }
}

/// What an evaluation sets on every session's filter.
#[derive(Debug, Clone)]
pub struct FilterSettings {
    /// Factors on the grade's accelerometer and gyro white noise.
    pub noise_scale: [f64; 2],
    /// Prior of the velocity scale factor (`None`: the source's own).
    pub velocity_scale_std: Option<f64>,
    /// Model the sources' correlated errors in the filter.
    pub correlated_errors: bool,
    /// The GNSS receiver's error model.
    pub gnss_errors: AxisError,
    /// The fallback chain after the method's own source.
    pub fallback: Vec<String>,
    /// A session that starts after the drive's beginning starts with the calibration
    /// of one over the drive before it.
    pub calibrated: bool,
}

impl Default for FilterSettings {
    fn default() -> Self {
        FilterSettings {
            noise_scale: [1.0, 1.0],
            velocity_scale_std: None,
            correlated_errors: true,
            gnss_errors: crate::session::GNSS_ERRORS,
            fallback: default_fallback(),
            calibrated: false,
        }
    }
}

/// The velocity sources of an evaluation: the registry, with a drive's geometry.
struct Sources(SourceRegistry);

impl Sources {
    fn new(options: LearnedOptions) -> Sources {
        Sources(SourceRegistry::new(options))
    }

    fn prepare(&mut self, method: &str) -> Result<(), EvalError> {
        Ok(self.0.prepare(method)?)
    }

    /// A session for `drive`'s vehicle with `method`, opened as the server opens one,
    /// with the evaluation's factors on the grade's white noise and scale-factor prior.
    fn session(
        &self,
        method: &str,
        drive: &Drive,
        filter: &FilterSettings,
    ) -> Result<Session, EvalError> {
        let spec = open_spec(&drive.meta, &drive.meta.name, method);
        // what the server would refuse to open (a CoG behind the rear axle, a gravity
        // of 0) is not evaluated as if it were a vehicle
        spec.validate()
            .map_err(|e| EvalError::Config(format!("{}: drive.json: {e}", drive.meta.name)))?;
        let mut config = spec.config();
        config.noise.accel_white *= filter.noise_scale[0];
        config.noise.gyro_white *= filter.noise_scale[1];
        config.velocity_scale_std = filter.velocity_scale_std;
        config.correlated_errors = filter.correlated_errors;
        config.gnss_errors = filter.gnss_errors;
        let mut chain = Vec::new();
        for name in fallback_chain(method_name(method), &filter.fallback) {
            match self.source(&name, drive) {
                Ok(s) => chain.push(s),
                // a drive without the geometry of a fallback runs without it
                Err(EvalError::Missing(_)) => {}
                Err(e) => return Err(e),
            }
        }
        Ok(Session::new(config, self.source(method, drive)?).with_fallback(chain))
    }

    fn source(&self, method: &str, drive: &Drive) -> Result<Box<dyn VelocitySource>, EvalError> {
        let spec = open_spec(&drive.meta, &drive.meta.name, method);
        self.0.make(method, &spec.geometry).map_err(|e| match e {
            SourceError::Geometry(what) => {
                EvalError::Missing(format!("{}: vehicle.{what}", drive.meta.name))
            }
            other => other.into(),
        })
    }
}

/// Streams a drive's samples into a session through a [`Feed`], as a vehicle sends them:
/// one batch per IMU sample (with everything stamped up to it), so that a pose comes back
/// for every IMU sample once the filter runs. GNSS fixes for which `gnss_off` holds are
/// not sent (an outage), nor anything stamped before `from`: the vehicle joins then.
/// `on_imu` sees each IMU sample's time and the pose after it (none before the filter is
/// initialised) and says whether to go on.
fn stream(
    session: &mut Session,
    drive: &Drive,
    from: f64,
    gnss_off: impl Fn(f64) -> bool,
    mut on_imu: impl FnMut(f64, Option<&Pose>) -> Result<bool, EvalError>,
) -> Result<(), EvalError> {
    let limits = FeedLimits::default();
    let mut feed = Feed::default();
    let mut batch: Vec<(usize, Sample)> = Vec::new();
    let send = |feed: &mut Feed, session: &mut Session, batch: &mut Vec<(usize, Sample)>| {
        feed.check(batch, &limits)
            .map_err(|e| EvalError::Rejected {
                drive: drive.meta.name.clone(),
                error: e,
            })?;
        let poses = feed.take(session, batch.drain(..).map(|(_, s)| s), &limits);
        Ok::<_, EvalError>(poses)
    };
    for sample in drive.samples() {
        if sample.t() < from {
            continue;
        }
        if let Sample::Gnss(g) = &sample
            && gnss_off(g.t)
        {
            continue;
        }
        let imu = match sample {
            Sample::Imu(s) => Some(s.t),
            _ => None,
        };
        batch.push((batch.len(), sample));
        if let Some(t) = imu {
            // with no reorder window the batch is applied whole: its one pose is the IMU's
            let poses = send(&mut feed, session, &mut batch)?;
            if !on_imu(t, poses.first())? {
                return Ok(());
            }
        }
    }
    send(&mut feed, session, &mut batch)?;
    Ok(())
}

/// The poses of a drive replayed through a session with `method`, one per IMU sample,
/// from `from` (drive time) on, GNSS left out in `[outage.0, outage.1)`: what the server
/// must answer for the same drive.
pub fn track(
    drive: &Drive,
    method: &str,
    learned: &LearnedOptions,
    from: f64,
    outage: Option<(f64, f64)>,
) -> Result<Vec<Pose>, EvalError> {
    track_session(drive, method, &default_fallback(), learned, from, outage).map(|(p, _)| p)
}

/// [`track`] with the fallback chain `fallback`, and the session at the end (its status:
/// the sources' monitors).
pub fn track_session(
    drive: &Drive,
    method: &str,
    fallback: &[String],
    learned: &LearnedOptions,
    from: f64,
    outage: Option<(f64, f64)>,
) -> Result<(Vec<Pose>, Session), EvalError> {
    let mut sources = Sources::new(learned.clone());
    sources.prepare(method)?;
    for f in fallback {
        sources.prepare(f)?;
    }
    let settings = FilterSettings {
        fallback: fallback.to_vec(),
        ..FilterSettings::default()
    };
    let mut session = sources.session(method, drive, &settings)?;
    let mut poses = Vec::new();
    stream(
        &mut session,
        drive,
        from,
        |t| outage.is_some_and(|(a, b)| t >= a && t < b),
        |_, p| {
            poses.extend(p.copied());
            Ok(true)
        },
    )?;
    Ok((poses, session))
}

/// Truth at time `t` (nearest sample at or after `t`).
fn truth_at(truth: &[TruthSample], t: f64) -> &TruthSample {
    let i = truth.partition_point(|s| s.t < t).min(truth.len() - 1);
    &truth[i]
}

/// One IMU sample of an outage: where the filter and the truth put the CoG, the
/// horizontal error and its Mahalanobis² under the filter's position covariance.
#[derive(Debug, Clone, Copy)]
struct OutageSample {
    t: f64,
    estimate: Vector2<f64>,
    truth: Vector2<f64>,
    error: f64,
    mahalanobis2: f64,
    protection_level: f64,
}

/// The truth's horizontal position at `t`, linear between its samples (a 20 Hz
/// reference at highway speed moves a metre between two).
pub fn truth_position_at(truth: &[TruthSample], t: f64) -> Vector2<f64> {
    let i = truth.partition_point(|s| s.t < t);
    if i == 0 || i >= truth.len() {
        return truth_at(truth, t).position.xy();
    }
    let (a, b) = (&truth[i - 1], &truth[i]);
    let w = (t - a.t) / (b.t - a.t);
    (a.position + (b.position - a.position) * w).xy()
}

/// One replay of a drive: every IMU sample of its outage, and the horizontal errors while
/// GNSS was there (from initialisation to the outage).
struct Run {
    outage: Vec<OutageSample>,
    tracking: Vec<f64>,
    /// Suspensions of the method's own source by the source monitor.
    suspensions: u32,
}

/// Replays a drive through a session from `from` until `until`, with GNSS off in
/// `[off, until]`.
fn replay(
    sources: &Sources,
    drive: &Drive,
    method: &str,
    filter: &FilterSettings,
    from: f64,
    (off, until): (f64, f64),
    before: Option<&Drive>,
) -> Result<Run, EvalError> {
    let truth = drive
        .truth
        .as_deref()
        .ok_or_else(|| EvalError::Missing(format!("{}: truth.csv", drive.meta.name)))?;
    let mut session = sources.session(method, drive, filter)?;
    if let Some(previous) = before {
        // the vehicle's drive before: the whole of it, GNSS all along
        let mut last = sources.session(method, previous, filter)?;
        stream(
            &mut last,
            previous,
            f64::NEG_INFINITY,
            |_| false,
            |_, _| Ok(true),
        )?;
        session.start_calibrated(&last.vehicle_calibration());
    } else if filter.calibrated && from > first_time(drive) {
        // the vehicle's session before: the drive up to `from`, GNSS all along
        let mut before = sources.session(method, drive, filter)?;
        stream(
            &mut before,
            drive,
            f64::NEG_INFINITY,
            |_| false,
            |t, _| Ok(t < from),
        )?;
        session.start_calibrated(&before.vehicle_calibration());
    }
    let mut run = Run {
        outage: Vec::new(),
        tracking: Vec::new(),
        suspensions: 0,
    };
    stream(
        &mut session,
        drive,
        from,
        |t| t >= off,
        |t, pose| {
            if t > until {
                return Ok(false);
            }
            if t < off {
                if let Some(p) = pose {
                    let e = p.state.p.xy() - truth_position_at(truth, p.t);
                    run.tracking.push(e.norm());
                }
                return Ok(true);
            }
            let pose = pose.ok_or_else(|| {
                EvalError::Missing(format!(
                    "{}: filter not initialised by {off} s",
                    drive.meta.name
                ))
            })?;
            let tr = truth_position_at(truth, pose.t);
            let estimate = pose.state.p.xy();
            let e = estimate - tr;
            let mahalanobis2 = pose
                .position_cov
                .try_inverse()
                .map_or(f64::INFINITY, |inv| (e.transpose() * inv * e)[(0, 0)]);
            run.outage.push(OutageSample {
                t: pose.t,
                estimate,
                truth: tr,
                error: e.norm(),
                mahalanobis2,
                protection_level: Integrity::default().protection_level(&pose.position_cov),
            });
            Ok(true)
        },
    )?;
    run.suspensions = session
        .monitors()
        .next()
        .map_or(0, |(_, m)| m.suspensions());
    Ok(run)
}

/// Replays a whole drive through a session with `method`, GNSS off from `gnss_off` on
/// (the pose is read at every IMU sample from there, as the evaluation does); returns the
/// number of IMU samples applied. The unit of work of `driftless bench replay`.
pub fn replay_drive(
    drive: &Drive,
    method: &str,
    learned: &LearnedOptions,
    gnss_off: f64,
) -> Result<usize, EvalError> {
    let mut sources = Sources::new(learned.clone());
    sources.prepare(method)?;
    let applied = drive
        .imu
        .as_deref()
        .map_or(0, |imu| imu.iter().filter(|s| s.t < gnss_off).count());
    let run = replay(
        &sources,
        drive,
        method,
        &FilterSettings::default(),
        f64::NEG_INFINITY,
        (gnss_off, f64::INFINITY),
        None,
    )?;
    Ok(applied + run.outage.len())
}

fn standstill_end(drive: &Drive) -> f64 {
    let osd = drive.onboard.as_deref().unwrap_or(&[]);
    osd.iter()
        .find(|s| s.mean_wheel_speed() > 0.0)
        .map_or(0.0, |s| s.t)
}

/// A source's error against the truth and its predicted sigma, per axis.
struct VelocityError {
    /// Time (s).
    t: f64,
    /// Estimate less truth (m/s).
    error: Vector2<f64>,
    /// The sigma the source gave (m/s).
    sigma: Vector2<f64>,
    /// The true `v_x` (m/s), the regressor of a scale error.
    v_x: f64,
    /// The aleatoric and epistemic parts of its variance, where it splits them.
    parts: Option<crate::velocity::Variance>,
}

fn velocity_errors(
    sources: &Sources,
    drive: &Drive,
    method: &str,
) -> Result<Vec<VelocityError>, EvalError> {
    let Some(truth) = drive.truth.as_deref() else {
        return Ok(Vec::new());
    };
    let mut src = sources.source(method, drive)?;
    let mut out = Vec::new();
    let mut push = |e: crate::velocity::VelocityEstimate| {
        let tr = truth_at(truth, e.t);
        let reference = match e.frame {
            VelocityFrame::Horizontal => tr.velocity_h,
            VelocityFrame::Body => (tr.orientation.inverse() * tr.velocity).xy(),
        };
        out.push(VelocityError {
            t: e.t,
            error: e.v - reference,
            sigma: e.var.map(f64::sqrt),
            v_x: reference.x,
            parts: e.parts,
        });
    };
    for s in drive.onboard.as_deref().unwrap_or(&[]) {
        if let Some(e) = src.on_onboard(s) {
            push(e);
        }
    }
    for s in drive.external_velocity.as_deref().unwrap_or(&[]) {
        if let Some(e) = src.on_external_velocity(s) {
            push(e);
        }
    }
    Ok(out)
}

/// Identifies the GNSS receiver's error model on `drives`: each fix's error against the
/// true antenna position, normalised by the fix's own sigma, its three axes pooled
/// ([`crate::velocity::identify`]). `None` without fixes and truth.
pub fn identify_gnss_errors(drives: &[&Path]) -> Result<Option<AxisError>, EvalError> {
    let mut series = Vec::new();
    for dir in drives {
        let d = Drive::load(dir)?;
        let (Some(truth), Some(fixes)) = (d.truth.as_deref(), d.gnss.as_deref()) else {
            continue;
        };
        if truth.is_empty() {
            continue;
        }
        let lever = open_spec(&d.meta, &d.meta.name, "none").config().antenna;
        let errors: Vec<(f64, nalgebra::Vector3<f64>, nalgebra::Vector3<f64>)> = fixes
            .iter()
            .map(|f| {
                let tr = truth_at(truth, f.t);
                let p = truth_position_at(truth, f.t);
                let antenna =
                    nalgebra::Vector3::new(p.x, p.y, tr.position.z) + tr.orientation * lever;
                (f.t, f.position - antenna, f.sigma)
            })
            .collect();
        for k in 0..3 {
            series.push(errors.iter().map(|(t, e, s)| (*t, e[k], s[k])).collect());
        }
    }
    Ok(identify(&series).map(|a| AxisError {
        sigma_scale: 1.0,
        ..a
    }))
}

/// Identifies `method`'s error model on `drives` (the validation split): its sources
/// as built, their errors against the truth normalised by their own sigmas
/// ([`crate::velocity::identify`]). `None` for a source without sigmas or data.
pub fn identify_errors(
    drives: &[&Path],
    method: &str,
    learned: &LearnedOptions,
) -> Result<Option<ErrorModel>, EvalError> {
    let mut sources = Sources::new(LearnedOptions {
        error_models: false,
        ..learned.clone()
    });
    sources.prepare(method)?;
    let (mut x, mut raw, mut y) = (Vec::new(), Vec::new(), Vec::new());
    for dir in drives {
        let d = Drive::load(dir)?;
        let errs = velocity_errors(&sources, &d, method)?;
        // the filter learns a scale error of v_x while GNSS is there (its scale state):
        // what it has to model is what is left of the error after the drive's scale
        let (ev, vv) = errs.iter().fold((0.0, 0.0), |(ev, vv), e| {
            (ev + e.error.x * e.v_x, vv + e.v_x * e.v_x)
        });
        let scale = if vv > 0.0 { ev / vv } else { 0.0 };
        x.push(
            errs.iter()
                .map(|e| (e.t, e.error.x - scale * e.v_x, e.sigma.x))
                .collect(),
        );
        raw.push(errs.iter().map(|e| (e.t, e.error.x, e.sigma.x)).collect());
        y.push(errs.iter().map(|e| (e.t, e.error.y, e.sigma.y)).collect());
    }
    // the reported sigma covers the error as it is (the drive's scale error included)
    let axis = |filter: &[Vec<ErrorSample>], reported: &[Vec<ErrorSample>]| {
        let a = identify(filter)?;
        let (sigma_scale, _) = fit_sigma_scale(reported)?;
        Some(AxisError { sigma_scale, ..a })
    };
    Ok(match (axis(&x, &raw), axis(&y, &y)) {
        (Some(vx), Some(vy)) => Some(ErrorModel { vx, vy }),
        _ => None,
    })
}

/// 2-sigma containment of a consistent 2-D position covariance: `1 - exp(-2)`.
pub const NOMINAL_CONTAINMENT: f64 = 0.864_664_716_763_387_3;

/// One point of [`fit_consistency`]: the factors on the correlated variance and the
/// containment they gave.
#[derive(Debug, Clone, Serialize)]
pub struct ConsistencyPoint {
    /// Factor on the correlated part's variance of `v_x`.
    pub factor_vx: f64,
    /// Factor on the correlated part's variance of `v_y`.
    pub factor_vy: f64,
    /// 2-sigma containment in the outages of each duration that had a window, in
    /// `config.outages` order.
    pub per_duration: Vec<f64>,
    /// The lowest of them.
    pub containment_2sigma: f64,
    /// The highest misleading-information rate over the durations.
    pub misleading_rate: f64,
}

/// The misleading-information rate a fitted model may show on the drives it is fitted
/// on: the integrity target of the outages (error above the protection level).
pub const MISLEADING_LIMIT: f64 = 1e-3;

impl ConsistencyPoint {
    /// The model holds the truth here: no duration under-covered, no more misleading
    /// poses than [`MISLEADING_LIMIT`].
    pub fn holds(&self) -> bool {
        self.containment_2sigma >= NOMINAL_CONTAINMENT && self.misleading_rate <= MISLEADING_LIMIT
    }

    /// The containment of the duration it is most conservative at.
    pub fn highest_containment(&self) -> f64 {
        self.per_duration.iter().copied().fold(0.0, f64::max)
    }
}

/// The least conservative scaling of a source's correlated error variance (white part
/// kept) under which the model still holds the truth in GNSS outages on `drives` at
/// every duration of `config.outages` ([`ConsistencyPoint::holds`]: 2-sigma containment
/// at least [`NOMINAL_CONTAINMENT`], misleading information at most
/// [`MISLEADING_LIMIT`]).
///
/// Along each ray `(f, r f)` of `vy_ratios` (`v_x`'s factor `f`, `v_y`'s `r f`): a
/// bisection in `log f` over `[0.01, 10]` after a first evaluation at 1, `steps`
/// halvings, for the smallest `f` that holds. Of the rays' points that hold, the one
/// whose most conservative duration is the least so
/// ([`ConsistencyPoint::highest_containment`]); every point is returned, the source
/// runs alone (no fallback); `None` where no point held.
///
/// Why: the autocorrelation of a source's raw error counts what the filter's own states
/// take out of it while GNSS is there (the heading, the scale, the mounting angle), and
/// through the design's gain such an error corrupts the gyro bias in the actual
/// covariance, which then widens the heading through every long outage
/// (`docs/filter.md`). The cross-track part does most of that, the along-track part
/// most of the short outages' error: one factor for both is conservative in one or the
/// other.
pub fn fit_consistency(
    drives: &[&Path],
    method: &str,
    model: &ErrorModel,
    config: &EvalConfig,
    steps: usize,
    vy_ratios: &[f64],
    mut progress: impl FnMut(&ConsistencyPoint),
) -> Result<(Option<ConsistencyPoint>, Vec<ConsistencyPoint>), EvalError> {
    let mut points = Vec::new();
    let mut at = |fx: f64, fy: f64| -> Result<ConsistencyPoint, EvalError> {
        let mut learned = config.learned.clone();
        learned.error_model_overrides.insert(
            method_name(method).to_string(),
            model.with_correlated_scales(fx, fy),
        );
        let c = EvalConfig {
            methods: vec![method.to_string()],
            errors: Errors::Identified,
            velocity_table: false,
            fallback: Vec::new(),
            learned,
            ..config.clone()
        };
        let report = evaluate(drives, &c, |_| {})?;
        let drift = report.drift.get(method);
        let stats: Vec<&DriftStats> = config
            .outages
            .iter()
            .filter_map(|d| drift?.get(&format!("{d:.0}")))
            .filter(|d| d.n > 0)
            .collect();
        let per_duration: Vec<f64> = stats.iter().map(|d| d.containment_2sigma).collect();
        let misleading_rate = stats.iter().map(|d| d.misleading_rate).fold(0.0, f64::max);
        let Some(lowest) = per_duration.iter().copied().reduce(f64::min) else {
            return Err(EvalError::Missing(format!(
                "{method}: no outage window fits these drives"
            )));
        };
        let point = ConsistencyPoint {
            factor_vx: fx,
            factor_vy: fy,
            per_duration,
            containment_2sigma: lowest,
            misleading_rate,
        };
        progress(&point);
        points.push(point.clone());
        Ok(point)
    };
    let mut best: Option<ConsistencyPoint> = None;
    for &ratio in vy_ratios {
        if !(ratio.is_finite() && ratio > 0.0) {
            return Err(EvalError::Config(format!(
                "vy_ratios: {ratio} is not a finite positive ratio"
            )));
        }
        let first = at(1.0, ratio)?;
        // containment grows and misleading information falls with the factors: the
        // actual covariance is linear in the noise, the gain and the estimate are the
        // design's
        let (mut lo, mut hi) = if first.holds() {
            (0.01f64.ln(), 0.0)
        } else {
            (0.0, 10f64.ln())
        };
        let mut ray_best = first.holds().then_some(first);
        for _ in 0..steps {
            let mid = 0.5 * (lo + hi);
            let p = at(mid.exp(), ratio * mid.exp())?;
            if p.holds() {
                hi = mid;
                ray_best = Some(p);
            } else {
                lo = mid;
            }
        }
        if let Some(p) = ray_best {
            let better = best
                .as_ref()
                .is_none_or(|b| p.highest_containment() < b.highest_containment());
            if better {
                best = Some(p);
            }
        }
    }
    Ok((best, points))
}

fn mean_std(v: &[f64]) -> (f64, f64) {
    let n = v.len().max(1) as f64;
    let m = v.iter().sum::<f64>() / n;
    (
        m,
        (v.iter().map(|x| (x - m) * (x - m)).sum::<f64>() / n).sqrt(),
    )
}

fn calibration(err: &[f64], sigma: &[f64]) -> Calibration {
    let normal = Normal::standard();
    let levels: Vec<f64> = (1..=9).map(|k| f64::from(k) / 10.0).collect();
    let coverage = levels
        .iter()
        .map(|&l| {
            let z = normal.inverse_cdf(0.5 + l / 2.0);
            err.iter()
                .zip(sigma)
                .filter(|(e, s)| e.abs() <= z * **s)
                .count() as f64
                / err.len().max(1) as f64
        })
        .collect();
    let abs: Vec<f64> = err.iter().map(|e| e.abs()).collect();
    let (ma, sa) = mean_std(&abs);
    let (ms, ss) = mean_std(sigma);
    let cov = abs
        .iter()
        .zip(sigma)
        .map(|(a, s)| (a - ma) * (s - ms))
        .sum::<f64>()
        / abs.len().max(1) as f64;
    Calibration {
        levels,
        coverage,
        pearson_r: if sa > 0.0 && ss > 0.0 {
            cov / (sa * ss)
        } else {
            0.0
        },
    }
}

/// The outage windows: per duration, up to `scenarios` non-overlapping windows over the
/// drives in order, each after `converge` seconds of GNSS (from the end of the first
/// standstill, the skip or the first fix after it, whichever is latest, or from the end
/// of the previous window).
/// `(drive, start, duration)`.
/// A window may end this long after the drive's last IMU sample (s): its outage then
/// lasts to the drive's end (a 60 s recording holds a 40 s outage from 20 s).
const END_SLACK: f64 = 1.0;

/// The time of the first sample of a drive.
fn first_time(d: &Drive) -> f64 {
    d.samples().first().map_or(0.0, Sample::t)
}

/// The longest gap between two fixes that still counts as GNSS being there (s).
const GNSS_GAP: f64 = 1.0;

/// The earliest time from `from + converge` on after `converge` seconds of unbroken GNSS
/// (no gap over [`GNSS_GAP`]): an outage window starts from a filter that had GNSS, not
/// from one already dead reckoning through a garage. Infinite when no span of fixes is
/// long enough.
fn gnss_for(d: &Drive, from: f64, converge: f64) -> f64 {
    let fixes = d.gnss.as_deref().unwrap_or(&[]);
    let mut span_start = None;
    for (k, f) in fixes.iter().enumerate() {
        let a = *span_start.get_or_insert(f.t);
        let span_ends = fixes.get(k + 1).is_none_or(|next| next.t - f.t > GNSS_GAP);
        if span_ends {
            let start = from.max(a) + converge;
            if start <= f.t {
                return start;
            }
            span_start = None;
        }
    }
    f64::INFINITY
}

fn plan_windows(drives: &[Drive], config: &EvalConfig) -> Vec<(usize, f64, f64)> {
    let mut plan = Vec::new();
    for &duration in &config.outages {
        let mut n = 0;
        'drives: for (i, d) in drives.iter().enumerate() {
            let mut in_drive = 0;
            let end = d.imu.as_deref().and_then(|s| s.last()).map_or(0.0, |s| s.t);
            let joined = first_time(d) + config.skip;
            // the session needs GNSS to start: converge counts from its first fix
            let fix = d
                .gnss
                .as_deref()
                .and_then(|g| g.iter().find(|f| f.t >= joined))
                .map_or(f64::INFINITY, |f| f.t);
            let mut start = gnss_for(d, standstill_end(d).max(joined).max(fix), config.converge);
            while start + duration <= end + END_SLACK {
                if n >= config.scenarios {
                    break 'drives;
                }
                if config.windows_per_drive.is_some_and(|k| in_drive >= k) {
                    break;
                }
                plan.push((i, start, duration));
                n += 1;
                in_drive += 1;
                start = gnss_for(d, start + duration, config.converge);
            }
        }
    }
    plan
}

/// The drive of `drive`'s vehicle (`vehicle.id`) just before it by name, among the drive
/// folders beside `dir`; `None` for a drive without a vehicle id or its vehicle's first.
fn previous_drive_of_vehicle(dir: &Path, drive: &Drive) -> Result<Option<Drive>, EvalError> {
    let id = |meta: &serde_json::Value| {
        meta.get("vehicle")
            .and_then(|v| v.get("id"))
            .and_then(|v| v.as_str())
            .map(str::to_string)
    };
    let Some(vehicle) = drive.meta.vehicle.extra.get("id").and_then(|v| v.as_str()) else {
        return Ok(None);
    };
    let Some(folder) = dir.parent() else {
        return Ok(None);
    };
    let entries = std::fs::read_dir(folder)
        .map_err(|e| EvalError::Missing(format!("{}: {e}", folder.display())))?;
    let mut best: Option<(String, std::path::PathBuf)> = None;
    for entry in entries.flatten() {
        let path = entry.path();
        let Ok(text) = std::fs::read_to_string(path.join("drive.json")) else {
            continue;
        };
        let Ok(meta) = serde_json::from_str::<serde_json::Value>(&text) else {
            continue;
        };
        let name = meta
            .get("name")
            .and_then(|n| n.as_str())
            .unwrap_or_default();
        if id(&meta).as_deref() == Some(vehicle)
            && name < drive.meta.name.as_str()
            && best.as_ref().is_none_or(|(b, _)| name > b.as_str())
        {
            best = Some((name.to_string(), path));
        }
    }
    best.map(|(_, p)| Drive::load(&p).map_err(EvalError::from))
        .transpose()
}

/// Evaluates `drives` (folders) with `config`; `progress` is told what runs.
pub fn evaluate(
    drives: &[&Path],
    config: &EvalConfig,
    mut progress: impl FnMut(&str),
) -> Result<Report, EvalError> {
    config.check()?;
    let mut report = Report {
        skip_s: config.skip,
        calibrated: config.calibrated && config.skip > 0.0,
        ..Report::default()
    };
    let loaded: Vec<Drive> = drives
        .iter()
        .map(|d| Drive::load(d))
        .collect::<Result<_, _>>()?;
    report.drives = loaded.iter().map(|d| d.meta.name.clone()).collect();
    let mut previous: Vec<Option<Drive>> = Vec::new();
    for (dir, d) in drives.iter().zip(&loaded) {
        let before = if config.calibrated_by_vehicle {
            previous_drive_of_vehicle(dir, d)?
        } else {
            None
        };
        if config.calibrated_by_vehicle {
            report.calibrated_from.insert(
                d.meta.name.clone(),
                before.as_ref().map(|b| b.meta.name.clone()),
            );
        }
        previous.push(before);
    }
    let plan_index = plan_windows(&loaded, config);
    let plan: Vec<OutageWindow> = plan_index
        .iter()
        .map(|&(drive, start, duration)| OutageWindow {
            drive: loaded[drive].meta.name.clone(),
            start,
            duration,
        })
        .collect();
    let total_runs = plan.len() * config.methods.len();
    let mut done = 0;
    let fig3_duration = config
        .outages
        .iter()
        .copied()
        .min_by(|a, b| (a - 300.0).abs().total_cmp(&(b - 300.0).abs()));
    report.windows = plan.clone();
    let mut sources = Sources::new(LearnedOptions {
        error_models: config.errors != Errors::Raw,
        ..config.learned.clone()
    });
    for method in &config.methods {
        sources.prepare(method)?; // unknown names and missing models fail before any work
    }
    for method in &config.methods {
        // Table I
        let mut errs = Vec::new();
        for d in loaded.iter().filter(|_| config.velocity_table) {
            errs.extend(velocity_errors(&sources, d, method)?);
        }
        if !errs.is_empty() {
            let mut per_axis = BTreeMap::new();
            let mut calib = BTreeMap::new();
            for (axis, name) in [(0, "vx"), (1, "vy")] {
                let e: Vec<f64> = errs.iter().map(|v| v.error[axis]).collect();
                let s: Vec<f64> = errs.iter().map(|v| v.sigma[axis]).collect();
                let n = e.len() as f64;
                let parts: Vec<_> = errs.iter().filter_map(|v| v.parts).collect();
                let mean = |f: &dyn Fn(&crate::velocity::Variance) -> f64| {
                    (!parts.is_empty())
                        .then(|| parts.iter().map(f).sum::<f64>() / parts.len() as f64)
                };
                per_axis.insert(
                    name.to_string(),
                    ErrorStats {
                        mae: e.iter().map(|x| x.abs()).sum::<f64>() / n,
                        rmse: (e.iter().map(|x| x * x).sum::<f64>() / n).sqrt(),
                        mean_aleatoric_var: mean(&|p| p.aleatoric[axis]),
                        mean_epistemic_var: mean(&|p| p.epistemic[axis]),
                    },
                );
                calib.insert(name.to_string(), calibration(&e, &s));
            }
            report.velocity.insert(method.clone(), per_axis);
            report.calibration.insert(method.clone(), calib);
        }
        // Table II
        let mut per_duration = BTreeMap::new();
        let mut per_duration_from_start = BTreeMap::new();
        let mut curves = BTreeMap::new();
        let mut nees_curves = BTreeMap::new();
        let mut stanford = Vec::new();
        let mut tracking = Vec::new();
        let filter = FilterSettings {
            noise_scale: config.noise_scale,
            velocity_scale_std: config.velocity_scale_std,
            correlated_errors: config.errors == Errors::Identified,
            gnss_errors: match config.errors {
                Errors::Raw => AxisError::WHITE,
                _ => config
                    .learned
                    .gnss_error_model
                    .unwrap_or(crate::session::GNSS_ERRORS),
            },
            fallback: config.fallback.clone(),
            calibrated: config.calibrated,
        };
        for &duration in &config.outages {
            let key = format!("{duration:.0}");
            let mut maxima = Vec::new();
            let mut maxima_from_start = Vec::new();
            let (mut inside, mut total) = (0usize, 0usize);
            let (mut misleading, mut available) = (0usize, 0usize);
            let mut windows_suspended = 0;
            let mut sums: Vec<(f64, usize)> = Vec::new();
            let mut nees: Vec<(f64, usize)> = Vec::new();
            for (window, &(drive, _, _)) in plan.iter().zip(&plan_index) {
                if window.duration != duration {
                    continue;
                }
                done += 1;
                let d = &loaded[drive];
                let span = (window.start, window.start + duration);
                let from = first_time(d) + config.skip;
                let Run {
                    outage: run,
                    tracking: tracked,
                    suspensions,
                } = replay(
                    &sources,
                    d,
                    method,
                    &filter,
                    from,
                    span,
                    previous[drive].as_ref(),
                )?;
                windows_suspended += usize::from(suspensions > 0);
                tracking.extend(tracked);
                let worst = run.iter().map(|r| r.error).fold(0.0, f64::max);
                if config.skip > 0.0 {
                    let from_start = replay(
                        &sources,
                        d,
                        method,
                        &filter,
                        f64::NEG_INFINITY,
                        span,
                        previous[drive].as_ref(),
                    )?;
                    maxima_from_start.push(
                        from_start
                            .outage
                            .iter()
                            .map(|r| r.error)
                            .fold(0.0, f64::max),
                    );
                }
                let beside = maxima_from_start
                    .last()
                    .filter(|_| config.skip > 0.0)
                    .map_or(String::new(), |m| {
                        format!(" (from the drive's start: {m:.2} m)")
                    });
                progress(&format!(
                    "[{done}/{total_runs}] {method}: {} outage {duration:.0} s from {:.0} s: max drift {worst:.2} m{beside}",
                    d.meta.name, window.start
                ));
                maxima.push(worst);
                // 2-sigma ellipse in 2-D: Mahalanobis distance <= 2
                inside += run.iter().filter(|r| r.mahalanobis2 <= 4.0).count();
                total += run.len();
                misleading += run
                    .iter()
                    .filter(|r| exceeds(r.error, r.protection_level))
                    .count();
                available += run
                    .iter()
                    .filter(|r| !report.integrity.alert(r.protection_level))
                    .count();
                let mut next_second = 0;
                for r in &run {
                    let second = (r.t - window.start).floor().max(0.0) as usize;
                    if sums.len() <= second {
                        sums.resize(second + 1, (0.0, 0));
                        nees.resize(second + 1, (0.0, 0));
                    }
                    sums[second].0 += r.error;
                    sums[second].1 += 1;
                    if r.mahalanobis2.is_finite() {
                        nees[second].0 += r.mahalanobis2;
                        nees[second].1 += 1;
                    }
                    if second >= next_second {
                        next_second = second + 1;
                        stanford.push([r.error, r.protection_level]);
                    }
                }
                if Some(window.duration) == fig3_duration
                    && !report.trajectories.contains_key(method)
                {
                    report.trajectories.insert(
                        method.clone(),
                        Trajectory {
                            window: Some(window.clone()),
                            t: run.iter().map(|r| r.t - window.start).collect(),
                            estimate: run.iter().map(|r| [r.estimate.x, r.estimate.y]).collect(),
                            truth: run.iter().map(|r| [r.truth.x, r.truth.y]).collect(),
                        },
                    );
                }
            }
            if config.skip > 0.0 {
                let (mean, std) = mean_std(&maxima_from_start);
                per_duration_from_start.insert(
                    key.clone(),
                    DriftStats {
                        mean,
                        std,
                        n: maxima_from_start.len(),
                        containment_2sigma: f64::NAN,
                        misleading_rate: f64::NAN,
                        availability: f64::NAN,
                        windows_suspended: 0,
                    },
                );
            }
            let (mean, std) = mean_std(&maxima);
            let per_second = |v: &[(f64, usize)]| -> Vec<[f64; 2]> {
                v.iter()
                    .enumerate()
                    .filter(|(_, (_, n))| *n > 0)
                    .map(|(k, (sum, n))| [k as f64, sum / *n as f64])
                    .collect()
            };
            curves.insert(key.clone(), per_second(&sums));
            nees_curves.insert(key.clone(), per_second(&nees));
            let rate = |k: usize| {
                if total > 0 {
                    k as f64 / total as f64
                } else {
                    0.0
                }
            };
            per_duration.insert(
                key,
                DriftStats {
                    mean,
                    std,
                    n: maxima.len(),
                    containment_2sigma: rate(inside),
                    misleading_rate: rate(misleading),
                    availability: rate(available),
                    windows_suspended,
                },
            );
        }
        report.drift_curve.insert(method.clone(), curves);
        report.nees_curve.insert(method.clone(), nees_curves);
        report.stanford.insert(method.clone(), stanford);
        report.drift.insert(method.clone(), per_duration);
        if config.skip > 0.0 {
            report
                .drift_from_start
                .insert(method.clone(), per_duration_from_start);
        }
        if !tracking.is_empty() {
            let n = tracking.len() as f64;
            report.tracking.insert(
                method.clone(),
                Tracking {
                    rms_m: (tracking.iter().map(|e| e * e).sum::<f64>() / n).sqrt(),
                    max_m: tracking.iter().copied().fold(0.0, f64::max),
                    n: tracking.len(),
                },
            );
        }
    }
    Ok(report)
}

impl Report {
    /// The report folder's `report.md`: the tables, the calibration, the windows and the
    /// figures.
    pub fn markdown_document(&self) -> String {
        let mut s = String::from("# driftless eval\n\n");
        s += &format!("Drives: {}.\n\n", self.drives.join(", "));
        s += "## Velocity (Table I, m/s) and maximum horizontal drift in GNSS outages (Table II, m)\n\n";
        s += &self.markdown();
        if !self.calibration.is_empty() {
            s += "\n## Calibration (Fig. 2)\n\nEmpirical coverage of the source's own sigma at 10 % .. 90 %, and the Pearson r of sigma with |error|.\n\n| method | axis | r | coverage at 10 % .. 90 % |\n|---|---|---|---|\n";
            for (m, per) in &self.calibration {
                for (axis, c) in per {
                    let cov: Vec<String> = c
                        .coverage
                        .iter()
                        .map(|x| format!("{:.0}", 100.0 * x))
                        .collect();
                    s += &format!(
                        "| {m} | {axis} | {:.2} | {} |\n",
                        c.pearson_r,
                        cov.join(" ")
                    );
                }
            }
        }
        s += &format!(
            "\n## Integrity\n\nProtection levels at an integrity risk of {} per pose, alert limit {} m: the misleading-information rate (error above the protection level) and the availability (protection level below the alert limit) over the outage poses.\n\n",
            self.integrity.risk, self.integrity.alert_limit_m
        );
        s += &self.integrity_markdown();
        s += "\n## Figures\n\n";
        s += "![trajectory](trajectory.svg)\n\nFig. 3: one outage closest to 5 minutes, every method against the truth.\n\n";
        s += "![drift](drift.svg)\n\nHorizontal error against time in the longest outage, mean over its windows (log axis).\n\n";
        s += "![nees](nees.svg)\n\nPosition NEES (2 degrees of freedom) against time in the longest outage, mean over its windows, with the chi-square 95 % band of that mean.\n\n";
        s += "![stanford](stanford.svg)\n\nStanford diagram: error against protection level of the outage poses (once a second), with the alert limit.\n\n";
        s += "![calibration](calibration.svg)\n\nFig. 2: expected against empirical coverage per axis.\n\n";
        s += "## Outage windows\n\n| drive | start (s) | duration (s) |\n|---|---|---|\n";
        for w in &self.windows {
            s += &format!("| {} | {:.1} | {:.0} |\n", w.drive, w.start, w.duration);
        }
        s
    }

    /// The integrity figures per method and outage duration as Markdown.
    pub fn integrity_markdown(&self) -> String {
        self.per_duration_table(
            |d| format!("{d} s: misleading, available, windows with a suspension"),
            |v| {
                format!(
                    "{:.2e}, {:.1} %, {}/{}",
                    v.misleading_rate,
                    100.0 * v.availability,
                    v.windows_suspended,
                    v.n
                )
            },
        )
    }

    /// Table I and Table II as Markdown.
    pub fn markdown(&self) -> String {
        let mut s = String::from(
            "| method | v_x MAE | v_x RMSE | v_y MAE | v_y RMSE | epistemic sigma v_x / v_y |\n|---|---|---|---|---|---|\n",
        );
        for (m, axes) in &self.velocity {
            let (x, y) = (&axes["vx"], &axes["vy"]);
            // the root of the mean epistemic variance, for the sources that give one
            let epistemic = match (x.mean_epistemic_var, y.mean_epistemic_var) {
                (Some(a), Some(b)) => format!("{:.4} / {:.4}", a.sqrt(), b.sqrt()),
                _ => "–".into(),
            };
            s += &format!(
                "| {m} | {:.3} | {:.3} | {:.3} | {:.3} | {epistemic} |\n",
                x.mae, x.rmse, y.mae, y.rmse
            );
        }
        s += "\n";
        s += &self.per_duration_table(
            |d| format!("{d} s"),
            |v| {
                if v.n == 0 {
                    "– (no window fits)".into()
                } else {
                    format!(
                        "{:.2} ± {:.2} (n={}, 2σ {:.0} %)",
                        v.mean,
                        v.std,
                        v.n,
                        100.0 * v.containment_2sigma
                    )
                }
            },
        );
        s
    }

    /// A Markdown table of the drift figures, a row per method and a column per outage
    /// duration: `header` names a column, `cell` writes one.
    fn per_duration_table(
        &self,
        header: impl Fn(&str) -> String,
        cell: impl Fn(&DriftStats) -> String,
    ) -> String {
        let durations: Vec<String> = self
            .drift
            .values()
            .next()
            .map(|d| d.keys().cloned().collect())
            .unwrap_or_default();
        let mut s = String::from("| method |");
        for d in &durations {
            s += &format!(" {} |", header(d));
        }
        s += "\n|---|";
        s += &"---|".repeat(durations.len());
        s += "\n";
        for (m, per) in &self.drift {
            s += &format!("| {m} |");
            for d in &durations {
                s += &format!(" {} |", cell(&per[d]));
            }
            s += "\n";
        }
        s
    }
}

/// One point of the noise refinement: the filter's white-noise densities scaled, and
/// how its pure dead reckoning did.
#[derive(Debug, Clone, Serialize)]
pub struct TunePoint {
    /// Factor on the accelerometer white noise.
    pub accel_scale: f64,
    /// Factor on the gyro white noise.
    pub gyro_scale: f64,
    /// Mean of the windows' maximum drift (m).
    pub drift_mean: f64,
    /// Fraction of outage samples inside the 2-sigma ellipse (a consistent filter: 86.5 %).
    pub containment_2sigma: f64,
}

/// The 2-D 2-sigma ellipse holds 1 - exp(-2) of a Gaussian.
pub const CONTAINMENT_2SIGMA: f64 = 0.864_664_716_763_387_3;

/// Refines the IMU white noise on (validation) drives: pure dead reckoning in the given
/// outages for every pair of factors, keeping the pair whose 2-sigma containment comes
/// closest to the Gaussian 86.5 % (the paper refines its noise on the validation split).
pub fn tune_noise(
    drives: &[&Path],
    base: &EvalConfig,
    accel_scales: &[f64],
    gyro_scales: &[f64],
    mut progress: impl FnMut(&TunePoint),
) -> Result<(TunePoint, Vec<TunePoint>), EvalError> {
    let mut points = Vec::new();
    for &a in accel_scales {
        for &g in gyro_scales {
            let mut config = base.clone();
            config.methods = vec!["none".into()];
            config.noise_scale = [base.noise_scale[0] * a, base.noise_scale[1] * g];
            let report = evaluate(drives, &config, |_| {})?;
            let per = report
                .drift
                .get("none")
                .ok_or_else(|| EvalError::Missing("no drift computed".into()))?;
            let (mut drift, mut inside, mut n) = (0.0, 0.0, 0.0);
            for d in per.values() {
                drift += d.mean;
                inside += d.containment_2sigma;
                n += 1.0;
            }
            let point = TunePoint {
                accel_scale: a,
                gyro_scale: g,
                drift_mean: drift / n,
                containment_2sigma: inside / n,
            };
            progress(&point);
            points.push(point);
        }
    }
    let best = points
        .iter()
        .min_by(|x, y| {
            let fx = (x.containment_2sigma - CONTAINMENT_2SIGMA).abs();
            let fy = (y.containment_2sigma - CONTAINMENT_2SIGMA).abs();
            fx.total_cmp(&fy)
        })
        .cloned()
        .ok_or_else(|| EvalError::Missing("an empty grid".into()))?;
    Ok((best, points))
}
