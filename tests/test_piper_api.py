"""The Python face of the PiPER codec and the arm-state aggregator: results, typed errors, ages."""

from __future__ import annotations

import math
import threading

import pytest

from cueflow_rt import _rust as r

K_ANGLE = 180000.0 / math.pi


def frame(can_id: int, hexdata: str, protocol: r.Protocol = r.Protocol.V2) -> r.Frame:
    f = r.decode_frame(can_id, bytes.fromhex(hexdata), protocol)
    assert isinstance(f, r.Frame)
    return f


@pytest.mark.parametrize(
    "can_id", [0x478, 0x481, 0x486, 0x2AA, 0x2AB, 0x2AC, 0x2B1, 0x2C5, 0x165, 0x121, 0x181, 0x7FF]
)
def test_not_ours_is_a_result_not_an_error(can_id: int) -> None:
    got = r.decode_frame(can_id, bytes(8))
    assert isinstance(got, r.NotOurs)
    assert got.can_id == can_id


def test_decode_gives_kind_fields_and_accepts_bytearray() -> None:
    f = r.decode_frame(0x2A6, bytearray.fromhex("FFFF8AD000015F90"))
    assert isinstance(f, r.Frame)
    assert (f.can_id, f.kind, f.is_command) == (0x2A6, "joints", False)
    q = f["q_rad"]
    assert isinstance(q, tuple)
    assert q == pytest.approx((math.radians(-30), math.radians(90)), abs=1e-12)
    hs = frame(0x251, "FB2E01F4FFFFF92F")
    assert hs.fields == {"speed_radps": -1.234, "current_a": 0.5, "position_rad": -1.745}
    status = frame(0x2A1, "0100010000000201")
    assert status["arm_status"] == "normal" and status["mode_feed"] == "j"
    assert frame(0x4AF, "532D56312E362D33")["data"] == b"S-V1.6-3"
    assert frame(0x4AF, "0100000000000000").kind == "firmware_query"


def test_malformed_frames_raise_frame_decode_error() -> None:
    with pytest.raises(r.FrameDecodeError, match="data length 7"):
        r.decode_frame(0x2A5, bytes(7))
    with pytest.raises(r.FrameDecodeError, match="checksum"):
        r.decode_frame(0x15A, bytes.fromhex("7FFF7FF0519477FC"))
    with pytest.raises(r.FrameDecodeError, match="arm_status"):
        r.decode_frame(0x2A1, bytes.fromhex("0110010000000000"))
    assert issubclass(r.FrameDecodeError, r.CueflowError)


def test_encode_errors_are_typed() -> None:
    with pytest.raises(r.ValueRangeError, match="effort_nm"):
        r.encode_frame(0x159, {"stroke_m": 0.05, "effort_nm": 5.001})
    with pytest.raises(r.ValueRangeError, match="torque_nm"):
        r.encode_frame(0x15A, {"pos_rad": 0.0, "kp": 10, "kd": 0.8, "torque_nm": 9.0})
    with pytest.raises(r.NonFiniteError, match="q_rad"):
        r.encode_joint_command([0.0, 0.0, math.nan, 0.0, 0.0, 0.0])
    with pytest.raises(r.ValueRangeError, match="speed_percent"):
        r.encode_joint_command([0.0] * 6, speed_percent=101)
    with pytest.raises(r.ValueRangeError, match="move_mode"):
        r.encode_frame(0x151, {"ctrl_mode": "can_command", "move_mode": "x", "speed_percent": 1})
    with pytest.raises(r.ValueRangeError, match="not a frame"):
        r.encode_frame(0x478, {})
    with pytest.raises(TypeError, match="speed_precent"):
        r.encode_frame(
            0x151, {"ctrl_mode": 1, "move_mode": 1, "speed_percent": 1, "speed_precent": 1}
        )
    with pytest.raises(TypeError, match="missing field"):
        r.encode_frame(0x155, {})


def test_protocol_variant_comes_from_the_firmware() -> None:
    assert r.Protocol.from_firmware("S-V1.6-3") == r.Protocol.V2
    assert r.Protocol.from_firmware("S-V1.8-7") == r.Protocol.V2
    assert r.Protocol.from_firmware(r.FirmwareVersion(1, 8, 8)) == r.Protocol.V3
    v = r.FirmwareVersion.parse("S-V1.6-3")
    assert (v.major, v.minor, v.patch, str(v)) == (1, 6, 3, "S-V1.6-3")
    assert v < r.FirmwareVersion(1, 8, 8) < r.FirmwareVersion.parse("S-V1.8-10")
    assert r.FirmwareVersion.from_reply_bytes(b"junkS-V1.8-8250101") == r.FirmwareVersion(1, 8, 8)
    assert r.FirmwareVersion.from_reply_bytes(b"S-V1.8") is None
    with pytest.raises(r.ValueRangeError):
        r.FirmwareVersion.parse("V1.6-3")
    # The MIT variants differ in bytes: V3 has a 12-bit torque and no checksum.
    mit = {"pos_rad": 0.0, "vel_radps": 0.0, "kp": 10, "kd": 0.8, "torque_nm": 0.0}
    assert r.encode_frame(0x15A, mit, r.Protocol.V2).hex() == "7fff7ff0519477fd"
    assert r.encode_frame(0x15A, mit, r.Protocol.V3).hex() == "7fff7ff0519477ff"
    m = {"ctrl_mode": "can_command", "move_mode": "mit", "speed_percent": 0, "mit_mode": "mit"}
    assert r.encode_frame(0x151, m, r.Protocol.V2).hex() == "010400ad00000000"
    assert r.encode_frame(0x151, m, r.Protocol.V3).hex() == "010600ad00000000"


def test_frame_round_trips_through_fields() -> None:
    for can_id, hexdata in [
        (0x151, "0101320000000000"),
        (0x159, "0000C35003E80100"),
        (0x474, "0105DCFA240BB800"),
        (0x475, "07AE007FFF000000"),
        (0x2A8, "0000C35003E84000"),
        (0x261, "00F600231E400096"),
    ]:
        f = frame(can_id, hexdata)
        again = r.Frame(can_id, f.fields)
        assert again == f
        assert again.encode() == bytes.fromhex(hexdata)


def test_joint_command_forms_agree() -> None:
    q = [0.2, 0.2, -0.2, 0.3, -0.2, 0.5]
    frames = r.encode_joint_command(q, gripper_m=0.05, speed_percent=100)
    assert [f[0] for f in frames] == [0x151, 0x155, 0x156, 0x157, 0x159]
    assert frames[1][1].hex() == "00002cc300002cc3"
    buf = bytearray(40)
    ids = r.encode_joint_command_into(buf, q, gripper_m=0.05, speed_percent=100)
    assert ids == [f[0] for f in frames]
    assert bytes(buf) == b"".join(f[1] for f in frames)
    assert len(r.encode_joint_command(q)) == 4
    with pytest.raises(r.ValueRangeError, match="buffer"):
        r.encode_joint_command_into(bytearray(32), q, gripper_m=0.05)


def feed_hex(agg: r.ArmStateAggregator, can_id: int, hexdata: str, t: float) -> str:
    return agg.feed(can_id, bytes.fromhex(hexdata), t)


def test_aggregator_state_and_ages() -> None:
    agg = r.ArmStateAggregator()
    assert agg.state(0.0).joints_rad is None
    feed_hex(agg, 0x2A5, "000027100000AFC8", 10.0)
    feed_hex(agg, 0x2A6, "FFFF8AD000015F90", 10.1)
    assert agg.joints(10.2) is None, "incomplete until all three frames"
    assert feed_hex(agg, 0x2A7, "FFFF13AC0001D4C0", 10.2) == "updated"
    got = agg.joints(10.5)
    assert got is not None
    q, age = got
    assert [round(x * K_ANGLE) for x in q] == [10000, 45000, -30000, 90000, -60500, 120000]
    assert age == pytest.approx(0.5)
    feed_hex(agg, 0x2A1, "0100010000000201", 11.0)
    feed_hex(agg, 0x2A8, "0000C35003E84000", 11.0)
    for j in range(6):
        feed_hex(agg, 0x261 + j, "00F600231E400096", 11.0 + j * 0.01)
    feed_hex(agg, 0x252, "FB2E01F4FFFFF92F", 11.0)
    s = agg.state(11.1)
    assert s.joints_age_s == pytest.approx(1.1)
    assert s.status is not None
    assert s.status["angle_limit"] == (False, True, False, False, False, False)
    assert s.status["comm_error"] == (True, False, False, False, False, False)
    assert s.gripper is not None and s.gripper["enabled"] is True
    assert s.gripper.age_s == pytest.approx(0.1)
    assert s.all_enabled and s.enabled == [True] * 6
    ages = s.enabled_age_s
    assert ages[5] == pytest.approx(0.05)
    hs = s.driver_high
    assert hs[0] is None and hs[1] is not None
    assert hs[1]["effort_nm"] == pytest.approx(0.590625)
    assert s.firmware is None and s.end_pose is None


def test_aggregator_counts_not_ours_and_errors() -> None:
    agg = r.ArmStateAggregator()
    assert feed_hex(agg, 0x482, "0000000000000000", 1.0) == "not_ours"
    assert feed_hex(agg, 0x151, "0101640000000000", 1.0) == "ignored"
    with pytest.raises(r.FrameDecodeError):
        feed_hex(agg, 0x2A8, "00", 1.0)
    with pytest.raises(r.NonFiniteError):
        feed_hex(agg, 0x2A8, "0000C35003E84000", math.nan)
    s = agg.state(2.0)
    assert s.gripper is None
    assert s.counters == {
        "frames": 4,
        "updated": 0,
        "ignored": 1,
        "not_ours": 1,
        "decode_errors": 2,
    }
    assert s.last_error is not None and "timestamp" in s.last_error
    batch: list[tuple[int, bytes, float]] = [
        (0x2A1, bytes.fromhex("0110010000000000"), 3.0),  # bad arm_status
        (0x2A1, bytes.fromhex("0100010000000000"), 3.0),
        (0x7FF, bytes(8), 3.0),
    ]
    assert agg.feed_many(batch) == 1
    assert agg.counters["frames"] == 7
    assert agg.state(3.0).status is not None


def test_aggregator_firmware_and_python_can_messages() -> None:
    can = pytest.importorskip("can")
    agg = r.ArmStateAggregator()
    agg.reset_firmware()
    reply = b"H-V1.2-1" + b" " * 52 + b"S-V1.8-8" + b"250101" + b"\x00" * 2
    for i in range(0, len(reply), 8):
        # python-can's Message defaults to an extended ID; the arm uses standard IDs.
        chunk = reply[i : i + 8]
        msg = can.Message(
            arbitration_id=0x4AF, data=chunk, is_extended_id=False, timestamp=5.0 + i * 1e-4
        )
        assert agg.feed_message(msg) == "updated"
    ext = can.Message(arbitration_id=0x2A5, data=bytes(8), is_extended_id=True, timestamp=5.0)
    assert agg.feed_message(ext) == "not_ours"
    s = agg.state(6.0)
    assert s.firmware == r.FirmwareVersion(1, 8, 8)
    assert s.firmware is not None and s.firmware.protocol == r.Protocol.V3
    agg.set_protocol(s.firmware.protocol)
    assert agg.protocol == r.Protocol.V3
    # On V3 firmware, MOVE M reads as 6.
    assert feed_hex(agg, 0x2A1, "0100060000000000", 6.0) == "updated"
    status = agg.state(6.0).status
    assert status is not None and status["mode_feed"] == "mit"


def test_aggregator_feeds_and_reads_from_two_threads() -> None:
    # feed_many lets go of the GIL while it feeds, so the reader's joints() runs beside it and
    # both meet at the aggregator's lock. Every read must be the whole fed set. (The earlier
    # version fed with feed(), which keeps the GIL: the reader rarely got a read in, and its
    # assert, without the codec's 0.001-degree rounding, failed the one time it did, in CI.)
    agg = r.ArmStateAggregator()
    frames = [r.encode_frame(0x2A5 + p, {"q_rad": (0.1 * p, -0.1 * p)}) for p in range(3)]
    single = r.ArmStateAggregator()
    for p in range(3):
        single.feed(0x2A5 + p, frames[p], 0.0)
    expected = single.joints(0.0)
    assert expected is not None
    stop = threading.Event()
    reading = threading.Event()
    seen: list[list[float]] = []

    def reader() -> None:
        while not stop.is_set():
            reading.set()
            got = agg.joints(1e9)
            if got is not None:
                seen.append(list(got[0]))

    thread = threading.Thread(target=reader)
    thread.start()
    assert reading.wait(10.0)
    fed, rounds = 0, 0
    while len(seen) < 20 and rounds < 2000:  # until the reader has read a few whole sets
        batch = [(0x2A5 + i % 3, frames[i % 3], float(fed + i)) for i in range(300)]
        assert agg.feed_many(batch) == 0  # no frame refused
        fed, rounds = fed + len(batch), rounds + 1
    stop.set()
    thread.join()
    assert agg.counters["updated"] == fed
    assert len(seen) >= 20
    assert all(v == expected[0] for v in seen)


BAD_CAN_IDS = [-1, 2**32, 2**63, -(2**63) - 1, 2**100]


@pytest.mark.parametrize("can_id", BAD_CAN_IDS)
def test_a_can_id_outside_u32_is_a_typed_error_naming_it(can_id: int) -> None:
    agg = r.ArmStateAggregator()
    named = rf"can_id {can_id}: not a CAN identifier"
    batch = [(0x2A1, bytes.fromhex("0100010000000000"), 1.0), (can_id, bytes(8), 1.0)]
    calls = [
        lambda: r.decode_frame(can_id, bytes(8)),
        lambda: r.encode_frame(can_id, {}),
        lambda: r.Frame(can_id, {}),
        lambda: r.NotOurs(can_id),
        lambda: agg.feed(can_id, bytes(8), 1.0),
        lambda: agg.feed_many(batch),
    ]
    for call in calls:
        with pytest.raises(r.ValueRangeError, match=named):
            call()
    # Nothing was fed, not even the good first frame of the batch.
    assert agg.counters["frames"] == 0 and agg.state(1.0).status is None
    assert issubclass(r.ValueRangeError, r.CueflowError)
    with pytest.raises(TypeError):  # a wrong type stays Python's usual signal
        r.decode_frame("0x2A1", bytes(8))  # type: ignore[arg-type]


def test_a_python_can_message_with_an_id_outside_u32_is_a_typed_error() -> None:
    can = pytest.importorskip("can")
    agg = r.ArmStateAggregator()
    msg = can.Message(arbitration_id=0x2A1, data=bytes(8), is_extended_id=False, timestamp=1.0)
    msg.arbitration_id = 2**32  # python-can checks IDs only when asked to
    with pytest.raises(r.ValueRangeError, match=r"can_id 4294967296"):
        agg.feed_message(msg)


def test_an_integer_list_field_too_large_is_a_typed_error() -> None:
    with pytest.raises(r.ValueRangeError, match="levels: integer too large"):
        r.encode_frame(0x47A, {"levels": [2**63, 0, 0, 0, 0, 0]})


@pytest.mark.parametrize(
    ("can_id", "hexdata", "field"),
    [
        (0x474, "0105DCFA24CE4000", r"max_speed_radps = 52\.8 is outside \[0, 3\]"),
        (0x474, "0105DCFA240BB900", r"max_speed_radps = 3\.001"),
        (0x475, "0100AE01F5000000", r"max_acc_radps2 = 5\.01 is outside \[0, 5\]"),
        (0x479, "80007FFF7FFF7FFF", r"linear_vel_mps = 32\.768 is outside \[0, 32\.766\]"),
        (0x47D, "1146010000000000", r"pendant_gain_percent = 17 is outside \[100, 200\]"),
        (0x47D, "6432010000000000", "max_stroke_mm"),
        (0x47D, "6446000000000000", "pendant_friction"),
    ],
)
def test_a_host_command_the_encoder_would_refuse_does_not_decode(
    can_id: int, hexdata: str, field: str
) -> None:
    with pytest.raises(r.FrameDecodeError, match=field):
        r.decode_frame(can_id, bytes.fromhex(hexdata))


def test_replies_of_the_arm_are_readings_whatever_they_hold() -> None:
    # 0x473 is laid out as 0x474: the same 52.8 rad/s is a reading, not an error.
    limits = frame(0x473, "0105DCFA24CE4000")
    assert limits["max_speed_radps"] == 52.8
    assert limits.encode() == bytes.fromhex("0105DCFA24CE4000")
    pendant = frame(0x47E, "1132000000000000")
    assert (pendant["pendant_gain_percent"], pendant["max_stroke_mm"]) == (17, 50)
    assert r.encode_frame(0x47E, pendant.fields) == bytes.fromhex("1132000000000000")
    with pytest.raises(r.ValueRangeError, match="pendant_gain_percent"):
        r.encode_frame(0x47D, pendant.fields)  # the setting keeps its range
    agg = r.ArmStateAggregator()
    assert feed_hex(agg, 0x473, "0105DCFA24CE4000", 1.0) == "updated"
    with pytest.raises(r.FrameDecodeError):
        feed_hex(agg, 0x474, "0105DCFA24CE4000", 1.0)
    reading = agg.state(1.0).motor_limits[0]
    assert reading is not None and reading["max_speed_radps"] == 52.8
    assert agg.counters["decode_errors"] == 1
