//! Reading one ReV-StED input file: the column plan for each drive file,
//! the row loop, and the per-row conversion to SI units and ISO 8855 signs.

use std::fs::File;
use std::path::Path;

use nalgebra::{UnitQuaternion, Vector2, Vector3};

use super::columns::{Header, Layout};
use super::error::{ImportError, TimeColumn};
use super::options::{ImportOptions, LateralSign, YawConvention};
use crate::drive::ValueProblem;
use crate::drive::csv::{Next, Rows, parse_value};
use crate::drive::format::{Record, TruthSample};
use crate::geo::{EnuFrame, Geodetic};
use crate::sensors::{ExternalVelocitySample, GnssSample, ImuSample, OnboardSample};
use crate::units::{deg_to_rad, g_to_mps2, kmh_to_mps, kpa_to_pa};

/// Unix time of the GPS epoch, 1980-01-06T00:00:00Z (s).
pub const GPS_EPOCH_UNIX_S: f64 = 315_964_800.0;

/// GPS week and milliseconds to seconds on the Unix epoch *without* leap
/// seconds (see `docs/revsted.md`, "Time"). With integral inputs every term
/// is an exact integer in f64, so the single division rounds correctly.
pub fn gps_time_s(week: f64, msec: f64) -> f64 {
    (GPS_EPOCH_UNIX_S * 1000.0 + week * 604_800_000.0 + msec) / 1000.0
}

/// State shared by all input files of one import.
pub(super) struct Context<'a> {
    pub opts: &'a ImportOptions,
    /// The ENU frame: about the first position seen (a GNSS fix if the row
    /// has one, else the INS position).
    pub frame: Option<EnuFrame>,
    /// How heights were made ellipsoidal, per file.
    pub height_notes: Vec<String>,
    /// A position of the file being read has been converted.
    pub heights_used: bool,
}

/// What the heights of one input file are measured from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum Heights {
    /// MSL plus the file's `undulation` column: ellipsoidal.
    UndulationColumn,
    /// MSL plus `--geoid-undulation`: ellipsoidal.
    UndulationOption,
    /// MSL as given (no undulation known).
    Msl,
}

impl Context<'_> {
    /// ENU of a geodetic point; the first point seen becomes the origin.
    fn enu(&mut self, lat: f64, lon: f64, alt: f64) -> Vector3<f64> {
        self.heights_used = true;
        let g = Geodetic {
            lat_deg: lat,
            lon_deg: lon,
            alt_m: alt,
        };
        self.frame
            .get_or_insert_with(|| EnuFrame::new(g))
            .to_enu(&g)
    }

    /// The height to convert: MSL plus the row's undulation (when the file
    /// has the column), else plus `--geoid-undulation`, else MSL as given
    /// (recorded as `origin.alt_ref` "msl").
    fn height(&self, msl: f64, undulation: Option<f64>) -> f64 {
        match undulation {
            Some(n) => msl + n,
            None => msl + self.opts.geoid_undulation_m.unwrap_or(0.0),
        }
    }
}

/// One row of an input file.
struct Row<'a> {
    file: &'a str,
    header: &'a Header,
    record: &'a csv::ByteRecord,
    row: u64,
}

impl Row<'_> {
    fn bad(&self, idx: usize, problem: ValueProblem) -> ImportError {
        ImportError::BadValue {
            file: self.file.into(),
            row: self.row,
            column: self.header.names[idx].clone(),
            value: String::from_utf8_lossy(self.record.get(idx).unwrap_or_default()).into_owned(),
            problem,
        }
    }

    /// A cell: `None` when empty or `NaN` (a missing value), an error when
    /// neither a number nor missing.
    fn cell(&self, idx: usize) -> Result<Option<f64>, ImportError> {
        let raw = self.record.get(idx).unwrap_or_default();
        match parse_value(raw) {
            Ok(v) => Ok(Some(v)),
            Err(ValueProblem::Empty) => Ok(None),
            Err(ValueProblem::NonFinite) if is_nan(raw) => Ok(None),
            Err(problem) => Err(self.bad(idx, problem)),
        }
    }

    /// A time cell: it must be a finite number (empty and `NaN` are errors).
    fn time_cell(&self, idx: usize, column: &'static str) -> Result<f64, ImportError> {
        match parse_value(self.record.get(idx).unwrap_or_default()) {
            Ok(v) => Ok(v),
            Err(ValueProblem::Empty) => Err(ImportError::EmptyTime {
                file: self.file.into(),
                row: self.row,
                column,
            }),
            Err(problem) => Err(self.bad(idx, problem)),
        }
    }

    /// Several cells, or `Missing` with the first empty one.
    fn cells<const N: usize>(&self, idx: [usize; N]) -> Result<Cells<N>, ImportError> {
        let mut out = [0.0; N];
        for (o, &i) in out.iter_mut().zip(&idx) {
            match self.cell(i)? {
                Some(v) => *o = v,
                None => return Ok(Cells::Missing(i)),
            }
        }
        Ok(Cells::Values(out))
    }
}

/// Whether a cell that [`parse_value`] calls non-finite is a `NaN`.
fn is_nan(raw: &[u8]) -> bool {
    std::str::from_utf8(raw)
        .ok()
        .and_then(|s| s.parse::<f64>().ok())
        .is_some_and(f64::is_nan)
}

enum Cells<const N: usize> {
    Values([f64; N]),
    Missing(usize),
}

/// What a converter made of one row.
enum Step<T> {
    /// A sample.
    Sample(T),
    /// Nothing new in this row (a GNSS fix held from an earlier row).
    Nothing,
    /// A needed cell (this column) is empty: the drive file is left out.
    Missing(usize),
}

impl<T> Step<T> {
    fn from_cells<const N: usize>(cells: Cells<N>, f: impl FnOnce([f64; N]) -> T) -> Step<T> {
        match cells {
            Cells::Values(v) => Step::Sample(f(v)),
            Cells::Missing(i) => Step::Missing(i),
        }
    }
}

/// Turns rows of one input file into samples of one drive file.
trait Convert {
    type Sample: Record;
    fn convert(
        &mut self,
        r: &Row,
        t: f64,
        ctx: &mut Context,
    ) -> Result<Step<Self::Sample>, ImportError>;
}

/// Positions of the named columns; `Err` lists the missing ones, `Ok(None)`
/// means none of them is there (the file does not carry that sensor).
fn find<const N: usize>(h: &Header, names: [&str; N]) -> Result<Option<[usize; N]>, Vec<String>> {
    let idx = names.map(|n| h.get(n));
    if idx.iter().all(Option::is_none) {
        return Ok(None);
    }
    let missing: Vec<String> = names
        .iter()
        .zip(&idx)
        .filter(|(_, i)| i.is_none())
        .map(|(n, _)| (*n).to_owned())
        .collect();
    if missing.is_empty() {
        Ok(Some(idx.map(Option::unwrap_or_default)))
    } else {
        Err(missing)
    }
}

/// Like [`find`], but only all-or-nothing.
fn find_all<const N: usize>(h: &Header, names: [&str; N]) -> Option<[usize; N]> {
    find(h, names).ok().flatten()
}

struct OsdConv {
    /// speedo, steering, yaw rate, lateral acceleration, brake, fl, fr, rl, rr.
    cols: [usize; 9],
    lat_sign: f64,
}

impl Convert for OsdConv {
    type Sample = OnboardSample;
    fn convert(
        &mut self,
        r: &Row,
        t: f64,
        _: &mut Context,
    ) -> Result<Step<OnboardSample>, ImportError> {
        Ok(Step::from_cells(
            r.cells(self.cols)?,
            |[speedo, steer, yaw, lat, brake, fl, fr, rl, rr]| OnboardSample {
                t,
                speedometer: kmh_to_mps(speedo),
                steering_wheel_angle: deg_to_rad(steer),
                yaw_rate: deg_to_rad(yaw),
                lateral_acceleration: self.lat_sign * lat,
                brake_pressure: kpa_to_pa(brake),
                wheel_speed_fl: kmh_to_mps(fl),
                wheel_speed_fr: kmh_to_mps(fr),
                wheel_speed_rl: kmh_to_mps(rl),
                wheel_speed_rr: kmh_to_mps(rr),
            },
        ))
    }
}

struct ImuConv {
    /// acc_body_hr x, y, z; rate_body_hr x, y, z.
    cols: [usize; 6],
}

impl Convert for ImuConv {
    type Sample = ImuSample;
    fn convert(
        &mut self,
        r: &Row,
        t: f64,
        _: &mut Context,
    ) -> Result<Step<ImuSample>, ImportError> {
        Ok(Step::from_cells(
            r.cells(self.cols)?,
            |[ax, ay, az, wx, wy, wz]| ImuSample {
                t,
                accel: Vector3::new(g_to_mps2(ax), g_to_mps2(ay), g_to_mps2(az)),
                gyro: Vector3::new(deg_to_rad(wx), deg_to_rad(wy), deg_to_rad(wz)),
            },
        ))
    }
}

/// The receiver's rate is below the row rate, so a fix repeats over rows;
/// each fix is emitted once, at its own time when the file has it (bag),
/// else at the row where it first appears (merged).
struct GnssConv {
    /// lat, lon, height, stddev lat, stddev long, stddev height.
    cols: [usize; 6],
    undulation: Option<usize>,
    /// GPS week and ms of the fix.
    fix_time: Option<[usize; 2]>,
    /// Where `t` comes from.
    time: TimeColumn,
    last_fix_time: Option<f64>,
    last_values: Option<[f64; 6]>,
    last_t: f64,
}

impl Convert for GnssConv {
    type Sample = GnssSample;
    fn convert(
        &mut self,
        r: &Row,
        t: f64,
        ctx: &mut Context,
    ) -> Result<Step<GnssSample>, ImportError> {
        let v = match r.cells(self.cols)? {
            Cells::Values(v) => v,
            Cells::Missing(i) => return Ok(Step::Missing(i)),
        };
        // An empty undulation is missing like any other cell, not 0.
        let undulation = match self.undulation {
            Some(i) => match r.cells([i])? {
                Cells::Values([n]) => Some(n),
                Cells::Missing(i) => return Ok(Step::Missing(i)),
            },
            None => None,
        };
        let fix_t = match self.fix_time {
            None if self.last_values == Some(v) => return Ok(Step::Nothing),
            None => t,
            Some(cols) => match r.cells(cols)? {
                Cells::Missing(i) => return Ok(Step::Missing(i)),
                Cells::Values([week, msec]) => {
                    let ft = gps_time_s(week, msec);
                    if self.last_fix_time == Some(ft) {
                        return Ok(Step::Nothing);
                    }
                    ft
                }
            },
        };
        if fix_t <= self.last_t {
            return Err(ImportError::TimeNotIncreasing {
                file: r.file.into(),
                row: r.row,
                column: self.time,
                t: fix_t,
                previous: self.last_t,
            });
        }
        self.last_t = fix_t;
        self.last_fix_time = Some(fix_t);
        self.last_values = Some(v);
        let [lat, lon, h, s_lat, s_lon, s_h] = v;
        let h = ctx.height(h, undulation);
        Ok(Step::Sample(GnssSample {
            t: fix_t,
            position: ctx.enu(lat, lon, h),
            sigma: Vector3::new(s_lon, s_lat, s_h),
        }))
    }
}

enum CorrevitCols {
    /// Velocity already at the CoG.
    Cog([usize; 2]),
    /// Velocity at the sensor (x, y, and `rate_hor_z`), moved to the CoG.
    Poi([usize; 3]),
}

struct CorrevitConv {
    cols: CorrevitCols,
    /// Sensor position relative to the CoG (m).
    lever_arm: Vector3<f64>,
    /// The raw lateral velocity has been exactly 0 in every row so far.
    vy_all_zero: bool,
}

impl Convert for CorrevitConv {
    type Sample = ExternalVelocitySample;
    fn convert(
        &mut self,
        r: &Row,
        t: f64,
        _: &mut Context,
    ) -> Result<Step<ExternalVelocitySample>, ImportError> {
        let sample = |velocity| ExternalVelocitySample { t, velocity };
        Ok(match self.cols {
            CorrevitCols::Cog(cols) => {
                Step::from_cells(r.cells(cols)?, |[x, y]| sample(Vector2::new(x, y)))
            }
            CorrevitCols::Poi(cols) => Step::from_cells(r.cells(cols)?, |[x, y, w]| {
                self.vy_all_zero &= y == 0.0;
                // Planar rigid body: v_cog = v_poi - w x r.
                let (w, arm) = (deg_to_rad(w), self.lever_arm);
                sample(Vector2::new(x + w * arm.y, y - w * arm.x))
            }),
        })
    }
}

enum TruthVel {
    /// `INS_velCOG_hor_x/y/z`, already at the CoG.
    Cog([usize; 3]),
    /// `ins_vel_hor_x/y/z` and `rate_hor_z` at the ADMA point.
    Ins([usize; 4]),
}

struct TruthConv {
    /// lat, lon, height, roll, pitch, yaw.
    cols: [usize; 6],
    undulation: Option<usize>,
    vel: TruthVel,
    /// ADMA point relative to the CoG (m).
    lever_arm: Vector3<f64>,
    yaw_convention: YawConvention,
}

impl Convert for TruthConv {
    type Sample = TruthSample;
    fn convert(
        &mut self,
        r: &Row,
        t: f64,
        ctx: &mut Context,
    ) -> Result<Step<TruthSample>, ImportError> {
        let [lat, lon, h, roll, pitch, yaw] = match r.cells(self.cols)? {
            Cells::Values(v) => v,
            Cells::Missing(i) => return Ok(Step::Missing(i)),
        };
        let (v_h, yaw_rate) = match self.vel {
            TruthVel::Cog(cols) => match r.cells(cols)? {
                Cells::Values(v) => (Vector3::from(v), None),
                Cells::Missing(i) => return Ok(Step::Missing(i)),
            },
            TruthVel::Ins(cols) => match r.cells(cols)? {
                Cells::Values([x, y, z, w]) => (Vector3::new(x, y, z), Some(w)),
                Cells::Missing(i) => return Ok(Step::Missing(i)),
            },
        };
        let undulation = match self.undulation {
            Some(i) => match r.cells([i])? {
                Cells::Values([n]) => Some(n),
                Cells::Missing(i) => return Ok(Step::Missing(i)),
            },
            None => None,
        };
        let (roll, pitch) = (deg_to_rad(roll), deg_to_rad(pitch));
        let yaw = self.yaw_convention.enu_yaw(yaw);
        let q = UnitQuaternion::from_euler_angles(roll, pitch, yaw);
        let h = ctx.height(h, undulation);
        // The INS solution is at the ADMA point: CoG = p - R r.
        let position = ctx.enu(lat, lon, h) - q * self.lever_arm;
        let mut v_h = v_h;
        if let Some(w) = yaw_rate {
            // Lever arm in the horizontal frame, then v_cog = v - w x r (planar).
            let r_h = UnitQuaternion::from_euler_angles(roll, pitch, 0.0) * self.lever_arm;
            let w = deg_to_rad(w);
            v_h.x += w * r_h.y;
            v_h.y -= w * r_h.x;
        }
        Ok(Step::Sample(TruthSample {
            t,
            position,
            orientation: q,
            velocity: UnitQuaternion::from_euler_angles(0.0, 0.0, yaw) * v_h,
            velocity_h: v_h.xy(),
        }))
    }
}

/// What one input file produced for one drive file.
pub(super) enum Produced<T> {
    /// The file does not carry this sensor.
    Absent,
    /// It does, but the drive file is left out (missing column, empty cell).
    Omitted(String),
    /// Samples, the input row of the first one and where `t` comes from.
    Samples {
        first_row: u64,
        time: TimeColumn,
        samples: Vec<T>,
    },
}

/// One drive file being built from one input file.
enum Builder<C: Convert> {
    Absent,
    Omitted(String),
    Active {
        conv: C,
        samples: Vec<C::Sample>,
        first_row: u64,
        time: TimeColumn,
    },
}

impl<C: Convert> Builder<C> {
    fn new(file: &str, plan: Result<Option<C>, Vec<String>>, time: TimeColumn) -> Self {
        match plan {
            Ok(None) => Builder::Absent,
            Ok(Some(conv)) => Builder::Active {
                conv,
                samples: Vec::new(),
                first_row: 0,
                time,
            },
            Err(missing) => {
                Builder::Omitted(format!("{file}: missing column(s) {}", missing.join(", ")))
            }
        }
    }

    fn push(&mut self, r: &Row, t: f64, ctx: &mut Context) -> Result<(), ImportError> {
        let Builder::Active {
            conv,
            samples,
            first_row,
            ..
        } = self
        else {
            return Ok(());
        };
        match conv.convert(r, t, ctx)? {
            Step::Sample(s) => {
                if samples.is_empty() {
                    *first_row = r.row;
                }
                samples.push(s);
            }
            Step::Nothing => {}
            Step::Missing(i) => {
                *self = Builder::Omitted(format!(
                    "{}: empty `{}` at row {}",
                    r.file, r.header.names[i], r.row
                ));
            }
        }
        Ok(())
    }

    fn conv(&self) -> Option<&C> {
        match self {
            Builder::Active { conv, .. } => Some(conv),
            _ => None,
        }
    }

    fn finish(self) -> Produced<C::Sample> {
        match self {
            Builder::Absent => Produced::Absent,
            Builder::Omitted(reason) => Produced::Omitted(reason),
            Builder::Active {
                samples,
                first_row,
                time,
                ..
            } => Produced::Samples {
                first_row,
                time,
                samples,
            },
        }
    }
}

/// Everything one input file produced.
pub(super) struct FileOutput {
    pub name: String,
    pub layout: Layout,
    pub onboard: Produced<OnboardSample>,
    pub imu: Produced<ImuSample>,
    pub gnss: Produced<GnssSample>,
    pub external_velocity: Produced<ExternalVelocitySample>,
    pub truth: Produced<TruthSample>,
    /// The Correvit velocity came from the sensor's point and its raw
    /// lateral component is exactly 0 in every row.
    pub correvit_vy_all_zero: bool,
    /// What the file's heights are measured from, when it converted any.
    pub heights: Option<Heights>,
    pub notes: Vec<String>,
}

/// Where a layout keeps its time.
#[derive(Clone, Copy)]
enum TimeCols {
    /// `INS_time_sec`, seconds.
    Seconds(usize),
    /// `ins_time_week` and `ins_time_msec`: GPS time of the INS solution.
    Gps { week: usize, msec: usize },
}

impl TimeCols {
    fn find(h: &Header, file: &str) -> Result<TimeCols, ImportError> {
        let get = |column: &'static str| {
            h.get(column).ok_or(ImportError::MissingTime {
                file: file.into(),
                column,
                layout: h.layout.as_str(),
            })
        };
        Ok(match h.layout {
            Layout::Merged => TimeCols::Seconds(get("INS_time_sec")?),
            Layout::RosBag => TimeCols::Gps {
                week: get("ins_time_week")?,
                msec: get("ins_time_msec")?,
            },
        })
    }

    fn column(self) -> TimeColumn {
        match self {
            TimeCols::Seconds(_) => TimeColumn::InsTimeSec,
            TimeCols::Gps { .. } => TimeColumn::InsGpsTime,
        }
    }

    /// The row's time; an empty, `NaN` or non-numeric time cell is an error
    /// naming that cell's column.
    fn read(self, r: &Row) -> Result<f64, ImportError> {
        Ok(match self {
            TimeCols::Seconds(i) => r.time_cell(i, "INS_time_sec")?,
            TimeCols::Gps { week, msec } => gps_time_s(
                r.time_cell(week, "ins_time_week")?,
                r.time_cell(msec, "ins_time_msec")?,
            ),
        })
    }
}

/// The five drive files' builders for one input file.
struct Builders {
    onboard: Builder<OsdConv>,
    imu: Builder<ImuConv>,
    gnss: Builder<GnssConv>,
    external_velocity: Builder<CorrevitConv>,
    truth: Builder<TruthConv>,
}

impl Builders {
    /// Decides, from the header, which drive files this input can give.
    fn plan(
        h: &Header,
        file: &str,
        opts: &ImportOptions,
        time: TimeColumn,
        notes: &mut Vec<String>,
    ) -> Builders {
        let yaw_name = match (h.get("Yawrate_obd"), h.get("yaw_rate")) {
            (Some(_), Some(_)) => {
                notes.push(format!(
                    "{file}: both `Yawrate_obd` and `yaw_rate`: used `Yawrate_obd`"
                ));
                "Yawrate_obd"
            }
            (None, Some(_)) => "yaw_rate",
            _ => "Yawrate_obd",
        };
        let osd = find(
            h,
            [
                "speedo_obd",
                "SW_pos_obd",
                yaw_name,
                "LatAcc_obd",
                "brake_pressure_obd",
                "VelFL_obd",
                "VelFR_obd",
                "VelRL_obd",
                "VelRR_obd",
            ],
        )
        .map(|c| {
            c.map(|cols| OsdConv {
                cols,
                lat_sign: match opts.lat_acc_positive {
                    LateralSign::Right => -1.0,
                    LateralSign::Left => 1.0,
                },
            })
        });
        let imu = find(
            h,
            [
                "acc_body_hr_x",
                "acc_body_hr_y",
                "acc_body_hr_z",
                "rate_body_hr_x",
                "rate_body_hr_y",
                "rate_body_hr_z",
            ],
        )
        .map(|c| c.map(|cols| ImuConv { cols }));
        let undulation = h.get("undulation");
        let gnss = find(
            h,
            [
                "gnss_lat_abs",
                "gnss_long_abs",
                "gnss_height",
                "gnss_stddev_lat",
                "gnss_stddev_long",
                "gnss_stddev_height",
            ],
        )
        .map(|c| {
            c.map(|cols| {
                let fix_time = match h.layout {
                    Layout::Merged => None,
                    Layout::RosBag => find_all(h, ["gnss_time_week", "gnss_time_msec"]),
                };
                GnssConv {
                    cols,
                    undulation,
                    fix_time,
                    time: if fix_time.is_some() {
                        TimeColumn::GnssGpsTime
                    } else {
                        time
                    },
                    last_fix_time: None,
                    last_values: None,
                    last_t: f64::NEG_INFINITY,
                }
            })
        });
        let gnss_time = match &gnss {
            Ok(Some(g)) => g.time,
            _ => time,
        };
        let correvit_cols = match find(h, ["Correvit_Vel_COG_x", "Correvit_Vel_COG_y"]) {
            Ok(Some(c)) => Ok(Some(CorrevitCols::Cog(c))),
            Ok(None) => {
                let [x, y] = match h.layout {
                    Layout::Merged => ["correvit_vel_x_poi", "correvit_vel_y_poi"],
                    Layout::RosBag => ["ext_vel_x_corrected", "ext_vel_y_corrected"],
                };
                // `rate_hor_z` alone does not make a Correvit.
                if h.get(x).is_none() && h.get(y).is_none() {
                    Ok(None)
                } else {
                    find(h, [x, y, "rate_hor_z"]).map(|c| c.map(CorrevitCols::Poi))
                }
            }
            Err(missing) => Err(missing),
        };
        let correvit = correvit_cols.map(|c| {
            c.map(|cols| CorrevitConv {
                cols,
                lever_arm: Vector3::from(opts.correvit_lever_arm_m.unwrap_or_default()),
                vy_all_zero: true,
            })
        });
        let truth = find(
            h,
            [
                "ins_lat_abs",
                "ins_long_abs",
                "ins_height",
                "ins_roll",
                "ins_pitch",
                "ins_yaw",
            ],
        )
        .and_then(|c| {
            let Some(cols) = c else { return Ok(None) };
            let vel = match find_all(
                h,
                ["INS_velCOG_hor_x", "INS_velCOG_hor_y", "INS_velCOG_hor_z"],
            ) {
                Some(c) => TruthVel::Cog(c),
                None => match find_all(
                    h,
                    [
                        "ins_vel_hor_x",
                        "ins_vel_hor_y",
                        "ins_vel_hor_z",
                        "rate_hor_z",
                    ],
                ) {
                    Some(c) => TruthVel::Ins(c),
                    None => {
                        return Err(vec![
                            "INS_velCOG_hor_x/y/z (or ins_vel_hor_x/y/z and rate_hor_z)".to_owned(),
                        ]);
                    }
                },
            };
            Ok(Some(TruthConv {
                cols,
                undulation,
                vel,
                lever_arm: Vector3::from(opts.imu_lever_arm_m.unwrap_or_default()),
                yaw_convention: opts.yaw_convention,
            }))
        });
        if let Ok(Some(CorrevitConv {
            cols: CorrevitCols::Poi(_),
            ..
        })) = &correvit
        {
            notes.push(format!(
                "{file}: Correvit velocity moved from the sensor to the CoG with rate_hor_z"
            ));
        }
        if let Ok(Some(TruthConv {
            vel: TruthVel::Ins(_),
            ..
        })) = &truth
        {
            notes.push(format!(
                "{file}: no INS_velCOG_hor_*: truth velocity from ins_vel_hor_* (ADMA point) moved to the CoG with the IMU lever arm and rate_hor_z"
            ));
        }
        Builders {
            onboard: Builder::new(file, osd, time),
            imu: Builder::new(file, imu, time),
            gnss: Builder::new(file, gnss, gnss_time),
            external_velocity: Builder::new(file, correvit, time),
            truth: Builder::new(file, truth, time),
        }
    }

    fn push(&mut self, r: &Row, t: f64, ctx: &mut Context) -> Result<(), ImportError> {
        self.onboard.push(r, t, ctx)?;
        self.imu.push(r, t, ctx)?;
        // GNSS before truth: a fix on the first row becomes the ENU origin.
        self.gnss.push(r, t, ctx)?;
        self.external_velocity.push(r, t, ctx)?;
        self.truth.push(r, t, ctx)
    }
}

/// A ROS-bag export quotes each data row as one field; the field's content
/// is the real CSV row.
fn unquote_row(
    record: &mut csv::ByteRecord,
    header_len: usize,
    file: &str,
    row: u64,
) -> Result<(), ImportError> {
    if record.len() != 1 || header_len == 1 || !record[0].contains(&b',') {
        return Ok(());
    }
    let inner = record[0].to_vec();
    let mut reader = csv::ReaderBuilder::new()
        .has_headers(false)
        .flexible(true)
        .from_reader(inner.as_slice());
    let mut unquoted = csv::ByteRecord::new();
    reader
        .read_byte_record(&mut unquoted)
        .map_err(|source| ImportError::Csv {
            file: file.into(),
            row,
            source,
        })?;
    *record = unquoted;
    Ok(())
}

/// Reads one input file. Rows are numbered by line (the header is row 0);
/// an empty line is a short row.
pub(super) fn read_input(path: &Path, ctx: &mut Context) -> Result<FileOutput, ImportError> {
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| path.display().to_string());
    let file = name.as_str();
    let reader = File::open(path).map_err(|source| ImportError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    let mut rows = Rows::new(reader);
    let csv_error = |row: u64, source: csv::Error| ImportError::Csv {
        file: file.into(),
        row,
        source,
    };
    let mut record = csv::ByteRecord::new();
    match rows.next(&mut record).map_err(|e| csv_error(0, e))? {
        Next::Record(1) => {}
        _ => return Err(ImportError::NoHeader { file: file.into() }),
    }
    let header = Header::resolve(
        record
            .iter()
            .map(|f| String::from_utf8_lossy(f).into_owned())
            .collect(),
    );
    if !header.has_known_columns() {
        return Err(ImportError::UnknownLayout { file: file.into() });
    }
    // A merged file must not be ambiguous about its columns.
    if header.layout == Layout::Merged
        && let Some(d) = header.duplicates.first()
    {
        return Err(ImportError::DuplicateColumn {
            file: file.into(),
            column: d.clone(),
        });
    }
    let mut notes = Vec::new();
    let unknown = header.unknown_columns();
    if !unknown.is_empty() {
        let msg = format!("{file}: ignored unknown column(s) {}", unknown.join(", "));
        tracing::warn!("{msg}");
        notes.push(msg);
    }
    let time = TimeCols::find(&header, file)?;
    let mut builders = Builders::plan(&header, file, ctx.opts, time.column(), &mut notes);

    ctx.heights_used = false;
    let mut previous_t = f64::NEG_INFINITY;
    loop {
        let row = match rows
            .next(&mut record)
            .map_err(|e| csv_error(rows.line().saturating_sub(1), e))?
        {
            Next::End => break,
            Next::Blank(line) => {
                return Err(ImportError::RowLength {
                    file: file.into(),
                    row: line - 1,
                    expected: header.names.len(),
                    found: 0,
                });
            }
            Next::Record(line) => line - 1,
        };
        unquote_row(&mut record, header.names.len(), file, row)?;
        if record.len() != header.names.len() {
            return Err(ImportError::RowLength {
                file: file.into(),
                row,
                expected: header.names.len(),
                found: record.len(),
            });
        }
        let r = Row {
            file,
            header: &header,
            record: &record,
            row,
        };
        let t = time.read(&r)?;
        if t <= previous_t {
            return Err(ImportError::TimeNotIncreasing {
                file: file.into(),
                row,
                column: time.column(),
                t,
                previous: previous_t,
            });
        }
        previous_t = t;
        builders.push(&r, t, ctx)?;
    }

    let heights = ctx.heights_used.then(|| {
        let (heights, note) = match (header.get("undulation"), ctx.opts.geoid_undulation_m) {
            (Some(_), _) => (
                Heights::UndulationColumn,
                format!("{file}: heights are MSL + the file's `undulation` column (ellipsoidal)"),
            ),
            (None, Some(n)) => (
                Heights::UndulationOption,
                format!("{file}: heights are MSL + {n} m (--geoid-undulation, ellipsoidal)"),
            ),
            (None, None) => (
                Heights::Msl,
                format!(
                    "{file}: heights are MSL as given (no undulation known): origin.alt_ref is \"msl\""
                ),
            ),
        };
        ctx.height_notes.push(note);
        heights
    });
    let correvit_vy_all_zero = builders
        .external_velocity
        .conv()
        .is_some_and(|c| matches!(c.cols, CorrevitCols::Poi(_)) && c.vy_all_zero);
    Ok(FileOutput {
        name: name.clone(),
        layout: header.layout,
        onboard: builders.onboard.finish(),
        imu: builders.imu.finish(),
        gnss: builders.gnss.finish(),
        external_velocity: builders.external_velocity.finish(),
        truth: builders.truth.finish(),
        correvit_vy_all_zero,
        heights,
        notes,
    })
}
