//! The enumerated byte fields of the protocol. Each enum knows its wire code and a stable
//! snake_case name (the name is what Python sees in a frame's `fields`).
//!
//! Decoding a code outside the documented set is [`CodecError::InvalidEnum`]; it is not silently
//! mapped to a catch-all, so an unexpected firmware value is visible.

use super::error::{CodecError, Result};

/// Implemented by every wire enum; lets the field layer convert names and codes generically.
pub trait WireEnum: Sized + Copy + 'static {
    /// All variants, in code order.
    const ALL: &'static [Self];
    /// The byte on the wire.
    fn code(self) -> u8;
    /// The snake_case name.
    fn name(self) -> &'static str;

    fn from_code(code: u8) -> Option<Self> {
        Self::ALL.iter().copied().find(|v| v.code() == code)
    }
    fn from_name(name: &str) -> Option<Self> {
        Self::ALL.iter().copied().find(|v| v.name() == name)
    }
    /// "a, b, c": the accepted names, for error messages.
    fn names() -> String {
        Self::ALL
            .iter()
            .map(|v| v.name())
            .collect::<Vec<_>>()
            .join(", ")
    }
    /// Decode a received byte, or say which field of which frame was impossible.
    fn decode(id: u32, field: &'static str, code: u8) -> Result<Self> {
        Self::from_code(code).ok_or(CodecError::InvalidEnum {
            id,
            field,
            value: code,
        })
    }
}

macro_rules! wire_enum {
    ($(#[$meta:meta])* $name:ident { $($(#[$vmeta:meta])* $variant:ident = $code:literal => $label:literal,)+ }) => {
        $(#[$meta])*
        #[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
        pub enum $name {
            $($(#[$vmeta])* $variant,)+
        }
        impl WireEnum for $name {
            const ALL: &'static [Self] = &[$($name::$variant,)+];
            fn code(self) -> u8 {
                match self { $($name::$variant => $code,)+ }
            }
            fn name(self) -> &'static str {
                match self { $($name::$variant => $label,)+ }
            }
        }
    };
}

wire_enum! {
    /// 0x150 B0.
    EStop {
        NoOp = 0x00 => "none",
        /// Quick e-stop: the arm descends slowly, damped.
        QuickStop = 0x01 => "quick_stop",
        /// Resume/reset: clears errors, and the arm **drops immediately** (unpowered).
        Resume = 0x02 => "resume",
    }
}

wire_enum! {
    /// 0x150 B1 (offline trajectory control).
    TrajectoryCtrl {
        Off = 0 => "off",
        Pause = 1 => "pause",
        Continue = 2 => "continue",
        ClearCurrent = 3 => "clear_current",
        ClearAll = 4 => "clear_all",
        GetCurrent = 5 => "get_current",
        Terminate = 6 => "terminate",
        Transfer = 7 => "transfer",
        EndTransfer = 8 => "end_transfer",
    }
}

wire_enum! {
    /// 0x150 B2 (drag teaching).
    DragTeach {
        Off = 0 => "off",
        StartRecord = 1 => "start_record",
        EndRecord = 2 => "end_record",
        Replay = 3 => "replay",
        Pause = 4 => "pause",
        Continue = 5 => "continue",
        Terminate = 6 => "terminate",
        GoToStart = 7 => "go_to_start",
    }
}

wire_enum! {
    /// 0x151 B0: the control source the host asks for.
    CtrlMode {
        Standby = 0 => "standby",
        CanCommand = 1 => "can_command",
        Ethernet = 3 => "ethernet",
        Wifi = 4 => "wifi",
        OfflineTrajectory = 7 => "offline_trajectory",
    }
}

wire_enum! {
    /// 0x2A1 B0: the control source the arm reports (a superset of [`CtrlMode`]).
    FeedbackCtrlMode {
        Standby = 0 => "standby",
        CanCommand = 1 => "can_command",
        Teach = 2 => "teach",
        Ethernet = 3 => "ethernet",
        Wifi = 4 => "wifi",
        Remote = 5 => "remote",
        LinkageTeach = 6 => "linkage_teach",
        OfflineTrajectory = 7 => "offline_trajectory",
    }
}

wire_enum! {
    /// 0x151 B3.
    MitMode {
        /// Ordinary position/velocity control.
        PositionVelocity = 0x00 => "position_velocity",
        /// MIT pass-through, or "high-follow" when combined with MOVE J.
        Mit = 0xAD => "mit",
        Invalid = 0xFF => "invalid",
    }
}

wire_enum! {
    /// 0x2A1 B1: the arm's status.
    ArmStatusCode {
        Normal = 0x00 => "normal",
        EmergencyStop = 0x01 => "emergency_stop",
        NoIkSolution = 0x02 => "no_ik_solution",
        Singularity = 0x03 => "singularity",
        TargetOverLimit = 0x04 => "target_over_limit",
        JointCommError = 0x05 => "joint_comm_error",
        BrakeNotReleased = 0x06 => "brake_not_released",
        Collision = 0x07 => "collision",
        DragOverSpeed = 0x08 => "drag_over_speed",
        JointStatusError = 0x09 => "joint_status_error",
        Other = 0x0A => "other",
        TeachRecording = 0x0B => "teach_recording",
        TeachExecuting = 0x0C => "teach_executing",
        TeachPaused = 0x0D => "teach_paused",
        ControllerOverTemp = 0x0E => "controller_over_temp",
        BrakeResistorOverTemp = 0x0F => "brake_resistor_over_temp",
    }
}

wire_enum! {
    /// 0x158 B0: which MOVE C point the preceding end pose is.
    MoveCPoint {
        Start = 1 => "start",
        Middle = 2 => "middle",
        End = 3 => "end",
    }
}

wire_enum! {
    /// 0x159 B6.
    GripperEnable {
        Disable = 0 => "disable",
        Enable = 1 => "enable",
        DisableClearErrors = 2 => "disable_clear_errors",
        EnableClearErrors = 3 => "enable_clear_errors",
    }
}

wire_enum! {
    /// 0x191 B0-B2 encoded as one choice (the SDK's `mode` 0, 1, 2); the byte patterns are
    /// `01 00 00`, `01 01 01`, `01 00 01`. The code here is the SDK's mode number.
    LeaderHome {
        RestoreLeaderFollower = 0 => "restore_leader_follower",
        LeaderHome = 1 => "leader_home",
        BothHome = 2 => "both_home",
    }
}

wire_enum! {
    /// 0x470 B0.
    LinkRole {
        /// "Teach input arm" (the leader).
        Leader = 0xFA => "leader",
        /// "Motion output arm" (the follower, factory default).
        Follower = 0xFC => "follower",
    }
}

wire_enum! {
    /// 0x470 B1-B3: CAN-ID offset of the feedback/control/linkage frames.
    IdOffset {
        Base = 0x00 => "base",
        Plus10 = 0x10 => "plus_0x10",
        Plus20 = 0x20 => "plus_0x20",
    }
}

wire_enum! {
    /// 0x471 B1.
    EnableAction {
        /// The joints fall: only from rest.
        Disable = 0x01 => "disable",
        Enable = 0x02 => "enable",
    }
}

wire_enum! {
    /// 0x472 B1: which limits to read back.
    LimitQueryKind {
        /// Reply 0x473: angle limits and max speed.
        AngleAndSpeed = 0x01 => "angle_and_speed",
        /// Reply 0x47C: max acceleration.
        Acceleration = 0x02 => "acceleration",
    }
}

wire_enum! {
    /// 0x477 B0.
    ParamQuery {
        None = 0 => "none",
        /// Reply 0x478.
        EndVelAcc = 1 => "end_vel_acc",
        /// Reply 0x47B.
        CrashLevels = 2 => "crash_levels",
        TrajectoryIndex = 3 => "trajectory_index",
        /// Reply 0x47E (fw >= 1.5-2).
        GripperPendant = 4 => "gripper_pendant",
    }
}

wire_enum! {
    /// 0x477 B1: reset parameters to factory defaults.
    ParamReset {
        None = 0 => "none",
        EndVelAcc = 1 => "end_vel_acc",
        AllJointLimits = 2 => "all_joint_limits",
    }
}

wire_enum! {
    /// 0x477 B2: periodic 0x481-0x486 feedback. The vendor docstrings disagree on which of 1
    /// and 2 means "on", so the codes keep neutral names; the bridge never touches this.
    Periodic48x {
        NoChange = 0 => "no_change",
        Code1 = 1 => "code_1",
        Code2 = 2 => "code_2",
    }
}

wire_enum! {
    /// 0x477 B4: end payload. 3 ("invalid", the SDK default) means "do not set".
    EndPayload {
        Empty = 0 => "empty",
        Half = 1 => "half",
        Full = 2 => "full",
        NotSet = 3 => "not_set",
    }
}

/// A flag byte that is `0x00` (no) or `0xAE` (yes), as in 0x159 B7, 0x475 B1/B2/B5, 0x477 B3.
pub const AE: u8 = 0xAE;

/// Decode a 0x00/0xAE flag byte.
pub fn ae_flag(id: u32, field: &'static str, byte: u8) -> Result<bool> {
    match byte {
        0x00 => Ok(false),
        AE => Ok(true),
        other => Err(CodecError::InvalidEnum {
            id,
            field,
            value: other,
        }),
    }
}

/// Encode a 0x00/0xAE flag byte.
pub fn ae_byte(flag: bool) -> u8 {
    if flag {
        AE
    } else {
        0
    }
}

/// Decode a 0/1 byte.
pub fn bool01(id: u32, field: &'static str, byte: u8) -> Result<bool> {
    match byte {
        0 => Ok(false),
        1 => Ok(true),
        other => Err(CodecError::InvalidEnum {
            id,
            field,
            value: other,
        }),
    }
}
