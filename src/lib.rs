//! driftless: vehicle localization from IMU and onboard (CAN) data.
//!
//! Conventions (SI units, ISO 8855 vehicle frame, local ENU navigation
//! frame, Hamilton quaternions vehicle-to-ENU) are those of
//! `docs/drive-format.md`; [`units`] holds the conversions from other units,
//! [`geo`] the WGS84 geodesy.
//!
//! Dependencies point one way: [`server`] → [`session`] → [`filter`], [`velocity`] →
//! [`sensors`]; [`drive`] → [`sensors`]; [`eval`] and the command line sit on top.

#![warn(missing_docs)]

pub mod calibration;
pub mod drive;
pub mod eval;
pub mod filter;
pub mod geo;
pub mod packed;
pub mod sensors;
pub mod server;
pub mod session;
pub mod units;
pub mod velocity;
