//! Every recorded piper-sdk 0.6.2 byte vector (docs/piper_can.md, "Where the test vectors come
//! from"), encoded and decoded.

use super::*;

fn hex(s: &str) -> Vec<u8> {
    s.split_whitespace()
        .map(|b| u8::from_str_radix(b, 16).unwrap())
        .collect()
}

fn md(millideg: f64) -> f64 {
    millideg / units::MILLIDEG_PER_RAD
}

/// Field sets equal, floats within `tol`.
fn assert_fields_close(a: &Fields, b: &Fields, tol: f64) {
    assert_eq!(a.len(), b.len(), "{a:?} vs {b:?}");
    for ((ka, va), (kb, vb)) in a.iter().zip(b.iter()) {
        assert_eq!(ka, kb);
        match (va, vb) {
            (Value::Float(x), Value::Float(y)) => assert!((x - y).abs() <= tol, "{ka}: {x} vs {y}"),
            (Value::Floats(x), Value::Floats(y)) => {
                for (x, y) in x.iter().zip(y) {
                    assert!((x - y).abs() <= tol, "{ka}: {x} vs {y}");
                }
            }
            _ => assert_eq!(va, vb, "{ka}"),
        }
    }
}

/// `frame` encodes to `id`/`data`, and `data` decodes to (nearly) `frame` and re-encodes exactly.
#[track_caller]
fn check_tol(frame: Frame, p: Protocol, id: u32, data: &str, tol: f64) {
    let raw = frame.encode(p).unwrap();
    assert_eq!(raw.id, id, "{frame:?}");
    assert_eq!(raw.bytes(), hex(data).as_slice(), "{frame:?}");
    let Decoded::Frame(back) = decode(id, &hex(data), p).unwrap() else {
        panic!("0x{id:03X} not ours")
    };
    assert_eq!(back.kind(), frame.kind());
    assert_eq!(back.id(), id);
    assert_fields_close(&back.to_fields(p), &frame.to_fields(p), tol);
    assert_eq!(back.encode(p).unwrap(), raw);
}

#[track_caller]
fn check(frame: Frame, id: u32, data: &str) {
    check_tol(frame, Protocol::V2, id, data, 1e-9);
}

#[track_caller]
fn decoded(id: u32, data: &str) -> Frame {
    match decode(id, &hex(data), Protocol::V2).unwrap() {
        Decoded::Frame(f) => f,
        Decoded::NotOurs => panic!("0x{id:03X} not ours"),
    }
}

#[test]
fn connect_queries() {
    for m in 1..=6u8 {
        let q = |kind| Frame::LimitQuery(LimitQuery { motor: m, kind });
        check(
            q(LimitQueryKind::AngleAndSpeed),
            0x472,
            &format!("0{m} 01 00 00 00 00 00 00"),
        );
        check(
            q(LimitQueryKind::Acceleration),
            0x472,
            &format!("0{m} 02 00 00 00 00 00 00"),
        );
    }
    check(Frame::FirmwareQuery, 0x4AF, "01 00 00 00 00 00 00 00");
}

#[test]
fn enable_disable() {
    let e = |motor, action| Frame::MotorEnable(MotorEnable { motor, action });
    check(e(7, EnableAction::Enable), 0x471, "07 02 00 00 00 00 00 00");
    check(
        e(0xFF, EnableAction::Enable),
        0x471,
        "FF 02 00 00 00 00 00 00",
    );
    check(
        e(7, EnableAction::Disable),
        0x471,
        "07 01 00 00 00 00 00 00",
    );
}

#[test]
fn estop_and_reset() {
    check(
        Frame::MotionCtrl(MotionCtrl::estop(EStop::QuickStop)),
        0x150,
        "01 00 00 00 00 00 00 00",
    );
    check(
        Frame::MotionCtrl(MotionCtrl::estop(EStop::Resume)),
        0x150,
        "02 00 00 00 00 00 00 00",
    );
}

#[test]
fn mode_ctrl() {
    let pv = MitMode::PositionVelocity;
    check(
        Frame::ModeCtrl(ModeCtrl::can_move_j(100, pv)),
        0x151,
        "01 01 64 00 00 00 00 00",
    );
    check(
        Frame::ModeCtrl(ModeCtrl::can_move_j(50, pv)),
        0x151,
        "01 01 32 00 00 00 00 00",
    );
    check(
        Frame::ModeCtrl(ModeCtrl::can_move_j(100, MitMode::Mit)),
        0x151,
        "01 01 64 AD 00 00 00 00",
    );
    let mit = Frame::ModeCtrl(ModeCtrl {
        move_mode: MoveMode::Mit,
        ..ModeCtrl::can_move_j(0, MitMode::Mit)
    });
    check_tol(mit, Protocol::V2, 0x151, "01 04 00 AD 00 00 00 00", 0.0);
    // V3 moves MOVE M to 6 and reserves 4.
    check_tol(mit, Protocol::V3, 0x151, "01 06 00 AD 00 00 00 00", 0.0);
    assert!(matches!(
        decode(0x151, &hex("01 04 00 AD 00 00 00 00"), Protocol::V3),
        Err(CodecError::InvalidEnum {
            field: "move_mode",
            value: 4,
            ..
        })
    ));
    assert!(matches!(
        decode(0x151, &hex("01 06 00 AD 00 00 00 00"), Protocol::V2),
        Err(CodecError::InvalidEnum {
            field: "move_mode",
            value: 6,
            ..
        })
    ));
}

fn joint_frames(q: [f64; 6]) -> [Frame; 3] {
    std::array::from_fn(|i| {
        Frame::JointTarget(JointPair {
            pair: i as u8,
            q_rad: [q[2 * i], q[2 * i + 1]],
        })
    })
}

#[test]
fn joint_ctrl() {
    let cases: [([f64; 6], [&str; 3]); 3] = [
        (
            [10000.0, 45000.0, -30000.0, 90000.0, -60500.0, 120000.0].map(md),
            [
                "00 00 27 10 00 00 AF C8",
                "FF FF 8A D0 00 01 5F 90",
                "FF FF 13 AC 00 01 D4 C0",
            ],
        ),
        (
            [10000.0, 20000.0, -30000.0, 0.0, 45000.0, -90000.0].map(md),
            [
                "00 00 27 10 00 00 4E 20",
                "FF FF 8A D0 00 00 00 00",
                "00 00 AF C8 FF FE A0 70",
            ],
        ),
        (
            // Radians straight from the demo: 0.2 rad = 11459.16 → 11459.
            [0.2, 0.2, -0.2, 0.3, -0.2, 0.5],
            [
                "00 00 2C C3 00 00 2C C3",
                "FF FF D3 3D 00 00 43 25",
                "FF FF D3 3D 00 00 6F E8",
            ],
        ),
    ];
    for (q, data) in cases {
        for (i, f) in joint_frames(q).into_iter().enumerate() {
            check_tol(
                f,
                Protocol::V2,
                0x155 + i as u32,
                data[i],
                0.5 / units::MILLIDEG_PER_RAD + 1e-12,
            );
        }
    }
}

fn pose_frames(v: [f64; 6]) -> [Frame; 3] {
    // Wire integers: x, y, z in 0.001 mm; rx, ry, rz in 0.001°.
    let si = [
        v[0] / 1e6,
        v[1] / 1e6,
        v[2] / 1e6,
        md(v[3]),
        md(v[4]),
        md(v[5]),
    ];
    std::array::from_fn(|i| {
        Frame::EndPoseTarget(EndPosePart {
            part: i as u8,
            values: [si[2 * i], si[2 * i + 1]],
        })
    })
}

#[test]
fn end_pose_ctrl() {
    let cases = [
        (
            [57000.0, 0.0, 215000.0, 0.0, 85000.0, 0.0],
            [
                "00 00 DE A8 00 00 00 00",
                "00 03 47 D8 00 00 00 00",
                "00 01 4C 08 00 00 00 00",
            ],
        ),
        (
            [-150000.0, 123456.0, 300000.0, -179999.0, 45000.0, -90000.0],
            [
                "FF FD B6 10 00 01 E2 40",
                "00 04 93 E0 FF FD 40 E1",
                "00 00 AF C8 FF FE A0 70",
            ],
        ),
    ];
    for (v, data) in cases {
        for (i, f) in pose_frames(v).into_iter().enumerate() {
            check(f, 0x152 + i as u32, data[i]);
        }
    }
}

#[test]
fn gripper_ctrl() {
    let g = |stroke_m, effort_nm, enable, set_zero| {
        Frame::GripperCtrl(GripperCtrl {
            stroke_m,
            effort_nm,
            enable,
            set_zero,
        })
    };
    check(
        g(0.05, 1.0, GripperEnable::Enable, false),
        0x159,
        "00 00 C3 50 03 E8 01 00",
    );
    check(
        g(0.0, 1.0, GripperEnable::Disable, true),
        0x159,
        "00 00 00 00 03 E8 00 AE",
    );
    check(
        g(0.07, 5.0, GripperEnable::EnableClearErrors, false),
        0x159,
        "00 01 11 70 13 88 03 00",
    );
}

fn mit(joint: u8, pos_rad: f64, vel_radps: f64, kp: f64, kd: f64, torque_nm: f64) -> Frame {
    Frame::Mit(MitCommand {
        joint,
        pos_rad,
        vel_radps,
        kp,
        kd,
        torque_nm,
    })
}

#[test]
fn mit_v2_and_v3() {
    // Decoding returns the step centre, so compare within one quantisation step.
    let step = 0.13; // the coarsest: kp, 500/4095
    check_tol(
        mit(1, 0.0, 0.0, 10.0, 0.8, 0.0),
        Protocol::V2,
        0x15A,
        "7F FF 7F F0 51 94 77 FD",
        step,
    );
    check_tol(
        mit(6, -0.5, 0.0, 10.0, 0.8, 0.0),
        Protocol::V2,
        0x15F,
        "7A E0 7F F0 51 94 77 F7",
        step,
    );
    check_tol(
        mit(3, 1.0, 2.0, 50.0, 1.5, 1.0),
        Protocol::V2,
        0x15C,
        "8A 3C 85 A1 99 A6 58 F5",
        step,
    );
    check_tol(
        mit(1, 0.0, 0.0, 10.0, 0.8, 0.0),
        Protocol::V3,
        0x15A,
        "7F FF 7F F0 51 94 77 FF",
        step,
    );
}

#[test]
fn mit_checksum_and_range_errors() {
    let mut bad = hex("7F FF 7F F0 51 94 77 FD");
    bad[7] ^= 0x01;
    assert_eq!(
        decode(0x15A, &bad, Protocol::V2),
        Err(CodecError::BadChecksum {
            id: 0x15A,
            expected: 0xD,
            got: 0xC
        })
    );
    // The same bytes are a valid V3 frame (no checksum there).
    assert!(decode(0x15A, &bad, Protocol::V3).is_ok());
    // ±8 N·m on V2, ±16 on V3; the SDK would wrap 12-bit fields silently.
    assert!(matches!(
        mit(1, 0.0, 0.0, 10.0, 0.8, 9.0).encode(Protocol::V2),
        Err(CodecError::OutOfRange {
            field: "torque_nm",
            ..
        })
    ));
    assert!(mit(1, 0.0, 0.0, 10.0, 0.8, 9.0)
        .encode(Protocol::V3)
        .is_ok());
    assert!(matches!(
        mit(1, 0.0, 46.0, 10.0, 0.8, 0.0).encode(Protocol::V3),
        Err(CodecError::OutOfRange {
            field: "vel_radps",
            ..
        })
    ));
    assert!(matches!(
        mit(1, f64::NAN, 0.0, 10.0, 0.8, 0.0).encode(Protocol::V3),
        Err(CodecError::NonFinite { field: "pos_rad" })
    ));
}

#[test]
fn joint_and_motor_config() {
    let jc = |motor, set_zero, apply_acc, max_acc_radps2| {
        Frame::JointConfig(JointConfig {
            motor,
            set_zero,
            apply_acc,
            max_acc_radps2,
            clear_errors: false,
        })
    };
    check(jc(7, true, false, None), 0x475, "07 AE 00 7F FF 00 00 00");
    check(
        jc(2, false, true, Some(3.0)),
        0x475,
        "02 00 AE 01 2C 00 00 00",
    );
    let deg = |d: f64| d.to_radians();
    let ml = |motor, max, min, spd| {
        Frame::MotorLimitSet(MotorLimitSet {
            motor,
            max_angle_rad: max,
            min_angle_rad: min,
            max_speed_radps: spd,
        })
    };
    check(
        ml(1, Some(deg(150.0)), Some(deg(-150.0)), Some(3.0)),
        0x474,
        "01 05 DC FA 24 0B B8 00",
    );
    check(
        ml(6, None, None, Some(3.0)),
        0x474,
        "06 7F FF 7F FF 0B B8 00",
    );
    assert!(matches!(
        ml(1, None, None, Some(3.1)).encode(Protocol::V2),
        Err(CodecError::OutOfRange {
            field: "max_speed_radps",
            ..
        })
    ));
}

#[test]
fn param_and_misc_config() {
    check(
        Frame::ParamConfig(ParamConfig::query(ParamQuery::EndVelAcc)),
        0x477,
        "01 00 00 00 03 00 00 00",
    );
    check(
        Frame::ParamConfig(ParamConfig {
            payload_valid: true,
            payload: EndPayload::Half,
            ..ParamConfig::query(ParamQuery::None)
        }),
        0x477,
        "00 00 00 AE 01 00 00 00",
    );
    check(
        Frame::EndVelAccSet(EndVelAccSet {
            linear_vel_mps: None,
            angular_vel_radps: None,
            linear_acc_mps2: None,
            angular_acc_radps2: None,
        }),
        0x479,
        "7F FF 7F FF 7F FF 7F FF",
    );
    check(
        Frame::CrashLevelSet(CrashLevels {
            levels: [1, 2, 3, 4, 5, 8],
        }),
        0x47A,
        "01 02 03 04 05 08 00 00",
    );
    check(
        Frame::GripperPendantSet(GripperPendant {
            pendant_gain_percent: 100,
            max_stroke_mm: 70,
            pendant_friction: 1,
        }),
        0x47D,
        "64 46 01 00 00 00 00 00",
    );
    let link = |role| {
        Frame::LinkConfig(LinkConfig {
            role,
            feedback_offset: IdOffset::Base,
            ctrl_offset: IdOffset::Base,
            linkage_offset: IdOffset::Base,
        })
    };
    check(link(LinkRole::Leader), 0x470, "FA 00 00 00 00 00 00 00");
    check(link(LinkRole::Follower), 0x470, "FC 00 00 00 00 00 00 00");
    check(
        Frame::MoveCUpdate(MoveCUpdate {
            point: MoveCPoint::Middle,
        }),
        0x158,
        "02 00 00 00 00 00 00 00",
    );
    check(
        Frame::LeaderHome(LeaderHomeRequest {
            mode: LeaderHome::LeaderHome,
        }),
        0x191,
        "01 01 01 00 00 00 00 00",
    );
}

#[test]
fn decode_status() {
    let Frame::ArmStatus(s) = decoded(0x2A1, "01 00 01 00 00 00 02 01") else {
        panic!()
    };
    assert_eq!(s.ctrl_mode, FeedbackCtrlMode::CanCommand);
    assert_eq!(s.arm_status, ArmStatusCode::Normal);
    assert_eq!(s.mode_feed, MoveMode::J);
    assert_eq!(s.err_code, 0x0201);
    assert!(s.target_reached);
    assert!(s.angle_limit(2) && !s.angle_limit(1));
    assert!(s.comm_error(1) && !s.comm_error(2));
    assert_eq!(
        Frame::ArmStatus(s).encode(Protocol::V2).unwrap().bytes(),
        hex("01 00 01 00 00 00 02 01")
    );
}

#[test]
fn decode_joints_and_gripper() {
    let Frame::Joints(j) = decoded(0x2A6, "FF FF 8A D0 00 01 5F 90") else {
        panic!()
    };
    assert_eq!(j.pair, 1);
    assert!((j.q_rad[0] - (-30f64).to_radians()).abs() < 1e-12);
    assert!((j.q_rad[1] - 90f64.to_radians()).abs() < 1e-12);
    let Frame::Gripper(g) = decoded(0x2A8, "00 00 C3 50 03 E8 40 00") else {
        panic!()
    };
    assert_eq!((g.stroke_m, g.effort_nm), (0.05, 1.0));
    assert!(g.enabled());
}

#[test]
fn decode_driver_reports() {
    let Frame::DriverHighSpeed(h) = decoded(0x251, "FB 2E 01 F4 FF FF F9 2F") else {
        panic!()
    };
    assert_eq!(h.joint, 1);
    assert_eq!(
        (h.speed_radps, h.current_a, h.position_rad),
        (-1.234, 0.5, -1.745)
    );
    assert!((h.effort_nm() - 0.590625).abs() < 1e-12);
    let Frame::DriverLowSpeed(l) = decoded(0x261, "00 F6 00 23 1E 40 00 96") else {
        panic!()
    };
    assert_eq!(l.voltage_v, 24.6);
    assert_eq!((l.driver_temp_c, l.motor_temp_c), (35, 30));
    assert!(l.enabled());
    assert_eq!(l.bus_current_a, 0.15);
    assert_eq!(l.status_bits, 0x40);
}

#[test]
fn decode_limits_and_firmware() {
    let Frame::MotorLimits(m) = decoded(0x473, "01 05 DC FA 24 0B B8 00") else {
        panic!()
    };
    assert_eq!(m.motor, 1);
    assert!((m.max_angle_rad - 150f64.to_radians()).abs() < 1e-12);
    assert!((m.min_angle_rad + 150f64.to_radians()).abs() < 1e-12);
    assert_eq!(m.max_speed_radps, 3.0);
    let Frame::FirmwareChunk(c) = decoded(0x4AF, "53 2D 56 31 2E 36 2D 33") else {
        panic!()
    };
    assert_eq!(
        FirmwareVersion::from_reply_bytes(c.bytes()),
        Some(FirmwareVersion {
            major: 1,
            minor: 6,
            patch: 3
        })
    );
    assert_eq!(
        Protocol::from_firmware(FirmwareVersion::parse("S-V1.6-3").unwrap()),
        Protocol::V2
    );
    assert_eq!(
        Protocol::from_firmware(FirmwareVersion::parse("S-V1.8-7").unwrap()),
        Protocol::V2
    );
    assert_eq!(
        Protocol::from_firmware(FirmwareVersion::parse("S-V1.8-8").unwrap()),
        Protocol::V3
    );
    assert_eq!(
        Protocol::from_firmware(FirmwareVersion::parse("S-V2.0-0").unwrap()),
        Protocol::V3
    );
}

#[test]
fn replies_read_back_what_was_written() {
    let Frame::CrashLevels(c) = decoded(0x47B, "01 02 03 04 05 08 00 00") else {
        panic!()
    };
    assert_eq!(c.levels, [1, 2, 3, 4, 5, 8]);
    let Frame::GripperPendant(g) = decoded(0x47E, "64 46 01 00 00 00 00 00") else {
        panic!()
    };
    assert_eq!(
        (g.pendant_gain_percent, g.max_stroke_mm, g.pendant_friction),
        (100, 70, 1)
    );
    let Frame::MotorAccLimit(a) = decoded(0x47C, "02 01 2C 00 00 00 00 00") else {
        panic!()
    };
    assert_eq!((a.motor, a.max_acc_radps2), (2, 3.0));
}

#[test]
fn not_ours_and_malformed() {
    for id in [
        0x478,
        0x481,
        0x486,
        0x2AA,
        0x2AC,
        0x2B1,
        0x2C8,
        0x160,
        0x121,
        0x181,
        0x7FF,
        0x1234_5678,
    ] {
        assert_eq!(
            decode(id, &[0; 8], Protocol::V2),
            Ok(Decoded::NotOurs),
            "0x{id:X}"
        );
        assert!(!is_ours(id));
    }
    assert_eq!(
        decode(0x2A5, &[0; 7], Protocol::V2),
        Err(CodecError::WrongLength {
            id: 0x2A5,
            min: 8,
            max: 8,
            got: 7
        })
    );
    assert!(matches!(
        decode(0x4AF, &[], Protocol::V2),
        Err(CodecError::WrongLength { .. })
    ));
    assert!(matches!(
        decode(0x2A1, &hex("01 10 01 00 00 00 00 00"), Protocol::V2),
        Err(CodecError::InvalidEnum {
            field: "arm_status",
            value: 0x10,
            ..
        })
    ));
    assert!(matches!(
        decode(0x159, &hex("00 00 00 00 00 00 01 AD"), Protocol::V2),
        Err(CodecError::InvalidEnum {
            field: "set_zero",
            ..
        })
    ));
    assert!(decode(0x159, &hex("00 00 00 00 00 00 01 AD"), Protocol::V2)
        .unwrap_err()
        .is_decode_error());
}

#[test]
fn out_of_range_is_an_error_never_a_wrap() {
    let g = |stroke_m, effort_nm| {
        Frame::GripperCtrl(GripperCtrl {
            stroke_m,
            effort_nm,
            enable: GripperEnable::Enable,
            set_zero: false,
        })
    };
    assert!(matches!(
        g(0.05, 5.001).encode(Protocol::V2),
        Err(CodecError::OutOfRange {
            field: "effort_nm",
            ..
        })
    ));
    assert!(matches!(
        g(-0.001, 1.0).encode(Protocol::V2),
        Err(CodecError::OutOfRange {
            field: "stroke_m",
            ..
        })
    ));
    let q = Frame::JointTarget(JointPair {
        pair: 0,
        q_rad: [40_000.0, 0.0],
    }); // > i32 in 0.001°
    assert!(matches!(
        q.encode(Protocol::V2),
        Err(CodecError::OutOfRange { field: "q_rad", .. })
    ));
    let q = Frame::JointTarget(JointPair {
        pair: 0,
        q_rad: [0.0, f64::INFINITY],
    });
    assert!(matches!(
        q.encode(Protocol::V2),
        Err(CodecError::NonFinite { field: "q_rad" })
    ));
    let speed = Frame::ModeCtrl(ModeCtrl::can_move_j(101, MitMode::PositionVelocity));
    assert!(matches!(
        speed.encode(Protocol::V2),
        Err(CodecError::OutOfRange {
            field: "speed_percent",
            ..
        })
    ));
    let crash = Frame::CrashLevelSet(CrashLevels {
        levels: [9, 0, 0, 0, 0, 0],
    });
    assert!(matches!(
        crash.encode(Protocol::V2),
        Err(CodecError::OutOfRange {
            field: "levels",
            ..
        })
    ));
}

#[test]
fn joint_command_set() {
    let cmd = JointCommand {
        q_rad: [0.2, 0.2, -0.2, 0.3, -0.2, 0.5],
        speed_percent: 100,
        high_follow: false,
        gripper: Some(GripperTarget {
            stroke_m: 0.05,
            effort_nm: 1.0,
            enable: GripperEnable::Enable,
        }),
    };
    let frames = encode_joint_command(&cmd, Protocol::V2).unwrap();
    let got: Vec<(u32, Vec<u8>)> = frames
        .as_slice()
        .iter()
        .map(|f| (f.id, f.bytes().to_vec()))
        .collect();
    let want = [
        (0x151, "01 01 64 00 00 00 00 00"),
        (0x155, "00 00 2C C3 00 00 2C C3"),
        (0x156, "FF FF D3 3D 00 00 43 25"),
        (0x157, "FF FF D3 3D 00 00 6F E8"),
        (0x159, "00 00 C3 50 03 E8 01 00"),
    ];
    assert_eq!(got, want.map(|(id, d)| (id, hex(d))).to_vec());
    let no_gripper = encode_joint_command(
        &JointCommand {
            gripper: None,
            ..cmd
        },
        Protocol::V2,
    )
    .unwrap();
    assert_eq!(no_gripper.as_slice().len(), 4);
    let bad = JointCommand {
        q_rad: [0.0, 0.0, 0.0, 0.0, 0.0, f64::NAN],
        ..cmd
    };
    assert_eq!(
        encode_joint_command(&bad, Protocol::V2),
        Err(CodecError::NonFinite { field: "q_rad" })
    );
}

#[test]
fn fields_api_round_trip_and_typo_guard() {
    let f = Frame::ModeCtrl(ModeCtrl::can_move_j(50, MitMode::PositionVelocity));
    let fields = f.to_fields(Protocol::V2);
    assert_eq!(Frame::from_fields(0x151, &fields, Protocol::V2).unwrap(), f);
    let mut typo = Fields::new();
    typo.insert("ctrl_mode".into(), Value::Name("can_command".into()));
    typo.insert("move_mode".into(), Value::Int(1));
    typo.insert("speed_percent".into(), Value::Int(50));
    assert_eq!(Frame::from_fields(0x151, &typo, Protocol::V2).unwrap(), f);
    typo.insert("speed_precent".into(), Value::Int(50));
    assert!(matches!(
        Frame::from_fields(0x151, &typo, Protocol::V2),
        Err(CodecError::UnknownField { .. })
    ));
    assert_eq!(
        Frame::from_fields(0x478, &Fields::new(), Protocol::V2),
        Err(CodecError::NotEncodable { id: 0x478 })
    );
}

#[test]
fn aggregator_assembles_with_ages() {
    let mut agg = ArmStateAggregator::new(Protocol::V2);
    let feed = |agg: &mut ArmStateAggregator, id, d: &str, t| agg.feed(id, &hex(d), t);
    assert_eq!(
        feed(&mut agg, 0x2A5, "00 00 27 10 00 00 4E 20", 1.0),
        Ok(FeedOutcome::Updated)
    );
    assert_eq!(
        agg.state(1.0).joints_rad,
        None,
        "needs all three pair frames"
    );
    feed(&mut agg, 0x2A6, "FF FF 8A D0 00 01 5F 90", 1.1).unwrap();
    feed(&mut agg, 0x2A7, "00 00 AF C8 FF FE A0 70", 1.2).unwrap();
    let s = agg.state(1.5);
    let j = s.joints_rad.unwrap();
    assert!((j.age_s - 0.5).abs() < 1e-12, "as old as the oldest part");
    assert!((j.value[3] - 90f64.to_radians()).abs() < 1e-12);
    // Driver reports per joint, enable bits from the low-speed frames.
    assert!(!s.all_enabled());
    for j in 0..6 {
        feed(&mut agg, 0x261 + j, "00 F6 00 23 1E 40 00 96", 2.0).unwrap();
    }
    feed(&mut agg, 0x253, "FB 2E 01 F4 FF FF F9 2F", 2.0).unwrap();
    let s = agg.state(2.25);
    assert!(s.all_enabled());
    assert_eq!(s.driver_high[2].unwrap().value.joint, 3);
    assert_eq!(s.driver_high[2].unwrap().age_s, 0.25);
    assert_eq!(s.driver_high[0], None);
    // Not ours, errors, commands seen on the bus.
    assert_eq!(
        feed(&mut agg, 0x481, "00 00 00 00 00 00 00 00", 3.0),
        Ok(FeedOutcome::NotOurs)
    );
    assert!(feed(&mut agg, 0x2A1, "01 10 01 00 00 00 00 00", 3.0).is_err());
    assert!(agg
        .feed(0x2A8, &hex("00 00 C3 50 03 E8 40 00"), f64::NAN)
        .is_err());
    assert_eq!(
        feed(&mut agg, 0x151, "01 01 64 00 00 00 00 00", 3.0),
        Ok(FeedOutcome::Ignored)
    );
    let s = agg.state(3.0);
    assert_eq!(s.status, None, "a bad frame leaves the state untouched");
    assert_eq!(s.gripper, None);
    assert_eq!(
        s.counters,
        FeedCounters {
            frames: 14,
            updated: 10,
            ignored: 1,
            not_ours: 1,
            decode_errors: 2
        }
    );
    assert!(matches!(
        s.last_error,
        Some(CodecError::NonFinite { field: "timestamp" })
    ));
    // Firmware from a multi-frame reply.
    for (i, chunk) in [&b"S-V1.8"[..], &b"-8\0\0"[..]].iter().enumerate() {
        agg.feed(0x4AF, chunk, 4.0 + i as f64 * 0.01).unwrap();
    }
    let fw = agg.state(4.5).firmware.unwrap();
    assert_eq!(
        fw.value,
        FirmwareVersion {
            major: 1,
            minor: 8,
            patch: 8
        }
    );
    assert!((fw.age_s - 0.49).abs() < 1e-9);
    assert_eq!(Protocol::from_firmware(fw.value), Protocol::V3);
}

#[test]
fn hand_made_frames_with_a_bad_index_are_refused_not_panicking() {
    let bad = [
        Frame::JointTarget(JointPair {
            pair: 3,
            q_rad: [0.0; 2],
        }),
        Frame::EndPose(EndPosePart {
            part: 9,
            values: [0.0; 2],
        }),
        Frame::Mit(MitCommand {
            joint: 0,
            pos_rad: 0.0,
            vel_radps: 0.0,
            kp: 0.0,
            kd: 0.0,
            torque_nm: 0.0,
        }),
        Frame::DriverLowSpeed(DriverLowSpeed {
            joint: 7,
            voltage_v: 24.0,
            driver_temp_c: 0,
            motor_temp_c: 0,
            status_bits: 0,
            bus_current_a: 0.0,
        }),
    ];
    for f in bad {
        let _ = f.id();
        assert!(
            matches!(f.encode(Protocol::V2), Err(CodecError::UnknownCode { .. })),
            "{f:?}"
        );
    }
}

/// The per-frame policy on out-of-range readings (module docs of [`super`]).
#[test]
fn host_commands_decode_only_what_they_encode() {
    let err = |id: u32, data: &str| decode(id, &hex(data), Protocol::V2).unwrap_err();
    // 0x474: max speed 0xCE40 = 52.8 rad/s, the setter takes 0-3 rad/s.
    let e = err(0x474, "01 05 DC FA 24 CE 40 00");
    assert!(e.is_decode_error());
    assert_eq!(
        e,
        CodecError::ReadOutOfRange {
            id: 0x474,
            field: "max_speed_radps",
            value: 52.8,
            min: 0.0,
            max: 3.0
        }
    );
    assert_eq!(
        e.to_string(),
        "frame 0x474: max_speed_radps = 52.8 is outside [0, 3]"
    );
    let Frame::MotorLimitSet(m) = decoded(0x474, "01 05 DC FA 24 0B B8 00") else {
        panic!()
    };
    assert_eq!(m.max_speed_radps, Some(3.0));
    assert!(matches!(
        err(0x474, "01 05 DC FA 24 0B B9 00"),
        CodecError::ReadOutOfRange { .. }
    ));
    let Frame::MotorLimitSet(m) = decoded(0x474, "06 7F FF 7F FF 7F FF 00") else {
        panic!()
    };
    assert_eq!(m.max_speed_radps, None); // 0x7FFF: unchanged, not 32.767 rad/s
                                         // 0x475: acceleration 5.01 rad/s², the setter takes 0-5.
    assert!(matches!(
        err(0x475, "01 00 AE 01 F5 00 00 00"),
        CodecError::ReadOutOfRange {
            field: "max_acc_radps2",
            ..
        }
    ));
    check(
        Frame::JointConfig(JointConfig {
            motor: 1,
            set_zero: false,
            apply_acc: true,
            max_acc_radps2: Some(5.0),
            clear_errors: false,
        }),
        0x475,
        "01 00 AE 01 F4 00 00 00",
    );
    // 0x479: 0x8000 = 32.768 m/s is above the largest value sent (0x7FFE = 32.766).
    assert!(matches!(
        err(0x479, "80 00 7F FF 7F FF 7F FF"),
        CodecError::ReadOutOfRange {
            field: "linear_vel_mps",
            ..
        }
    ));
    assert!(matches!(
        err(0x479, "7F FF 7F FF 7F FF FF FF"),
        CodecError::ReadOutOfRange {
            field: "angular_acc_radps2",
            ..
        }
    ));
    let Frame::EndVelAccSet(v) = decoded(0x479, "7F FE 7F FF 7F FF 7F FF") else {
        panic!()
    };
    assert_eq!(v.linear_vel_mps, Some(32.766));
    // 0x47D: gain 17 % (100-200), max stroke 50 mm (0/70/100), friction 0 (1-10).
    assert!(matches!(
        err(0x47D, "11 46 01 00 00 00 00 00"),
        CodecError::ReadOutOfRange {
            field: "pendant_gain_percent",
            value: 17.0,
            ..
        }
    ));
    assert!(matches!(
        err(0x47D, "64 32 01 00 00 00 00 00"),
        CodecError::InvalidEnum {
            field: "max_stroke_mm",
            value: 50,
            ..
        }
    ));
    assert!(matches!(
        err(0x47D, "64 46 00 00 00 00 00 00"),
        CodecError::ReadOutOfRange {
            field: "pendant_friction",
            ..
        }
    ));
    let pendant = GripperPendant {
        pendant_gain_percent: 17,
        max_stroke_mm: 70,
        pendant_friction: 1,
    };
    assert!(matches!(
        Frame::GripperPendantSet(pendant).encode(Protocol::V2),
        Err(CodecError::OutOfRange {
            field: "pendant_gain_percent",
            ..
        })
    ));
}

#[test]
fn replies_and_feedback_are_read_as_they_come() {
    // 0x473 with a 52.8 rad/s max speed: a reading, which configure compares with its write.
    check(
        Frame::MotorLimits(MotorLimits {
            motor: 1,
            max_angle_rad: 1500.0 / units::DECIDEG_PER_RAD,
            min_angle_rad: -1500.0 / units::DECIDEG_PER_RAD,
            max_speed_radps: 52.8,
        }),
        0x473,
        "01 05 DC FA 24 CE 40 00",
    );
    // 0x47E with a 17 % gain, a 50 mm max stroke and friction 0: read, and the emulator can
    // send it.
    check(
        Frame::GripperPendant(GripperPendant {
            pendant_gain_percent: 17,
            max_stroke_mm: 50,
            pendant_friction: 0,
        }),
        0x47E,
        "11 32 00 00 00 00 00 00",
    );
    // 0x159 is also a leader arm's frame: a 6 N·m effort decodes (and we would not send it).
    let Frame::GripperCtrl(g) = decoded(0x159, "00 00 C3 50 17 70 01 00") else {
        panic!()
    };
    assert_eq!(g.effort_nm, 6.0);
    // In the aggregator, the reply updates the state; the out-of-range command is a counted
    // decode error that changes nothing.
    let mut agg = ArmStateAggregator::new(Protocol::V2);
    let reply = hex("01 05 DC FA 24 CE 40 00");
    assert_eq!(agg.feed(0x473, &reply, 1.0), Ok(FeedOutcome::Updated));
    assert!(agg.feed(0x474, &reply, 2.0).unwrap_err().is_decode_error());
    let s = agg.state(3.0);
    let limits = s.motor_limits[0].unwrap();
    assert_eq!((limits.value.max_speed_radps, limits.age_s), (52.8, 2.0));
    assert_eq!((s.counters.updated, s.counters.decode_errors), (1, 1));
}
