//! Python bindings of the PiPER CAN codec and the arm-state aggregator.
//!
//! Single-frame calls (`decode_frame`, `encode_frame`, `encode_joint_command`, `feed`) do not
//! release the GIL: their Rust work is 20-100 ns, less than releasing and re-taking the GIL
//! costs. Batch calls (`ArmStateAggregator.feed_many`) copy their input while holding the GIL,
//! then release it for the Rust work.

use std::sync::{Mutex, MutexGuard};

use cueflow_core::piper::{
    self as core, CodecError, Decoded, FeedOutcome, Fields, GripperEnable, Value, WireEnum,
};
use pyo3::exceptions::{PyOverflowError, PyTypeError};
use pyo3::prelude::*;
use pyo3::types::{
    PyBool, PyByteArray, PyBytes, PyDict, PyFloat, PyInt, PyList, PyString, PyTuple,
};

use crate::errors::{FrameDecodeError, NonFiniteError, ValueRangeError};

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<Protocol>()?;
    m.add_class::<FirmwareVersion>()?;
    m.add_class::<Frame>()?;
    m.add_class::<NotOurs>()?;
    m.add_class::<Reading>()?;
    m.add_class::<ArmState>()?;
    m.add_class::<ArmStateAggregator>()?;
    m.add_function(wrap_pyfunction!(decode_frame, m)?)?;
    m.add_function(wrap_pyfunction!(encode_frame, m)?)?;
    m.add_function(wrap_pyfunction!(encode_joint_command, m)?)?;
    m.add_function(wrap_pyfunction!(encode_joint_command_into, m)?)?;
    Ok(())
}

/// The Python exception for a codec error (a function: the orphan rule forbids `impl From`).
pub fn codec_err(e: CodecError) -> PyErr {
    let msg = e.to_string();
    match e {
        CodecError::NonFinite { .. } => NonFiniteError::new_err(msg),
        CodecError::OutOfRange { .. }
        | CodecError::UnknownCode { .. }
        | CodecError::UnknownName { .. }
        | CodecError::NotEncodable { .. } => ValueRangeError::new_err(msg),
        CodecError::WrongLength { .. }
        | CodecError::BadChecksum { .. }
        | CodecError::InvalidEnum { .. }
        | CodecError::ReadOutOfRange { .. } => FrameDecodeError::new_err(msg),
        // Misuse of the Python field interface: the usual Python signal for a bad argument.
        CodecError::MissingField { .. }
        | CodecError::WrongType { .. }
        | CodecError::UnknownField { .. } => PyTypeError::new_err(msg),
    }
}

/// A CAN identifier argument. Python ints have no bound: one outside u32 (-1, 2**32, ...) is a
/// `ValueRangeError` that names it, not the `OverflowError` of a plain `u32` argument.
#[derive(Clone, Copy)]
struct CanId(u32);

impl<'a, 'py> FromPyObject<'a, 'py> for CanId {
    type Error = PyErr;

    fn extract(obj: Borrowed<'a, 'py, PyAny>) -> PyResult<Self> {
        match obj.extract::<u32>() {
            Ok(id) => Ok(CanId(id)),
            Err(e) if e.is_instance_of::<PyOverflowError>(obj.py()) => {
                Err(ValueRangeError::new_err(format!(
                    "can_id {}: not a CAN identifier (outside [0, 0x{:X}])",
                    obj.str()?,
                    u32::MAX
                )))
            }
            Err(e) => Err(e),
        }
    }
}

// ---- protocol and firmware ---------------------------------------------------------------------

/// The firmware protocol variant: V2 before S-V1.8-8, V3 from it. Choose it with
/// `Protocol.from_firmware(...)`, never by guessing: the MIT frames differ.
#[pyclass(frozen, eq, eq_int, hash, from_py_object, module = "cueflow_rt._rust")]
#[derive(Clone, Copy, PartialEq, Eq, Hash)]
pub enum Protocol {
    V2,
    V3,
}

impl From<Protocol> for core::Protocol {
    fn from(p: Protocol) -> core::Protocol {
        match p {
            Protocol::V2 => core::Protocol::V2,
            Protocol::V3 => core::Protocol::V3,
        }
    }
}

impl From<core::Protocol> for Protocol {
    fn from(p: core::Protocol) -> Protocol {
        match p {
            core::Protocol::V2 => Protocol::V2,
            core::Protocol::V3 => Protocol::V3,
        }
    }
}

#[pymethods]
impl Protocol {
    /// The protocol a firmware speaks; `version` is a `FirmwareVersion` or a string "S-Vx.y-z".
    #[staticmethod]
    fn from_firmware(version: &Bound<'_, PyAny>) -> PyResult<Protocol> {
        let v = firmware_arg(version)?;
        Ok(core::Protocol::from_firmware(v).into())
    }
}

fn firmware_arg(obj: &Bound<'_, PyAny>) -> PyResult<core::FirmwareVersion> {
    if let Ok(v) = obj.cast::<FirmwareVersion>() {
        return Ok(v.get().inner);
    }
    if let Ok(s) = obj.cast::<PyString>() {
        return core::FirmwareVersion::parse(s.to_str()?)
            .map_err(|e| ValueRangeError::new_err(e.to_string()));
    }
    Err(PyTypeError::new_err(
        "expected a FirmwareVersion or a string like 'S-V1.6-3'",
    ))
}

/// A firmware version S-V<major>.<minor>-<patch>, ordered as the tuple.
#[pyclass(frozen, eq, ord, hash, from_py_object, module = "cueflow_rt._rust")]
#[derive(Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct FirmwareVersion {
    inner: core::FirmwareVersion,
}

#[pymethods]
impl FirmwareVersion {
    #[new]
    fn new(major: u16, minor: u16, patch: u16) -> Self {
        FirmwareVersion {
            inner: core::FirmwareVersion {
                major,
                minor,
                patch,
            },
        }
    }

    /// Parse "S-V1.6-3"; a malformed string raises ValueRangeError.
    #[staticmethod]
    fn parse(text: &str) -> PyResult<Self> {
        core::FirmwareVersion::parse(text)
            .map(|inner| FirmwareVersion { inner })
            .map_err(|e| ValueRangeError::new_err(e.to_string()))
    }

    /// The version inside concatenated 0x4AF payloads (8 bytes from the first "S-V", as the
    /// SDK reads it), or None while incomplete.
    #[staticmethod]
    fn from_reply_bytes(data: &[u8]) -> Option<Self> {
        core::FirmwareVersion::from_reply_bytes(data).map(|inner| FirmwareVersion { inner })
    }

    #[getter]
    fn major(&self) -> u16 {
        self.inner.major
    }
    #[getter]
    fn minor(&self) -> u16 {
        self.inner.minor
    }
    #[getter]
    fn patch(&self) -> u16 {
        self.inner.patch
    }
    /// The protocol variant this firmware speaks.
    #[getter]
    fn protocol(&self) -> Protocol {
        core::Protocol::from_firmware(self.inner).into()
    }
    fn __str__(&self) -> String {
        self.inner.to_string()
    }
    fn __repr__(&self) -> String {
        format!("FirmwareVersion({:?})", self.inner.to_string())
    }
}

// ---- values and fields ---------------------------------------------------------------------------

fn value_to_py<'py>(py: Python<'py>, v: &Value) -> PyResult<Bound<'py, PyAny>> {
    Ok(match v {
        Value::Int(i) => i.into_pyobject(py)?.into_any(),
        Value::Float(f) => f.into_pyobject(py)?.into_any(),
        Value::Bool(b) => PyBool::new(py, *b).to_owned().into_any(),
        Value::Name(n) => PyString::new(py, n).into_any(),
        Value::Unchanged => py.None().into_bound(py),
        Value::Floats(v) => PyTuple::new(py, v)?.into_any(),
        Value::Ints(v) => PyTuple::new(py, v)?.into_any(),
        Value::Bools(v) => PyTuple::new(py, v)?.into_any(),
        Value::Bytes(b) => PyBytes::new(py, b).into_any(),
    })
}

fn fields_to_dict<'py>(py: Python<'py>, fields: &Fields) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    for (k, v) in fields.iter() {
        d.set_item(k, value_to_py(py, v)?)?;
    }
    Ok(d)
}

fn py_to_value(key: &str, obj: &Bound<'_, PyAny>) -> PyResult<Value> {
    if obj.is_none() {
        return Ok(Value::Unchanged);
    }
    if let Ok(b) = obj.cast::<PyBool>() {
        return Ok(Value::Bool(b.is_true()));
    }
    if obj.is_instance_of::<PyInt>() {
        return obj
            .extract::<i64>()
            .map(Value::Int)
            .map_err(|_| ValueRangeError::new_err(format!("{key}: integer too large")));
    }
    if let Ok(f) = obj.cast::<PyFloat>() {
        return Ok(Value::Float(f.value()));
    }
    if let Ok(s) = obj.cast::<PyString>() {
        return Ok(Value::Name(s.to_str()?.to_string().into()));
    }
    if let Ok(b) = obj.cast::<PyBytes>() {
        return Ok(Value::Bytes(b.as_bytes().to_vec()));
    }
    if let Ok(b) = obj.cast::<PyByteArray>() {
        return Ok(Value::Bytes(b.to_vec()));
    }
    if obj.is_instance_of::<PyList>() || obj.is_instance_of::<PyTuple>() {
        let items: Vec<Bound<'_, PyAny>> = obj.try_iter()?.collect::<PyResult<_>>()?;
        let all_int = items
            .iter()
            .all(|i| i.is_instance_of::<PyInt>() && !i.is_instance_of::<PyBool>());
        if all_int {
            let ints = items
                .iter()
                .map(|i| i.extract::<i64>())
                .collect::<PyResult<Vec<_>>>()
                .map_err(|_| ValueRangeError::new_err(format!("{key}: integer too large")))?;
            return Ok(Value::Ints(ints));
        }
        let floats = items
            .iter()
            .map(|i| i.extract::<f64>())
            .collect::<PyResult<Vec<_>>>()
            .map_err(|_| PyTypeError::new_err(format!("{key}: expected a sequence of numbers")))?;
        return Ok(Value::Floats(floats));
    }
    Err(PyTypeError::new_err(format!(
        "{key}: unsupported value type {}",
        obj.get_type()
    )))
}

fn dict_to_fields(obj: Option<&Bound<'_, PyAny>>) -> PyResult<Fields> {
    let mut fields = Fields::new();
    let Some(obj) = obj else { return Ok(fields) };
    let items = obj
        .call_method0("items")
        .map_err(|_| PyTypeError::new_err("fields: expected a mapping of field name to value"))?;
    for item in items.try_iter()? {
        let (k, v): (String, Bound<'_, PyAny>) = item?.extract()?;
        let value = py_to_value(&k, &v)?;
        fields.insert(k, value);
    }
    Ok(fields)
}

/// CAN payload bytes from bytes, bytearray or any buffer-like sequence of ints (python-can's
/// `Message.data` is a bytearray). At most 64 bytes (CAN FD); the codec checks the length.
struct Payload {
    buf: [u8; 64],
    len: usize,
}

impl Payload {
    fn from_py(obj: &Bound<'_, PyAny>) -> PyResult<Payload> {
        let mut p = Payload {
            buf: [0; 64],
            len: 0,
        };
        let mut fill = |src: &[u8]| -> PyResult<()> {
            if src.len() > 64 {
                return Err(FrameDecodeError::new_err(format!(
                    "payload of {} bytes: longer than any CAN frame",
                    src.len()
                )));
            }
            p.buf[..src.len()].copy_from_slice(src);
            p.len = src.len();
            Ok(())
        };
        if let Ok(b) = obj.cast::<PyBytes>() {
            fill(b.as_bytes())?;
        } else if let Ok(b) = obj.cast::<PyByteArray>() {
            fill(&b.to_vec())?;
        } else {
            let v: Vec<u8> = obj
                .extract()
                .map_err(|_| PyTypeError::new_err("data: expected bytes or bytearray"))?;
            fill(&v)?;
        }
        Ok(p)
    }
    fn bytes(&self) -> &[u8] {
        &self.buf[..self.len]
    }
}

// ---- frames ------------------------------------------------------------------------------------

/// One decoded (or to-be-encoded) PiPER frame: `can_id`, `kind`, and its `fields` in SI units.
#[pyclass(frozen, module = "cueflow_rt._rust")]
pub struct Frame {
    inner: core::Frame,
    protocol: core::Protocol,
}

#[pymethods]
impl Frame {
    /// Build the frame of `can_id` from fields (as `encode_frame`, without encoding yet).
    #[new]
    #[pyo3(signature = (can_id, fields=None, protocol=Protocol::V2))]
    fn new(can_id: CanId, fields: Option<&Bound<'_, PyAny>>, protocol: Protocol) -> PyResult<Self> {
        let f = dict_to_fields(fields)?;
        let p = protocol.into();
        let inner = core::Frame::from_fields(can_id.0, &f, p).map_err(codec_err)?;
        Ok(Frame { inner, protocol: p })
    }

    #[getter]
    fn can_id(&self) -> u32 {
        self.inner.id()
    }
    /// A snake_case message name, e.g. "joint_target", "driver_high_speed".
    #[getter]
    fn kind(&self) -> &'static str {
        self.inner.kind()
    }
    /// True for host → arm frames.
    #[getter]
    fn is_command(&self) -> bool {
        self.inner.is_command()
    }
    #[getter]
    fn protocol(&self) -> Protocol {
        self.protocol.into()
    }
    /// The fields by name, SI units; enumerations as snake_case names, "unchanged" as None.
    #[getter]
    fn fields<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        fields_to_dict(py, &self.inner.to_fields(self.protocol))
    }
    /// One field by name.
    fn __getitem__<'py>(&self, py: Python<'py>, key: &str) -> PyResult<Bound<'py, PyAny>> {
        let fields = self.inner.to_fields(self.protocol);
        match fields.get(key) {
            Some(v) => value_to_py(py, v),
            None => Err(pyo3::exceptions::PyKeyError::new_err(key.to_string())),
        }
    }
    /// The frame's payload bytes.
    fn encode<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyBytes>> {
        let raw = self.inner.encode(self.protocol).map_err(codec_err)?;
        Ok(PyBytes::new(py, raw.bytes()))
    }
    fn __eq__(&self, other: &Bound<'_, PyAny>) -> bool {
        other
            .cast::<Frame>()
            .is_ok_and(|o| o.get().inner == self.inner && o.get().protocol == self.protocol)
    }
    fn __repr__(&self, py: Python<'_>) -> PyResult<String> {
        let fields = self.fields(py)?;
        Ok(format!(
            "Frame(0x{:03X} {} {})",
            self.inner.id(),
            self.inner.kind(),
            fields.repr()?
        ))
    }
}

/// A frame of an ID this codec does not decode: legitimate bus traffic to count and skip.
#[pyclass(frozen, eq, module = "cueflow_rt._rust")]
#[derive(PartialEq)]
pub struct NotOurs {
    #[pyo3(get)]
    can_id: u32,
}

#[pymethods]
impl NotOurs {
    #[new]
    fn new(can_id: CanId) -> Self {
        NotOurs { can_id: can_id.0 }
    }
    fn __repr__(&self) -> String {
        format!("NotOurs(0x{:03X})", self.can_id)
    }
}

/// Decode one received frame: a `Frame`, or `NotOurs` for IDs we do not decode. A malformed
/// frame of a known ID raises `FrameDecodeError` (a host command carrying a value its encoder
/// refuses included); a `can_id` outside u32 raises `ValueRangeError`.
#[pyfunction]
#[pyo3(signature = (can_id, data, protocol=Protocol::V2))]
fn decode_frame(
    py: Python<'_>,
    can_id: CanId,
    data: &Bound<'_, PyAny>,
    protocol: Protocol,
) -> PyResult<Py<PyAny>> {
    let CanId(can_id) = can_id;
    let payload = Payload::from_py(data)?;
    let p = protocol.into();
    match core::decode(can_id, payload.bytes(), p).map_err(codec_err)? {
        Decoded::Frame(inner) => Ok(Py::new(py, Frame { inner, protocol: p })?.into_any()),
        Decoded::NotOurs => Ok(Py::new(py, NotOurs { can_id })?.into_any()),
    }
}

/// Encode the frame of `can_id` from its fields (SI units; enumerations by name or code).
/// Optional fields default as the SDK does. Returns the payload bytes.
#[pyfunction]
#[pyo3(signature = (can_id, fields=None, protocol=Protocol::V2))]
fn encode_frame<'py>(
    py: Python<'py>,
    can_id: CanId,
    fields: Option<&Bound<'py, PyAny>>,
    protocol: Protocol,
) -> PyResult<Bound<'py, PyBytes>> {
    let f = dict_to_fields(fields)?;
    let p = protocol.into();
    let frame = core::Frame::from_fields(can_id.0, &f, p).map_err(codec_err)?;
    let raw = frame.encode(p).map_err(codec_err)?;
    Ok(PyBytes::new(py, raw.bytes()))
}

fn gripper_enable(name: &str) -> PyResult<GripperEnable> {
    GripperEnable::from_name(name).ok_or_else(|| {
        ValueRangeError::new_err(format!(
            "gripper_enable: unknown name {name:?} (expected one of: {})",
            GripperEnable::names()
        ))
    })
}

#[allow(clippy::too_many_arguments)]
fn joint_command(
    joints_rad: [f64; 6],
    gripper_m: Option<f64>,
    gripper_effort_nm: f64,
    gripper_enable_name: &str,
    speed_percent: i64,
    high_follow: bool,
    protocol: Protocol,
) -> PyResult<core::CommandFrames> {
    let speed = u8::try_from(speed_percent)
        .ok()
        .filter(|s| *s <= 100)
        .ok_or_else(|| {
            ValueRangeError::new_err(format!(
                "speed_percent: {speed_percent} is outside [0, 100]"
            ))
        })?;
    let gripper = match gripper_m {
        None => None,
        Some(stroke_m) => Some(core::GripperTarget {
            stroke_m,
            effort_nm: gripper_effort_nm,
            enable: gripper_enable(gripper_enable_name)?,
        }),
    };
    let cmd = core::JointCommand {
        q_rad: joints_rad,
        speed_percent: speed,
        high_follow,
        gripper,
    };
    core::encode_joint_command(&cmd, protocol.into()).map_err(codec_err)
}

/// The 200 Hz command set: 0x151 (CAN command, MOVE J, speed), 0x155-0x157 (joints, rad) and,
/// with `gripper_m`, 0x159 (finger opening, m). Returns `[(can_id, data), ...]` in send order.
#[pyfunction]
#[pyo3(signature = (joints_rad, gripper_m=None, gripper_effort_nm=1.0, gripper_enable="enable", speed_percent=100, high_follow=false, protocol=Protocol::V2))]
#[allow(clippy::too_many_arguments)]
fn encode_joint_command<'py>(
    py: Python<'py>,
    joints_rad: [f64; 6],
    gripper_m: Option<f64>,
    gripper_effort_nm: f64,
    gripper_enable: &str,
    speed_percent: i64,
    high_follow: bool,
    protocol: Protocol,
) -> PyResult<Bound<'py, PyList>> {
    let frames = joint_command(
        joints_rad,
        gripper_m,
        gripper_effort_nm,
        gripper_enable,
        speed_percent,
        high_follow,
        protocol,
    )?;
    let list = PyList::empty(py);
    for f in frames.as_slice() {
        list.append((f.id, PyBytes::new(py, f.bytes())))?;
    }
    Ok(list)
}

/// As `encode_joint_command`, but writes the payloads into `buffer` (a bytearray of at least
/// 40 bytes: 8 per frame, in send order) and returns the CAN IDs. No bytes objects are created.
#[pyfunction]
#[pyo3(signature = (buffer, joints_rad, gripper_m=None, gripper_effort_nm=1.0, gripper_enable="enable", speed_percent=100, high_follow=false, protocol=Protocol::V2))]
#[allow(clippy::too_many_arguments)]
fn encode_joint_command_into(
    buffer: &Bound<'_, PyByteArray>,
    joints_rad: [f64; 6],
    gripper_m: Option<f64>,
    gripper_effort_nm: f64,
    gripper_enable: &str,
    speed_percent: i64,
    high_follow: bool,
    protocol: Protocol,
) -> PyResult<Vec<u32>> {
    let frames = joint_command(
        joints_rad,
        gripper_m,
        gripper_effort_nm,
        gripper_enable,
        speed_percent,
        high_follow,
        protocol,
    )?;
    let frames = frames.as_slice();
    if buffer.len() < 8 * frames.len() {
        return Err(ValueRangeError::new_err(format!(
            "buffer: {} bytes, need {}",
            buffer.len(),
            8 * frames.len()
        )));
    }
    // SAFETY: we hold the GIL and run no Python code while the slice is alive, so the
    // bytearray cannot be resized or read concurrently.
    let out = unsafe { buffer.as_bytes_mut() };
    for (i, f) in frames.iter().enumerate() {
        out[8 * i..8 * i + 8].copy_from_slice(&f.data);
    }
    Ok(frames.iter().map(|f| f.id).collect())
}

// ---- aggregator --------------------------------------------------------------------------------

/// One piece of arm state: its `kind`, its `fields` (as a decoded frame's) and its `age_s`.
#[pyclass(frozen, module = "cueflow_rt._rust")]
pub struct Reading {
    kind: &'static str,
    fields: Fields,
    #[pyo3(get)]
    age_s: f64,
}

#[pymethods]
impl Reading {
    #[getter]
    fn kind(&self) -> &'static str {
        self.kind
    }
    #[getter]
    fn fields<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        fields_to_dict(py, &self.fields)
    }
    fn __getitem__<'py>(&self, py: Python<'py>, key: &str) -> PyResult<Bound<'py, PyAny>> {
        match self.fields.get(key) {
            Some(v) => value_to_py(py, v),
            None => Err(pyo3::exceptions::PyKeyError::new_err(key.to_string())),
        }
    }
    fn __repr__(&self, py: Python<'_>) -> PyResult<String> {
        Ok(format!(
            "Reading({} age_s={:.4} {})",
            self.kind,
            self.age_s,
            self.fields(py)?.repr()?
        ))
    }
}

fn reading(
    py: Python<'_>,
    frame: core::Frame,
    age_s: f64,
    protocol: core::Protocol,
    extra: impl FnOnce(&mut Fields),
) -> PyResult<Py<Reading>> {
    let mut fields = frame.to_fields(protocol);
    extra(&mut fields);
    Py::new(
        py,
        Reading {
            kind: frame.kind(),
            fields,
            age_s,
        },
    )
}

/// A snapshot of the arm's state; every piece carries its age in seconds (None: never seen).
#[pyclass(frozen, module = "cueflow_rt._rust")]
pub struct ArmState {
    inner: core::ArmState,
    protocol: core::Protocol,
}

fn per_joint<T: Copy>(
    py: Python<'_>,
    items: &[Option<core::Aged<T>>; 6],
    protocol: core::Protocol,
    to_frame: impl Fn(T) -> core::Frame,
    extra: impl Fn(T, &mut Fields),
) -> PyResult<Vec<Option<Py<Reading>>>> {
    items
        .iter()
        .map(|a| match a {
            None => Ok(None),
            Some(a) => reading(py, to_frame(a.value), a.age_s, protocol, |f| {
                extra(a.value, f)
            })
            .map(Some),
        })
        .collect()
}

#[pymethods]
impl ArmState {
    /// J1..J6 in rad (0x2A5-0x2A7), once all three frames have arrived.
    #[getter]
    fn joints_rad(&self) -> Option<[f64; 6]> {
        self.inner.joints_rad.map(|a| a.value)
    }
    /// Age of the oldest of the three joint frames.
    #[getter]
    fn joints_age_s(&self) -> Option<f64> {
        self.inner.joints_rad.map(|a| a.age_s)
    }
    /// Flange pose (x, y, z in m; rx, ry, rz in rad, Euler XYZ extrinsic), 0x2A2-0x2A4.
    #[getter]
    fn end_pose(&self) -> Option<[f64; 6]> {
        self.inner.end_pose.map(|a| a.value)
    }
    #[getter]
    fn end_pose_age_s(&self) -> Option<f64> {
        self.inner.end_pose.map(|a| a.age_s)
    }
    /// 0x2A8: stroke_m, effort_nm and the status bits.
    #[getter]
    fn gripper(&self, py: Python<'_>) -> PyResult<Option<Py<Reading>>> {
        self.inner
            .gripper
            .map(|a| {
                reading(
                    py,
                    core::Frame::Gripper(a.value),
                    a.age_s,
                    self.protocol,
                    |_| {},
                )
            })
            .transpose()
    }
    /// 0x2A1, plus `angle_limit` and `comm_error` as per-joint booleans decoded from err_code.
    #[getter]
    fn status(&self, py: Python<'_>) -> PyResult<Option<Py<Reading>>> {
        self.inner
            .status
            .map(|a| {
                reading(
                    py,
                    core::Frame::ArmStatus(a.value),
                    a.age_s,
                    self.protocol,
                    |f| {
                        let bits = |g: fn(&core::ArmStatus, usize) -> bool| {
                            Value::Bools((1..=6).map(|j| g(&a.value, j)).collect())
                        };
                        f.push("angle_limit", bits(core::ArmStatus::angle_limit));
                        f.push("comm_error", bits(core::ArmStatus::comm_error));
                    },
                )
            })
            .transpose()
    }
    /// Per joint (index 0 = J1): 0x251-0x256 speed_radps, current_a, position_rad, plus the
    /// SDK's effort estimate effort_nm.
    #[getter]
    fn driver_high(&self, py: Python<'_>) -> PyResult<Vec<Option<Py<Reading>>>> {
        per_joint(
            py,
            &self.inner.driver_high,
            self.protocol,
            core::Frame::DriverHighSpeed,
            |d, f| f.push("effort_nm", Value::Float(d.effort_nm())),
        )
    }
    /// Per joint: 0x261-0x266 voltage, temperatures, status bits, bus current.
    #[getter]
    fn driver_low(&self, py: Python<'_>) -> PyResult<Vec<Option<Py<Reading>>>> {
        per_joint(
            py,
            &self.inner.driver_low,
            self.protocol,
            core::Frame::DriverLowSpeed,
            |_, _| {},
        )
    }
    /// Per joint enable bit (0x261-0x266 B5 bit 6); None where the joint has not reported.
    #[getter]
    fn enabled(&self) -> Vec<Option<bool>> {
        self.inner
            .enabled()
            .iter()
            .map(|e| e.map(|a| a.value))
            .collect()
    }
    /// Age of each joint's enable bit.
    #[getter]
    fn enabled_age_s(&self) -> Vec<Option<f64>> {
        self.inner
            .enabled()
            .iter()
            .map(|e| e.map(|a| a.age_s))
            .collect()
    }
    /// All six joints have reported enabled.
    #[getter]
    fn all_enabled(&self) -> bool {
        self.inner.all_enabled()
    }
    /// Per joint: 0x473 replies (angle limits, max speed).
    #[getter]
    fn motor_limits(&self, py: Python<'_>) -> PyResult<Vec<Option<Py<Reading>>>> {
        per_joint(
            py,
            &self.inner.motor_limits,
            self.protocol,
            core::Frame::MotorLimits,
            |_, _| {},
        )
    }
    /// Per joint: 0x47C replies (max acceleration).
    #[getter]
    fn motor_acc_limits(&self, py: Python<'_>) -> PyResult<Vec<Option<Py<Reading>>>> {
        per_joint(
            py,
            &self.inner.motor_acc_limits,
            self.protocol,
            core::Frame::MotorAccLimit,
            |_, _| {},
        )
    }
    /// The last 0x47B reply (collision-protection levels).
    #[getter]
    fn crash_levels(&self, py: Python<'_>) -> PyResult<Option<Py<Reading>>> {
        self.inner
            .crash_levels
            .map(|a| {
                reading(
                    py,
                    core::Frame::CrashLevels(a.value),
                    a.age_s,
                    self.protocol,
                    |_| {},
                )
            })
            .transpose()
    }
    /// The last 0x47E reply (gripper / teach-pendant parameters).
    #[getter]
    fn gripper_pendant(&self, py: Python<'_>) -> PyResult<Option<Py<Reading>>> {
        self.inner
            .gripper_pendant
            .map(|a| {
                reading(
                    py,
                    core::Frame::GripperPendant(a.value),
                    a.age_s,
                    self.protocol,
                    |_| {},
                )
            })
            .transpose()
    }
    /// The last 0x476 acknowledgement.
    #[getter]
    fn last_ack(&self, py: Python<'_>) -> PyResult<Option<Py<Reading>>> {
        self.inner
            .last_ack
            .map(|a| {
                reading(
                    py,
                    core::Frame::SetAck(a.value),
                    a.age_s,
                    self.protocol,
                    |_| {},
                )
            })
            .transpose()
    }
    /// The firmware version assembled from the 0x4AF reply.
    #[getter]
    fn firmware(&self) -> Option<FirmwareVersion> {
        self.inner
            .firmware
            .map(|a| FirmwareVersion { inner: a.value })
    }
    #[getter]
    fn firmware_age_s(&self) -> Option<f64> {
        self.inner.firmware.map(|a| a.age_s)
    }
    /// frames, updated, ignored, not_ours, decode_errors.
    #[getter]
    fn counters(&self) -> std::collections::BTreeMap<&'static str, u64> {
        counters_map(self.inner.counters)
    }
    /// The message of the last decode error, if any.
    #[getter]
    fn last_error(&self) -> Option<String> {
        self.inner.last_error.as_ref().map(|e| e.to_string())
    }
    fn __repr__(&self) -> String {
        let c = self.inner.counters;
        let py_bool = |b: bool| if b { "True" } else { "False" };
        format!(
            "ArmState(joints_rad={}, joints_age_s={}, all_enabled={}, frames={}, not_ours={}, decode_errors={})",
            self.joints_rad().map_or("None".to_string(), |q| format!("{q:?}")),
            self.joints_age_s().map_or("None".to_string(), |a| format!("{a:.4}")),
            py_bool(self.all_enabled()),
            c.frames,
            c.not_ours,
            c.decode_errors,
        )
    }
}

fn counters_map(c: core::FeedCounters) -> std::collections::BTreeMap<&'static str, u64> {
    [
        ("frames", c.frames),
        ("updated", c.updated),
        ("ignored", c.ignored),
        ("not_ours", c.not_ours),
        ("decode_errors", c.decode_errors),
    ]
    .into_iter()
    .collect()
}

fn outcome_name(o: FeedOutcome) -> &'static str {
    match o {
        FeedOutcome::Updated => "updated",
        FeedOutcome::Ignored => "ignored",
        FeedOutcome::NotOurs => "not_ours",
    }
}

/// Assembles PiPER feedback frames into one `ArmState` with per-field ages. Thread-safe: one
/// thread can feed while another reads states.
#[pyclass(frozen, module = "cueflow_rt._rust")]
pub struct ArmStateAggregator {
    inner: Mutex<core::ArmStateAggregator>,
}

impl ArmStateAggregator {
    fn lock(&self) -> MutexGuard<'_, core::ArmStateAggregator> {
        // The aggregator holds plain data and never panics while locked; a poisoned lock
        // still holds a consistent state.
        self.inner.lock().unwrap_or_else(|p| p.into_inner())
    }
}

#[pymethods]
impl ArmStateAggregator {
    #[new]
    #[pyo3(signature = (protocol=Protocol::V2))]
    fn new(protocol: Protocol) -> Self {
        ArmStateAggregator {
            inner: Mutex::new(core::ArmStateAggregator::new(protocol.into())),
        }
    }

    #[getter]
    fn protocol(&self) -> Protocol {
        self.lock().protocol().into()
    }

    /// Switch the protocol (e.g. once `state().firmware` is known).
    fn set_protocol(&self, protocol: Protocol) {
        self.lock().set_protocol(protocol.into());
    }

    /// Forget a partial firmware reply; call when sending the 0x4AF query.
    fn reset_firmware(&self) {
        self.lock().reset_firmware();
    }

    /// Feed one received frame (`timestamp` in seconds, monotonic). Returns "updated",
    /// "ignored" (a command frame seen on the bus) or "not_ours". A malformed frame is counted
    /// and then raised as FrameDecodeError (NonFiniteError for a NaN timestamp); the state is
    /// left as it was. A `can_id` outside u32 is not a frame: ValueRangeError, nothing counted.
    fn feed(
        &self,
        can_id: CanId,
        data: &Bound<'_, PyAny>,
        timestamp: f64,
    ) -> PyResult<&'static str> {
        let payload = Payload::from_py(data)?;
        let outcome = self.lock().feed(can_id.0, payload.bytes(), timestamp);
        outcome.map(outcome_name).map_err(codec_err)
    }

    /// Feed a python-can `Message` (arbitration_id, data, timestamp). Extended-ID, remote and
    /// error frames are counted as "not_ours".
    fn feed_message(&self, message: &Bound<'_, PyAny>) -> PyResult<&'static str> {
        let flag = |name: &str| -> PyResult<bool> {
            match message.getattr(name) {
                Ok(v) => v.is_truthy(),
                Err(_) => Ok(false),
            }
        };
        let CanId(id) = message.getattr("arbitration_id")?.extract()?;
        let t: f64 = message.getattr("timestamp")?.extract()?;
        if flag("is_extended_id")? || flag("is_remote_frame")? || flag("is_error_frame")? {
            // Counted through the core so the counters stay consistent: any ID above 0x7FF
            // is not ours.
            let outcome = self.lock().feed(u32::MAX, &[], t);
            return outcome.map(outcome_name).map_err(codec_err);
        }
        let payload = Payload::from_py(&message.getattr("data")?)?;
        let outcome = self.lock().feed(id, payload.bytes(), t);
        outcome.map(outcome_name).map_err(codec_err)
    }

    /// Feed many `(can_id, data, timestamp)` frames without raising on their contents; returns
    /// the number of decode errors among them (see `state().last_error`). An item that is not
    /// a frame at all (a CAN ID outside u32, a payload over 64 bytes, not a triple) raises
    /// before anything is fed. Releases the GIL while decoding.
    fn feed_many(&self, py: Python<'_>, frames: &Bound<'_, PyAny>) -> PyResult<u64> {
        let mut batch: Vec<(u32, Payload, f64)> = Vec::new();
        for item in frames.try_iter()? {
            let item = item?;
            let (CanId(id), data, t): (CanId, Bound<'_, PyAny>, f64) = item.extract()?;
            batch.push((id, Payload::from_py(&data)?, t));
        }
        Ok(py.detach(|| {
            let mut agg = self.lock();
            batch
                .iter()
                .filter(|(id, p, t)| agg.feed(*id, p.bytes(), *t).is_err())
                .count() as u64
        }))
    }

    /// J1..J6 (rad) and their age, or None: the cheap read for the control tick.
    fn joints(&self, now: f64) -> Option<([f64; 6], f64)> {
        self.lock()
            .state(now)
            .joints_rad
            .map(|a| (a.value, a.age_s))
    }

    /// A full snapshot with every field's age relative to `now`.
    fn state(&self, now: f64) -> ArmState {
        let agg = self.lock();
        ArmState {
            inner: agg.state(now),
            protocol: agg.protocol(),
        }
    }

    /// frames, updated, ignored, not_ours, decode_errors.
    #[getter]
    fn counters(&self) -> std::collections::BTreeMap<&'static str, u64> {
        counters_map(self.lock().counters())
    }
}
