//! The trait every frame body implements, and the bit-flag helpers shared by several frames.

use super::error::Result;
use super::fields::{Fields, Value};
use super::protocol::Protocol;

/// One frame's payload: bytes ⇄ struct ⇄ fields.
///
/// `index` is the position of the ID inside a multi-ID family (0 for single-ID frames): the joint
/// pair of 0x155-0x157, the joint of 0x15A-0x15F or 0x251-0x256, ... The ID itself is only used
/// to name the frame in errors.
pub trait FrameBody: Sized {
    fn write(&self, protocol: Protocol, data: &mut [u8; 8]) -> Result<()>;
    fn read(id: u32, index: u8, data: &[u8; 8], protocol: Protocol) -> Result<Self>;
    fn to_fields(&self, protocol: Protocol, fields: &mut Fields);
    fn from_fields(index: u8, fields: &Fields, protocol: Protocol) -> Result<Self>;
}

/// Write the eight bits of a status byte as named booleans (bit 0 first).
pub fn bits_to_fields(names: &[&'static str; 8], byte: u8, fields: &mut Fields) {
    for (bit, name) in names.iter().enumerate() {
        fields.push(name, Value::Bool(byte & (1 << bit) != 0));
    }
}

/// Read a status byte back from named booleans (a missing name is a clear bit).
pub fn bits_from_fields(names: &[&'static str; 8], fields: &Fields) -> Result<u8> {
    let mut byte = 0u8;
    for (bit, name) in names.iter().enumerate() {
        if fields.boolean_or(name, false)? {
            byte |= 1 << bit;
        }
    }
    Ok(byte)
}
