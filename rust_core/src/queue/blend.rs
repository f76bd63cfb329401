//! How a newly arrived chunk is merged with the actions still planned from the previous one.
//!
//! The merge only ever touches the *overlap*: the steps from the next step to execute up to the
//! end of whichever of the two plans is shorter. Steps the new chunk covers beyond the overlap
//! are the new chunk's own actions; steps the old plan covers beyond the new chunk's end are
//! dropped (the newest observation defines how far ahead the robot has a plan, as LeRobot's
//! async client does).

use super::QueueError;

/// The blending policy of a queue. The default is [`BlendPolicy::Replace`] (see `docs/queue.md`
/// for the reasoning: with real-time chunking the new chunk already continues the leftover, so
/// a second blend after the fact only adds lag).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub enum BlendPolicy {
    /// The new chunk wins on every step it covers.
    #[default]
    Replace,
    /// Linear crossfade from the old plan to the new chunk over the first `steps` steps of the
    /// overlap. Step `j` of a ramp of `n` steps takes the weight `(j + 1) / (n + 1)` for the new
    /// chunk, so no ramp step is a pure copy of either plan; from step `n` on, the new chunk
    /// wins. When the overlap is shorter than `steps`, the ramp is compressed to the overlap so
    /// that it still ends on the new chunk instead of jumping where the old plan runs out.
    Crossfade { steps: usize },
    /// A fixed weighted average over the whole overlap:
    /// `(old_weight * old + new_weight * new) / (old_weight + new_weight)`. LeRobot's async
    /// client uses 0.3 / 0.7. Repeated arrivals make this an exponential moving average over
    /// chunks (temporal ensembling), which smooths but reacts later.
    WeightedAverage { old_weight: f32, new_weight: f32 },
}

impl BlendPolicy {
    /// A crossfade over at least one step; zero steps would be a disguised `Replace`.
    pub fn validate(&self) -> Result<(), QueueError> {
        match *self {
            BlendPolicy::Replace => Ok(()),
            BlendPolicy::Crossfade { steps: 0 } => Err(QueueError::InvalidBlend {
                reason: "a crossfade needs at least 1 step (use Replace for none)".into(),
            }),
            BlendPolicy::Crossfade { .. } => Ok(()),
            BlendPolicy::WeightedAverage {
                old_weight,
                new_weight,
            } => {
                let valid = |w: f32| w.is_finite() && w >= 0.0;
                if !valid(old_weight) || !valid(new_weight) {
                    Err(QueueError::InvalidBlend {
                        reason: format!(
                            "weights must be finite and >= 0, got old {old_weight}, new {new_weight}"
                        ),
                    })
                } else if old_weight + new_weight <= 0.0 || !(old_weight + new_weight).is_finite() {
                    Err(QueueError::InvalidBlend {
                        reason: "the two weights must have a positive, finite sum".into(),
                    })
                } else {
                    Ok(())
                }
            }
        }
    }

    /// Weight of the new chunk at overlap step `j` (0 = the next step to execute) when the old
    /// and new plans overlap on `overlap` steps. 1 means the new chunk's action unchanged.
    pub fn new_weight(&self, j: usize, overlap: usize) -> f32 {
        if j >= overlap {
            return 1.0;
        }
        match *self {
            BlendPolicy::Replace => 1.0,
            BlendPolicy::Crossfade { steps } => {
                let ramp = steps.min(overlap);
                if j < ramp {
                    (j + 1) as f32 / (ramp + 1) as f32
                } else {
                    1.0
                }
            }
            BlendPolicy::WeightedAverage {
                old_weight,
                new_weight,
            } => new_weight / (old_weight + new_weight),
        }
    }

    /// Blend `new` in place with `old` (both row-major, `dim` values per step, same length: the
    /// overlap). Returns the number of steps that differ from a plain copy of `new` (weight < 1).
    pub(crate) fn blend_overlap(&self, old: &[f32], new: &mut [f32], dim: usize) -> usize {
        debug_assert_eq!(old.len(), new.len());
        let overlap = new.len() / dim;
        let mut blended = 0;
        for (j, (old_row, new_row)) in old
            .chunks_exact(dim)
            .zip(new.chunks_exact_mut(dim))
            .enumerate()
        {
            let w = self.new_weight(j, overlap);
            if w == 1.0 {
                continue;
            }
            blended += 1;
            for (n, &o) in new_row.iter_mut().zip(old_row) {
                *n = o * (1.0 - w) + *n * w;
            }
        }
        blended
    }
}
