//! CAN frames decoded through a DBC database: `can-dbc` parses the files (and we follow
//! opendbc's `CM_ "IMPORT file.dbc";` includes), the signals are extracted here from their
//! definitions (start bit, length, byte order, sign, factor and offset).

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use can_dbc::{ByteOrder, Comment, Dbc, Signal, ValueType};

/// Why a DBC could not be used.
#[derive(Debug, thiserror::Error)]
pub enum DbcError {
    /// A file could not be read.
    #[error("{path}: {reason}")]
    Read {
        /// The file.
        path: String,
        /// What went wrong.
        reason: String,
    },
    /// A file is not valid DBC.
    #[error("{path}: not a valid DBC file: {reason}")]
    Parse {
        /// The file.
        path: String,
        /// The parser's message.
        reason: String,
    },
    /// An include chain refers back to itself.
    #[error("{0}: the DBC imports itself")]
    Cycle(String),
    /// A message or signal the caller needs is not defined.
    #[error("{0}")]
    Missing(String),
}

/// The messages of a DBC file and of everything it imports, by CAN id.
#[derive(Debug, Clone, Default)]
pub struct Database {
    messages: HashMap<u32, can_dbc::Message>,
    by_name: HashMap<String, u32>,
    /// Every file read, the main one first.
    pub files: Vec<PathBuf>,
}

impl Database {
    /// Reads `path` and, recursively, the files it imports (relative to its folder).
    /// A message defined in an importing file takes precedence over an imported one.
    pub fn load(path: &Path) -> Result<Database, DbcError> {
        let mut db = Database::default();
        db.read(path, &mut Vec::new())?;
        Ok(db)
    }

    fn read(&mut self, path: &Path, chain: &mut Vec<PathBuf>) -> Result<(), DbcError> {
        let name = path.display().to_string();
        if chain.iter().any(|p| p == path) {
            return Err(DbcError::Cycle(name));
        }
        let text = std::fs::read_to_string(path).map_err(|e| DbcError::Read {
            path: name.clone(),
            reason: e.to_string(),
        })?;
        let dbc = Dbc::try_from(text.as_str()).map_err(|e| DbcError::Parse {
            path: name.clone(),
            reason: format!("{e:?}"),
        })?;
        self.files.push(path.to_path_buf());
        for m in dbc.messages {
            let id = m.id.raw();
            self.by_name.insert(m.name.clone(), id);
            self.messages.insert(id, m);
        }
        chain.push(path.to_path_buf());
        let dir = path.parent().unwrap_or(Path::new("."));
        for c in &dbc.comments {
            let Comment::Plain { comment } = c else {
                continue;
            };
            if let Some(file) = comment.trim().strip_prefix("IMPORT ") {
                // the importing file's own definitions win: read the import into a
                // copy and keep what this file did not define
                let mut sub = Database::default();
                sub.read(&dir.join(file.trim()), chain)?;
                for (id, m) in sub.messages {
                    if !self.messages.contains_key(&id) {
                        self.by_name.insert(m.name.clone(), id);
                        self.messages.insert(id, m);
                    }
                }
                self.files.extend(sub.files);
            }
        }
        chain.pop();
        Ok(())
    }

    /// The id and definition of the signal `message.signal`, with its message's payload
    /// size (bytes, at most 8: classic CAN).
    pub fn signal(&self, message: &str, signal: &str) -> Result<Located<'_>, DbcError> {
        let id = *self
            .by_name
            .get(message)
            .ok_or_else(|| DbcError::Missing(format!("the DBC has no message {message}")))?;
        let m = &self.messages[&id];
        let s = m.signals.iter().find(|s| s.name == signal).ok_or_else(|| {
            DbcError::Missing(format!("message {message} has no signal {signal}"))
        })?;
        let size = usize::try_from(m.size).unwrap_or(usize::MAX);
        if size > 8 {
            return Err(DbcError::Missing(format!(
                "message {message}: {size} bytes, more than a classic CAN frame's 8"
            )));
        }
        Ok(Located {
            id,
            size,
            signal: s,
        })
    }

    /// The number of messages known.
    pub fn len(&self) -> usize {
        self.messages.len()
    }

    /// True when no message is known.
    pub fn is_empty(&self) -> bool {
        self.messages.is_empty()
    }
}

/// A signal of a DBC message.
#[derive(Debug, Clone, Copy)]
pub struct Located<'a> {
    /// The message's CAN id.
    pub id: u32,
    /// The message's payload size (bytes): the bits a signal may take.
    pub size: usize,
    /// The signal's definition.
    pub signal: &'a Signal,
}

/// The raw (unscaled) value of `signal` in a frame's payload `data` (the message's
/// bytes: a signal past them reads no padding), or `None` when the signal does not fit
/// in it. Wide enough for every signal of up to 64 bits, signed or not.
pub fn raw(signal: &Signal, data: &[u8]) -> Option<i128> {
    let (start, size) = (
        usize::try_from(signal.start_bit).ok()?,
        signal.size as usize,
    );
    if size == 0 || size > 64 {
        return None;
    }
    let bit = |k: usize| -> Option<u64> {
        let byte = data.get(k / 8)?;
        Some(u64::from((byte >> (k % 8)) & 1))
    };
    let mut v: u64 = 0;
    match signal.byte_order {
        // Intel: the start bit is the least significant, bits count up through the bytes
        ByteOrder::LittleEndian => {
            for i in 0..size {
                v |= bit(start + i)? << i;
            }
        }
        // Motorola: the start bit is the most significant; within a byte bits count down,
        // and after bit 0 of a byte comes bit 7 of the next
        ByteOrder::BigEndian => {
            let mut k = start;
            for _ in 0..size {
                v = (v << 1) | bit(k)?;
                k = if k % 8 == 0 { k + 15 } else { k - 1 };
            }
        }
    }
    Some(match signal.value_type {
        ValueType::Unsigned => i128::from(v),
        ValueType::Signed => {
            let shift = 64 - size;
            i128::from(((v << shift) as i64) >> shift)
        }
    })
}

/// The physical value `raw * factor + offset` of `signal` in a frame's payload `data`
/// (its message's bytes).
pub fn value(signal: &Signal, data: &[u8]) -> Option<f64> {
    raw(signal, data).map(|r| r as f64 * signal.factor + signal.offset)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn signal(line: &str) -> Signal {
        let text = format!("VERSION \"\"\n\nNS_ :\n\nBS_:\n\nBU_: XXX\n\nBO_ 1 M: 8 XXX\n{line}\n");
        let dbc = Dbc::try_from(text.as_str()).expect("a valid DBC");
        dbc.messages[0].signals[0].clone()
    }

    #[test]
    fn motorola_signals_count_down_and_wrap_into_the_next_byte() {
        // a 16-bit big-endian value starting at bit 7: bytes 0 and 1, most significant first
        let s = signal(" SG_ A : 7|16@0+ (1,0) [0|65535] \"\" XXX");
        let data = [0x12, 0x34, 0, 0, 0, 0, 0, 0];
        assert_eq!(raw(&s, &data), Some(0x1234));
        // 10 bits from bit 1 (Toyota's YAW_RATE): bits 1..0 of byte 0, then byte 1
        let s = signal(" SG_ B : 1|10@0+ (1,0) [0|1023] \"\" XXX");
        let data = [0b0000_0010, 0b1000_0001, 0, 0, 0, 0, 0, 0];
        assert_eq!(raw(&s, &data), Some(0b10_1000_0001));
    }

    #[test]
    fn intel_and_signed_values() {
        let s = signal(" SG_ A : 8|12@1- (0.5,1) [0|0] \"\" XXX");
        // 12 bits from bit 8: 0xFFE, two's complement -2
        let data = [0, 0xFE, 0x0F, 0, 0, 0, 0, 0];
        assert_eq!(raw(&s, &data), Some(-2));
        assert_eq!(value(&s, &data), Some(0.0));
        // a signal beyond the payload is not read
        let s = signal(" SG_ C : 60|8@1+ (1,0) [0|0] \"\" XXX");
        assert_eq!(raw(&s, &[0; 8]), None);
        // nor past the message's own bytes, into the frame's padding
        let s = signal(" SG_ D : 16|8@1+ (1,0) [0|0] \"\" XXX");
        assert_eq!(raw(&s, &[0, 0, 7]), Some(7));
        assert_eq!(raw(&s, &[0, 0]), None);
    }

    #[test]
    fn an_unsigned_64_bit_signal_keeps_its_top_bit() {
        let s = signal(" SG_ A : 0|64@1+ (1,0) [0|0] \"\" XXX");
        assert_eq!(raw(&s, &[0xFF; 8]), Some(i128::from(u64::MAX)));
        assert_eq!(value(&s, &[0xFF; 8]), Some(u64::MAX as f64));
        let s = signal(" SG_ B : 0|64@1- (1,0) [0|0] \"\" XXX");
        assert_eq!(raw(&s, &[0xFF; 8]), Some(-1));
    }

    #[test]
    fn a_message_larger_than_a_classic_frame_is_refused() {
        let text = "VERSION \"\"\n\nNS_ :\n\nBS_:\n\nBU_: XXX\n\nBO_ 1 M: 64 XXX\n \
                    SG_ A : 0|8@1+ (1,0) [0|0] \"\" XXX\n";
        let dir = tempfile::tempdir().expect("dir");
        let path = dir.path().join("fd.dbc");
        std::fs::write(&path, text).expect("write");
        let db = Database::load(&path).expect("a valid DBC");
        let e = db.signal("M", "A").expect_err("64 bytes");
        assert!(e.to_string().contains("64 bytes"), "{e}");
    }
}
