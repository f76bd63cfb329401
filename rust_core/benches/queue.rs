//! `cargo bench --bench queue`: the action-chunk queue's per-call costs in Rust alone (the
//! Python-side figures, GIL release and locking included, are `python -m cueflow_rt.bench.queue`).
//!
//! Sizes: horizon 50 (pi0/pi0.5's chunk) and 16, action dim 7 (6 joints + gripper) and 32
//! (openpi's padded action dim).

use criterion::{criterion_group, criterion_main, Criterion};
use cueflow_core::queue::{BlendPolicy, Chunk, ChunkQueue, PopOutput, QueueConfig, SampleOutput};
use std::hint::black_box;

const SIZES: [(usize, usize); 3] = [(50, 7), (50, 32), (16, 7)];
/// Control ticks per action step: 200 Hz tick, 15 Hz actions.
const TICK: f64 = 15.0 / 200.0;

fn actions(horizon: usize, dim: usize) -> Vec<f32> {
    (0..horizon * dim).map(|i| (i % 97) as f32 * 0.01).collect()
}

fn queue(dim: usize, blend: BlendPolicy) -> ChunkQueue {
    let config = QueueConfig {
        blend,
        ..QueueConfig::default()
    };
    ChunkQueue::new(&vec![0.0; dim], config).unwrap()
}

fn bench(c: &mut Criterion) {
    for (horizon, dim) in SIZES {
        let label = format!("H={horizon} D={dim}");
        let chunk = actions(horizon, dim);
        for (name, blend) in [
            ("replace", BlendPolicy::Replace),
            ("crossfade 5", BlendPolicy::Crossfade { steps: 5 }),
            (
                "weighted",
                BlendPolicy::WeightedAverage {
                    old_weight: 0.3,
                    new_weight: 0.7,
                },
            ),
        ] {
            // Every push lands on a full overlap: the most work a merge can do.
            let mut q = queue(dim, blend);
            c.bench_function(&format!("push {name} {label}"), |b| {
                b.iter(|| {
                    let k_obs = q.next_step();
                    black_box(
                        q.push(Chunk {
                            k_obs,
                            horizon,
                            actions: black_box(&chunk),
                        })
                        .unwrap(),
                    )
                })
            });
        }

        // The 200 Hz tick: linear interpolation toward a planned action, refilled when low.
        let mut q = queue(dim, BlendPolicy::Replace);
        let mut out = SampleOutput::default();
        let mut t = 0.0;
        c.bench_function(&format!("sample (tracking) {label}"), |b| {
            b.iter(|| {
                if q.buffered_steps() < 2 {
                    let k_obs = q.next_step();
                    q.push(Chunk {
                        k_obs,
                        horizon,
                        actions: &chunk,
                    })
                    .unwrap();
                }
                t += TICK;
                q.sample(black_box(t), &mut out);
                black_box(&out);
            })
        });

        let mut q = queue(dim, BlendPolicy::Replace);
        let mut out = PopOutput::default();
        c.bench_function(&format!("pop {label}"), |b| {
            b.iter(|| {
                if q.buffered_steps() == 0 {
                    let k_obs = q.next_step();
                    q.push(Chunk {
                        k_obs,
                        horizon,
                        actions: &chunk,
                    })
                    .unwrap();
                }
                q.pop(&mut out);
                black_box(&out);
            })
        });
    }
}

criterion_group!(benches, bench);
criterion_main!(benches);
