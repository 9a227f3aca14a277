//! What a session looked like over its last minutes, for the people who watch it (the
//! live view): a point every half second of drive time with the pose's uncertainty and
//! the source's, the GNSS fixes as they came, and the session at a glance. Bounded in
//! time and in points, and in `f32` where a screen is the reader, so that a thousand
//! sessions keep their last five minutes in a few tens of MB.

use std::collections::VecDeque;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

use arc_swap::ArcSwap;

use nalgebra::Vector3;
use serde::Serialize;

use super::PoseReport;

/// Drive time between two points (s).
pub const TRACE_EVERY_S: f64 = 0.5;
/// Drive time a trace keeps (s).
pub const TRACE_KEEP_S: f64 = 300.0;
/// Most points (and fixes) a trace keeps, whatever the times say.
const MAX_POINTS: usize = (TRACE_KEEP_S / TRACE_EVERY_S) as usize + 1;

/// One moment of a session.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct TracePoint {
    /// Time (s, the vehicle's clock).
    pub t: f64,
    /// ENU position (m).
    pub east: f32,
    /// See `east`.
    pub north: f32,
    /// Horizontal position covariance `[xx, xy, yy]` (m²): the ellipse.
    pub cov: [f32; 3],
    /// The ellipse's 1-sigma semi-major axis (m).
    pub sigma_h: f32,
    /// Horizontal protection level (m).
    pub protection_level: Option<f32>,
    /// The protection level is above the alert limit (or unknown).
    pub alert: bool,
    /// No GNSS fix accepted for more than 1 s.
    pub dead_reckoning: bool,
    /// The velocity source's aleatoric standard deviation `[v_x, v_y]` (m/s), where it
    /// knows it (evidential models).
    pub aleatoric: Option<[f32; 2]>,
    /// Its epistemic standard deviation (m/s).
    pub epistemic: Option<[f32; 2]>,
    /// Its total standard deviation (m/s), for sources without the two parts.
    pub velocity_sigma: Option<[f32; 2]>,
    /// The filter's velocity scale state `s` (the source reads `(1 + s)` times the
    /// truth) and its standard deviation.
    pub scale: f32,
    /// See `scale`.
    pub scale_std: f32,
}

/// A GNSS fix as it came (antenna position, ENU).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct TraceFix {
    /// Time of fix (s).
    pub t: f64,
    /// ENU position (m).
    pub east: f32,
    /// See `east`.
    pub north: f32,
}

/// The session now: a row of the fleet table.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Glance {
    /// Time of the newest pose (s).
    pub t: f64,
    /// The source the filter takes now.
    pub source_in_use: String,
    /// Its monitor's state (`trusted`, `inflated`, `suspended`; `none` when every source
    /// of the chain is suspended).
    pub monitor: &'static str,
    /// Seconds since the last accepted GNSS fix (None: never).
    pub since_gnss: Option<f64>,
    /// Dead reckoning.
    pub dead_reckoning: bool,
    /// 1-sigma semi-major axis of the horizontal position (m).
    pub sigma_h: f64,
    /// Horizontal protection level (m).
    pub protection_level: Option<f64>,
    /// The protection level is above the alert limit (or unknown).
    pub alert: bool,
    /// Filter health.
    pub health: &'static str,
}

/// Samples per wall-clock second, over the last full second.
#[derive(Debug, Clone)]
struct Rate {
    start: Instant,
    count: u64,
    last: f64,
}

impl Rate {
    fn new() -> Rate {
        Rate {
            start: Instant::now(),
            count: 0,
            last: 0.0,
        }
    }

    fn add(&mut self, n: usize, now: Instant) {
        self.roll(now);
        self.count += n as u64;
    }

    fn roll(&mut self, now: Instant) {
        let span = now.duration_since(self.start).as_secs_f64();
        if span >= 1.0 {
            // a window with nothing after it counts as nothing
            self.last = if span < 2.0 {
                self.count as f64 / span
            } else {
                0.0
            };
            self.start = now;
            self.count = 0;
        }
    }

    fn per_second(&self, now: Instant) -> f64 {
        let span = now.duration_since(self.start).as_secs_f64();
        if span >= 2.0 { 0.0 } else { self.last }
    }
}

/// What the fleet table shows of one session, as the session last posted it. The live
/// view's table thread runs at the idle priority and reads every session each second:
/// through the session's lock, a thread the busy core had set aside while it held one
/// held up that vehicle's next batch until the core let it run again (and the map of
/// sessions, which every batch goes through, the same). Posted, it is read without a
/// lock that a batch takes, and the batch's post never waits for the reader.
#[derive(Debug)]
pub struct Posted {
    /// The session.
    pub session_id: String,
    /// Its vehicle.
    pub vehicle_id: String,
    /// The source it was opened with.
    pub source: String,
    now: ArcSwap<Now>,
    /// The session is in its manager's map (from its open to its close).
    live: AtomicBool,
}

/// A session's state as of its last batch (or reset), as [`Posted`] holds it.
#[derive(Debug, Clone)]
pub struct Now {
    /// The session at a glance (None before its first pose).
    pub glance: Option<Glance>,
    /// Since when its car, moving before its first fix, has been dead reckoned in a
    /// frame of its own (drive seconds).
    pub aligning_since: Option<f64>,
    rate: Rate,
}

impl Now {
    /// Samples per second over the last second of wall time (now, not at the post).
    pub fn samples_per_s(&self) -> f64 {
        self.rate.per_second(Instant::now())
    }
}

impl Posted {
    /// A session's post, nothing posted yet.
    pub fn new(session_id: String, vehicle_id: String, source: String) -> Posted {
        Posted {
            session_id,
            vehicle_id,
            source,
            now: ArcSwap::from_pointee(Now {
                glance: None,
                aligning_since: None,
                rate: Rate::new(),
            }),
            live: AtomicBool::new(false),
        }
    }

    /// Marks the session live (opened) or not (closed).
    pub fn set_live(&self, live: bool) {
        self.live.store(live, Ordering::Release);
    }

    /// Is the session live?
    pub fn is_live(&self) -> bool {
        self.live.load(Ordering::Acquire)
    }

    /// What was posted last.
    pub fn now(&self) -> Arc<Now> {
        self.now.load_full()
    }

    /// Posts `trace`'s glance and rate with `aligning_since`.
    pub fn post(&self, trace: &Trace, aligning_since: Option<f64>) {
        self.now.store(Arc::new(Now {
            glance: trace.glance.clone(),
            aligning_since,
            rate: trace.rate.clone(),
        }));
    }
}

/// A session's recent past and present, as the live view shows it.
#[derive(Debug, Clone)]
pub struct Trace {
    points: VecDeque<TracePoint>,
    fixes: VecDeque<TraceFix>,
    glance: Option<Glance>,
    rate: Rate,
}

impl Default for Trace {
    fn default() -> Self {
        Trace {
            points: VecDeque::new(),
            fixes: VecDeque::new(),
            glance: None,
            rate: Rate::new(),
        }
    }
}

/// 1-sigma semi-major axis of a 2x2 covariance `[xx, xy, yy]`.
fn semi_major(xx: f64, xy: f64, yy: f64) -> f64 {
    let mean = 0.5 * (xx + yy);
    let d = (0.25 * (xx - yy).powi(2) + xy * xy).sqrt();
    (mean + d).max(0.0).sqrt()
}

fn std2(v: nalgebra::Vector2<f64>) -> [f32; 2] {
    [v.x.max(0.0).sqrt() as f32, v.y.max(0.0).sqrt() as f32]
}

impl Trace {
    /// Counts a batch's samples (the rate) and keeps its GNSS fixes.
    pub fn took(&mut self, samples: usize, fixes: impl Iterator<Item = (f64, Vector3<f64>)>) {
        self.rate.add(samples, Instant::now());
        for (t, p) in fixes {
            if self.fixes.back().is_some_and(|f| t < f.t + TRACE_EVERY_S) {
                continue;
            }
            room(&mut self.fixes);
            self.fixes.push_back(TraceFix {
                t,
                east: p.x as f32,
                north: p.y as f32,
            });
            trim(&mut self.fixes, |f| f.t);
        }
    }

    /// Takes a batch's poses: a point whenever `TRACE_EVERY_S` has passed, and the
    /// glance of the newest (once a batch, not once a pose).
    pub fn record(&mut self, poses: &[PoseReport]) {
        for r in poses {
            self.point(r);
        }
        let Some(r) = poses.last() else {
            return;
        };
        let c = &r.pose.position_cov;
        let monitor = r
            .monitors
            .iter()
            .find(|m| m.source == r.source_in_use)
            .map_or("none", |m| m.state.name());
        self.glance = Some(Glance {
            t: r.pose.t,
            source_in_use: r.source_in_use.clone(),
            monitor,
            since_gnss: r.since_gnss,
            dead_reckoning: r.dead_reckoning,
            sigma_h: semi_major(c[(0, 0)], c[(0, 1)], c[(1, 1)]),
            protection_level: r.protection_level,
            alert: r.integrity_alert,
            health: r.health.name(),
        });
    }

    fn point(&mut self, r: &PoseReport) {
        let c = &r.pose.position_cov;
        let t = r.pose.t;
        if self
            .points
            .back()
            .is_some_and(|p| t < p.t + TRACE_EVERY_S && t >= p.t)
        {
            return;
        }
        if self.points.back().is_some_and(|p| t < p.t) {
            // the session went back in time (a reset to an earlier clock): a new trace
            self.points.clear();
            self.fixes.clear();
        }
        let s = &r.pose.state;
        let v = r.velocity.as_ref();
        let sigma_h = semi_major(c[(0, 0)], c[(0, 1)], c[(1, 1)]);
        room(&mut self.points);
        self.points.push_back(TracePoint {
            t,
            east: s.p.x as f32,
            north: s.p.y as f32,
            cov: [c[(0, 0)] as f32, c[(0, 1)] as f32, c[(1, 1)] as f32],
            sigma_h: sigma_h as f32,
            protection_level: r.protection_level.map(|pl| pl as f32),
            alert: r.integrity_alert,
            dead_reckoning: r.dead_reckoning,
            aleatoric: v.and_then(|v| v.parts).map(|p| std2(p.aleatoric)),
            epistemic: v.and_then(|v| v.parts).map(|p| std2(p.epistemic)),
            velocity_sigma: v.map(|v| std2(v.var)),
            scale: s.s as f32,
            scale_std: r.velocity_scale_std as f32,
        });
        trim(&mut self.points, |p| p.t);
    }

    /// The session now (None before its first pose).
    pub fn glance(&self) -> Option<&Glance> {
        self.glance.as_ref()
    }

    /// Samples per second over the last second of wall time.
    pub fn samples_per_s(&self) -> f64 {
        self.rate.per_second(Instant::now())
    }

    /// Points after `points_after` and fixes after `fixes_after` (all of them for
    /// None), oldest first.
    pub fn since(
        &self,
        points_after: Option<f64>,
        fixes_after: Option<f64>,
    ) -> (Vec<TracePoint>, Vec<TraceFix>) {
        let after = |x: f64, t: Option<f64>| t.is_none_or(|t| x > t);
        let from_p = self.points.partition_point(|p| !after(p.t, points_after));
        let from_f = self.fixes.partition_point(|f| !after(f.t, fixes_after));
        (
            self.points.range(from_p..).copied().collect(),
            self.fixes.range(from_f..).copied().collect(),
        )
    }

    /// Time of the newest point.
    pub fn newest(&self) -> Option<f64> {
        self.points.back().map(|p| p.t)
    }

    /// Forgets everything (a reset).
    pub fn clear(&mut self) {
        self.points.clear();
        self.fixes.clear();
        self.glance = None;
    }
}

/// Room for one more: the oldest goes at the bound, and the queue grows by doubling up
/// to the bound and not past it (a full trace holds `MAX_POINTS`, not the next power of
/// two).
fn room<T>(q: &mut VecDeque<T>) {
    if q.len() >= MAX_POINTS {
        q.pop_front();
    } else if q.len() == q.capacity() {
        let want = (q.capacity() * 2).clamp(16, MAX_POINTS);
        q.reserve_exact(want - q.len());
    }
}

/// Drops what is older than `TRACE_KEEP_S` behind the newest, and what is past the bound.
fn trim<T>(q: &mut VecDeque<T>, t: impl Fn(&T) -> f64) {
    let Some(newest) = q.back().map(&t) else {
        return;
    };
    while q
        .front()
        .is_some_and(|x| t(x) < newest - TRACE_KEEP_S || q.len() > MAX_POINTS)
    {
        q.pop_front();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn semi_major_is_the_larger_axis_of_a_rotated_ellipse() {
        // diag(4, 1) rotated by 30 deg: axes 2 and 1
        let (c, s) = (30f64.to_radians().cos(), 30f64.to_radians().sin());
        let xx = 4.0 * c * c + s * s;
        let yy = 4.0 * s * s + c * c;
        let xy = 3.0 * c * s;
        assert!((semi_major(xx, xy, yy) - 2.0).abs() < 1e-12);
        assert!((semi_major(1.0, 0.0, 9.0) - 3.0).abs() < 1e-12);
    }

    #[test]
    fn rate_counts_the_last_full_second_and_forgets_a_silent_stream() {
        let mut r = Rate::new();
        let t0 = r.start;
        r.add(50, t0);
        r.add(50, t0 + std::time::Duration::from_millis(500));
        r.add(10, t0 + std::time::Duration::from_millis(1000));
        assert!((r.last - 100.0).abs() < 1e-9, "{}", r.last);
        assert_eq!(
            r.per_second(t0 + std::time::Duration::from_millis(3500)),
            0.0
        );
    }

    #[test]
    fn a_post_is_what_the_trace_was_when_posted() {
        let posted = Posted::new("s".into(), "car".into(), "none".into());
        assert!(posted.now().glance.is_none());
        let mut tr = Trace::default();
        tr.took(3, std::iter::empty());
        tr.glance = Some(Glance {
            t: 2.0,
            source_in_use: "none".into(),
            monitor: "trusted",
            since_gnss: Some(0.5),
            dead_reckoning: false,
            sigma_h: 0.3,
            protection_level: None,
            alert: true,
            health: "ok",
        });
        posted.post(&tr, Some(1.5));
        let before = posted.now();
        // what the trace does next is not posted until it is posted again
        tr.clear();
        let now = posted.now();
        assert_eq!(now.glance.as_ref().map(|g| g.t), Some(2.0));
        assert_eq!(now.aligning_since, Some(1.5));
        assert!(Arc::ptr_eq(&before, &now));
        posted.post(&tr, None);
        assert!(posted.now().glance.is_none());
        assert!(
            before.glance.is_some(),
            "a reader's copy stays as it was read"
        );
    }

    #[test]
    fn fixes_are_thinned_to_the_trace_rate_and_bounded_in_time() {
        let mut tr = Trace::default();
        let fixes = (0..40_000).map(|i| (i as f64 * 0.125, Vector3::new(i as f64, 0.0, 0.0)));
        tr.took(1, fixes);
        let (_, f) = tr.since(None, None);
        // 5000 s of 8 Hz fixes: one per half second over the last 300 s
        assert_eq!(f.len(), (TRACE_KEEP_S / TRACE_EVERY_S) as usize + 1);
        assert!(
            f.windows(2)
                .all(|w| w[1].t - w[0].t >= TRACE_EVERY_S - 1e-9)
        );
        // a full trace holds its bound, not the next power of two
        assert!(
            tr.fixes.capacity() <= MAX_POINTS + 16,
            "{}",
            tr.fixes.capacity()
        );
        let newest = f.last().map(|x| x.t).unwrap_or_default();
        let (_, later) = tr.since(None, Some(newest - 1.0));
        assert_eq!(later.len(), 2);
    }
}
