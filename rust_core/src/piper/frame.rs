//! The frame catalogue: [`Frame`] (one variant per message), [`RawFrame`] (ID + bytes),
//! [`decode`] and [`Frame::encode`].

use super::body::FrameBody;
use super::commands::*;
use super::error::{CodecError, Result};
use super::feedback::*;
use super::fields::{Fields, Value};
use super::mit::MitCommand;
use super::protocol::Protocol;

/// CAN IDs (standard 11-bit), base offsets only (see [`decode`] on 0x470 ID offsets).
pub mod ids {
    pub const MOTION_CTRL: u32 = 0x150;
    pub const MODE_CTRL: u32 = 0x151;
    pub const END_POSE_TARGET: u32 = 0x152; // ..=0x154
    pub const JOINT_TARGET: u32 = 0x155; // ..=0x157
    pub const MOVE_C_UPDATE: u32 = 0x158;
    pub const GRIPPER_CTRL: u32 = 0x159;
    pub const MIT: u32 = 0x15A; // ..=0x15F
    pub const LEADER_HOME: u32 = 0x191;
    pub const LINK_CONFIG: u32 = 0x470;
    pub const MOTOR_ENABLE: u32 = 0x471;
    pub const LIMIT_QUERY: u32 = 0x472;
    pub const MOTOR_LIMITS: u32 = 0x473;
    pub const MOTOR_LIMIT_SET: u32 = 0x474;
    pub const JOINT_CONFIG: u32 = 0x475;
    pub const SET_ACK: u32 = 0x476;
    pub const PARAM_CONFIG: u32 = 0x477;
    pub const END_VEL_ACC_SET: u32 = 0x479;
    pub const CRASH_LEVEL_SET: u32 = 0x47A;
    pub const CRASH_LEVELS: u32 = 0x47B;
    pub const MOTOR_ACC_LIMIT: u32 = 0x47C;
    pub const GRIPPER_PENDANT_SET: u32 = 0x47D;
    pub const GRIPPER_PENDANT: u32 = 0x47E;
    pub const FIRMWARE: u32 = 0x4AF;
    pub const ARM_STATUS: u32 = 0x2A1;
    pub const END_POSE: u32 = 0x2A2; // ..=0x2A4
    pub const JOINTS: u32 = 0x2A5; // ..=0x2A7
    pub const GRIPPER: u32 = 0x2A8;
    pub const DRIVER_HIGH_SPEED: u32 = 0x251; // ..=0x256
    pub const DRIVER_LOW_SPEED: u32 = 0x261; // ..=0x266
}

/// The 0x4AF query payload. A reply chunk with exactly these bytes cannot be firmware text
/// (it starts with 0x01 and has no `S-V`), so [`decode`] reads it as the query.
pub const FIRMWARE_QUERY: [u8; 8] = [1, 0, 0, 0, 0, 0, 0, 0];

/// A frame ready for the bus: 11-bit ID, DLC, data.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct RawFrame {
    pub id: u32,
    pub len: u8,
    pub data: [u8; 8],
}

impl RawFrame {
    pub fn new(id: u32, data: [u8; 8]) -> RawFrame {
        RawFrame { id, len: 8, data }
    }
    pub fn bytes(&self) -> &[u8] {
        &self.data[..(self.len as usize).min(8)]
    }
}

/// Every frame the codec knows, host → arm first, then arm → host.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Frame {
    // host -> arm
    MotionCtrl(MotionCtrl),
    ModeCtrl(ModeCtrl),
    EndPoseTarget(EndPosePart),
    JointTarget(JointPair),
    MoveCUpdate(MoveCUpdate),
    GripperCtrl(GripperCtrl),
    Mit(MitCommand),
    LeaderHome(LeaderHomeRequest),
    LinkConfig(LinkConfig),
    MotorEnable(MotorEnable),
    LimitQuery(LimitQuery),
    MotorLimitSet(MotorLimitSet),
    JointConfig(JointConfig),
    ParamConfig(ParamConfig),
    EndVelAccSet(EndVelAccSet),
    CrashLevelSet(CrashLevels),
    GripperPendantSet(GripperPendant),
    FirmwareQuery,
    // arm -> host
    ArmStatus(ArmStatus),
    EndPose(EndPosePart),
    Joints(JointPair),
    Gripper(GripperFeedback),
    DriverHighSpeed(DriverHighSpeed),
    DriverLowSpeed(DriverLowSpeed),
    MotorLimits(MotorLimits),
    SetAck(SetAck),
    CrashLevels(CrashLevels),
    MotorAccLimit(MotorAccLimit),
    GripperPendant(GripperPendant),
    FirmwareChunk(FirmwareChunk),
}

/// The result of decoding one received frame.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Decoded {
    Frame(Frame),
    /// Legitimate traffic this codec does not decode (0x478, 0x481-0x486, 0x2AA-0x2AC, offset
    /// IDs after 0x470, light/upgrade/CPV frames, extended IDs, ...): count it and move on.
    NotOurs,
}

/// Family of an ID: which frame and the index inside a multi-ID family.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Family {
    MotionCtrl,
    ModeCtrl,
    EndPoseTarget,
    JointTarget,
    MoveCUpdate,
    GripperCtrl,
    Mit,
    LeaderHome,
    LinkConfig,
    MotorEnable,
    LimitQuery,
    MotorLimitSet,
    JointConfig,
    ParamConfig,
    EndVelAccSet,
    CrashLevelSet,
    GripperPendantSet,
    Firmware,
    ArmStatus,
    EndPose,
    Joints,
    Gripper,
    DriverHighSpeed,
    DriverLowSpeed,
    MotorLimits,
    SetAck,
    CrashLevels,
    MotorAccLimit,
    GripperPendant,
}

fn family(id: u32) -> Option<(Family, u8)> {
    use Family as F;
    let f = match id {
        0x150 => (F::MotionCtrl, 0),
        0x151 => (F::ModeCtrl, 0),
        0x152..=0x154 => (F::EndPoseTarget, (id - 0x152) as u8),
        0x155..=0x157 => (F::JointTarget, (id - 0x155) as u8),
        0x158 => (F::MoveCUpdate, 0),
        0x159 => (F::GripperCtrl, 0),
        0x15A..=0x15F => (F::Mit, (id - 0x15A) as u8),
        0x191 => (F::LeaderHome, 0),
        0x470 => (F::LinkConfig, 0),
        0x471 => (F::MotorEnable, 0),
        0x472 => (F::LimitQuery, 0),
        0x473 => (F::MotorLimits, 0),
        0x474 => (F::MotorLimitSet, 0),
        0x475 => (F::JointConfig, 0),
        0x476 => (F::SetAck, 0),
        0x477 => (F::ParamConfig, 0),
        0x479 => (F::EndVelAccSet, 0),
        0x47A => (F::CrashLevelSet, 0),
        0x47B => (F::CrashLevels, 0),
        0x47C => (F::MotorAccLimit, 0),
        0x47D => (F::GripperPendantSet, 0),
        0x47E => (F::GripperPendant, 0),
        0x4AF => (F::Firmware, 0),
        0x2A1 => (F::ArmStatus, 0),
        0x2A2..=0x2A4 => (F::EndPose, (id - 0x2A2) as u8),
        0x2A5..=0x2A7 => (F::Joints, (id - 0x2A5) as u8),
        0x2A8 => (F::Gripper, 0),
        0x251..=0x256 => (F::DriverHighSpeed, (id - 0x251) as u8),
        0x261..=0x266 => (F::DriverLowSpeed, (id - 0x261) as u8),
        _ => return None,
    };
    Some(f)
}

/// True for the IDs [`decode`] decodes (everything else is [`Decoded::NotOurs`]).
pub fn is_ours(id: u32) -> bool {
    family(id).is_some()
}

/// Decode one received frame.
///
/// `data` is the frame's payload (its length is the DLC). Every known ID needs DLC 8 except
/// 0x4AF firmware text (1-8). The SDK does not check the DLC; we do, because a short frame read
/// as if zero-padded would report made-up values. IDs moved by a 0x470 offset (0x2B1.., 0x160..)
/// are not ours: the bridge refuses an arm configured that way.
pub fn decode(id: u32, data: &[u8], protocol: Protocol) -> Result<Decoded> {
    let Some((fam, index)) = family(id) else {
        return Ok(Decoded::NotOurs);
    };
    if fam == Family::Firmware {
        if data.is_empty() || data.len() > 8 {
            return Err(CodecError::WrongLength {
                id,
                min: 1,
                max: 8,
                got: data.len(),
            });
        }
        if data == FIRMWARE_QUERY {
            return Ok(Decoded::Frame(Frame::FirmwareQuery));
        }
        return FirmwareChunk::new(data).map(|c| Decoded::Frame(Frame::FirmwareChunk(c)));
    }
    let d: &[u8; 8] = data.try_into().map_err(|_| CodecError::WrongLength {
        id,
        min: 8,
        max: 8,
        got: data.len(),
    })?;
    let p = protocol;
    use Family as F;
    let frame = match fam {
        F::MotionCtrl => Frame::MotionCtrl(FrameBody::read(id, index, d, p)?),
        F::ModeCtrl => Frame::ModeCtrl(FrameBody::read(id, index, d, p)?),
        F::EndPoseTarget => Frame::EndPoseTarget(FrameBody::read(id, index, d, p)?),
        F::JointTarget => Frame::JointTarget(FrameBody::read(id, index, d, p)?),
        F::MoveCUpdate => Frame::MoveCUpdate(FrameBody::read(id, index, d, p)?),
        F::GripperCtrl => Frame::GripperCtrl(FrameBody::read(id, index, d, p)?),
        F::Mit => Frame::Mit(FrameBody::read(id, index, d, p)?),
        F::LeaderHome => Frame::LeaderHome(FrameBody::read(id, index, d, p)?),
        F::LinkConfig => Frame::LinkConfig(FrameBody::read(id, index, d, p)?),
        F::MotorEnable => Frame::MotorEnable(FrameBody::read(id, index, d, p)?),
        F::LimitQuery => Frame::LimitQuery(FrameBody::read(id, index, d, p)?),
        F::MotorLimitSet => Frame::MotorLimitSet(FrameBody::read(id, index, d, p)?),
        F::JointConfig => Frame::JointConfig(FrameBody::read(id, index, d, p)?),
        F::ParamConfig => Frame::ParamConfig(FrameBody::read(id, index, d, p)?),
        F::EndVelAccSet => Frame::EndVelAccSet(FrameBody::read(id, index, d, p)?),
        F::CrashLevelSet => Frame::CrashLevelSet(FrameBody::read(id, index, d, p)?),
        F::GripperPendantSet => Frame::GripperPendantSet(FrameBody::read(id, index, d, p)?),
        F::ArmStatus => Frame::ArmStatus(FrameBody::read(id, index, d, p)?),
        F::EndPose => Frame::EndPose(FrameBody::read(id, index, d, p)?),
        F::Joints => Frame::Joints(FrameBody::read(id, index, d, p)?),
        F::Gripper => Frame::Gripper(FrameBody::read(id, index, d, p)?),
        F::DriverHighSpeed => Frame::DriverHighSpeed(FrameBody::read(id, index, d, p)?),
        F::DriverLowSpeed => Frame::DriverLowSpeed(FrameBody::read(id, index, d, p)?),
        F::MotorLimits => Frame::MotorLimits(FrameBody::read(id, index, d, p)?),
        F::SetAck => Frame::SetAck(FrameBody::read(id, index, d, p)?),
        F::CrashLevels => Frame::CrashLevels(FrameBody::read(id, index, d, p)?),
        F::MotorAccLimit => Frame::MotorAccLimit(FrameBody::read(id, index, d, p)?),
        F::GripperPendant => Frame::GripperPendant(FrameBody::read(id, index, d, p)?),
        F::Firmware => unreachable!("handled above"),
    };
    Ok(Decoded::Frame(frame))
}

/// Apply `$body` to the payload of every variant that has one.
macro_rules! with_body {
    ($frame:expr, $b:ident => $body:expr, firmware_query => $fq:expr, firmware_chunk($c:ident) => $fc:expr) => {
        match $frame {
            Frame::MotionCtrl($b) => $body,
            Frame::ModeCtrl($b) => $body,
            Frame::EndPoseTarget($b) => $body,
            Frame::JointTarget($b) => $body,
            Frame::MoveCUpdate($b) => $body,
            Frame::GripperCtrl($b) => $body,
            Frame::Mit($b) => $body,
            Frame::LeaderHome($b) => $body,
            Frame::LinkConfig($b) => $body,
            Frame::MotorEnable($b) => $body,
            Frame::LimitQuery($b) => $body,
            Frame::MotorLimitSet($b) => $body,
            Frame::JointConfig($b) => $body,
            Frame::ParamConfig($b) => $body,
            Frame::EndVelAccSet($b) => $body,
            Frame::CrashLevelSet($b) => $body,
            Frame::GripperPendantSet($b) => $body,
            Frame::ArmStatus($b) => $body,
            Frame::EndPose($b) => $body,
            Frame::Joints($b) => $body,
            Frame::Gripper($b) => $body,
            Frame::DriverHighSpeed($b) => $body,
            Frame::DriverLowSpeed($b) => $body,
            Frame::MotorLimits($b) => $body,
            Frame::SetAck($b) => $body,
            Frame::CrashLevels($b) => $body,
            Frame::MotorAccLimit($b) => $body,
            Frame::GripperPendant($b) => $body,
            Frame::FirmwareQuery => $fq,
            Frame::FirmwareChunk($c) => $fc,
        }
    };
}

impl Frame {
    /// The CAN ID this frame goes out on.
    ///
    /// For a frame built by hand with an index outside its family (pair 3, joint 0, ...) the ID
    /// is meaningless, and [`Frame::encode`] refuses it.
    pub fn id(&self) -> u32 {
        let i = |x: u8| x as u32;
        let j = |joint: u8| (joint as u32).saturating_sub(1);
        match self {
            Frame::MotionCtrl(_) => ids::MOTION_CTRL,
            Frame::ModeCtrl(_) => ids::MODE_CTRL,
            Frame::EndPoseTarget(b) => ids::END_POSE_TARGET + i(b.part),
            Frame::JointTarget(b) => ids::JOINT_TARGET + i(b.pair),
            Frame::MoveCUpdate(_) => ids::MOVE_C_UPDATE,
            Frame::GripperCtrl(_) => ids::GRIPPER_CTRL,
            Frame::Mit(b) => ids::MIT + j(b.joint),
            Frame::LeaderHome(_) => ids::LEADER_HOME,
            Frame::LinkConfig(_) => ids::LINK_CONFIG,
            Frame::MotorEnable(_) => ids::MOTOR_ENABLE,
            Frame::LimitQuery(_) => ids::LIMIT_QUERY,
            Frame::MotorLimitSet(_) => ids::MOTOR_LIMIT_SET,
            Frame::JointConfig(_) => ids::JOINT_CONFIG,
            Frame::ParamConfig(_) => ids::PARAM_CONFIG,
            Frame::EndVelAccSet(_) => ids::END_VEL_ACC_SET,
            Frame::CrashLevelSet(_) => ids::CRASH_LEVEL_SET,
            Frame::GripperPendantSet(_) => ids::GRIPPER_PENDANT_SET,
            Frame::FirmwareQuery | Frame::FirmwareChunk(_) => ids::FIRMWARE,
            Frame::ArmStatus(_) => ids::ARM_STATUS,
            Frame::EndPose(b) => ids::END_POSE + i(b.part),
            Frame::Joints(b) => ids::JOINTS + i(b.pair),
            Frame::Gripper(_) => ids::GRIPPER,
            Frame::DriverHighSpeed(b) => ids::DRIVER_HIGH_SPEED + j(b.joint),
            Frame::DriverLowSpeed(b) => ids::DRIVER_LOW_SPEED + j(b.joint),
            Frame::MotorLimits(_) => ids::MOTOR_LIMITS,
            Frame::SetAck(_) => ids::SET_ACK,
            Frame::CrashLevels(_) => ids::CRASH_LEVELS,
            Frame::MotorAccLimit(_) => ids::MOTOR_ACC_LIMIT,
            Frame::GripperPendant(_) => ids::GRIPPER_PENDANT,
        }
    }

    /// A stable snake_case name of the message kind.
    pub fn kind(&self) -> &'static str {
        match self {
            Frame::MotionCtrl(_) => "motion_ctrl",
            Frame::ModeCtrl(_) => "mode_ctrl",
            Frame::EndPoseTarget(_) => "end_pose_target",
            Frame::JointTarget(_) => "joint_target",
            Frame::MoveCUpdate(_) => "move_c_update",
            Frame::GripperCtrl(_) => "gripper_ctrl",
            Frame::Mit(_) => "mit",
            Frame::LeaderHome(_) => "leader_home",
            Frame::LinkConfig(_) => "link_config",
            Frame::MotorEnable(_) => "motor_enable",
            Frame::LimitQuery(_) => "limit_query",
            Frame::MotorLimitSet(_) => "motor_limit_set",
            Frame::JointConfig(_) => "joint_config",
            Frame::ParamConfig(_) => "param_config",
            Frame::EndVelAccSet(_) => "end_vel_acc_set",
            Frame::CrashLevelSet(_) => "crash_level_set",
            Frame::GripperPendantSet(_) => "gripper_pendant_set",
            Frame::FirmwareQuery => "firmware_query",
            Frame::ArmStatus(_) => "arm_status",
            Frame::EndPose(_) => "end_pose",
            Frame::Joints(_) => "joints",
            Frame::Gripper(_) => "gripper",
            Frame::DriverHighSpeed(_) => "driver_high_speed",
            Frame::DriverLowSpeed(_) => "driver_low_speed",
            Frame::MotorLimits(_) => "motor_limits",
            Frame::SetAck(_) => "set_ack",
            Frame::CrashLevels(_) => "crash_levels",
            Frame::MotorAccLimit(_) => "motor_acc_limit",
            Frame::GripperPendant(_) => "gripper_pendant",
            Frame::FirmwareChunk(_) => "firmware_chunk",
        }
    }

    /// True for frames the host sends (and a leader arm or the emulator may put on the bus).
    pub fn is_command(&self) -> bool {
        (0x150..=0x191).contains(&self.id())
            || matches!(
                self,
                Frame::LinkConfig(_)
                    | Frame::MotorEnable(_)
                    | Frame::LimitQuery(_)
                    | Frame::MotorLimitSet(_)
                    | Frame::JointConfig(_)
                    | Frame::ParamConfig(_)
                    | Frame::EndVelAccSet(_)
                    | Frame::CrashLevelSet(_)
                    | Frame::GripperPendantSet(_)
                    | Frame::FirmwareQuery
            )
    }

    /// The index of a multi-ID family (joint pair, pose part, joint) must name one of its IDs.
    fn check_index(&self) -> Result<()> {
        let (field, value, ok) = match self {
            Frame::EndPoseTarget(b) | Frame::EndPose(b) => ("part", b.part, b.part <= 2),
            Frame::JointTarget(b) | Frame::Joints(b) => ("pair", b.pair, b.pair <= 2),
            Frame::Mit(b) => ("joint", b.joint, (1..=6).contains(&b.joint)),
            Frame::DriverHighSpeed(b) => ("joint", b.joint, (1..=6).contains(&b.joint)),
            Frame::DriverLowSpeed(b) => ("joint", b.joint, (1..=6).contains(&b.joint)),
            _ => return Ok(()),
        };
        if ok {
            Ok(())
        } else {
            Err(CodecError::UnknownCode {
                field,
                code: value as i64,
            })
        }
    }

    /// Encode for the bus. Range and enum checks happen here; nothing is wrapped or clamped.
    pub fn encode(&self, protocol: Protocol) -> Result<RawFrame> {
        self.check_index()?;
        if let Frame::GripperPendantSet(g) = self {
            g.check_setting()?; // the reply 0x47E shares the layout and carries any byte
        }
        let mut data = [0u8; 8];
        with_body!(self,
            b => b.write(protocol, &mut data)?,
            firmware_query => data = FIRMWARE_QUERY,
            firmware_chunk(c) => {
                let c = FirmwareChunk::new(c.bytes())?; // refuses an empty hand-made chunk
                return Ok(RawFrame { id: ids::FIRMWARE, len: c.len, data: c.data });
            }
        );
        Ok(RawFrame::new(self.id(), data))
    }

    /// The frame's fields by name (the ID carries the joint/pair/part index).
    pub fn to_fields(&self, protocol: Protocol) -> Fields {
        let mut f = Fields::new();
        with_body!(self,
            b => b.to_fields(protocol, &mut f),
            firmware_query => {},
            firmware_chunk(c) => f.push("data", Value::Bytes(c.bytes().to_vec()))
        );
        f
    }

    /// Build the frame of CAN ID `id` from named fields. Unknown field names are an error;
    /// optional fields take the SDK's defaults. For 0x4AF, a `data` field makes a firmware
    /// chunk, no field the query.
    pub fn from_fields(id: u32, fields: &Fields, protocol: Protocol) -> Result<Frame> {
        let (fam, index) = family(id).ok_or(CodecError::NotEncodable { id })?;
        let p = protocol;
        let f = fields;
        use Family as F;
        let frame = match fam {
            F::MotionCtrl => Frame::MotionCtrl(FrameBody::from_fields(index, f, p)?),
            F::ModeCtrl => Frame::ModeCtrl(FrameBody::from_fields(index, f, p)?),
            F::EndPoseTarget => Frame::EndPoseTarget(FrameBody::from_fields(index, f, p)?),
            F::JointTarget => Frame::JointTarget(FrameBody::from_fields(index, f, p)?),
            F::MoveCUpdate => Frame::MoveCUpdate(FrameBody::from_fields(index, f, p)?),
            F::GripperCtrl => Frame::GripperCtrl(FrameBody::from_fields(index, f, p)?),
            F::Mit => Frame::Mit(FrameBody::from_fields(index, f, p)?),
            F::LeaderHome => Frame::LeaderHome(FrameBody::from_fields(index, f, p)?),
            F::LinkConfig => Frame::LinkConfig(FrameBody::from_fields(index, f, p)?),
            F::MotorEnable => Frame::MotorEnable(FrameBody::from_fields(index, f, p)?),
            F::LimitQuery => Frame::LimitQuery(FrameBody::from_fields(index, f, p)?),
            F::MotorLimitSet => Frame::MotorLimitSet(FrameBody::from_fields(index, f, p)?),
            F::JointConfig => Frame::JointConfig(FrameBody::from_fields(index, f, p)?),
            F::ParamConfig => Frame::ParamConfig(FrameBody::from_fields(index, f, p)?),
            F::EndVelAccSet => Frame::EndVelAccSet(FrameBody::from_fields(index, f, p)?),
            F::CrashLevelSet => Frame::CrashLevelSet(FrameBody::from_fields(index, f, p)?),
            F::GripperPendantSet => Frame::GripperPendantSet(FrameBody::from_fields(index, f, p)?),
            F::ArmStatus => Frame::ArmStatus(FrameBody::from_fields(index, f, p)?),
            F::EndPose => Frame::EndPose(FrameBody::from_fields(index, f, p)?),
            F::Joints => Frame::Joints(FrameBody::from_fields(index, f, p)?),
            F::Gripper => Frame::Gripper(FrameBody::from_fields(index, f, p)?),
            F::DriverHighSpeed => Frame::DriverHighSpeed(FrameBody::from_fields(index, f, p)?),
            F::DriverLowSpeed => Frame::DriverLowSpeed(FrameBody::from_fields(index, f, p)?),
            F::MotorLimits => Frame::MotorLimits(FrameBody::from_fields(index, f, p)?),
            F::SetAck => Frame::SetAck(FrameBody::from_fields(index, f, p)?),
            F::CrashLevels => Frame::CrashLevels(FrameBody::from_fields(index, f, p)?),
            F::MotorAccLimit => Frame::MotorAccLimit(FrameBody::from_fields(index, f, p)?),
            F::GripperPendant => Frame::GripperPendant(FrameBody::from_fields(index, f, p)?),
            F::Firmware => match f.get("data") {
                None => Frame::FirmwareQuery,
                Some(_) => Frame::FirmwareChunk(FirmwareChunk::new(&f.bytes("data")?)?),
            },
        };
        fields.check_known(id, &frame.to_fields(protocol))?;
        Ok(frame)
    }
}
