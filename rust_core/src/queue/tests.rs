//! Unit tests with hand-computed values, and property tests against a step-by-step model.

use super::*;
use proptest::prelude::*;

const D: usize = 2;

fn queue(blend: BlendPolicy) -> ChunkQueue {
    let config = QueueConfig {
        blend,
        ..QueueConfig::default()
    };
    ChunkQueue::new(&[0.5, -0.5], config).unwrap()
}

/// A chunk whose action for step `s` is `[s, id]`: the step it is meant for and who sent it.
fn stamped(k_obs: u64, horizon: usize, id: f32) -> Vec<f32> {
    (0..horizon)
        .flat_map(|i| [(k_obs + i as u64) as f32, id])
        .collect()
}

fn push(q: &mut ChunkQueue, k_obs: u64, actions: &[f32]) -> Result<PushOutcome, QueueError> {
    q.push(Chunk {
        k_obs,
        horizon: actions.len() / D,
        actions,
    })
}

fn pop(q: &mut ChunkQueue) -> PopOutput {
    let mut out = PopOutput::default();
    q.pop(&mut out);
    out
}

fn pops(q: &mut ChunkQueue, n: usize) -> Vec<PopOutput> {
    (0..n).map(|_| pop(q)).collect()
}

fn sample(q: &mut ChunkQueue, t: f64) -> SampleOutput {
    let mut out = SampleOutput::default();
    q.sample(t, &mut out);
    out
}

fn close(a: &[f32], b: &[f32]) -> bool {
    a.len() == b.len()
        && a.iter()
            .zip(b)
            .all(|(x, y)| (x - y).abs() <= 1e-6 * y.abs().max(1.0))
}

#[test]
fn construction_rejects_bad_settings() {
    let ok = QueueConfig::default();
    assert!(matches!(
        ChunkQueue::new(&[], ok),
        Err(QueueError::InvalidConfig { .. })
    ));
    assert!(matches!(
        ChunkQueue::new(&[0.0, f32::NAN], ok),
        Err(QueueError::NonFinite {
            step: 0,
            index: 1,
            ..
        })
    ));
    let no_history = QueueConfig {
        delay_history: 0,
        ..ok
    };
    assert!(matches!(
        ChunkQueue::new(&[0.0], no_history),
        Err(QueueError::InvalidConfig { .. })
    ));
    for blend in [
        BlendPolicy::Crossfade { steps: 0 },
        BlendPolicy::WeightedAverage {
            old_weight: -0.1,
            new_weight: 1.0,
        },
        BlendPolicy::WeightedAverage {
            old_weight: 0.0,
            new_weight: 0.0,
        },
        BlendPolicy::WeightedAverage {
            old_weight: f32::NAN,
            new_weight: 1.0,
        },
        BlendPolicy::WeightedAverage {
            old_weight: f32::MAX,
            new_weight: f32::MAX,
        },
    ] {
        let config = QueueConfig { blend, ..ok };
        assert!(
            matches!(
                ChunkQueue::new(&[0.0], config),
                Err(QueueError::InvalidBlend { .. })
            ),
            "{blend:?}"
        );
    }
}

#[test]
fn before_any_chunk_the_hold_is_returned_as_idle_steps() {
    let mut q = queue(BlendPolicy::Replace);
    let out = pops(&mut q, 3);
    assert!(out.iter().all(|p| p.status == PopStatus::Idle));
    assert!(out.iter().all(|p| p.action == [0.5, -0.5]));
    assert_eq!(
        out.iter().map(|p| p.step).collect::<Vec<_>>(),
        vec![0, 1, 2]
    );
    let s = q.stats();
    assert_eq!((s.idle_steps, s.underruns, s.max_gap), (3, 0, 0));
    assert_eq!(q.next_step(), 3);
}

#[test]
fn actions_execute_in_step_order_then_underruns_are_counted() {
    let mut q = queue(BlendPolicy::Replace);
    let outcome = push(&mut q, 0, &stamped(0, 3, 1.0)).unwrap();
    assert_eq!(outcome.status, PushStatus::Accepted);
    assert_eq!((outcome.delay_steps, outcome.applied_steps), (0, 3));
    let out = pops(&mut q, 6);
    for (k, p) in out.iter().enumerate().take(3) {
        assert_eq!(p.status, PopStatus::Executed);
        assert_eq!(p.action, [k as f32, 1.0]);
    }
    for p in &out[3..] {
        assert_eq!(p.status, PopStatus::Underrun);
        assert_eq!(p.action, [2.0, 1.0], "holds the last executed action");
    }
    let s = q.stats();
    assert_eq!((s.steps_executed, s.underruns, s.max_gap), (3, 3, 3));

    // A new chunk ends the gap; a shorter later gap does not lower the max.
    push(&mut q, 6, &stamped(6, 1, 2.0)).unwrap();
    pops(&mut q, 2);
    let s = q.stats();
    assert_eq!((s.underruns, s.max_gap, s.steps_consumed), (4, 3, 8));
}

#[test]
fn stale_actions_are_dropped_by_consumed_steps() {
    let mut q = queue(BlendPolicy::Replace);
    pops(&mut q, 5);
    // Observation taken at step 2, chunk arrives at step 5: 3 steps ran meanwhile.
    let outcome = push(&mut q, 2, &stamped(2, 8, 1.0)).unwrap();
    assert_eq!(outcome.delay_steps, 3);
    assert_eq!(outcome.stale_dropped, 3);
    assert_eq!(outcome.applied_steps, 5);
    assert_eq!(outcome.start_step, 5);
    assert_eq!(pop(&mut q).action, [5.0, 1.0]);
    assert_eq!(q.stats().stale_steps_dropped, 3);
    assert_eq!(q.last_delay(), Some(3));
}

#[test]
fn misuse_is_an_error_that_changes_nothing() {
    let mut q = queue(BlendPolicy::Replace);
    push(&mut q, 0, &stamped(0, 4, 1.0)).unwrap();
    pops(&mut q, 2);
    let before = q.clone();

    let future = push(&mut q, 3, &stamped(3, 4, 2.0));
    assert_eq!(
        future,
        Err(QueueError::ChunkFromFuture {
            k_obs: 3,
            next_step: 2
        })
    );
    assert_eq!(push(&mut q, 2, &[]), Err(QueueError::EmptyChunk));
    let mut nan = stamped(2, 4, 2.0);
    nan[5] = f32::INFINITY;
    assert!(matches!(
        push(&mut q, 2, &nan),
        Err(QueueError::NonFinite {
            step: 2,
            index: 1,
            ..
        })
    ));
    let three_d = [0.0f32; 9];
    assert_eq!(
        q.push(Chunk {
            k_obs: 2,
            horizon: 3,
            actions: &three_d
        }),
        Err(QueueError::WrongActionDim {
            expected: 2,
            got: 3
        })
    );
    assert!(matches!(
        q.push(Chunk {
            k_obs: 2,
            horizon: 2,
            actions: &three_d
        }),
        Err(QueueError::WrongChunkLength { .. })
    ));
    assert!(matches!(
        q.reset(&[1.0]),
        Err(QueueError::WrongActionDim { .. })
    ));
    assert!(matches!(
        q.set_hold(&[1.0, f32::NAN]),
        Err(QueueError::NonFinite { .. })
    ));
    assert!(matches!(
        q.set_blend(BlendPolicy::Crossfade { steps: 0 }),
        Err(QueueError::InvalidBlend { .. })
    ));
    assert_eq!(
        format!("{q:?}"),
        format!("{before:?}"),
        "a failed call changed the queue"
    );
}

#[test]
fn older_chunks_are_rejected_and_counted_equal_stamps_are_accepted() {
    let mut q = queue(BlendPolicy::Replace);
    pops(&mut q, 4);
    push(&mut q, 3, &stamped(3, 6, 1.0)).unwrap();
    let older = push(&mut q, 2, &stamped(2, 6, 2.0)).unwrap();
    assert_eq!(older.status, PushStatus::RejectedOlder);
    assert_eq!(older.delay_steps, 2, "the delay is still measured");
    assert_eq!(pop(&mut q).action, [4.0, 1.0], "the newer plan stays");
    let same = push(&mut q, 3, &stamped(3, 6, 3.0)).unwrap();
    assert_eq!(same.status, PushStatus::Accepted);
    assert_eq!(pop(&mut q).action, [5.0, 3.0]);
    let s = q.stats();
    assert_eq!((s.chunks_accepted, s.chunks_rejected), (2, 1));
    assert_eq!(q.recent_delays().collect::<Vec<_>>(), vec![1, 2, 2]);
}

#[test]
fn a_chunk_entirely_in_the_past_is_rejected_as_expired() {
    let mut q = queue(BlendPolicy::Replace);
    push(&mut q, 0, &stamped(0, 10, 1.0)).unwrap();
    pops(&mut q, 5);
    let expired = push(&mut q, 1, &stamped(1, 4, 2.0)).unwrap();
    assert_eq!(expired.status, PushStatus::RejectedExpired);
    assert_eq!((expired.delay_steps, expired.stale_dropped), (4, 4));
    assert_eq!(q.buffered_steps(), 5, "the plan is untouched");
    assert_eq!(pop(&mut q).action, [5.0, 1.0]);
    let s = q.stats();
    assert_eq!((s.chunks_rejected, s.stale_steps_dropped), (1, 4));
}

#[test]
fn flush_drops_the_plan_keeps_the_hold_and_fences_old_observations() {
    let mut q = queue(BlendPolicy::Replace);
    push(&mut q, 0, &stamped(0, 10, 1.0)).unwrap();
    pops(&mut q, 3);
    assert_eq!(q.flush(), 7);
    assert_eq!(q.buffered_steps(), 0);
    assert_eq!(q.hold_target(), [2.0, 1.0]);
    // In flight before the flush (observed at step 2): refused.
    let late = push(&mut q, 2, &stamped(2, 10, 2.0)).unwrap();
    assert_eq!(late.status, PushStatus::RejectedOlder);
    // Held steps after a flush are intentional, not underruns.
    let held = pop(&mut q);
    assert_eq!(
        (held.status, held.action.as_slice()),
        (PopStatus::Idle, &[2.0, 1.0][..])
    );
    let fresh = push(&mut q, 4, &stamped(4, 3, 3.0)).unwrap();
    assert_eq!(fresh.status, PushStatus::Accepted);
    assert_eq!(pop(&mut q).action, [4.0, 3.0]);
    let s = q.stats();
    assert_eq!((s.underruns, s.idle_steps, s.flushed_steps), (0, 1, 7));
    assert_eq!(
        q.recent_delays().count(),
        3,
        "flush keeps the delay history"
    );
}

#[test]
fn reset_sets_the_hold_clears_delays_and_fences() {
    let mut q = queue(BlendPolicy::Replace);
    push(&mut q, 0, &stamped(0, 10, 1.0)).unwrap();
    pops(&mut q, 2);
    q.reset(&[7.0, 8.0]).unwrap();
    assert_eq!(q.hold_target(), [7.0, 8.0]);
    assert_eq!(q.last_delay(), None);
    assert_eq!(q.next_step(), 2, "the step axis never goes back");
    assert_eq!(
        push(&mut q, 1, &stamped(1, 10, 2.0)).unwrap().status,
        PushStatus::RejectedOlder
    );
    assert_eq!(pop(&mut q).action, [7.0, 8.0]);
}

#[test]
fn set_hold_keeps_the_plan() {
    let mut q = queue(BlendPolicy::Replace);
    push(&mut q, 0, &stamped(0, 2, 1.0)).unwrap();
    q.set_hold(&[4.0, 4.0]).unwrap();
    assert_eq!(q.buffered_steps(), 2);
    // Halfway from the new hold (at t = -1) to action 0 (at t = 0).
    assert!(close(&sample(&mut q, -0.5).target, &[2.0, 2.5]));
}

/// Old plan: value 10 on dim 0 and 100 on dim 1 for steps 0..6; new chunk: 20 and 200.
fn blend_case(blend: BlendPolicy, old_steps: usize, new_steps: usize) -> (PushOutcome, Vec<f32>) {
    let mut q = queue(blend);
    let old: Vec<f32> = (0..old_steps).flat_map(|_| [10.0, 100.0]).collect();
    let new: Vec<f32> = (0..new_steps).flat_map(|_| [20.0, 200.0]).collect();
    push(&mut q, 0, &old).unwrap();
    let outcome = push(&mut q, 0, &new).unwrap();
    (outcome, q.leftover().actions.to_vec())
}

fn rows(values: &[(f32, f32)]) -> Vec<f32> {
    values.iter().flat_map(|&(a, b)| [a, b]).collect()
}

#[test]
fn replace_takes_the_new_chunk_and_drops_the_old_tail() {
    let (outcome, plan) = blend_case(BlendPolicy::Replace, 6, 4);
    assert_eq!(plan, rows(&[(20.0, 200.0); 4]));
    assert_eq!((outcome.applied_steps, outcome.blended_steps), (4, 0));
}

#[test]
fn crossfade_ramps_over_n_steps() {
    // n = 3 over an overlap of 5: weights of the new chunk 1/4, 2/4, 3/4, then 1.
    let (outcome, plan) = blend_case(BlendPolicy::Crossfade { steps: 3 }, 6, 5);
    let expected = rows(&[
        (12.5, 125.0),
        (15.0, 150.0),
        (17.5, 175.0),
        (20.0, 200.0),
        (20.0, 200.0),
    ]);
    assert!(close(&plan, &expected), "{plan:?}");
    assert_eq!(outcome.blended_steps, 3);
}

#[test]
fn crossfade_compresses_to_a_short_overlap() {
    // Only 2 old steps left: the ramp of 3 becomes 1/3, 2/3 so it ends on the new chunk
    // instead of jumping where the old plan runs out.
    let (outcome, plan) = blend_case(BlendPolicy::Crossfade { steps: 3 }, 2, 4);
    let third = 10.0 / 3.0;
    let expected = rows(&[
        (10.0 + third, 100.0 + 10.0 * third),
        (10.0 + 2.0 * third, 100.0 + 20.0 * third),
        (20.0, 200.0),
        (20.0, 200.0),
    ]);
    assert!(close(&plan, &expected), "{plan:?}");
    assert_eq!(outcome.blended_steps, 2);
}

#[test]
fn crossfade_onto_an_empty_plan_is_a_copy() {
    let mut q = queue(BlendPolicy::Crossfade { steps: 3 });
    let outcome = push(&mut q, 0, &stamped(0, 3, 1.0)).unwrap();
    assert_eq!(outcome.blended_steps, 0);
    assert_eq!(q.leftover().actions, stamped(0, 3, 1.0).as_slice());
}

#[test]
fn weighted_average_mixes_the_whole_overlap() {
    let blend = BlendPolicy::WeightedAverage {
        old_weight: 0.3,
        new_weight: 0.7,
    };
    let (outcome, plan) = blend_case(blend, 3, 5);
    // 0.3 * 10 + 0.7 * 20 = 17, 0.3 * 100 + 0.7 * 200 = 170 on the 3 overlapping steps.
    let expected = rows(&[
        (17.0, 170.0),
        (17.0, 170.0),
        (17.0, 170.0),
        (20.0, 200.0),
        (20.0, 200.0),
    ]);
    assert!(close(&plan, &expected), "{plan:?}");
    assert_eq!(outcome.blended_steps, 3);
    // Unnormalised weights mean the same: 1 and 3 -> 0.25 old, 0.75 new.
    let blend = BlendPolicy::WeightedAverage {
        old_weight: 1.0,
        new_weight: 3.0,
    };
    let (_, plan) = blend_case(blend, 1, 1);
    assert!(close(&plan, &[17.5, 175.0]), "{plan:?}");
}

#[test]
fn blending_starts_at_the_next_step_after_dropping_stale_actions() {
    let mut q = queue(BlendPolicy::Crossfade { steps: 2 });
    push(&mut q, 0, &[0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]).unwrap();
    pop(&mut q);
    // Observed at 0, arrives at 1: action 0 is stale; steps 1, 2 blend 1/3, 2/3; step 3 is new.
    let outcome = push(&mut q, 0, &[9.0, 9.0, 3.0, 3.0, 6.0, 6.0, 9.0, 9.0]).unwrap();
    assert_eq!((outcome.stale_dropped, outcome.blended_steps), (1, 2));
    assert!(close(q.leftover().actions, &[1.0, 1.0, 4.0, 4.0, 9.0, 9.0]));
}

#[test]
fn sample_interpolates_between_steps_and_consumes_each_once() {
    let mut q = queue(BlendPolicy::Replace);
    push(&mut q, 0, &stamped(0, 4, 1.0)).unwrap();
    // From the hold (0.5, -0.5) at t = -1 toward action 0 = (0, 1) at t = 0.
    let s = sample(&mut q, -0.5);
    assert_eq!(
        (s.status, s.consumed, s.next_step),
        (SampleStatus::Tracking, 0, 0)
    );
    assert!(close(&s.target, &[0.25, 0.25]));
    // t = 1.25 consumes steps 0 and 1: a quarter of the way from action 1 to action 2.
    let s = sample(&mut q, 1.25);
    assert_eq!((s.consumed, s.next_step), (2, 2));
    assert!(close(&s.target, &[1.25, 1.0]));
    let s = sample(&mut q, 1.75);
    assert_eq!(s.consumed, 0);
    assert!(close(&s.target, &[1.75, 1.0]));
    // t = 3.5: steps 2 and 3 executed, nothing planned for 4: hold action 3.
    let s = sample(&mut q, 3.5);
    assert_eq!(
        (s.status, s.consumed, s.underruns),
        (SampleStatus::Holding, 2, 0)
    );
    assert_eq!(s.target, [3.0, 1.0]);
    // t = 6: steps 4, 5, 6 pass without actions.
    let s = sample(&mut q, 6.0);
    assert_eq!((s.consumed, s.underruns, s.next_step), (3, 3, 7));
    assert_eq!(q.stats().max_gap, 3);
}

#[test]
fn sample_with_zero_order_hold() {
    let config = QueueConfig {
        interpolation: Interpolation::Hold,
        ..QueueConfig::default()
    };
    let mut q = ChunkQueue::new(&[0.5, -0.5], config).unwrap();
    push(&mut q, 0, &stamped(0, 4, 1.0)).unwrap();
    let s = sample(&mut q, -0.1);
    assert_eq!(
        (s.status, s.target.as_slice()),
        (SampleStatus::Tracking, &[0.5, -0.5][..])
    );
    assert_eq!(sample(&mut q, 2.9).target, [2.0, 1.0]);
}

#[test]
fn sample_reports_time_going_back_and_bad_times_without_consuming() {
    let mut q = queue(BlendPolicy::Replace);
    push(&mut q, 0, &stamped(0, 8, 1.0)).unwrap();
    sample(&mut q, 3.5);
    let s = sample(&mut q, 1.0);
    assert_eq!(
        (s.status, s.consumed, s.next_step),
        (SampleStatus::Behind, 0, 4)
    );
    assert_eq!(s.target, [3.0, 1.0]);
    for t in [f64::NAN, f64::INFINITY, f64::NEG_INFINITY, 1e300] {
        let s = sample(&mut q, t);
        assert_eq!((s.status, s.consumed), (SampleStatus::InvalidTime, 0));
        assert_eq!(s.target, [3.0, 1.0]);
    }
    // Going back within the current step is only an earlier point on the same segment.
    assert!(close(&sample(&mut q, 3.25).target, &[3.25, 1.0]));
    assert_eq!(q.stats().steps_consumed, 4);
}

#[test]
fn a_long_jump_in_time_is_counted_arithmetically() {
    let mut q = queue(BlendPolicy::Replace);
    push(&mut q, 0, &stamped(0, 2, 1.0)).unwrap();
    let s = sample(&mut q, 1e15);
    assert_eq!(s.consumed, 1_000_000_000_000_001);
    assert_eq!(s.underruns, 1_000_000_000_000_001 - 2);
    assert_eq!(q.stats().max_gap, s.underruns);
}

#[test]
fn pop_and_sample_share_one_step_axis() {
    let mut q = queue(BlendPolicy::Replace);
    push(&mut q, 0, &stamped(0, 6, 1.0)).unwrap();
    assert_eq!(pop(&mut q).step, 0);
    assert_eq!(sample(&mut q, 2.0).consumed, 2);
    assert_eq!(pop(&mut q).action, [3.0, 1.0]);
    assert_eq!(q.stats().steps_executed, 4);
}

#[test]
fn leftover_is_what_remains_from_next_step() {
    let mut q = queue(BlendPolicy::Replace);
    let mut out = Vec::new();
    assert_eq!(q.leftover_padded(3, &mut out), 0);
    assert_eq!(out, rows(&[(0.5, -0.5); 3]), "empty: padded with the hold");
    push(&mut q, 0, &stamped(0, 5, 1.0)).unwrap();
    pops(&mut q, 3);
    let left = q.leftover();
    assert_eq!(left.start_step, 3);
    assert_eq!(left.actions, rows(&[(3.0, 1.0), (4.0, 1.0)]).as_slice());
    assert_eq!(left.steps(D), 2);
    assert_eq!(q.leftover_padded(4, &mut out), 2);
    assert_eq!(
        out,
        rows(&[(3.0, 1.0), (4.0, 1.0), (4.0, 1.0), (4.0, 1.0)]),
        "padded with the last real action, never zeros"
    );
    assert_eq!(q.leftover_padded(1, &mut out), 1);
    assert_eq!(out, rows(&[(3.0, 1.0)]));
}

#[test]
fn delay_history_is_a_window() {
    let config = QueueConfig {
        delay_history: 3,
        ..QueueConfig::default()
    };
    let mut q = ChunkQueue::new(&[0.0, 0.0], config).unwrap();
    assert_eq!(q.max_recent_delay(), None);
    for d in [9u64, 1, 2, 3] {
        pops(&mut q, d as usize);
        let k = q.next_step() - d;
        push(&mut q, k, &stamped(k, 20, 1.0)).unwrap();
    }
    // The warm-up spike of 9 has aged out of the window (LeRobot #4223: a running max never
    // forgets it).
    assert_eq!(q.recent_delays().collect::<Vec<_>>(), vec![1, 2, 3]);
    assert_eq!((q.last_delay(), q.max_recent_delay()), (Some(3), Some(3)));
}

// ---- property tests --------------------------------------------------------------------------

#[derive(Clone, Debug)]
enum Op {
    /// A chunk observed `lag` steps ago (clamped to the steps that exist).
    Push {
        lag: u64,
        horizon: usize,
    },
    Pop,
    /// Advance the consumer's time by `dt` steps and sample.
    Sample {
        dt: f64,
    },
    Flush,
}

fn op() -> impl Strategy<Value = Op> {
    prop_oneof![
        3 => (0u64..12, 1usize..16).prop_map(|(lag, horizon)| Op::Push { lag, horizon }),
        3 => Just(Op::Pop),
        4 => (0.0f64..3.0).prop_map(|dt| Op::Sample { dt }),
        1 => Just(Op::Flush),
    ]
}

fn blend() -> impl Strategy<Value = BlendPolicy> {
    prop_oneof![
        Just(BlendPolicy::Replace),
        (1usize..6).prop_map(|steps| BlendPolicy::Crossfade { steps }),
        (0.05f32..1.0, 0.05f32..1.0).prop_map(|(old_weight, new_weight)| {
            BlendPolicy::WeightedAverage {
                old_weight,
                new_weight,
            }
        }),
    ]
}

/// The plan as the model sees it: the chunk that owns the steps up to `end`, and the first step
/// from which that chunk's actions are executed unblended.
#[derive(Clone, Copy, Debug)]
struct ModelPlan {
    id: f32,
    end: u64,
    pure_from: u64,
}

/// A deliberately simple model that walks every step one at a time.
#[derive(Debug, Default)]
struct Model {
    next_step: u64,
    min_k_obs: u64,
    primed: bool,
    plan: Option<ModelPlan>,
    hold: Vec<f32>,
    gap: u64,
    stats: QueueStats,
}

impl Model {
    fn covers(&self, step: u64) -> Option<ModelPlan> {
        self.plan.filter(|p| step < p.end)
    }

    fn accept(&mut self, k_obs: u64, horizon: usize, id: f32, blend: BlendPolicy) -> PushStatus {
        let delay = self.next_step - k_obs;
        if k_obs < self.min_k_obs {
            self.stats.chunks_rejected += 1;
            return PushStatus::RejectedOlder;
        }
        if delay >= horizon as u64 {
            self.stats.chunks_rejected += 1;
            self.stats.stale_steps_dropped += horizon as u64;
            return PushStatus::RejectedExpired;
        }
        let end = k_obs + horizon as u64;
        let old_left = self
            .plan
            .map_or(0, |p| p.end.saturating_sub(self.next_step));
        let overlap = old_left.min(end - self.next_step);
        let mixed = match blend {
            BlendPolicy::Replace => 0,
            BlendPolicy::Crossfade { steps } => overlap.min(steps as u64),
            BlendPolicy::WeightedAverage { .. } => overlap,
        };
        self.plan = Some(ModelPlan {
            id,
            end,
            pure_from: self.next_step + mixed,
        });
        self.min_k_obs = k_obs;
        self.primed = true;
        self.stats.chunks_accepted += 1;
        self.stats.stale_steps_dropped += delay;
        PushStatus::Accepted
    }

    /// Consume steps up to `last`, one at a time; returns the executed steps.
    fn consume_through(&mut self, last: u64) -> Vec<(u64, ModelPlan)> {
        let mut executed = Vec::new();
        while self.next_step <= last {
            let step = self.next_step;
            match self.covers(step) {
                Some(p) => {
                    executed.push((step, p));
                    self.gap = 0;
                    self.stats.steps_executed += 1;
                }
                None if self.primed => {
                    self.gap += 1;
                    self.stats.underruns += 1;
                    self.stats.max_gap = self.stats.max_gap.max(self.gap);
                }
                None => self.stats.idle_steps += 1,
            }
            self.next_step += 1;
            self.stats.steps_consumed += 1;
        }
        executed
    }

    fn flush(&mut self) {
        let dropped = self
            .plan
            .map_or(0, |p| p.end.saturating_sub(self.next_step));
        self.stats.flushed_steps += dropped;
        self.plan = None;
        self.min_k_obs = self.next_step;
        self.primed = false;
        self.gap = 0;
    }
}

/// Check the action the queue executed at `step`, which the model says came from plan `p`.
/// Old and new plans agree on dim 0 (every chunk says "step s" for step s), so dim 0 must be the
/// step whatever the blend; dim 1 names the chunk and must be the newest one once past the blend.
fn check_executed(action: &[f32], step: u64, p: ModelPlan) -> Result<(), TestCaseError> {
    prop_assert!(
        (action[0] - step as f32).abs() <= 1e-3 * (1.0 + step as f32),
        "step {step} executed the action meant for step {}",
        action[0]
    );
    if step >= p.pure_from {
        prop_assert_eq!(action[1], p.id, "step {} is not the newest chunk's", step);
    } else {
        prop_assert!(
            action[1] > 0.0 && action[1] <= p.id + 1e-3,
            "blend outside [old, new]"
        );
    }
    Ok(())
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 512, ..ProptestConfig::default() })]

    /// Random arrival times, lags and horizons, random consumption by pop and by sample:
    /// the queue agrees with the step-by-step model on every executed action and every counter.
    #[test]
    fn executes_every_step_once_in_order_with_the_newest_chunk(
        blend in blend(),
        ops in proptest::collection::vec(op(), 1..120),
    ) {
        let config = QueueConfig { blend, ..QueueConfig::default() };
        let hold = [-1.0f32, 0.0];
        let mut q = ChunkQueue::new(&hold, config).unwrap();
        let mut model = Model { hold: hold.to_vec(), ..Model::default() };
        let mut t = -1.0f64;
        let mut next_id = 1.0f32;
        let mut last_executed: Option<u64> = None;
        let mut pop_out = PopOutput::default();
        let mut sample_out = SampleOutput::default();

        for op in ops {
            match op {
                Op::Push { lag, horizon } => {
                    let k_obs = q.next_step().saturating_sub(lag);
                    let actions = stamped(k_obs, horizon, next_id);
                    let outcome = q.push(Chunk { k_obs, horizon, actions: &actions }).unwrap();
                    let expected = model.accept(k_obs, horizon, next_id, blend);
                    prop_assert_eq!(outcome.status, expected);
                    prop_assert_eq!(outcome.delay_steps, q.next_step() - k_obs);
                    if expected == PushStatus::Accepted {
                        prop_assert_eq!(
                            outcome.applied_steps as u64,
                            k_obs + horizon as u64 - q.next_step()
                        );
                    }
                    next_id += 1.0;
                }
                Op::Pop => {
                    let step = q.next_step();
                    q.pop(&mut pop_out);
                    prop_assert_eq!(pop_out.step, step);
                    let executed = model.consume_through(step);
                    match executed.as_slice() {
                        [(s, p)] => {
                            prop_assert_eq!(pop_out.status, PopStatus::Executed);
                            check_executed(&pop_out.action, *s, *p)?;
                            prop_assert!(last_executed.is_none_or(|l| *s > l), "went back");
                            last_executed = Some(*s);
                            model.hold = pop_out.action.clone();
                        }
                        [] => prop_assert_eq!(&pop_out.action, &model.hold, "hold changed"),
                        _ => unreachable!(),
                    }
                    t = t.max(step as f64);
                }
                Op::Sample { dt } => {
                    t += dt;
                    let before = q.next_step();
                    q.sample(t, &mut sample_out);
                    let executed = if t >= 0.0 {
                        model.consume_through(t.floor() as u64)
                    } else {
                        Vec::new()
                    };
                    prop_assert_eq!(sample_out.next_step, model.next_step);
                    prop_assert_eq!(sample_out.consumed, model.next_step - before);
                    if let Some(&(s, p)) = executed.last() {
                        // The hold is the action of the last step executed by this call.
                        check_executed(q.hold_target(), s, p)?;
                        prop_assert!(last_executed.is_none_or(|l| s > l), "went back");
                        last_executed = Some(s);
                        model.hold = q.hold_target().to_vec();
                    }
                    prop_assert_eq!(q.hold_target(), model.hold.as_slice());
                    // Linear target: from the hold toward the next planned action.
                    let frac = (t - (q.next_step() as f64 - 1.0)) as f32;
                    match model.covers(q.next_step()) {
                        Some(_) if frac >= 0.0 => {
                            prop_assert_eq!(sample_out.status, SampleStatus::Tracking);
                            let next = q.leftover().actions[0];
                            let want = model.hold[0] + (next - model.hold[0]) * frac;
                            prop_assert!((sample_out.target[0] - want).abs() <= 1e-3 * (1.0 + want.abs()));
                        }
                        _ => prop_assert_eq!(&sample_out.target, &model.hold),
                    }
                }
                Op::Flush => {
                    q.flush();
                    model.flush();
                }
            }
            prop_assert_eq!(q.stats(), model.stats);
            prop_assert_eq!(q.next_step(), model.next_step);
            let buffered = model.plan.map_or(0, |p| p.end.saturating_sub(model.next_step));
            prop_assert_eq!(q.buffered_steps() as u64, buffered);
        }
    }

    /// Blending never invents values: every planned action lies between the old plan and the new
    /// chunk, per dimension.
    #[test]
    fn blends_are_convex(
        blend in blend(),
        old in proptest::collection::vec(-100.0f32..100.0, 1..40),
        new in proptest::collection::vec(-100.0f32..100.0, 1..40),
    ) {
        let mut q = ChunkQueue::new(&[0.0], QueueConfig { blend, ..QueueConfig::default() }).unwrap();
        q.push(Chunk { k_obs: 0, horizon: old.len(), actions: &old }).unwrap();
        q.push(Chunk { k_obs: 0, horizon: new.len(), actions: &new }).unwrap();
        let plan = q.leftover().actions;
        prop_assert_eq!(plan.len(), new.len());
        for (j, &a) in plan.iter().enumerate() {
            let (lo, hi) = match old.get(j) {
                Some(&o) => (o.min(new[j]), o.max(new[j])),
                None => (new[j], new[j]),
            };
            prop_assert!(a >= lo - 1e-4 && a <= hi + 1e-4, "step {}: {} outside [{}, {}]", j, a, lo, hi);
        }
    }
}
