//! Thin PyO3 layer: `cueflow_rt._rust`. All logic lives in `cueflow_core`; this crate converts
//! arrays and errors, and releases the GIL around Rust work.

use pyo3::prelude::*;

mod errors;
mod integrate;
mod piper;
mod queue;

#[pymodule]
fn _rust(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    errors::register(m)?;
    integrate::register(m)?;
    queue::register(m)?;
    piper::register(m)?;
    Ok(())
}
