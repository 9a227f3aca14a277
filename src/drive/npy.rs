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
    let npy = npyz::NpyFile::new(&bytes[..]).map_err(|e| bad(&name, e.to_string()))?;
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
    let npy = npyz::NpyFile::new(&bytes[..]).map_err(|e| bad(&name, e.to_string()))?;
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
}
