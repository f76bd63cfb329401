//! Python bindings of the steered Euler integrator.
//!
//! Aliasing rule: while a step runs, the GIL is released and Rust writes into the chunk array in
//! place. The caller must not read or write that array from another thread meanwhile. The loop
//! driver obeys this by integrating a private copy of the noise; the chunk it passes to `field`
//! is only valid for reading during that call.

use cueflow_core::integrate::{
    self as core, flow_dtau, flow_time, ChunkShape, IntegrateError, LoopOptions, Modulation,
};
use numpy::{PyArray3, PyArrayDyn, PyArrayMethods, PyUntypedArrayMethods};
use pyo3::prelude::*;
use pyo3::types::PyTuple;

use crate::errors::{ArrayLayoutError, NonFiniteError};

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(euler_step, m)?)?;
    m.add_function(wrap_pyfunction!(integrate, m)?)?;
    m.add_function(wrap_pyfunction!(flow_times, m)?)?;
    Ok(())
}

pub fn integrate_err(e: IntegrateError) -> PyErr {
    match e {
        IntegrateError::NonFinite { .. } => NonFiniteError::new_err(e.to_string()),
        IntegrateError::Length { .. } | IntegrateError::Invalid { .. } => {
            ArrayLayoutError::new_err(e.to_string())
        }
    }
}

fn layout_err(name: &str, detail: impl std::fmt::Display) -> PyErr {
    ArrayLayoutError::new_err(format!("{name}: {detail}"))
}

/// A float32, C-contiguous numpy array, or a typed error naming the argument.
fn f32_array<'py>(obj: &Bound<'py, PyAny>, name: &str) -> PyResult<Bound<'py, PyArrayDyn<f32>>> {
    let array = obj.cast::<PyArrayDyn<f32>>().map_err(|_| {
        let found = obj
            .getattr("dtype")
            .map(|d| d.to_string())
            .unwrap_or_else(|_| obj.get_type().to_string());
        layout_err(name, format!("expected a float32 numpy array, got {found}"))
    })?;
    if !array.is_c_contiguous() {
        return Err(layout_err(
            name,
            "must be C-contiguous (use np.ascontiguousarray)",
        ));
    }
    Ok(array.clone())
}

fn chunk_shape(array: &Bound<'_, PyArrayDyn<f32>>, name: &str) -> PyResult<ChunkShape> {
    match array.shape() {
        [b, h, d] => Ok(ChunkShape {
            batch: *b,
            horizon: *h,
            dim: *d,
        }),
        other => Err(layout_err(
            name,
            format!("expected shape (B, H, D), got {other:?}"),
        )),
    }
}

/// Gamma or beta with its broadcast form.
struct ModulationArg<'py> {
    array: Bound<'py, PyArrayDyn<f32>>,
    per_position: bool,
}

impl<'py> ModulationArg<'py> {
    fn parse(obj: &Bound<'py, PyAny>, name: &str, shape: ChunkShape) -> PyResult<Self> {
        let array = f32_array(obj, name)?;
        let per_position = match array.shape() {
            [b, d] if *b == shape.batch && *d == shape.dim => false,
            [b, h, d] if *b == shape.batch && *h == shape.horizon && *d == shape.dim => true,
            other => {
                return Err(layout_err(
                    name,
                    format!(
                        "expected shape ({0}, {2}) or ({0}, {1}, {2}), got {other:?}",
                        shape.batch, shape.horizon, shape.dim
                    ),
                ))
            }
        };
        Ok(Self {
            array,
            per_position,
        })
    }

    fn modulation(&self) -> Modulation<'_> {
        Modulation::new(input_slice(&self.array), self.per_position)
    }
}

/// The fixed options of a chunk: mask (H,) or (B, H) broadcast to (B, H); strength a float or
/// (B,); per-step weights (N,).
struct Options {
    mask: Option<Vec<f32>>,
    strength: Option<Vec<f32>>,
    step_weights: Option<Vec<f32>>,
}

impl Options {
    fn parse(
        mask: Option<&Bound<'_, PyAny>>,
        strength: Option<&Bound<'_, PyAny>>,
        step_weights: Option<&Bound<'_, PyAny>>,
        shape: ChunkShape,
    ) -> PyResult<Self> {
        let mask = mask.map(|m| parse_mask(m, shape)).transpose()?;
        let strength = strength.map(|s| parse_strength(s, shape)).transpose()?;
        let step_weights = step_weights
            .map(|w| vector(w, "step_weights", None))
            .transpose()?;
        Ok(Self {
            mask,
            strength,
            step_weights,
        })
    }

    fn loop_options(&self) -> LoopOptions<'_> {
        LoopOptions {
            mask: self.mask.as_deref(),
            strength: self.strength.as_deref(),
            step_weights: self.step_weights.as_deref(),
        }
    }
}

fn vector(obj: &Bound<'_, PyAny>, name: &str, len: Option<usize>) -> PyResult<Vec<f32>> {
    let array = f32_array(obj, name)?;
    let readonly = array.readonly();
    let values = readonly.as_slice().map_err(|e| layout_err(name, e))?;
    match (array.ndim(), len) {
        (1, Some(n)) if values.len() != n => Err(layout_err(
            name,
            format!("expected {n} values, got {}", values.len()),
        )),
        (1, _) => Ok(values.to_vec()),
        (nd, _) => Err(layout_err(
            name,
            format!("expected a 1-D array, got {nd}-D"),
        )),
    }
}

fn parse_mask(obj: &Bound<'_, PyAny>, shape: ChunkShape) -> PyResult<Vec<f32>> {
    let array = f32_array(obj, "mask")?;
    let readonly = array.readonly();
    let values = readonly.as_slice().map_err(|e| layout_err("mask", e))?;
    match array.shape() {
        [h] if *h == shape.horizon => Ok(values.repeat(shape.batch)),
        [b, h] if *b == shape.batch && *h == shape.horizon => Ok(values.to_vec()),
        other => Err(layout_err(
            "mask",
            format!(
                "expected shape ({1},) or ({0}, {1}), got {other:?}",
                shape.batch, shape.horizon
            ),
        )),
    }
}

fn parse_strength(obj: &Bound<'_, PyAny>, shape: ChunkShape) -> PyResult<Vec<f32>> {
    if let Ok(scalar) = obj.extract::<f64>() {
        return Ok(vec![scalar as f32; shape.batch]);
    }
    vector(obj, "strength", Some(shape.batch))
}

/// One steered Euler step in place: `chunk += dtau * (velocity * (1 + s*gamma) + s*beta)`.
#[pyfunction]
#[pyo3(signature = (chunk, velocity, gamma=None, beta=None, *, dtau, mask=None, strength=None))]
#[allow(clippy::too_many_arguments)]
fn euler_step(
    py: Python<'_>,
    chunk: &Bound<'_, PyAny>,
    velocity: &Bound<'_, PyAny>,
    gamma: Option<&Bound<'_, PyAny>>,
    beta: Option<&Bound<'_, PyAny>>,
    dtau: f64,
    mask: Option<&Bound<'_, PyAny>>,
    strength: Option<&Bound<'_, PyAny>>,
) -> PyResult<()> {
    let chunk = f32_array(chunk, "chunk")?;
    let shape = chunk_shape(&chunk, "chunk")?;
    let options = Options::parse(mask, strength, None, shape)?;
    step_in_place(
        py,
        &chunk,
        shape,
        velocity,
        gamma,
        beta,
        dtau as f32,
        &options,
        0,
    )
    .map_err(integrate_err_py)
}

/// Errors of one step: either already a Python error, or an integrator error to convert.
enum StepError {
    Py(PyErr),
    Core(IntegrateError),
}

impl From<PyErr> for StepError {
    fn from(e: PyErr) -> Self {
        StepError::Py(e)
    }
}

fn integrate_err_py(e: StepError) -> PyErr {
    match e {
        StepError::Py(e) => e,
        StepError::Core(e) => integrate_err(e),
    }
}

#[allow(clippy::too_many_arguments)]
fn step_in_place(
    py: Python<'_>,
    chunk: &Bound<'_, PyArrayDyn<f32>>,
    shape: ChunkShape,
    velocity: &Bound<'_, PyAny>,
    gamma: Option<&Bound<'_, PyAny>>,
    beta: Option<&Bound<'_, PyAny>>,
    dtau: f32,
    options: &Options,
    k: usize,
) -> Result<(), StepError> {
    let velocity = f32_array(velocity, "velocity")?;
    if velocity.shape() != chunk.shape() {
        return Err(layout_err(
            "velocity",
            format!(
                "expected shape {:?}, got {:?}",
                chunk.shape(),
                velocity.shape()
            ),
        )
        .into());
    }
    let gamma = gamma
        .map(|g| ModulationArg::parse(g, "gamma", shape))
        .transpose()?;
    let beta = beta
        .map(|b| ModulationArg::parse(b, "beta", shape))
        .transpose()?;
    let zeros = match (&gamma, &beta) {
        (Some(_), Some(_)) | (None, None) => Vec::new(),
        _ => vec![0.0f32; shape.batch * shape.dim],
    };
    let zero = || Modulation::PerDim(&zeros);
    let steering = match (&gamma, &beta) {
        (None, None) => None,
        (g, b) => {
            let g = g.as_ref().map_or_else(zero, |g| g.modulation());
            let b = b.as_ref().map_or_else(zero, |b| b.modulation());
            Some(options.loop_options().steering(k, g, b))
        }
    };
    let inputs = [
        Some(&velocity),
        gamma.as_ref().map(|g| &g.array),
        beta.as_ref().map(|b| &b.array),
    ];
    if inputs
        .into_iter()
        .flatten()
        .any(|input| overlaps(chunk, input))
    {
        return Err(
            layout_err("chunk", "shares memory with an input; pass separate arrays").into(),
        );
    }
    let v = input_slice(&velocity);
    // SAFETY: `chunk` is C-contiguous float32 (checked by `f32_array`) and shares no memory
    // with any input (checked just above). Python code must not touch it while the step runs:
    // the aliasing rule in this module's docs.
    let a = unsafe { chunk.as_slice_mut() }.map_err(|e| layout_err("chunk", e))?;
    py.detach(|| core::euler_step(a, v, steering.as_ref(), dtau, shape))
        .map_err(StepError::Core)
}

/// Read access to a C-contiguous float32 input without rust-numpy's borrow registry, which
/// costs more than a small step. Sound under the aliasing rule: nothing writes the inputs
/// while a step runs, and the chunk (the only array written) is checked not to overlap them.
fn input_slice<'a>(array: &'a Bound<'_, PyArrayDyn<f32>>) -> &'a [f32] {
    // SAFETY: `f32_array` checked dtype and C-contiguity; see the function's docs for aliasing.
    unsafe { array.as_slice() }.unwrap_or(&[])
}

fn overlaps(a: &Bound<'_, PyArrayDyn<f32>>, b: &Bound<'_, PyArrayDyn<f32>>) -> bool {
    let range = |x: &Bound<'_, PyArrayDyn<f32>>| {
        let start = x.data() as usize;
        start..start + x.len() * std::mem::size_of::<f32>()
    };
    let (ra, rb) = (range(a), range(b));
    ra.start < rb.end && rb.start < ra.end
}

/// Integrate `noise` (B, H, D) over `num_steps` steered Euler steps from tau = 1 to tau = 0.
/// `field(chunk, tau)` returns `(velocity, gamma, beta)` (gamma, beta may be None) or a bare
/// velocity array. Returns a new array; `noise` is not modified.
#[pyfunction]
#[pyo3(signature = (noise, num_steps, field, *, mask=None, strength=None, step_weights=None))]
fn integrate<'py>(
    py: Python<'py>,
    noise: &Bound<'py, PyAny>,
    num_steps: usize,
    field: &Bound<'py, PyAny>,
    mask: Option<&Bound<'py, PyAny>>,
    strength: Option<&Bound<'py, PyAny>>,
    step_weights: Option<&Bound<'py, PyAny>>,
) -> PyResult<Bound<'py, PyArray3<f32>>> {
    let noise = f32_array(noise, "noise")?;
    let shape = chunk_shape(&noise, "noise")?;
    let options = Options::parse(mask, strength, step_weights, shape)?;
    options
        .loop_options()
        .validate(num_steps, shape)
        .map_err(integrate_err)?;
    check_finite_array(&noise, "noise")?;
    let chunk: Bound<'py, PyArrayDyn<f32>> = noise.readonly().as_array().to_pyarray_dyn(py);
    let dtau = flow_dtau(num_steps);
    for k in 0..num_steps {
        let out = field.call1((chunk.clone(), flow_time(k, num_steps)))?;
        let (velocity, gamma, beta) = unpack_field_output(&out)?;
        step_in_place(
            py,
            &chunk,
            shape,
            &velocity,
            gamma.as_ref(),
            beta.as_ref(),
            dtau,
            &options,
            k,
        )
        .map_err(|e| match e {
            StepError::Core(e) => StepError::Core(e.at_step(k)),
            other => other,
        })
        .map_err(integrate_err_py)?;
    }
    chunk
        .cast_into::<PyArray3<f32>>()
        .map_err(|e| layout_err("chunk", e))
}

type FieldParts<'py> = (
    Bound<'py, PyAny>,
    Option<Bound<'py, PyAny>>,
    Option<Bound<'py, PyAny>>,
);

fn unpack_field_output<'py>(out: &Bound<'py, PyAny>) -> PyResult<FieldParts<'py>> {
    let Ok(tuple) = out.cast::<PyTuple>() else {
        return Ok((out.clone(), None, None));
    };
    let none_to_option = |x: Bound<'py, PyAny>| if x.is_none() { None } else { Some(x) };
    match tuple.len() {
        3 => Ok((
            tuple.get_item(0)?,
            none_to_option(tuple.get_item(1)?),
            none_to_option(tuple.get_item(2)?),
        )),
        n => Err(layout_err(
            "field",
            format!("must return velocity or (velocity, gamma, beta), got a {n}-tuple"),
        )),
    }
}

fn check_finite_array(array: &Bound<'_, PyArrayDyn<f32>>, name: &str) -> PyResult<()> {
    let readonly = array.readonly();
    let values = readonly.as_slice().map_err(|e| layout_err(name, e))?;
    core::check_finite(values, core::Operand::Chunk)
        .map_err(|_| NonFiniteError::new_err(format!("{name} contains NaN or infinity")))
}

/// The flow times `tau_k = 1 - k/N` for k = 0..N-1, as the integrator uses them.
#[pyfunction]
fn flow_times(num_steps: usize) -> Vec<f64> {
    (0..num_steps).map(|k| flow_time(k, num_steps)).collect()
}

trait ToPyArrayDyn {
    fn to_pyarray_dyn<'py>(&self, py: Python<'py>) -> Bound<'py, PyArrayDyn<f32>>;
}

impl ToPyArrayDyn for numpy::ndarray::ArrayViewD<'_, f32> {
    fn to_pyarray_dyn<'py>(&self, py: Python<'py>) -> Bound<'py, PyArrayDyn<f32>> {
        numpy::ToPyArray::to_pyarray(self, py)
    }
}
