//! A small, generic view of a frame's fields: name → [`Value`].
//!
//! It is what Python sees (`Frame.fields`, `encode_frame(can_id, fields)`), what logs print, and
//! what the emulator of a later issue can read without matching on every frame type. Each frame
//! struct writes its fields with `to_fields` and reads them back with `from_fields`;
//! `from_fields(to_fields(x)) == x` is a tested property.

use super::codes::WireEnum;
use super::error::{CodecError, Result};
use super::protocol::{Mounting, MoveMode};
use std::borrow::Cow;

/// One field value. Enumerated fields are [`Value::Name`]s (snake_case); on input an
/// [`Value::Int`] wire code is accepted for them too.
#[derive(Clone, Debug, PartialEq)]
pub enum Value {
    Int(i64),
    Float(f64),
    Bool(bool),
    Name(Cow<'static, str>),
    /// "Leave unchanged" (the 0x7FFF sentinel of the limit-setting frames); `None` in Python.
    Unchanged,
    Floats(Vec<f64>),
    Ints(Vec<i64>),
    /// Read-only per-joint flags (derived values in aggregator readings).
    Bools(Vec<bool>),
    Bytes(Vec<u8>),
}

/// An ordered set of named fields.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Fields {
    entries: Vec<(Cow<'static, str>, Value)>,
}

impl Fields {
    pub fn new() -> Fields {
        Fields::default()
    }

    pub fn push(&mut self, key: &'static str, value: Value) {
        self.entries.push((Cow::Borrowed(key), value));
    }

    /// Insert with an owned key (for callers that build fields from outside, e.g. Python).
    pub fn insert(&mut self, key: String, value: Value) {
        if let Some(slot) = self.entries.iter_mut().find(|(k, _)| *k == key) {
            slot.1 = value;
        } else {
            self.entries.push((Cow::Owned(key), value));
        }
    }

    pub fn get(&self, key: &str) -> Option<&Value> {
        self.entries.iter().find(|(k, _)| k == key).map(|(_, v)| v)
    }

    pub fn iter(&self) -> impl Iterator<Item = (&str, &Value)> {
        self.entries.iter().map(|(k, v)| (k.as_ref(), v))
    }

    pub fn keys(&self) -> impl Iterator<Item = &str> {
        self.entries.iter().map(|(k, _)| k.as_ref())
    }

    pub fn len(&self) -> usize {
        self.entries.len()
    }

    pub fn is_empty(&self) -> bool {
        self.entries.is_empty()
    }

    fn required(&self, key: &'static str) -> Result<&Value> {
        self.get(key).ok_or(CodecError::MissingField { field: key })
    }

    // ---- typed readers ------------------------------------------------------------------------

    pub fn float(&self, key: &'static str) -> Result<f64> {
        as_float(key, self.required(key)?)
    }

    pub fn float_or(&self, key: &'static str, default: f64) -> Result<f64> {
        self.get(key).map_or(Ok(default), |v| as_float(key, v))
    }

    /// A float or [`Value::Unchanged`]; a missing key also means unchanged.
    pub fn opt_float(&self, key: &'static str) -> Result<Option<f64>> {
        match self.get(key) {
            None | Some(Value::Unchanged) => Ok(None),
            Some(v) => as_float(key, v).map(Some),
        }
    }

    pub fn int(&self, key: &'static str) -> Result<i64> {
        as_int(key, self.required(key)?)
    }

    pub fn int_or(&self, key: &'static str, default: i64) -> Result<i64> {
        self.get(key).map_or(Ok(default), |v| as_int(key, v))
    }

    pub fn boolean_or(&self, key: &'static str, default: bool) -> Result<bool> {
        match self.get(key) {
            None => Ok(default),
            Some(Value::Bool(b)) => Ok(*b),
            Some(_) => Err(CodecError::WrongType {
                field: key,
                expected: "bool",
            }),
        }
    }

    pub fn floats<const N: usize>(&self, key: &'static str) -> Result<[f64; N]> {
        let wrong = CodecError::WrongType {
            field: key,
            expected: "a sequence of numbers of the frame's length",
        };
        match self.required(key)? {
            Value::Floats(v) if v.len() == N => Ok(std::array::from_fn(|i| v[i])),
            Value::Ints(v) if v.len() == N => Ok(std::array::from_fn(|i| v[i] as f64)),
            _ => Err(wrong),
        }
    }

    pub fn ints<const N: usize>(&self, key: &'static str) -> Result<[i64; N]> {
        match self.required(key)? {
            Value::Ints(v) if v.len() == N => Ok(std::array::from_fn(|i| v[i])),
            _ => Err(CodecError::WrongType {
                field: key,
                expected: "a sequence of integers of the frame's length",
            }),
        }
    }

    pub fn bytes(&self, key: &'static str) -> Result<Vec<u8>> {
        match self.required(key)? {
            Value::Bytes(b) => Ok(b.clone()),
            _ => Err(CodecError::WrongType {
                field: key,
                expected: "bytes",
            }),
        }
    }

    /// An enumerated field, by name or by wire code.
    pub fn code<E: WireEnum>(&self, key: &'static str) -> Result<E> {
        enum_value(key, self.required(key)?)
    }

    pub fn code_or<E: WireEnum>(&self, key: &'static str, default: E) -> Result<E> {
        self.get(key).map_or(Ok(default), |v| enum_value(key, v))
    }

    pub fn move_mode(&self, key: &'static str, protocol: super::Protocol) -> Result<MoveMode> {
        match self.required(key)? {
            Value::Name(n) => MoveMode::from_name(n).ok_or_else(|| CodecError::UnknownName {
                field: key,
                name: n.to_string(),
                expected: MoveMode::ALL.map(|m| m.name()).join(", "),
            }),
            Value::Int(c) => u8::try_from(*c)
                .ok()
                .and_then(|c| MoveMode::from_code(c, protocol))
                .ok_or(CodecError::UnknownCode {
                    field: key,
                    code: *c,
                }),
            _ => Err(CodecError::WrongType {
                field: key,
                expected: "a name (str) or a wire code (int)",
            }),
        }
    }

    pub fn mounting_or(
        &self,
        key: &'static str,
        default: Mounting,
        protocol: super::Protocol,
    ) -> Result<Mounting> {
        let m = match self.get(key) {
            None => return Ok(default),
            Some(Value::Name(n)) => {
                Mounting::from_name(n).ok_or_else(|| CodecError::UnknownName {
                    field: key,
                    name: n.to_string(),
                    expected: Mounting::ALL.map(|m| m.name()).join(", "),
                })?
            }
            Some(Value::Int(c)) => u8::try_from(*c)
                .ok()
                .and_then(|c| Mounting::from_code(c, protocol))
                .ok_or(CodecError::UnknownCode {
                    field: key,
                    code: *c,
                })?,
            Some(_) => {
                return Err(CodecError::WrongType {
                    field: key,
                    expected: "a name (str) or a wire code (int)",
                })
            }
        };
        if m.exists_in(protocol) {
            Ok(m)
        } else {
            Err(CodecError::UnknownCode {
                field: key,
                code: m.code() as i64,
            })
        }
    }

    /// Fail on any key that `known` (the fields the frame writes) does not have.
    pub fn check_known(&self, id: u32, known: &Fields) -> Result<()> {
        match self.keys().find(|k| known.get(k).is_none()) {
            Some(k) => Err(CodecError::UnknownField {
                id,
                field: k.to_string(),
            }),
            None => Ok(()),
        }
    }
}

fn as_float(key: &'static str, v: &Value) -> Result<f64> {
    match v {
        Value::Float(f) => Ok(*f),
        Value::Int(i) => Ok(*i as f64),
        _ => Err(CodecError::WrongType {
            field: key,
            expected: "a number",
        }),
    }
}

fn as_int(key: &'static str, v: &Value) -> Result<i64> {
    match v {
        Value::Int(i) => Ok(*i),
        _ => Err(CodecError::WrongType {
            field: key,
            expected: "an integer",
        }),
    }
}

fn enum_value<E: WireEnum>(key: &'static str, v: &Value) -> Result<E> {
    match v {
        Value::Name(n) => E::from_name(n).ok_or_else(|| CodecError::UnknownName {
            field: key,
            name: n.to_string(),
            expected: E::names(),
        }),
        Value::Int(c) => {
            u8::try_from(*c)
                .ok()
                .and_then(E::from_code)
                .ok_or(CodecError::UnknownCode {
                    field: key,
                    code: *c,
                })
        }
        _ => Err(CodecError::WrongType {
            field: key,
            expected: "a name (str) or a wire code (int)",
        }),
    }
}

/// Shorthand for an enum's name as a field value.
pub fn name(n: &'static str) -> Value {
    Value::Name(Cow::Borrowed(n))
}

/// An optional float: `None` is [`Value::Unchanged`].
pub fn opt(v: Option<f64>) -> Value {
    v.map_or(Value::Unchanged, Value::Float)
}
