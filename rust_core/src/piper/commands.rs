//! Host → arm frames (what the bridge sends; the emulator decodes them, and a leader arm sends
//! 0x151/0x155-0x157/0x159 on a shared bus).
//!
//! Reserved bytes are written as zero and ignored when reading. A received configuration write
//! (0x474, 0x475, 0x479, 0x47D) carrying a value its encoder refuses is a decode error; 0x159,
//! which a leader arm sends too, is read as it comes (the policy table is in [`super`]).

use super::body::FrameBody;
use super::codes::*;
use super::error::{CodecError, Result};
use super::fields::{name, opt, Fields, Value};
use super::frame::ids::GRIPPER_PENDANT_SET;
use super::protocol::{Mounting, MoveMode, Protocol};
use super::units::*;

/// 0x150: e-stop / resume, offline-trajectory and drag-teach control.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct MotionCtrl {
    pub estop: EStop,
    pub trajectory: TrajectoryCtrl,
    pub drag_teach: DragTeach,
    /// B3: trajectory point index (offline trajectories; the SDK sends 0).
    pub trajectory_point_index: u8,
    /// B4-5: trajectory name index.
    pub trajectory_name_index: u16,
    /// B6-7: CRC-16 of an offline trajectory.
    pub trajectory_crc16: u16,
}

impl MotionCtrl {
    /// Only the e-stop byte set (what `EmergencyStop`/`ResetPiper` send).
    pub fn estop(estop: EStop) -> MotionCtrl {
        MotionCtrl {
            estop,
            trajectory: TrajectoryCtrl::Off,
            drag_teach: DragTeach::Off,
            trajectory_point_index: 0,
            trajectory_name_index: 0,
            trajectory_crc16: 0,
        }
    }
}

impl FrameBody for MotionCtrl {
    fn write(&self, _: Protocol, d: &mut [u8; 8]) -> Result<()> {
        d[0] = self.estop.code();
        d[1] = self.trajectory.code();
        d[2] = self.drag_teach.code();
        d[3] = self.trajectory_point_index;
        put_u16(d, 4, self.trajectory_name_index);
        put_u16(d, 6, self.trajectory_crc16);
        Ok(())
    }
    fn read(id: u32, _: u8, d: &[u8; 8], _: Protocol) -> Result<Self> {
        Ok(MotionCtrl {
            estop: EStop::decode(id, "estop", d[0])?,
            trajectory: TrajectoryCtrl::decode(id, "trajectory", d[1])?,
            drag_teach: DragTeach::decode(id, "drag_teach", d[2])?,
            trajectory_point_index: d[3],
            trajectory_name_index: get_u16(d, 4),
            trajectory_crc16: get_u16(d, 6),
        })
    }
    fn to_fields(&self, _: Protocol, f: &mut Fields) {
        f.push("estop", name(self.estop.name()));
        f.push("trajectory", name(self.trajectory.name()));
        f.push("drag_teach", name(self.drag_teach.name()));
        f.push(
            "trajectory_point_index",
            Value::Int(self.trajectory_point_index as i64),
        );
        f.push(
            "trajectory_name_index",
            Value::Int(self.trajectory_name_index as i64),
        );
        f.push("trajectory_crc16", Value::Int(self.trajectory_crc16 as i64));
    }
    fn from_fields(_: u8, f: &Fields, _: Protocol) -> Result<Self> {
        Ok(MotionCtrl {
            estop: f.code_or("estop", EStop::NoOp)?,
            trajectory: f.code_or("trajectory", TrajectoryCtrl::Off)?,
            drag_teach: f.code_or("drag_teach", DragTeach::Off)?,
            trajectory_point_index: u8_field(f, "trajectory_point_index")?,
            trajectory_name_index: u16_field(f, "trajectory_name_index")?,
            trajectory_crc16: u16_field(f, "trajectory_crc16")?,
        })
    }
}

/// 0x151: control source, motion mode, speed, MIT/high-follow, mounting.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ModeCtrl {
    pub ctrl_mode: CtrlMode,
    pub move_mode: MoveMode,
    /// B2: 0-100 % of the configured maximum speed.
    pub speed_percent: u8,
    /// B3: 0x00 position/velocity; 0xAD MIT (with MOVE M) or "high-follow" (with MOVE J).
    pub mit_mode: MitMode,
    /// B4: offline-trajectory dwell, 0-254 s (255 terminates).
    pub offline_dwell_s: u8,
    pub mounting: Mounting,
}

impl ModeCtrl {
    /// `01 01 <speed> <mit>`: CAN command, MOVE J: what the 200 Hz tick repeats.
    pub fn can_move_j(speed_percent: u8, mit_mode: MitMode) -> ModeCtrl {
        ModeCtrl {
            ctrl_mode: CtrlMode::CanCommand,
            move_mode: MoveMode::J,
            speed_percent,
            mit_mode,
            offline_dwell_s: 0,
            mounting: Mounting::Unchanged,
        }
    }
}

impl FrameBody for ModeCtrl {
    fn write(&self, p: Protocol, d: &mut [u8; 8]) -> Result<()> {
        int_in("speed_percent", self.speed_percent as i64, 0, 100)?;
        if !self.mounting.exists_in(p) {
            return Err(CodecError::UnknownCode {
                field: "mounting",
                code: self.mounting.code() as i64,
            });
        }
        d[0] = self.ctrl_mode.code();
        d[1] = self.move_mode.code(p);
        d[2] = self.speed_percent;
        d[3] = self.mit_mode.code();
        d[4] = self.offline_dwell_s;
        d[5] = self.mounting.code();
        Ok(())
    }
    fn read(id: u32, _: u8, d: &[u8; 8], p: Protocol) -> Result<Self> {
        if d[2] > 100 {
            return Err(CodecError::InvalidEnum {
                id,
                field: "speed_percent",
                value: d[2],
            });
        }
        Ok(ModeCtrl {
            ctrl_mode: CtrlMode::decode(id, "ctrl_mode", d[0])?,
            move_mode: MoveMode::decode(id, "move_mode", d[1], p)?,
            speed_percent: d[2],
            mit_mode: MitMode::decode(id, "mit_mode", d[3])?,
            offline_dwell_s: d[4],
            mounting: Mounting::from_code(d[5], p).ok_or(CodecError::InvalidEnum {
                id,
                field: "mounting",
                value: d[5],
            })?,
        })
    }
    fn to_fields(&self, _: Protocol, f: &mut Fields) {
        f.push("ctrl_mode", name(self.ctrl_mode.name()));
        f.push("move_mode", name(self.move_mode.name()));
        f.push("speed_percent", Value::Int(self.speed_percent as i64));
        f.push("mit_mode", name(self.mit_mode.name()));
        f.push("offline_dwell_s", Value::Int(self.offline_dwell_s as i64));
        f.push("mounting", name(self.mounting.name()));
    }
    fn from_fields(_: u8, f: &Fields, p: Protocol) -> Result<Self> {
        Ok(ModeCtrl {
            ctrl_mode: f.code("ctrl_mode")?,
            move_mode: f.move_mode("move_mode", p)?,
            speed_percent: int_in("speed_percent", f.int("speed_percent")?, 0, 100)? as u8,
            mit_mode: f.code_or("mit_mode", MitMode::PositionVelocity)?,
            offline_dwell_s: u8_field(f, "offline_dwell_s")?,
            mounting: f.mounting_or("mounting", Mounting::Unchanged, p)?,
        })
    }
}

/// 0x155-0x157 (targets) and 0x2A5-0x2A7 (feedback): two joint angles, int32 0.001°.
///
/// No joint limits here: the codec carries any angle the int32 field can hold, the limit check
/// against the arm profile is the bridge's last step before encoding.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct JointPair {
    /// 0: joints 1-2, 1: joints 3-4, 2: joints 5-6.
    pub pair: u8,
    pub q_rad: [f64; 2],
}

impl FrameBody for JointPair {
    fn write(&self, _: Protocol, d: &mut [u8; 8]) -> Result<()> {
        put_i32(d, 0, si_to_i32("q_rad", self.q_rad[0], MILLIDEG_PER_RAD)?);
        put_i32(d, 4, si_to_i32("q_rad", self.q_rad[1], MILLIDEG_PER_RAD)?);
        Ok(())
    }
    fn read(_: u32, index: u8, d: &[u8; 8], _: Protocol) -> Result<Self> {
        Ok(JointPair {
            pair: index,
            q_rad: [
                from_wire(get_i32(d, 0) as i64, MILLIDEG_PER_RAD),
                from_wire(get_i32(d, 4) as i64, MILLIDEG_PER_RAD),
            ],
        })
    }
    fn to_fields(&self, _: Protocol, f: &mut Fields) {
        f.push("q_rad", Value::Floats(self.q_rad.to_vec()));
    }
    fn from_fields(index: u8, f: &Fields, _: Protocol) -> Result<Self> {
        Ok(JointPair {
            pair: index,
            q_rad: f.floats::<2>("q_rad")?,
        })
    }
}

/// 0x152-0x154 (targets) and 0x2A2-0x2A4 (feedback): half of a flange pose.
///
/// Position int32 0.001 mm (here m), orientation int32 0.001° (here rad), Euler XYZ extrinsic
/// (R = Rz·Ry·Rx). Part 0 is (x, y), part 1 (z, rx), part 2 (ry, rz).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct EndPosePart {
    pub part: u8,
    pub values: [f64; 2],
}

impl EndPosePart {
    /// The two field names and wire scales of each part.
    pub const LAYOUT: [[(&'static str, f64); 2]; 3] = [
        [("x_m", MICROMETRES_PER_M), ("y_m", MICROMETRES_PER_M)],
        [("z_m", MICROMETRES_PER_M), ("rx_rad", MILLIDEG_PER_RAD)],
        [("ry_rad", MILLIDEG_PER_RAD), ("rz_rad", MILLIDEG_PER_RAD)],
    ];
    fn layout(&self) -> [(&'static str, f64); 2] {
        Self::LAYOUT[self.part as usize % 3]
    }
}

impl FrameBody for EndPosePart {
    fn write(&self, _: Protocol, d: &mut [u8; 8]) -> Result<()> {
        let [(n0, s0), (n1, s1)] = self.layout();
        put_i32(d, 0, si_to_i32(n0, self.values[0], s0)?);
        put_i32(d, 4, si_to_i32(n1, self.values[1], s1)?);
        Ok(())
    }
    fn read(_: u32, index: u8, d: &[u8; 8], _: Protocol) -> Result<Self> {
        let [(_, s0), (_, s1)] = Self::LAYOUT[index as usize % 3];
        Ok(EndPosePart {
            part: index,
            values: [
                from_wire(get_i32(d, 0) as i64, s0),
                from_wire(get_i32(d, 4) as i64, s1),
            ],
        })
    }
    fn to_fields(&self, _: Protocol, f: &mut Fields) {
        let [(n0, _), (n1, _)] = self.layout();
        f.push(n0, Value::Float(self.values[0]));
        f.push(n1, Value::Float(self.values[1]));
    }
    fn from_fields(index: u8, f: &Fields, _: Protocol) -> Result<Self> {
        let [(n0, _), (n1, _)] = Self::LAYOUT[index as usize % 3];
        Ok(EndPosePart {
            part: index,
            values: [f.float(n0)?, f.float(n1)?],
        })
    }
}

/// 0x158: MOVE C point update.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct MoveCUpdate {
    pub point: MoveCPoint,
}

impl FrameBody for MoveCUpdate {
    fn write(&self, _: Protocol, d: &mut [u8; 8]) -> Result<()> {
        d[0] = self.point.code();
        Ok(())
    }
    fn read(id: u32, _: u8, d: &[u8; 8], _: Protocol) -> Result<Self> {
        Ok(MoveCUpdate {
            point: MoveCPoint::decode(id, "point", d[0])?,
        })
    }
    fn to_fields(&self, _: Protocol, f: &mut Fields) {
        f.push("point", name(self.point.name()));
    }
    fn from_fields(_: u8, f: &Fields, _: Protocol) -> Result<Self> {
        Ok(MoveCUpdate {
            point: f.code("point")?,
        })
    }
}

/// 0x159: gripper command.
///
/// **Stroke, not finger travel.** `stroke_m` is the opening between the two fingers (the
/// SDK's 0-70 mm range, 0-100 mm for the large gripper), int32 0.001 mm. The URDF models each
/// finger as its own prismatic joint with 0-35 mm travel, so one finger joint = stroke / 2.
/// Accepted range 0-0.1 m (the large gripper's stroke); the value must also fit the max stroke
/// configured with 0x47D, which the firmware enforces.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct GripperCtrl {
    pub stroke_m: f64,
    /// B4-5: u16 0.001 N·m, 0-5 N·m (the SDK's validated range).
    pub effort_nm: f64,
    pub enable: GripperEnable,
    /// B7 = 0xAE: take the current position as the gripper zero.
    pub set_zero: bool,
}

impl GripperCtrl {
    pub const MAX_STROKE_M: f64 = 0.1;
    pub const MAX_EFFORT_NM: f64 = 5.0;
}

impl FrameBody for GripperCtrl {
    fn write(&self, _: Protocol, d: &mut [u8; 8]) -> Result<()> {
        let stroke = to_wire("stroke_m", self.stroke_m, MICROMETRES_PER_M, 0, 100_000)?;
        let effort = to_wire("effort_nm", self.effort_nm, MILLI, 0, 5_000)?;
        put_i32(d, 0, stroke as i32);
        put_u16(d, 4, effort as u16);
        d[6] = self.enable.code();
        d[7] = ae_byte(self.set_zero);
        Ok(())
    }
    fn read(id: u32, _: u8, d: &[u8; 8], _: Protocol) -> Result<Self> {
        Ok(GripperCtrl {
            stroke_m: from_wire(get_i32(d, 0) as i64, MICROMETRES_PER_M),
            effort_nm: from_wire(get_u16(d, 4) as i64, MILLI),
            enable: GripperEnable::decode(id, "enable", d[6])?,
            set_zero: ae_flag(id, "set_zero", d[7])?,
        })
    }
    fn to_fields(&self, _: Protocol, f: &mut Fields) {
        f.push("stroke_m", Value::Float(self.stroke_m));
        f.push("effort_nm", Value::Float(self.effort_nm));
        f.push("enable", name(self.enable.name()));
        f.push("set_zero", Value::Bool(self.set_zero));
    }
    fn from_fields(_: u8, f: &Fields, _: Protocol) -> Result<Self> {
        Ok(GripperCtrl {
            stroke_m: f.float("stroke_m")?,
            effort_nm: f.float("effort_nm")?,
            enable: f.code_or("enable", GripperEnable::Enable)?,
            set_zero: f.boolean_or("set_zero", false)?,
        })
    }
}

/// 0x191: ask a leader arm to go home (fw >= 1.7-4).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LeaderHomeRequest {
    pub mode: LeaderHome,
}

impl FrameBody for LeaderHomeRequest {
    fn write(&self, _: Protocol, d: &mut [u8; 8]) -> Result<()> {
        let pattern: [u8; 3] = match self.mode {
            LeaderHome::RestoreLeaderFollower => [1, 0, 0],
            LeaderHome::LeaderHome => [1, 1, 1],
            LeaderHome::BothHome => [1, 0, 1],
        };
        d[..3].copy_from_slice(&pattern);
        Ok(())
    }
    fn read(id: u32, _: u8, d: &[u8; 8], _: Protocol) -> Result<Self> {
        let mode = match [d[0], d[1], d[2]] {
            [1, 0, 0] => LeaderHome::RestoreLeaderFollower,
            [1, 1, 1] => LeaderHome::LeaderHome,
            [1, 0, 1] => LeaderHome::BothHome,
            _ => {
                return Err(CodecError::InvalidEnum {
                    id,
                    field: "mode",
                    value: d[1] << 4 | d[2],
                })
            }
        };
        Ok(LeaderHomeRequest { mode })
    }
    fn to_fields(&self, _: Protocol, f: &mut Fields) {
        f.push("mode", name(self.mode.name()));
    }
    fn from_fields(_: u8, f: &Fields, _: Protocol) -> Result<Self> {
        Ok(LeaderHomeRequest {
            mode: f.code("mode")?,
        })
    }
}

/// 0x470: leader/follower role and CAN-ID offsets (needs a power cycle to take effect).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LinkConfig {
    pub role: LinkRole,
    pub feedback_offset: IdOffset,
    pub ctrl_offset: IdOffset,
    pub linkage_offset: IdOffset,
}

impl FrameBody for LinkConfig {
    fn write(&self, _: Protocol, d: &mut [u8; 8]) -> Result<()> {
        d[0] = self.role.code();
        d[1] = self.feedback_offset.code();
        d[2] = self.ctrl_offset.code();
        d[3] = self.linkage_offset.code();
        Ok(())
    }
    fn read(id: u32, _: u8, d: &[u8; 8], _: Protocol) -> Result<Self> {
        Ok(LinkConfig {
            role: LinkRole::decode(id, "role", d[0])?,
            feedback_offset: IdOffset::decode(id, "feedback_offset", d[1])?,
            ctrl_offset: IdOffset::decode(id, "ctrl_offset", d[2])?,
            linkage_offset: IdOffset::decode(id, "linkage_offset", d[3])?,
        })
    }
    fn to_fields(&self, _: Protocol, f: &mut Fields) {
        f.push("role", name(self.role.name()));
        f.push("feedback_offset", name(self.feedback_offset.name()));
        f.push("ctrl_offset", name(self.ctrl_offset.name()));
        f.push("linkage_offset", name(self.linkage_offset.name()));
    }
    fn from_fields(_: u8, f: &Fields, _: Protocol) -> Result<Self> {
        Ok(LinkConfig {
            role: f.code("role")?,
            feedback_offset: f.code_or("feedback_offset", IdOffset::Base)?,
            ctrl_offset: f.code_or("ctrl_offset", IdOffset::Base)?,
            linkage_offset: f.code_or("linkage_offset", IdOffset::Base)?,
        })
    }
}

/// 0x471: enable or disable motors.
///
/// **B0 = 7.** The interface docstring says "all joints", the message docstring "the gripper",
/// with 0xFF for all including the gripper. We follow what the SDK does with it: `EnablePiper`
/// sends 7 and then waits for the enable bit of all six joints (0x261-0x266 B5 bit 6), so 7
/// means "the six joints" here ([`MotorEnable::ALL_JOINTS`]); the gripper is enabled through
/// 0x159 B6. 0xFF ([`MotorEnable::ALL_WITH_GRIPPER`]) is carried but not used by the bridge.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct MotorEnable {
    /// 1-6 one joint, 7 all joints, 0xFF all including the gripper.
    pub motor: u8,
    pub action: EnableAction,
}

impl MotorEnable {
    pub const ALL_JOINTS: u8 = 7;
    pub const ALL_WITH_GRIPPER: u8 = 0xFF;
    fn valid_motor(m: u8) -> bool {
        (1..=7).contains(&m) || m == 0xFF
    }
}

impl FrameBody for MotorEnable {
    fn write(&self, _: Protocol, d: &mut [u8; 8]) -> Result<()> {
        if !Self::valid_motor(self.motor) {
            return Err(CodecError::UnknownCode {
                field: "motor",
                code: self.motor as i64,
            });
        }
        d[0] = self.motor;
        d[1] = self.action.code();
        Ok(())
    }
    fn read(id: u32, _: u8, d: &[u8; 8], _: Protocol) -> Result<Self> {
        if !Self::valid_motor(d[0]) {
            return Err(CodecError::InvalidEnum {
                id,
                field: "motor",
                value: d[0],
            });
        }
        Ok(MotorEnable {
            motor: d[0],
            action: EnableAction::decode(id, "action", d[1])?,
        })
    }
    fn to_fields(&self, _: Protocol, f: &mut Fields) {
        f.push("motor", Value::Int(self.motor as i64));
        f.push("action", name(self.action.name()));
    }
    fn from_fields(_: u8, f: &Fields, _: Protocol) -> Result<Self> {
        let motor = f.int("motor")?;
        match u8::try_from(motor) {
            Ok(m) if Self::valid_motor(m) => Ok(MotorEnable {
                motor: m,
                action: f.code("action")?,
            }),
            _ => Err(CodecError::UnknownCode {
                field: "motor",
                code: motor,
            }),
        }
    }
}

/// 0x472: read back a motor's limits (reply 0x473 or 0x47C).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LimitQuery {
    /// 1-6.
    pub motor: u8,
    pub kind: LimitQueryKind,
}

impl FrameBody for LimitQuery {
    fn write(&self, _: Protocol, d: &mut [u8; 8]) -> Result<()> {
        d[0] = joint_motor("motor", self.motor as i64)?;
        d[1] = self.kind.code();
        Ok(())
    }
    fn read(id: u32, _: u8, d: &[u8; 8], _: Protocol) -> Result<Self> {
        Ok(LimitQuery {
            motor: joint_motor_rx(id, d[0])?,
            kind: LimitQueryKind::decode(id, "kind", d[1])?,
        })
    }
    fn to_fields(&self, _: Protocol, f: &mut Fields) {
        f.push("motor", Value::Int(self.motor as i64));
        f.push("kind", name(self.kind.name()));
    }
    fn from_fields(_: u8, f: &Fields, _: Protocol) -> Result<Self> {
        Ok(LimitQuery {
            motor: joint_motor("motor", f.int("motor")?)?,
            kind: f.code("kind")?,
        })
    }
}

/// The "leave unchanged" sentinel of 0x474, 0x475 and 0x479.
pub const UNCHANGED: u16 = 0x7FFF;

/// 0x474: set a motor's angle limits and max speed. `None` = leave unchanged (0x7FFF).
///
/// Angles int16 0.1° (±3276.6°, 0x7FFF reserved); speed u16 0.001 rad/s, 0-3 rad/s.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct MotorLimitSet {
    /// 1-6.
    pub motor: u8,
    pub max_angle_rad: Option<f64>,
    pub min_angle_rad: Option<f64>,
    pub max_speed_radps: Option<f64>,
}

impl MotorLimitSet {
    pub const MAX_SPEED_RADPS: f64 = 3.0;
    /// [`Self::MAX_SPEED_RADPS`] in wire units (0.001 rad/s).
    const MAX_SPEED_WIRE: u16 = 3_000;
}

fn put_opt_angle(d: &mut [u8; 8], at: usize, field: &'static str, v: Option<f64>) -> Result<()> {
    let raw = match v {
        None => UNCHANGED as i16,
        Some(a) => to_wire(field, a, DECIDEG_PER_RAD, i16::MIN as i64, 0x7FFE)? as i16,
    };
    put_i16(d, at, raw);
    Ok(())
}

fn put_opt_u16(
    d: &mut [u8; 8],
    at: usize,
    field: &'static str,
    v: Option<f64>,
    scale: f64,
    max: i64,
) -> Result<()> {
    let raw = match v {
        None => UNCHANGED,
        Some(x) => to_wire(field, x, scale, 0, max)? as u16,
    };
    put_u16(d, at, raw);
    Ok(())
}

fn get_opt_angle(d: &[u8; 8], at: usize) -> Option<f64> {
    let raw = get_i16(d, at);
    (raw != UNCHANGED as i16).then(|| from_wire(raw as i64, DECIDEG_PER_RAD))
}

/// A u16 field of a received command, 0x7FFF = unchanged. A value above `max` (the encoder's
/// limit, in wire units) is [`CodecError::ReadOutOfRange`]: a command we would refuse to send
/// is not one to act on.
fn get_opt_u16_in(
    id: u32,
    d: &[u8; 8],
    at: usize,
    field: &'static str,
    scale: f64,
    max: u16,
) -> Result<Option<f64>> {
    let raw = get_u16(d, at);
    if raw == UNCHANGED {
        return Ok(None);
    }
    if raw > max {
        return Err(CodecError::ReadOutOfRange {
            id,
            field,
            value: from_wire(raw as i64, scale),
            min: 0.0,
            max: from_wire(max as i64, scale),
        });
    }
    Ok(Some(from_wire(raw as i64, scale)))
}

impl FrameBody for MotorLimitSet {
    fn write(&self, _: Protocol, d: &mut [u8; 8]) -> Result<()> {
        d[0] = joint_motor("motor", self.motor as i64)?;
        put_opt_angle(d, 1, "max_angle_rad", self.max_angle_rad)?;
        put_opt_angle(d, 3, "min_angle_rad", self.min_angle_rad)?;
        let max = Self::MAX_SPEED_WIRE as i64;
        put_opt_u16(d, 5, "max_speed_radps", self.max_speed_radps, MILLI, max)?;
        Ok(())
    }
    fn read(id: u32, _: u8, d: &[u8; 8], _: Protocol) -> Result<Self> {
        Ok(MotorLimitSet {
            motor: joint_motor_rx(id, d[0])?,
            max_angle_rad: get_opt_angle(d, 1),
            min_angle_rad: get_opt_angle(d, 3),
            max_speed_radps: get_opt_u16_in(
                id,
                d,
                5,
                "max_speed_radps",
                MILLI,
                Self::MAX_SPEED_WIRE,
            )?,
        })
    }
    fn to_fields(&self, _: Protocol, f: &mut Fields) {
        f.push("motor", Value::Int(self.motor as i64));
        f.push("max_angle_rad", opt(self.max_angle_rad));
        f.push("min_angle_rad", opt(self.min_angle_rad));
        f.push("max_speed_radps", opt(self.max_speed_radps));
    }
    fn from_fields(_: u8, f: &Fields, _: Protocol) -> Result<Self> {
        Ok(MotorLimitSet {
            motor: joint_motor("motor", f.int("motor")?)?,
            max_angle_rad: f.opt_float("max_angle_rad")?,
            min_angle_rad: f.opt_float("min_angle_rad")?,
            max_speed_radps: f.opt_float("max_speed_radps")?,
        })
    }
}

/// 0x475: set zero, max acceleration, clear errors. Acceleration u16 0.01 rad/s², 0-5 rad/s²,
/// `None` = unchanged (0x7FFF).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct JointConfig {
    /// 1-6, or 7 = all joints.
    pub motor: u8,
    pub set_zero: bool,
    pub apply_acc: bool,
    pub max_acc_radps2: Option<f64>,
    pub clear_errors: bool,
}

impl JointConfig {
    pub const MAX_ACC_RADPS2: f64 = 5.0;
    /// [`Self::MAX_ACC_RADPS2`] in wire units (0.01 rad/s²).
    const MAX_ACC_WIRE: u16 = 500;
}

fn motor_or_all(field: &'static str, m: i64) -> Result<u8> {
    match m {
        1..=7 => Ok(m as u8),
        _ => Err(CodecError::UnknownCode { field, code: m }),
    }
}

impl FrameBody for JointConfig {
    fn write(&self, _: Protocol, d: &mut [u8; 8]) -> Result<()> {
        d[0] = motor_or_all("motor", self.motor as i64)?;
        d[1] = ae_byte(self.set_zero);
        d[2] = ae_byte(self.apply_acc);
        let max = Self::MAX_ACC_WIRE as i64;
        put_opt_u16(d, 3, "max_acc_radps2", self.max_acc_radps2, CENTI, max)?;
        d[5] = ae_byte(self.clear_errors);
        Ok(())
    }
    fn read(id: u32, _: u8, d: &[u8; 8], _: Protocol) -> Result<Self> {
        if !(1..=7).contains(&d[0]) {
            return Err(CodecError::InvalidEnum {
                id,
                field: "motor",
                value: d[0],
            });
        }
        Ok(JointConfig {
            motor: d[0],
            set_zero: ae_flag(id, "set_zero", d[1])?,
            apply_acc: ae_flag(id, "apply_acc", d[2])?,
            max_acc_radps2: get_opt_u16_in(id, d, 3, "max_acc_radps2", CENTI, Self::MAX_ACC_WIRE)?,
            clear_errors: ae_flag(id, "clear_errors", d[5])?,
        })
    }
    fn to_fields(&self, _: Protocol, f: &mut Fields) {
        f.push("motor", Value::Int(self.motor as i64));
        f.push("set_zero", Value::Bool(self.set_zero));
        f.push("apply_acc", Value::Bool(self.apply_acc));
        f.push("max_acc_radps2", opt(self.max_acc_radps2));
        f.push("clear_errors", Value::Bool(self.clear_errors));
    }
    fn from_fields(_: u8, f: &Fields, _: Protocol) -> Result<Self> {
        Ok(JointConfig {
            motor: motor_or_all("motor", f.int("motor")?)?,
            set_zero: f.boolean_or("set_zero", false)?,
            apply_acc: f.boolean_or("apply_acc", false)?,
            max_acc_radps2: f.opt_float("max_acc_radps2")?,
            clear_errors: f.boolean_or("clear_errors", false)?,
        })
    }
}

/// 0x477: parameter query, reset, periodic feedback, payload.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ParamConfig {
    pub query: ParamQuery,
    pub reset: ParamReset,
    pub periodic_48x: Periodic48x,
    /// B3 = 0xAE: the payload byte is to be applied.
    pub payload_valid: bool,
    pub payload: EndPayload,
}

impl ParamConfig {
    /// Only a query, as `ArmParamEnquiryAndConfig(query)` sends it (payload "not set").
    pub fn query(query: ParamQuery) -> ParamConfig {
        ParamConfig {
            query,
            reset: ParamReset::None,
            periodic_48x: Periodic48x::NoChange,
            payload_valid: false,
            payload: EndPayload::NotSet,
        }
    }
}

impl FrameBody for ParamConfig {
    fn write(&self, _: Protocol, d: &mut [u8; 8]) -> Result<()> {
        d[0] = self.query.code();
        d[1] = self.reset.code();
        d[2] = self.periodic_48x.code();
        d[3] = ae_byte(self.payload_valid);
        d[4] = self.payload.code();
        Ok(())
    }
    fn read(id: u32, _: u8, d: &[u8; 8], _: Protocol) -> Result<Self> {
        Ok(ParamConfig {
            query: ParamQuery::decode(id, "query", d[0])?,
            reset: ParamReset::decode(id, "reset", d[1])?,
            periodic_48x: Periodic48x::decode(id, "periodic_48x", d[2])?,
            payload_valid: ae_flag(id, "payload_valid", d[3])?,
            payload: EndPayload::decode(id, "payload", d[4])?,
        })
    }
    fn to_fields(&self, _: Protocol, f: &mut Fields) {
        f.push("query", name(self.query.name()));
        f.push("reset", name(self.reset.name()));
        f.push("periodic_48x", name(self.periodic_48x.name()));
        f.push("payload_valid", Value::Bool(self.payload_valid));
        f.push("payload", name(self.payload.name()));
    }
    fn from_fields(_: u8, f: &Fields, _: Protocol) -> Result<Self> {
        Ok(ParamConfig {
            query: f.code_or("query", ParamQuery::None)?,
            reset: f.code_or("reset", ParamReset::None)?,
            periodic_48x: f.code_or("periodic_48x", Periodic48x::NoChange)?,
            payload_valid: f.boolean_or("payload_valid", false)?,
            payload: f.code_or("payload", EndPayload::NotSet)?,
        })
    }
}

/// 0x479: end-effector velocity and acceleration limits, u16 0.001 SI units each,
/// `None` = unchanged (0x7FFF).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct EndVelAccSet {
    pub linear_vel_mps: Option<f64>,
    pub angular_vel_radps: Option<f64>,
    pub linear_acc_mps2: Option<f64>,
    pub angular_acc_radps2: Option<f64>,
}

/// The largest 0x479 value (wire units of 0.001): 0x7FFF means unchanged, and the u16 values
/// above it are not sent.
const END_VEL_ACC_MAX_WIRE: u16 = 0x7FFE;

const END_VEL_ACC_NAMES: [&str; 4] = [
    "linear_vel_mps",
    "angular_vel_radps",
    "linear_acc_mps2",
    "angular_acc_radps2",
];

impl EndVelAccSet {
    fn values(&self) -> [Option<f64>; 4] {
        [
            self.linear_vel_mps,
            self.angular_vel_radps,
            self.linear_acc_mps2,
            self.angular_acc_radps2,
        ]
    }
    fn from_values(v: [Option<f64>; 4]) -> EndVelAccSet {
        EndVelAccSet {
            linear_vel_mps: v[0],
            angular_vel_radps: v[1],
            linear_acc_mps2: v[2],
            angular_acc_radps2: v[3],
        }
    }
}

impl FrameBody for EndVelAccSet {
    fn write(&self, _: Protocol, d: &mut [u8; 8]) -> Result<()> {
        for (i, v) in self.values().into_iter().enumerate() {
            let max = END_VEL_ACC_MAX_WIRE as i64;
            put_opt_u16(d, 2 * i, END_VEL_ACC_NAMES[i], v, MILLI, max)?;
        }
        Ok(())
    }
    fn read(id: u32, _: u8, d: &[u8; 8], _: Protocol) -> Result<Self> {
        let mut v = [None; 4];
        for (i, slot) in v.iter_mut().enumerate() {
            let name = END_VEL_ACC_NAMES[i];
            *slot = get_opt_u16_in(id, d, 2 * i, name, MILLI, END_VEL_ACC_MAX_WIRE)?;
        }
        Ok(Self::from_values(v))
    }
    fn to_fields(&self, _: Protocol, f: &mut Fields) {
        for (i, v) in self.values().into_iter().enumerate() {
            f.push(END_VEL_ACC_NAMES[i], opt(v));
        }
    }
    fn from_fields(_: u8, f: &Fields, _: Protocol) -> Result<Self> {
        let mut v = [None; 4];
        for (i, slot) in v.iter_mut().enumerate() {
            *slot = f.opt_float(END_VEL_ACC_NAMES[i])?;
        }
        Ok(Self::from_values(v))
    }
}

/// 0x47A (set) and 0x47B (reply): collision-protection level per joint, 0-8 (0 = off).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CrashLevels {
    pub levels: [u8; 6],
}

impl FrameBody for CrashLevels {
    fn write(&self, _: Protocol, d: &mut [u8; 8]) -> Result<()> {
        for (i, l) in self.levels.iter().enumerate() {
            d[i] = int_in("levels", *l as i64, 0, 8)? as u8;
        }
        Ok(())
    }
    fn read(id: u32, _: u8, d: &[u8; 8], _: Protocol) -> Result<Self> {
        let mut levels = [0u8; 6];
        for (i, l) in levels.iter_mut().enumerate() {
            if d[i] > 8 {
                return Err(CodecError::InvalidEnum {
                    id,
                    field: "levels",
                    value: d[i],
                });
            }
            *l = d[i];
        }
        Ok(CrashLevels { levels })
    }
    fn to_fields(&self, _: Protocol, f: &mut Fields) {
        f.push(
            "levels",
            Value::Ints(self.levels.iter().map(|l| *l as i64).collect()),
        );
    }
    fn from_fields(_: u8, f: &Fields, _: Protocol) -> Result<Self> {
        let raw = f.ints::<6>("levels")?;
        let mut levels = [0u8; 6];
        for (l, r) in levels.iter_mut().zip(raw) {
            *l = int_in("levels", r, 0, 8)? as u8;
        }
        Ok(CrashLevels { levels })
    }
}

/// 0x47D (set) and 0x47E (reply): gripper / teach-pendant parameters.
///
/// The setting (0x47D) has documented ranges: gain 100-200 %, max stroke 0/70/100 mm, friction
/// 1-10. Encoding a 0x47D checks them ([`GripperPendant::check_setting`]), and so does decoding
/// one (the emulator, playing the firmware, must not take a setting we would refuse to send).
/// A reply (0x47E) is read and written as it comes, any byte: older firmware reports 0 for what
/// it lacks (friction before fw 1.5-8, max stroke before it was ever configured), and configure
/// compares the reply with what it wrote.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct GripperPendant {
    pub pendant_gain_percent: u8,
    /// 0 unset (the gripper then reads 0: set it first), 70 small gripper, 100 large.
    pub max_stroke_mm: u8,
    pub pendant_friction: u8,
}

impl GripperPendant {
    pub const GAIN_PERCENT: (u8, u8) = (100, 200);
    pub const MAX_STROKE_SETTINGS_MM: [u8; 3] = [0, 70, 100];
    pub const FRICTION: (u8, u8) = (1, 10);

    /// The 0x47D ranges, as an encode-side error.
    pub fn check_setting(&self) -> Result<()> {
        let within = |field, value: u8, (lo, hi): (u8, u8)| {
            int_in(field, value as i64, lo as i64, hi as i64).map(|_| ())
        };
        within(
            "pendant_gain_percent",
            self.pendant_gain_percent,
            Self::GAIN_PERCENT,
        )?;
        if !Self::MAX_STROKE_SETTINGS_MM.contains(&self.max_stroke_mm) {
            return Err(CodecError::UnknownCode {
                field: "max_stroke_mm",
                code: self.max_stroke_mm as i64,
            });
        }
        within("pendant_friction", self.pendant_friction, Self::FRICTION)
    }

    /// The 0x47D ranges, as a decode-side error of frame `id`.
    fn check_received_setting(&self, id: u32) -> Result<()> {
        let out_of = |field, value: u8, (lo, hi): (u8, u8)| {
            if (lo..=hi).contains(&value) {
                Ok(())
            } else {
                Err(CodecError::ReadOutOfRange {
                    id,
                    field,
                    value: value as f64,
                    min: lo as f64,
                    max: hi as f64,
                })
            }
        };
        out_of(
            "pendant_gain_percent",
            self.pendant_gain_percent,
            Self::GAIN_PERCENT,
        )?;
        if !Self::MAX_STROKE_SETTINGS_MM.contains(&self.max_stroke_mm) {
            return Err(CodecError::InvalidEnum {
                id,
                field: "max_stroke_mm",
                value: self.max_stroke_mm,
            });
        }
        out_of("pendant_friction", self.pendant_friction, Self::FRICTION)
    }
}

impl FrameBody for GripperPendant {
    /// Any byte: [`Frame::encode`](super::Frame::encode) checks a 0x47D first.
    fn write(&self, _: Protocol, d: &mut [u8; 8]) -> Result<()> {
        d[0] = self.pendant_gain_percent;
        d[1] = self.max_stroke_mm;
        d[2] = self.pendant_friction;
        Ok(())
    }
    fn read(id: u32, _: u8, d: &[u8; 8], _: Protocol) -> Result<Self> {
        let g = GripperPendant {
            pendant_gain_percent: d[0],
            max_stroke_mm: d[1],
            pendant_friction: d[2],
        };
        if id == GRIPPER_PENDANT_SET {
            g.check_received_setting(id)?;
        }
        Ok(g)
    }
    fn to_fields(&self, _: Protocol, f: &mut Fields) {
        f.push(
            "pendant_gain_percent",
            Value::Int(self.pendant_gain_percent as i64),
        );
        f.push("max_stroke_mm", Value::Int(self.max_stroke_mm as i64));
        f.push("pendant_friction", Value::Int(self.pendant_friction as i64));
    }
    fn from_fields(_: u8, f: &Fields, _: Protocol) -> Result<Self> {
        Ok(GripperPendant {
            pendant_gain_percent: u8_field(f, "pendant_gain_percent")?,
            max_stroke_mm: u8_field(f, "max_stroke_mm")?,
            pendant_friction: u8_field(f, "pendant_friction")?,
        })
    }
}

// ---- small shared readers ------------------------------------------------------------------

pub(crate) fn u8_field(f: &Fields, key: &'static str) -> Result<u8> {
    Ok(int_in(key, f.int_or(key, 0)?, 0, u8::MAX as i64)? as u8)
}

pub(crate) fn u16_field(f: &Fields, key: &'static str) -> Result<u16> {
    Ok(int_in(key, f.int_or(key, 0)?, 0, u16::MAX as i64)? as u16)
}

/// A joint motor number 1-6 given by the caller.
pub(crate) fn joint_motor(field: &'static str, m: i64) -> Result<u8> {
    match m {
        1..=6 => Ok(m as u8),
        _ => Err(CodecError::UnknownCode { field, code: m }),
    }
}

/// A joint motor number 1-6 read from a frame.
pub(crate) fn joint_motor_rx(id: u32, m: u8) -> Result<u8> {
    if (1..=6).contains(&m) {
        Ok(m)
    } else {
        Err(CodecError::InvalidEnum {
            id,
            field: "motor",
            value: m,
        })
    }
}
