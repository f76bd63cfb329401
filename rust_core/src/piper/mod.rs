//! AgileX PiPER CAN codec and arm-state aggregator.
//!
//! Classic CAN 2.0 at 1 Mbit/s, standard IDs, DLC 8, big-endian two's-complement fields. The
//! API speaks SI units (rad, m, N·m, A, V, °C, rad/s, rad/s²); conversion and rounding rules are
//! in [`units`] (round half away from zero, angles with 180000/π exactly).
//!
//! - [`Frame`] is every message the runtime sends or receives, in both directions (the
//!   firmware emulator decodes commands and encodes feedback). [`Frame::encode`] gives a
//!   [`RawFrame`]; [`decode`] gives [`Decoded::Frame`] or [`Decoded::NotOurs`] for legitimate
//!   traffic we do not decode. Malformed frames of known IDs and out-of-range values are
//!   [`CodecError`]s, never panics and never wrapped integers.
//! - [`encode_joint_command`] builds the 200 Hz command set (0x151 + 0x155-0x157 + 0x159).
//! - [`Protocol`] (V2/V3) comes from a parsed [`FirmwareVersion`] via
//!   [`Protocol::from_firmware`]; it selects the MIT layout ([`mit`]) and the MOVE M code.
//! - [`ArmStateAggregator`] turns the feedback stream into an [`ArmState`] with per-field ages.
//!
//! ## Where the sources disagree, and what we chose
//!
//! | question | choice | why |
//! |---|---|---|
//! | 0x251 position scale ("rad" vs 0.001 rad) | 0.001 rad | an int32 in whole radians is useless; pyAgxArm scales 1e-3 ([`DriverHighSpeed`]) |
//! | 0x251 current u16 vs int16 | int16 | both SDKs' code; currents have a sign ([`DriverHighSpeed`]) |
//! | 0x473 max speed 0.001 vs 0.01 rad/s | 0.001 rad/s | same as the 0x474 setter, so read-back = written ([`MotorLimits`]) |
//! | 0x47C max acc 0.001 vs 0.01 rad/s² | 0.01 rad/s² | same as the 0x475 setter ([`MotorAccLimit`]) |
//! | 0x471 B0 = 7: all joints or gripper | all six joints | what `EnablePiper` does and waits for ([`MotorEnable`]) |
//! | gripper stroke vs finger travel | stroke = finger opening | the SDK's 0-70 mm; one URDF finger = stroke/2 ([`GripperCtrl`]) |
//! | MIT torque ±8 (code) vs ±18 (docstring) on V2 | ±8, 8 bit | the SDK's code is what firmware was tested against ([`mit`]) |
//! | MIT rounding | truncation (the SDK's `int()`) | byte-identical output; decode returns the step centre |
//! | 0x4AF: query or reply? | `01 00 00 00 00 00 00 00` is the query | text never starts with 0x01 + seven NULs ([`decode`]) |
//!
//! ## Out-of-range readings, per frame
//!
//! A frame can carry values our encoder refuses (0x474 has room for a 65 rad/s max speed, the
//! setter's range is 0-3). What [`decode`] does with one depends on who sends the frame:
//!
//! | frames | sent by | an out-of-range value is | why |
//! |---|---|---|---|
//! | host configuration writes: 0x474 max speed (0-3 rad/s), 0x475 acceleration (0-5 rad/s²), 0x479 end velocity/acceleration (at most 32.766), 0x47D gain (100-200 %), max stroke (0/70/100 mm), friction (1-10) | the host only | an error ([`CodecError::ReadOutOfRange`], or `InvalidEnum` for the max stroke) | decoding one is playing the firmware (the emulator): it must not take a setting we would never send, nor answer it with a reply that no encoder can write. The bridge's receive filters drop these IDs, and where one gets through its drain counts it and goes on |
//! | 0x159 gripper command | the host, and a leader arm on a shared bus | fine: read as it comes (a 6 N·m effort) | a real arm's frame must not become a decode error |
//! | configuration replies: 0x473, 0x47C, 0x47E | the arm | fine: read as it comes, any value the bytes hold; their encoders (the emulator's) take the same range | a real arm's reply never faults the bridge's drain. Configure compares each reply with what it wrote, so a reply out of range (52.8 rad/s after writing 3) refuses the arm there (`FirmwareLimitsMismatchError`) |
//! | feedback: 0x2A2-0x2A8, 0x251-0x256, 0x261-0x266 | the arm | fine: every field takes its whole wire range, both ways | no encoder limit is narrower than the field |
//!
//! Enumerated fields are different: a code the protocol does not define (0x2A1 arm status
//! 0x10, 0x47B crash level 9) is `InvalidEnum` in every frame, a malformed frame that the
//! aggregator counts and the bridge's drain skips.

pub mod body;
pub mod codes;
pub mod commands;
pub mod error;
pub mod feedback;
pub mod fields;
pub mod firmware;
pub mod frame;
pub mod joint_command;
pub mod mit;
pub mod protocol;
pub mod state;
pub mod units;

#[cfg(test)]
mod tests_props;
#[cfg(test)]
mod tests_vectors;

pub use codes::*;
pub use commands::*;
pub use error::{CodecError, Result};
pub use feedback::*;
pub use fields::{Fields, Value};
pub use firmware::{FirmwareAssembler, FirmwareParseError, FirmwareVersion};
pub use frame::{decode, ids, is_ours, Decoded, Frame, RawFrame, FIRMWARE_QUERY};
pub use joint_command::{encode_joint_command, CommandFrames, GripperTarget, JointCommand};
pub use mit::MitCommand;
pub use protocol::{Mounting, MoveMode, Protocol};
pub use state::{Aged, ArmState, ArmStateAggregator, FeedCounters, FeedOutcome};
