//! The arm-state aggregator: assembles the separate feedback frames into one state, and keeps
//! the receive time of every piece so the bridge can tell stale feedback.
//!
//! Feed it every received frame (`feed(id, data, t)`, `t` in seconds on any monotonic clock);
//! read a [`ArmState`] snapshot with `state(now)`, where every field carries its age
//! `now - t_received`. A value assembled from several frames (the six joints come in three
//! frames, the pose in three) is as old as its oldest frame and appears only once all of them
//! have arrived. Ages are not clamped: a negative age means `now` is behind the feed's clock.

use super::commands::{CrashLevels, GripperPendant};
use super::error::{CodecError, Result};
use super::feedback::*;
use super::firmware::{FirmwareAssembler, FirmwareVersion};
use super::frame::{decode, Decoded, Frame};
use super::protocol::Protocol;
use super::units::finite;

/// A value with its age in seconds.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Aged<T> {
    pub value: T,
    pub age_s: f64,
}

#[derive(Clone, Copy, Debug, PartialEq)]
struct Stamped<T> {
    value: T,
    t: f64,
}

impl<T: Copy> Stamped<T> {
    fn aged(&self, now: f64) -> Aged<T> {
        Aged {
            value: self.value,
            age_s: now - self.t,
        }
    }
}

fn aged<T: Copy>(s: &Option<Stamped<T>>, now: f64) -> Option<Aged<T>> {
    s.as_ref().map(|s| s.aged(now))
}

/// Combine pair frames into one value, as old as the oldest part.
fn combine3(parts: &[Option<Stamped<[f64; 2]>>; 3], now: f64) -> Option<Aged<[f64; 6]>> {
    let mut v = [0.0; 6];
    let mut oldest = f64::INFINITY;
    for (i, p) in parts.iter().enumerate() {
        let p = p.as_ref()?;
        v[2 * i] = p.value[0];
        v[2 * i + 1] = p.value[1];
        oldest = oldest.min(p.t);
    }
    Some(Aged {
        value: v,
        age_s: now - oldest,
    })
}

/// What `feed` did with a frame.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum FeedOutcome {
    /// A feedback frame updated the state.
    Updated,
    /// A frame of ours that carries no arm state (a command seen on the bus, the 0x4AF query).
    Ignored,
    /// Not a frame we decode: counted.
    NotOurs,
}

/// Counters of everything fed.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct FeedCounters {
    pub frames: u64,
    pub updated: u64,
    pub ignored: u64,
    pub not_ours: u64,
    pub decode_errors: u64,
}

/// One snapshot of the arm's state; `None` = never received.
#[derive(Clone, Debug, PartialEq)]
pub struct ArmState {
    /// 0x2A5-0x2A7, rad.
    pub joints_rad: Option<Aged<[f64; 6]>>,
    /// 0x2A2-0x2A4: x, y, z (m), rx, ry, rz (rad).
    pub end_pose: Option<Aged<[f64; 6]>>,
    pub gripper: Option<Aged<GripperFeedback>>,
    pub status: Option<Aged<ArmStatus>>,
    /// Index 0 = J1.
    pub driver_high: [Option<Aged<DriverHighSpeed>>; 6],
    pub driver_low: [Option<Aged<DriverLowSpeed>>; 6],
    pub motor_limits: [Option<Aged<MotorLimits>>; 6],
    pub motor_acc_limits: [Option<Aged<MotorAccLimit>>; 6],
    pub crash_levels: Option<Aged<CrashLevels>>,
    pub gripper_pendant: Option<Aged<GripperPendant>>,
    pub last_ack: Option<Aged<SetAck>>,
    pub firmware: Option<Aged<FirmwareVersion>>,
    pub counters: FeedCounters,
    pub last_error: Option<CodecError>,
}

impl ArmState {
    /// Per-joint enable bits (0x261-0x266 B5 bit 6), with their ages; `None` per joint not seen.
    pub fn enabled(&self) -> [Option<Aged<bool>>; 6] {
        self.driver_low.map(|d| {
            d.map(|d| Aged {
                value: d.value.enabled(),
                age_s: d.age_s,
            })
        })
    }

    /// All six joints have reported enabled (what the SDK's enable loop waits for).
    pub fn all_enabled(&self) -> bool {
        self.enabled()
            .iter()
            .all(|e| matches!(e, Some(a) if a.value))
    }
}

/// Assembles feedback frames into an [`ArmState`].
#[derive(Clone, Debug)]
pub struct ArmStateAggregator {
    protocol: Protocol,
    joints: [Option<Stamped<[f64; 2]>>; 3],
    end_pose: [Option<Stamped<[f64; 2]>>; 3],
    gripper: Option<Stamped<GripperFeedback>>,
    status: Option<Stamped<ArmStatus>>,
    driver_high: [Option<Stamped<DriverHighSpeed>>; 6],
    driver_low: [Option<Stamped<DriverLowSpeed>>; 6],
    motor_limits: [Option<Stamped<MotorLimits>>; 6],
    motor_acc_limits: [Option<Stamped<MotorAccLimit>>; 6],
    crash_levels: Option<Stamped<CrashLevels>>,
    gripper_pendant: Option<Stamped<GripperPendant>>,
    last_ack: Option<Stamped<SetAck>>,
    firmware: Option<Stamped<FirmwareVersion>>,
    firmware_assembler: FirmwareAssembler,
    counters: FeedCounters,
    last_error: Option<CodecError>,
}

impl ArmStateAggregator {
    /// `protocol` matters for 0x2A1 (the MOVE M code); until the firmware is known, V2 is the
    /// safe reading (V3's only differences in feedback are the M code 6 and mounting 4).
    pub fn new(protocol: Protocol) -> ArmStateAggregator {
        ArmStateAggregator {
            protocol,
            joints: [None; 3],
            end_pose: [None; 3],
            gripper: None,
            status: None,
            driver_high: [None; 6],
            driver_low: [None; 6],
            motor_limits: [None; 6],
            motor_acc_limits: [None; 6],
            crash_levels: None,
            gripper_pendant: None,
            last_ack: None,
            firmware: None,
            firmware_assembler: FirmwareAssembler::default(),
            counters: FeedCounters::default(),
            last_error: None,
        }
    }

    pub fn protocol(&self) -> Protocol {
        self.protocol
    }

    /// Switch protocol (e.g. once the firmware version is known).
    pub fn set_protocol(&mut self, protocol: Protocol) {
        self.protocol = protocol;
    }

    pub fn counters(&self) -> FeedCounters {
        self.counters
    }

    /// Forget a partial firmware reply (call when sending the 0x4AF query).
    pub fn reset_firmware(&mut self) {
        self.firmware_assembler.reset();
        self.firmware = None;
    }

    /// Feed one received frame. A decode error is counted, kept as `last_error`, returned, and
    /// leaves the state untouched.
    pub fn feed(&mut self, id: u32, data: &[u8], t: f64) -> Result<FeedOutcome> {
        self.counters.frames += 1;
        let result = finite("timestamp", t).and_then(|t| {
            let decoded = decode(id, data, self.protocol)?;
            Ok(self.apply(decoded, t))
        });
        match &result {
            Ok(FeedOutcome::Updated) => self.counters.updated += 1,
            Ok(FeedOutcome::Ignored) => self.counters.ignored += 1,
            Ok(FeedOutcome::NotOurs) => self.counters.not_ours += 1,
            Err(e) => {
                self.counters.decode_errors += 1;
                self.last_error = Some(e.clone());
            }
        }
        result
    }

    fn apply(&mut self, decoded: Decoded, t: f64) -> FeedOutcome {
        let frame = match decoded {
            Decoded::NotOurs => return FeedOutcome::NotOurs,
            Decoded::Frame(f) => f,
        };
        // Decoded frames carry valid indices; `min` only keeps a hand-made frame in bounds.
        let pair = |i: u8| (i as usize).min(2);
        let joint = |j: u8| (j.saturating_sub(1) as usize).min(5);
        match frame {
            Frame::Joints(p) => self.joints[pair(p.pair)] = Some(Stamped { value: p.q_rad, t }),
            Frame::EndPose(p) => self.end_pose[pair(p.part)] = Some(Stamped { value: p.values, t }),
            Frame::Gripper(g) => self.gripper = Some(Stamped { value: g, t }),
            Frame::ArmStatus(s) => self.status = Some(Stamped { value: s, t }),
            Frame::DriverHighSpeed(d) => {
                self.driver_high[joint(d.joint)] = Some(Stamped { value: d, t })
            }
            Frame::DriverLowSpeed(d) => {
                self.driver_low[joint(d.joint)] = Some(Stamped { value: d, t })
            }
            Frame::MotorLimits(m) => {
                self.motor_limits[joint(m.motor)] = Some(Stamped { value: m, t })
            }
            Frame::MotorAccLimit(m) => {
                self.motor_acc_limits[joint(m.motor)] = Some(Stamped { value: m, t })
            }
            Frame::CrashLevels(c) => self.crash_levels = Some(Stamped { value: c, t }),
            Frame::GripperPendant(g) => self.gripper_pendant = Some(Stamped { value: g, t }),
            Frame::SetAck(a) => self.last_ack = Some(Stamped { value: a, t }),
            Frame::FirmwareChunk(c) => {
                if let Some(v) = self.firmware_assembler.push(c.bytes(), t) {
                    self.firmware = Some(Stamped { value: v, t });
                }
            }
            _ => return FeedOutcome::Ignored,
        }
        FeedOutcome::Updated
    }

    /// A snapshot with every field's age relative to `now`.
    pub fn state(&self, now: f64) -> ArmState {
        ArmState {
            joints_rad: combine3(&self.joints, now),
            end_pose: combine3(&self.end_pose, now),
            gripper: aged(&self.gripper, now),
            status: aged(&self.status, now),
            driver_high: self.driver_high.map(|s| s.map(|s| s.aged(now))),
            driver_low: self.driver_low.map(|s| s.map(|s| s.aged(now))),
            motor_limits: self.motor_limits.map(|s| s.map(|s| s.aged(now))),
            motor_acc_limits: self.motor_acc_limits.map(|s| s.map(|s| s.aged(now))),
            crash_levels: aged(&self.crash_levels, now),
            gripper_pendant: aged(&self.gripper_pendant, now),
            last_ack: aged(&self.last_ack, now),
            firmware: aged(&self.firmware, now),
            counters: self.counters,
            last_error: self.last_error.clone(),
        }
    }
}
