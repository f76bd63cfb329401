//! Property tests: the decoder never panics on anything; encode∘decode is the identity on
//! every frame the decoder accepts; SI values survive a round trip within half a wire unit.

use super::*;
use proptest::prelude::*;

/// IDs weighted towards the catalogue and its neighbours, plus anything at all.
fn any_id() -> impl Strategy<Value = u32> {
    prop_oneof![
        4 => 0x150u32..=0x15F,
        4 => 0x250u32..=0x2AF,
        4 => 0x470u32..=0x47F,
        1 => Just(0x191u32),
        1 => Just(0x4AFu32),
        2 => 0u32..0x800,
        1 => any::<u32>(),
    ]
}

/// Bytes weighted towards small codes and the 0xAE flag, so enum-bearing frames decode often.
/// Built from two integers (cheap to generate) rather than a vector of unions.
fn any_data() -> impl Strategy<Value = Vec<u8>> {
    (any::<u64>(), any::<u64>(), 0u8..16).prop_map(|(bits, pick, len_code)| {
        // len_code 0..=11: DLC 8 (most frames); 12..=15: a wrong or short DLC 0..=12.
        let len = if len_code < 12 {
            8
        } else {
            (bits % 13) as usize
        };
        (0..len)
            .map(|i| {
                let b = (bits >> (8 * (i % 8))) as u8;
                match (pick >> (4 * i)) & 0x7 {
                    0..=2 => b,
                    3..=5 => b % 9,
                    6 => 0xAE,
                    _ => 0xFF,
                }
            })
            .collect()
    })
}

/// Valid frames (the piper-sdk vectors, docs/piper_can.md): mutated, they reach the "decodes, then
/// re-encodes" branch for the enum-heavy frames that random bytes almost never hit.
const SEEDS: &[(u32, [u8; 8])] = &[
    (0x150, [0x01, 0, 0, 0, 0, 0, 0, 0]),
    (0x151, [0x01, 0x01, 0x64, 0x00, 0, 0, 0, 0]),
    (0x151, [0x01, 0x04, 0x00, 0xAD, 0, 0, 0, 0]),
    (0x151, [0x01, 0x06, 0x00, 0xAD, 0, 0, 0, 0]),
    (0x152, [0xFF, 0xFD, 0xB6, 0x10, 0x00, 0x01, 0xE2, 0x40]),
    (0x155, [0x00, 0x00, 0x27, 0x10, 0x00, 0x00, 0xAF, 0xC8]),
    (0x158, [0x02, 0, 0, 0, 0, 0, 0, 0]),
    (0x159, [0x00, 0x00, 0xC3, 0x50, 0x03, 0xE8, 0x01, 0x00]),
    (0x159, [0x00, 0x00, 0x00, 0x00, 0x03, 0xE8, 0x00, 0xAE]),
    (0x15A, [0x7F, 0xFF, 0x7F, 0xF0, 0x51, 0x94, 0x77, 0xFD]),
    (0x15C, [0x8A, 0x3C, 0x85, 0xA1, 0x99, 0xA6, 0x58, 0xF5]),
    (0x15F, [0x7F, 0xFF, 0x7F, 0xF0, 0x51, 0x94, 0x77, 0xFF]),
    (0x191, [0x01, 0x01, 0x01, 0, 0, 0, 0, 0]),
    (0x470, [0xFA, 0, 0, 0, 0, 0, 0, 0]),
    (0x471, [0x07, 0x02, 0, 0, 0, 0, 0, 0]),
    (0x472, [0x03, 0x02, 0, 0, 0, 0, 0, 0]),
    (0x473, [0x01, 0x05, 0xDC, 0xFA, 0x24, 0x0B, 0xB8, 0x00]),
    (0x474, [0x06, 0x7F, 0xFF, 0x7F, 0xFF, 0x0B, 0xB8, 0x00]),
    (0x475, [0x07, 0xAE, 0x00, 0x7F, 0xFF, 0x00, 0, 0]),
    (0x475, [0x02, 0x00, 0xAE, 0x01, 0x2C, 0x00, 0, 0]),
    (0x476, [0x71, 0x00, 0, 0, 0, 0, 0, 0]),
    (0x477, [0x01, 0x00, 0x00, 0x00, 0x03, 0, 0, 0]),
    (0x477, [0x00, 0x00, 0x00, 0xAE, 0x01, 0, 0, 0]),
    (0x479, [0x7F, 0xFF, 0x7F, 0xFF, 0x7F, 0xFF, 0x7F, 0xFF]),
    (0x47A, [0x01, 0x02, 0x03, 0x04, 0x05, 0x08, 0, 0]),
    (0x47B, [0x01, 0x02, 0x03, 0x04, 0x05, 0x08, 0, 0]),
    (0x47C, [0x02, 0x01, 0x2C, 0, 0, 0, 0, 0]),
    (0x47D, [0x64, 0x46, 0x01, 0, 0, 0, 0, 0]),
    (0x47E, [0x64, 0x46, 0x01, 0, 0, 0, 0, 0]),
    (0x4AF, [0x53, 0x2D, 0x56, 0x31, 0x2E, 0x36, 0x2D, 0x33]),
    (0x2A1, [0x01, 0x00, 0x01, 0x00, 0x00, 0x00, 0x02, 0x01]),
    (0x2A6, [0xFF, 0xFF, 0x8A, 0xD0, 0x00, 0x01, 0x5F, 0x90]),
    (0x2A8, [0x00, 0x00, 0xC3, 0x50, 0x03, 0xE8, 0x40, 0x00]),
    (0x251, [0xFB, 0x2E, 0x01, 0xF4, 0xFF, 0xFF, 0xF9, 0x2F]),
    (0x261, [0x00, 0xF6, 0x00, 0x23, 0x1E, 0x40, 0x00, 0x96]),
];

/// Every code value the protocol uses somewhere, so a mutation often lands on another valid one.
const CODES: [u8; 16] = [
    0, 1, 2, 3, 4, 5, 6, 7, 8, 0x10, 0x20, 0x64, 0xAD, 0xAE, 0xFA, 0xFC,
];

/// A seed frame with zero, one or two bytes replaced (by a protocol code or any byte).
fn mutated_seed() -> impl Strategy<Value = (u32, Vec<u8>)> {
    (0..SEEDS.len(), any::<u64>()).prop_map(|(i, r)| {
        let (id, mut data) = (SEEDS[i].0, SEEDS[i].1);
        for k in 0..(r % 3) as usize {
            let at = ((r >> (8 + 8 * k)) % 8) as usize;
            let b = (r >> (24 + 8 * k)) as u8;
            data[at] = if (r >> (48 + k)) & 1 == 0 {
                CODES[(b % 16) as usize]
            } else {
                b
            };
        }
        (id, data.to_vec())
    })
}

fn any_frame() -> impl Strategy<Value = (u32, Vec<u8>)> {
    prop_oneof![3 => (any_id(), any_data()), 2 => mutated_seed()]
}

/// Bytes the protocol leaves reserved (bit i = byte i): written as zero, ignored when read.
fn reserved_bytes(id: u32) -> u8 {
    let from = |first: u32| (0xFFu32 << first) as u8;
    match id {
        0x151 => from(6),
        0x158 => from(1),
        0x191 | 0x47C..=0x47E => from(3),
        0x470 => from(4),
        0x477 => from(5),
        0x471 | 0x472 | 0x476 => from(2),
        0x473 | 0x474 | 0x2A8 => from(7),
        0x475 | 0x47A | 0x47B => from(6),
        _ => 0,
    }
}

fn any_protocol() -> impl Strategy<Value = Protocol> {
    prop_oneof![Just(Protocol::V2), Just(Protocol::V3)]
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 100_000, ..ProptestConfig::default() })]

    /// The fuzz property, in `cargo test`: never a panic, and whatever decodes re-encodes to a
    /// frame that decodes to itself, and survives the generic field interface unchanged.
    #[test]
    fn decoder_never_panics_and_is_stable((id, data) in any_frame(), p in any_protocol()) {
        match decode(id, &data, p) {
            Ok(Decoded::NotOurs) => prop_assert!(!is_ours(id)),
            Err(e) => prop_assert!(e.is_decode_error(), "{e:?}"),
            Ok(Decoded::Frame(f)) => {
                prop_assert_eq!(f.id(), id);
                let fields = f.to_fields(p);
                // Decoding is as strict as encoding (the policy in `super`), with one
                // exception: 0x159, which a leader arm also sends, is read as it comes (e.g. a
                // 6 N·m gripper effort); then encode says so.
                match f.encode(p) {
                    Ok(raw) => {
                        prop_assert_eq!(raw.id, id);
                        // encode∘decode = identity on the bytes that carry meaning.
                        prop_assert_eq!(raw.bytes().len(), data.len());
                        let reserved = reserved_bytes(id);
                        for (i, (got, sent)) in raw.bytes().iter().zip(&data).enumerate() {
                            let want = if reserved & (1 << i) != 0 { 0 } else { *sent };
                            prop_assert_eq!(*got, want, "byte {} of 0x{:03X} {:02X?}", i, id, data);
                        }
                        prop_assert_eq!(decode(raw.id, raw.bytes(), p), Ok(Decoded::Frame(f)));
                        prop_assert_eq!(Frame::from_fields(id, &fields, p), Ok(f));
                    }
                    Err(e) => {
                        prop_assert!(!e.is_decode_error(), "{e:?}");
                        prop_assert_eq!(id, 0x159, "0x{:03X} {:02X?} decodes, but {:?}", id, data, e);
                    }
                }
            }
        }
    }
}

fn q() -> impl Strategy<Value = f64> {
    -7.0f64..7.0
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 5_000, ..ProptestConfig::default() })]

    #[test]
    fn joints_and_pose_round_trip(pair in 0u8..3, a in q(), b in q(), x in -1.0f64..1.0, feedback in any::<bool>()) {
        let jp = JointPair { pair, q_rad: [a, b] };
        let f = if feedback { Frame::Joints(jp) } else { Frame::JointTarget(jp) };
        let raw = f.encode(Protocol::V2).unwrap();
        let Ok(Decoded::Frame(Frame::Joints(back) | Frame::JointTarget(back))) = decode(raw.id, raw.bytes(), Protocol::V2) else {
            panic!("decode failed");
        };
        let half = 0.5 / units::MILLIDEG_PER_RAD + 1e-12;
        prop_assert!((back.q_rad[0] - a).abs() <= half && (back.q_rad[1] - b).abs() <= half);
        prop_assert_eq!(Frame::JointTarget(back).encode(Protocol::V2).unwrap().data, raw.data);

        let part = pair;
        let ep = EndPosePart { part, values: [x, a] };
        let raw = Frame::EndPose(ep).encode(Protocol::V2).unwrap();
        let Ok(Decoded::Frame(Frame::EndPose(back))) = decode(raw.id, raw.bytes(), Protocol::V2) else {
            panic!("decode failed");
        };
        let scale0 = EndPosePart::LAYOUT[part as usize][0].1;
        prop_assert!((back.values[0] - x).abs() <= 0.5 / scale0 + 1e-12);
        prop_assert_eq!(Frame::EndPose(back).encode(Protocol::V2).unwrap(), raw);
    }

    #[test]
    fn mit_round_trip(joint in 1u8..=6, pos in -12.5f64..=12.5, vel in -45.0f64..=45.0,
                      kp in 0.0f64..=500.0, kd in -5.0f64..=5.0, t in -1.0f64..=1.0, p in any_protocol()) {
        let tf = mit::torque_field(p);
        let cmd = MitCommand { joint, pos_rad: pos, vel_radps: vel, kp, kd, torque_nm: t * tf.max };
        let raw = Frame::Mit(cmd).encode(p).unwrap();
        prop_assert_eq!(raw.id, 0x159 + joint as u32);
        let Ok(Decoded::Frame(Frame::Mit(back))) = decode(raw.id, raw.bytes(), p) else {
            panic!("decode failed");
        };
        // Truncation puts the value in [u, u+1) steps; the decoded step centre is within one step.
        for (field, sent, got) in [(mit::POS, pos, back.pos_rad), (mit::VEL, vel, back.vel_radps),
                                   (mit::KP, kp, back.kp), (mit::KD, kd, back.kd), (tf, cmd.torque_nm, back.torque_nm)] {
            let step = (field.max - field.min) / ((1u32 << field.bits) - 1) as f64;
            prop_assert!((sent - got).abs() <= step, "{}: {} vs {}", field.name, sent, got);
        }
        prop_assert_eq!(Frame::Mit(back).encode(p).unwrap(), raw);
    }

    #[test]
    fn gripper_and_drivers_round_trip(stroke in 0.0f64..=0.1, effort in 0.0f64..=5.0,
                                      speed in -30.0f64..30.0, cur in -30.0f64..30.0, pos in -10.0f64..10.0,
                                      v in 0.0f64..6000.0, bits in any::<u8>(), joint in 1u8..=6) {
        let g = GripperCtrl { stroke_m: stroke, effort_nm: effort, enable: GripperEnable::Enable, set_zero: false };
        let raw = Frame::GripperCtrl(g).encode(Protocol::V2).unwrap();
        let Ok(Decoded::Frame(Frame::GripperCtrl(back))) = decode(0x159, raw.bytes(), Protocol::V2) else { panic!() };
        prop_assert!((back.stroke_m - stroke).abs() <= 0.5e-6 + 1e-15);
        prop_assert!((back.effort_nm - effort).abs() <= 0.5e-3 + 1e-15);

        let h = DriverHighSpeed { joint, speed_radps: speed, current_a: cur, position_rad: pos };
        let raw = Frame::DriverHighSpeed(h).encode(Protocol::V2).unwrap();
        prop_assert_eq!(raw.id, 0x250 + joint as u32);
        let Ok(Decoded::Frame(Frame::DriverHighSpeed(back))) = decode(raw.id, raw.bytes(), Protocol::V2) else { panic!() };
        prop_assert!((back.current_a - cur).abs() <= 0.5e-3 + 1e-12);
        prop_assert_eq!(Frame::DriverHighSpeed(back).encode(Protocol::V2).unwrap(), raw);

        let l = DriverLowSpeed { joint, voltage_v: v, driver_temp_c: -5, motor_temp_c: 40, status_bits: bits, bus_current_a: effort };
        let raw = Frame::DriverLowSpeed(l).encode(Protocol::V2).unwrap();
        let Ok(Decoded::Frame(Frame::DriverLowSpeed(back))) = decode(raw.id, raw.bytes(), Protocol::V2) else { panic!() };
        prop_assert_eq!(back.status_bits, bits);
        prop_assert_eq!(back.enabled(), bits & 0x40 != 0);
        prop_assert!((back.voltage_v - v).abs() <= 0.05 + 1e-9);
    }

    #[test]
    fn joint_command_equals_its_frames(qs in prop::array::uniform6(q()), speed in 0u8..=100,
                                       stroke in 0.0f64..=0.1, with_gripper in any::<bool>(), hf in any::<bool>()) {
        let gripper = with_gripper.then_some(GripperTarget { stroke_m: stroke, effort_nm: 1.0, enable: GripperEnable::Enable });
        let cmd = JointCommand { q_rad: qs, speed_percent: speed, high_follow: hf, gripper };
        let set = encode_joint_command(&cmd, Protocol::V2).unwrap();
        let mit = if hf { MitMode::Mit } else { MitMode::PositionVelocity };
        let mut want = vec![Frame::ModeCtrl(ModeCtrl::can_move_j(speed, mit))];
        for pair in 0..3u8 {
            want.push(Frame::JointTarget(JointPair { pair, q_rad: [qs[2 * pair as usize], qs[2 * pair as usize + 1]] }));
        }
        if let Some(g) = gripper {
            want.push(Frame::GripperCtrl(GripperCtrl { stroke_m: g.stroke_m, effort_nm: g.effort_nm, enable: g.enable, set_zero: false }));
        }
        let want: Vec<RawFrame> = want.iter().map(|f| f.encode(Protocol::V2).unwrap()).collect();
        prop_assert_eq!(set.as_slice(), want.as_slice());
    }

    /// The aggregator never panics on arbitrary traffic and its counters add up.
    #[test]
    fn aggregator_counts_add_up(frames in prop::collection::vec((any_id(), any_data(), -1.0f64..1e6), 0..64)) {
        let mut agg = ArmStateAggregator::new(Protocol::V2);
        for (id, data, t) in &frames {
            let _ = agg.feed(*id, data, *t);
        }
        let c = agg.state(0.0).counters;
        prop_assert_eq!(c.frames, frames.len() as u64);
        prop_assert_eq!(c.updated + c.ignored + c.not_ours + c.decode_errors, c.frames);
    }
}

/// Every field name some frame has, and a few that none has.
const FIELD_NAMES: &[&str] = &[
    "speed_precent",
    "data",
    "",
    "estop",
    "trajectory",
    "drag_teach",
    "trajectory_point_index",
    "trajectory_name_index",
    "trajectory_crc16",
    "ctrl_mode",
    "move_mode",
    "speed_percent",
    "mit_mode",
    "offline_dwell_s",
    "mounting",
    "q_rad",
    "x_m",
    "y_m",
    "z_m",
    "rx_rad",
    "ry_rad",
    "rz_rad",
    "point",
    "stroke_m",
    "effort_nm",
    "enable",
    "set_zero",
    "pos_rad",
    "vel_radps",
    "kp",
    "kd",
    "torque_nm",
    "mode",
    "role",
    "feedback_offset",
    "ctrl_offset",
    "linkage_offset",
    "motor",
    "action",
    "kind",
    "max_angle_rad",
    "min_angle_rad",
    "max_speed_radps",
    "apply_acc",
    "max_acc_radps2",
    "clear_errors",
    "query",
    "reset",
    "periodic_48x",
    "payload_valid",
    "payload",
    "levels",
    "pendant_gain_percent",
    "max_stroke_mm",
    "pendant_friction",
    "arm_status",
    "mode_feed",
    "teach_state",
    "target_reached",
    "err_code",
    "under_voltage",
    "enabled",
    "voltage_v",
    "driver_temp_c",
    "motor_temp_c",
    "bus_current_a",
    "speed_radps",
    "current_a",
    "position_rad",
    "command_low",
    "zero_point_set",
    "linear_vel_mps",
    "angular_vel_radps",
];

fn any_value() -> impl Strategy<Value = Value> {
    let float = prop_oneof![
        4 => -20.0f64..20.0,
        1 => any::<f64>(),
        1 => Just(f64::NAN),
        1 => Just(f64::INFINITY),
    ];
    let int = prop_oneof![4 => -3i64..300, 1 => any::<i64>()];
    let name = prop_oneof![
        Just("can_command"),
        Just("j"),
        Just("mit"),
        Just("enable"),
        Just("normal"),
        Just("leader"),
        Just("base"),
        Just("start"),
        Just("nonsense"),
        Just(""),
    ];
    prop_oneof![
        int.clone().prop_map(Value::Int),
        float.clone().prop_map(Value::Float),
        any::<bool>().prop_map(Value::Bool),
        name.prop_map(|n| Value::Name(n.into())),
        Just(Value::Unchanged),
        prop::collection::vec(float, 0..4).prop_map(Value::Floats),
        prop::collection::vec(int, 0..8).prop_map(Value::Ints),
        prop::collection::vec(any::<u8>(), 0..10).prop_map(Value::Bytes),
    ]
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 5_000, ..ProptestConfig::default() })]

    /// Whatever Python passes to `encode_frame`, the codec answers with a frame or an error.
    #[test]
    fn from_fields_and_encode_never_panic(
        id in prop_oneof![(0..SEEDS.len()).prop_map(|i| SEEDS[i].0), 0u32..0x800],
        entries in prop::collection::vec((any::<prop::sample::Index>(), any_value()), 0..8),
        p in any_protocol(),
    ) {
        let mut fields = Fields::new();
        for (i, v) in entries {
            fields.insert(FIELD_NAMES[i.index(FIELD_NAMES.len())].to_string(), v);
        }
        if let Ok(frame) = Frame::from_fields(id, &fields, p) {
            prop_assert_eq!(frame.id(), id);
            if let Ok(raw) = frame.encode(p) {
                prop_assert!(matches!(decode(raw.id, raw.bytes(), p), Ok(Decoded::Frame(_))));
            }
        }
    }
}
