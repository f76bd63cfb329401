//! Fuzz the PiPER decoder: any ID, any payload, either protocol. It must never panic, and
//! whatever decodes must re-encode to a frame that decodes to itself and survive the field
//! interface unchanged. The aggregator is fed the same frames.
//!
//! Run (nightly): `cargo +nightly fuzz run decode` from the repository root.
//! The same property runs on stable in `cargo test` as a 100k-case proptest
//! (`piper::tests_props::decoder_never_panics_and_is_stable`).

#![no_main]

use cueflow_core::piper::{decode, ArmStateAggregator, Decoded, Frame, Protocol};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|input: &[u8]| {
    if input.len() < 3 {
        return;
    }
    // Byte 0: protocol (bit 0) and whether to use a full 32-bit ID (bit 1).
    let protocol = if input[0] & 1 == 0 {
        Protocol::V2
    } else {
        Protocol::V3
    };
    let (id, data) = if input[0] & 2 == 0 {
        (
            u16::from_be_bytes([input[1], input[2]]) as u32 & 0x7FF,
            &input[3..],
        )
    } else if input.len() >= 5 {
        (
            u32::from_be_bytes([input[1], input[2], input[3], input[4]]),
            &input[5..],
        )
    } else {
        return;
    };
    match decode(id, data, protocol) {
        Ok(Decoded::Frame(frame)) => {
            assert_eq!(frame.id(), id);
            if let Ok(raw) = frame.encode(protocol) {
                assert_eq!(
                    decode(raw.id, raw.bytes(), protocol),
                    Ok(Decoded::Frame(frame))
                );
                let fields = frame.to_fields(protocol);
                assert_eq!(Frame::from_fields(id, &fields, protocol), Ok(frame));
            }
        }
        Ok(Decoded::NotOurs) => {}
        Err(e) => assert!(e.is_decode_error(), "{e:?}"),
    }
    let mut agg = ArmStateAggregator::new(protocol);
    let _ = agg.feed(id, data, 0.0);
    let state = agg.state(1.0);
    assert_eq!(state.counters.frames, 1);
});
