//! The 200 Hz command set in one call: 0x151 (CAN command, MOVE J) + 0x155-0x157 (+ 0x159).
//!
//! This is the path the control tick takes, so it does no allocation: it fills a fixed array.
//! Everything is validated before any byte is written, so an error leaves no half-built set.

use super::codes::{GripperEnable, MitMode};
use super::commands::{GripperCtrl, JointPair, ModeCtrl};
use super::error::Result;
use super::frame::{Frame, RawFrame};
use super::protocol::Protocol;

/// The gripper part of a command set.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct GripperTarget {
    /// Finger opening, m (0-0.1; see [`GripperCtrl`]).
    pub stroke_m: f64,
    /// 0-5 N·m.
    pub effort_nm: f64,
    pub enable: GripperEnable,
}

/// One tick's joint command.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct JointCommand {
    pub q_rad: [f64; 6],
    /// 0x151 B2, 0-100.
    pub speed_percent: u8,
    /// 0x151 B3 = 0xAD with MOVE J: the firmware's "high-follow" mode (no smoothing or planning).
    pub high_follow: bool,
    pub gripper: Option<GripperTarget>,
}

/// Up to five frames, in send order.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct CommandFrames {
    frames: [RawFrame; 5],
    len: usize,
}

impl CommandFrames {
    pub fn as_slice(&self) -> &[RawFrame] {
        &self.frames[..self.len]
    }
}

/// Encode a joint command set: 4 frames, or 5 with a gripper target.
pub fn encode_joint_command(cmd: &JointCommand, protocol: Protocol) -> Result<CommandFrames> {
    let mit = if cmd.high_follow {
        MitMode::Mit
    } else {
        MitMode::PositionVelocity
    };
    let empty = RawFrame::new(0, [0; 8]);
    let mut out = CommandFrames {
        frames: [empty; 5],
        len: 4,
    };
    out.frames[0] =
        Frame::ModeCtrl(ModeCtrl::can_move_j(cmd.speed_percent, mit)).encode(protocol)?;
    for pair in 0..3u8 {
        let q = [
            cmd.q_rad[2 * pair as usize],
            cmd.q_rad[2 * pair as usize + 1],
        ];
        out.frames[1 + pair as usize] =
            Frame::JointTarget(JointPair { pair, q_rad: q }).encode(protocol)?;
    }
    if let Some(g) = cmd.gripper {
        out.frames[4] = Frame::GripperCtrl(GripperCtrl {
            stroke_m: g.stroke_m,
            effort_nm: g.effort_nm,
            enable: g.enable,
            set_zero: false,
        })
        .encode(protocol)?;
        out.len = 5;
    }
    Ok(out)
}
