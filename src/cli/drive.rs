//! `driftless drive ...`: inspect and import recorded drives.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use anyhow::{Context, bail};
use clap::{Args, Subcommand};

use driftless::drive::checks::CheckStatus;
use driftless::drive::comma2k19;
use driftless::drive::inspect::{Span, Summary};
use driftless::drive::revsted::{self, ImportOptions, LateralSign, VehicleOptions, YawConvention};
use driftless::drive::{Drive, ImuGrade};

#[derive(Debug, Subcommand)]
pub enum DriveCommand {
    /// Validate a drive folder and print a summary (non-zero exit on an invalid drive).
    Inspect {
        /// The drive folder (holding drive.json).
        dir: PathBuf,
        /// Print the summary as JSON.
        #[arg(long)]
        json: bool,
    },
    /// Convert recorded data into a drive folder.
    Import {
        #[command(subcommand)]
        source: ImportSource,
    },
    /// The GNSS-aided filter's smoothed velocity over a drive (IMU, GNSS and standstills,
    /// no velocity source; a Rauch-Tung-Striebel pass): the fine-tuning target of the
    /// learned sources, written as CSV (t, vx_h, vy_h, their sigmas, and the forward
    /// filter's values).
    Smooth {
        /// The drive folder (holding drive.json).
        dir: PathBuf,
        /// Output CSV file.
        #[arg(long)]
        out: PathBuf,
        /// Seconds between two rows.
        #[arg(long, default_value_t = 0.1, value_parser = parse_positive)]
        every: f64,
    },
}

#[derive(Debug, Subcommand)]
pub enum ImportSource {
    /// ReV-StED CSV files: the merged layout (or subsets such as OBD_Sample.csv)
    /// and the ADMA ROS-bag export (see docs/revsted.md).
    Revsted(Box<RevstedArgs>),
    /// A comma2k19 segment folder (NumPy arrays) with the car's DBC (see
    /// docs/real-drives.md).
    Comma2k19(Box<Comma2k19Args>),
}

#[derive(Debug, Args)]
pub struct Comma2k19Args {
    /// The segment folder (holding processed_log/ and global_pose/).
    segment: PathBuf,
    /// The DBC: a file, or the folder of a known car's DBC files (opendbc's
    /// `CM_ "IMPORT ..."` includes are followed).
    #[arg(long)]
    dbc: PathBuf,
    #[command(flatten)]
    output: OutputArgs,
    /// 1-sigma of a fix, horizontal and vertical (m) [default: the fixes' own scatter
    /// about their local track].
    #[arg(long, value_name = "H,V", value_parser = parse_vec2)]
    gnss_sigma: Option<[f64; 2]>,
    /// Pascal per count of the brake-pressure signal (without it the channel is 0).
    #[arg(long, value_name = "PA", value_parser = parse_positive)]
    brake_pa_per_count: Option<f64>,
    /// Wheelbase (m) [default: the car's published figure].
    #[arg(long, value_name = "M", value_parser = parse_positive)]
    wheelbase: Option<f64>,
    /// Track (m) [default: the car's published figure].
    #[arg(long, value_name = "M", value_parser = parse_positive)]
    track: Option<f64>,
    /// Steering-wheel to road-wheel ratio [default: the car's published figure].
    #[arg(long, value_parser = parse_positive)]
    steering_ratio: Option<f64>,
    /// Import even when a sign-convention check fails (the failure is recorded).
    #[arg(long)]
    skip_checks: bool,
}

/// Parses `h,v` (two numbers > 0).
fn parse_vec2(s: &str) -> Result<[f64; 2], String> {
    let parts: Vec<&str> = s.split(',').map(str::trim).collect();
    let [a, b] = parts.as_slice() else {
        return Err(format!("expected two numbers h,v, found {s:?}"));
    };
    Ok([parse_positive(a)?, parse_positive(b)?])
}

/// Parses `x,y,z` (metres).
fn parse_vec3(s: &str) -> Result<[f64; 3], String> {
    let parts: Vec<&str> = s.split(',').map(str::trim).collect();
    let [x, y, z] = parts.as_slice() else {
        return Err(format!("expected x,y,z, found {s:?}"));
    };
    let num = |p: &str| {
        p.parse::<f64>()
            .ok()
            .filter(|v| v.is_finite())
            .ok_or_else(|| format!("{p:?} is not a finite number"))
    };
    Ok([num(x)?, num(y)?, num(z)?])
}

fn parse_positive(s: &str) -> Result<f64, String> {
    match s.parse::<f64>() {
        Ok(v) if v.is_finite() && v > 0.0 => Ok(v),
        _ => Err(format!("{s:?} is not a number > 0")),
    }
}

fn parse_finite(s: &str) -> Result<f64, String> {
    match s.parse::<f64>() {
        Ok(v) if v.is_finite() => Ok(v),
        _ => Err(format!("{s:?} is not a finite number")),
    }
}

#[derive(Debug, Args)]
pub struct RevstedArgs {
    /// Input CSV files; each contributes the drive files its columns allow,
    /// pieces of one drive file are concatenated in the order given.
    #[arg(required = true)]
    files: Vec<PathBuf>,
    #[command(flatten)]
    output: OutputArgs,
    /// ADMA measurement point (IMU and INS outputs) relative to the CoG, vehicle frame, m [default: 0,0,0].
    #[arg(long, value_name = "X,Y,Z", value_parser = parse_vec3, allow_hyphen_values = true)]
    imu_lever_arm: Option<[f64; 3]>,
    /// Correvit sensor relative to the CoG, m [default: 0,0,0].
    #[arg(long, value_name = "X,Y,Z", value_parser = parse_vec3, allow_hyphen_values = true)]
    correvit_lever_arm: Option<[f64; 3]>,
    /// GNSS antenna relative to the CoG, m [default: 0,0,0].
    #[arg(long, value_name = "X,Y,Z", value_parser = parse_vec3, allow_hyphen_values = true)]
    antenna_lever_arm: Option<[f64; 3]>,
    /// Wheelbase, m [default: 2.7].
    #[arg(long, value_name = "M", value_parser = parse_positive)]
    wheelbase: Option<f64>,
    /// Front track, m [default: 1.55].
    #[arg(long, value_name = "M", value_parser = parse_positive)]
    track_front: Option<f64>,
    /// Rear track, m [default: 1.55].
    #[arg(long, value_name = "M", value_parser = parse_positive)]
    track_rear: Option<f64>,
    /// CoG to front axle, m [default: 1.215].
    #[arg(long, value_name = "M", value_parser = parse_positive)]
    cog_to_front_axle: Option<f64>,
    /// Steering ratio [default: not recorded].
    #[arg(long, value_parser = parse_positive)]
    steering_ratio: Option<f64>,
    /// Vehicle mass, kg [default: not recorded].
    #[arg(long, value_name = "KG", value_parser = parse_positive)]
    mass: Option<f64>,
    /// Nominal wheel radius, m [default: not recorded].
    #[arg(long, value_name = "M", value_parser = parse_positive)]
    wheel_radius: Option<f64>,
    /// IMU grade for drive.json: navigation, tactical, mems, unknown.
    #[arg(long, default_value = "navigation", value_parser = str::parse::<ImuGrade>)]
    imu_grade: ImuGrade,
    /// How ins_yaw is measured: ccw-from-north (the ADMA sample) or cw-from-north (a compass heading).
    #[arg(long, default_value = "ccw-from-north", value_parser = str::parse::<YawConvention>)]
    yaw_convention: YawConvention,
    /// Which way LatAcc_obd is positive: right (OBD_Sample.csv; negated to ISO 8855) or left.
    #[arg(long, default_value = "right", value_parser = str::parse::<LateralSign>)]
    lat_acc_positive: LateralSign,
    /// Geoid undulation, m, added to the MSL heights of merged files (which lack an undulation column).
    #[arg(long, value_name = "M", value_parser = parse_finite, allow_hyphen_values = true)]
    geoid_undulation: Option<f64>,
    /// Import even if a sign-convention check fails (the failure is recorded in drive.json).
    #[arg(long)]
    skip_checks: bool,
}

pub fn run(command: DriveCommand) -> anyhow::Result<()> {
    match command {
        DriveCommand::Inspect { dir, json } => inspect(&dir, json),
        DriveCommand::Smooth { dir, out, every } => smooth(&dir, &out, every),
        DriveCommand::Import {
            source: ImportSource::Revsted(args),
        } => import_revsted(*args),
        DriveCommand::Import {
            source: ImportSource::Comma2k19(args),
        } => import_comma2k19(*args),
    }
}

fn smooth(dir: &Path, out: &Path, every: f64) -> anyhow::Result<()> {
    let drive = Drive::load(dir).with_context(|| format!("reading {}", dir.display()))?;
    let rows = driftless::eval::smooth_drive(&drive, every)?;
    let mut w =
        csv::Writer::from_path(out).with_context(|| format!("writing {}", out.display()))?;
    w.write_record([
        "t",
        "vx_h",
        "vy_h",
        "sigma_vx",
        "sigma_vy",
        "filtered_vx_h",
        "filtered_vy_h",
        "filtered_sigma_vx",
        "filtered_sigma_vy",
    ])?;
    for r in &rows {
        let values = [
            r.t,
            r.v[0],
            r.v[1],
            r.sigma[0],
            r.sigma[1],
            r.filtered[0],
            r.filtered[1],
            r.filtered_sigma[0],
            r.filtered_sigma[1],
        ];
        w.write_record(values.iter().map(|v| format!("{v:.6}")))?;
    }
    w.flush()?;
    let summary = serde_json::json!({
        "drive": drive.meta.name,
        "rows": rows.len(),
        "out": out.display().to_string(),
        "against_truth": driftless::eval::check_against_truth(&drive, &rows),
    });
    println!("{}", serde_json::to_string_pretty(&summary)?);
    Ok(())
}

/// Where an importer writes its drive.
#[derive(Debug, Args)]
pub struct OutputArgs {
    /// Output drive folder (created; must be empty unless --force).
    #[arg(long)]
    out: PathBuf,
    /// Drive name [default: the output folder's name].
    #[arg(long)]
    name: Option<String>,
    /// Replace an existing --out folder as a whole (only once the new drive is written).
    #[arg(long)]
    force: bool,
}

impl OutputArgs {
    /// Refuses a non-empty `--out` unless `--force`; the drive name: `--name` or the
    /// folder's.
    fn name(&self) -> anyhow::Result<String> {
        output(&self.out, self.force, self.name.clone())
    }
}

fn output(out: &Path, force: bool, name: Option<String>) -> anyhow::Result<String> {
    if out.exists() {
        let non_empty = std::fs::read_dir(out)
            .with_context(|| format!("cannot read {}", out.display()))?
            .next()
            .is_some();
        if non_empty && !force {
            bail!("{} is not empty (use --force to overwrite)", out.display());
        }
    }
    match name {
        Some(n) => Ok(n),
        None => out
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .context("cannot take a drive name from --out; give --name"),
    }
}

fn import_comma2k19(a: Comma2k19Args) -> anyhow::Result<()> {
    let name = a.output.name()?;
    let out = &a.output.out;
    let mut opts = comma2k19::ImportOptions::new(name, &a.dbc);
    opts.gnss_sigma_m = a.gnss_sigma;
    opts.brake_pa_per_count = a.brake_pa_per_count;
    opts.wheelbase_m = a.wheelbase;
    opts.track_m = a.track;
    opts.steering_ratio = a.steering_ratio;
    opts.skip_checks = a.skip_checks;
    let (drive, found) = comma2k19::import(&a.segment, &opts).context("comma2k19 import failed")?;
    drive
        .write(out)
        .with_context(|| format!("cannot write the drive to {}", out.display()))?;
    let m = &found.mount;
    println!(
        "wrote {}: {}",
        out.display(),
        drive
            .present()
            .iter()
            .map(|k| k.file_name())
            .collect::<Vec<_>>()
            .join(", ")
    );
    println!(
        "IMU mount roll {:.2} pitch {:.2} yaw {:.2} deg (1-sigma {:.2} {:.2} {:.2}); onboard delay {}; GNSS logged {:.0} ms after its epoch",
        m.rpy[0].to_degrees(),
        m.rpy[1].to_degrees(),
        m.rpy[2].to_degrees(),
        m.sigma[0].to_degrees(),
        m.sigma[1].to_degrees(),
        m.sigma[2].to_degrees(),
        found
            .onboard_delay_s
            .map_or("not observable".to_owned(), |d| format!(
                "{:.0} ms",
                d * 1e3
            )),
        found.gnss_latency_s * 1e3
    );
    Ok(())
}

fn inspect(dir: &Path, json: bool) -> anyhow::Result<()> {
    let drive = Drive::load(dir).with_context(|| format!("invalid drive {}", dir.display()))?;
    let summary = Summary::of(&drive);
    if json {
        println!("{}", serde_json::to_string_pretty(&summary)?);
    } else {
        print!("{}", render(&summary));
    }
    Ok(())
}

fn span(s: &Span) -> String {
    format!("{:.3} .. {:.3} s ({:.2} s)", s.start, s.end, s.duration)
}

/// The human-readable summary.
fn render(s: &Summary) -> String {
    let mut o = String::new();
    // Writing to a String cannot fail.
    let _ = writeln!(
        o,
        "drive       {} ({}), IMU grade {}",
        s.name, s.source_kind, s.imu_grade
    );
    if let Some(sp) = &s.span {
        let _ = writeln!(o, "time        {}", span(sp));
    }
    let _ = writeln!(o, "files");
    for f in &s.files {
        let rate = |r: Option<f64>| r.map_or("-".to_owned(), |r| format!("{r:.2} Hz"));
        let gaps = match &f.gaps.longest {
            None => "no gaps".to_owned(),
            Some(g) => format!(
                "{} gaps, longest {:.3} s after {:.3} s",
                f.gaps.count, g.duration, g.start
            ),
        };
        let _ = writeln!(
            o,
            "  {:<13} {:>8} rows  {}  nominal {}, measured {}, {}",
            f.file,
            f.rows,
            f.span.as_ref().map_or("(empty)".to_owned(), span),
            rate(f.nominal_rate_hz),
            rate(f.measured_rate_hz),
            gaps
        );
    }
    let _ = writeln!(o, "channels    {}", s.channels.join(" "));
    match &s.standstill {
        None => {
            let _ = writeln!(o, "standstill  - (no osd.csv or truth.csv)");
        }
        Some(st) => {
            let _ = writeln!(
                o,
                "standstill  {} period(s), from {}",
                st.periods.len(),
                st.source
            );
            for p in &st.periods {
                let _ = writeln!(o, "  {}", span(p));
            }
        }
    }
    for (label, range) in [("speed", &s.speed), ("yaw rate", &s.yaw_rate)] {
        if let Some(r) = range {
            let _ = writeln!(
                o,
                "{label:<11} {:.3} .. {:.3} {} ({})",
                r.min, r.max, r.unit, r.source
            );
        }
    }
    if let Some(d) = s.truth_distance_m {
        let _ = writeln!(o, "distance    {d:.1} m (truth.csv)");
    }
    if !s.checks.is_empty() {
        let _ = writeln!(o, "checks");
        for c in &s.checks {
            let status = match c.status {
                CheckStatus::Pass => "pass",
                CheckStatus::Fail => "FAIL",
                CheckStatus::Skipped => "skip",
            };
            let _ = writeln!(o, "  {status}  {:<31} {}", c.name, c.detail);
        }
    }
    o
}

fn import_revsted(a: RevstedArgs) -> anyhow::Result<()> {
    let name = a.output.name()?;
    let out = &a.output.out;
    let opts = ImportOptions {
        name,
        imu_lever_arm_m: a.imu_lever_arm,
        correvit_lever_arm_m: a.correvit_lever_arm,
        antenna_lever_arm_m: a.antenna_lever_arm,
        vehicle: VehicleOptions {
            wheelbase_m: a.wheelbase,
            track_front_m: a.track_front,
            track_rear_m: a.track_rear,
            cog_to_front_axle_m: a.cog_to_front_axle,
            steering_ratio: a.steering_ratio,
            mass_kg: a.mass,
            wheel_radius_m: a.wheel_radius,
        },
        imu_grade: a.imu_grade,
        yaw_convention: a.yaw_convention,
        lat_acc_positive: a.lat_acc_positive,
        geoid_undulation_m: a.geoid_undulation,
        skip_checks: a.skip_checks,
    };
    let drive = revsted::import(&a.files, &opts).context("ReV-StED import failed")?;
    drive
        .write(out)
        .with_context(|| format!("cannot write the drive to {}", out.display()))?;
    let files: Vec<String> = drive
        .present()
        .iter()
        .map(|k| {
            format!(
                "{k} ({} Hz)",
                drive
                    .meta
                    .rates_hz
                    .get(k.stem())
                    .copied()
                    .unwrap_or_default()
            )
        })
        .collect();
    println!("wrote {}: {}", out.display(), files.join(", "));
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn vec3() {
        assert_eq!(parse_vec3("-1.9,0, 0.1"), Ok([-1.9, 0.0, 0.1]));
        assert!(parse_vec3("1,2").is_err());
        assert!(parse_vec3("1,2,x").is_err());
        assert!(parse_vec3("1,2,inf").is_err());
    }
}
