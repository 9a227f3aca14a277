//! Strict reading and exact writing of drive CSV files.
//!
//! The reader finds columns by name, demands every column exactly once and
//! nothing else, and refuses empty, non-numeric and non-finite cells, a `t`
//! that does not strictly increase and a file without data rows. Nothing is
//! repaired: a drive that loads is a drive whose every number was in the
//! file.

use std::fs::File;
use std::io::{BufWriter, Read, Write};
use std::path::Path;

use super::error::{DriveError, ValueProblem};
use super::format::{FileKind, QUATERNION_NORM_TOLERANCE, Record};

fn io_error(path: &Path, source: std::io::Error) -> DriveError {
    DriveError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// Parses one cell. Rust's `f64` parser also accepts `inf` and `NaN`, which
/// the format forbids, hence the separate finiteness check.
pub(crate) fn parse_value(cell: &[u8]) -> Result<f64, ValueProblem> {
    if cell.is_empty() {
        return Err(ValueProblem::Empty);
    }
    let text = std::str::from_utf8(cell).map_err(|_| ValueProblem::NonNumeric)?;
    let v: f64 = text.parse().map_err(|_| ValueProblem::NonNumeric)?;
    if v.is_finite() {
        Ok(v)
    } else {
        Err(ValueProblem::NonFinite)
    }
}

/// Passes bytes through to the CSV parser and keeps a copy of those it has
/// not finished with, so that [`Rows`] can see what the parser skips.
struct Keep<R> {
    inner: R,
    kept: Vec<u8>,
}

impl<R: Read> Read for Keep<R> {
    fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
        let n = self.inner.read(buf)?;
        self.kept.extend_from_slice(&buf[..n]);
        Ok(n)
    }
}

/// What [`Rows::next`] found.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Next {
    /// A record starting on this 1-based line.
    Record(u64),
    /// An empty line (csv-core would skip it silently), 1-based.
    Blank(u64),
    /// The end of the file.
    End,
}

/// A CSV reader that numbers records by the line they start on and
/// reports empty lines instead of skipping them.
pub(crate) struct Rows<R> {
    csv: ::csv::Reader<Keep<R>>,
    /// File offset of `kept[0]`.
    kept_start: u64,
    /// File offset up to which lines have been counted.
    scanned: u64,
    /// 1-based line of the byte at `scanned`.
    line: u64,
    /// The byte before `scanned`.
    prev: Option<u8>,
}

/// Kept bytes the parser is done with are dropped in blocks of this size
/// (not per record, which would move the buffer for every row).
const KEEP_COMPACT: usize = 1 << 16;

impl<R: Read> Rows<R> {
    /// Reads `inner` with every row's length free (checked by the caller).
    pub(crate) fn new(inner: R) -> Rows<R> {
        Rows {
            csv: ::csv::ReaderBuilder::new()
                .has_headers(false)
                .flexible(true)
                .from_reader(Keep {
                    inner,
                    kept: Vec::new(),
                }),
            kept_start: 0,
            scanned: 0,
            line: 1,
            prev: None,
        }
    }

    /// The line the reader is at (for errors of the parser).
    pub(crate) fn line(&self) -> u64 {
        self.line
    }

    /// Reads the next record into `record`: csv-core skips empty lines, so
    /// the bytes between the end of the previous record and this one are
    /// looked at here.
    pub(crate) fn next(&mut self, record: &mut ::csv::ByteRecord) -> Result<Next, ::csv::Error> {
        let start = self.csv.position().byte();
        let found = self.csv.read_byte_record(record)?;
        let kept = &mut self.csv.get_mut().kept;
        // Everything from `kept_start` on that the parser has consumed is
        // still in `kept` (it consumes only what it has read).
        let offset = |at: u64| (at.saturating_sub(self.kept_start) as usize).min(kept.len());
        let (from, mut i) = (offset(self.scanned), offset(start));
        if i > from {
            self.line += kept[from..i].iter().filter(|&&b| b == b'\n').count() as u64;
            self.prev = Some(kept[i - 1]);
        }
        // A CR ends a record; the LF of its CRLF is read with the next one.
        if self.prev == Some(b'\r') && kept.get(i) == Some(&b'\n') {
            i += 1;
            self.line += 1;
            self.prev = Some(b'\n');
        }
        let next = match kept.get(i) {
            Some(b'\n' | b'\r') => Next::Blank(self.line),
            _ if found => Next::Record(self.line),
            _ => Next::End,
        };
        self.scanned = self.kept_start + i as u64;
        if i >= KEEP_COMPACT {
            kept.drain(..i);
            self.kept_start += i as u64;
        }
        Ok(next)
    }
}

/// Maps each header position to its canonical column index.
fn map_header(kind: FileKind, header: &csv::ByteRecord) -> Result<Vec<usize>, DriveError> {
    let file = kind.file_name();
    let columns = kind.columns();
    let mut seen = vec![false; columns.len()];
    let mut map = Vec::with_capacity(header.len());
    for (i, raw) in header.iter().enumerate() {
        let mut name = String::from_utf8_lossy(raw).into_owned();
        if i == 0 {
            // A UTF-8 byte order mark is encoding noise, not part of the name.
            if let Some(stripped) = name.strip_prefix('\u{feff}') {
                name = stripped.to_owned();
            }
        }
        let Some(idx) = columns.iter().position(|c| c.name == name) else {
            return Err(DriveError::UnknownColumn {
                file: file.into(),
                column: name,
            });
        };
        if std::mem::replace(&mut seen[idx], true) {
            return Err(DriveError::DuplicateColumn {
                file: file.into(),
                column: name,
            });
        }
        map.push(idx);
    }
    if let Some(missing) = seen.iter().position(|s| !s) {
        return Err(DriveError::MissingColumn {
            file: file.into(),
            column: columns[missing].name.into(),
        });
    }
    Ok(map)
}

/// Reads `dir/<kind>.csv` strictly into records. Rows are numbered by
/// line (the header is row 0); an empty line is a short row.
pub(crate) fn read_file<R: Record>(dir: &Path) -> Result<Vec<R>, DriveError> {
    let kind = R::KIND;
    let file = kind.file_name();
    let path = dir.join(file);
    let mut rows = Rows::new(File::open(&path).map_err(|e| io_error(&path, e))?);
    let csv_error = |row: u64, source: ::csv::Error| DriveError::Csv {
        file: file.into(),
        row,
        source,
    };

    let mut record = ::csv::ByteRecord::new();
    match rows.next(&mut record).map_err(|e| csv_error(0, e))? {
        Next::Record(1) => {}
        _ => return Err(DriveError::NoHeader { file: file.into() }),
    }
    let map = map_header(kind, &record)?;
    let columns = kind.columns();

    let mut values = vec![0.0; columns.len()];
    let mut out = Vec::new();
    let mut previous_t = f64::NEG_INFINITY;
    loop {
        let row = match rows
            .next(&mut record)
            .map_err(|e| csv_error(rows.line().saturating_sub(1), e))?
        {
            Next::End => break,
            Next::Blank(line) => {
                return Err(DriveError::RowLength {
                    file: file.into(),
                    row: line - 1,
                    expected: map.len(),
                    found: 0,
                });
            }
            Next::Record(line) => line - 1,
        };
        if record.len() != map.len() {
            return Err(DriveError::RowLength {
                file: file.into(),
                row,
                expected: map.len(),
                found: record.len(),
            });
        }
        for (cell, &idx) in record.iter().zip(&map) {
            values[idx] = parse_value(cell).map_err(|problem| DriveError::BadValue {
                file: file.into(),
                row,
                column: columns[idx].name.into(),
                value: String::from_utf8_lossy(cell).into_owned(),
                problem,
            })?;
        }
        let t = values[0];
        if t <= previous_t {
            return Err(DriveError::TimeNotIncreasing {
                file: file.into(),
                row,
                t,
                previous: previous_t,
            });
        }
        previous_t = t;
        let sample = R::from_values(&values);
        if kind == FileKind::Truth {
            let norm = values[4..8].iter().map(|q| q * q).sum::<f64>().sqrt();
            if (norm - 1.0).abs() > QUATERNION_NORM_TOLERANCE {
                return Err(DriveError::QuaternionNorm {
                    file: file.into(),
                    row,
                    norm,
                });
            }
        }
        out.push(sample);
    }
    if out.is_empty() {
        return Err(DriveError::NoRows { file: file.into() });
    }
    Ok(out)
}

/// Writes records to `dir/<kind>.csv`: header in the spec's column order,
/// `\n` line ends, every value in Rust's shortest round-trip decimal form
/// (`{}` of `f64`), so reading the file back gives the same bits.
pub(crate) fn write_file<R: Record>(dir: &Path, records: &[R]) -> Result<(), DriveError> {
    let path = dir.join(R::KIND.file_name());
    let file = File::create(&path).map_err(|e| io_error(&path, e))?;
    let mut w = BufWriter::new(file);
    let header: Vec<&str> = R::KIND.columns().iter().map(|c| c.name).collect();
    let write = |w: &mut BufWriter<File>| -> std::io::Result<()> {
        writeln!(w, "{}", header.join(","))?;
        let mut values = Vec::with_capacity(header.len());
        for r in records {
            values.clear();
            r.values(&mut values);
            for (i, v) in values.iter().enumerate() {
                if i > 0 {
                    w.write_all(b",")?;
                }
                write!(w, "{v}")?;
            }
            w.write_all(b"\n")?;
        }
        w.flush()
    };
    write(&mut w).map_err(|e| io_error(&path, e))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::drive::format::TruthSample;
    use crate::sensors::ImuSample;
    use std::fs;

    const IMU_HEADER: &str = "t,ax,ay,az,wx,wy,wz";

    fn read_imu(text: &str) -> Result<Vec<ImuSample>, DriveError> {
        let dir = tempfile::tempdir().unwrap();
        fs::write(dir.path().join("imu.csv"), text).unwrap();
        read_file::<ImuSample>(dir.path())
    }

    #[test]
    fn reads_columns_in_any_order_and_crlf() {
        let rows = read_imu(
            "wz,t,ax,ay,az,wx,wy\r\n0.6,1.5,0.1,0.2,9.8,0.4,0.5\r\n0.7,1.51,1e-3,-2,9.81,0,0\r\n",
        )
        .unwrap();
        assert_eq!(rows.len(), 2);
        assert_eq!(rows[0].t, 1.5);
        assert_eq!(rows[0].accel.z, 9.8);
        assert_eq!(rows[0].gyro.z, 0.6);
        assert_eq!(rows[1].accel.x, 1e-3);
    }

    #[test]
    fn header_only_is_no_rows_and_nothing_is_no_header() {
        let err = read_imu(&format!("{IMU_HEADER}\n")).unwrap_err();
        assert!(matches!(err, DriveError::NoRows { .. }), "{err}");
        let err = read_imu("").unwrap_err();
        assert!(matches!(err, DriveError::NoHeader { .. }), "{err}");
    }

    #[test]
    fn missing_column() {
        let err = read_imu("t,ax,ay,az,wx,wy\n0,0,0,0,0,0\n").unwrap_err();
        assert!(
            matches!(&err, DriveError::MissingColumn { column, .. } if column == "wz"),
            "{err}"
        );
        assert_eq!(err.to_string(), "imu.csv: missing column `wz`");
    }

    #[test]
    fn duplicate_column() {
        let err = read_imu("t,ax,ay,az,wx,wy,wz,ax\n").unwrap_err();
        assert!(
            matches!(&err, DriveError::DuplicateColumn { column, .. } if column == "ax"),
            "{err}"
        );
        assert!(err.to_string().contains("imu.csv"));
    }

    #[test]
    fn unknown_column() {
        let err = read_imu("t,ax,ay,az,wx,wy,wz,temp\n").unwrap_err();
        assert!(
            matches!(&err, DriveError::UnknownColumn { column, .. } if column == "temp"),
            "{err}"
        );
    }

    #[test]
    fn short_and_long_rows() {
        let err = read_imu(&format!("{IMU_HEADER}\n0,0,0,0,0,0,0\n1,0,0,0,0,0\n")).unwrap_err();
        assert!(
            matches!(
                err,
                DriveError::RowLength {
                    row: 2,
                    expected: 7,
                    found: 6,
                    ..
                }
            ),
            "{err}"
        );
        assert!(err.to_string().contains("short row"), "{err}");
        let err = read_imu(&format!("{IMU_HEADER}\n0,0,0,0,0,0,0,0\n")).unwrap_err();
        assert!(
            matches!(
                err,
                DriveError::RowLength {
                    row: 1,
                    found: 8,
                    ..
                }
            ),
            "{err}"
        );
        assert!(err.to_string().contains("long row"), "{err}");
    }

    #[test]
    fn blank_lines_are_short_rows_numbered_by_line() {
        let row = "0,0,0,0,0,0,0";
        let row2 = "1,0,0,0,0,0,0";
        let cases = [
            (format!("{IMU_HEADER}\n\n{row}\n"), 1),
            (format!("{IMU_HEADER}\n{row}\n\n{row2}\n"), 2),
            (format!("{IMU_HEADER}\r\n{row}\r\n\r\n{row2}\r\n"), 2),
            (format!("{IMU_HEADER}\n{row}\n{row2}\n\n"), 3),
            (format!("{IMU_HEADER}\r\n{row}\r\n\r\n"), 2),
            (format!("{IMU_HEADER}\n{row}\n\n\n{row2}\n"), 2),
        ];
        for (text, expected_row) in cases {
            let err = read_imu(&text).unwrap_err();
            assert!(
                matches!(
                    err,
                    DriveError::RowLength { row, expected: 7, found: 0, .. } if row == expected_row
                ),
                "{text:?}: {err}"
            );
            assert!(err.to_string().contains("short row"), "{err}");
        }
        // A bad value after a blank line... is never reached; but rows are
        // numbered by line, so a value error names the line's row.
        let err = read_imu(&format!("{IMU_HEADER}\n{row}\n{row2}\n2,x,0,0,0,0,0\n")).unwrap_err();
        assert!(matches!(err, DriveError::BadValue { row: 3, .. }), "{err}");
        // A blank first line: no header row.
        let err = read_imu(&format!("\n{IMU_HEADER}\n{row}\n")).unwrap_err();
        assert!(matches!(err, DriveError::NoHeader { .. }), "{err}");
        // CRLF without blank lines and no final line end are fine.
        assert_eq!(
            read_imu(&format!("{IMU_HEADER}\r\n{row}\r\n{row2}\r\n"))
                .unwrap()
                .len(),
            2
        );
        assert_eq!(
            read_imu(&format!("{IMU_HEADER}\n{row}\n{row2}"))
                .unwrap()
                .len(),
            2
        );
    }

    #[test]
    fn rows_count_lines_across_buffer_compaction() {
        // Enough rows to pass the compaction threshold several times.
        let mut text = format!("{IMU_HEADER}\r\n");
        for i in 0..20_000 {
            text += &format!("{i},0.25,0,9.81,0,0,0\r\n");
        }
        assert_eq!(read_imu(&text).unwrap().len(), 20_000);
        text += "\r\n20001,0,0,0,0,0,0\r\n";
        let err = read_imu(&text).unwrap_err();
        assert!(
            matches!(
                err,
                DriveError::RowLength {
                    row: 20_001,
                    found: 0,
                    ..
                }
            ),
            "{err}"
        );
    }

    #[test]
    fn bad_values_name_row_and_column() {
        let cases = [
            ("0,0,,0,0,0,0", ValueProblem::Empty, "ay"),
            ("0,0,0,abc,0,0,0", ValueProblem::NonNumeric, "az"),
            ("0,0,0,0, 1,0,0", ValueProblem::NonNumeric, "wx"),
            ("0,0,0,0,0,NaN,0", ValueProblem::NonFinite, "wy"),
            ("0,0,0,0,0,0,inf", ValueProblem::NonFinite, "wz"),
            ("0,-infinity,0,0,0,0,0", ValueProblem::NonFinite, "ax"),
        ];
        for (line, expected, col) in cases {
            let err = read_imu(&format!("{IMU_HEADER}\n-1,0,0,0,0,0,0\n{line}\n")).unwrap_err();
            match &err {
                DriveError::BadValue {
                    row,
                    column,
                    problem,
                    ..
                } => {
                    assert_eq!(
                        (*row, column.as_str(), *problem),
                        (2, col, expected),
                        "{err}"
                    );
                }
                other => panic!("{line}: unexpected {other}"),
            }
            let msg = err.to_string();
            assert!(msg.starts_with("imu.csv: row 2, column `"), "{msg}");
        }
    }

    #[test]
    fn time_must_strictly_increase() {
        let err = read_imu(&format!(
            "{IMU_HEADER}\n0,0,0,0,0,0,0\n0.01,0,0,0,0,0,0\n0.01,0,0,0,0,0,0\n"
        ))
        .unwrap_err();
        assert!(
            matches!(err, DriveError::TimeNotIncreasing { row: 3, .. }),
            "{err}"
        );
        let err = read_imu(&format!("{IMU_HEADER}\n1,0,0,0,0,0,0\n0.5,0,0,0,0,0,0\n")).unwrap_err();
        assert!(
            matches!(err, DriveError::TimeNotIncreasing { row: 2, .. }),
            "{err}"
        );
        assert!(err.to_string().contains("row 2, column `t`"));
    }

    #[test]
    fn invalid_utf8_is_malformed_csv_or_bad_value() {
        let dir = tempfile::tempdir().unwrap();
        let mut bytes = format!("{IMU_HEADER}\n0,0,0,0,0,0,").into_bytes();
        bytes.extend([0xff, 0xfe, b'\n']);
        fs::write(dir.path().join("imu.csv"), bytes).unwrap();
        let err = read_file::<ImuSample>(dir.path()).unwrap_err();
        assert!(
            matches!(
                err,
                DriveError::BadValue {
                    row: 1,
                    problem: ValueProblem::NonNumeric,
                    ..
                }
            ),
            "{err}"
        );
    }

    #[test]
    fn truth_quaternion_norm() {
        let dir = tempfile::tempdir().unwrap();
        let header = "t,x,y,z,qw,qx,qy,qz,vx,vy,vz,vx_h,vy_h";
        fs::write(
            dir.path().join("truth.csv"),
            format!("{header}\n0,0,0,0,1,0,0,0,0,0,0,0,0\n1,0,0,0,0.9999999,0,0.01,0,0,0,0,0,0\n"),
        )
        .unwrap();
        let err = read_file::<TruthSample>(dir.path()).unwrap_err();
        assert!(
            matches!(err, DriveError::QuaternionNorm { row: 2, .. }),
            "{err}"
        );
        fs::write(
            dir.path().join("truth.csv"),
            format!("{header}\n0,0,0,0,1.0000004,0,0,0,0,0,0,0,0\n"),
        )
        .unwrap();
        assert_eq!(read_file::<TruthSample>(dir.path()).unwrap().len(), 1);
    }

    #[test]
    fn write_is_exact() {
        let dir = tempfile::tempdir().unwrap();
        let tricky = [
            0.1 + 0.2,
            1.0 / 3.0,
            1716990839.85,
            -0.0,
            5e-324,
            1.7976931348623157e308,
            12.0,
        ];
        let rows: Vec<ImuSample> = tricky
            .iter()
            .enumerate()
            .map(|(i, &v)| ImuSample::from_values(&[i as f64, v, -v, v * 0.5, v, 0.0, 1e-9]))
            .collect();
        write_file(dir.path(), &rows).unwrap();
        let text = fs::read_to_string(dir.path().join("imu.csv")).unwrap();
        assert!(text.starts_with("t,ax,ay,az,wx,wy,wz\n"), "{text}");
        assert!(text.contains("0.30000000000000004"));
        assert!(!text.contains('e'), "no exponent notation: {text}");
        let back = read_file::<ImuSample>(dir.path()).unwrap();
        for (a, b) in rows.iter().zip(&back) {
            assert_eq!(a.t.to_bits(), b.t.to_bits());
            for i in 0..3 {
                assert_eq!(a.accel[i].to_bits(), b.accel[i].to_bits());
                assert_eq!(a.gyro[i].to_bits(), b.gyro[i].to_bits());
            }
        }
    }
}
