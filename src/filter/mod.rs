//! The error-state EKF: 15 navigation error states (position, velocity, attitude, IMU
//! biases), the velocity source's scale factor and its correlated error; IMU mechanization, velocity / GNSS /
//! zero-velocity updates (paper section III-C; Solà, "Quaternion kinematics for
//! the error-state Kalman filter", with the local error `R = R̂ Exp(δθ)`).
//!
//! The filter knows nothing of models or transports: it is fed IMU samples
//! (interval means, see `docs/drive-format.md`) and measurements with their
//! covariances.

mod eskf;
pub mod gating;
mod grade;
mod journal;
pub mod measurement;
pub mod mount;
pub mod smoother;
pub mod so3;
pub mod state;

pub use eskf::{Eskf, EskfState, GaussMarkov, ImuNoise, ReceiverError, Relevel, UpdateOutcome};
pub use gating::{Gate, Rejections};
pub use grade::{GradeSpec, ImuGrade};
pub use journal::{Journal, JournalState};
pub use measurement::Measurement;
pub use mount::ImuMount;
pub use state::{Cov, ErrorIndex, ErrorVec, N, Nominal, Prior};
