//! `cueflow_core`: the pure-Rust hot path of cueflow_rt.
//!
//! Three pieces, each usable and `cargo test`-able without Python:
//! - [`integrate`]: the steered Euler step `A += dtau * (v * (1 + gamma) + beta)` and its loop driver;
//! - [`queue`]: the action-chunk queue between 15 Hz inference and the 200 Hz control tick;
//! - [`piper`]: the AgileX PiPER CAN codec and the arm-state aggregator.
//!
//! The hot path never panics on bad input: every failure is a typed error value.

pub mod integrate;
pub mod piper;
pub mod queue;
