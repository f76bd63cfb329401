//! The action-chunk queue between inference (a producer, ~15 Hz) and the control tick (a
//! consumer, 200 Hz).
//!
//! # The step axis
//!
//! Everything is counted in *action steps* on one monotonic axis owned by the queue.
//! [`ChunkQueue::next_step`] is the index of the next step to execute; steps below it have been
//! consumed (executed, or held through). An observation is stamped with `k_obs = next_step` at
//! the moment it is captured, and action `i` of the chunk computed from it is meant for step
//! `k_obs + i`.
//!
//! When the chunk arrives, `d = next_step - k_obs` steps have passed while inference ran: its
//! first `d` actions are stale and dropped. `d` is counted from steps actually consumed, never
//! estimated from wall-clock latency (LeRobot #4223: trusting a latency estimate skipped 21 of 30
//! actions of a first chunk from standstill). The same `d` is the inference delay real-time
//! chunking needs, and [`ChunkQueue::leftover`] taken together with `k_obs` is exactly the
//! leftover it inpaints against: action `i` of the leftover is for step `k_obs + i`.
//!
//! # One call per cycle, status values in the hot path
//!
//! As in Ruckig, the state lives in plain structs and each cycle is one call: the producer calls
//! [`ChunkQueue::push`], the consumer calls [`ChunkQueue::sample`] (200 Hz tick, continuous time)
//! or [`ChunkQueue::pop`] (one step per call). `push` validates its input and returns a typed
//! [`QueueError`] that leaves the queue unchanged; `sample` and `pop` never fail, they report
//! what happened in a status value. No allocation happens in `sample`/`pop` once the output
//! buffers have reached their size, nor in `push` once the plan has reached its largest horizon.
//!
//! # Holding
//!
//! The queue always has a hold target: the constructor takes one (activation holds the
//! measured pose), and every executed step makes its action the new hold. A step with no planned
//! action still passes (time moves on) and the target stays the hold. Such a step is an
//! **underrun** once the queue has been fed a chunk; steps held before the first chunk (after
//! construction, [`ChunkQueue::reset`] or [`ChunkQueue::flush`]) are **idle** steps, not
//! underruns, because nothing was late.
//!
//! The queue is not thread-safe by itself; the Python bindings put it behind a mutex.

mod blend;
#[cfg(test)]
mod tests;

use std::collections::VecDeque;

pub use blend::BlendPolicy;
use thiserror::Error;

/// Misuse of the queue. Every variant is returned before the queue changes.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum QueueError {
    #[error("action dimension mismatch: the queue holds {expected}-D actions, got {got}-D")]
    WrongActionDim { expected: usize, got: usize },
    #[error("chunk has {len} values, not horizon {horizon} x action dim {dim}")]
    WrongChunkLength {
        len: usize,
        horizon: usize,
        dim: usize,
    },
    #[error("empty chunk: a chunk needs at least one action")]
    EmptyChunk,
    #[error("{what} holds a NaN or infinity at action {step}, value {index}")]
    NonFinite {
        what: &'static str,
        step: usize,
        index: usize,
    },
    #[error(
        "chunk stamped with k_obs = {k_obs}, but only steps below {next_step} can have been \
         observed (stamp observations with the queue's next_step)"
    )]
    ChunkFromFuture { k_obs: u64, next_step: u64 },
    #[error("invalid blending policy: {reason}")]
    InvalidBlend { reason: String },
    #[error("invalid queue configuration: {reason}")]
    InvalidConfig { reason: String },
}

/// What the consumer's target does between action steps.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum Interpolation {
    /// Linear interpolation from the last consumed step's target to the next planned action, so
    /// the target reaches action `k` exactly at `t = k`.
    #[default]
    Linear,
    /// Zero-order hold: the target is the last consumed step's action until the next step.
    Hold,
}

/// Fixed settings of a queue.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct QueueConfig {
    pub blend: BlendPolicy,
    pub interpolation: Interpolation,
    /// How many recent inference delays to remember (real-time chunking takes their max).
    pub delay_history: usize,
}

impl Default for QueueConfig {
    fn default() -> Self {
        Self {
            blend: BlendPolicy::Replace,
            interpolation: Interpolation::Linear,
            delay_history: 16,
        }
    }
}

/// A chunk as the producer hands it over: `horizon` actions, row-major (`horizon x dim`), the
/// first one meant for step `k_obs`.
#[derive(Clone, Copy, Debug)]
pub struct Chunk<'a> {
    pub k_obs: u64,
    pub horizon: usize,
    pub actions: &'a [f32],
}

/// What happened to a well-formed chunk.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PushStatus {
    /// Merged into the plan.
    Accepted,
    /// Older than the chunk already applied, or computed from an observation taken before the
    /// last flush or reset: applying it would step back to an outdated plan.
    RejectedOlder,
    /// Every action is for a step already consumed (the delay is at least the horizon).
    RejectedExpired,
}

/// The result of [`ChunkQueue::push`] for a well-formed chunk.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct PushOutcome {
    pub status: PushStatus,
    /// Inference delay in steps: `next_step` at arrival minus `k_obs`.
    pub delay_steps: u64,
    /// Actions dropped because their step had already been consumed.
    pub stale_dropped: usize,
    /// Actions now in the plan from this chunk (0 unless accepted).
    pub applied_steps: usize,
    /// Of those, the ones the blending policy mixed with the old plan.
    pub blended_steps: usize,
    /// The step the first applied action is for (`next_step` at arrival).
    pub start_step: u64,
}

/// Counters since construction. `reset` and `flush` do not clear them.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct QueueStats {
    /// Steps consumed: executed + underruns + idle.
    pub steps_consumed: u64,
    /// Steps that executed a planned action.
    pub steps_executed: u64,
    /// Steps held because the plan ran dry after a chunk had been accepted.
    pub underruns: u64,
    /// Steps held before the first chunk after construction, reset or flush.
    pub idle_steps: u64,
    /// Longest run of consecutive underrun steps.
    pub max_gap: u64,
    /// Actions of arriving chunks dropped because their step had already been consumed.
    pub stale_steps_dropped: u64,
    /// Planned actions discarded by `flush` or `reset`.
    pub flushed_steps: u64,
    pub chunks_accepted: u64,
    pub chunks_rejected: u64,
}

/// What one `sample` call found.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum SampleStatus {
    /// The next step has a planned action; the target moves toward it (or holds the last one,
    /// with zero-order hold).
    Tracking,
    /// Nothing is planned for the next step: the target is the hold.
    #[default]
    Holding,
    /// `t` lies before the last consumed step (time went back, or `pop` ran ahead): nothing was
    /// consumed and the target is the hold.
    Behind,
    /// `t` is NaN, infinite or beyond 2^53 steps: nothing was consumed, the target is the hold.
    InvalidTime,
}

/// Output of [`ChunkQueue::sample`], reused across calls (Ruckig's output-parameter pattern).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct SampleOutput {
    pub target: Vec<f32>,
    pub status: SampleStatus,
    /// Steps this call consumed (`t` passed them).
    pub consumed: u64,
    /// Of those, the ones that were underruns.
    pub underruns: u64,
    /// `next_step` after the call.
    pub next_step: u64,
}

/// How the step consumed by [`ChunkQueue::pop`] was served.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum PopStatus {
    /// A planned action was executed.
    Executed,
    /// Nothing planned after a chunk had been accepted: the hold was returned and counted.
    Underrun,
    /// Nothing planned yet since construction, reset or flush: the hold was returned.
    #[default]
    Idle,
}

/// Output of [`ChunkQueue::pop`], reused across calls.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct PopOutput {
    pub action: Vec<f32>,
    pub step: u64,
    pub status: PopStatus,
}

/// The unexecuted rest of the plan, as real-time chunking needs it.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Leftover<'a> {
    /// The step `actions[0]` is for: the queue's `next_step`, i.e. the `k_obs` of an observation
    /// captured now.
    pub start_step: u64,
    /// Row-major, `dim` values per step.
    pub actions: &'a [f32],
}

impl Leftover<'_> {
    pub fn steps(&self, dim: usize) -> usize {
        self.actions.len() / dim
    }
}

/// `t` up to 2^53 maps exactly onto integer steps; beyond it `floor` loses integers.
const MAX_TIME: f64 = 9_007_199_254_740_992.0;

/// The action-chunk queue. See the module documentation for the semantics.
#[derive(Clone, Debug)]
pub struct ChunkQueue {
    dim: usize,
    config: QueueConfig,
    /// Target of the last consumed step (or the set hold before any).
    hold: Vec<f32>,
    /// Planned actions for steps `next_step..`, row-major, starting at `plan_head`.
    plan: Vec<f32>,
    plan_head: usize,
    /// Where the next merge is built before it is swapped into `plan` (kept for its capacity).
    scratch: Vec<f32>,
    next_step: u64,
    /// Chunks stamped below this are rejected: the last applied `k_obs`, or the step of the
    /// last flush/reset, whichever is later.
    min_k_obs: u64,
    /// A chunk has been accepted since construction/reset/flush: holds count as underruns.
    primed: bool,
    /// Current run of consecutive underrun steps.
    gap: u64,
    delays: VecDeque<u64>,
    stats: QueueStats,
}

impl ChunkQueue {
    /// A queue holding `hold` (its length is the action dimension), at step 0, nothing planned.
    pub fn new(hold: &[f32], config: QueueConfig) -> Result<Self, QueueError> {
        if hold.is_empty() {
            return Err(QueueError::InvalidConfig {
                reason: "the hold action must have at least one value".into(),
            });
        }
        if config.delay_history == 0 {
            return Err(QueueError::InvalidConfig {
                reason: "delay_history must be at least 1".into(),
            });
        }
        config.blend.validate()?;
        check_finite(hold, "hold action", hold.len())?;
        Ok(Self {
            dim: hold.len(),
            config,
            hold: hold.to_vec(),
            plan: Vec::new(),
            plan_head: 0,
            scratch: Vec::new(),
            next_step: 0,
            min_k_obs: 0,
            primed: false,
            gap: 0,
            delays: VecDeque::with_capacity(config.delay_history),
            stats: QueueStats::default(),
        })
    }

    pub fn action_dim(&self) -> usize {
        self.dim
    }

    pub fn config(&self) -> &QueueConfig {
        &self.config
    }

    /// Change the blending policy for chunks that arrive from now on.
    pub fn set_blend(&mut self, blend: BlendPolicy) -> Result<(), QueueError> {
        blend.validate()?;
        self.config.blend = blend;
        Ok(())
    }

    /// The index of the next step to execute; stamp observations with it.
    pub fn next_step(&self) -> u64 {
        self.next_step
    }

    /// Planned steps not yet executed.
    pub fn buffered_steps(&self) -> usize {
        (self.plan.len() - self.plan_head) / self.dim
    }

    /// The target of the last consumed step: what the queue holds when nothing is planned.
    pub fn hold_target(&self) -> &[f32] {
        &self.hold
    }

    pub fn stats(&self) -> QueueStats {
        self.stats
    }

    /// Inference delay of the most recent well-formed chunk (accepted or not).
    pub fn last_delay(&self) -> Option<u64> {
        self.delays.back().copied()
    }

    /// The largest of the recent delays: what real-time chunking should assume for the next one.
    pub fn max_recent_delay(&self) -> Option<u64> {
        self.delays.iter().copied().max()
    }

    /// Recent delays, oldest first (at most `config.delay_history`).
    pub fn recent_delays(&self) -> impl ExactSizeIterator<Item = u64> + '_ {
        self.delays.iter().copied()
    }

    /// The unexecuted rest of the plan, starting at `next_step`.
    pub fn leftover(&self) -> Leftover<'_> {
        Leftover {
            start_step: self.next_step,
            actions: &self.plan[self.plan_head..],
        }
    }

    /// The leftover resized to exactly `horizon` steps into `out`: truncated, or padded by
    /// repeating the last real action (the hold when nothing is planned). Padding with zeros
    /// would decode to the dataset mean in normalised space (LeRobot #4454). Returns the number
    /// of real (unpadded) steps.
    pub fn leftover_padded(&self, horizon: usize, out: &mut Vec<f32>) -> usize {
        let live = &self.plan[self.plan_head..];
        let real = (live.len() / self.dim).min(horizon);
        out.clear();
        out.extend_from_slice(&live[..real * self.dim]);
        let pad_row = if real > 0 {
            &live[(real - 1) * self.dim..real * self.dim]
        } else {
            &self.hold[..]
        };
        for _ in real..horizon {
            out.extend_from_slice(pad_row);
        }
        real
    }

    /// Start over holding `hold`: drop the plan and the delay history, and refuse chunks from
    /// observations taken before now. The step axis keeps counting (it never goes back, which is
    /// what lets in-flight chunks be recognised as outdated). Statistics are kept.
    pub fn reset(&mut self, hold: &[f32]) -> Result<(), QueueError> {
        self.check_action(hold, "hold action")?;
        self.flush();
        self.hold.copy_from_slice(hold);
        self.delays.clear();
        Ok(())
    }

    /// Replace the hold target, keeping the plan. The target moves from the new hold toward the
    /// next planned action, if any.
    pub fn set_hold(&mut self, hold: &[f32]) -> Result<(), QueueError> {
        self.check_action(hold, "hold action")?;
        self.hold.copy_from_slice(hold);
        Ok(())
    }

    /// Drop every planned action, keep the hold, and refuse chunks from observations taken
    /// before now (they were computed for a world the flush is leaving behind, e.g. before the
    /// mobile base moved). Returns the number of dropped steps. The delay history is kept: the
    /// pipeline's latency does not change with a flush.
    ///
    /// A reply to an observation captured during the same step as the flush carries the same
    /// `k_obs` as a fresh one and cannot be told apart by its stamp; the caller that owns the
    /// requests should discard replies to requests sent before the flush.
    pub fn flush(&mut self) -> usize {
        let dropped = self.buffered_steps();
        self.plan.clear();
        self.plan_head = 0;
        self.min_k_obs = self.next_step;
        self.primed = false;
        self.gap = 0;
        self.stats.flushed_steps += dropped as u64;
        dropped
    }

    /// Merge a chunk into the plan. Errors leave the queue unchanged; a well-formed chunk that
    /// is outdated is rejected and counted (`Ok` with a `Rejected*` status), not an error.
    pub fn push(&mut self, chunk: Chunk<'_>) -> Result<PushOutcome, QueueError> {
        self.validate(&chunk)?;
        let delay = self.next_step - chunk.k_obs;
        if self.delays.len() == self.config.delay_history {
            self.delays.pop_front();
        }
        self.delays.push_back(delay);

        let mut outcome = PushOutcome {
            status: PushStatus::Accepted,
            delay_steps: delay,
            stale_dropped: 0,
            applied_steps: 0,
            blended_steps: 0,
            start_step: self.next_step,
        };
        if chunk.k_obs < self.min_k_obs {
            outcome.status = PushStatus::RejectedOlder;
            self.stats.chunks_rejected += 1;
            return Ok(outcome);
        }
        if delay >= chunk.horizon as u64 {
            outcome.status = PushStatus::RejectedExpired;
            outcome.stale_dropped = chunk.horizon;
            self.stats.chunks_rejected += 1;
            self.stats.stale_steps_dropped += chunk.horizon as u64;
            return Ok(outcome);
        }

        let stale = delay as usize;
        let fresh = &chunk.actions[stale * self.dim..];
        let old = &self.plan[self.plan_head..];
        let overlap_len = old.len().min(fresh.len());
        self.scratch.clear();
        self.scratch.extend_from_slice(fresh);
        let blended = self.config.blend.blend_overlap(
            &old[..overlap_len],
            &mut self.scratch[..overlap_len],
            self.dim,
        );
        std::mem::swap(&mut self.plan, &mut self.scratch);
        self.plan_head = 0;
        self.min_k_obs = chunk.k_obs;
        self.primed = true;

        self.stats.chunks_accepted += 1;
        self.stats.stale_steps_dropped += stale as u64;
        outcome.stale_dropped = stale;
        outcome.applied_steps = chunk.horizon - stale;
        outcome.blended_steps = blended;
        Ok(outcome)
    }

    /// Consume exactly one step: `next_step`. Its planned action, or the hold when there is none
    /// (counted), is written to `out.action`.
    pub fn pop(&mut self, out: &mut PopOutput) {
        let step = self.next_step;
        let executed = self.consume_through(step);
        out.action.clear();
        out.action.extend_from_slice(&self.hold);
        out.step = step;
        out.status = if executed > 0 {
            PopStatus::Executed
        } else if self.primed {
            PopStatus::Underrun
        } else {
            PopStatus::Idle
        };
    }

    /// The target at time `t`, in action steps on the queue's axis. Consumes every step `k` with
    /// `k <= t` not consumed yet, each exactly once, then interpolates between the last consumed
    /// step's target (at `t = next_step - 1`) and the next planned action (at `t = next_step`).
    pub fn sample(&mut self, t: f64, out: &mut SampleOutput) {
        out.target.clear();
        out.consumed = 0;
        out.underruns = 0;
        if !t.is_finite() || t >= MAX_TIME {
            out.target.extend_from_slice(&self.hold);
            out.status = SampleStatus::InvalidTime;
            out.next_step = self.next_step;
            return;
        }
        let floor = t.floor();
        if floor >= self.next_step as f64 {
            let before = self.stats;
            self.consume_through(floor as u64);
            out.consumed = self.stats.steps_consumed - before.steps_consumed;
            out.underruns = self.stats.underruns - before.underruns;
        }
        out.next_step = self.next_step;

        // Fraction of the way from the last consumed step to the next one: [0, 1) unless behind.
        let frac = t - (self.next_step as f64 - 1.0);
        let next = self.plan.get(self.plan_head..self.plan_head + self.dim);
        match next {
            _ if frac < 0.0 => {
                out.target.extend_from_slice(&self.hold);
                out.status = SampleStatus::Behind;
            }
            None => {
                out.target.extend_from_slice(&self.hold);
                out.status = SampleStatus::Holding;
            }
            Some(next) => {
                match self.config.interpolation {
                    Interpolation::Hold => out.target.extend_from_slice(&self.hold),
                    Interpolation::Linear => {
                        let w = frac as f32;
                        out.target.extend(
                            self.hold
                                .iter()
                                .zip(next)
                                .map(|(&from, &to)| from + (to - from) * w),
                        );
                    }
                }
                out.status = SampleStatus::Tracking;
            }
        }
    }

    /// Consume steps `next_step..=last`: planned ones execute (the last executed becomes the
    /// hold), the rest are held. Counts are arithmetic, so a long jump in time costs O(1) plus
    /// the executed steps' bookkeeping, never a loop over held steps. Returns executed steps.
    fn consume_through(&mut self, last: u64) -> u64 {
        if last < self.next_step {
            return 0;
        }
        let count = last - self.next_step + 1;
        let executed = count.min(self.buffered_steps() as u64);
        if executed > 0 {
            let end = self.plan_head + executed as usize * self.dim;
            self.hold.copy_from_slice(&self.plan[end - self.dim..end]);
            self.plan_head = end;
            if self.plan_head == self.plan.len() {
                self.plan.clear();
                self.plan_head = 0;
            }
            self.gap = 0;
        }
        let held = count - executed;
        if held > 0 {
            if self.primed {
                self.stats.underruns += held;
                self.gap += held;
                self.stats.max_gap = self.stats.max_gap.max(self.gap);
            } else {
                self.stats.idle_steps += held;
            }
        }
        self.next_step += count;
        self.stats.steps_consumed += count;
        self.stats.steps_executed += executed;
        executed
    }

    fn validate(&self, chunk: &Chunk<'_>) -> Result<(), QueueError> {
        if chunk.horizon == 0 || chunk.actions.is_empty() {
            return Err(QueueError::EmptyChunk);
        }
        if chunk.actions.len() != chunk.horizon * self.dim {
            if chunk.actions.len().is_multiple_of(chunk.horizon) {
                return Err(QueueError::WrongActionDim {
                    expected: self.dim,
                    got: chunk.actions.len() / chunk.horizon,
                });
            }
            return Err(QueueError::WrongChunkLength {
                len: chunk.actions.len(),
                horizon: chunk.horizon,
                dim: self.dim,
            });
        }
        check_finite(chunk.actions, "chunk", self.dim)?;
        if chunk.k_obs > self.next_step {
            return Err(QueueError::ChunkFromFuture {
                k_obs: chunk.k_obs,
                next_step: self.next_step,
            });
        }
        Ok(())
    }

    fn check_action(&self, action: &[f32], what: &'static str) -> Result<(), QueueError> {
        if action.len() != self.dim {
            return Err(QueueError::WrongActionDim {
                expected: self.dim,
                got: action.len(),
            });
        }
        check_finite(action, what, self.dim)
    }
}

fn check_finite(values: &[f32], what: &'static str, dim: usize) -> Result<(), QueueError> {
    match values.iter().position(|v| !v.is_finite()) {
        None => Ok(()),
        Some(i) => Err(QueueError::NonFinite {
            what,
            step: i / dim,
            index: i % dim,
        }),
    }
}
