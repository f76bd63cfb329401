//! The firmware protocol variant, and the enums whose codes depend on it.

use super::error::{CodecError, Result};
use super::firmware::FirmwareVersion;

/// Which frame layouts the arm's firmware speaks.
///
/// The variant changes three things: the MIT frames 0x15A-0x15F (V2: 8-bit torque over ±8 N·m
/// and a 4-bit XOR checksum in B7; V3: 12-bit torque over ±16 N·m, no checksum), the MOVE M
/// code in 0x151 B1 and 0x2A1 B2 (V2: 4; V3: 6, with 4 reserved), and the mounting codes of
/// 0x151 B5 (V3 adds 4 = inverted). Sending the wrong MIT variant can produce dangerous motion,
/// so the variant is always derived from a parsed firmware version, never assumed.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Protocol {
    /// Firmware older than S-V1.8-8.
    V2,
    /// Firmware S-V1.8-8 and later.
    V3,
}

impl Protocol {
    /// The first firmware that speaks V3.
    pub const V3_SINCE: FirmwareVersion = FirmwareVersion {
        major: 1,
        minor: 8,
        patch: 8,
    };

    pub fn from_firmware(version: FirmwareVersion) -> Protocol {
        if version >= Self::V3_SINCE {
            Protocol::V3
        } else {
            Protocol::V2
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Protocol::V2 => "v2",
            Protocol::V3 => "v3",
        }
    }
}

/// 0x151 B1 (commanded) and 0x2A1 B2 (reported) motion mode.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum MoveMode {
    /// MOVE P: point to point in Cartesian space.
    P,
    /// MOVE J: joint space (what the bridge streams).
    J,
    /// MOVE L: linear.
    L,
    /// MOVE C: circular.
    C,
    /// MOVE M: MIT pass-through (fw >= 1.5-2). Code 4 on V2, 6 on V3.
    Mit,
    /// MOVE CPV (fw >= 1.8-1).
    Cpv,
}

impl MoveMode {
    pub const ALL: [MoveMode; 6] = [
        MoveMode::P,
        MoveMode::J,
        MoveMode::L,
        MoveMode::C,
        MoveMode::Mit,
        MoveMode::Cpv,
    ];

    pub fn code(self, protocol: Protocol) -> u8 {
        match (self, protocol) {
            (MoveMode::P, _) => 0,
            (MoveMode::J, _) => 1,
            (MoveMode::L, _) => 2,
            (MoveMode::C, _) => 3,
            (MoveMode::Mit, Protocol::V2) => 4,
            (MoveMode::Mit, Protocol::V3) => 6,
            (MoveMode::Cpv, _) => 5,
        }
    }

    pub fn from_code(code: u8, protocol: Protocol) -> Option<MoveMode> {
        Self::ALL.into_iter().find(|m| m.code(protocol) == code)
    }

    pub fn name(self) -> &'static str {
        match self {
            MoveMode::P => "p",
            MoveMode::J => "j",
            MoveMode::L => "l",
            MoveMode::C => "c",
            MoveMode::Mit => "mit",
            MoveMode::Cpv => "cpv",
        }
    }

    pub fn from_name(name: &str) -> Option<MoveMode> {
        Self::ALL.into_iter().find(|m| m.name() == name)
    }

    pub fn decode(id: u32, field: &'static str, code: u8, protocol: Protocol) -> Result<MoveMode> {
        Self::from_code(code, protocol).ok_or(CodecError::InvalidEnum {
            id,
            field,
            value: code,
        })
    }
}

/// 0x151 B5: how the arm is mounted.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Mounting {
    /// 0: "invalid" in the vendor docs, i.e. leave the setting as it is (the SDK default).
    Unchanged,
    Upright,
    SideLeft,
    SideRight,
    /// V3 only.
    Inverted,
}

impl Mounting {
    pub const ALL: [Mounting; 5] = [
        Mounting::Unchanged,
        Mounting::Upright,
        Mounting::SideLeft,
        Mounting::SideRight,
        Mounting::Inverted,
    ];

    pub fn code(self) -> u8 {
        match self {
            Mounting::Unchanged => 0,
            Mounting::Upright => 1,
            Mounting::SideLeft => 2,
            Mounting::SideRight => 3,
            Mounting::Inverted => 4,
        }
    }

    pub fn exists_in(self, protocol: Protocol) -> bool {
        self != Mounting::Inverted || protocol == Protocol::V3
    }

    pub fn from_code(code: u8, protocol: Protocol) -> Option<Mounting> {
        Self::ALL
            .into_iter()
            .find(|m| m.code() == code && m.exists_in(protocol))
    }

    pub fn name(self) -> &'static str {
        match self {
            Mounting::Unchanged => "unchanged",
            Mounting::Upright => "upright",
            Mounting::SideLeft => "side_left",
            Mounting::SideRight => "side_right",
            Mounting::Inverted => "inverted",
        }
    }

    pub fn from_name(name: &str) -> Option<Mounting> {
        Self::ALL.into_iter().find(|m| m.name() == name)
    }
}
