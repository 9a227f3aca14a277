//! The report folder of `driftless eval --report`: the tables in Markdown, the JSON, and
//! the paper's figures as SVG and PNG (Fig. 3 trajectory, drift against time in outage,
//! Fig. 2 calibration curves).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Once;

use plotters::coord::Shift;
use plotters::prelude::*;

use super::{EvalError, Report};

/// Figure size in pixels (SVG user units too).
const SIZE: (u32, u32) = (900, 640);

/// The legend box every figure draws: white, framed, at `pos`.
macro_rules! legend {
    ($chart:expr, $pos:expr) => {
        $chart
            .configure_series_labels()
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK)
            .position($pos)
            .draw()?
    };
}

/// A line series' key in the legend.
fn line_key(c: RGBColor) -> impl Fn((i32, i32)) -> PathElement<(i32, i32)> {
    move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], c.stroke_width(2))
}

/// The same colour for a method in every figure.
fn color(method: &str, index: usize) -> RGBColor {
    match method {
        "none" => RGBColor(214, 39, 40),
        "kinematic" => RGBColor(31, 119, 180),
        "transformer" => RGBColor(255, 127, 14),
        "evc-mamba" => RGBColor(148, 103, 189),
        "correvit" => RGBColor(44, 160, 44),
        _ => {
            let (r, g, b) = Palette99::pick(index).to_backend_color().rgb;
            RGBColor(r, g, b)
        }
    }
}

/// Bitmap text needs a font; DejaVu Sans is compiled in, so no system font is needed.
fn register_font() {
    static ONCE: Once = Once::new();
    ONCE.call_once(|| {
        // a failure only leaves the PNGs without text; the SVGs never need it
        if plotters::style::register_font("sans-serif", FontStyle::Normal, dejavu::sans::regular())
            .is_err()
        {
            tracing::warn!("the embedded font did not load: PNG figures have no text");
        }
    });
}

type DrawResult<DB> = Result<(), DrawingAreaErrorKind<<DB as DrawingBackend>::ErrorType>>;

/// Fig. 3: the track of one outage per method against the truth, equal axes, relative to
/// where the outage started.
fn draw_trajectory<DB: DrawingBackend>(
    report: &Report,
    figure: DrawingArea<DB, Shift>,
) -> DrawResult<DB> {
    figure.fill(&WHITE)?;
    let (root, right) = figure.split_horizontally(SIZE.0 * 55 / 100);
    let Some(first) = report.trajectories.values().next() else {
        return Ok(());
    };
    let origin = first.truth.first().copied().unwrap_or([0.0, 0.0]);
    let rel = |p: &[f64; 2]| (p[0] - origin[0], p[1] - origin[1]);
    let (mut lo, mut hi) = ((f64::MAX, f64::MAX), (f64::MIN, f64::MIN));
    for t in report.trajectories.values() {
        for p in t.truth.iter().chain(&t.estimate).map(rel) {
            lo = (lo.0.min(p.0), lo.1.min(p.1));
            hi = (hi.0.max(p.0), hi.1.max(p.1));
        }
    }
    // equal scale on both axes
    let half = ((hi.0 - lo.0).max(hi.1 - lo.1) / 2.0 * 1.05).max(1.0);
    let centre = ((lo.0 + hi.0) / 2.0, (lo.1 + hi.1) / 2.0);
    let title = first.window.as_ref().map_or_else(
        || "outage trajectory".to_string(),
        |w| {
            format!(
                "{:.0} s outage, {} from {:.0} s",
                w.duration, w.drive, w.start
            )
        },
    );
    let mut chart = ChartBuilder::on(&root)
        .caption(title, ("sans-serif", 22))
        .margin(15)
        .x_label_area_size(40)
        .y_label_area_size(60)
        .build_cartesian_2d(
            (centre.0 - half)..(centre.0 + half),
            (centre.1 - half)..(centre.1 + half),
        )?;
    chart
        .configure_mesh()
        .x_desc("east (m)")
        .y_desc("north (m)")
        .draw()?;
    chart
        .draw_series(LineSeries::new(
            first.truth.iter().map(rel),
            BLACK.stroke_width(3),
        ))?
        .label("truth")
        .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], BLACK.stroke_width(3)));
    for (i, (method, t)) in report.trajectories.iter().enumerate() {
        let c = color(method, i);
        chart
            .draw_series(LineSeries::new(
                t.estimate.iter().map(rel),
                c.stroke_width(2),
            ))?
            .label(method.as_str())
            .legend(line_key(c));
    }
    legend!(chart, SeriesLabelPosition::UpperRight);
    // the same outage as error against time: at road scale the tracks overlap
    let top = report
        .trajectories
        .values()
        .flat_map(|t| {
            t.estimate
                .iter()
                .zip(&t.truth)
                .map(|(e, r)| (e[0] - r[0]).hypot(e[1] - r[1]))
        })
        .fold(1.0, f64::max);
    let duration = first.t.last().copied().unwrap_or(1.0).max(1.0);
    let mut chart = ChartBuilder::on(&right)
        .caption("horizontal error", ("sans-serif", 22))
        .margin(15)
        .x_label_area_size(40)
        .y_label_area_size(50)
        .build_cartesian_2d(0.0..duration, 0.0..top * 1.05)?;
    chart
        .configure_mesh()
        .x_desc("time in outage (s)")
        .y_desc("m")
        .draw()?;
    for (i, (method, t)) in report.trajectories.iter().enumerate() {
        let errors =
            t.t.iter()
                .zip(t.estimate.iter().zip(&t.truth))
                .map(|(&s, (e, r))| (s, (e[0] - r[0]).hypot(e[1] - r[1])));
        chart.draw_series(LineSeries::new(errors, color(method, i).stroke_width(2)))?;
    }
    figure.present()
}

/// The longest outage duration of a set of per-duration curves: `(seconds, key)`.
fn longest(curves: &BTreeMap<String, BTreeMap<String, Vec<[f64; 2]>>>) -> Option<(f64, String)> {
    curves
        .values()
        .flat_map(|per| per.keys())
        .filter_map(|k| k.parse::<f64>().ok().map(|d| (d, k.clone())))
        .max_by(|a, b| a.0.total_cmp(&b.0))
}

/// Mean horizontal error against time in the longest outage, per method, on a log axis:
/// no correction's hundreds of metres would flatten every other curve onto zero.
fn draw_drift<DB: DrawingBackend>(report: &Report, root: DrawingArea<DB, Shift>) -> DrawResult<DB> {
    root.fill(&WHITE)?;
    let Some((duration, key)) = longest(&report.drift_curve) else {
        return Ok(());
    };
    let values = || {
        report
            .drift_curve
            .values()
            .filter_map(|per| per.get(&key))
            .flatten()
            .map(|p| p[1])
            .filter(|v| *v > 0.0)
    };
    let top = values().fold(1.0, f64::max);
    let bottom = values().fold(top, f64::min).max(1e-3);
    let n = report
        .windows
        .iter()
        .filter(|w| w.duration == duration)
        .count();
    let mut chart = ChartBuilder::on(&root)
        .caption(
            format!("horizontal error in a {duration:.0} s outage (mean of {n} windows)"),
            ("sans-serif", 22),
        )
        .margin(15)
        .x_label_area_size(40)
        .y_label_area_size(60)
        .build_cartesian_2d(0.0..duration, (bottom * 0.8..top * 1.25).log_scale())?;
    chart
        .configure_mesh()
        .x_desc("time in outage (s)")
        .y_desc("horizontal error (m)")
        .draw()?;
    for (i, (method, per)) in report.drift_curve.iter().enumerate() {
        let Some(curve) = per.get(&key) else { continue };
        let c = color(method, i);
        chart
            .draw_series(LineSeries::new(
                curve.iter().map(|p| (p[0], p[1].max(bottom))),
                c.stroke_width(2),
            ))?
            .label(method.as_str())
            .legend(line_key(c));
    }
    legend!(chart, SeriesLabelPosition::LowerRight);
    root.present()
}

/// Mean position NEES against time in the longest outage, per method, with the band a
/// consistent filter's mean over that many windows stays in (chi-square, 95 %).
fn draw_nees<DB: DrawingBackend>(report: &Report, root: DrawingArea<DB, Shift>) -> DrawResult<DB> {
    root.fill(&WHITE)?;
    let Some((duration, key)) = longest(&report.nees_curve) else {
        return Ok(());
    };
    let n = report
        .windows
        .iter()
        .filter(|w| w.duration == duration)
        .count()
        .max(1);
    let (lo, hi) = nees_band(2, n);
    let top = report
        .nees_curve
        .values()
        .filter_map(|per| per.get(&key))
        .flatten()
        .map(|p| p[1])
        .filter(|v| v.is_finite() && *v > 0.0)
        .fold(hi * 2.0, f64::max);
    let mut chart = ChartBuilder::on(&root)
        .caption(
            format!("position NEES in a {duration:.0} s outage (mean of {n} windows)"),
            ("sans-serif", 22),
        )
        .margin(15)
        .x_label_area_size(40)
        .y_label_area_size(60)
        .build_cartesian_2d(0.0..duration, (lo.min(0.1) * 0.5..top * 1.25).log_scale())?;
    chart
        .configure_mesh()
        .x_desc("time in outage (s)")
        .y_desc("NEES (2 dof)")
        .draw()?;
    for bound in [lo, hi] {
        chart.draw_series(DashedLineSeries::new(
            [(0.0, bound), (duration, bound)],
            6,
            4,
            BLACK.stroke_width(1),
        ))?;
    }
    for (i, (method, per)) in report.nees_curve.iter().enumerate() {
        let Some(curve) = per.get(&key) else { continue };
        let c = color(method, i);
        chart
            .draw_series(LineSeries::new(
                curve
                    .iter()
                    .filter(|p| p[1].is_finite() && p[1] > 0.0)
                    .map(|p| (p[0], p[1])),
                c.stroke_width(2),
            ))?
            .label(method.as_str())
            .legend(line_key(c));
    }
    legend!(chart, SeriesLabelPosition::UpperLeft);
    root.present()
}

/// The 95 % band of the mean of `n` independent NEES of `dof` degrees of freedom:
/// `χ²(n dof) / n` at 2.5 % and 97.5 % (Wilson-Hilferty).
pub(crate) fn nees_band(dof: usize, n: usize) -> (f64, f64) {
    let k = (dof * n) as f64;
    let z = 1.959_964;
    let q = |z: f64| {
        let a = 2.0 / (9.0 * k);
        k * (1.0 - a + z * a.sqrt()).powi(3)
    };
    (q(-z) / n as f64, q(z) / n as f64)
}

/// The Stanford diagram: error against protection level of the outage poses, log axes,
/// with the diagonal (above it the level held) and the alert limit.
fn draw_stanford<DB: DrawingBackend>(
    report: &Report,
    root: DrawingArea<DB, Shift>,
) -> DrawResult<DB> {
    root.fill(&WHITE)?;
    let points = || report.stanford.values().flatten();
    let positive = |v: f64| v.is_finite() && v > 0.0;
    let top = points()
        .flat_map(|p| [p[0], p[1]])
        .filter(|v| positive(*v))
        .fold(report.integrity.alert_limit_m * 2.0, f64::max)
        * 1.5;
    let bottom = points()
        .flat_map(|p| [p[0], p[1]])
        .filter(|v| positive(*v))
        .fold(report.integrity.alert_limit_m, f64::min)
        .max(1e-3)
        * 0.7;
    let mut chart = ChartBuilder::on(&root)
        .caption(
            format!(
                "Stanford diagram (risk {}, alert limit {} m)",
                report.integrity.risk, report.integrity.alert_limit_m
            ),
            ("sans-serif", 22),
        )
        .margin(15)
        .x_label_area_size(40)
        .y_label_area_size(60)
        .build_cartesian_2d((bottom..top).log_scale(), (bottom..top).log_scale())?;
    chart
        .configure_mesh()
        .x_desc("horizontal error (m)")
        .y_desc("protection level (m)")
        .draw()?;
    chart.draw_series(LineSeries::new(
        [(bottom, bottom), (top, top)],
        BLACK.stroke_width(1),
    ))?;
    let al = report.integrity.alert_limit_m;
    for line in [[(bottom, al), (top, al)], [(al, bottom), (al, top)]] {
        chart.draw_series(DashedLineSeries::new(line, 6, 4, RED.stroke_width(1)))?;
    }
    for (i, (method, pts)) in report.stanford.iter().enumerate() {
        let c = color(method, i);
        chart
            .draw_series(
                pts.iter()
                    .filter(|p| positive(p[0]) && positive(p[1]))
                    .map(|p| {
                        Circle::new(
                            (p[0].clamp(bottom, top), p[1].clamp(bottom, top)),
                            2,
                            c.mix(0.5).filled(),
                        )
                    }),
            )?
            .label(method.as_str())
            .legend(move |(x, y)| Circle::new((x + 10, y), 4, c.filled()));
    }
    legend!(chart, SeriesLabelPosition::UpperLeft);
    root.present()
}

/// Fig. 2: expected against empirical coverage per axis, per method with a variance.
fn draw_calibration<DB: DrawingBackend>(
    report: &Report,
    root: DrawingArea<DB, Shift>,
) -> DrawResult<DB> {
    root.fill(&WHITE)?;
    let panels = root.split_evenly((1, 2));
    for (panel, axis) in panels.iter().zip(["vx", "vy"]) {
        let mut chart = ChartBuilder::on(panel)
            .caption(format!("calibration of {axis}"), ("sans-serif", 22))
            .margin(15)
            .x_label_area_size(40)
            .y_label_area_size(50)
            .build_cartesian_2d(0.0..1.0, 0.0..1.0)?;
        chart
            .configure_mesh()
            .x_desc("expected coverage")
            .y_desc("empirical coverage")
            .draw()?;
        chart
            .draw_series(DashedLineSeries::new(
                [(0.0, 0.0), (1.0, 1.0)],
                6,
                4,
                BLACK.stroke_width(1),
            ))?
            .label("ideal")
            .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], BLACK));
        for (i, (method, per)) in report.calibration.iter().enumerate() {
            let Some(cal) = per.get(axis) else { continue };
            let c = color(method, i);
            let points: Vec<(f64, f64)> = cal
                .levels
                .iter()
                .copied()
                .zip(cal.coverage.iter().copied())
                .collect();
            chart
                .draw_series(LineSeries::new(points.clone(), c.stroke_width(2)))?
                .label(format!("{method} (r = {:.2})", cal.pearson_r))
                .legend(line_key(c));
            chart.draw_series(points.iter().map(|&p| Circle::new(p, 3, c.filled())))?;
        }
        legend!(chart, SeriesLabelPosition::UpperLeft);
    }
    root.present()
}

/// Writes one figure as `<name>.svg` and `<name>.png` into `$dir`, pushing the paths.
macro_rules! figure {
    ($dir:expr, $name:literal, $report:expr, $draw:ident, $written:expr) => {{
        let plot_err = |e: String| EvalError::Plot(format!("{}: {e}", $name));
        let path = $dir.join(concat!($name, ".svg"));
        $draw($report, SVGBackend::new(&path, SIZE).into_drawing_area())
            .map_err(|e| plot_err(e.to_string()))?;
        $written.push(path);
        let path = $dir.join(concat!($name, ".png"));
        $draw($report, BitMapBackend::new(&path, SIZE).into_drawing_area())
            .map_err(|e| plot_err(e.to_string()))?;
        $written.push(path);
    }};
}

/// Writes `report.md`, `report.json` and the figures into `dir` (created); returns the
/// files written.
pub fn write_report(report: &Report, dir: &Path) -> Result<Vec<PathBuf>, EvalError> {
    register_font();
    let io = |path: &Path, e: std::io::Error| EvalError::Io(format!("{}: {e}", path.display()));
    std::fs::create_dir_all(dir).map_err(|e| io(dir, e))?;
    let mut written = Vec::new();
    let md = dir.join("report.md");
    std::fs::write(&md, report.markdown_document()).map_err(|e| io(&md, e))?;
    written.push(md);
    let json = dir.join("report.json");
    let text = serde_json::to_string_pretty(report).map_err(|e| EvalError::Io(e.to_string()))?;
    std::fs::write(&json, text).map_err(|e| io(&json, e))?;
    written.push(json);
    figure!(dir, "trajectory", report, draw_trajectory, written);
    figure!(dir, "drift", report, draw_drift, written);
    figure!(dir, "nees", report, draw_nees, written);
    figure!(dir, "stanford", report, draw_stanford, written);
    figure!(dir, "calibration", report, draw_calibration, written);
    Ok(written)
}
