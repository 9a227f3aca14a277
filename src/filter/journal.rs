//! A filter's journal: its start and everything it was told since, to tell it again to
//! the same filter in another frame.
//!
//! A car that moves before its first fix (out of a parking garage) has no heading and no
//! position, but its IMU and its velocity source already level it and separate tilt from
//! accelerometer bias in every turn. The session runs a filter in a frame of its own
//! heading then; when GNSS gives the heading, the journal is told again from its start
//! turned into the true frame (`Session`, `docs/filter.md`). Without the Earth's rotation
//! the turned replay is the first filter turned (a unit test checks it); with it, the
//! replay compensates the Earth's rate in the right frame, which the first filter could
//! not (up to 1e-4 rad/s of the navigation-grade gyro's 1e-6).
//!
//! The operations are kept as numbers, an op code and its arguments, as they are
//! snapshotted: about 14 kB per second of IMU at 100 Hz and velocities at 50 Hz (the
//! session keeps 120 s at most: 1.6 MB). Only what needs no frame is journaled; an
//! operation in the navigation frame (a fix, a reset to one) ends the journal.

use std::sync::Arc;

use nalgebra::{Matrix2, Vector2, Vector3};

use super::eskf::{Eskf, GaussMarkov};
use super::measurement::Measurement;

const PREDICT: f64 = 1.0;
const UPDATE: f64 = 2.0;
const UPDATE_VELOCITY: f64 = 3.0;
const CORRELATED: f64 = 4.0;
const FORGET_CORRELATED: f64 = 5.0;
const MEASURED_NOISE: f64 = 6.0;
const RESET_SCALE: f64 = 7.0;
const RESET_BORESIGHT: f64 = 8.0;

const HORIZONTAL: f64 = 1.0;
const BODY: f64 = 2.0;
const ZERO_VELOCITY: f64 = 3.0;

/// One journaled operation.
#[derive(Debug, Clone)]
pub(super) enum Op {
    Predict {
        accel: Vector3<f64>,
        gyro: Vector3<f64>,
        dt: f64,
    },
    Update(Measurement),
    UpdateVelocity(Measurement, Matrix2<f64>),
    Correlated(GaussMarkov),
    ForgetCorrelated,
    MeasuredNoise(Vector3<f64>, Vector3<f64>),
    ResetScale(f64, f64),
    ResetBoresight(f64, f64),
}

/// Numbers a journal's tail holds before they are frozen into a shared chunk (32 kB).
const CHUNK: usize = 4096;

/// A filter's start (a fresh filter at `t0`) and the operations since, encoded.
///
/// Cloned with the filter before every batch (the session's rollback mark): the
/// operations are frozen in shared chunks, each ending with a whole operation, and only
/// the tail is copied, not up to 1.6 MB.
#[derive(Debug, Clone)]
pub struct Journal {
    t0: f64,
    start: Box<Eskf>,
    frozen: Vec<Arc<[f64]>>,
    frozen_len: usize,
    tail: Vec<f64>,
}

/// What a snapshot keeps of a journal.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct JournalState {
    /// When it started (s).
    pub t0: f64,
    /// The filter it started from.
    pub start: Box<super::EskfState>,
    /// The operations, encoded.
    #[serde(with = "crate::packed::f64s")]
    pub ops: Vec<f64>,
}

fn push_measurement(out: &mut Vec<f64>, m: &Measurement) -> bool {
    match m {
        Measurement::HorizontalVelocity { z, cov, vz_var }
        | Measurement::BodyVelocity { z, cov, vz_var } => {
            let tag = if matches!(m, Measurement::BodyVelocity { .. }) {
                BODY
            } else {
                HORIZONTAL
            };
            out.push(tag);
            out.extend_from_slice(z.as_slice());
            out.extend_from_slice(cov.as_slice());
            out.push(*vz_var);
            true
        }
        Measurement::ZeroVelocity { var, moved } => {
            out.extend_from_slice(&[ZERO_VELOCITY, *var]);
            out.extend_from_slice(moved.as_slice());
            true
        }
        Measurement::Gnss { .. } => false,
    }
}

/// Reads operations back, each checked for its length.
struct Reader<'a> {
    ops: &'a [f64],
    at: usize,
}

impl Reader<'_> {
    fn take<const K: usize>(&mut self) -> Result<[f64; K], String> {
        let s = self
            .ops
            .get(self.at..self.at + K)
            .ok_or_else(|| format!("journal: an operation cut short at {}", self.at))?;
        self.at += K;
        let mut out = [0.0; K];
        out.copy_from_slice(s);
        Ok(out)
    }

    fn v3(&mut self) -> Result<Vector3<f64>, String> {
        Ok(Vector3::from(self.take::<3>()?))
    }

    fn measurement(&mut self) -> Result<Measurement, String> {
        let [tag] = self.take::<1>()?;
        if tag == HORIZONTAL || tag == BODY {
            let [zx, zy, c0, c1, c2, c3, vz_var] = self.take::<7>()?;
            let z = Vector2::new(zx, zy);
            let cov = Matrix2::from_column_slice(&[c0, c1, c2, c3]);
            Ok(if tag == BODY {
                Measurement::BodyVelocity { z, cov, vz_var }
            } else {
                Measurement::HorizontalVelocity { z, cov, vz_var }
            })
        } else if tag == ZERO_VELOCITY {
            let [var] = self.take::<1>()?;
            Ok(Measurement::ZeroVelocity {
                var,
                moved: self.v3()?,
            })
        } else {
            Err(format!("journal: no measurement {tag}"))
        }
    }

    fn next(&mut self) -> Option<Result<Op, String>> {
        if self.at >= self.ops.len() {
            return None;
        }
        Some(self.op())
    }

    fn op(&mut self) -> Result<Op, String> {
        let [code] = self.take::<1>()?;
        let op = match code {
            PREDICT => {
                let (accel, gyro) = (self.v3()?, self.v3()?);
                let [dt] = self.take::<1>()?;
                Op::Predict { accel, gyro, dt }
            }
            UPDATE => Op::Update(self.measurement()?),
            UPDATE_VELOCITY => {
                let m = self.measurement()?;
                Op::UpdateVelocity(m, Matrix2::from_column_slice(&self.take::<4>()?))
            }
            CORRELATED => {
                let [tx, ty, vx, vy] = self.take::<4>()?;
                Op::Correlated(GaussMarkov {
                    tau: Vector2::new(tx, ty),
                    var: Vector2::new(vx, vy),
                })
            }
            FORGET_CORRELATED => Op::ForgetCorrelated,
            MEASURED_NOISE => Op::MeasuredNoise(self.v3()?, self.v3()?),
            RESET_SCALE => {
                let [s, var] = self.take::<2>()?;
                Op::ResetScale(s, var)
            }
            RESET_BORESIGHT => {
                let [m, var] = self.take::<2>()?;
                Op::ResetBoresight(m, var)
            }
            other => return Err(format!("journal: no operation {other}")),
        };
        Ok(op)
    }
}

impl Journal {
    /// A journal from `start` (a filter with none), at time `t0`.
    pub(super) fn new(t0: f64, start: Eskf) -> Journal {
        Journal {
            t0,
            start: Box::new(start),
            frozen: Vec::new(),
            frozen_len: 0,
            tail: Vec::new(),
        }
    }

    /// The operations' chunks in order (each ends with a whole operation).
    fn chunks(&self) -> impl Iterator<Item = &[f64]> {
        self.frozen
            .iter()
            .map(|c| &c[..])
            .chain(std::iter::once(&self.tail[..]))
    }

    /// Freezes the tail into a shared chunk once it is long enough (between operations).
    fn freeze_full_tail(&mut self) {
        if self.tail.len() >= CHUNK {
            let chunk: Arc<[f64]> = Arc::from(std::mem::take(&mut self.tail));
            self.frozen_len += chunk.len();
            self.frozen.push(chunk);
        }
    }

    /// When it started (s).
    pub fn t0(&self) -> f64 {
        self.t0
    }

    /// The filter it started from.
    pub fn start(&self) -> &Eskf {
        &self.start
    }

    /// Numbers it holds: its size in memory is eight bytes each.
    pub fn len(&self) -> usize {
        self.frozen_len + self.tail.len()
    }

    /// Whether nothing was journaled yet.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Journals `op`; false where it has no frame-free form (the journal ends).
    pub(super) fn record(&mut self, op: &Op) -> bool {
        let out = &mut self.tail;
        let mark = out.len();
        let ok = match op {
            Op::Predict { accel, gyro, dt } => {
                out.push(PREDICT);
                out.extend_from_slice(accel.as_slice());
                out.extend_from_slice(gyro.as_slice());
                out.push(*dt);
                true
            }
            Op::Update(m) => {
                out.push(UPDATE);
                push_measurement(out, m)
            }
            Op::UpdateVelocity(m, white) => {
                out.push(UPDATE_VELOCITY);
                let ok = push_measurement(out, m);
                out.extend_from_slice(white.as_slice());
                ok
            }
            Op::Correlated(g) => {
                out.push(CORRELATED);
                out.extend_from_slice(g.tau.as_slice());
                out.extend_from_slice(g.var.as_slice());
                true
            }
            Op::ForgetCorrelated => {
                out.push(FORGET_CORRELATED);
                true
            }
            Op::MeasuredNoise(a, g) => {
                out.push(MEASURED_NOISE);
                out.extend_from_slice(a.as_slice());
                out.extend_from_slice(g.as_slice());
                true
            }
            Op::ResetScale(s, var) => {
                out.extend_from_slice(&[RESET_SCALE, *s, *var]);
                true
            }
            Op::ResetBoresight(m, var) => {
                out.extend_from_slice(&[RESET_BORESIGHT, *m, *var]);
                true
            }
        };
        if ok {
            self.freeze_full_tail();
        } else {
            out.truncate(mark);
        }
        ok
    }

    /// The start, changed by `turn` (into another frame), told every operation again:
    /// the filter this journal's would be had it started so. An operation the journal
    /// cannot read is an error (a snapshot's journal that was not written by one).
    pub fn replay(&self, turn: impl FnOnce(&mut Eskf)) -> Result<Eskf, String> {
        let mut f = (*self.start).clone();
        let before = f.nominal().q;
        turn(&mut f);
        // the rotation from the journal's frame into the replay's
        let turned = f.nominal().q * before.inverse();
        for chunk in self.chunks() {
            let mut ops = Reader { ops: chunk, at: 0 };
            while let Some(op) = ops.next() {
                Self::tell(&mut f, op?, &turned);
            }
        }
        Ok(f)
    }

    /// One operation told to `f`, in the frame `turned` from the journal's.
    fn tell(f: &mut Eskf, op: Op, turned: &nalgebra::UnitQuaternion<f64>) {
        match op {
            Op::Predict { accel, gyro, dt } => f.predict(&accel, &gyro, dt),
            Op::Update(m) => {
                f.update(&turn_measurement(m, turned));
            }
            Op::UpdateVelocity(m, white) => {
                f.update_velocity(&turn_measurement(m, turned), &white);
            }
            Op::Correlated(g) => f.set_correlated_error(g),
            Op::ForgetCorrelated => f.forget_correlated_error(),
            Op::MeasuredNoise(a, g) => f.set_measured_noise(&a, &g),
            Op::ResetScale(s, var) => f.reset_scale(s, var),
            Op::ResetBoresight(m, var) => f.reset_boresight(m, var),
        }
    }

    /// Checks that every operation reads (a journal from a snapshot).
    pub fn check(ops: &[f64]) -> Result<(), String> {
        if let Some(bad) = ops.iter().find(|x| !x.is_finite()) {
            return Err(format!("journal: {bad} is not a finite number"));
        }
        let mut r = Reader { ops, at: 0 };
        while let Some(op) = r.next() {
            op?;
        }
        Ok(())
    }

    /// What a snapshot keeps.
    pub fn save(&self) -> JournalState {
        JournalState {
            t0: self.t0,
            start: Box::new(self.start.save()),
            ops: self.chunks().flatten().copied().collect(),
        }
    }

    /// A journal from a snapshot, its start loaded into a copy of `like` (a filter of the
    /// session's configuration).
    pub fn load(s: &JournalState, like: &Eskf) -> Result<Journal, String> {
        if !s.t0.is_finite() {
            return Err("journal: t0 is not a finite number".into());
        }
        Journal::check(&s.ops)?;
        if s.start.journal.is_some() {
            return Err("journal: its start keeps a journal".into());
        }
        let mut start = like.without_journal();
        start
            .load(&s.start)
            .map_err(|e| format!("journal start: {e}"))?;
        let mut journal = Journal::new(s.t0, start);
        journal.tail = s.ops.clone();
        journal.freeze_full_tail();
        Ok(journal)
    }
}

/// A measurement in the navigation frame turned by `turned` (the rotation from the
/// journal's frame to the replay's): only the zero-velocity update's ENU velocity has
/// a frame; the velocities are the car's own.
fn turn_measurement(m: Measurement, turned: &nalgebra::UnitQuaternion<f64>) -> Measurement {
    match m {
        Measurement::ZeroVelocity { var, moved } => Measurement::ZeroVelocity {
            var,
            moved: turned * moved,
        },
        other => other,
    }
}

#[cfg(test)]
mod tests {
    use nalgebra::Matrix3;

    use super::*;

    /// The filter tests' filter, its states of the actual covariance only at zero as a
    /// session's are (through a snapshot, which puts them there).
    fn filter(earth: Vector3<f64>) -> Eskf {
        let mut f = crate::filter::eskf::tests::filter_with_earth_rate(earth);
        let state = f.save();
        f.load(&state).expect("its own snapshot");
        f
    }

    /// A journal ends once it holds its most numbers, however little sample time that
    /// took: its memory is bounded whatever the samples' spacing.
    #[test]
    fn a_journal_ends_at_its_most_numbers() {
        let mut f = filter(Vector3::zeros());
        f.keep_journal(0.0);
        let (accel, gyro) = (Vector3::new(0.0, 0.0, 9.81), Vector3::zeros());
        // eight numbers a prediction
        let steps = crate::filter::eskf::MAX_JOURNAL_NUMBERS / 8;
        for _ in 0..steps - 1 {
            f.predict(&accel, &gyro, 1e-6);
        }
        assert!(f.journal().is_some(), "under its most");
        for _ in 0..2 {
            f.predict(&accel, &gyro, 1e-6);
        }
        assert!(f.journal().is_none(), "ended past its most");
    }

    /// Five seconds of every operation a journal keeps.
    fn drive(f: &mut Eskf) {
        for k in 0..500 {
            let t = f64::from(k) * 0.01;
            let accel = Vector3::new(0.3 * t.sin(), 0.2, 9.81);
            let gyro = Vector3::new(1e-3, -2e-3, 0.05 * (0.5 * t).cos());
            f.set_measured_noise(&Vector3::repeat(1e-3 * (1.0 + f64::from(k / 100))), &gyro);
            f.predict(&accel, &gyro, 0.01);
            if k % 2 == 0 {
                f.set_correlated_error(GaussMarkov {
                    tau: Vector2::new(5.0, 2.0),
                    var: Vector2::new(1e-3, 4e-4),
                });
                let m = if k % 4 == 0 {
                    Measurement::BodyVelocity {
                        z: Vector2::new(12.3, -0.1),
                        cov: Matrix2::new(0.01, 0.001, 0.001, 0.02),
                        vz_var: 0.01,
                    }
                } else {
                    Measurement::HorizontalVelocity {
                        z: Vector2::new(12.2, -0.05),
                        cov: Matrix2::identity() * 0.01,
                        vz_var: 0.01,
                    }
                };
                f.update_velocity(&m, &(Matrix2::identity() * 0.004));
            }
            if k == 250 {
                f.update(&Measurement::ZeroVelocity {
                    var: 100.0,
                    moved: Vector3::new(0.1, 0.2, 0.0),
                });
                f.reset_scale(0.01, 1e-4);
                f.reset_boresight(0.002, 1e-6);
                f.forget_correlated_error();
            }
        }
    }

    fn journaled(earth: Vector3<f64>) -> Eskf {
        let mut f = filter(earth);
        f.keep_journal(0.0);
        drive(&mut f);
        f
    }

    #[test]
    fn told_again_unturned_a_journal_gives_the_same_bits() {
        let f = journaled(Eskf::earth_rate_enu(0.8));
        let j = f.journal().expect("a journal");
        assert!(!j.is_empty());
        // longer than a chunk: a copy shares the frozen chunks and copies the tail only
        assert!(j.frozen.len() >= 2 && j.len() == j.frozen_len + j.tail.len());
        let copy = j.clone();
        assert!(
            copy.frozen
                .iter()
                .zip(&j.frozen)
                .all(|(a, b)| Arc::ptr_eq(a, b))
        );
        let again = j.replay(|_| {}).expect("replayed");
        assert_eq!(again.nominal(), f.nominal());
        assert_eq!(again.covariance(), f.covariance());
        assert_eq!(again.design_covariance(), f.design_covariance());
        assert!(again.journal().is_none(), "a replay keeps no journal");
    }

    #[test]
    fn without_the_earths_rate_a_turned_journal_is_the_filter_turned() {
        let f = journaled(Vector3::zeros());
        let (psi, shift) = (1.1, Vector3::new(5.0, -3.0, 1.0));
        let replayed = f
            .journal()
            .expect("a journal")
            .replay(|g| g.turn(psi, shift))
            .expect("replayed");
        let mut turned = f.clone();
        turned.turn(psi, shift);
        let (a, b) = (replayed.nominal(), turned.nominal());
        assert!((a.p - b.p).norm() < 1e-9, "{} vs {}", a.p, b.p);
        assert!((a.v - b.v).norm() < 1e-10, "{} vs {}", a.v, b.v);
        assert!(a.q.angle_to(&b.q) < 1e-12);
        assert!((a.b_a - b.b_a).norm() < 1e-12 && (a.b_w - b.b_w).norm() < 1e-14);
        let (pa, pb) = (replayed.covariance(), turned.covariance());
        for i in 0..pa.nrows() {
            for j in 0..pa.ncols() {
                let scale = (pb[(i, i)] * pb[(j, j)]).sqrt().max(1e-30);
                assert!(
                    (pa[(i, j)] - pb[(i, j)]).abs() < 1e-9 * scale,
                    "P[{i},{j}] {} vs {}",
                    pa[(i, j)],
                    pb[(i, j)]
                );
            }
        }
        // the turn moved it: the check is not of two unturned filters
        assert!((b.p - f.nominal().p).norm() > 1.0);
    }

    #[test]
    fn an_operation_in_the_navigation_frame_ends_the_journal() {
        let mut f = journaled(Vector3::zeros());
        f.update_gnss(
            &Measurement::Gnss {
                z: f.nominal().p,
                cov: Matrix3::identity() * 1e-4,
                lever: Vector3::zeros(),
            },
            &(Matrix3::identity() * 1e-4),
        );
        assert!(f.journal().is_none());
    }

    #[test]
    fn a_journal_survives_a_snapshot() {
        let f = journaled(Eskf::earth_rate_enu(0.8));
        let mut g = filter(Eskf::earth_rate_enu(0.8));
        g.load(&f.save()).expect("loaded");
        let (a, b) = (
            f.journal()
                .expect("journal")
                .replay(|_| {})
                .expect("replayed"),
            g.journal()
                .expect("journal")
                .replay(|_| {})
                .expect("replayed"),
        );
        assert_eq!(a.nominal(), b.nominal());
        assert_eq!(a.covariance(), b.covariance());
        assert_eq!(f.journal().map(Journal::t0), g.journal().map(Journal::t0));
    }

    #[test]
    fn a_journal_that_does_not_read_is_refused() {
        for (ops, why) in [
            (vec![9.0], "no operation"),
            (vec![PREDICT, 0.0, 0.0], "cut short"),
            (vec![UPDATE, 7.0], "no measurement"),
            (vec![FORGET_CORRELATED, f64::NAN], "finite"),
        ] {
            let e = Journal::check(&ops).expect_err(why);
            assert!(e.contains(why), "{e}");
        }
        let mut state = journaled(Vector3::zeros()).save();
        let journal = state.journal.as_mut().expect("journal");
        journal.start.journal = Some(journal.clone());
        let mut g = filter(Vector3::zeros());
        let e = g.load(&state).expect_err("a start with a journal");
        assert!(e.contains("its start keeps a journal"), "{e}");
    }
}
