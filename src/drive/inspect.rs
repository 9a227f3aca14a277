//! The summary `driftless drive inspect` prints: what is in a drive, at
//! which rate, with which gaps, and a few plausibility figures (standstill,
//! speed and yaw-rate ranges, distance) that show at a glance whether the
//! data make sense.

use serde::Serialize;

use super::Drive;
use super::checks::{self, Check};
use super::format::{FileKind, Record};
use super::meta::{ImuGrade, SourceKind};
use super::stats::median;

/// Wheel speeds below this count as standing still (m/s).
pub const STANDSTILL_SPEED_MPS: f64 = 0.05;
/// A standstill must last at least this long (s).
pub const STANDSTILL_MIN_S: f64 = 1.0;
/// An interval longer than this many nominal periods is a gap.
pub const GAP_FACTOR: f64 = 1.5;

/// A time span.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Span {
    /// Start (s, drive clock).
    pub start: f64,
    /// End (s).
    pub end: f64,
    /// `end - start` (s).
    pub duration: f64,
}

impl Span {
    fn new(start: f64, end: f64) -> Span {
        Span {
            start,
            end,
            duration: end - start,
        }
    }
}

/// Minimum and maximum of a quantity, and where it came from.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Range {
    /// Smallest value.
    pub min: f64,
    /// Largest value.
    pub max: f64,
    /// Unit.
    pub unit: &'static str,
    /// Which channel was used.
    pub source: &'static str,
}

/// Intervals longer than [`GAP_FACTOR`] nominal periods.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Gaps {
    /// How many.
    pub count: usize,
    /// The longest one (from the sample before to the sample after it).
    pub longest: Option<Span>,
}

/// One CSV file of the drive.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct FileSummary {
    /// File name.
    pub file: &'static str,
    /// Data rows.
    pub rows: usize,
    /// First to last `t` (absent for an empty file).
    pub span: Option<Span>,
    /// Rate from `drive.json` (Hz).
    pub nominal_rate_hz: Option<f64>,
    /// 1 / median interval (Hz); absent with fewer than two rows.
    pub measured_rate_hz: Option<f64>,
    /// Gaps against the nominal rate.
    pub gaps: Gaps,
}

/// Standstill periods and the channel they were found in.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Standstill {
    /// `osd.csv` wheel speeds or `truth.csv` horizontal speed.
    pub source: &'static str,
    /// Periods of at least [`STANDSTILL_MIN_S`] below [`STANDSTILL_SPEED_MPS`].
    pub periods: Vec<Span>,
}

/// Everything `drive inspect` reports.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Summary {
    /// Drive name.
    pub name: String,
    /// `source.kind`.
    pub source_kind: SourceKind,
    /// `imu_grade`.
    pub imu_grade: ImuGrade,
    /// Per file present.
    pub files: Vec<FileSummary>,
    /// Earliest start to latest end over all files.
    pub span: Option<Span>,
    /// `file.column` of every data channel present.
    pub channels: Vec<String>,
    /// Standstill periods, when OSD or truth is present.
    pub standstill: Option<Standstill>,
    /// Speed range.
    pub speed: Option<Range>,
    /// Yaw-rate range.
    pub yaw_rate: Option<Range>,
    /// Path length of the truth CoG (m).
    pub truth_distance_m: Option<f64>,
    /// Sign-convention checks (see [`checks`]).
    pub checks: Vec<Check>,
}

/// Median-interval rate of a time series (Hz).
pub fn measured_rate(t: &[f64]) -> Option<f64> {
    median(t.windows(2).map(|w| w[1] - w[0]).collect()).map(|dt| 1.0 / dt)
}

/// The rate a drive records for a stream stamped `t`: the median-interval rate to 0.01
/// Hz, or to three significant digits below 1 Hz (a fixed 0.01 Hz made a stream slower
/// than 0.005 Hz 0, which no drive may record); 0 where it cannot be measured (fewer
/// than two samples, or stamps that do not increase). A nominal rate, not a measurement
/// of jitter.
pub fn nominal_rate(t: &[f64]) -> f64 {
    match measured_rate(t) {
        Some(r) if r.is_finite() && r > 0.0 => {
            // decimals; a power of ten up to 1e22 is exact, so the division rounds once
            let k = (2 - r.log10().floor() as i32).clamp(2, 22);
            let scale = 10f64.powi(k);
            (r * scale).round() / scale
        }
        _ => 0.0,
    }
}

fn gaps(t: &[f64], nominal_rate_hz: Option<f64>) -> Gaps {
    let Some(rate) = nominal_rate_hz else {
        return Gaps {
            count: 0,
            longest: None,
        };
    };
    let limit = GAP_FACTOR / rate;
    let mut count = 0;
    let mut longest: Option<Span> = None;
    for w in t.windows(2) {
        let dt = w[1] - w[0];
        if dt > limit {
            count += 1;
            if longest.is_none_or(|l| dt > l.duration) {
                longest = Some(Span::new(w[0], w[1]));
            }
        }
    }
    Gaps { count, longest }
}

fn file_summary<R: Record>(drive: &Drive, samples: &[R]) -> FileSummary {
    let t: Vec<f64> = samples.iter().map(Record::t).collect();
    let nominal = drive.meta.rates_hz.get(R::KIND.stem()).copied();
    FileSummary {
        file: R::KIND.file_name(),
        rows: t.len(),
        span: t.first().zip(t.last()).map(|(&a, &b)| Span::new(a, b)),
        nominal_rate_hz: nominal,
        measured_rate_hz: measured_rate(&t),
        gaps: gaps(&t, nominal),
    }
}

/// Runs of consecutive samples with `still` true lasting at least
/// [`STANDSTILL_MIN_S`].
pub fn standstill_periods(samples: impl IntoIterator<Item = (f64, bool)>) -> Vec<Span> {
    let mut periods = Vec::new();
    let mut run: Option<(f64, f64)> = None;
    let close = |run: Option<(f64, f64)>, periods: &mut Vec<Span>| {
        if let Some((a, b)) = run
            && b - a >= STANDSTILL_MIN_S
        {
            periods.push(Span::new(a, b));
        }
    };
    for (t, still) in samples {
        run = match (run, still) {
            (Some((a, _)), true) => Some((a, t)),
            (None, true) => Some((t, t)),
            (r, false) => {
                close(r, &mut periods);
                None
            }
        };
    }
    close(run, &mut periods);
    periods
}

fn range(
    values: impl Iterator<Item = f64>,
    unit: &'static str,
    source: &'static str,
) -> Option<Range> {
    let (min, max) = values.fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), v| {
        (lo.min(v), hi.max(v))
    });
    (min <= max).then_some(Range {
        min,
        max,
        unit,
        source,
    })
}

impl Summary {
    /// Summarizes a loaded drive.
    pub fn of(drive: &Drive) -> Summary {
        let mut files = Vec::new();
        if let Some(s) = &drive.imu {
            files.push(file_summary(drive, s));
        }
        if let Some(s) = &drive.onboard {
            files.push(file_summary(drive, s));
        }
        if let Some(s) = &drive.gnss {
            files.push(file_summary(drive, s));
        }
        if let Some(s) = &drive.external_velocity {
            files.push(file_summary(drive, s));
        }
        if let Some(s) = &drive.truth {
            files.push(file_summary(drive, s));
        }
        let span = files
            .iter()
            .filter_map(|f| f.span)
            .reduce(|a, b| Span::new(a.start.min(b.start), a.end.max(b.end)));
        let channels = drive
            .present()
            .into_iter()
            .flat_map(|k: FileKind| {
                k.columns()[1..]
                    .iter()
                    .map(move |c| format!("{}.{}", k.stem(), c.name))
            })
            .collect();

        let standstill = if let Some(osd) = &drive.onboard {
            Some(Standstill {
                source: "osd.csv wheel speeds",
                periods: standstill_periods(osd.iter().map(|s| {
                    let w = [
                        s.wheel_speed_fl,
                        s.wheel_speed_fr,
                        s.wheel_speed_rl,
                        s.wheel_speed_rr,
                    ];
                    (s.t, w.iter().all(|v| v.abs() < STANDSTILL_SPEED_MPS))
                })),
            })
        } else {
            drive.truth.as_ref().map(|truth| Standstill {
                source: "truth.csv horizontal speed",
                periods: standstill_periods(
                    truth
                        .iter()
                        .map(|s| (s.t, s.velocity.xy().norm() < STANDSTILL_SPEED_MPS)),
                ),
            })
        };

        let speed = if let Some(truth) = &drive.truth {
            range(
                truth.iter().map(|s| s.velocity.xy().norm()),
                "m/s",
                "truth.csv horizontal speed",
            )
        } else {
            drive.onboard.as_ref().and_then(|osd| {
                range(
                    osd.iter().map(|s| s.mean_wheel_speed()),
                    "m/s",
                    "osd.csv mean wheel speed",
                )
            })
        };
        let yaw_rate = if let Some(osd) = &drive.onboard {
            range(osd.iter().map(|s| s.yaw_rate), "rad/s", "osd.csv yaw_rate")
        } else {
            drive.imu.as_ref().and_then(|imu| {
                range(
                    imu.iter().map(|s| s.gyro.z),
                    "rad/s",
                    "imu.csv wz (sensor frame)",
                )
            })
        };
        let truth_distance_m = drive.truth.as_ref().map(|truth| {
            truth
                .windows(2)
                .map(|w| (w[1].position - w[0].position).norm())
                .sum()
        });

        Summary {
            name: drive.meta.name.clone(),
            source_kind: drive.meta.source.kind,
            imu_grade: drive.meta.imu_grade,
            files,
            span,
            channels,
            standstill,
            speed,
            yaw_rate,
            truth_distance_m,
            checks: checks::run(drive),
        }
    }

    /// The summary of one file, if present.
    pub fn file(&self, kind: FileKind) -> Option<&FileSummary> {
        self.files.iter().find(|f| f.file == kind.file_name())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_nominal_rate_keeps_its_digits_at_any_rate() {
        let stamps = |dt: f64| (0..5).map(|k| f64::from(k) * dt).collect::<Vec<_>>();
        assert_eq!(nominal_rate(&stamps(0.01)), 100.0);
        assert_eq!(nominal_rate(&stamps(1.0 / 99.987)), 99.99);
        assert_eq!(nominal_rate(&stamps(0.2)), 5.0);
        // a fix every 250 s: 0.004 Hz, which 0.01 Hz steps rounded to 0
        assert_eq!(nominal_rate(&stamps(250.0)), 0.004);
        assert_eq!(nominal_rate(&stamps(3.0)), 0.333);
        assert_eq!(nominal_rate(&[1.0]), 0.0);
        assert_eq!(nominal_rate(&[1.0, 1.0, 1.0]), 0.0);
        assert_eq!(nominal_rate(&[2.0, 1.0, 0.0]), 0.0);
    }
    use crate::drive::tests::sample_drive;

    #[test]
    fn standstill_runs() {
        let s = |v: &[(f64, bool)]| standstill_periods(v.iter().copied());
        assert_eq!(s(&[]), vec![]);
        assert_eq!(
            s(&[(0.0, true), (0.5, true), (1.0, true), (1.5, false)]),
            vec![Span::new(0.0, 1.0)]
        );
        assert_eq!(s(&[(0.0, true), (0.9, true), (1.0, false)]), vec![]);
        assert_eq!(
            s(&[
                (0.0, false),
                (1.0, true),
                (2.5, true),
                (3.0, false),
                (4.0, true),
                (5.0, true)
            ]),
            vec![Span::new(1.0, 2.5), Span::new(4.0, 5.0)]
        );
    }

    #[test]
    fn gaps_and_rates() {
        let t = [0.0, 0.01, 0.02, 0.05, 0.06, 0.07, 0.2];
        let g = gaps(&t, Some(100.0));
        assert_eq!(g.count, 2);
        let longest = g.longest.unwrap();
        assert_eq!((longest.start, longest.end), (0.07, 0.2));
        assert!((measured_rate(&t).unwrap() - 100.0).abs() < 1e-6);
        assert_eq!(measured_rate(&[1.0]), None);
    }

    #[test]
    fn summary_of_sample_drive() {
        let mut d = sample_drive();
        // Stand still for the first 1.5 s.
        for s in d.onboard.as_mut().unwrap().iter_mut().take(16) {
            s.wheel_speed_fl = 0.0;
            s.wheel_speed_fr = 0.01;
            s.wheel_speed_rl = -0.02;
            s.wheel_speed_rr = 0.0;
        }
        let s = Summary::of(&d);
        assert_eq!(s.files.len(), 5);
        let imu = s.file(FileKind::Imu).unwrap();
        assert_eq!(imu.rows, 20);
        assert!((imu.measured_rate_hz.unwrap() - 10.0).abs() < 1e-6);
        assert_eq!(imu.gaps.count, 0);
        let span = s.span.unwrap();
        assert_eq!(span.start, 100.0);
        assert!((span.end - 101.903).abs() < 1e-9);
        let st = s.standstill.as_ref().unwrap();
        assert_eq!(st.periods.len(), 1);
        assert!((st.periods[0].duration - 1.5).abs() < 1e-9);
        assert_eq!(
            s.speed.as_ref().unwrap().source,
            "truth.csv horizontal speed"
        );
        assert_eq!(s.yaw_rate.as_ref().unwrap().max, 0.05);
        assert!((s.truth_distance_m.unwrap() - 1.9).abs() < 1e-9);
        assert!(s.channels.contains(&"osd.wheel_speed_rr".to_owned()));
        assert_eq!(s.channels.len(), 6 + 9 + 6 + 2 + 12);
        serde_json::to_string(&s).unwrap();
    }
}
