//! Unit conversion between SI values at the API and the integers on the wire, and the big-endian
//! byte helpers.
//!
//! **Rounding.** SI → wire is `round(value * units_per_si)` with Rust's [`f64::round`], i.e. round
//! half away from zero (Python's `round` is half-to-even; the two differ only on exact halves).
//! The range check is made on the rounded integer, so `5.0004 N·m` is a valid 5000 while
//! `5.0005 N·m` (5001) is out of range. Wire → SI is `n / units_per_si`, which re-encodes to the
//! same `n` exactly (the relative error of one division is far below half a unit).
//!
//! **Angles.** 0.001° per unit with the exact factor `180000 / π` (the vendor demos use
//! 57295.7795 and the ROS node 180000/3.14, a 0.05 % error).

use super::error::{CodecError, Result};
use std::f64::consts::PI;

/// Wire units of 0.001° per radian.
pub const MILLIDEG_PER_RAD: f64 = 180_000.0 / PI;
/// Wire units of 0.1° per radian (0x473/0x474 joint-limit angles).
pub const DECIDEG_PER_RAD: f64 = 1_800.0 / PI;
/// Wire units of 0.001 mm per metre (end-pose position, gripper stroke).
pub const MICROMETRES_PER_M: f64 = 1_000_000.0;
/// Wire units of 0.001 per SI unit (N·m, A, rad/s, m/s, ...).
pub const MILLI: f64 = 1_000.0;
/// Wire units of 0.01 per SI unit (0x475/0x47C acceleration, rad/s²).
pub const CENTI: f64 = 100.0;
/// Wire units of 0.1 per SI unit (0x261 voltage, V).
pub const DECI: f64 = 10.0;

/// Reject NaN and infinities.
pub fn finite(field: &'static str, value: f64) -> Result<f64> {
    if value.is_finite() {
        Ok(value)
    } else {
        Err(CodecError::NonFinite { field })
    }
}

/// SI value → wire integer in `[min, max]`, rounding half away from zero.
pub fn to_wire(
    field: &'static str,
    value: f64,
    units_per_si: f64,
    min: i64,
    max: i64,
) -> Result<i64> {
    let value = finite(field, value)?;
    let rounded = (value * units_per_si).round();
    if rounded >= min as f64 && rounded <= max as f64 {
        Ok(rounded as i64)
    } else {
        Err(CodecError::OutOfRange {
            field,
            value,
            min: min as f64 / units_per_si,
            max: max as f64 / units_per_si,
        })
    }
}

/// Wire integer → SI value.
pub fn from_wire(n: i64, units_per_si: f64) -> f64 {
    n as f64 / units_per_si
}

/// An integer field given as an integer: check `[min, max]`.
pub fn int_in(field: &'static str, value: i64, min: i64, max: i64) -> Result<i64> {
    if (min..=max).contains(&value) {
        Ok(value)
    } else {
        Err(CodecError::OutOfRange {
            field,
            value: value as f64,
            min: min as f64,
            max: max as f64,
        })
    }
}

// ---- big-endian byte helpers (the protocol is big-endian, two's complement) --------------------

pub fn get_i32(d: &[u8; 8], at: usize) -> i32 {
    i32::from_be_bytes([d[at], d[at + 1], d[at + 2], d[at + 3]])
}
pub fn get_i16(d: &[u8; 8], at: usize) -> i16 {
    i16::from_be_bytes([d[at], d[at + 1]])
}
pub fn get_u16(d: &[u8; 8], at: usize) -> u16 {
    u16::from_be_bytes([d[at], d[at + 1]])
}
pub fn put_i32(d: &mut [u8; 8], at: usize, v: i32) {
    d[at..at + 4].copy_from_slice(&v.to_be_bytes());
}
pub fn put_i16(d: &mut [u8; 8], at: usize, v: i16) {
    d[at..at + 2].copy_from_slice(&v.to_be_bytes());
}
pub fn put_u16(d: &mut [u8; 8], at: usize, v: u16) {
    d[at..at + 2].copy_from_slice(&v.to_be_bytes());
}

/// SI → int32 wire field (joint angles, end pose, gripper stroke).
pub fn si_to_i32(field: &'static str, value: f64, units_per_si: f64) -> Result<i32> {
    to_wire(field, value, units_per_si, i32::MIN as i64, i32::MAX as i64).map(|n| n as i32)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rounds_half_away_from_zero() {
        assert_eq!(to_wire("x", 0.0025, 1000.0, -10, 10).unwrap(), 3);
        assert_eq!(to_wire("x", -0.0025, 1000.0, -10, 10).unwrap(), -3);
        assert_eq!(to_wire("x", 0.0014, 1000.0, -10, 10).unwrap(), 1);
    }

    #[test]
    fn range_is_checked_after_rounding() {
        assert_eq!(to_wire("e", 5.0004, MILLI, 0, 5000).unwrap(), 5000);
        assert!(matches!(
            to_wire("e", 5.0005, MILLI, 0, 5000),
            Err(CodecError::OutOfRange { field: "e", .. })
        ));
        assert!(matches!(
            to_wire("e", f64::NAN, MILLI, 0, 5000),
            Err(CodecError::NonFinite { field: "e" })
        ));
        assert!(matches!(
            si_to_i32("q", 1e9, MILLIDEG_PER_RAD),
            Err(CodecError::OutOfRange { .. })
        ));
    }

    #[test]
    fn wire_to_si_reencodes_exactly() {
        for n in [
            -2_147_483_648i64,
            -1_745,
            -1,
            0,
            1,
            11_459,
            90_000,
            2_147_483_647,
        ] {
            let si = from_wire(n, MILLIDEG_PER_RAD);
            assert_eq!(si_to_i32("q", si, MILLIDEG_PER_RAD).unwrap() as i64, n);
        }
    }
}
