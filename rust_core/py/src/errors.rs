//! The typed exception hierarchy raised from Rust. Every error that crosses into Python is one
//! of these, never a bare `Exception` and never a panic.

use pyo3::create_exception;
use pyo3::exceptions::PyException;
use pyo3::prelude::*;

create_exception!(
    cueflow_rt._rust,
    CueflowError,
    PyException,
    "Base class of every error raised by cueflow_rt's Rust core."
);
create_exception!(
    cueflow_rt._rust,
    ArrayLayoutError,
    CueflowError,
    "An array has the wrong dtype, shape or memory layout (float32, C-contiguous required)."
);
create_exception!(
    cueflow_rt._rust,
    NonFiniteError,
    CueflowError,
    "A NaN or infinity was found where finite values are required."
);
create_exception!(
    cueflow_rt._rust,
    ValueRangeError,
    CueflowError,
    "A value is outside the range its field can represent or the protocol allows."
);
create_exception!(
    cueflow_rt._rust,
    FrameDecodeError,
    CueflowError,
    "A CAN frame of a known ID is malformed (wrong DLC, bad checksum, impossible enum value, a host command carrying a value outside the range its encoder accepts)."
);
create_exception!(cueflow_rt._rust, QueueMisuseError, CueflowError, "The action-chunk queue was used against its contract (wrong action size, a chunk from the future, ...).");

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    let py = m.py();
    m.add("CueflowError", py.get_type::<CueflowError>())?;
    m.add("ArrayLayoutError", py.get_type::<ArrayLayoutError>())?;
    m.add("NonFiniteError", py.get_type::<NonFiniteError>())?;
    m.add("ValueRangeError", py.get_type::<ValueRangeError>())?;
    m.add("FrameDecodeError", py.get_type::<FrameDecodeError>())?;
    m.add("QueueMisuseError", py.get_type::<QueueMisuseError>())?;
    Ok(())
}
