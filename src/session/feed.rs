//! Feeding a session from a stream of batches: validation (a batch is applied whole or
//! not at all), the one order in which samples are applied
//! ([`crate::sensors::in_order`]), a bounded reorder window, and the poses a batch
//! yields. The server and `driftless eval` both feed sessions through it.

use serde::{Deserialize, Serialize};

use super::{Pose, Session};
use crate::sensors::{Sample, in_order};

/// Why a batch was refused; the session is unchanged.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{field}: {reason}")]
pub struct BatchError {
    /// The field at fault, e.g. `samples.imu[3].accel.x`.
    pub field: String,
    /// What is wrong.
    pub reason: String,
    /// A short label for counters: `not_finite`, `invalid`, `late`, `too_many`.
    pub kind: &'static str,
}

/// Limits of a feed.
#[derive(Debug, Clone, Copy)]
pub struct FeedLimits {
    /// Samples may arrive up to this late (s) and are still applied in order; they are
    /// held back this long.
    pub reorder_window: f64,
    /// Most samples held back at once.
    pub max_pending: usize,
    /// Most samples in one batch.
    pub max_batch: usize,
    /// Poses per second in the answers; 0: one per batch.
    pub output_rate_hz: f64,
    /// A sample more than this (s) ahead of the session's clock (its newest sample, or
    /// the batch's oldest for a session that has none) is refused: a clock that jumped
    /// would otherwise refuse every later sample of the vehicle as late.
    pub max_time_jump: f64,
}

impl Default for FeedLimits {
    fn default() -> Self {
        FeedLimits {
            reorder_window: 0.0,
            max_pending: 20_000,
            max_batch: 10_000,
            output_rate_hz: 0.0,
            max_time_jump: MAX_TIME_JUMP_S,
        }
    }
}

impl FeedLimits {
    /// Refuses a batch of more than `max_batch` samples (a transport asks before it
    /// converts a batch's samples).
    pub fn check_batch_size(&self, samples: usize) -> Result<(), BatchError> {
        if samples > self.max_batch {
            return Err(BatchError {
                field: "samples".into(),
                reason: format!("{samples} samples, at most {} per batch", self.max_batch),
                kind: "too_many",
            });
        }
        Ok(())
    }
}

/// The default of [`FeedLimits::max_time_jump`] (s): longer than any gap of a live
/// stream (a 10 Hz GNSS receiver, a CAN bus that pauses), short enough that a jumped
/// clock is caught at its first sample.
pub const MAX_TIME_JUMP_S: f64 = 10.0;

/// `a` applies before `b`.
fn before(a: (f64, u8), b: (f64, u8)) -> bool {
    a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)).is_lt()
}

/// A session's input side: what is held back, what was applied last.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct Feed {
    pending: Vec<Sample>,
    last_applied: Option<(f64, u8)>,
    newest: Option<f64>,
    last_output: Option<f64>,
    /// Each stream's last applied sample time, by [`Sample::key`]'s rank (onboard,
    /// external, GNSS, IMU): the spacing a next one keeps from it.
    #[serde(default)]
    last_of: [Option<f64>; 4],
}

impl Feed {
    /// Checks a batch against the feed without changing anything.
    pub fn check(&self, batch: &[(usize, Sample)], limits: &FeedLimits) -> Result<(), BatchError> {
        limits.check_batch_size(batch.len())?;
        // the session's clock: its newest sample, else the batch's oldest; the batch may
        // advance it, in steps of at most the limit
        let mut times: Vec<(f64, usize)> = batch
            .iter()
            .enumerate()
            .filter(|(_, (_, s))| s.problem().is_none())
            .map(|(k, (_, s))| (s.t(), k))
            .collect();
        times.sort_by(|a, b| a.0.total_cmp(&b.0));
        // what stays held back once the batch is in: the batch's newest sample releases
        // what is older than it by the reorder window, its own samples included
        let newest = match (self.newest, times.last()) {
            (Some(n), Some(t)) => Some(n.max(t.0)),
            (n, t) => n.or(t.map(|t| t.0)),
        };
        let held = newest.map_or(0, |n| {
            let cut = n - limits.reorder_window;
            let released = self.pending.partition_point(|s| s.t() <= cut);
            self.pending.len() - released + times.iter().filter(|t| t.0 > cut).count()
        });
        if held > limits.max_pending {
            return Err(BatchError {
                field: "samples".into(),
                reason: format!(
                    "{held} samples would be held back, at most {}",
                    limits.max_pending
                ),
                kind: "too_many",
            });
        }
        // what the batch's samples are not to be far behind: the last sample applied, or
        // while all are held back, the oldest of them (the first to be applied)
        let applied = match (self.last_applied, self.pending.first()) {
            (Some(l), _) => Some((l.0, "the last applied sample")),
            (None, Some(p)) => Some((p.t(), "the oldest sample held back")),
            (None, None) => None,
        };
        let mut clock = self.newest.or(times.first().map(|t| t.0));
        let mut jumped = None;
        for &(t, k) in &times {
            if let Some(c) = clock {
                if t - c > limits.max_time_jump {
                    jumped = Some((k, c));
                    break;
                }
                clock = Some(c.max(t));
            }
        }
        for (k, (i, s)) in batch.iter().enumerate() {
            // made only for an error: this loop runs over every sample of every batch
            let name = || format!("samples.{}[{i}]", s.stream());
            if let Some((field, reason)) = s.problem() {
                return Err(BatchError {
                    field: format!("{}.{field}", name()),
                    reason: reason.into(),
                    kind: if reason.starts_with("not a finite") {
                        "not_finite"
                    } else {
                        "invalid"
                    },
                });
            }
            if let Some((bad, clock)) = jumped
                && bad == k
            {
                return Err(BatchError {
                    field: format!("{}.t", name()),
                    reason: format!(
                        "{} s is {:.3} s ahead of the session's clock ({clock} s), more than \
                         max_time_jump_s ({} s): a clock that restarted or jumped needs a \
                         reset, or an open with fresh",
                        s.t(),
                        s.t() - clock,
                        limits.max_time_jump
                    ),
                    kind: "time_jump",
                });
            }
            if let Some((last, what)) = applied
                && s.t() <= last
                && last - s.t() > limits.max_time_jump
            {
                return Err(BatchError {
                    field: format!("{}.t", name()),
                    reason: format!(
                        "{} s is {:.3} s before {what} ({last} s), more than \
                         max_time_jump_s ({} s): a clock that went back needs a reset, or an \
                         open with fresh",
                        s.t(),
                        last - s.t(),
                        limits.max_time_jump
                    ),
                    kind: "late",
                });
            }
        }
        // every sample is a valid one now
        self.check_spacing(batch)
    }

    /// Each stream's new samples keep [`Sample::min_interval`] from the stream's others:
    /// in the batch, held back, or applied last (of a batch whose samples are each valid). Samples the feed already has, and a
    /// batch's exact copies of its own samples, are left to be dropped as duplicates.
    fn check_spacing(&self, batch: &[(usize, Sample)]) -> Result<(), BatchError> {
        if self.pending.is_empty() && self.spaced_in_order(batch) {
            return Ok(());
        }
        let mut by_stream: [Vec<(usize, Sample)>; 4] = Default::default();
        for (i, s) in batch {
            if !self.has(s) {
                by_stream[usize::from(s.key().1)].push((*i, *s));
            }
        }
        let too_close = |i: usize, s: &Sample, gap: f64| BatchError {
            field: format!("samples.{}[{i}].t", s.stream()),
            reason: format!(
                "{gap:.6} s from another {} sample, closer than {} s: no sensor's rate",
                s.stream(),
                s.min_interval()
            ),
            kind: "too_dense",
        };
        for (rank, mine) in by_stream.iter_mut().enumerate() {
            mine.sort_by(|a, b| a.1.t().total_cmp(&b.1.t()));
            mine.dedup_by(|b, a| a.1 == b.1);
            for w in mine.windows(2) {
                let ((_, a), (i, b)) = (w[0], w[1]);
                if b.t() - a.t() < b.min_interval() {
                    return Err(too_close(i, &b, b.t() - a.t()));
                }
            }
            for &(i, s) in mine.iter() {
                let min = s.min_interval();
                if let Some(last) = self.last_of[rank]
                    && (s.t() - last).abs() < min
                {
                    return Err(too_close(i, &s, (s.t() - last).abs()));
                }
                // held back in key order: the stream's within reach, found by bisection
                let from = self.pending.partition_point(|p| p.t() <= s.t() - min);
                let near = self.pending[from..]
                    .iter()
                    .take_while(|p| p.t() < s.t() + min)
                    .find(|p| usize::from(p.key().1) == rank && **p != s);
                if let Some(p) = near {
                    return Err(too_close(i, &s, (s.t() - p.t()).abs()));
                }
            }
        }
        Ok(())
    }

    /// The usual batch, with nothing held back: each stream's new samples in time order,
    /// spaced from each other and from the stream's last applied one (one pass, nothing
    /// allocated). False sends the batch to the full check, which decides.
    fn spaced_in_order(&self, batch: &[(usize, Sample)]) -> bool {
        let mut previous = self.last_of;
        for (_, s) in batch {
            // what the feed has is dropped as a duplicate: no spacing to keep
            if self.applied_already(s) {
                continue;
            }
            let rank = usize::from(s.key().1);
            if previous[rank].is_some_and(|p| s.t() - p < s.min_interval()) {
                return false;
            }
            previous[rank] = Some(s.t());
        }
        true
    }

    /// The time of the newest sample the feed has taken (applied or held back): what a
    /// client that reconnects need not send again (`docs/service.md`, resume protocol).
    pub fn acknowledged(&self) -> Option<f64> {
        self.newest
    }

    /// Is `s` one the feed already has: at or before the last applied sample (in the
    /// order samples are applied), or equal to one held back? A client that reconnects
    /// resends what came after the acknowledged time, and may resend a little more.
    pub fn has(&self, s: &Sample) -> bool {
        if self.applied_already(s) {
            return true;
        }
        let k = s.key();
        // held back in the order they apply: the ones of the same key, found by bisection
        let from = self.pending.partition_point(|p| before(p.key(), k));
        self.pending[from..]
            .iter()
            .take_while(|p| p.key() == k)
            .any(|p| p == s)
    }

    /// Is `s` at or before the last applied sample, in the order samples are applied?
    fn applied_already(&self, s: &Sample) -> bool {
        let k = s.key();
        self.last_applied
            .is_some_and(|last| k.0 < last.0 || (k.0 == last.0 && k.1 <= last.1))
    }

    /// Takes a checked batch: holds it back, applies what is older than the newest time
    /// minus the reorder window in order, and returns the poses to send.
    pub fn take(
        &mut self,
        session: &mut Session,
        batch: impl IntoIterator<Item = Sample>,
        limits: &FeedLimits,
    ) -> Vec<Pose> {
        for s in batch {
            self.newest = Some(self.newest.map_or(s.t(), |n| n.max(s.t())));
            self.pending.push(s);
        }
        in_order(&mut self.pending);
        let Some(newest) = self.newest else {
            return Vec::new();
        };
        let cut = newest - limits.reorder_window;
        let ready = self.pending.partition_point(|s| s.t() <= cut);
        let mut poses = Vec::new();
        let mut applied_imu = false;
        for s in self.pending.drain(..ready) {
            session.apply(&s);
            self.last_applied = Some(s.key());
            self.last_of[usize::from(s.key().1)] = Some(s.t());
            if let Sample::Imu(imu) = s {
                applied_imu = true;
                if limits.output_rate_hz > 0.0 {
                    let due = self
                        .last_output
                        .is_none_or(|t0| imu.t - t0 >= 1.0 / limits.output_rate_hz - 1e-9);
                    if due && let Some(p) = session.pose() {
                        self.last_output = Some(imu.t);
                        poses.push(p);
                    }
                }
            }
        }
        if limits.output_rate_hz <= 0.0
            && applied_imu
            && let Some(p) = session.pose()
        {
            self.last_output = Some(p.t);
            poses.push(p);
        }
        poses
    }

    /// Checks a feed from elsewhere (a snapshot) against the limits: at most
    /// `max_pending` held-back samples, each one valid, every time within the bounds of
    /// [`crate::sensors::MAX_TIME_S`] and in order with the last applied one.
    pub fn check_state(&self, limits: &FeedLimits) -> Result<(), String> {
        if self.pending.len() > limits.max_pending {
            return Err(format!(
                "feed: {} held-back samples, at most {}",
                self.pending.len(),
                limits.max_pending
            ));
        }
        let time = |t: f64| t.abs() <= crate::sensors::MAX_TIME_S;
        for (name, t) in [
            ("last_applied", self.last_applied.map(|k| k.0)),
            ("newest", self.newest),
            ("last_output", self.last_output),
            ("last_of[0]", self.last_of[0]),
            ("last_of[1]", self.last_of[1]),
            ("last_of[2]", self.last_of[2]),
            ("last_of[3]", self.last_of[3]),
        ] {
            if t.is_some_and(|t| !time(t)) {
                return Err(format!("feed.{name}: out of range"));
            }
        }
        let (after, before) = (
            self.last_applied.map_or(f64::NEG_INFINITY, |k| k.0),
            self.newest.unwrap_or(f64::INFINITY),
        );
        if self.last_of.iter().flatten().any(|t| *t > after) {
            return Err("feed.last_of: after last_applied".into());
        }
        for (i, s) in self.pending.iter().enumerate() {
            if let Some((field, reason)) = s.problem() {
                return Err(format!("feed.pending[{i}].{field}: {reason}"));
            }
            if s.t() < after || s.t() > before {
                return Err(format!(
                    "feed.pending[{i}].t: outside last_applied .. newest"
                ));
            }
        }
        Ok(())
    }

    /// Samples held back.
    pub fn pending(&self) -> usize {
        self.pending.len()
    }

    /// Forgets everything (a session reset).
    pub fn clear(&mut self) {
        *self = Feed::default();
    }
}

#[cfg(test)]
mod tests {
    use nalgebra::Vector3;

    use super::*;
    use crate::sensors::GnssSample;
    use crate::sensors::samples::{imu, osd};
    use crate::velocity::NoCorrection;

    fn session() -> Session {
        Session::new(crate::session::test_config(), Box::new(NoCorrection))
    }

    fn indexed(v: Vec<Sample>) -> Vec<(usize, Sample)> {
        v.into_iter().enumerate().collect()
    }

    /// The default limits with a reorder window (s).
    fn window(reorder_window: f64) -> FeedLimits {
        FeedLimits {
            reorder_window,
            ..FeedLimits::default()
        }
    }

    #[test]
    fn samples_closer_than_any_sensor_are_refused_and_resends_still_dropped() {
        let limits = FeedLimits::default();
        let (mut feed, mut s) = (Feed::default(), session());
        let first = vec![imu(1.00), imu(1.01), osd(1.005), osd(1.0052)];
        feed.check(&indexed(first.clone()), &limits)
            .expect("a real car's spacing: CAN rows 0.2 ms apart");
        feed.take(&mut s, first, &limits);
        // within a batch
        let e = feed
            .check(&indexed(vec![imu(1.02), imu(1.02005)]), &limits)
            .expect_err("an IMU at 20 kHz");
        assert_eq!(
            (e.kind, e.field.as_str()),
            ("too_dense", "samples.imu[1].t")
        );
        // against the stream's last applied sample, across batches
        let e = feed
            .check(&indexed(vec![imu(1.01004)]), &limits)
            .expect_err("40 us after the last applied");
        assert_eq!(
            (e.kind, e.field.as_str()),
            ("too_dense", "samples.imu[0].t")
        );
        // two streams at once are no stream too dense
        feed.check(&indexed(vec![imu(1.02), osd(1.02)]), &limits)
            .expect("two streams");
        // a resend of what the feed has is left to be dropped, and so is a batch's exact
        // copy of its own sample
        feed.check(&indexed(vec![imu(1.00), imu(1.01), imu(1.02)]), &limits)
            .expect("a resend and one new sample");
        feed.check(&indexed(vec![imu(1.02), imu(1.03), imu(1.02)]), &limits)
            .expect("a sample twice in one batch");
        let e = feed
            .check(
                &indexed(vec![
                    Sample::Gnss(GnssSample {
                        t: 1.0101,
                        position: Vector3::zeros(),
                        sigma: Vector3::repeat(1.0),
                    }),
                    Sample::Gnss(GnssSample {
                        t: 1.0111,
                        position: Vector3::zeros(),
                        sigma: Vector3::repeat(1.0),
                    }),
                ]),
                &limits,
            )
            .expect_err("fixes 1 ms apart");
        assert_eq!(e.field, "samples.gnss[1].t");
    }

    #[test]
    fn a_late_sample_inside_the_reorder_window_is_applied_in_order() {
        let limits = window(0.05);
        let (mut feed, mut s) = (Feed::default(), session());
        let batch = vec![imu(1.00), imu(1.01), imu(1.02), imu(1.10)];
        feed.check(&indexed(batch.clone()), &limits).expect("fine");
        feed.take(&mut s, batch, &limits);
        // held back: everything newer than 1.10 - 0.05
        assert_eq!(feed.pending(), 1);
        // an onboard sample from 1.06 arrives after 1.10, but inside the window
        let late = vec![osd(1.06)];
        feed.check(&indexed(late.clone()), &limits)
            .expect("inside the window");
        // one from before the last applied sample (1.02) is one the feed takes as had
        // (a resend), as are the applied and held-back samples themselves
        let too_late = osd(1.015);
        feed.check(&indexed(vec![too_late]), &limits)
            .expect("a duplicate is no error");
        assert!(feed.has(&too_late) && feed.has(&imu(1.02)) && feed.has(&imu(1.10)));
        assert!(!feed.has(&late[0]) && !feed.has(&imu(1.11)));
        assert_eq!(feed.acknowledged(), Some(1.10));
        let before = feed.clone();
        feed.take(&mut s, late, &limits);
        assert_eq!(feed.pending(), 2, "1.06 and 1.10 wait for newer data");
        assert!(before.pending() < feed.pending());
        // newer data releases both, in time order
        feed.take(&mut s, vec![imu(1.20)], &limits);
        assert_eq!(feed.pending(), 1);
        assert_eq!(feed.last_applied, Some((1.10, 3)));
    }

    #[test]
    fn a_sample_further_back_than_the_jump_limit_is_refused_as_late() {
        let limits = FeedLimits::default();
        let (mut feed, mut s) = (Feed::default(), session());
        let batch = vec![imu(100.0), imu(100.01)];
        feed.take(&mut s, batch, &limits);
        // a resend from 9 s back is a duplicate; a clock that restarted at 0 is not
        feed.check(&indexed(vec![imu(91.02)]), &limits)
            .expect("a resend");
        assert!(feed.has(&imu(91.02)));
        let e = feed
            .check(&indexed(vec![imu(100.02), imu(0.5)]), &limits)
            .expect_err("a clock that went back");
        assert_eq!((e.kind, e.field.as_str()), ("late", "samples.imu[1].t"));
    }

    #[test]
    fn a_full_reorder_buffer_takes_the_batch_that_releases_it() {
        let limits = FeedLimits {
            max_pending: 3,
            ..window(1.0)
        };
        let (mut feed, mut s) = (Feed::default(), session());
        feed.take(&mut s, vec![imu(1.0), imu(1.1), imu(1.2)], &limits);
        assert_eq!(feed.pending(), 3);
        // two more inside the window would hold five
        let e = feed
            .check(&indexed(vec![imu(1.25), imu(1.3)]), &limits)
            .expect_err("five held back");
        assert_eq!(e.kind, "too_many");
        assert!(e.reason.starts_with("5 samples"), "{}", e.reason);
        // newer ones let the three go; only their own two stay held
        let next = vec![imu(2.15), imu(3.0)];
        feed.check(&indexed(next.clone()), &limits)
            .expect("it releases what is held");
        feed.take(&mut s, next, &limits);
        assert_eq!(feed.pending(), 2);
        assert_eq!(feed.last_applied.map(|l| l.0), Some(1.2));
    }

    #[test]
    fn while_everything_is_held_back_a_sample_far_behind_is_still_late() {
        let limits = window(1.0);
        let (mut feed, mut s) = (Feed::default(), session());
        feed.take(&mut s, vec![imu(100.0)], &limits);
        assert_eq!((feed.pending(), feed.last_applied), (1, None));
        let e = feed
            .check(&indexed(vec![imu(-1e9)]), &limits)
            .expect_err("a clock that went back");
        assert_eq!((e.kind, e.field.as_str()), ("late", "samples.imu[0].t"));
        assert!(
            e.reason.contains("the oldest sample held back"),
            "{}",
            e.reason
        );
        feed.check(&indexed(vec![imu(99.5)]), &limits)
            .expect("inside the window");
    }

    #[test]
    fn a_sample_ahead_of_the_clock_by_more_than_the_jump_limit_is_refused() {
        let limits = FeedLimits::default();
        let (mut feed, mut s) = (Feed::default(), session());
        // a Unix clock is a clock like any other
        let t0 = 1.7e9;
        let first = vec![imu(t0), imu(t0 + 0.01), osd(t0 + 9.0)];
        feed.check(&indexed(first.clone()), &limits)
            .expect("steps under 10 s");
        feed.take(&mut s, first, &limits);
        // within a batch: the step from t0 + 9 to t0 + 25 is the jump
        let e = feed
            .check(&indexed(vec![imu(t0 + 10.0), osd(t0 + 25.0)]), &limits)
            .expect_err("a jump");
        assert_eq!(
            (e.kind, e.field.as_str()),
            ("time_jump", "samples.onboard[1].t")
        );
        // after a pause of 10 s exactly the stream goes on
        feed.check(&indexed(vec![imu(t0 + 19.0)]), &limits)
            .expect("10 s");
        let e = feed
            .check(&indexed(vec![imu(1e300)]), &limits)
            .expect_err("absurd");
        assert_eq!((e.kind, e.field.as_str()), ("invalid", "samples.imu[0].t"));
    }

    #[test]
    fn batches_over_the_limits_are_refused_whole() {
        let limits = FeedLimits {
            max_batch: 3,
            max_pending: 3,
            ..FeedLimits::default()
        };
        let feed = Feed::default();
        let e = feed
            .check(
                &indexed(vec![imu(1.0), imu(1.01), imu(1.02), imu(1.03)]),
                &limits,
            )
            .expect_err("too many");
        assert_eq!(e.kind, "too_many");
        let mut bad = vec![imu(1.0), imu(1.01)];
        if let Sample::Imu(s) = &mut bad[1] {
            s.gyro.y = f64::INFINITY;
        }
        let e = feed.check(&indexed(bad), &limits).expect_err("not finite");
        assert_eq!(
            (e.kind, e.field.as_str()),
            ("not_finite", "samples.imu[1].gyro.y")
        );
        let gnss = Sample::Gnss(GnssSample {
            t: 1.0,
            position: Vector3::zeros(),
            sigma: Vector3::new(0.1, 0.0, 0.1),
        });
        let e = feed
            .check(&indexed(vec![gnss]), &limits)
            .expect_err("zero sigma");
        assert_eq!(e.field, "samples.gnss[0].sigma");
    }
}
