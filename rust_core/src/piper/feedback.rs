//! Arm → host frames (what the aggregator reads; the emulator encodes them).
//!
//! Numeric fields are read as they come (a large value is not a malformed frame); enumerated
//! fields outside their documented set are [`CodecError::InvalidEnum`].

use super::body::{bits_from_fields, bits_to_fields, FrameBody};
use super::codes::*;
use super::commands::{joint_motor, joint_motor_rx, u8_field};
use super::error::{CodecError, Result};
use super::fields::{name, Fields, Value};
use super::protocol::{MoveMode, Protocol};
use super::units::*;

/// 0x2A1: arm status.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ArmStatus {
    pub ctrl_mode: FeedbackCtrlMode,
    pub arm_status: ArmStatusCode,
    /// B2: the motion mode in force (MOVE M is 4 on V2, 6 on V3 firmware).
    pub mode_feed: MoveMode,
    /// B3: teach state 0-7.
    pub teach_state: u8,
    /// B4 = 0: target reached; 1: not reached.
    pub target_reached: bool,
    pub trajectory_point_index: u8,
    /// B6-7 as u16: bits 8-13 = J1..J6 angle-limit flags, bits 0-5 = J1..J6 comm-error flags.
    pub err_code: u16,
}

impl ArmStatus {
    /// Joint `j` (1-6) is at its angle limit.
    pub fn angle_limit(&self, j: usize) -> bool {
        (1..=6).contains(&j) && self.err_code & (1 << (8 + j - 1)) != 0
    }
    /// Joint `j` (1-6) has a communication error.
    pub fn comm_error(&self, j: usize) -> bool {
        (1..=6).contains(&j) && self.err_code & (1 << (j - 1)) != 0
    }
}

impl FrameBody for ArmStatus {
    fn write(&self, p: Protocol, d: &mut [u8; 8]) -> Result<()> {
        d[0] = self.ctrl_mode.code();
        d[1] = self.arm_status.code();
        d[2] = self.mode_feed.code(p);
        d[3] = int_in("teach_state", self.teach_state as i64, 0, 7)? as u8;
        d[4] = u8::from(!self.target_reached);
        d[5] = self.trajectory_point_index;
        put_u16(d, 6, self.err_code);
        Ok(())
    }
    fn read(id: u32, _: u8, d: &[u8; 8], p: Protocol) -> Result<Self> {
        if d[3] > 7 {
            return Err(CodecError::InvalidEnum {
                id,
                field: "teach_state",
                value: d[3],
            });
        }
        Ok(ArmStatus {
            ctrl_mode: FeedbackCtrlMode::decode(id, "ctrl_mode", d[0])?,
            arm_status: ArmStatusCode::decode(id, "arm_status", d[1])?,
            mode_feed: MoveMode::decode(id, "mode_feed", d[2], p)?,
            teach_state: d[3],
            target_reached: !bool01(id, "motion_status", d[4])?,
            trajectory_point_index: d[5],
            err_code: get_u16(d, 6),
        })
    }
    fn to_fields(&self, _: Protocol, f: &mut Fields) {
        f.push("ctrl_mode", name(self.ctrl_mode.name()));
        f.push("arm_status", name(self.arm_status.name()));
        f.push("mode_feed", name(self.mode_feed.name()));
        f.push("teach_state", Value::Int(self.teach_state as i64));
        f.push("target_reached", Value::Bool(self.target_reached));
        f.push(
            "trajectory_point_index",
            Value::Int(self.trajectory_point_index as i64),
        );
        f.push("err_code", Value::Int(self.err_code as i64));
    }
    fn from_fields(_: u8, f: &Fields, p: Protocol) -> Result<Self> {
        Ok(ArmStatus {
            ctrl_mode: f.code("ctrl_mode")?,
            arm_status: f.code("arm_status")?,
            mode_feed: f.move_mode("mode_feed", p)?,
            teach_state: int_in("teach_state", f.int_or("teach_state", 0)?, 0, 7)? as u8,
            target_reached: f.boolean_or("target_reached", true)?,
            trajectory_point_index: u8_field(f, "trajectory_point_index")?,
            err_code: int_in("err_code", f.int_or("err_code", 0)?, 0, u16::MAX as i64)? as u16,
        })
    }
}

/// Bit names of 0x2A8 B6.
pub const GRIPPER_STATUS_BITS: [&str; 8] = [
    "under_voltage",
    "motor_over_temp",
    "over_current",
    "driver_over_temp",
    "sensor_fault",
    "driver_error",
    "enabled",
    "homed",
];

/// 0x2A8: gripper feedback. Stroke int32 0.001 mm (the finger opening, see
/// [`super::GripperCtrl`]), effort int16 0.001 N·m, B6 status bits.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct GripperFeedback {
    pub stroke_m: f64,
    pub effort_nm: f64,
    pub status_bits: u8,
}

impl GripperFeedback {
    pub fn enabled(&self) -> bool {
        self.status_bits & (1 << 6) != 0
    }
}

impl FrameBody for GripperFeedback {
    fn write(&self, _: Protocol, d: &mut [u8; 8]) -> Result<()> {
        put_i32(
            d,
            0,
            si_to_i32("stroke_m", self.stroke_m, MICROMETRES_PER_M)?,
        );
        let e = to_wire(
            "effort_nm",
            self.effort_nm,
            MILLI,
            i16::MIN as i64,
            i16::MAX as i64,
        )?;
        put_i16(d, 4, e as i16);
        d[6] = self.status_bits;
        Ok(())
    }
    fn read(_: u32, _: u8, d: &[u8; 8], _: Protocol) -> Result<Self> {
        Ok(GripperFeedback {
            stroke_m: from_wire(get_i32(d, 0) as i64, MICROMETRES_PER_M),
            effort_nm: from_wire(get_i16(d, 4) as i64, MILLI),
            status_bits: d[6],
        })
    }
    fn to_fields(&self, _: Protocol, f: &mut Fields) {
        f.push("stroke_m", Value::Float(self.stroke_m));
        f.push("effort_nm", Value::Float(self.effort_nm));
        bits_to_fields(&GRIPPER_STATUS_BITS, self.status_bits, f);
    }
    fn from_fields(_: u8, f: &Fields, _: Protocol) -> Result<Self> {
        Ok(GripperFeedback {
            stroke_m: f.float("stroke_m")?,
            effort_nm: f.float("effort_nm")?,
            status_bits: bits_from_fields(&GRIPPER_STATUS_BITS, f)?,
        })
    }
}

/// Torque constants (N·m per A) the SDK applies to the 0x251-0x256 current: J1-J3, J4-J6.
pub const EFFORT_PER_AMP: [f64; 6] = [1.18125, 1.18125, 1.18125, 0.95844, 0.95844, 0.95844];

/// 0x251-0x256: per-joint driver report at high rate.
///
/// **Disputed units, decided.** Position: the piper_sdk docstring says "rad" for an int32, which
/// cannot be meant literally (one-radian steps); pyAgxArm scales it by 1e-3, so we read
/// **0.001 rad** (the vector `FF FF F9 2F` = -1.745 rad = -100°, a plausible J-angle, supports
/// it). Current: the protocol doc says u16, both SDKs decode **int16**; we follow the code
/// because a driver current has a sign (braking, gravity load reversing), and a u16 reading
/// would turn a small negative current into ~65 A.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct DriverHighSpeed {
    /// 1-6.
    pub joint: u8,
    /// int16 0.001 rad/s.
    pub speed_radps: f64,
    /// int16 0.001 A.
    pub current_a: f64,
    /// int32 0.001 rad.
    pub position_rad: f64,
}

impl DriverHighSpeed {
    /// The SDK's effort estimate: current × torque constant (J1-3: 1.18125, J4-6: 0.95844 N·m/A).
    /// A vendor Q&A says J1-3 need a further ×4 on fw <= S-V1.8-2; that is not applied here.
    pub fn effort_nm(&self) -> f64 {
        let k = EFFORT_PER_AMP[(self.joint.clamp(1, 6) - 1) as usize];
        self.current_a * k
    }
}

impl FrameBody for DriverHighSpeed {
    fn write(&self, _: Protocol, d: &mut [u8; 8]) -> Result<()> {
        let s = to_wire(
            "speed_radps",
            self.speed_radps,
            MILLI,
            i16::MIN as i64,
            i16::MAX as i64,
        )?;
        let c = to_wire(
            "current_a",
            self.current_a,
            MILLI,
            i16::MIN as i64,
            i16::MAX as i64,
        )?;
        put_i16(d, 0, s as i16);
        put_i16(d, 2, c as i16);
        put_i32(d, 4, si_to_i32("position_rad", self.position_rad, MILLI)?);
        Ok(())
    }
    fn read(_: u32, index: u8, d: &[u8; 8], _: Protocol) -> Result<Self> {
        Ok(DriverHighSpeed {
            joint: index + 1,
            speed_radps: from_wire(get_i16(d, 0) as i64, MILLI),
            current_a: from_wire(get_i16(d, 2) as i64, MILLI),
            position_rad: from_wire(get_i32(d, 4) as i64, MILLI),
        })
    }
    fn to_fields(&self, _: Protocol, f: &mut Fields) {
        f.push("speed_radps", Value::Float(self.speed_radps));
        f.push("current_a", Value::Float(self.current_a));
        f.push("position_rad", Value::Float(self.position_rad));
    }
    fn from_fields(index: u8, f: &Fields, _: Protocol) -> Result<Self> {
        Ok(DriverHighSpeed {
            joint: index + 1,
            speed_radps: f.float("speed_radps")?,
            current_a: f.float("current_a")?,
            position_rad: f.float("position_rad")?,
        })
    }
}

/// Bit names of 0x261-0x266 B5.
pub const DRIVER_STATUS_BITS: [&str; 8] = [
    "under_voltage",
    "motor_over_temp",
    "over_current",
    "driver_over_temp",
    "collision_protection",
    "driver_error",
    "enabled",
    "stall_protection",
];

/// 0x261-0x266: per-joint driver report at low rate.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct DriverLowSpeed {
    /// 1-6.
    pub joint: u8,
    /// u16 0.1 V.
    pub voltage_v: f64,
    /// int16 °C.
    pub driver_temp_c: i16,
    /// int8 °C.
    pub motor_temp_c: i8,
    pub status_bits: u8,
    /// u16 0.001 A (the small joints report 0).
    pub bus_current_a: f64,
}

impl DriverLowSpeed {
    /// B5 bit 6: the joint is enabled (what `EnablePiper` waits for).
    pub fn enabled(&self) -> bool {
        self.status_bits & (1 << 6) != 0
    }
}

impl FrameBody for DriverLowSpeed {
    fn write(&self, _: Protocol, d: &mut [u8; 8]) -> Result<()> {
        put_u16(
            d,
            0,
            to_wire("voltage_v", self.voltage_v, DECI, 0, u16::MAX as i64)? as u16,
        );
        put_i16(d, 2, self.driver_temp_c);
        d[4] = self.motor_temp_c as u8;
        d[5] = self.status_bits;
        let c = to_wire(
            "bus_current_a",
            self.bus_current_a,
            MILLI,
            0,
            u16::MAX as i64,
        )?;
        put_u16(d, 6, c as u16);
        Ok(())
    }
    fn read(_: u32, index: u8, d: &[u8; 8], _: Protocol) -> Result<Self> {
        Ok(DriverLowSpeed {
            joint: index + 1,
            voltage_v: from_wire(get_u16(d, 0) as i64, DECI),
            driver_temp_c: get_i16(d, 2),
            motor_temp_c: d[4] as i8,
            status_bits: d[5],
            bus_current_a: from_wire(get_u16(d, 6) as i64, MILLI),
        })
    }
    fn to_fields(&self, _: Protocol, f: &mut Fields) {
        f.push("voltage_v", Value::Float(self.voltage_v));
        f.push("driver_temp_c", Value::Int(self.driver_temp_c as i64));
        f.push("motor_temp_c", Value::Int(self.motor_temp_c as i64));
        bits_to_fields(&DRIVER_STATUS_BITS, self.status_bits, f);
        f.push("bus_current_a", Value::Float(self.bus_current_a));
    }
    fn from_fields(index: u8, f: &Fields, _: Protocol) -> Result<Self> {
        let dt = f.int("driver_temp_c")?;
        let mt = f.int("motor_temp_c")?;
        Ok(DriverLowSpeed {
            joint: index + 1,
            voltage_v: f.float("voltage_v")?,
            driver_temp_c: int_in("driver_temp_c", dt, i16::MIN as i64, i16::MAX as i64)? as i16,
            motor_temp_c: int_in("motor_temp_c", mt, i8::MIN as i64, i8::MAX as i64)? as i8,
            status_bits: bits_from_fields(&DRIVER_STATUS_BITS, f)?,
            bus_current_a: f.float("bus_current_a")?,
        })
    }
}

/// 0x473: a motor's angle limits and max speed (reply to 0x472 `angle_and_speed`).
///
/// **Disputed scale, decided.** Laid out as 0x474; the speed is read as **0.001 rad/s** like the
/// setter (piper_sdk docs), not pyAgxArm's 0.01: reading back what 0x474 wrote must give the same
/// number, and 0.01 would turn the factory 3000 into an implausible 30 rad/s.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct MotorLimits {
    pub motor: u8,
    pub max_angle_rad: f64,
    pub min_angle_rad: f64,
    pub max_speed_radps: f64,
}

impl FrameBody for MotorLimits {
    fn write(&self, _: Protocol, d: &mut [u8; 8]) -> Result<()> {
        let i16r = (i16::MIN as i64, i16::MAX as i64);
        d[0] = joint_motor("motor", self.motor as i64)?;
        put_i16(
            d,
            1,
            to_wire(
                "max_angle_rad",
                self.max_angle_rad,
                DECIDEG_PER_RAD,
                i16r.0,
                i16r.1,
            )? as i16,
        );
        put_i16(
            d,
            3,
            to_wire(
                "min_angle_rad",
                self.min_angle_rad,
                DECIDEG_PER_RAD,
                i16r.0,
                i16r.1,
            )? as i16,
        );
        put_u16(
            d,
            5,
            to_wire(
                "max_speed_radps",
                self.max_speed_radps,
                MILLI,
                0,
                u16::MAX as i64,
            )? as u16,
        );
        Ok(())
    }
    fn read(id: u32, _: u8, d: &[u8; 8], _: Protocol) -> Result<Self> {
        Ok(MotorLimits {
            motor: joint_motor_rx(id, d[0])?,
            max_angle_rad: from_wire(get_i16(d, 1) as i64, DECIDEG_PER_RAD),
            min_angle_rad: from_wire(get_i16(d, 3) as i64, DECIDEG_PER_RAD),
            max_speed_radps: from_wire(get_u16(d, 5) as i64, MILLI),
        })
    }
    fn to_fields(&self, _: Protocol, f: &mut Fields) {
        f.push("motor", Value::Int(self.motor as i64));
        f.push("max_angle_rad", Value::Float(self.max_angle_rad));
        f.push("min_angle_rad", Value::Float(self.min_angle_rad));
        f.push("max_speed_radps", Value::Float(self.max_speed_radps));
    }
    fn from_fields(_: u8, f: &Fields, _: Protocol) -> Result<Self> {
        Ok(MotorLimits {
            motor: joint_motor("motor", f.int("motor")?)?,
            max_angle_rad: f.float("max_angle_rad")?,
            min_angle_rad: f.float("min_angle_rad")?,
            max_speed_radps: f.float("max_speed_radps")?,
        })
    }
}

/// 0x47C: a motor's max acceleration (reply to 0x472 `acceleration`).
///
/// **Disputed scale, decided.** Read as **0.01 rad/s²**, the setter's (0x475) scale, so a
/// read-back equals what was written (piper_sdk's docstring says 0.001, pyAgxArm uses 0.01).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct MotorAccLimit {
    pub motor: u8,
    pub max_acc_radps2: f64,
}

impl FrameBody for MotorAccLimit {
    fn write(&self, _: Protocol, d: &mut [u8; 8]) -> Result<()> {
        d[0] = joint_motor("motor", self.motor as i64)?;
        put_u16(
            d,
            1,
            to_wire(
                "max_acc_radps2",
                self.max_acc_radps2,
                CENTI,
                0,
                u16::MAX as i64,
            )? as u16,
        );
        Ok(())
    }
    fn read(id: u32, _: u8, d: &[u8; 8], _: Protocol) -> Result<Self> {
        Ok(MotorAccLimit {
            motor: joint_motor_rx(id, d[0])?,
            max_acc_radps2: from_wire(get_u16(d, 1) as i64, CENTI),
        })
    }
    fn to_fields(&self, _: Protocol, f: &mut Fields) {
        f.push("motor", Value::Int(self.motor as i64));
        f.push("max_acc_radps2", Value::Float(self.max_acc_radps2));
    }
    fn from_fields(_: u8, f: &Fields, _: Protocol) -> Result<Self> {
        Ok(MotorAccLimit {
            motor: joint_motor("motor", f.int("motor")?)?,
            max_acc_radps2: f.float("max_acc_radps2")?,
        })
    }
}

/// 0x476: acknowledgement of a set command.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SetAck {
    /// Low byte of the acknowledged command's ID (0x71 for 0x471, 0x50 for a trajectory point).
    pub command_low: u8,
    /// B1 = 1: the zero point was set (only for 0x475 with B1 = 0xAE).
    pub zero_point_set: bool,
}

impl FrameBody for SetAck {
    fn write(&self, _: Protocol, d: &mut [u8; 8]) -> Result<()> {
        d[0] = self.command_low;
        d[1] = u8::from(self.zero_point_set);
        Ok(())
    }
    fn read(id: u32, _: u8, d: &[u8; 8], _: Protocol) -> Result<Self> {
        Ok(SetAck {
            command_low: d[0],
            zero_point_set: bool01(id, "zero_point_set", d[1])?,
        })
    }
    fn to_fields(&self, _: Protocol, f: &mut Fields) {
        f.push("command_low", Value::Int(self.command_low as i64));
        f.push("zero_point_set", Value::Bool(self.zero_point_set));
    }
    fn from_fields(_: u8, f: &Fields, _: Protocol) -> Result<Self> {
        Ok(SetAck {
            command_low: u8_field(f, "command_low")?,
            zero_point_set: f.boolean_or("zero_point_set", false)?,
        })
    }
}

/// 0x4AF from the arm: one piece of the firmware text (1-8 bytes).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct FirmwareChunk {
    pub len: u8,
    pub data: [u8; 8],
}

impl FirmwareChunk {
    pub fn bytes(&self) -> &[u8] {
        &self.data[..(self.len as usize).min(8)]
    }
    /// A chunk from up to 8 bytes.
    pub fn new(bytes: &[u8]) -> Result<FirmwareChunk> {
        if bytes.is_empty() || bytes.len() > 8 {
            return Err(CodecError::OutOfRange {
                field: "data",
                value: bytes.len() as f64,
                min: 1.0,
                max: 8.0,
            });
        }
        let mut data = [0u8; 8];
        data[..bytes.len()].copy_from_slice(bytes);
        Ok(FirmwareChunk {
            len: bytes.len() as u8,
            data,
        })
    }
}
