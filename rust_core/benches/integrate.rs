//! `cargo bench --bench integrate`: one steered Euler step and a whole 10-step loop, in Rust
//! alone (the Python-side comparison with numpy and torch is `cueflow bench integrate`).

use criterion::{criterion_group, criterion_main, Criterion};
use cueflow_core::integrate::{
    euler_step, integrate, ChunkShape, FieldOutput, LoopOptions, Modulation, Steering,
};
use std::hint::black_box;

const SHAPES: [ChunkShape; 2] = [
    ChunkShape {
        batch: 1,
        horizon: 50,
        dim: 32,
    },
    ChunkShape {
        batch: 1,
        horizon: 16,
        dim: 7,
    },
];

fn values(n: usize, seed: u32) -> Vec<f32> {
    // A small deterministic sequence in [-1, 1): the bench needs data, not randomness.
    (0..n as u32)
        .map(|i| ((i.wrapping_mul(2_654_435_761) ^ seed) % 2000) as f32 / 1000.0 - 1.0)
        .collect()
}

fn bench(c: &mut Criterion) {
    for shape in SHAPES {
        let label = format!("({},{},{})", shape.batch, shape.horizon, shape.dim);
        let v = values(shape.len(), 1);
        let gamma = values(shape.batch * shape.dim, 2);
        let beta = values(shape.batch * shape.dim, 3);
        let steering = Steering {
            gamma: Modulation::PerDim(&gamma),
            beta: Modulation::PerDim(&beta),
            mask: None,
            strength: None,
            step_weight: 1.0,
        };
        let mut a = values(shape.len(), 4);
        c.bench_function(&format!("step {label}"), |bench| {
            bench.iter(|| {
                euler_step(
                    black_box(&mut a),
                    black_box(&v),
                    Some(&steering),
                    -0.1,
                    shape,
                )
                .unwrap();
            })
        });
        c.bench_function(&format!("10-step loop {label}"), |bench| {
            bench.iter(|| {
                let mut a = values(shape.len(), 4);
                integrate(&mut a, shape, 10, LoopOptions::default(), |_, _, _| {
                    FieldOutput {
                        velocity: v.clone(),
                        modulation: Some((gamma.clone(), beta.clone())),
                        per_position: false,
                    }
                })
                .unwrap();
                black_box(a)
            })
        });
    }
}

criterion_group!(benches, bench);
criterion_main!(benches);
