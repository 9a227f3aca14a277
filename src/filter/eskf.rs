//! The filter: propagation on IMU samples, updates with gating and the reset.

use nalgebra::{Matrix2, Matrix3, SMatrix, Vector2, Vector3};

use super::gating::{Gate, Rejections};
use super::journal::{Journal, JournalState, Op};
use super::measurement::{self, Linearized, Measurement};
use super::smoother::{History, navigation_block};
use super::so3::{exp_m, exp_q, right_jacobian, skew};
use super::state::{Cov, ErrorIndex as I, ErrorVec, N, Nominal};

/// Numbers a journal holds at most (16 MB: the longest span a session journals, 180 s,
/// of a 1 kHz IMU; about 14 kB a second at 100 Hz): past it the journal ends, as at an
/// operation it cannot take, and the session starts another. Its span is counted in
/// sample time, which a client sets: this bounds its memory whatever the samples'
/// spacing.
pub const MAX_JOURNAL_NUMBERS: usize = 1 << 21;

/// Continuous-time IMU noise densities for the process noise.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ImuNoise {
    /// Accelerometer white noise (m/s²/√Hz).
    pub accel_white: f64,
    /// Gyro white noise (rad/s/√Hz).
    pub gyro_white: f64,
    /// Accelerometer bias random walk (m/s³/√Hz).
    pub accel_bias_walk: f64,
    /// Gyro bias random walk (rad/s²/√Hz).
    pub gyro_bias_walk: f64,
}

impl ImuNoise {
    /// Navigation grade (ADMA-class FOG), the class figures of the simulator's preset.
    pub const NAVIGATION: ImuNoise = ImuNoise {
        accel_white: 30e-6 * crate::units::G,
        gyro_white: 0.01 * std::f64::consts::PI / 180.0 / 60.0,
        accel_bias_walk: 1.6e-5,
        gyro_bias_walk: 2.5e-8,
    };
}

/// Whether the CPU has AVX2 (checked once).
#[cfg(target_arch = "x86_64")]
fn avx2() -> bool {
    static AVX2: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *AVX2.get_or_init(|| std::arch::is_x86_feature_detected!("avx2"))
}

/// One block row of `E`: its first row, its blocks and the first column of each.
type BlockRow<'a> = (usize, &'a [Matrix3<f64>], &'a [usize]);

/// `F = I + E` with `E` non-zero only in the blocks below: rows of δp (columns δv, δθ,
/// δb_a, δb_w), of δv (the same columns) and of δθ (columns δθ, δb_w).
///
/// The correlated source error `c` and the receiver's error `r` are blocks of their own:
/// `c⁺ = Φ c`, `r⁺ = Φ_r r` with diagonal `Φ`s.
struct Transition {
    p: [Matrix3<f64>; 4],
    v: [Matrix3<f64>; 4],
    theta: [Matrix3<f64>; 2],
    c: Vector2<f64>,
    gnss: f64,
}

impl Transition {
    const COLS: [usize; 4] = [I::V, I::THETA, I::BA, I::BW];
    const THETA_COLS: [usize; 2] = [I::THETA, I::BW];

    /// The non-zero block rows of `E`: first row, blocks, and the column of each block.
    fn rows(&self) -> [BlockRow<'_>; 3] {
        [
            (I::P, &self.p[..], &Self::COLS[..]),
            (I::V, &self.v[..], &Self::COLS[..]),
            (I::THETA, &self.theta[..], &Self::THETA_COLS[..]),
        ]
    }

    /// `F P Fᵀ = P + E P + (E P)ᵀ + E P Eᵀ` with `E` sparse, for a symmetric `P`; the
    /// result is exactly symmetric. `M = E P` has only the 9 rows of δp, δv, δθ, and
    /// `E P Eᵀ = M Eᵀ` only their 9x9 block, so that is all that is computed: about
    /// 3 000 multiply-adds against 20 000 for the dense product (this runs twice per
    /// IMU sample, for the design and the actual covariance).
    ///
    /// Each row of `M` is a sum of columns of `P` (`P` symmetric: row `c` of `P` is its
    /// column `c`, contiguous in nalgebra's column-major order), so the work is
    /// multiply-adds along contiguous columns, which vectorize. With AVX2 the same
    /// loops run four lanes wide; without fused multiply-adds, so that every element
    /// sees the same IEEE operations in the same order on any x86-64 CPU.
    fn propagate(&self, p: &mut Cov) {
        #[cfg(target_arch = "x86_64")]
        if avx2() {
            // SAFETY: the CPU has AVX2
            return unsafe { self.propagate_avx2(p) };
        }
        self.propagate_body(p)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    unsafe fn propagate_avx2(&self, p: &mut Cov) {
        self.propagate_body(p)
    }

    #[inline(always)]
    fn propagate_body(&self, p: &mut Cov) {
        const K: usize = 9;
        // the blocks of E: first row, first column, values (column-major 3x3)
        let mut blocks = [(0usize, 0usize, [0.0f64; 9]); 10];
        for (slot, (row, c, b)) in blocks.iter_mut().zip(
            self.rows()
                .into_iter()
                .flat_map(|(row, bs, cols)| bs.iter().zip(cols).map(move |(b, &c)| (row, c, b))),
        ) {
            slot.0 = row;
            slot.1 = c;
            slot.2.copy_from_slice(b.as_slice());
        }
        let ps = p.as_mut_slice();
        // m[r] = row r of M = Σ_k E[r, k] P[k, :] = Σ_k E[r, k] (column k of P)
        let mut m = [[0.0f64; N]; K];
        for &(row, c, b) in &blocks {
            for k in 0..3 {
                let col = &ps[(c + k) * N..(c + k + 1) * N];
                for r in 0..3 {
                    let e = b[3 * k + r];
                    for (v, x) in m[row + r].iter_mut().zip(col) {
                        *v += e * x;
                    }
                }
            }
        }
        // + M Eᵀ in the 9x9 block: entry (a, row + r) is Σ_k M[a, c + k] E[row + r, c + k]
        let mut mee = [[0.0f64; K]; K];
        for &(row, c, b) in &blocks {
            for r in 0..3 {
                for k in 0..3 {
                    let e = b[3 * k + r];
                    for a in 0..K {
                        mee[row + r][a] += m[a][c + k] * e;
                    }
                }
            }
        }
        // + (E P)ᵀ in columns 0..9 and + E P in rows 0..9, outside their 9x9 block
        for (i, mi) in m.iter().enumerate() {
            let col = &mut ps[i * N..(i + 1) * N];
            for a in K..N {
                col[a] += mi[a];
            }
        }
        for j in K..N {
            for (i, mi) in m.iter().enumerate() {
                ps[j * N + i] += mi[j];
            }
        }
        // the 9x9 block: E P + (E P)ᵀ + M Eᵀ, each pair summed in an order that does not
        // depend on which side it is on, so that the result is exactly symmetric
        for j in 0..K {
            for i in 0..=j {
                let v = (m[i][j] + m[j][i]) + 0.5 * (mee[j][i] + mee[i][j]);
                ps[j * N + i] += v;
                if i != j {
                    ps[i * N + j] += v;
                }
            }
        }
        // E has no c or r rows or columns: F = F' ⊕ Φ, so Φ scales their rows and columns
        for (i, phi) in self.decays() {
            if phi == 1.0 {
                continue;
            }
            for j in 0..N {
                ps[j * N + i] *= phi;
                ps[i * N + j] *= phi;
            }
        }
    }

    /// The diagonal decays: index and factor.
    fn decays(&self) -> [(usize, f64); 5] {
        [
            (I::C, self.c[0]),
            (I::C + 1, self.c[1]),
            (I::GNSS, self.gnss),
            (I::GNSS + 1, self.gnss),
            (I::GNSS + 2, self.gnss),
        ]
    }

    fn dense(&self) -> Cov {
        let mut f = Cov::identity();
        for (i, phi) in self.decays() {
            f[(i, i)] = phi;
        }
        for (row, blocks, cols) in self.rows() {
            for (b, &c) in blocks.iter().zip(cols) {
                let mut view = f.fixed_view_mut::<3, 3>(row, c);
                view += b;
            }
        }
        f
    }
}

/// What became of an update.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum UpdateOutcome {
    /// Applied; the normalised innovation squared.
    Applied {
        /// `yᵀ S⁻¹ y`.
        nis: f64,
    },
    /// Outside the chi-square gate; the state is unchanged.
    Gated {
        /// `yᵀ S⁻¹ y`.
        nis: f64,
    },
    /// The posterior covariance would not be positive definite; the state is unchanged.
    NotPositiveDefinite,
}

/// A levelling in motion, for [`Eskf::relevel`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Relevel {
    /// Roll (rad).
    pub roll: f64,
    /// Pitch (rad).
    pub pitch: f64,
    /// The variance of roll and pitch (rad²).
    pub tilt_var: f64,
    /// The speed along the body's x axis (m/s).
    pub speed: f64,
    /// Its variance per horizontal axis (m²/s²).
    pub speed_var: f64,
    /// The variance of the gyro bias about the body's x and y (rad²/s²).
    pub gyro_bias_var: f64,
}

/// A filter's state in a session snapshot.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct EskfState {
    /// Nominal state.
    pub x: Nominal,
    /// Error-state covariance, column-major (nalgebra's order).
    #[serde(with = "crate::packed::f64s")]
    pub p: Vec<f64>,
    /// Gated updates by kind.
    pub gated: std::collections::BTreeMap<String, u64>,
    /// Refused (not positive definite) updates by kind.
    pub not_positive_definite: std::collections::BTreeMap<String, u64>,
    /// The covariance of the actual error under the sources' error models, column-major
    /// (absent: the design's own, `p`).
    #[serde(
        default,
        skip_serializing_if = "Option::is_none",
        with = "crate::packed::opt_f64s"
    )]
    pub actual: Option<Vec<f64>>,
    /// The journal of a filter that keeps one ([`Eskf::keep_journal`]).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub journal: Option<JournalState>,
}

/// The error-state EKF: 15 navigation states, the velocity source's scale factor and its
/// correlated error.
///
/// It keeps two covariances. The design covariance `p` gives the gains and the gates:
/// it takes each velocity as white with the source's own sigma, and never estimates the
/// correlated error (its `c` block stays zero). The actual covariance is that of the
/// errors this very filter makes when the sources' errors are as their error models say
/// (calibrated variances, a Gauss-Markov part): the same transition, the same gains,
/// Joseph's form with the model's noise (a suboptimal filter's covariance analysis,
/// Maybeck 1979, ch. 6). The mean is the design's; the covariance it reports is the
/// actual one (`docs/filter.md`).
///
/// It keeps its state to itself: callers read the estimate and its covariance through
/// the accessors and change them only through predictions, updates and the operations
/// below, so that the covariances stay symmetric and positive definite.
#[derive(Debug, Clone)]
pub struct Eskf {
    x: Nominal,
    p: Cov,
    noise: ImuNoise,
    /// Random walk of the velocity-source scale factor (1/√s).
    scale_walk: f64,
    gravity: Vector3<f64>,
    earth_rate: Vector3<f64>,
    gate: Gate,
    rejections: Rejections,
    /// Measured noise beyond `noise` (densities² per body axis): accelerometer, gyro.
    vibration: (Vector3<f64>, Vector3<f64>),
    /// The velocity source's correlated error process (of the actual covariance).
    correlated: GaussMarkov,
    /// The GNSS receiver's correlated error process (of the actual covariance).
    receiver: ReceiverError,
    /// The actual covariance; `None` while it is the design's (no error model has
    /// differed from white yet).
    actual: Option<Box<Cov>>,
    /// The forward pass for a smoother, when one was asked for ([`Eskf::record_history`]).
    history: Option<Box<History>>,
    /// Everything it was told since a start, when one was asked for
    /// ([`Eskf::keep_journal`]).
    journal: Option<Box<Journal>>,
}

/// A first-order Gauss-Markov process per axis, `ċ = -c/τ + w`: correlation time (s)
/// and stationary variance (m²/s²). Infinite times and zero variances hold `c` at zero:
/// a source whose errors are white.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GaussMarkov {
    /// Correlation time per axis (s).
    pub tau: Vector2<f64>,
    /// Stationary variance per axis (m²/s²).
    pub var: Vector2<f64>,
}

/// The GNSS receiver's correlated position error: a first-order Gauss-Markov process of
/// correlation time `tau` (s) and stationary variance `var` (m², ENU per axis).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ReceiverError {
    /// Correlation time (s).
    pub tau: f64,
    /// Stationary variance per axis (m²).
    pub var: Vector3<f64>,
}

impl ReceiverError {
    /// Fixes with white errors.
    pub const WHITE: ReceiverError = ReceiverError {
        tau: f64::INFINITY,
        var: Vector3::new(0.0, 0.0, 0.0),
    };

    fn decay(&self, dt: f64) -> f64 {
        (-dt / self.tau).exp()
    }
}

impl GaussMarkov {
    /// No correlated error.
    pub const WHITE: GaussMarkov = GaussMarkov {
        tau: Vector2::new(f64::INFINITY, f64::INFINITY),
        var: Vector2::new(0.0, 0.0),
    };

    /// `exp(-dt/τ)` per axis.
    fn decay(&self, dt: f64) -> Vector2<f64> {
        self.tau.map(|tau| (-dt / tau).exp())
    }
}

impl Eskf {
    /// A filter at `x` with covariance `p`. `gravity` is the magnitude along −z (m/s²);
    /// `earth_rate` the Earth's rotation in the navigation frame (rad/s; zero to ignore it).
    pub fn new(
        x: Nominal,
        p: Cov,
        noise: ImuNoise,
        gravity: f64,
        earth_rate: Vector3<f64>,
        gate: Gate,
    ) -> Eskf {
        Eskf {
            x,
            p,
            noise,
            scale_walk: 0.0,
            gravity: Vector3::new(0.0, 0.0, -gravity),
            earth_rate,
            gate,
            rejections: Rejections::default(),
            vibration: (Vector3::zeros(), Vector3::zeros()),
            correlated: GaussMarkov::WHITE,
            receiver: ReceiverError::WHITE,
            actual: None,
            history: None,
            journal: None,
        }
    }

    /// Journals everything it is told from now on (time `t0`), to tell it again to the
    /// same filter in another frame ([`Journal::replay`]). An operation in the
    /// navigation frame (a fix, a reset to one) ends the journal.
    pub fn keep_journal(&mut self, t0: f64) {
        self.journal = Some(Box::new(Journal::new(t0, self.without_journal())));
    }

    /// The journal, while it keeps one.
    pub fn journal(&self) -> Option<&Journal> {
        self.journal.as_deref()
    }

    /// A copy with neither journal nor recorded history.
    pub(super) fn without_journal(&self) -> Eskf {
        let mut f = self.clone();
        f.history = None;
        f.journal = None;
        f
    }

    /// Journals `op` (a filter that keeps a journal); one the journal has no form for
    /// ends it.
    fn journal_op(&mut self, op: impl FnOnce() -> Op) {
        if let Some(j) = &mut self.journal
            && (!j.record(&op()) || j.len() > MAX_JOURNAL_NUMBERS)
        {
            self.journal = None;
        }
    }

    /// An operation in the navigation frame: the journal ends.
    fn end_journal(&mut self) {
        self.journal = None;
    }

    /// Keeps the forward pass from now on for a Rauch-Tung-Striebel smoother of the
    /// navigation states (offline: it grows with every update and mark).
    pub fn record_history(&mut self) {
        self.history = Some(Box::new(History::new(self.x, navigation_block(&self.p))));
    }

    /// A mark at time `t` in the recorded history (nothing without one).
    pub fn mark(&mut self, t: f64) {
        let (x, p) = (self.x, navigation_block(&self.p));
        if let Some(h) = &mut self.history {
            h.mark(t, x, p);
        }
    }

    /// The recorded forward pass, if one is kept.
    pub fn history(&self) -> Option<&History> {
        self.history.as_deref()
    }

    /// Records a step that changed the state from `prior` to the current one.
    fn record_step(&mut self, prior: Option<(Nominal, Cov)>) {
        if let (Some(h), Some((x, p))) = (&mut self.history, prior) {
            h.step((x, navigation_block(&p)), self.x, navigation_block(&self.p));
        }
    }

    fn prior(&self) -> Option<(Nominal, Cov)> {
        self.history.as_ref().map(|_| (self.x, self.p))
    }

    /// The velocity source's correlated error now: its correlation times and stationary
    /// variances (which follow the source's sigma), in the actual covariance. Where its
    /// variance is below the new stationary one it is raised to it at once: a source
    /// that says it is less sure is less sure now, not one correlation time later.
    pub fn set_correlated_error(&mut self, process: GaussMarkov) {
        self.journal_op(|| Op::Correlated(process));
        self.raise_stationary(I::C, process.var.as_slice());
        self.correlated = process;
    }

    /// The GNSS receiver's correlated error now (its variance follows the fix's sigma),
    /// in the actual covariance, raised as [`Eskf::set_correlated_error`] raises the
    /// source's.
    pub fn set_receiver_error(&mut self, process: ReceiverError) {
        self.end_journal();
        self.raise_stationary(I::GNSS, process.var.as_slice());
        self.receiver = process;
    }

    /// Raises the actual variances of the Gauss-Markov states from `first` on to their
    /// new stationary variances `var` where they are lower (splitting the actual
    /// covariance off on the first non-zero one).
    fn raise_stationary(&mut self, first: usize, var: &[f64]) {
        if !(var.iter().any(|v| *v > 0.0) || self.actual.is_some()) {
            return;
        }
        let a = self.actual_mut();
        for (k, &v) in var.iter().enumerate() {
            let i = first + k;
            if v.is_finite() && v > a[(i, i)] {
                a[(i, i)] = v;
            }
        }
    }

    /// Another source takes over: its correlated error is not the last one's (zero
    /// until its first estimate raises it to its own stationary variance).
    pub fn forget_correlated_error(&mut self) {
        self.journal_op(|| Op::ForgetCorrelated);
        self.x.c = Vector2::zeros();
        self.correlated = GaussMarkov::WHITE;
        self.each_covariance(|p| {
            for k in 0..2 {
                for j in 0..N {
                    p[(I::C + k, j)] = 0.0;
                    p[(j, I::C + k)] = 0.0;
                }
            }
        });
    }

    /// The actual covariance, split from the design's on first use.
    fn actual_mut(&mut self) -> &mut Cov {
        let p = &self.p;
        self.actual.get_or_insert_with(|| Box::new(*p))
    }

    /// Both covariances, for an operation that changes them alike.
    fn each_covariance(&mut self, mut op: impl FnMut(&mut Cov)) {
        op(&mut self.p);
        if let Some(a) = &mut self.actual {
            op(a);
        }
    }

    /// The correlated error's process (see [`Eskf::set_correlated_error`]).
    pub fn correlated_error(&self) -> GaussMarkov {
        self.correlated
    }

    /// The white noise the IMU shows in the vehicle (densities per body axis, m/s²/√Hz
    /// and rad/s/√Hz): where it exceeds the grade's figures, the excess is process
    /// noise too. A car's vibration raises a phone's accelerometer noise far above its
    /// datasheet's figure at rest (`docs/real-drives.md`).
    pub fn set_measured_noise(&mut self, accel: &Vector3<f64>, gyro: &Vector3<f64>) {
        let excess = |m: &Vector3<f64>, base: f64| m.map(|d| (d * d - base * base).max(0.0));
        let vibration = (
            excess(accel, self.noise.accel_white),
            excess(gyro, self.noise.gyro_white),
        );
        if vibration != self.vibration {
            // journaled only where it changes: it is set at every IMU sample
            self.journal_op(|| Op::MeasuredNoise(*accel, *gyro));
        }
        self.vibration = vibration;
    }

    /// The velocity-source scale factor drifts as a random walk of `density` (1/√s)
    /// (tyre wear and pressure, load, temperature); without it the scale is a constant.
    pub fn with_scale_walk(mut self, density: f64) -> Eskf {
        self.scale_walk = density;
        self
    }

    /// The Earth's rotation in a local ENU frame at latitude `lat_rad`.
    pub fn earth_rate_enu(lat_rad: f64) -> Vector3<f64> {
        const OMEGA: f64 = 7.292_115e-5;
        Vector3::new(0.0, OMEGA * lat_rad.cos(), OMEGA * lat_rad.sin())
    }

    /// The nominal state.
    pub fn nominal(&self) -> &Nominal {
        &self.x
    }

    /// The design covariance: what the gains and gates are computed from.
    pub fn design_covariance(&self) -> &Cov {
        &self.p
    }

    /// The actual error-state covariance (the design's where no error model differs):
    /// what every reported covariance below is taken from.
    pub fn covariance(&self) -> &Cov {
        self.actual.as_deref().unwrap_or(&self.p)
    }

    /// The horizontal position covariance (m², ENU x and y).
    pub fn horizontal_position_covariance(&self) -> Matrix2<f64> {
        self.covariance()
            .fixed_view::<2, 2>(I::P, I::P)
            .into_owned()
    }

    /// The covariance of `[δp, δv, δθ]`: position, velocity, attitude.
    pub fn pose_covariance(&self) -> SMatrix<f64, 9, 9> {
        self.covariance()
            .fixed_view::<9, 9>(I::P, I::P)
            .into_owned()
    }

    /// The covariance of the 15 navigation states (without the scale factor).
    pub fn navigation_covariance(&self) -> SMatrix<f64, { I::NAVIGATION }, { I::NAVIGATION }> {
        self.covariance()
            .fixed_view::<{ I::NAVIGATION }, { I::NAVIGATION }>(I::P, I::P)
            .into_owned()
    }

    /// The standard deviation of the velocity scale factor (1).
    pub fn scale_std(&self) -> f64 {
        self.covariance()[(I::SCALE, I::SCALE)].max(0.0).sqrt()
    }

    /// Adds `position` (m²) and `velocity` (m²/s²) to the variance of each position and
    /// velocity axis: the filter admits it is less sure of where it is than it thought.
    pub fn inflate_position_velocity(&mut self, position: f64, velocity: f64) {
        self.end_journal();
        self.each_covariance(|p| {
            for k in 0..3 {
                p[(I::P + k, I::P + k)] += position;
                p[(I::V + k, I::V + k)] += velocity;
            }
        });
    }

    /// Puts position and velocity where an outside source (a run of GNSS fixes) says
    /// they are, with the given variances per axis, and forgets how they were correlated
    /// with the rest of the state: the reset of PX4's EKF2 after its GNSS fusion
    /// timeout. Attitude, biases and scale keep their estimates and variances.
    pub fn reset_position_velocity(
        &mut self,
        p: Vector3<f64>,
        v: Vector3<f64>,
        var_p: Vector3<f64>,
        var_v: Vector3<f64>,
    ) {
        self.end_journal();
        let prior = self.prior();
        self.x.p = p;
        self.x.v = v;
        for k in 0..3 {
            self.reset_variance(I::P + k, var_p[k].max(1e-6));
            self.reset_variance(I::V + k, var_v[k].max(1e-6));
        }
        self.record_step(prior);
    }

    /// Puts the velocity source's scale factor at `s` with variance `var`, uncorrelated
    /// with the rest: another source takes over, with the scale it showed while waiting.
    pub fn reset_scale(&mut self, s: f64, var: f64) {
        self.journal_op(|| Op::ResetScale(s, var));
        self.x.s = s;
        self.reset_variance(I::SCALE, var);
    }

    /// Puts the velocity source's mounting angle at `m` (rad) with variance `var`,
    /// uncorrelated with the rest: another source takes over.
    pub fn reset_boresight(&mut self, m: f64, var: f64) {
        self.journal_op(|| Op::ResetBoresight(m, var));
        self.x.m = m;
        self.reset_variance(I::BORESIGHT, var);
    }

    /// The same filter in a navigation frame turned by `psi` (rad) about the vertical
    /// and moved by `shift` (m): position, velocity, attitude and the receiver's error
    /// turned, their covariances alike. The attitude error is local and the biases, the
    /// scale and the source's error are of the body: they stay. For a filter that ran in
    /// a frame of its own heading ([`Journal`]).
    pub fn turn(&mut self, psi: f64, shift: Vector3<f64>) {
        self.end_journal();
        let r = nalgebra::Rotation3::from_axis_angle(&Vector3::z_axis(), psi);
        let turn = nalgebra::UnitQuaternion::from_rotation_matrix(&r);
        self.x.p = r * self.x.p + shift;
        self.x.v = r * self.x.v;
        self.x.q = turn * self.x.q;
        self.x.gnss = r * self.x.gnss;
        let mut t = Cov::identity();
        for first in [I::P, I::V, I::GNSS] {
            t.fixed_view_mut::<3, 3>(first, first).copy_from(r.matrix());
        }
        self.each_covariance(|p| *p = t * *p * t.transpose());
    }

    /// The heading (the attitude error about the body's z axis) known to `var` (rad²)
    /// and the gyro bias about z at `bias` with variance `bias_var`, both uncorrelated
    /// with the rest: what a filter that never saw its heading cannot have learned of
    /// either (it took whatever turned its heading for one or the other).
    pub fn reset_heading(&mut self, var: f64, bias: f64, bias_var: f64) {
        self.end_journal();
        self.x.b_w.z = bias;
        for (i, v) in [(I::THETA + 2, var), (I::BW + 2, bias_var)] {
            self.reset_variance(i, v);
        }
    }

    /// Puts the position at `p` with variance `var` per axis, uncorrelated with the rest:
    /// where a filter that had no fix learns where it is.
    pub fn reset_position(&mut self, p: Vector3<f64>, var: Vector3<f64>) {
        self.end_journal();
        let prior = self.prior();
        self.x.p = p;
        for k in 0..3 {
            self.reset_variance(I::P + k, var[k].max(1e-6));
        }
        self.record_step(prior);
    }

    /// Levelled again in motion (the heading and the position stay): roll and pitch put
    /// at `level.roll` and `level.pitch` known to `level.tilt_var` (rad²), the velocity
    /// at `level.speed` along the body's x axis known to `level.speed_var` (m²/s²) per
    /// horizontal axis, and the gyro bias about the body's x and y at zero with variance
    /// `level.gyro_bias_var`, all uncorrelated with the rest. For a filter in a frame of
    /// its own before its journal starts again: what the Earth's rate taken out in the
    /// wrong frame did to these (through the attitude, to the velocity), no replay can
    /// take out ([`Eskf::admit_frame_rate_error`] says how much that is).
    pub fn relevel(&mut self, level: &Relevel) {
        self.end_journal();
        let (_, _, yaw) = self.x.q.euler_angles();
        self.x.q = nalgebra::UnitQuaternion::from_euler_angles(level.roll, level.pitch, yaw);
        self.x.v = self.x.q * Vector3::new(level.speed, 0.0, 0.0);
        self.x.b_w.x = 0.0;
        self.x.b_w.y = 0.0;
        for (i, v) in [
            (I::THETA, level.tilt_var),
            (I::THETA + 1, level.tilt_var),
            (I::V, level.speed_var),
            (I::V + 1, level.speed_var),
            (I::BW, level.gyro_bias_var),
            (I::BW + 1, level.gyro_bias_var),
        ] {
            self.reset_variance(i, v);
        }
    }

    /// What a filter in a frame of its own heading (`Journal`) got wrong for `span`
    /// seconds, admitted before its journal starts again and a replay can no longer put
    /// it right: it took the Earth's rate out in a frame whose heading is not the true
    /// one, so the horizontal part of that rate (`|Ωₕ|`) was wrong by up to `2|Ωₕ|`. A
    /// gyro bias measured standing took that error in, and turning since put up to twice
    /// it into the attitude. The gyro bias's variance grows by `(2|Ωₕ|)²` in the
    /// horizontal plane (seen from the body) and each attitude axis's by
    /// `(4|Ωₕ| span)²`; no estimate moves.
    pub fn admit_frame_rate_error(&mut self, span: f64) {
        let horizontal = self.earth_rate.xy().norm();
        let r = *self.x.q.to_rotation_matrix().matrix();
        let plane = nalgebra::Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, 0.0));
        let bias = r.transpose() * plane * r * (2.0 * horizontal).powi(2);
        let attitude = (4.0 * horizontal * span.max(0.0)).powi(2);
        self.each_covariance(|p| {
            for k in 0..3 {
                p[(I::THETA + k, I::THETA + k)] += attitude;
            }
            let mut b = p.fixed_view_mut::<3, 3>(I::BW, I::BW);
            b += bias;
        });
    }

    /// Puts the gyro bias estimate at `b_w` (rad/s), its covariance unchanged: a bias
    /// measured at standstill, its Earth rate taken out in the right frame.
    pub fn reset_gyro_bias(&mut self, b_w: Vector3<f64>) {
        self.end_journal();
        self.x.b_w = b_w;
    }

    /// Error state `i` with variance `var` (0: held fixed), uncorrelated with the rest, in
    /// both covariances.
    fn reset_variance(&mut self, i: usize, var: f64) {
        self.each_covariance(|p| {
            for j in 0..N {
                p[(i, j)] = 0.0;
                p[(j, i)] = 0.0;
            }
            p[(i, i)] = var.max(0.0);
        });
    }

    /// The source's mounting angle about the vertical (rad) and its standard deviation.
    pub fn boresight(&self) -> (f64, f64) {
        (
            self.x.m,
            self.covariance()[(I::BORESIGHT, I::BORESIGHT)]
                .max(0.0)
                .sqrt(),
        )
    }

    /// The rate of change of the body-frame velocity (m/s²) at the current state for an
    /// IMU reading at the CoG in the vehicle frame: `f - b_a + Rᵀ g - (ω - b_w) × v_b`.
    pub fn body_acceleration(&self, accel: &Vector3<f64>, gyro: &Vector3<f64>) -> Vector3<f64> {
        let rt = self.x.q.inverse();
        let v_b = rt * self.x.v;
        (accel - self.x.b_a) + rt * self.gravity - (gyro - self.x.b_w).cross(&v_b)
    }

    /// What a session snapshot keeps: the state, the covariance (column-major), the
    /// rejection counters. Noise, gravity, Earth rate and gate come from the session's
    /// configuration.
    pub fn save(&self) -> EskfState {
        let name = |m: &std::collections::BTreeMap<&'static str, u64>| {
            m.iter().map(|(k, v)| (k.to_string(), *v)).collect()
        };
        EskfState {
            x: self.x,
            p: self.p.iter().copied().collect(),
            gated: name(&self.rejections.gated),
            not_positive_definite: name(&self.rejections.not_positive_definite),
            actual: self.actual.as_ref().map(|a| a.iter().copied().collect()),
            journal: self.journal.as_ref().map(|j| j.save()),
        }
    }

    /// Restores [`Eskf::save`]'s output; the covariances must be 21x21, or the 18x18 or
    /// 16x16 of a snapshot of an earlier build (the states it lacks start at zero
    /// variance), and finite.
    pub fn load(&mut self, s: &EskfState) -> Result<(), String> {
        if let Some(e) = s.x.problem() {
            return Err(format!("state: {e}"));
        }
        let p = covariance_from(&s.p).map_err(|e| format!("covariance: {e}"))?;
        let actual = match &s.actual {
            None => None,
            Some(a) => Some(Box::new(
                covariance_from(a).map_err(|e| format!("actual: {e}"))?,
            )),
        };
        let journal = match &s.journal {
            None => None,
            Some(j) => Some(Box::new(Journal::load(j, self)?)),
        };
        self.x = s.x;
        self.p = p;
        self.actual = actual;
        self.journal = journal;
        // a state from elsewhere: the recorded pass does not lead to it
        self.history = None;
        // the design never estimates the correlated error (a snapshot of a build whose
        // design did keeps it in the actual covariance only)
        if self.actual.is_none()
            && MODELLED_ONLY
                .iter()
                .any(|&i| (0..N).any(|j| self.p[(i, j)] != 0.0))
        {
            self.actual = Some(Box::new(self.p));
        }
        self.x.c = Vector2::zeros();
        self.x.gnss = Vector3::zeros();
        for i in MODELLED_ONLY {
            for j in 0..N {
                self.p[(i, j)] = 0.0;
                self.p[(j, i)] = 0.0;
            }
        }
        let kind = |k: &str| -> Option<&'static str> {
            ["velocity", "gnss", "zero_velocity"]
                .into_iter()
                .find(|n| *n == k)
        };
        for (src, dst) in [
            (&s.gated, &mut self.rejections.gated),
            (
                &s.not_positive_definite,
                &mut self.rejections.not_positive_definite,
            ),
        ] {
            dst.clear();
            for (k, v) in src {
                if let Some(k) = kind(k) {
                    dst.insert(k, *v);
                }
            }
        }
        Ok(())
    }

    /// Whether its state and both covariances are finite: what every step must leave.
    pub fn is_finite(&self) -> bool {
        let x = &self.x;
        let finite = |v: &[f64]| v.iter().all(|v| v.is_finite());
        finite(x.p.as_slice())
            && finite(x.v.as_slice())
            && finite(x.q.coords.as_slice())
            && finite(x.b_a.as_slice())
            && finite(x.b_w.as_slice())
            && x.s.is_finite()
            && x.m.is_finite()
            && finite(x.c.as_slice())
            && finite(x.gnss.as_slice())
            && finite(self.p.as_slice())
            && self.actual.as_ref().is_none_or(|a| finite(a.as_slice()))
    }

    /// Rejections so far, by reason and kind.
    pub fn rejections(&self) -> &Rejections {
        &self.rejections
    }

    /// The nominal state after one IMU sample, without touching the covariance.
    ///
    /// `accel` and `gyro` are the interval means over the `dt` before the sample, at
    /// the CoG in the vehicle frame.
    pub fn propagate_nominal(
        &self,
        x: &Nominal,
        accel: &Vector3<f64>,
        gyro: &Vector3<f64>,
        dt: f64,
    ) -> Nominal {
        let r = x.q.to_rotation_matrix().into_inner();
        let w = gyro - x.b_w - r.transpose() * self.earth_rate;
        let q_mid = x.q * exp_q(&(0.5 * dt * w));
        let a = q_mid * (accel - x.b_a) + self.gravity - 2.0 * self.earth_rate.cross(&x.v);
        Nominal {
            p: x.p + x.v * dt + 0.5 * a * dt * dt,
            v: x.v + a * dt,
            q: x.q * exp_q(&(w * dt)),
            b_a: x.b_a,
            b_w: x.b_w,
            s: x.s,
            c: x.c.component_mul(&self.correlated.decay(dt)),
            gnss: x.gnss * self.receiver.decay(dt),
            m: x.m,
        }
    }

    /// The error-state transition of [`Eskf::propagate_nominal`] (its Jacobian, first order in δx).
    pub fn transition(
        &self,
        x: &Nominal,
        accel: &Vector3<f64>,
        gyro: &Vector3<f64>,
        dt: f64,
    ) -> Cov {
        self.transition_blocks(x, accel, gyro, dt).dense()
    }

    /// The non-identity blocks of the transition (most of it is the identity).
    fn transition_blocks(
        &self,
        x: &Nominal,
        accel: &Vector3<f64>,
        gyro: &Vector3<f64>,
        dt: f64,
    ) -> Transition {
        let r = x.q.to_rotation_matrix().into_inner();
        let earth_b = r.transpose() * self.earth_rate;
        let w = gyro - x.b_w - earth_b;
        let half = exp_m(&(0.5 * dt * w));
        let r_mid = r * half;
        let ax = skew(&(accel - x.b_a));
        let eye = Matrix3::identity();
        // R_mid depends on δθ directly and through the sensed Earth rate, on δb_w through ω̄
        let v_theta = -r_mid * ax * (half.transpose() - 0.5 * skew(&earth_b) * dt) * dt;
        let v_ba = -r_mid * dt;
        let v_bw = 0.5 * r_mid * ax * right_jacobian(&(0.5 * dt * w)) * dt * dt;
        let v_v = -2.0 * skew(&self.earth_rate) * dt; // minus the identity
        Transition {
            p: [
                eye * dt - skew(&self.earth_rate) * dt * dt,
                0.5 * dt * v_theta,
                0.5 * dt * v_ba,
                0.5 * dt * v_bw,
            ],
            v: [v_v, v_theta, v_ba, v_bw],
            // attitude: Exp(-ω̄ dt) and the Earth rate's dependence on the attitude (minus I)
            theta: [
                exp_m(&(-w * dt)) - skew(&earth_b) * dt - eye,
                -right_jacobian(&(w * dt)) * dt,
            ],
            c: self.correlated.decay(dt),
            gnss: self.receiver.decay(dt),
        }
    }

    /// Discrete process noise of the design over `dt` (Solà, eq. 262: V, Θ, A, Ω on v,
    /// θ, b_a, b_w; and the scale factor's walk). The actual covariance adds
    /// [`Eskf::correlated_noise`].
    pub fn process_noise(&self, dt: f64) -> Cov {
        let mut q = Cov::zeros();
        let n = &self.noise;
        for (block, density) in [
            (I::V, n.accel_white),
            (I::THETA, n.gyro_white),
            (I::BA, n.accel_bias_walk),
            (I::BW, n.gyro_bias_walk),
        ] {
            for k in 0..3 {
                q[(block + k, block + k)] = density * density * dt;
            }
        }
        q[(I::SCALE, I::SCALE)] = self.scale_walk * self.scale_walk * dt;
        // the measured excess: body-axis accelerometer noise rotated into ENU, gyro noise
        // on the body-frame attitude error
        let (a, g) = &self.vibration;
        if a.iter().chain(g.iter()).any(|v| *v > 0.0) {
            let r = self.x.q.to_rotation_matrix().into_inner();
            let qv = r * Matrix3::from_diagonal(a) * r.transpose() * dt;
            let qv = 0.5 * (qv + qv.transpose());
            for i in 0..3 {
                for j in 0..3 {
                    q[(I::V + i, I::V + j)] += qv[(i, j)];
                }
                q[(I::THETA + i, I::THETA + i)] += g[i] * dt;
            }
        }
        q
    }

    /// The Gauss-Markov states' process noise over `dt`: exactly the variance that keeps
    /// them stationary (diagonal: the source's `[c_x, c_y]`, the receiver's `r`).
    pub fn correlated_noise(&self, dt: f64) -> (Vector2<f64>, Vector3<f64>) {
        let phi = self.correlated.decay(dt);
        let phi_r = self.receiver.decay(dt);
        (
            self.correlated
                .var
                .zip_map(&phi, |var, phi| var * (1.0 - phi * phi)),
            self.receiver.var * (1.0 - phi_r * phi_r),
        )
    }

    /// One IMU sample: nominal state and covariances forward by `dt`.
    pub fn predict(&mut self, accel: &Vector3<f64>, gyro: &Vector3<f64>, dt: f64) {
        self.journal_op(|| Op::Predict {
            accel: *accel,
            gyro: *gyro,
            dt,
        });
        let f = self.transition_blocks(&self.x, accel, gyro, dt);
        if let Some(h) = &mut self.history {
            h.predict(&navigation_block(&f.dense()));
        }
        self.x = self.propagate_nominal(&self.x, accel, gyro, dt);
        // F P Fᵀ of a symmetric P is symmetric by construction, and so is Q
        let q = self.process_noise(dt);
        f.propagate(&mut self.p);
        add_process_noise(&mut self.p, &q);
        let (qc, qr) = self.correlated_noise(dt);
        if let Some(a) = &mut self.actual {
            f.propagate(a);
            add_process_noise(a, &q);
            for k in 0..2 {
                a[(I::C + k, I::C + k)] += qc[k];
            }
            for k in 0..3 {
                a[(I::GNSS + k, I::GNSS + k)] += qr[k];
            }
        }
    }

    /// Apply a measurement: gate, Joseph-form update, positive-definiteness guard, injection, reset.
    pub fn update(&mut self, m: &Measurement) -> UpdateOutcome {
        self.journal_op(|| Op::Update(*m));
        let lin = self.linearize(m);
        let r = lin.r;
        self.apply(m.kind(), lin, r)
    }

    /// Apply a velocity measurement whose gain follows its own covariance (the source's
    /// sigma, white), while its actual error is `white` now plus the correlated error
    /// states: the actual covariance takes that noise through the same gain.
    pub fn update_velocity(&mut self, m: &Measurement, white: &Matrix2<f64>) -> UpdateOutcome {
        self.journal_op(|| Op::UpdateVelocity(*m, *white));
        let lin = self.linearize(m);
        let mut r = lin.r;
        r.fixed_view_mut::<2, 2>(0, 0).copy_from(white);
        if r != lin.r {
            self.actual_mut();
        }
        self.apply(m.kind(), lin, r)
    }

    /// Apply a GNSS fix whose gain follows its own covariance (white), while its actual
    /// error is `white` now plus the receiver's correlated error states.
    pub fn update_gnss(&mut self, m: &Measurement, white: &Matrix3<f64>) -> UpdateOutcome {
        self.end_journal();
        let lin = self.linearize(m);
        if *white != lin.r {
            self.actual_mut();
        }
        self.apply(m.kind(), lin, *white)
    }

    /// The normalised innovation squared of a measurement and its degrees of freedom,
    /// without applying it (None where the innovation covariance is singular): what the
    /// source monitor tests a source that is not in use with.
    pub fn nis(&self, m: &Measurement) -> Option<(f64, usize)> {
        let Linearized { residual: y, h, r } = self.linearize(m);
        let s = h * self.p * h.transpose() + r;
        let s_inv = s.try_inverse()?;
        Some(((y.transpose() * s_inv * y)[(0, 0)], y.len()))
    }

    /// The residual of `m` against the state and the variance of each of its components
    /// under the design (the diagonal of `H P Hᵀ + R`): what a calibration learns a
    /// source's bias and noise from.
    pub fn residual(&self, m: &Measurement) -> (Vector3<f64>, Vector3<f64>) {
        let Linearized { residual: y, h, r } = self.linearize(m);
        let s = h * self.p * h.transpose() + r;
        (y, s.diagonal())
    }

    fn linearize(&self, m: &Measurement) -> Linearized<3> {
        match m {
            Measurement::HorizontalVelocity { z, cov, vz_var } => {
                measurement::velocity(&self.x, z, cov, *vz_var)
            }
            Measurement::BodyVelocity { z, cov, vz_var } => {
                measurement::velocity_body(&self.x, z, cov, *vz_var)
            }
            Measurement::Gnss { z, cov, lever } => measurement::gnss(&self.x, z, cov, lever),
            Measurement::ZeroVelocity { var, moved } => {
                measurement::zero_velocity(&self.x, *var, moved)
            }
        }
    }

    /// The update with design noise `lin.r` and actual noise `r_actual`.
    fn apply<const M: usize>(
        &mut self,
        kind: &'static str,
        lin: Linearized<M>,
        r_actual: SMatrix<f64, M, M>,
    ) -> UpdateOutcome {
        let Linearized { residual: y, h, r } = lin;
        let ht = h.transpose();
        let s = h * self.p * ht + r;
        let Some(s_inv) = s.try_inverse() else {
            self.rejections.not_positive_definite(kind);
            return UpdateOutcome::NotPositiveDefinite;
        };
        let nis = (y.transpose() * s_inv * y)[(0, 0)];
        if !nis.is_finite() || nis > self.gate.threshold(M) {
            self.rejections.gated(kind);
            return UpdateOutcome::Gated { nis };
        }
        let pht = self.p * ht;
        let k: SMatrix<f64, N, M> = pht * s_inv;
        let mut p = joseph(&self.p, &pht, &k, &h, &r);
        if !positive_definite(&p) {
            self.rejections.not_positive_definite(kind);
            return UpdateOutcome::NotPositiveDefinite;
        }
        // the actual error through the same gain: Joseph's form holds for any gain
        let mut actual = self
            .actual
            .as_ref()
            .map(|a| joseph(a, &(**a * ht), &k, &h, &r_actual));
        let dx: ErrorVec = k * y;
        let prior = self.prior();
        self.x = self.x.inject(&dx);
        // reset: the error is now about the new nominal (Solà eq. 287)
        let dtheta = Vector3::new(dx[I::THETA], dx[I::THETA + 1], dx[I::THETA + 2]);
        let g = Matrix3::identity() - 0.5 * skew(&dtheta);
        reset_attitude(&mut p, &g);
        self.p = p;
        if let (Some(a), Some(pa)) = (&mut self.actual, actual.as_mut()) {
            reset_attitude(pa, &g);
            **a = *pa;
        }
        self.record_step(prior);
        UpdateOutcome::Applied { nis }
    }
}

/// Joseph's form `(I - K H) P (I - K H)ᵀ + K R Kᵀ` for any gain `K`, expanded as
/// `P - K (H P) - (P Hᵀ) Kᵀ + K (H P Hᵀ + R) Kᵀ` so that it costs `O(N² M)`, not `O(N³)`;
/// `pht` is `P Hᵀ`. Symmetric on return.
fn joseph<const M: usize>(
    p: &Cov,
    pht: &SMatrix<f64, N, M>,
    k: &SMatrix<f64, N, M>,
    h: &SMatrix<f64, M, N>,
    r: &SMatrix<f64, M, M>,
) -> Cov {
    let kpht = k * pht.transpose();
    let s = h * pht + r;
    let mut out = p - kpht - kpht.transpose() + k * s * k.transpose();
    symmetrize(&mut out);
    out
}

/// Mirrors the mean of each off-diagonal pair, so that a covariance computed from one
/// side is exactly symmetric.
/// `P += Q` for a [`Eskf::process_noise`], which is zero outside the block of δv to δs.
fn add_process_noise(p: &mut Cov, q: &Cov) {
    const FIRST: usize = I::V;
    const LEN: usize = I::SCALE + 1 - I::V;
    let mut block = p.fixed_view_mut::<LEN, LEN>(FIRST, FIRST);
    block += q.fixed_view::<LEN, LEN>(FIRST, FIRST);
}

fn symmetrize(p: &mut Cov) {
    for i in 0..N {
        for j in 0..i {
            let m = 0.5 * (p[(i, j)] + p[(j, i)]);
            p[(i, j)] = m;
            p[(j, i)] = m;
        }
    }
}

/// `G P Gᵀ` for the reset Jacobian `G`, the identity but for its attitude block `g`.
fn reset_attitude(p: &mut Cov, g: &Matrix3<f64>) {
    let rows = g * p.fixed_rows::<3>(I::THETA);
    p.fixed_rows_mut::<3>(I::THETA).copy_from(&rows);
    let cols = p.fixed_columns::<3>(I::THETA) * g.transpose();
    p.fixed_columns_mut::<3>(I::THETA).copy_from(&cols);
}

/// The states only the actual covariance models (the design's rows and columns of them
/// stay zero): the source's correlated error and the receiver's.
const MODELLED_ONLY: [usize; 5] = [I::C, I::C + 1, I::GNSS, I::GNSS + 1, I::GNSS + 2];

/// The sizes of the covariances of earlier snapshots: before the source's mounting angle
/// (21), before the receiver's states (18) and before the source's correlated states
/// (16). What they lack starts at zero.
const OLD_SIZES: [usize; 3] = [21, 18, 16];

/// A covariance from its column-major values: 21x21, or the 18x18 or 16x16 of a snapshot
/// of an earlier build; finite.
fn covariance_from(values: &[f64]) -> Result<Cov, String> {
    let n = [N]
        .into_iter()
        .chain(OLD_SIZES)
        .find(|n| n * n == values.len());
    let (Some(n), true) = (n, values.iter().all(|v| v.is_finite())) else {
        return Err(format!(
            "{} values, expected {} finite",
            values.len(),
            N * N
        ));
    };
    let m = nalgebra::DMatrix::from_column_slice(n, n, values);
    let p = Cov::from_fn(|i, j| if i < n && j < n { m[(i, j)] } else { 0.0 });
    // what every step keeps: symmetric to rounding, positive definite, and no variance
    // beyond (1e7 m)² (the bound of any state, crate::sensors::LIMITS)
    let scale = p.diagonal().amax();
    if scale > 1e14 {
        return Err(format!("a variance of {scale:e}, beyond 1e14"));
    }
    if (p - p.transpose()).amax() > 1e-9 * scale.max(f64::MIN_POSITIVE) {
        return Err("not symmetric".into());
    }
    if !positive_definite(&p) {
        return Err("not positive definite".into());
    }
    Ok(p)
}

/// Whether `p` is positive definite over the states that are not held fixed. A state
/// with zero variance (the scale factor switched off) keeps a zero row and column
/// through every update, which a plain Cholesky factorization refuses.
fn positive_definite(p: &Cov) -> bool {
    if p.cholesky().is_some() {
        return true;
    }
    let (free, fixed): (Vec<usize>, Vec<usize>) = (0..N).partition(|&i| p[(i, i)] != 0.0);
    !fixed.is_empty()
        && fixed
            .iter()
            .all(|&i| (0..N).all(|j| p[(i, j)] == 0.0 && p[(j, i)] == 0.0))
        && nalgebra::DMatrix::from_fn(free.len(), free.len(), |r, c| p[(free[r], free[c])])
            .cholesky()
            .is_some()
}

#[cfg(test)]
pub(super) mod tests {
    use approx::assert_relative_eq;
    use nalgebra::{Matrix2, UnitQuaternion, Vector2};

    use super::*;

    fn filter() -> Eskf {
        filter_with_earth_rate(Eskf::earth_rate_enu(48.8f64.to_radians()))
    }

    /// The tests' filter (a car at 12 m/s, every state away from zero), turning with the
    /// Earth at `earth` (rad/s, ENU).
    pub(in crate::filter) fn filter_with_earth_rate(earth: Vector3<f64>) -> Eskf {
        let x = Nominal {
            p: Vector3::new(1.0, 2.0, 0.5),
            v: Vector3::new(12.0, -3.0, 0.2),
            q: UnitQuaternion::from_euler_angles(0.03, -0.02, 0.9),
            b_a: Vector3::new(0.02, -0.01, 0.03),
            b_w: Vector3::new(2e-4, -1e-4, 3e-4),
            s: 0.01,
            c: Vector2::new(0.02, -0.01),
            gnss: Vector3::new(0.005, -0.004, 0.01),
            m: 0.003,
        };
        let mut p = Cov::zeros();
        for (block, var) in [
            (I::P, 1e-2),
            (I::V, 1e-2),
            (I::THETA, 1e-6),
            (I::BA, 1e-6),
            (I::BW, 1e-10),
        ] {
            for k in 0..3 {
                p[(block + k, block + k)] = var;
            }
        }
        p[(I::SCALE, I::SCALE)] = 1e-4;
        let mut f = Eskf::new(x, p, ImuNoise::NAVIGATION, 9.81, earth, Gate::new(0.999));
        f.set_correlated_error(GaussMarkov {
            tau: Vector2::new(5.0, 2.0),
            var: Vector2::new(4e-4, 1e-4),
        });
        f
    }

    #[test]
    fn a_filter_levelled_again_keeps_its_heading_and_position_and_forgets_the_rest() {
        let mut f = filter();
        let before = f.clone();
        let level = Relevel {
            roll: 0.01,
            pitch: -0.04,
            tilt_var: 2e-6,
            speed: 7.0,
            speed_var: 0.01,
            gyro_bias_var: 3e-11,
        };
        f.relevel(&level);
        let (roll, pitch, yaw) = f.x.q.euler_angles();
        let (_, _, yaw0) = before.x.q.euler_angles();
        assert_relative_eq!(roll, 0.01, epsilon = 1e-12);
        assert_relative_eq!(pitch, -0.04, epsilon = 1e-12);
        assert_relative_eq!(yaw, yaw0, epsilon = 1e-12);
        assert_relative_eq!(f.x.v, f.x.q * Vector3::new(7.0, 0.0, 0.0), epsilon = 1e-12);
        assert_eq!(f.x.p, before.x.p);
        assert_eq!(f.x.b_w.xy(), Vector2::zeros());
        assert_eq!(f.x.b_w.z, before.x.b_w.z);
        for p in [f.design_covariance(), f.covariance()] {
            for (i, var) in [
                (I::THETA, 2e-6),
                (I::THETA + 1, 2e-6),
                (I::V, 0.01),
                (I::V + 1, 0.01),
                (I::BW, 3e-11),
                (I::BW + 1, 3e-11),
            ] {
                assert_eq!(p[(i, i)], var, "state {i}");
                for j in (0..N).filter(|&j| j != i) {
                    assert_eq!(p[(i, j)], 0.0, "{i} and {j} uncorrelated");
                }
            }
            // heading, vertical velocity and the rest as they were
            for i in [I::P, I::THETA + 2, I::V + 2, I::BW + 2, I::BA] {
                assert_eq!(p[(i, i)], before.covariance()[(i, i)], "state {i}");
            }
        }
    }

    #[test]
    fn a_filter_admits_the_earth_rate_it_took_out_in_a_frame_of_its_own() {
        let latitude = 0.8f64;
        let earth = Eskf::earth_rate_enu(latitude);
        let mut f = filter_with_earth_rate(earth);
        let before = f.clone();
        f.admit_frame_rate_error(100.0);
        let horizontal = 7.292_115e-5 * latitude.cos();
        let added = f.covariance() - before.covariance();
        for k in 0..3 {
            let i = I::THETA + k;
            assert_relative_eq!(
                added[(i, i)],
                (4.0 * horizontal * 100.0).powi(2),
                max_relative = 1e-12
            );
        }
        // the bias's growth is the horizontal plane seen from the body: twice the
        // horizontal rate along any level direction, nothing along the vertical
        let b = added.fixed_view::<3, 3>(I::BW, I::BW).into_owned();
        let r = *f.x.q.to_rotation_matrix().matrix();
        let (east, up) = (r.transpose() * Vector3::x(), r.transpose() * Vector3::z());
        assert_relative_eq!(
            (east.transpose() * b * east)[0],
            (2.0 * horizontal).powi(2),
            max_relative = 1e-9
        );
        assert!((up.transpose() * b * up)[0].abs() < 1e-24);
        assert_eq!(f.x, before.x, "no estimate moves");
        let mut rest = added;
        rest.fixed_view_mut::<3, 3>(I::THETA, I::THETA).fill(0.0);
        rest.fixed_view_mut::<3, 3>(I::BW, I::BW).fill(0.0);
        assert_eq!(rest.norm(), 0.0, "nothing else changed");
    }

    #[test]
    fn transition_matches_finite_differences() {
        let f = filter();
        let accel = Vector3::new(1.5, -2.0, 9.9);
        let gyro = Vector3::new(0.05, -0.03, 0.4);
        let dt = 0.01;
        let analytic = f.transition(&f.x, &accel, &gyro, dt);
        let base = f.propagate_nominal(&f.x, &accel, &gyro, dt);
        let eps = 1e-6;
        let mut worst: f64 = 0.0;
        for i in 0..N {
            let mut d = ErrorVec::zeros();
            d[i] = eps;
            let plus = f
                .propagate_nominal(&f.x.inject(&d), &accel, &gyro, dt)
                .difference(&base);
            d[i] = -eps;
            let minus = f
                .propagate_nominal(&f.x.inject(&d), &accel, &gyro, dt)
                .difference(&base);
            let col = (plus - minus) / (2.0 * eps);
            worst = worst.max((col - analytic.column(i)).abs().max());
        }
        // what is left: central-difference error and terms of third order in dt
        assert!(worst < 5e-9, "max |F - F_fd| = {worst}");
    }

    #[test]
    fn sparse_covariance_propagation_equals_the_dense_one() {
        let f = filter();
        let accel = Vector3::new(1.5, -2.0, 9.9);
        let gyro = Vector3::new(0.05, -0.03, 0.4);
        let t = f.transition_blocks(&f.x, &accel, &gyro, 0.01);
        let p = Cov::from_fn(|i, j| {
            if i == j {
                1.0 + i as f64
            } else {
                0.1 / (1.0 + (i + j) as f64)
            }
        });
        let dense = t.dense();
        let expected = dense * p * dense.transpose();
        let mut sparse = p;
        t.propagate(&mut sparse);
        assert!((sparse - expected).abs().max() < 1e-12);
        assert_eq!(sparse, sparse.transpose());
        // the portable body and the AVX2 one: the same operations, the same bits
        let mut portable = p;
        t.propagate_body(&mut portable);
        assert_eq!(portable, sparse);
    }

    #[test]
    fn at_rest_level_the_prediction_stays_put() {
        let x = Nominal::identity();
        let mut f = Eskf::new(
            x,
            Cov::identity() * 1e-4,
            ImuNoise::NAVIGATION,
            9.81,
            Vector3::zeros(),
            Gate::default(),
        );
        for _ in 0..1000 {
            f.predict(&Vector3::new(0.0, 0.0, 9.81), &Vector3::zeros(), 0.01);
        }
        assert!(f.x.p.norm() < 1e-9 && f.x.v.norm() < 1e-9);
        // and the covariance grew (the IMU noise)
        assert!(f.p[(I::P, I::P)] > 1e-4);
    }

    #[test]
    fn gnss_update_pulls_the_position_and_shrinks_its_covariance() {
        let mut f = filter();
        f.x.gnss = Vector3::zeros(); // as the design keeps it
        let before = f.p[(I::P, I::P)];
        let lever = Vector3::new(-0.4, 0.0, 0.95);
        let truth = f.x.p + Vector3::new(0.05, -0.03, 0.02);
        let z = truth + f.x.q * lever;
        let out = f.update(&Measurement::Gnss {
            z,
            cov: Matrix3::identity() * 1e-4,
            lever,
        });
        assert!(matches!(out, UpdateOutcome::Applied { .. }));
        assert!((f.x.p - truth).norm() < 0.01);
        assert!(f.p[(I::P, I::P)] < 0.1 * before);
        assert!(positive_definite(&f.p));
    }

    #[test]
    fn outliers_are_gated_and_counted_and_change_nothing() {
        let mut f = filter();
        let before = f.clone();
        let out = f.update(&Measurement::HorizontalVelocity {
            z: Vector2::new(100.0, 0.0),
            cov: Matrix2::identity() * 1e-4,
            vz_var: 1e-4,
        });
        assert!(matches!(out, UpdateOutcome::Gated { .. }));
        assert_eq!(f.x, before.x);
        assert_eq!(f.p, before.p);
        assert_eq!(f.rejections().gated.get("velocity"), Some(&1));
        assert_eq!(f.rejections().total(), 1);
    }

    #[test]
    fn a_scale_factor_held_fixed_leaves_the_other_updates_working() {
        let mut f = filter();
        for i in 0..N {
            f.p[(I::SCALE, i)] = 0.0;
            f.p[(i, I::SCALE)] = 0.0;
        }
        let lever = Vector3::new(-0.4, 0.0, 0.95);
        let z = f.x.p + Vector3::new(0.05, -0.03, 0.02) + f.x.q * lever;
        let cov = Matrix3::identity() * 1e-4;
        let out = f.update(&Measurement::Gnss { z, cov, lever });
        assert!(matches!(out, UpdateOutcome::Applied { .. }));
        let s = f.x.s;
        let body = measurement::body_velocity(&f.x);
        let v = f.update(&Measurement::BodyVelocity {
            z: Vector2::new(body.x + 0.02, body.y),
            cov: Matrix2::identity() * 1e-3,
            vz_var: body.z * body.z + 1e-3,
        });
        assert!(matches!(v, UpdateOutcome::Applied { .. }));
        assert_eq!(f.x.s, s, "a state with zero variance does not move");
        assert!(f.p.row(I::SCALE).iter().all(|v| *v == 0.0));
    }

    #[test]
    fn the_scale_factor_is_learned_from_a_scaled_velocity() {
        // the source reads 2 % fast while the velocity is known well (as with GNSS):
        // the filter puts the difference into s, not into v
        let mut f = filter();
        f.x.v = f.x.q * Vector3::new(12.0, 0.3, 0.0);
        f.x.s = 0.0;
        f.x.c = Vector2::zeros();
        f.p = Cov::identity() * 1e-10;
        f.p[(I::SCALE, I::SCALE)] = 0.02f64.powi(2);
        let truth = measurement::body_velocity(&f.x);
        let v = f.x.v;
        for _ in 0..50 {
            f.update(&Measurement::BodyVelocity {
                z: Vector2::new(1.02 * truth.x, truth.y),
                cov: Matrix2::identity() * 1e-2,
                vz_var: 1e-2,
            });
        }
        assert!((f.x.s - 0.02).abs() < 1e-3, "s = {}", f.x.s);
        assert!((f.x.v - v).norm() < 1e-3);
    }

    /// A small deterministic normal generator (splitmix64 and Box-Muller) for the
    /// Monte Carlo test below.
    struct Normal(u64);

    impl Normal {
        fn uniform(&mut self) -> f64 {
            self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
            let mut z = self.0;
            z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
            z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
            ((z ^ (z >> 31)) >> 11) as f64 / (1u64 << 53) as f64
        }

        fn sample(&mut self) -> f64 {
            let (u, v) = (self.uniform().max(1e-300), self.uniform());
            (-2.0 * u.ln()).sqrt() * (2.0 * std::f64::consts::PI * v).cos()
        }
    }

    #[test]
    fn the_actual_covariance_holds_a_correlated_source_error_that_the_design_does_not() {
        // a car at 10 m/s east, a perfect IMU, no GNSS; its velocity source errs by a
        // Gauss-Markov process (0.1 m/s, 2 s) plus 0.02 m/s white noise, and the design
        // takes all of it as white at 20 Hz. Over 200 runs the spread of the position
        // error is the actual covariance's, and several times the design's.
        let (runs, steps, dt) = (200, 100, 0.05);
        let gm = GaussMarkov {
            tau: Vector2::new(2.0, 2.0),
            var: Vector2::new(0.01, 0.01),
        };
        let white = 0.02f64.powi(2);
        let noise = ImuNoise {
            accel_white: 1e-6,
            gyro_white: 1e-9,
            accel_bias_walk: 1e-9,
            gyro_bias_walk: 1e-12,
        };
        let truth = Nominal {
            v: Vector3::new(10.0, 0.0, 0.0),
            ..Nominal::identity()
        };
        let p0 = crate::filter::Prior {
            position: Vector3::repeat(1e-4),
            velocity: Vector3::repeat(1e-4),
            attitude: Vector3::repeat(1e-10),
            accel_bias: Vector3::repeat(1e-12),
            gyro_bias: Vector3::repeat(1e-16),
            scale: 0.0,
            correlated: Vector2::zeros(),
            gnss: Vector3::zeros(),
            boresight: 0.0,
        }
        .covariance();
        let mut rng = Normal(7);
        let (mut sum, mut design, mut actual) =
            (Vector2::zeros(), Matrix2::zeros(), Matrix2::zeros());
        let mut sq = Vector2::zeros();
        for _ in 0..runs {
            let mut x = truth;
            x.p += Vector3::new(rng.sample(), rng.sample(), 0.0) * 1e-2;
            x.v += Vector3::new(rng.sample(), rng.sample(), 0.0) * 1e-2;
            let mut f = Eskf::new(x, p0, noise, 9.81, Vector3::zeros(), Gate::new(0.999_999));
            let mut c = Vector2::new(rng.sample(), rng.sample()) * gm.var.x.sqrt();
            let phi = (-dt / gm.tau.x).exp();
            let mut t = truth;
            for _ in 0..steps {
                f.predict(&Vector3::new(0.0, 0.0, 9.81), &Vector3::zeros(), dt);
                t.p += t.v * dt;
                for k in 0..2 {
                    c[k] = phi * c[k] + (gm.var[k] * (1.0 - phi * phi)).sqrt() * rng.sample();
                }
                let z = Vector2::new(10.0, 0.0)
                    + c
                    + Vector2::new(rng.sample(), rng.sample()) * white.sqrt();
                f.set_correlated_error(gm);
                f.update_velocity(
                    &Measurement::BodyVelocity {
                        z,
                        cov: Matrix2::identity() * (gm.var.x + white),
                        vz_var: 1e-4,
                    },
                    &(Matrix2::identity() * white),
                );
            }
            let e = (f.nominal().p - t.p).xy();
            sum += e;
            sq += e.component_mul(&e);
            design = f
                .design_covariance()
                .fixed_view::<2, 2>(I::P, I::P)
                .into_owned();
            actual = f.horizontal_position_covariance();
        }
        let n = runs as f64;
        let var = sq / n - (sum / n).component_mul(&(sum / n));
        for k in 0..2 {
            let ratio = var[k] / actual[(k, k)];
            // a sample variance of 200 draws is within 25 % of the truth at 3 sigma
            assert!(
                (0.75..1.3).contains(&ratio),
                "axis {k}: empirical / actual {ratio}"
            );
            assert!(
                var[k] > 4.0 * design[(k, k)],
                "axis {k}: the design's {} against {}",
                design[(k, k)],
                var[k]
            );
        }
    }

    #[test]
    fn fixes_with_a_correlated_error_leave_the_position_known_no_better_than_it() {
        // a minute of 10 Hz fixes of 1 cm, 40 % of whose variance wanders over 60 s:
        // averaged as white the design is sure of the position to a quarter of a fix;
        // the actual covariance keeps about the wandering part
        let mut f = filter();
        let var = 1e-4;
        let receiver = ReceiverError {
            tau: 60.0,
            var: Vector3::repeat(0.4 * var),
        };
        let lever = Vector3::new(-0.4, 0.0, 0.95);
        let gravity = -f.gravity;
        for _ in 0..600 {
            let accel = f.x.q.inverse() * gravity;
            for _ in 0..10 {
                f.predict(&accel, &Vector3::zeros(), 0.01);
            }
            let z = measurement::fix(&f.x, &lever);
            f.set_receiver_error(receiver);
            f.update_gnss(
                &Measurement::Gnss {
                    z,
                    cov: Matrix3::identity() * var,
                    lever,
                },
                &(Matrix3::identity() * 0.6 * var),
            );
        }
        let design = f.design_covariance()[(I::P, I::P)];
        let actual = f.covariance()[(I::P, I::P)];
        assert!(design < 0.1 * var, "design {design}");
        assert!(
            actual > 0.25 * var && actual < 0.5 * var,
            "actual {actual} against the wandering part's {}",
            0.4 * var
        );
    }

    #[test]
    fn the_actual_covariance_is_the_designs_until_an_error_model_differs() {
        let mut f = filter();
        f.correlated = GaussMarkov::WHITE;
        f.actual = None;
        let body = measurement::body_velocity(&f.x);
        let m = Measurement::BodyVelocity {
            z: Vector2::new(body.x + 0.01, body.y),
            cov: Matrix2::identity() * 1e-2,
            vz_var: 1e-2,
        };
        f.set_correlated_error(GaussMarkov::WHITE);
        f.update_velocity(&m, &(Matrix2::identity() * 1e-2));
        assert!(f.actual.is_none());
        assert_eq!(f.covariance(), f.design_covariance());
        // a calibrated white part smaller than the sigma: the actual covariance splits
        // off, the mean is the design's alike
        let mut g = f.clone();
        f.update(&m);
        g.update_velocity(&m, &(Matrix2::identity() * 1e-3));
        assert_eq!(f.nominal(), g.nominal());
        assert_eq!(f.design_covariance(), g.design_covariance());
        assert!(g.covariance()[(I::V, I::V)] < g.design_covariance()[(I::V, I::V)]);
        // and it survives a snapshot
        let mut h = filter();
        h.load(&g.save()).expect("load");
        assert_eq!(h.covariance(), g.covariance());
        assert_eq!(h.design_covariance(), g.design_covariance());
    }

    #[test]
    fn snapshots_of_earlier_builds_still_load() {
        let f = filter();
        let full = *f.design_covariance();
        // the 16x16, 18x18 and 21x21 covariances of the builds before the correlated
        // states, the receiver's and the mounting angle: the upper-left block
        for old in OLD_SIZES {
            let mut st = f.save();
            st.actual = None;
            st.p = (0..old)
                .flat_map(|c| (0..old).map(move |r| (r, c)))
                .map(|(r, c)| full[(r, c)])
                .collect();
            let mut g = filter();
            g.load(&st).expect("an earlier snapshot");
            for r in 0..N {
                for c in 0..N {
                    let want = if r < old
                        && c < old
                        && !MODELLED_ONLY.contains(&r)
                        && !MODELLED_ONLY.contains(&c)
                    {
                        full[(r, c)]
                    } else {
                        0.0
                    };
                    assert_eq!(g.design_covariance()[(r, c)], want, "{old}: ({r}, {c})");
                }
            }
            st.p.pop();
            assert!(g.load(&st).is_err(), "any other size is refused");
        }
    }

    #[test]
    fn zero_velocity_update_stops_the_filter() {
        let mut f = filter();
        f.x.v = Vector3::new(0.05, -0.02, 0.01);
        f.update(&Measurement::ZeroVelocity {
            var: 1e-6,
            moved: Vector3::zeros(),
        });
        assert!(f.x.v.norm() < 0.01);
        // the wheels stood a moment ago, the IMU has sensed a move-off since
        let mut f = filter();
        f.x.v = Vector3::new(0.05, -0.02, 0.01);
        let moved = Vector3::new(0.3, 0.2, 0.0);
        f.update(&Measurement::ZeroVelocity { var: 1e-6, moved });
        assert!((f.x.v - moved).norm() < 0.01, "{}", f.x.v);
    }

    #[test]
    fn measured_noise_beyond_the_grade_is_process_noise_rotated_into_enu() {
        let mut f = filter();
        let dt = 0.01;
        let base = f.process_noise(dt);
        // below the grade's figures: nothing changes
        f.set_measured_noise(&Vector3::repeat(1e-9), &Vector3::repeat(1e-12));
        assert_eq!(f.process_noise(dt), base);
        // 0.01 m/s²/√Hz along the body's x only, 1e-4 rad/s/√Hz on its yaw axis
        let (a, g) = (Vector3::new(0.01, 0.0, 0.0), Vector3::new(0.0, 0.0, 1e-4));
        f.set_measured_noise(&a, &g);
        let q = f.process_noise(dt);
        // what `add_process_noise` relies on: nothing outside the block of δv to δs
        let mut outside = q;
        outside
            .fixed_view_mut::<{ I::SCALE + 1 - I::V }, { I::SCALE + 1 - I::V }>(I::V, I::V)
            .fill(0.0);
        assert_eq!(outside, Cov::zeros());
        let extra = q - base;
        let r = f.nominal().q.to_rotation_matrix().into_inner();
        let n = f.noise;
        let qa = (0.01f64.powi(2) - n.accel_white.powi(2)) * dt;
        let want = r * Matrix3::from_diagonal(&Vector3::new(qa, 0.0, 0.0)) * r.transpose();
        for i in 0..3 {
            for j in 0..3 {
                assert!(
                    (extra[(I::V + i, I::V + j)] - want[(i, j)]).abs() < 1e-18,
                    "V {i} {j}"
                );
            }
        }
        let qg = (1e-8 - n.gyro_white.powi(2)) * dt;
        assert!((extra[(I::THETA + 2, I::THETA + 2)] - qg).abs() < 1e-20);
        assert_eq!(extra[(I::THETA, I::THETA)], 0.0);
        assert_eq!(q, q.transpose(), "symmetric");
    }
}
