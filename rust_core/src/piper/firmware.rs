//! Firmware version: parsing `S-Vx.y-z` and assembling it from the multi-frame 0x4AF reply.

use std::fmt;

/// A firmware version `S-V<major>.<minor>-<patch>`; ordered as the tuple.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct FirmwareVersion {
    pub major: u16,
    pub minor: u16,
    pub patch: u16,
}

/// Why a firmware string did not parse.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
#[error("not a firmware version of the form S-Vx.y-z: {text:?}")]
pub struct FirmwareParseError {
    pub text: String,
}

impl FirmwareVersion {
    /// Parse `"S-V1.6-3"` (surrounding whitespace and trailing NULs are ignored).
    pub fn parse(text: &str) -> Result<FirmwareVersion, FirmwareParseError> {
        let err = || FirmwareParseError {
            text: text.to_string(),
        };
        let t = text.trim().trim_end_matches('\0');
        let rest = t.strip_prefix("S-V").ok_or_else(err)?;
        let (major, rest) = rest.split_once('.').ok_or_else(err)?;
        let (minor, patch) = rest.split_once('-').ok_or_else(err)?;
        let num = |s: &str| -> Result<u16, FirmwareParseError> {
            if s.is_empty() || !s.bytes().all(|b| b.is_ascii_digit()) {
                return Err(err());
            }
            s.parse::<u16>().map_err(|_| err())
        };
        Ok(FirmwareVersion {
            major: num(major)?,
            minor: num(minor)?,
            patch: num(patch)?,
        })
    }

    /// Find the version in the concatenated payloads of 0x4AF frames.
    ///
    /// Like the SDK (`GetPiperFirmwareVersion`), the version is the 8 bytes starting at the first
    /// `S-V`; the 88-byte reply puts a date right after those 8 bytes, so reading digits past
    /// them would glue the date onto the patch number. Returns `None` until the 8 bytes (or a
    /// terminator inside them) have arrived, and for text that does not parse.
    pub fn from_reply_bytes(bytes: &[u8]) -> Option<FirmwareVersion> {
        const WINDOW: usize = 8;
        let start = bytes.windows(3).position(|w| w == b"S-V")?;
        let tail = &bytes[start..];
        let window = &tail[..tail.len().min(WINDOW)];
        let end = window
            .iter()
            .position(|b| !(b.is_ascii_alphanumeric() || *b == b'-' || *b == b'.'));
        let text = match end {
            Some(e) => &window[..e],
            None if window.len() == WINDOW => window,
            None => return None, // still arriving
        };
        FirmwareVersion::parse(std::str::from_utf8(text).ok()?).ok()
    }
}

impl fmt::Display for FirmwareVersion {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "S-V{}.{}-{}", self.major, self.minor, self.patch)
    }
}

/// Collects 0x4AF payloads until a version can be read.
///
/// The reply is several frames with no count or terminator; a new reply is assumed to start
/// when a chunk arrives more than [`FirmwareAssembler::GAP_S`] after the previous one, when the
/// buffer would exceed [`FirmwareAssembler::MAX_BYTES`], or after [`FirmwareAssembler::reset`]
/// (call it when sending the 0x4AF query).
#[derive(Clone, Debug, Default)]
pub struct FirmwareAssembler {
    buffer: Vec<u8>,
    last_t: Option<f64>,
}

impl FirmwareAssembler {
    pub const GAP_S: f64 = 0.5;
    /// pyAgxArm's simulated reply is 11 frames (88 bytes); leave room.
    pub const MAX_BYTES: usize = 256;

    pub fn reset(&mut self) {
        self.buffer.clear();
        self.last_t = None;
    }

    /// Add one chunk received at time `t`; returns the version once it is readable.
    pub fn push(&mut self, chunk: &[u8], t: f64) -> Option<FirmwareVersion> {
        let new_reply = match self.last_t {
            // A NaN gap also counts as a new reply.
            Some(last) => {
                use std::cmp::Ordering::{Equal, Less};
                !matches!((t - last).partial_cmp(&Self::GAP_S), Some(Less | Equal))
            }
            None => false,
        };
        if new_reply || self.buffer.len() + chunk.len() > Self::MAX_BYTES {
            self.buffer.clear();
        }
        self.buffer.extend_from_slice(chunk);
        self.last_t = Some(t);
        FirmwareVersion::from_reply_bytes(&self.buffer)
    }

    pub fn bytes(&self) -> &[u8] {
        &self.buffer
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_and_orders() {
        let v = FirmwareVersion::parse("S-V1.6-3").unwrap();
        assert_eq!((v.major, v.minor, v.patch), (1, 6, 3));
        assert_eq!(v.to_string(), "S-V1.6-3");
        assert!(
            FirmwareVersion::parse("S-V1.8-10").unwrap()
                > FirmwareVersion::parse("S-V1.8-8").unwrap()
        );
        assert!(
            FirmwareVersion::parse("S-V1.10-0").unwrap()
                > FirmwareVersion::parse("S-V1.9-9").unwrap()
        );
        for bad in [
            "",
            "V1.6-3",
            "S-V1.6",
            "S-V1.x-3",
            "S-V-1.6-3",
            "S-V1.6-3a",
            "S-V1..6-3",
        ] {
            assert!(FirmwareVersion::parse(bad).is_err(), "{bad}");
        }
    }

    #[test]
    fn reply_in_one_frame_and_in_many() {
        assert_eq!(
            FirmwareVersion::from_reply_bytes(b"S-V1.6-3"),
            Some(FirmwareVersion {
                major: 1,
                minor: 6,
                patch: 3
            })
        );
        // The 88-byte layout: hardware version, padding, version at 60, date right after it.
        let mut reply = [b' '; 88];
        reply[..8].copy_from_slice(b"H-V1.2-1");
        reply[60..68].copy_from_slice(b"S-V1.8-8");
        reply[68..74].copy_from_slice(b"250101");
        let mut asm = FirmwareAssembler::default();
        let mut got = None;
        for (i, chunk) in reply.chunks(8).enumerate() {
            got = asm.push(chunk, i as f64 * 0.001);
            if i < 8 {
                assert_eq!(got, None, "chunk {i}");
            }
        }
        assert_eq!(
            got,
            Some(FirmwareVersion {
                major: 1,
                minor: 8,
                patch: 8
            })
        );
        // A partial version is not guessed at.
        assert_eq!(FirmwareVersion::from_reply_bytes(b"xxS-V1.8"), None);
    }

    #[test]
    fn a_late_chunk_starts_a_new_reply() {
        let mut asm = FirmwareAssembler::default();
        assert_eq!(asm.push(b"S-V1.6-", 0.0), None);
        assert_eq!(asm.push(b"3", 5.0), None);
        assert_eq!(asm.bytes(), b"3");
    }
}
