//! A session's changing state copied before a batch, so that a batch that would leave
//! the filter non-finite is refused with the session exactly as it was. The samples'
//! bounds ([`crate::sensors::LIMITS`]) keep absurd numbers out; this is the guard behind
//! them, for arithmetic that fails on numbers that pass.
//!
//! The onboard delay's 20 s of history is not copied: it is marked
//! ([`crate::calibration::DelayEstimator::mark`]) and keeps everything until
//! [`Session::commit`], so a rewind truncates it.

use nalgebra::Vector3;

use super::calibrate::CalibrationMark;
use super::{
    AccelHistory, GnssMonitor, Initializer, Provisional, Session, SourceMonitor, StandbyScale,
    Start, WheelFreeze, vehicle::Learner,
};
use crate::filter::{Eskf, ImuMount};
use crate::velocity::{Mark, VelocityEstimate};

/// Everything of a [`Session`] that a batch may change (the configuration does not).
pub struct SessionMark {
    mount: ImuMount,
    links: Vec<(Mark, SourceMonitor, StandbyScale, Learner)>,
    in_use: Option<usize>,
    init: Initializer,
    filter: Option<Eskf>,
    provisional: Option<Provisional>,
    start: Option<Start>,
    last_imu: Option<f64>,
    last_reading: Option<(Vector3<f64>, Vector3<f64>)>,
    standstill: bool,
    last_velocity: Option<VelocityEstimate>,
    gnss: GnssMonitor,
    calibration: CalibrationMark,
    wheels: WheelFreeze,
    accel: AccelHistory,
    last_onboard: Option<f64>,
    next_mark: f64,
}

impl Session {
    /// The state a batch may change, to [`Session::rewind`] to, or to
    /// [`Session::commit`] once the batch is taken.
    pub fn mark(&mut self) -> SessionMark {
        SessionMark {
            mount: self.mount.clone(),
            links: self
                .chain
                .iter()
                .map(|l| {
                    (
                        l.source.mark(),
                        l.monitor.clone(),
                        l.scale,
                        l.learner.clone(),
                    )
                })
                .collect(),
            in_use: self.in_use,
            init: self.init.clone(),
            filter: self.filter.clone(),
            provisional: self.provisional,
            start: self.start,
            last_imu: self.last_imu,
            last_reading: self.last_reading,
            standstill: self.standstill,
            last_velocity: self.last_velocity,
            gnss: self.gnss.clone(),
            calibration: self.calibration.mark(),
            wheels: self.wheels,
            accel: self.accel.clone(),
            last_onboard: self.last_onboard,
            next_mark: self.next_mark,
        }
    }

    /// Back to the state of a [`Session::mark`] of this session.
    pub fn rewind(&mut self, m: SessionMark) {
        for (link, (mark, monitor, scale, learner)) in self.chain.iter_mut().zip(m.links) {
            link.source.rewind(mark);
            link.monitor = monitor;
            link.scale = scale;
            link.learner = learner;
        }
        self.mount = m.mount;
        self.in_use = m.in_use;
        self.init = m.init;
        self.filter = m.filter;
        self.provisional = m.provisional;
        self.start = m.start;
        self.last_imu = m.last_imu;
        self.last_reading = m.last_reading;
        self.standstill = m.standstill;
        self.last_velocity = m.last_velocity;
        self.gnss = m.gnss;
        self.calibration.rewind(m.calibration);
        self.wheels = m.wheels;
        self.accel = m.accel;
        self.last_onboard = m.last_onboard;
        self.next_mark = m.next_mark;
    }

    /// Keeps what came since the mark: what the mark did not copy, and held back for
    /// a rewind, is let go.
    pub fn commit(&mut self) {
        self.calibration.commit();
    }

    /// Whether the filter (once started) and the last velocity are finite.
    pub fn is_finite(&self) -> bool {
        self.filter.as_ref().is_none_or(Eskf::is_finite)
            && self
                .last_velocity
                .is_none_or(|v| v.v.iter().chain(v.var.iter()).all(|x| x.is_finite()))
    }
}
