//! Calibration from the data itself: the IMU's mounting rotation ([`MountEstimator`])
//! and the delay of the onboard (CAN) channels behind the IMU ([`DelayEstimator`]).
//!
//! Real vehicles rarely come with either: a phone on the windshield sits in whatever
//! orientation its holder gives it, and CAN frames are stamped when they are received,
//! tens of milliseconds after the ECU measured them. Both estimators take the samples of
//! [`crate::sensors`] one at a time (a session runs them live) or a whole drive (the
//! importers run them once), and say how sure they are.

mod delay;
mod mount;

pub use delay::{DelayEstimate, DelayEstimator, DelayMark};
pub use mount::{MountEstimate, MountEstimator};
