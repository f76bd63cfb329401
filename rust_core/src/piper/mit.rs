//! MIT pass-through frames 0x15A-0x15F (one per joint), in both firmware variants.
//!
//! Each quantity is mapped linearly onto an unsigned field, exactly as the SDK's `FloatToUint`:
//! `u = trunc((x - min) * (2^bits - 1) / (max - min))` (truncation, not rounding, so our bytes
//! equal the SDK's). Unlike the SDK, a value outside `[min, max]` is an error instead of an
//! `OverflowError` (pos) or a silent wrap through the bit masks (the 12-bit fields).
//!
//! Decoding maps `u` back to the *centre* of its quantisation step, `min + (u + 0.5) * step`,
//! clamped to `[min, max]`: truncation put the sender's value somewhere in that step, the centre
//! is the unbiased estimate, and it re-encodes to the same `u` without floating-point doubt.
//!
//! | byte | V2 (fw < S-V1.8-8) | V3 (fw >= S-V1.8-8) |
//! |---|---|---|
//! | B0-1 | pos (16 bit) | same |
//! | B2, B3 hi | vel (12 bit) | same |
//! | B3 lo, B4 | kp (12 bit) | same |
//! | B5, B6 hi | kd (12 bit) | same |
//! | B6 lo, B7 hi | torque (8 bit, ±8 N·m) | B6 lo, B7: torque (12 bit, ±16 N·m) |
//! | B7 lo | XOR of B0..B6, low nibble | — |
//!
//! The torque the joint actually applies differs from the sent value on some firmware (a vendor
//! Q&A: 4x on J1-3 up to fw 1.8-2; pyAgxArm also divides by 0.813252 on J4-6): that scaling is a
//! profile concern of the bridge, the codec carries the number it is given.

use super::body::FrameBody;
use super::error::{CodecError, Result};
use super::fields::{Fields, Value};
use super::protocol::Protocol;
use super::units::finite;

/// One linear MIT field.
#[derive(Clone, Copy, Debug)]
pub struct MitField {
    pub name: &'static str,
    pub min: f64,
    pub max: f64,
    pub bits: u32,
}

impl MitField {
    fn full(self) -> u32 {
        (1u32 << self.bits) - 1
    }

    /// SI → unsigned field, truncating like the SDK; out of range is an error.
    pub fn encode(self, x: f64) -> Result<u32> {
        let x = finite(self.name, x)?;
        if !(self.min..=self.max).contains(&x) {
            return Err(CodecError::OutOfRange {
                field: self.name,
                value: x,
                min: self.min,
                max: self.max,
            });
        }
        let span = self.max - self.min;
        let u = ((x - self.min) * self.full() as f64 / span) as u32; // trunc; x >= min
        Ok(u.min(self.full()))
    }

    /// Unsigned field → the centre of its quantisation step.
    pub fn decode(self, u: u32) -> f64 {
        let step = (self.max - self.min) / self.full() as f64;
        (self.min + (u as f64 + 0.5) * step).clamp(self.min, self.max)
    }
}

pub const POS: MitField = MitField {
    name: "pos_rad",
    min: -12.5,
    max: 12.5,
    bits: 16,
};
pub const VEL: MitField = MitField {
    name: "vel_radps",
    min: -45.0,
    max: 45.0,
    bits: 12,
};
pub const KP: MitField = MitField {
    name: "kp",
    min: 0.0,
    max: 500.0,
    bits: 12,
};
/// The SDK's kd range is -5..5 (a negative gain is meaningless, but it is the mapping).
pub const KD: MitField = MitField {
    name: "kd",
    min: -5.0,
    max: 5.0,
    bits: 12,
};
/// V2 torque: 8 bits over ±8 N·m (the docstring's ±18 is not what the code does).
pub const TORQUE_V2: MitField = MitField {
    name: "torque_nm",
    min: -8.0,
    max: 8.0,
    bits: 8,
};
/// V3 torque: 12 bits over ±16 N·m.
pub const TORQUE_V3: MitField = MitField {
    name: "torque_nm",
    min: -16.0,
    max: 16.0,
    bits: 12,
};

pub fn torque_field(protocol: Protocol) -> MitField {
    match protocol {
        Protocol::V2 => TORQUE_V2,
        Protocol::V3 => TORQUE_V3,
    }
}

/// The V2 checksum: XOR of B0..B6, low nibble.
pub fn checksum(d: &[u8; 8]) -> u8 {
    d[..7].iter().fold(0, |a, b| a ^ b) & 0x0F
}

/// One joint's MIT command: `T = kp (pos - p) + kd (vel - v) + torque`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct MitCommand {
    /// 1-6 (ID 0x159 + joint).
    pub joint: u8,
    pub pos_rad: f64,
    pub vel_radps: f64,
    pub kp: f64,
    pub kd: f64,
    pub torque_nm: f64,
}

impl FrameBody for MitCommand {
    fn write(&self, protocol: Protocol, d: &mut [u8; 8]) -> Result<()> {
        let pos = POS.encode(self.pos_rad)?;
        let vel = VEL.encode(self.vel_radps)?;
        let kp = KP.encode(self.kp)?;
        let kd = KD.encode(self.kd)?;
        let t = torque_field(protocol).encode(self.torque_nm)?;
        d[0] = (pos >> 8) as u8;
        d[1] = pos as u8;
        d[2] = (vel >> 4) as u8;
        d[3] = ((vel & 0xF) << 4 | kp >> 8) as u8;
        d[4] = kp as u8;
        d[5] = (kd >> 4) as u8;
        match protocol {
            Protocol::V2 => {
                d[6] = ((kd & 0xF) << 4 | t >> 4) as u8;
                d[7] = ((t & 0xF) << 4) as u8;
                d[7] |= checksum(d);
            }
            Protocol::V3 => {
                d[6] = ((kd & 0xF) << 4 | t >> 8) as u8;
                d[7] = t as u8;
            }
        }
        Ok(())
    }

    fn read(id: u32, index: u8, d: &[u8; 8], protocol: Protocol) -> Result<Self> {
        let b = |i: usize| d[i] as u32;
        let t = match protocol {
            Protocol::V2 => {
                let expected = checksum(d);
                let got = d[7] & 0x0F;
                if expected != got {
                    return Err(CodecError::BadChecksum { id, expected, got });
                }
                (b(6) & 0xF) << 4 | b(7) >> 4
            }
            Protocol::V3 => (b(6) & 0xF) << 8 | b(7),
        };
        Ok(MitCommand {
            joint: index + 1,
            pos_rad: POS.decode(b(0) << 8 | b(1)),
            vel_radps: VEL.decode(b(2) << 4 | b(3) >> 4),
            kp: KP.decode((b(3) & 0xF) << 8 | b(4)),
            kd: KD.decode(b(5) << 4 | b(6) >> 4),
            torque_nm: torque_field(protocol).decode(t),
        })
    }

    fn to_fields(&self, _: Protocol, f: &mut Fields) {
        f.push("pos_rad", Value::Float(self.pos_rad));
        f.push("vel_radps", Value::Float(self.vel_radps));
        f.push("kp", Value::Float(self.kp));
        f.push("kd", Value::Float(self.kd));
        f.push("torque_nm", Value::Float(self.torque_nm));
    }

    fn from_fields(index: u8, f: &Fields, _: Protocol) -> Result<Self> {
        Ok(MitCommand {
            joint: index + 1,
            pos_rad: f.float("pos_rad")?,
            vel_radps: f.float_or("vel_radps", 0.0)?,
            kp: f.float("kp")?,
            kd: f.float("kd")?,
            torque_nm: f.float_or("torque_nm", 0.0)?,
        })
    }
}
