"""SIGINT and SIGTERM outside ``ArmBridge.run``: between calls, during a lifecycle call, during
``deactivate``. An active arm ends as in ``run`` (hold, then the damped e-stop 0x150 = 01; no
disable); only then does the signal have its usual effect: KeyboardInterrupt, or SystemExit(143)
where SIGTERM would have ended the process. The handlers are the bridge's from its first lifecycle call on
the main thread until ``close()``.

Signals come from ``signal.raise_signal``, whose handler runs before it returns (a timer could
fire before the bridge installed its handler, or after it restored the previous one, and end the
test process), raised from inside the bridge's calls by hooks. The bridge and the emulator run
in lockstep (test_bridge_faults.FaultLockstep): the hold is asserted in ticks, not seconds.
"""

from __future__ import annotations

import signal
import threading
from collections.abc import Iterator
from types import FrameType
from typing import Any

import numpy as np
import pytest
from deploy_fakes import PATIENCE_S
from test_bridge import count, fast_profile, joint_commands
from test_bridge_faults import (
    GOAL,
    FaultLockstep,
    _grip_then,
    _held_then_stopped,
    estop_index,
    locked,
    no_power_cut,
    policy,
    signal_at_tick,
    ticks,
)

from cueflow_rt.arm import bridge as bridge_module
from cueflow_rt.arm.bridge import ArmBridge, BridgeState
from cueflow_rt.arm.configure import check_firmware
from cueflow_rt.arm.safety import Fault

pytestmark = pytest.mark.skipif(
    threading.current_thread() is not threading.main_thread(), reason="signals need main"
)
SIGTERM_EXIT = 128 + signal.SIGTERM  # what a shell reports for a process SIGTERM ended


@pytest.fixture(autouse=True)
def python_defaults() -> Iterator[None]:
    """Python's own handlers (SIGINT raises KeyboardInterrupt, SIGTERM ends the process) under
    the bridge's, whatever the test runner installed; put back afterwards."""
    saved = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}
    signal.signal(signal.SIGINT, signal.default_int_handler)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    try:
        yield
    finally:
        for sig, handler in saved.items():
            signal.signal(sig, handler)


@pytest.fixture
def rig() -> Iterator[FaultLockstep]:
    """Configured, activated (the arm enabled, holding its measured pose), locked."""
    yield from locked(fast_profile())


@pytest.fixture
def gripping_rig() -> Iterator[FaultLockstep]:
    """As test_bridge_faults': the gripper open at 5 cm, to close on a 2 cm object."""
    yield from locked(fast_profile(), gripper_width=0.05)


@pytest.fixture
def gripping_rig_1s() -> Iterator[FaultLockstep]:
    """As ``gripping_rig``, with a 1 s hold: longer than any brake (at most 0.57 s)."""
    yield from locked(fast_profile(hold_then_estop_s=1.0), gripper_width=0.05)


@pytest.fixture
def started() -> Iterator[FaultLockstep]:
    """Not started: the test configures (and activates) itself."""
    rig = FaultLockstep(fast_profile())
    try:
        yield rig
    finally:
        rig.close()


def lock_when_paced(rig: FaultLockstep) -> None:
    """Lock the rig when the bridge first paces a loop (the fail_safe after a real-time
    activation), as ``locked`` does after ``start``: the ticks from then on are lockstep."""

    def paced() -> Iterator[int]:
        rig.lock()
        yield from rig.paced()

    rig.bridge._paced = paced  # type: ignore[method-assign]


def signal_at_step(rig: FaultLockstep, step: int, signum: int) -> None:
    """Raise ``signum`` once, inside the bridge's next paced loop, before its tick ``step``."""
    inner = rig.bridge._paced
    raised = False

    def paced() -> Iterator[int]:
        nonlocal raised
        for k in inner():
            if k == step and not raised:
                raised = True
                signal.raise_signal(signum)
            yield k

    rig.bridge._paced = paced  # type: ignore[method-assign]


def held_still_then_stopped(rig: FaultLockstep, mark: int, q: np.ndarray) -> None:
    """From bus index ``mark``: joint commands at ``q`` for hold_then_estop_s (in ticks), then
    the damped e-stop; no disable, no reset."""
    frames = rig.frames()
    stop = estop_index(frames[mark:]) + mark
    commands = np.array([c for _, c in joint_commands(frames[mark:stop])])
    hold_ticks = ticks(rig.profile, rig.profile.safety.hold_then_estop_s)
    assert hold_ticks <= len(commands) <= hold_ticks + 1, len(commands)
    np.testing.assert_allclose(commands, np.broadcast_to(q, commands.shape), atol=1e-3)
    no_power_cut(frames)


def test_sigterm_between_activate_and_run_holds_then_estops_then_exits(
    rig: FaultLockstep,
) -> None:
    bridge = rig.bridge
    mark = len(rig.frames())
    q = rig.measured()
    with pytest.raises(SystemExit) as exited:
        signal.raise_signal(signal.SIGTERM)  # nothing of the bridge's runs: it acts at once
    assert exited.value.code == SIGTERM_EXIT  # and this process is still alive
    assert bridge.state is BridgeState.ESTOPPED and bridge.stop_fault is Fault.SIGNAL
    held_still_then_stopped(rig, mark, q)


def test_sigterm_between_runs_decelerates_then_estops(gripping_rig: FaultLockstep) -> None:
    rig = gripping_rig
    bridge = rig.bridge
    mark = _grip_then(rig)
    before = bridge.timer.ticks
    bridge.run(0.1, on_tick=policy(bridge, GOAL))  # returns moving, as a run() that ends does
    before = bridge.timer.ticks - before
    with pytest.raises(SystemExit) as exited:
        signal.raise_signal(signal.SIGTERM)
    assert exited.value.code == SIGTERM_EXIT
    assert bridge.state is BridgeState.ESTOPPED and bridge.stop_fault is Fault.SIGNAL
    _held_then_stopped(rig, mark, before=before)  # decelerating, grip kept, then the e-stop


def test_sigint_during_activate_finishes_it_then_holds_and_estops(
    started: FaultLockstep, monkeypatch: pytest.MonkeyPatch
) -> None:
    rig = started
    bridge = rig.bridge
    rig.start(activate=False)
    mark = len(rig.frames())
    enable = bridge._enable_joints
    enabled_at: list[np.ndarray] = []

    def enable_then_sigint() -> None:  # the arm is enabled, the hold not yet set up
        enable()
        enabled_at.append(rig.measured())
        signal.raise_signal(signal.SIGINT)

    monkeypatch.setattr(bridge, "_enable_joints", enable_then_sigint)
    lock_when_paced(rig)
    with pytest.raises(KeyboardInterrupt):
        bridge.activate()
    assert bridge.state is BridgeState.ESTOPPED and bridge.stop_fault is Fault.SIGNAL
    frames = rig.frames()
    assert count(frames[mark:], 0x471, action="enable") >= 1
    held_still_then_stopped(rig, mark, enabled_at[0])  # at the activation pose: no jump


def test_sigterm_during_configure_finishes_it_and_moves_nothing(
    started: FaultLockstep, monkeypatch: pytest.MonkeyPatch
) -> None:
    rig = started

    def check_then_sigterm(*args: Any) -> Any:  # before the firmware limits are written
        version = check_firmware(*args)
        signal.raise_signal(signal.SIGTERM)
        return version

    monkeypatch.setattr(bridge_module, "check_firmware", check_then_sigterm)
    with pytest.raises(SystemExit) as exited:
        rig.start(activate=False)
    assert exited.value.code == SIGTERM_EXIT
    bridge = rig.bridge
    assert bridge.state is BridgeState.INACTIVE  # configure ran to its end
    assert bridge.firmware_limits is not None  # written and read back, not left half-way
    frames = rig.frames()
    assert count(frames, 0x471) == 0 and not joint_commands(frames)  # nothing enabled or moved
    assert count(frames, 0x150) == 0


def test_sigterm_during_deactivate_holds_on_until_the_estop(
    gripping_rig_1s: FaultLockstep,
) -> None:
    rig = gripping_rig_1s
    bridge = rig.bridge
    _grip_then(rig)
    bridge.run(0.1, on_tick=policy(bridge, GOAL))
    mark = len(rig.frames())
    signal_at_step(rig, 3, signal.SIGTERM)  # braking, still moving
    with pytest.raises(SystemExit):
        bridge.deactivate()
    # Not INACTIVE (braked to a stop well within the hold, holding powered, with nobody left
    # to command it): held on for the whole hold, then e-stopped.
    assert bridge.state is BridgeState.ESTOPPED and bridge.stop_fault is Fault.SIGNAL
    _held_then_stopped(rig, mark, before=3)


def test_sigint_in_run_without_its_handlers_holds_estops_then_raises(
    gripping_rig: FaultLockstep,
) -> None:
    rig = gripping_rig
    bridge = rig.bridge
    mark = _grip_then(rig)
    with pytest.raises(KeyboardInterrupt):
        bridge.run(5.0, on_tick=signal_at_tick(bridge, signal.SIGINT, 20), handle_signals=False)
    assert bridge.state is BridgeState.ESTOPPED and bridge.stop_fault is Fault.SIGNAL
    _held_then_stopped(rig, mark, before=20)


def test_a_second_sigint_does_not_cut_the_hold_short(rig: FaultLockstep) -> None:
    bridge = rig.bridge
    mark = len(rig.frames())
    q = rig.measured()
    signal_at_step(rig, 10, signal.SIGINT)  # the operator presses Ctrl-C again, mid-hold
    with pytest.raises(KeyboardInterrupt):
        signal.raise_signal(signal.SIGINT)
    assert bridge.state is BridgeState.ESTOPPED
    held_still_then_stopped(rig, mark, q)


def test_handlers_are_the_bridges_from_configure_until_close(started: FaultLockstep) -> None:
    rig = started
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
    rig.start()
    assert signal.getsignal(signal.SIGINT) is not signal.default_int_handler
    assert signal.getsignal(signal.SIGTERM) is not signal.SIG_DFL
    rig.bridge.close()
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL
    rig.lock()
    n = len(rig.frames())
    with pytest.raises(KeyboardInterrupt):  # Python's own handler, straight away
        signal.raise_signal(signal.SIGINT)
    assert len(rig.frames()) == n  # the closed bridge sent nothing


def test_close_leaves_a_handler_installed_after_the_bridges(started: FaultLockstep) -> None:
    rig = started
    rig.start()
    seen: list[int] = []

    def host_handler(signum: int, frame: FrameType | None) -> None:
        seen.append(signum)

    signal.signal(signal.SIGTERM, host_handler)
    rig.bridge.close()
    assert signal.getsignal(signal.SIGTERM) is host_handler
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler


def test_off_the_main_thread_no_handlers_are_installed(started: FaultLockstep) -> None:
    rig = started
    failed: list[BaseException] = []

    def start() -> None:
        try:
            rig.start()
        except BaseException as error:
            failed.append(error)

    thread = threading.Thread(target=start)
    thread.start()
    thread.join(30)
    assert not failed and rig.bridge.state is BridgeState.ACTIVE
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL


def test_handle_signals_false_installs_nothing(started: FaultLockstep) -> None:
    rig = started
    rig.bridge = ArmBridge(
        rig.profile,
        rig.bridge_bus,
        clock=rig.clock,
        handle_signals=False,
        configure_timeout_s=PATIENCE_S,
        enable_timeout_s=PATIENCE_S,
    )
    rig.start()
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL


def test_an_ignored_sigterm_stays_ignored_once_the_arm_is_safe(started: FaultLockstep) -> None:
    rig = started
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    rig.start()
    rig.lock()
    signal.raise_signal(signal.SIGTERM)  # the arm is made safe, and nothing is raised
    assert rig.bridge.state is BridgeState.ESTOPPED and rig.bridge.stop_fault is Fault.SIGNAL
    assert count(rig.frames(), 0x150, estop="quick_stop") >= 1
