"""The check that our emulator behaves like the arm: the PyPI piper-sdk's own interface,
unmodified, enables it, commands joints and the gripper and reads them back.

In-process on python-can's virtual bus, and across processes: the emulator as its own process
(``python -m cueflow_rt.arm.emulator``) and the SDK in another, on udp_multicast inside a
private network namespace that holds only ``lo`` (so no frame can leave the machine).

The SDK keeps one instance per channel name and leaks its threads, so each in-process test uses
a fresh channel; the cross-process test runs the SDK in a subprocess.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import textwrap
import time
import uuid
import warnings
from pathlib import Path
from typing import Any

import can
import pytest

from cueflow_rt.arm.emulator import PiperEmulator
from cueflow_rt.config import load_arm_profile

with warnings.catch_warnings():
    warnings.simplefilter("ignore", DeprecationWarning)
    sdk = pytest.importorskip("piper_sdk")

pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning")

REPO = Path(__file__).resolve().parents[1]
GROUP = "239.74.163.2"
# 0.001 deg, the SDK's joint unit; inside the profile's limits less their margins.
JOINT_GOAL = (10_000, 30_000, -40_000, 15_000, -20_000, 25_000)
GRIPPER_GOAL = 30_000  # 0.001 mm
# How long the SDK's loops may wait for the arm: a bound, not a timing claim (each loop ends as
# soon as its condition holds), generous so a busy machine delays the test instead of failing it.
PATIENCE_S = 30.0


def sdk_session(channel: str, bustype: str) -> dict[str, Any]:
    """Drive an arm through piper-sdk's public interface, as its demos do; return what it read.

    Runs in this process or, for the cross-process test, in a subprocess (see below).
    """
    from piper_sdk import C_PiperInterface_V2

    piper = C_PiperInterface_V2(can_name=channel, judge_flag=False, can_auto_init=False)
    piper.CreateCanBus(channel, bustype=bustype, expected_bitrate=1_000_000, judge_flag=False)
    piper.ConnectPort(piper_init=True)  # 12x 0x472 and the 0x4AF firmware query
    try:
        piper.GripperTeachingPendantParamConfig(100, 70, 1)  # 0x47D: gripper reads 0 until then
        deadline = time.monotonic() + PATIENCE_S
        while not piper.EnablePiper():  # the SDK's own loop: 0x471 07 02 until all six enabled
            assert time.monotonic() < deadline, "piper-sdk could not enable the emulator"
            time.sleep(0.01)
        piper.GripperCtrl(0, 1000, 0x01, 0)
        joints: list[int] = []
        gripper = 0
        deadline = time.monotonic() + PATIENCE_S
        while time.monotonic() < deadline:  # the demos' 200 Hz command loop, until it arrives
            piper.MotionCtrl_2(0x01, 0x01, 100, 0x00)
            piper.JointCtrl(*JOINT_GOAL)
            piper.GripperCtrl(GRIPPER_GOAL, 1000, 0x01, 0)
            if gripper == 0:
                # Across processes the frames travel as UDP datagrams, which a loaded machine
                # can drop: a lost 0x47D leaves the gripper reading 0 for good, so send it again.
                piper.GripperTeachingPendantParamConfig(100, 70, 1)
            js = piper.GetArmJointMsgs().joint_state
            joints = [js.joint_1, js.joint_2, js.joint_3, js.joint_4, js.joint_5, js.joint_6]
            gripper = piper.GetArmGripperMsgs().gripper_state.grippers_angle
            if (
                max(abs(a - b) for a, b in zip(joints, JOINT_GOAL, strict=True)) < 200
                and abs(gripper - GRIPPER_GOAL) < 200
            ):
                break
            time.sleep(0.005)
        status = piper.GetArmStatus().arm_status
        return {
            "firmware": firmware_version(piper),
            "enabled": list(piper.GetArmEnableStatus()),
            "joints": joints,
            "gripper": gripper,
            "ctrl_mode": int(status.ctrl_mode),
            "arm_status": int(status.arm_status),
            "is_ok": bool(piper.isOk()),
        }
    finally:
        piper.DisconnectPort()


def firmware_version(piper: Any) -> object:
    """The SDK's firmware string, asking again while it has none. piper-sdk clears its reply
    buffer after sending the 0x4AF query, so a reply that comes back before that is wiped and
    the call returns -0x4AF (our reading of the SDK; a CI run once failed so)."""
    deadline = time.monotonic() + PATIENCE_S
    version = piper.GetPiperFirmwareVersion()
    while version == -0x4AF and time.monotonic() < deadline:
        piper.SearchPiperFirmwareVersion()
        time.sleep(0.2)
        version = piper.GetPiperFirmwareVersion()
    return version


def check(result: dict[str, Any]) -> None:
    assert result["firmware"] == "S-V1.6-3"
    assert result["enabled"] == [True] * 6
    assert max(abs(a - b) for a, b in zip(result["joints"], JOINT_GOAL, strict=True)) < 200
    assert abs(result["gripper"] - GRIPPER_GOAL) < 200
    assert result["ctrl_mode"] == 0x01 and result["arm_status"] == 0x00  # CAN control, normal
    assert result["is_ok"]


def test_piper_sdk_drives_the_emulator_in_process() -> None:
    channel = f"sdk_emu_{uuid.uuid4().hex[:10]}"
    bus = can.Bus(interface="virtual", channel=channel)
    with PiperEmulator(bus, load_arm_profile("piper_emulated")) as emulator:
        result = sdk_session(channel, "virtual")
        counts = dict(emulator.counters.by_id)
    bus.shutdown()
    assert emulator.error is None
    check(result)
    assert counts[0x472] == 12 and counts[0x4AF] >= 1  # the SDK's init queries arrived


def _private_netns_available() -> str | None:
    """Why the cross-process test cannot run here, or None."""
    if sys.platform != "linux" or shutil.which("unshare") is None or shutil.which("ip") is None:
        return "needs Linux with unshare(1) and ip(8)"
    probe = subprocess.run(
        ["unshare", "-rn", "sh", "-c", "ip link set lo up && ip route add 224.0.0.0/4 dev lo"],
        capture_output=True,
        text=True,
    )
    if probe.returncode != 0:
        return f"cannot create a private network namespace: {probe.stderr.strip()}"
    return None


def test_piper_sdk_drives_the_emulator_across_processes(tmp_path: Path) -> None:
    why = _private_netns_available()
    if why is not None:
        pytest.skip(why)
    client = tmp_path / "sdk_client.py"
    client.write_text(
        textwrap.dedent(
            f"""
            import json, runpy, warnings
            warnings.simplefilter("ignore", DeprecationWarning)
            module = runpy.run_path({str(Path(__file__))!r})
            print("RESULT " + json.dumps(module["sdk_session"]({GROUP!r}, "udp_multicast")))
            """
        )
    )
    # Everything below runs inside one private network namespace holding only lo: the emulator
    # process and the SDK process meet on the multicast group there, and nowhere else. The
    # emulator's own limit (600 s) only ends a forgotten one: the script stops it with SIGTERM.
    script = textwrap.dedent(
        f"""
        set -e
        ip link set lo up
        ip route add 224.0.0.0/4 dev lo
        {sys.executable} -m cueflow_rt.arm.emulator --interface udp_multicast \\
            --channel {GROUP} --seconds 600 > {tmp_path}/emulator.log 2>&1 &
        emulator=$!
        # Wait for the emulator to say it is up (its imports take seconds on a loaded machine);
        # starting the SDK client earlier makes it talk to nobody.
        for i in $(seq 2400); do grep -q emulated {tmp_path}/emulator.log && break; sleep 0.05; done
        grep -q emulated {tmp_path}/emulator.log || {{ echo "emulator did not start" >&2; exit 1; }}
        {sys.executable} {client}
        kill -TERM $emulator
        wait $emulator
        """
    )
    env = dict(os.environ, PYTHONPATH=str(REPO))
    done = subprocess.run(
        ["unshare", "-rn", "sh", "-c", script],
        capture_output=True,
        text=True,
        timeout=300,  # a bound for a hung child, not a timing claim
        cwd=REPO,
        env=env,
    )
    log = (tmp_path / "emulator.log").read_text()
    assert done.returncode == 0, done.stderr + log
    lines = [ln for ln in done.stdout.splitlines() if ln.startswith("RESULT ")]
    assert lines, done.stdout + done.stderr
    check(json.loads(lines[-1].removeprefix("RESULT ")))
    assert "stopped:" in log  # the emulator process shut down cleanly on SIGTERM
