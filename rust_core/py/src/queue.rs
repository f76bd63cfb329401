//! Python bindings of the action-chunk queue.
//!
//! `ChunkQueue` is a frozen pyclass around a mutex, so one producer thread (pushing chunks) and
//! one consumer thread (the control tick) can share it. Every call releases the GIL before it
//! takes the lock: a tick waiting for a push never blocks other Python threads, and the Rust
//! work under the lock never touches Python. Input arrays are copied while the GIL is held, so
//! no Python thread can change them under Rust's feet; outputs are fresh numpy arrays.

use std::sync::{Mutex, MutexGuard};

use cueflow_core::queue::{
    self as core, Chunk, Interpolation, PopOutput, PopStatus, PushStatus, QueueConfig, QueueError,
    SampleOutput, SampleStatus,
};
use numpy::{PyArray1, PyArray2, PyArrayDyn, PyArrayMethods, PyUntypedArrayMethods};
use pyo3::prelude::*;

use crate::errors::{ArrayLayoutError, NonFiniteError, QueueMisuseError};

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<BlendPolicy>()?;
    m.add_class::<ChunkQueue>()?;
    m.add_class::<PushResult>()?;
    m.add_class::<Sample>()?;
    m.add_class::<Popped>()?;
    m.add_class::<Leftover>()?;
    m.add_class::<QueueStats>()?;
    Ok(())
}

/// The Python exception for a queue error (a function: the orphan rule forbids `impl From`).
pub fn queue_err(e: QueueError) -> PyErr {
    match e {
        QueueError::WrongActionDim { .. } | QueueError::WrongChunkLength { .. } => {
            ArrayLayoutError::new_err(e.to_string())
        }
        QueueError::NonFinite { .. } => NonFiniteError::new_err(e.to_string()),
        QueueError::EmptyChunk
        | QueueError::ChunkFromFuture { .. }
        | QueueError::InvalidBlend { .. }
        | QueueError::InvalidConfig { .. } => QueueMisuseError::new_err(e.to_string()),
    }
}

fn misuse(message: impl Into<String>) -> PyErr {
    QueueMisuseError::new_err(message.into())
}

/// A float32 numpy array of `ndim` dimensions (any strides), copied into a row-major Vec.
fn f32_rows(obj: &Bound<'_, PyAny>, name: &str, ndim: usize) -> PyResult<(Vec<usize>, Vec<f32>)> {
    let array = obj.cast::<PyArrayDyn<f32>>().map_err(|_| {
        let found = obj
            .getattr("dtype")
            .map(|d| d.to_string())
            .unwrap_or_else(|_| obj.get_type().to_string());
        ArrayLayoutError::new_err(format!(
            "{name}: expected a float32 numpy array, got {found}"
        ))
    })?;
    if array.ndim() != ndim {
        return Err(ArrayLayoutError::new_err(format!(
            "{name}: expected a {ndim}-D array, got shape {:?}",
            array.shape()
        )));
    }
    let shape = array.shape().to_vec();
    let readonly = array
        .try_readonly()
        .map_err(|e| ArrayLayoutError::new_err(format!("{name}: cannot borrow: {e}")))?;
    // `as_slice` also accepts Fortran order (contiguous, but not row-major): check C order first.
    let values = match readonly.as_slice() {
        Ok(contiguous) if array.is_c_contiguous() => contiguous.to_vec(),
        _ => readonly.as_array().iter().copied().collect(),
    };
    Ok((shape, values))
}

fn action_vector(obj: &Bound<'_, PyAny>, name: &str) -> PyResult<Vec<f32>> {
    Ok(f32_rows(obj, name, 1)?.1)
}

fn interpolation_name(i: Interpolation) -> &'static str {
    match i {
        Interpolation::Linear => "linear",
        Interpolation::Hold => "hold",
    }
}

/// How a new chunk is merged with the actions still planned from the previous one.
#[pyclass(frozen, eq, module = "cueflow_rt._rust")]
#[derive(Clone, PartialEq)]
pub struct BlendPolicy {
    inner: core::BlendPolicy,
}

impl BlendPolicy {
    fn checked(inner: core::BlendPolicy) -> PyResult<Self> {
        inner.validate().map_err(queue_err)?;
        Ok(Self { inner })
    }
}

#[pymethods]
impl BlendPolicy {
    /// The new chunk wins on every step it covers (the default).
    #[staticmethod]
    fn replace() -> Self {
        Self {
            inner: core::BlendPolicy::Replace,
        }
    }

    /// Linear crossfade over the first `steps` overlapping steps: weight (j+1)/(n+1) for the
    /// new chunk at step j of the ramp, compressed when fewer old steps remain.
    #[staticmethod]
    fn crossfade(steps: usize) -> PyResult<Self> {
        Self::checked(core::BlendPolicy::Crossfade { steps })
    }

    /// (old_weight * old + new_weight * new) / (old_weight + new_weight) over the whole overlap.
    #[staticmethod]
    #[pyo3(signature = (old_weight=0.3, new_weight=0.7))]
    fn weighted_average(old_weight: f32, new_weight: f32) -> PyResult<Self> {
        Self::checked(core::BlendPolicy::WeightedAverage {
            old_weight,
            new_weight,
        })
    }

    /// "replace", "crossfade" or "weighted_average".
    #[getter]
    fn kind(&self) -> &'static str {
        match self.inner {
            core::BlendPolicy::Replace => "replace",
            core::BlendPolicy::Crossfade { .. } => "crossfade",
            core::BlendPolicy::WeightedAverage { .. } => "weighted_average",
        }
    }

    /// Ramp length of a crossfade; None for the other kinds.
    #[getter]
    fn steps(&self) -> Option<usize> {
        match self.inner {
            core::BlendPolicy::Crossfade { steps } => Some(steps),
            _ => None,
        }
    }

    /// Weight of the old plan in a weighted average; None for the other kinds.
    #[getter]
    fn old_weight(&self) -> Option<f32> {
        match self.inner {
            core::BlendPolicy::WeightedAverage { old_weight, .. } => Some(old_weight),
            _ => None,
        }
    }

    /// Weight of the new chunk in a weighted average; None for the other kinds.
    #[getter]
    fn new_weight(&self) -> Option<f32> {
        match self.inner {
            core::BlendPolicy::WeightedAverage { new_weight, .. } => Some(new_weight),
            _ => None,
        }
    }

    fn __repr__(&self) -> String {
        match self.inner {
            core::BlendPolicy::Replace => "BlendPolicy.replace()".into(),
            core::BlendPolicy::Crossfade { steps } => format!("BlendPolicy.crossfade({steps})"),
            core::BlendPolicy::WeightedAverage {
                old_weight,
                new_weight,
            } => format!("BlendPolicy.weighted_average({old_weight}, {new_weight})"),
        }
    }
}

/// Counters since the queue was built (reset and flush do not clear them).
#[pyclass(frozen, get_all, module = "cueflow_rt._rust")]
pub struct QueueStats {
    /// Steps consumed: executed + underruns + idle.
    steps_consumed: u64,
    /// Steps that executed a planned action.
    steps_executed: u64,
    /// Steps held because the plan ran dry after a chunk had been accepted.
    underruns: u64,
    /// Steps held before the first chunk after construction, reset or flush.
    idle_steps: u64,
    /// Longest run of consecutive underrun steps.
    max_gap: u64,
    /// Actions of arriving chunks dropped because their step had already been consumed.
    stale_steps_dropped: u64,
    /// Planned actions discarded by flush or reset.
    flushed_steps: u64,
    chunks_accepted: u64,
    chunks_rejected: u64,
}

impl From<core::QueueStats> for QueueStats {
    fn from(s: core::QueueStats) -> Self {
        Self {
            steps_consumed: s.steps_consumed,
            steps_executed: s.steps_executed,
            underruns: s.underruns,
            idle_steps: s.idle_steps,
            max_gap: s.max_gap,
            stale_steps_dropped: s.stale_steps_dropped,
            flushed_steps: s.flushed_steps,
            chunks_accepted: s.chunks_accepted,
            chunks_rejected: s.chunks_rejected,
        }
    }
}

#[pymethods]
impl QueueStats {
    fn __repr__(&self) -> String {
        format!(
            "QueueStats(steps_consumed={}, steps_executed={}, underruns={}, idle_steps={}, \
             max_gap={}, stale_steps_dropped={}, flushed_steps={}, chunks_accepted={}, \
             chunks_rejected={})",
            self.steps_consumed,
            self.steps_executed,
            self.underruns,
            self.idle_steps,
            self.max_gap,
            self.stale_steps_dropped,
            self.flushed_steps,
            self.chunks_accepted,
            self.chunks_rejected
        )
    }
}

/// What happened to a pushed chunk.
#[pyclass(frozen, get_all, module = "cueflow_rt._rust")]
pub struct PushResult {
    /// "accepted", "rejected_older" or "rejected_expired".
    status: &'static str,
    accepted: bool,
    /// Inference delay in steps: the queue's next_step at arrival minus k_obs.
    delay_steps: u64,
    /// Actions dropped because their step had already been consumed.
    stale_dropped: usize,
    /// Actions of this chunk now planned (0 unless accepted).
    applied_steps: usize,
    /// Of those, the ones mixed with the old plan by the blending policy.
    blended_steps: usize,
    /// The step the first applied action is for.
    start_step: u64,
}

#[pymethods]
impl PushResult {
    fn __repr__(&self) -> String {
        format!(
            "PushResult(status={:?}, delay_steps={}, stale_dropped={}, applied_steps={}, \
             blended_steps={}, start_step={})",
            self.status,
            self.delay_steps,
            self.stale_dropped,
            self.applied_steps,
            self.blended_steps,
            self.start_step
        )
    }
}

/// The target for one control tick.
#[pyclass(frozen, get_all, module = "cueflow_rt._rust")]
pub struct Sample {
    /// (D,) float32.
    target: Py<PyArray1<f32>>,
    /// "tracking", "holding", "behind" or "invalid_time".
    status: &'static str,
    /// Steps this call consumed.
    consumed: u64,
    /// Of those, the underruns.
    underruns: u64,
    /// The queue's next_step after the call.
    next_step: u64,
}

#[pymethods]
impl Sample {
    fn __repr__(&self, py: Python<'_>) -> String {
        format!(
            "Sample(status={:?}, next_step={}, consumed={}, underruns={}, target={})",
            self.status,
            self.next_step,
            self.consumed,
            self.underruns,
            self.target
                .bind(py)
                .repr()
                .map_or("?".into(), |r| r.to_string())
        )
    }
}

/// The action of one consumed step.
#[pyclass(frozen, get_all, module = "cueflow_rt._rust")]
pub struct Popped {
    /// (D,) float32: the planned action, or the hold when nothing was planned.
    action: Py<PyArray1<f32>>,
    step: u64,
    /// "executed", "underrun" or "idle".
    status: &'static str,
}

#[pymethods]
impl Popped {
    fn __repr__(&self, py: Python<'_>) -> String {
        format!(
            "Popped(step={}, status={:?}, action={})",
            self.step,
            self.status,
            self.action
                .bind(py)
                .repr()
                .map_or("?".into(), |r| r.to_string())
        )
    }
}

/// The unexecuted rest of the plan, for real-time chunking.
#[pyclass(frozen, get_all, module = "cueflow_rt._rust")]
pub struct Leftover {
    /// The step actions[0] is for: the k_obs of an observation captured now.
    start_step: u64,
    /// (n, D) float32.
    actions: Py<PyArray2<f32>>,
    /// Rows that are real planned actions (the rest, if padded, repeat the last of them).
    real_steps: usize,
}

#[pymethods]
impl Leftover {
    fn __repr__(&self, py: Python<'_>) -> String {
        format!(
            "Leftover(start_step={}, real_steps={}, shape={:?})",
            self.start_step,
            self.real_steps,
            self.actions.bind(py).shape()
        )
    }
}

/// The queue and the output buffers it reuses, behind one lock.
struct State {
    queue: core::ChunkQueue,
    pop_out: PopOutput,
    sample_out: SampleOutput,
}

/// Action-chunk queue between a producer thread (inference) and a consumer thread (tick).
#[pyclass(frozen, module = "cueflow_rt._rust")]
pub struct ChunkQueue {
    dim: usize,
    state: Mutex<State>,
}

impl ChunkQueue {
    /// Run `f` on the queue with the GIL released.
    fn with<R, F>(&self, py: Python<'_>, f: F) -> R
    where
        F: FnOnce(&mut State) -> R + Send,
        R: Send,
    {
        py.detach(|| f(&mut self.lock()))
    }

    fn lock(&self) -> MutexGuard<'_, State> {
        // Nothing under the lock can panic on user input; if it ever did, the state is still a
        // consistent queue (every mutation validates first), so keep serving it.
        self.state
            .lock()
            .unwrap_or_else(|poisoned| poisoned.into_inner())
    }
}

#[pymethods]
impl ChunkQueue {
    /// A queue holding `hold` (the measured pose at activation) until the first chunk arrives.
    #[new]
    #[pyo3(signature = (hold, *, blend=None, interpolation="linear", delay_history=16))]
    fn new(
        hold: &Bound<'_, PyAny>,
        blend: Option<PyRef<'_, BlendPolicy>>,
        interpolation: &str,
        delay_history: usize,
    ) -> PyResult<Self> {
        let hold = action_vector(hold, "hold")?;
        let interpolation = match interpolation {
            "linear" => Interpolation::Linear,
            "hold" => Interpolation::Hold,
            other => {
                return Err(misuse(format!(
                    "interpolation must be \"linear\" or \"hold\", got {other:?}"
                )))
            }
        };
        let config = QueueConfig {
            blend: blend.map_or(core::BlendPolicy::default(), |b| b.inner),
            interpolation,
            delay_history,
        };
        let queue = core::ChunkQueue::new(&hold, config).map_err(queue_err)?;
        Ok(Self {
            dim: queue.action_dim(),
            state: Mutex::new(State {
                queue,
                pop_out: PopOutput::default(),
                sample_out: SampleOutput::default(),
            }),
        })
    }

    #[getter]
    fn action_dim(&self) -> usize {
        self.dim
    }

    #[getter]
    fn blend(&self, py: Python<'_>) -> BlendPolicy {
        BlendPolicy {
            inner: self.with(py, |s| s.queue.config().blend),
        }
    }

    /// "linear" or "hold".
    #[getter]
    fn interpolation(&self, py: Python<'_>) -> &'static str {
        interpolation_name(self.with(py, |s| s.queue.config().interpolation))
    }

    #[getter]
    fn delay_history(&self, py: Python<'_>) -> usize {
        self.with(py, |s| s.queue.config().delay_history)
    }

    /// Index of the next step to execute: stamp observations with it.
    #[getter]
    fn next_step(&self, py: Python<'_>) -> u64 {
        self.with(py, |s| s.queue.next_step())
    }

    /// Planned steps not executed yet.
    #[getter]
    fn buffered_steps(&self, py: Python<'_>) -> usize {
        self.with(py, |s| s.queue.buffered_steps())
    }

    /// The target of the last consumed step (what the queue holds when nothing is planned).
    #[getter]
    fn hold_target<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f32>> {
        let hold = self.with(py, |s| s.queue.hold_target().to_vec());
        PyArray1::from_vec(py, hold)
    }

    /// Inference delay in steps of the most recent well-formed chunk, or None.
    #[getter]
    fn last_delay(&self, py: Python<'_>) -> Option<u64> {
        self.with(py, |s| s.queue.last_delay())
    }

    /// The largest recent delay (what real-time chunking should assume), or None.
    #[getter]
    fn max_recent_delay(&self, py: Python<'_>) -> Option<u64> {
        self.with(py, |s| s.queue.max_recent_delay())
    }

    /// Recent inference delays in steps, oldest first.
    fn recent_delays(&self, py: Python<'_>) -> Vec<u64> {
        self.with(py, |s| s.queue.recent_delays().collect())
    }

    fn stats(&self, py: Python<'_>) -> QueueStats {
        self.with(py, |s| s.queue.stats()).into()
    }

    fn set_blend(&self, py: Python<'_>, blend: PyRef<'_, BlendPolicy>) -> PyResult<()> {
        let blend = blend.inner;
        self.with(py, |s| s.queue.set_blend(blend))
            .map_err(queue_err)
    }

    /// Merge `chunk` (H, D) float32, computed from the observation stamped `k_obs`.
    fn push(
        &self,
        py: Python<'_>,
        chunk: &Bound<'_, PyAny>,
        k_obs: &Bound<'_, PyAny>,
    ) -> PyResult<PushResult> {
        let k_obs: u64 = k_obs
            .extract()
            .map_err(|_| misuse(format!("k_obs must be an int >= 0, got {k_obs}")))?;
        let (shape, actions) = f32_rows(chunk, "chunk", 2)?;
        let (horizon, dim) = (shape[0], shape[1]);
        if dim != self.dim {
            return Err(queue_err(QueueError::WrongActionDim {
                expected: self.dim,
                got: dim,
            }));
        }
        let outcome = self
            .with(py, |s| {
                s.queue.push(Chunk {
                    k_obs,
                    horizon,
                    actions: &actions,
                })
            })
            .map_err(queue_err)?;
        let status = match outcome.status {
            PushStatus::Accepted => "accepted",
            PushStatus::RejectedOlder => "rejected_older",
            PushStatus::RejectedExpired => "rejected_expired",
        };
        Ok(PushResult {
            status,
            accepted: outcome.status == PushStatus::Accepted,
            delay_steps: outcome.delay_steps,
            stale_dropped: outcome.stale_dropped,
            applied_steps: outcome.applied_steps,
            blended_steps: outcome.blended_steps,
            start_step: outcome.start_step,
        })
    }

    /// Consume exactly one step and return its action (the hold when nothing is planned).
    fn pop(&self, py: Python<'_>) -> Popped {
        let (action, step, status) = self.with(py, |s| {
            s.queue.pop(&mut s.pop_out);
            (s.pop_out.action.clone(), s.pop_out.step, s.pop_out.status)
        });
        Popped {
            action: PyArray1::from_vec(py, action).unbind(),
            step,
            status: match status {
                PopStatus::Executed => "executed",
                PopStatus::Underrun => "underrun",
                PopStatus::Idle => "idle",
            },
        }
    }

    /// The target at time `t` (in action steps on the queue's axis); consumes the steps t passed.
    fn sample(&self, py: Python<'_>, t: f64) -> Sample {
        let (target, status, consumed, underruns, next_step) = self.with(py, |s| {
            s.queue.sample(t, &mut s.sample_out);
            let o = &s.sample_out;
            (
                o.target.clone(),
                o.status,
                o.consumed,
                o.underruns,
                o.next_step,
            )
        });
        Sample {
            target: PyArray1::from_vec(py, target).unbind(),
            status: match status {
                SampleStatus::Tracking => "tracking",
                SampleStatus::Holding => "holding",
                SampleStatus::Behind => "behind",
                SampleStatus::InvalidTime => "invalid_time",
            },
            consumed,
            underruns,
            next_step,
        }
    }

    /// The unexecuted rest of the plan from next_step; with `pad_to`, exactly that many rows,
    /// truncated or padded by repeating the last real action (the hold when none is planned).
    #[pyo3(signature = (pad_to=None))]
    fn leftover(&self, py: Python<'_>, pad_to: Option<usize>) -> PyResult<Leftover> {
        let (start_step, actions, real_steps) = self.with(py, |s| {
            let left = s.queue.leftover();
            match pad_to {
                None => (left.start_step, left.actions.to_vec(), left.steps(self.dim)),
                Some(horizon) => {
                    let mut out = Vec::with_capacity(horizon * self.dim);
                    let real = s.queue.leftover_padded(horizon, &mut out);
                    (left.start_step, out, real)
                }
            }
        });
        let rows = actions.len() / self.dim;
        let actions = PyArray1::from_vec(py, actions).reshape([rows, self.dim])?;
        Ok(Leftover {
            start_step,
            actions: actions.unbind(),
            real_steps,
        })
    }

    /// Drop every planned action, keep the hold, and refuse chunks observed before now.
    /// Returns the number of dropped steps.
    fn flush(&self, py: Python<'_>) -> usize {
        self.with(py, |s| s.queue.flush())
    }

    /// Start over holding `hold`: drop the plan and the delay history, refuse chunks observed
    /// before now. The step axis and the statistics carry on.
    fn reset(&self, py: Python<'_>, hold: &Bound<'_, PyAny>) -> PyResult<()> {
        let hold = action_vector(hold, "hold")?;
        self.with(py, |s| s.queue.reset(&hold)).map_err(queue_err)
    }

    /// Replace the hold target, keeping the plan.
    fn set_hold(&self, py: Python<'_>, hold: &Bound<'_, PyAny>) -> PyResult<()> {
        let hold = action_vector(hold, "hold")?;
        self.with(py, |s| s.queue.set_hold(&hold))
            .map_err(queue_err)
    }

    fn __repr__(&self, py: Python<'_>) -> String {
        let (next, buffered, blend) = self.with(py, |s| {
            (
                s.queue.next_step(),
                s.queue.buffered_steps(),
                s.queue.config().blend,
            )
        });
        format!(
            "ChunkQueue(action_dim={}, next_step={next}, buffered_steps={buffered}, blend={})",
            self.dim,
            BlendPolicy { inner: blend }.__repr__()
        )
    }
}
