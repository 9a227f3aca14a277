//! NumPy `.npy` arrays (through `npyz`), as the comma2k19 data set stores every channel:
//! checked for dtype and shape on reading, so that a wrong file is named, not misread.

use std::path::Path;

/// Why an array could not be read.
#[derive(Debug, thiserror::Error)]
#[error("{path}: {reason}")]
pub struct NpyError {
    /// The file.
    pub path: String,
    /// What is wrong.
    pub reason: String,
}

fn open(path: &Path) -> Result<(Vec<u8>, String), NpyError> {
    let name = path.display().to_string();
    let bytes = std::fs::read(path).map_err(|e| NpyError {
        path: name.clone(),
        reason: e.to_string(),
    })?;
    Ok((bytes, name))
}

/// The array of a file's bytes, its header's sizes checked against the file first: npyz
/// allocates what the header says (a 12-byte file whose header claims 4 GiB), and
/// multiplies a shape without checking.
fn array<'a>(bytes: &'a [u8], name: &str) -> Result<npyz::NpyFile<&'a [u8]>, NpyError> {
    const MAGIC: &[u8] = b"\x93NUMPY";
    if bytes.len() < 10 || !bytes.starts_with(MAGIC) {
        return Err(bad(name, "not a .npy file (no \\x93NUMPY magic)"));
    }
    // version 1 has a u16 header length at 8, versions 2 and 3 a u32
    let (header_len, at) = match bytes[6] {
        1 => (
            usize::from(u16::from_le_bytes([bytes[8], bytes[9]])),
            10usize,
        ),
        2 | 3 if bytes.len() >= 12 => (
            u32::from_le_bytes([bytes[8], bytes[9], bytes[10], bytes[11]]) as usize,
            12,
        ),
        v => return Err(bad(name, format!("npy format version {v} not known"))),
    };
    let data = at
        .checked_add(header_len)
        .filter(|end| *end <= bytes.len())
        .ok_or_else(|| {
            bad(
                name,
                format!("a header of {header_len} bytes, past the file's end"),
            )
        })?;
    // the shape's product before npyz takes it (it multiplies unchecked)
    let header = String::from_utf8_lossy(&bytes[at..data]);
    let dims = shape_of(&header).ok_or_else(|| bad(name, "no shape in the header"))?;
    let elements = dims.iter().try_fold(1u64, |n, d| n.checked_mul(*d));
    let npy = match elements {
        Some(_) => npyz::NpyFile::new(bytes).map_err(|e| bad(name, e.to_string()))?,
        None => return Err(too_big(name, &dims, 0, bytes.len() - data)),
    };
    let width = npy.dtype().num_bytes().unwrap_or(0);
    let needed = elements.and_then(|n| n.checked_mul(width as u64));
    if needed.is_none_or(|n| n > (bytes.len() - data) as u64) {
        return Err(too_big(name, &dims, width, bytes.len() - data));
    }
    Ok(npy)
}

fn too_big(name: &str, dims: &[u64], width: usize, data: usize) -> NpyError {
    bad(
        name,
        format!(
            "shape {dims:?} of {width}-byte elements: more than the file's {data} bytes of data"
        ),
    )
}

/// The dimensions of a header's `'shape': (a, b, ...)`.
fn shape_of(header: &str) -> Option<Vec<u64>> {
    let rest = &header[header.find("'shape'")? + "'shape'".len()..];
    let open = rest.find('(')?;
    let close = rest[open..].find(')')? + open;
    rest[open + 1..close]
        .split(',')
        .map(str::trim)
        .filter(|d| !d.is_empty())
        .map(|d| d.trim_end_matches('L').parse().ok())
        .collect()
}

fn bad(path: &str, reason: impl Into<String>) -> NpyError {
    NpyError {
        path: path.into(),
        reason: reason.into(),
    }
}

/// A float64 array of `cols` columns per row (`cols == 0`: one-dimensional), in C or
/// Fortran order; returned flat, row after row.
pub fn f64_rows(path: &Path, cols: usize) -> Result<Vec<f64>, NpyError> {
    let (bytes, name) = open(path)?;
    let npy = array(&bytes, &name)?;
    let shape = npy.shape().to_vec();
    let ok = match (cols, shape.as_slice()) {
        (0, [_]) => true,
        (c, [_, k]) => *k == c as u64,
        _ => false,
    };
    if !ok {
        return Err(bad(
            &name,
            format!("shape {shape:?}, expected {}", shape_text(cols)),
        ));
    }
    let fortran = npy.order() == npyz::Order::Fortran;
    let v: Vec<f64> = npy
        .into_vec()
        .map_err(|e| bad(&name, format!("not float64: {e}")))?;
    if !fortran || cols <= 1 {
        return Ok(v);
    }
    // column-major: element (i, k) is at k n + i
    let n = v.len() / cols;
    Ok((0..n * cols)
        .map(|j| v[(j % cols) * n + j / cols])
        .collect())
}

fn shape_text(cols: usize) -> String {
    if cols == 0 {
        "(n,)".into()
    } else {
        format!("(n, {cols})")
    }
}

/// A one-dimensional array of `T` (`what` names the dtype for messages).
fn vector<T: npyz::Deserialize>(path: &Path, what: &str) -> Result<Vec<T>, NpyError> {
    let (bytes, name) = open(path)?;
    let npy = array(&bytes, &name)?;
    if npy.shape().len() != 1 {
        return Err(bad(
            &name,
            format!("shape {:?}, expected (n,)", npy.shape()),
        ));
    }
    npy.into_vec()
        .map_err(|e| bad(&name, format!("not {what}: {e}")))
}

/// A one-dimensional int64 array.
pub fn i64s(path: &Path) -> Result<Vec<i64>, NpyError> {
    vector(path, "int64")
}

/// A one-dimensional array of byte strings (`|S8`), each padded back to `width` bytes
/// (NumPy drops trailing NULs).
pub fn byte_strings<const W: usize>(path: &Path) -> Result<Vec<[u8; W]>, NpyError> {
    let name = path.display().to_string();
    let v: Vec<Vec<u8>> = vector(path, "a byte-string array")?;
    v.into_iter()
        .enumerate()
        .map(|(i, s)| {
            if s.len() > W {
                return Err(bad(
                    &name,
                    format!("row {i}: {} bytes, at most {W}", s.len()),
                ));
            }
            let mut out = [0u8; W];
            out[..s.len()].copy_from_slice(&s);
            Ok(out)
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A `.npy` file of `values` (float64, little endian) with shape `(rows, 2)`.
    fn npy(values: &[f64], rows: usize, fortran: bool) -> Vec<u8> {
        let header = format!(
            "{{'descr': '<f8', 'fortran_order': {}, 'shape': ({rows}, 2), }}",
            if fortran { "True" } else { "False" }
        );
        let mut h = header.into_bytes();
        while (10 + h.len() + 1) % 64 != 0 {
            h.push(b' ');
        }
        h.push(b'\n');
        let mut out = b"\x93NUMPY\x01\x00".to_vec();
        out.extend((h.len() as u16).to_le_bytes());
        out.extend(h);
        for v in values {
            out.extend(v.to_le_bytes());
        }
        out
    }

    #[test]
    fn rows_come_out_row_after_row_in_either_order() {
        let dir = tempfile::tempdir().expect("tmp");
        let c = dir.path().join("c");
        let f = dir.path().join("f");
        // the matrix [[1, 2], [3, 4], [5, 6]]
        std::fs::write(&c, npy(&[1.0, 2.0, 3.0, 4.0, 5.0, 6.0], 3, false)).expect("write");
        std::fs::write(&f, npy(&[1.0, 3.0, 5.0, 2.0, 4.0, 6.0], 3, true)).expect("write");
        let want = vec![1.0, 2.0, 3.0, 4.0, 5.0, 6.0];
        assert_eq!(f64_rows(&c, 2).expect("C order"), want);
        assert_eq!(f64_rows(&f, 2).expect("Fortran order"), want);
        let e = f64_rows(&c, 3).expect_err("three columns").to_string();
        assert!(e.contains("expected (n, 3)"), "{e}");
    }

    /// A version-1 `.npy` file of `header` (padded) and then `data`.
    fn raw(header: &str, data: &[u8]) -> Vec<u8> {
        let mut h = header.as_bytes().to_vec();
        while !(10 + h.len() + 1).is_multiple_of(64) {
            h.push(b' ');
        }
        h.push(b'\n');
        let mut out = b"\x93NUMPY\x01\x00".to_vec();
        out.extend((h.len() as u16).to_le_bytes());
        out.extend(h);
        out.extend(data);
        out
    }

    #[test]
    fn a_header_that_claims_more_than_the_file_holds_is_refused_unread() {
        let dir = tempfile::tempdir().expect("tmp");
        let path = dir.path().join("x.npy");
        let refused = |bytes: Vec<u8>| {
            std::fs::write(&path, bytes).expect("write");
            (
                f64_rows(&path, 0).map(|_| ()).map_err(|e| e.to_string()),
                byte_strings::<8>(&path)
                    .map(|_| ())
                    .map_err(|e| e.to_string()),
            )
        };
        // a shape of 2^64 elements in a few bytes (its product overflows)
        let (a, _) = refused(raw(
            "{'descr': '<f8', 'fortran_order': False, 'shape': (4294967296, 4294967296), }",
            &[0; 16],
        ));
        assert!(
            a.as_ref().is_err_and(|e| e.contains("more than the file")),
            "{a:?}"
        );
        // a trillion rows in 16 bytes
        let (a, _) = refused(raw(
            "{'descr': '<f8', 'fortran_order': False, 'shape': (1000000000000,), }",
            &[0; 16],
        ));
        assert!(
            a.as_ref().is_err_and(|e| e.contains("more than the file")),
            "{a:?}"
        );
        // a byte string as wide as memory
        let (_, b) = refused(raw(
            "{'descr': '|S18446744073709551615', 'fortran_order': False, 'shape': (1,), }",
            &[0; 16],
        ));
        assert!(
            b.as_ref().is_err_and(|e| e.contains("more than the file")),
            "{b:?}"
        );
        // a version-2 header of 4 GiB in a 12-byte file
        let mut v2 = b"\x93NUMPY\x02\x00".to_vec();
        v2.extend(u32::MAX.to_le_bytes());
        let (a, _) = refused(v2);
        assert!(
            a.as_ref().is_err_and(|e| e.contains("past the file's end")),
            "{a:?}"
        );
        // and a file that holds what it says still reads
        let (a, _) = refused(raw(
            "{'descr': '<f8', 'fortran_order': False, 'shape': (2,), }",
            &[0; 16],
        ));
        assert_eq!(a, Ok(()));
    }
}
