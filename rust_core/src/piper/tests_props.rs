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

fn any_protocol() -> impl Strategy<Value = Protocol> {
    prop_oneof![Just(Protocol::V2), Just(Protocol::V3)]
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 100_000, ..ProptestConfig::default() })]

    /// The fuzz property, in `cargo test`: never a panic, and whatever decodes re-encodes to a
    /// frame that decodes to itself, and survives the generic field interface unchanged.
    #[test]
    fn decoder_never_panics_and_is_stable(id in any_id(), data in any_data(), p in any_protocol()) {
        match decode(id, &data, p) {
            Ok(Decoded::NotOurs) => prop_assert!(!is_ours(id)),
            Err(e) => prop_assert!(e.is_decode_error(), "{e:?}"),
            Ok(Decoded::Frame(f)) => {
                prop_assert_eq!(f.id(), id);
                let fields = f.to_fields(p);
                // Numeric fields are read leniently, so a decoded frame may be outside what we
                // agree to send (e.g. a leader's 6 N·m gripper effort); then encode says so.
                match f.encode(p) {
                    Ok(raw) => {
                        prop_assert_eq!(raw.id, id);
                        prop_assert_eq!(decode(raw.id, raw.bytes(), p), Ok(Decoded::Frame(f)));
                        prop_assert_eq!(Frame::from_fields(id, &fields, p), Ok(f));
                    }
                    Err(e) => prop_assert!(!e.is_decode_error(), "{e:?}"),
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
