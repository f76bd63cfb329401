//! The one error type of the codec. Every failure is a value, never a panic: the bridge decides
//! whether a bad frame faults the arm, the codec only says what was wrong.

use thiserror::Error;

/// Why a frame could not be encoded or decoded.
///
/// Encode-side variants ([`CodecError::NonFinite`], [`CodecError::OutOfRange`],
/// [`CodecError::UnknownCode`], [`CodecError::UnknownName`]) mean the caller asked for something
/// the wire cannot carry. Decode-side variants ([`CodecError::WrongLength`],
/// [`CodecError::BadChecksum`], [`CodecError::InvalidEnum`], [`CodecError::ReadOutOfRange`])
/// mean a frame of an ID we do decode arrived malformed. The field-access variants come from the generic field interface
/// ([`super::Fields`]) used by the Python bindings.
#[derive(Clone, Debug, PartialEq, Error)]
pub enum CodecError {
    /// A NaN or infinity where a finite number is required.
    #[error("{field}: value is not finite")]
    NonFinite { field: &'static str },
    /// A finite value outside what the field may carry (in SI units, after rounding).
    #[error("{field}: {value} is outside [{min}, {max}]")]
    OutOfRange {
        field: &'static str,
        value: f64,
        min: f64,
        max: f64,
    },
    /// An integer code for an enumerated field that the protocol does not define (encode side).
    #[error("{field}: {code} is not a valid code")]
    UnknownCode { field: &'static str, code: i64 },
    /// A name for an enumerated field that the protocol does not define (encode side).
    #[error("{field}: unknown name {name:?} (expected one of: {expected})")]
    UnknownName {
        field: &'static str,
        name: String,
        expected: String,
    },
    /// A frame of a known ID with the wrong data length.
    #[error("frame 0x{id:03X}: data length {got}, expected {min}..={max}")]
    WrongLength {
        id: u32,
        min: usize,
        max: usize,
        got: usize,
    },
    /// A V2 MIT frame whose 4-bit XOR checksum does not match its first seven bytes.
    #[error("frame 0x{id:03X}: checksum 0x{got:X}, computed 0x{expected:X}")]
    BadChecksum { id: u32, expected: u8, got: u8 },
    /// A frame of a known ID carrying a value its enumerated field cannot take.
    #[error("frame 0x{id:03X}: {field} = 0x{value:02X} is not a defined value")]
    InvalidEnum {
        id: u32,
        field: &'static str,
        value: u8,
    },
    /// A host command carrying a number outside the range its encoder accepts (see the policy
    /// on out-of-range readings in [`super`]).
    #[error("frame 0x{id:03X}: {field} = {value} is outside [{min}, {max}]")]
    ReadOutOfRange {
        id: u32,
        field: &'static str,
        value: f64,
        min: f64,
        max: f64,
    },
    /// `encode` was asked for a CAN ID that is not in the catalogue.
    #[error("0x{id:03X} is not a frame this codec encodes")]
    NotEncodable { id: u32 },
    /// A required field is missing from a field set.
    #[error("missing field {field:?}")]
    MissingField { field: &'static str },
    /// A field holds a value of the wrong type.
    #[error("field {field:?}: expected {expected}")]
    WrongType {
        field: &'static str,
        expected: &'static str,
    },
    /// A field set names a field the frame does not have (a typo guard).
    #[error("frame 0x{id:03X} has no field {field:?}")]
    UnknownField { id: u32, field: String },
}

impl CodecError {
    /// True for the variants that describe a malformed received frame.
    pub fn is_decode_error(&self) -> bool {
        matches!(
            self,
            CodecError::WrongLength { .. }
                | CodecError::BadChecksum { .. }
                | CodecError::InvalidEnum { .. }
                | CodecError::ReadOutOfRange { .. }
        )
    }
}

/// The codec's result type.
pub type Result<T> = std::result::Result<T, CodecError>;
