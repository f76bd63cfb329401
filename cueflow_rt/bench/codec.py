"""Encode one 200 Hz joint command set from Python: cueflow_rt's codec against piper-sdk's.

The set is 0x151 (CAN command, MOVE J, speed) + 0x155-0x157 (six joints) + 0x159 (gripper).
piper-sdk's side is its own encoder exactly as its interface drives it (``MotionCtrl_2``,
``JointCtrl``, ``GripperCtrl`` without the send): a fresh ``can.Message`` and ``ArmMsg*`` per
frame, one reused ``PiperMessage``, ``C_PiperParserV2.EncodeMessage``. It is given integers
already in wire units (0.001 degree, 0.001 mm), so it does less work than ours, which starts
from radians and metres and range-checks everything: the ratio is conservative.

Rows, all measured in one run and printed per command set (median of ``--repeat`` timings of
``--iterations`` calls each):

- ``piper-sdk``: the SDK encoder producing five ``can.Message`` objects;
- ``cueflow list``: ``encode_joint_command`` returning ``[(can_id, bytes), ...]``;
- ``cueflow into``: ``encode_joint_command_into`` writing into a preallocated bytearray;
- ``cueflow + can.Message``: the list form plus building five ``can.Message`` objects, i.e.
  what a python-can sender needs, like the SDK's output.

Run: ``python -m cueflow_rt.bench.codec`` (options: ``--iterations``, ``--repeat``).
"""

from __future__ import annotations

import argparse
import math
import statistics
import sys
import time
import warnings
from collections.abc import Callable

from cueflow_rt import _rust

JOINTS_RAD = [0.2, 0.5, -0.6, 0.3, -0.4, 0.5]
GRIPPER_M = 0.05
EFFORT_NM = 1.0
SPEED = 100


def _time_per_call(fn: Callable[[], object], iterations: int, repeat: int) -> float:
    """Median seconds per call over ``repeat`` batches of ``iterations`` calls."""
    fn()  # warm up
    samples = []
    for _ in range(repeat):
        start = time.perf_counter()
        for _ in range(iterations):
            fn()
        samples.append((time.perf_counter() - start) / iterations)
    return statistics.median(samples)


def _sdk_encoder() -> Callable[[], list[object]] | None:
    """piper-sdk's encoding of one command set, or None when piper-sdk is not installed."""
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DeprecationWarning)
            import can
            from piper_sdk.piper_msgs.msg_v2 import (
                ArmMsgGripperCtrl,
                ArmMsgJointCtrl,
                ArmMsgMotionCtrl_2,
                ArmMsgType,
                PiperMessage,
            )
            from piper_sdk.protocol.protocol_v2 import C_PiperParserV2
    except ImportError:
        return None

    parser = C_PiperParserV2()
    msg = PiperMessage()
    k = 180000.0 / math.pi
    j = [round(q * k) for q in JOINTS_RAD]  # integers given, not timed: conservative
    stroke, effort = round(GRIPPER_M * 1e6), round(EFFORT_NM * 1e3)
    joint_types = (
        ArmMsgType.PiperMsgJointCtrl_12,
        ArmMsgType.PiperMsgJointCtrl_34,
        ArmMsgType.PiperMsgJointCtrl_56,
    )

    def encode() -> list[object]:
        out: list[object] = []
        tx = can.Message()
        msg.type_ = ArmMsgType.PiperMsgMotionCtrl_2
        msg.arm_motion_ctrl_2 = ArmMsgMotionCtrl_2(0x01, 0x01, SPEED, 0x00, 0, 0x00)
        parser.EncodeMessage(msg, tx)
        out.append(tx)
        pairs = ((j[0], j[1]), (j[2], j[3]), (j[4], j[5]))
        for i, (a, b) in enumerate(pairs):
            tx = can.Message()
            kw = {f"joint_{2 * i + 1}": a, f"joint_{2 * i + 2}": b}
            msg.type_ = joint_types[i]
            msg.arm_joint_ctrl = ArmMsgJointCtrl(**kw)
            parser.EncodeMessage(msg, tx)
            out.append(tx)
        tx = can.Message()
        msg.type_ = ArmMsgType.PiperMsgGripperCtrl
        msg.arm_gripper_ctrl = ArmMsgGripperCtrl(stroke, effort, 0x01, 0)
        parser.EncodeMessage(msg, tx)
        out.append(tx)
        return out

    return encode


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m cueflow_rt.bench.codec", description=__doc__)
    parser.add_argument("--iterations", type=int, default=20_000, help="calls per timing")
    parser.add_argument("--repeat", type=int, default=7, help="timings; the median is reported")
    args = parser.parse_args(argv)
    if args.iterations < 1 or args.repeat < 1:
        parser.error("--iterations and --repeat must be positive")

    sdk = _sdk_encoder()
    if sdk is None:
        print("piper-sdk is not installed (pip install piper-sdk 'python-can<5'): no baseline")
        return 1

    q = JOINTS_RAD
    ours_list = _rust.encode_joint_command(q, gripper_m=GRIPPER_M, speed_percent=SPEED)
    sdk_frames = sdk()
    sdk_list = [(m.arbitration_id, bytes(m.data)) for m in sdk_frames]  # type: ignore[attr-defined]
    if sdk_list != ours_list:
        print("MISMATCH: our frames differ from piper-sdk's; not timing")
        print(f"  ours: {ours_list}\n  sdk:  {sdk_list}")
        return 1

    buf = bytearray(40)

    def ours() -> object:
        return _rust.encode_joint_command(q, gripper_m=GRIPPER_M, speed_percent=SPEED)

    def ours_into() -> object:
        return _rust.encode_joint_command_into(buf, q, gripper_m=GRIPPER_M, speed_percent=SPEED)

    rows: list[tuple[str, Callable[[], object]]] = [
        ("piper-sdk", sdk),
        ("cueflow list", ours),
        ("cueflow into", ours_into),
    ]
    try:
        import can

        def ours_messages() -> object:
            frames = _rust.encode_joint_command(q, gripper_m=GRIPPER_M, speed_percent=SPEED)
            return [can.Message(arbitration_id=i, data=d, is_extended_id=False) for i, d in frames]

        rows.append(("cueflow + can.Message", ours_messages))
    except ImportError:
        pass

    times = {name: _time_per_call(fn, args.iterations, args.repeat) for name, fn in rows}
    base = times["piper-sdk"]
    print(
        f"joint command set (0x151 + 0x155-0x157 + 0x159), {len(ours_list)} frames, identical bytes"
    )
    print(f"{'encoder':<24}{'us/set':>10}{'speed-up vs piper-sdk':>24}")
    for name, t in times.items():
        print(f"{name:<24}{t * 1e6:>10.3f}{base / t:>23.1f}x")
    return 0


if __name__ == "__main__":
    sys.exit(main())
