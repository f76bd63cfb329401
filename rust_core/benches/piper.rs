//! PiPER codec hot paths: the 200 Hz command set, decoding feedback, and the aggregator.
//!
//! Run: `cargo bench -p cueflow_core --bench piper`.

use criterion::{criterion_group, criterion_main, Criterion};
use cueflow_core::piper::{
    decode, encode_joint_command, ArmStateAggregator, GripperEnable, GripperTarget, JointCommand,
    Protocol,
};
use std::hint::black_box;

fn command_set(c: &mut Criterion) {
    let cmd = JointCommand {
        q_rad: [0.2, 0.5, -0.6, 0.3, -0.4, 0.5],
        speed_percent: 100,
        high_follow: false,
        gripper: Some(GripperTarget {
            stroke_m: 0.05,
            effort_nm: 1.0,
            enable: GripperEnable::Enable,
        }),
    };
    c.bench_function("piper/encode_joint_command (5 frames)", |b| {
        b.iter(|| encode_joint_command(black_box(&cmd), Protocol::V2))
    });
}

/// One 5 ms period of feedback at the rates of ref §4: 0x2A1-0x2A8 and 0x251-0x256 (14 frames).
fn feedback_period() -> Vec<(u32, [u8; 8])> {
    let mut frames = vec![(0x2A1, [1, 0, 1, 0, 0, 0, 2, 1])];
    for id in 0x2A2..=0x2A7 {
        frames.push((id, [0xFF, 0xFF, 0x8A, 0xD0, 0x00, 0x01, 0x5F, 0x90]));
    }
    frames.push((0x2A8, [0, 0, 0xC3, 0x50, 0x03, 0xE8, 0x40, 0]));
    for id in 0x251..=0x256 {
        frames.push((id, [0xFB, 0x2E, 0x01, 0xF4, 0xFF, 0xFF, 0xF9, 0x2F]));
    }
    frames
}

fn feedback(c: &mut Criterion) {
    let frames = feedback_period();
    c.bench_function("piper/decode one feedback period (14 frames)", |b| {
        b.iter(|| {
            for (id, data) in &frames {
                let _ = black_box(decode(*id, black_box(data), Protocol::V2));
            }
        })
    });
    let mut agg = ArmStateAggregator::new(Protocol::V2);
    c.bench_function("piper/aggregator feed one period (14 frames)", |b| {
        let mut t = 0.0;
        b.iter(|| {
            t += 0.005;
            for (id, data) in &frames {
                let _ = agg.feed(*id, data, t);
            }
        })
    });
    c.bench_function("piper/aggregator state snapshot", |b| {
        b.iter(|| black_box(agg.state(black_box(1.0))))
    });
}

criterion_group!(benches, command_set, feedback);
criterion_main!(benches);
