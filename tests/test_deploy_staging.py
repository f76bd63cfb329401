"""Mobile-base staging: grasp detection (hysteresis, freshness, empty close), the checked stow
motion, the sequence against fakes of what it drives, and the whole sequence against the
emulated PiPER on python-can's virtual bus with the arm bridge.

Everything is driven by feedback values and states; no assertion is about wall-clock time. The
emulated run advances bridge and emulator in lockstep on one clock, so it plays out the same on
an idle machine and on a loaded one.
"""

from __future__ import annotations

import dataclasses
import math
import shutil
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import numpy.typing as npt
import pytest
from deploy_fakes import Lockstep
from test_bridge import decode, joint_commands

from cueflow_rt import _rust as r
from cueflow_rt.arm.kinematics import PiperKinematics
from cueflow_rt.bridge.staging.sequencer import (
    ArmFeedback,
    BaseMovingError,
    BridgeArmPort,
    GraspDetector,
    GraspStatus,
    GripperFeedback,
    SimulatedBase,
    StagingEvent,
    StagingSequencer,
    StagingState,
    StagingStateError,
    gripper_feedback,
    plan_stow,
)
from cueflow_rt.config import (
    ArmProfile,
    BaseProfile,
    KeepOutBox,
    ProfileError,
    load_arm_profile,
    load_base_profile,
)

FloatArray = npt.NDArray[np.float64]
PROFILES = Path(__file__).resolve().parents[1] / "hw_profiles"
GRASP_Q = np.array([0.3, 1.2, -1.0, 0.0, -0.3, 0.2])  # a handle in front of the base, clear
JOINT_LSB = np.pi / 180_000.0
APPROACH = np.array(
    [-0.15, -0.1, 0.1, 0.0, 0.0, 0.0]
)  # where the emulated arm starts, from GRASP_Q


@pytest.fixture(scope="module")
def arm() -> ArmProfile:
    return load_arm_profile("piper_emulated")


@pytest.fixture(scope="module")
def base() -> BaseProfile:
    return load_base_profile("lynx_m20")


@pytest.fixture(scope="module")
def kin(arm: ArmProfile) -> PiperKinematics:
    return PiperKinematics(arm)


class Frames:
    """Gripper frames on a synthetic clock at the feedback rate (200 Hz)."""

    def __init__(self) -> None:
        self.t = 0.0

    def next(
        self, width: float, effort: float = 1.0, enabled: bool = True, age: float = 0.001
    ) -> GripperFeedback:
        self.t += 0.005
        return GripperFeedback(width, effort, enabled, self.t, age)


def state_of(seq: StagingSequencer) -> StagingState:
    return seq.state  # a call, so the type checker keeps no narrowing across operator calls


def run(detector: GraspDetector, frames: list[GripperFeedback]) -> list[GraspStatus]:
    return [detector.update(f) for f in frames]


def transitions(statuses: list[GraspStatus]) -> int:
    return sum(s in (GraspStatus.GRASP_DETECTED, GraspStatus.GRASP_LOST) for s in statuses)


# --- the profile --------------------------------------------------------------------------------


def _copy_piper(tmp_path: Path) -> Path:
    target = tmp_path / "piper"
    shutil.copytree(PROFILES / "piper", target)
    return target / "arm.toml"


def test_staging_table_loads_with_the_arm_profile(arm: ArmProfile) -> None:
    s = arm.staging
    assert s.samples_on >= 1 and s.samples_off >= 1
    assert s.grasp_effort_off < s.grasp_effort_on <= arm.gripper.effort
    band = arm.gripper.empty_close_width + s.width_hysteresis
    assert band < arm.gripper.grasp_width_below


@pytest.mark.parametrize(
    ("old", "new", "field", "detail"),
    [
        ("samples_on = 5\n", "", "staging.samples_on", "missing"),
        ("\nenabled = false", "\nenabled = 1", "staging.enabled", "true or false"),
        ("grasp_effort_off = 0.25", "grasp_effort_off = 0.6", "staging.grasp_effort_off", "below"),
        ("grasp_effort_on = 0.5", "grasp_effort_on = 1.5", "staging.grasp_effort_on", "grip"),
        ("width_hysteresis = 0.002", "width_hysteresis = 0.02", "staging.width_hysteresis", "band"),
        (
            "holding_tolerance = 0.03",
            "holding_tolerance = 0.03\nextra = 1",
            "staging.extra",
            "unknown",
        ),
    ],
)
def test_a_wrong_staging_field_is_a_profile_error(
    tmp_path: Path, old: str, new: str, field: str, detail: str
) -> None:
    path = _copy_piper(tmp_path)
    text = path.read_text()
    assert old in text
    path.write_text(text.replace(old, new, 1))
    with pytest.raises(ProfileError) as info:
        load_arm_profile(path)
    assert info.value.field == field and detail in info.value.detail


def test_a_profile_without_a_staging_table_does_not_stage(tmp_path: Path) -> None:
    path = _copy_piper(tmp_path)
    text = path.read_text()
    start, end = text.index("[staging]"), text.index("[safety]")
    path.write_text(text[:start] + text[end:])
    profile = load_arm_profile(path)
    assert profile.staging is None
    with pytest.raises(ProfileError) as info:  # staging asked for anyway: a typed refusal
        GraspDetector(profile)
    assert info.value.field == "staging" and "missing" in info.value.detail


def test_the_shipped_profiles_keep_staging_off(arm: ArmProfile) -> None:
    # The arm on a fixed mount (and the embedded demo, which has no base) must never stage.
    assert arm.staging is not None and not arm.staging.enabled
    assert load_base_profile(arm.staging.base).name == "lynx_m20"


def test_the_holding_pose_must_suit_the_arm(arm: ArmProfile, base: BaseProfile) -> None:
    fakes = Fakes(arm)
    bad = dataclasses.replace(base, holding_pose=(0.0, 0.0, 0.0, 0.0, 0.0, 0.0))  # joint2 margin
    with pytest.raises(ProfileError) as info:
        StagingSequencer(arm, bad, arm=fakes.arm, inference=fakes.inference, base=fakes.base)
    assert info.value.field == "holding_pose.joints"
    loose = dataclasses.replace(base, holding_keeps_grip=False)
    with pytest.raises(ProfileError, match="keeps_grip"):
        StagingSequencer(arm, loose, arm=fakes.arm, inference=fakes.inference, base=fakes.base)


# --- grasp detection ------------------------------------------------------------------------------


def test_confirmed_only_after_consecutive_fresh_frames(arm: ArmProfile) -> None:
    d, f = GraspDetector(arm), Frames()
    n = arm.staging.samples_on
    out = run(d, [f.next(0.012) for _ in range(n - 1)] + [f.next(0.012, effort=0.0)])
    assert GraspStatus.GRASP_DETECTED not in out and not d.grasped
    out = run(d, [f.next(0.012) for _ in range(n)])
    assert out == [GraspStatus.NO_GRASP] * (n - 1) + [GraspStatus.GRASP_DETECTED]
    assert d.grasped and d.update(f.next(0.012)) is GraspStatus.GRASPED


def test_noise_around_the_thresholds_does_not_chatter(arm: ArmProfile) -> None:
    rng = np.random.default_rng(7)
    g, s = arm.gripper, arm.staging
    noise = rng.uniform(-0.8, 0.8, 600) * s.width_hysteresis / 2  # inside the hysteresis
    widths = g.grasp_width_below + noise
    # A single threshold flips on most of these frames: the test sequence is a hard one.
    naive = widths <= g.grasp_width_below
    assert np.count_nonzero(naive[1:] != naive[:-1]) > 100
    d, f = GraspDetector(arm), Frames()
    out = run(d, [f.next(float(w)) for w in widths])
    assert transitions(out) == 1 and d.grasped  # detected once, then held through the noise
    # Noise around the release edge while holding: at most one release, never back and forth.
    out = run(d, [f.next(float(w)) for w in g.grasp_width_below + s.width_hysteresis + noise])
    assert transitions(out) <= 1
    # Effort noise around the on-threshold with a good width: one decision at most.
    d = GraspDetector(arm)
    efforts = (
        s.grasp_effort_on + rng.uniform(-1, 1, 600) * (s.grasp_effort_on - s.grasp_effort_off) / 2.5
    )
    naive_e = efforts >= s.grasp_effort_on
    assert np.count_nonzero(naive_e[1:] != naive_e[:-1]) > 100
    assert transitions(run(d, [f.next(0.012, effort=float(e)) for e in efforts])) <= 1


def test_stale_feedback_is_ignored(arm: ArmProfile) -> None:
    d, f = GraspDetector(arm), Frames()
    too_old = arm.staging.feedback_max_age_s * 1.2
    out = run(d, [f.next(0.012, age=too_old) for _ in range(100)])
    assert set(out) == {GraspStatus.STALE} and not d.grasped
    assert d.update(None) is GraspStatus.STALE
    # The same frame seen again (the tick outpaces the gripper) is no new evidence.
    frame = f.next(0.012)
    assert GraspStatus.GRASP_DETECTED not in run(d, [frame] * 50)
    assert d.repeated_frames == 49
    # A stale gap breaks a run: samples_on - 1 good, one stale, samples_on - 1 good: nothing.
    n = arm.staging.samples_on
    good = [f.next(0.012) for _ in range(n - 2)]  # with the frame above, n - 1 in a row
    out = run(d, [*good, f.next(0.012, age=too_old), *[f.next(0.012) for _ in range(n - 1)]])
    assert GraspStatus.GRASP_DETECTED not in out
    assert d.update(f.next(0.012)) is GraspStatus.GRASP_DETECTED


def test_age_comes_from_the_aggregator(arm: ArmProfile) -> None:
    agg = r.ArmStateAggregator()
    data = r.encode_frame(0x2A8, {"stroke_m": 0.012, "effort_nm": 1.0, "enabled": True})
    agg.feed(0x2A8, data, 10.0)
    fresh = gripper_feedback(agg.state(10.001), 10.001)
    assert fresh is not None and fresh.enabled and fresh.width_m == pytest.approx(0.012)
    assert fresh.stamp == pytest.approx(10.0)
    late = 10.0 + 2 * arm.staging.feedback_max_age_s
    old = gripper_feedback(agg.state(late), late)
    assert old is not None and old.age_s == pytest.approx(2 * arm.staging.feedback_max_age_s)
    assert GraspDetector(arm).update(old) is GraspStatus.STALE
    assert gripper_feedback(r.ArmStateAggregator().state(0.0), 0.0) is None


def test_an_empty_close_is_not_a_grasp(arm: ArmProfile) -> None:
    g, s = arm.gripper, arm.staging
    d, f = GraspDetector(arm), Frames()
    # Jaws shut on nothing push against each other: full effort at the empty-close width.
    for width in (g.empty_close_width, g.empty_close_width + s.width_hysteresis, 0.0):
        assert GraspStatus.GRASP_DETECTED not in run(d, [f.next(width) for _ in range(100)])
    # Touching without squeezing, or a disabled gripper, is not a grasp either.
    assert GraspStatus.GRASP_DETECTED not in run(d, [f.next(0.012, effort=0.3) for _ in range(50)])
    assert GraspStatus.GRASP_DETECTED not in run(
        d, [f.next(0.012, enabled=False) for _ in range(50)]
    )
    # Held, then the object slips out and the jaws close on nothing: lost after samples_off.
    run(d, [f.next(0.012) for _ in range(s.samples_on)])
    assert d.grasped
    out = run(d, [f.next(g.empty_close_width) for _ in range(s.samples_off)])
    assert out[-1] is GraspStatus.GRASP_LOST and out.count(GraspStatus.GRASP_LOST) == 1


# --- the stow motion --------------------------------------------------------------------------------


def _clear(kin: PiperKinematics, arm: ArmProfile, q: npt.ArrayLike) -> bool:
    qa = np.asarray(q, dtype=np.float64)
    lo, hi = arm.limits.safe_lower - 1e-6, arm.limits.safe_upper + 1e-6
    return bool(np.all(qa >= lo) and np.all(qa <= hi)) and not kin.keep_out_hits(qa)


def test_the_stow_plan_is_smooth_inside_the_limits_and_ends_at_the_holding_pose(
    arm: ArmProfile, base: BaseProfile, kin: PiperKinematics
) -> None:
    plan = plan_stow(GRASP_Q, base.holding_pose, 0.0, arm, kin)
    assert plan.ok, plan.reason
    np.testing.assert_allclose(plan.actions[-1, :6], base.holding_pose, atol=1e-6)
    assert np.all(plan.actions[:, 6] == 0.0)  # the grip is kept
    assert all(_clear(kin, arm, a[:6]) for a in plan.actions)
    steps = np.abs(np.diff(np.vstack([np.append(GRASP_Q, 0.0), plan.actions]), axis=0))[:, :6]
    scaled = np.asarray(arm.limits.velocity) * arm.staging.stow_speed_scale
    assert np.all(steps <= scaled / arm.rates.action_hz + 1e-6)
    assert plan.checked_commands > len(plan.actions)  # the smoothed commands were checked too


def test_a_stow_through_a_keep_out_box_is_refused_and_nothing_is_queued(
    arm: ArmProfile, base: BaseProfile, kin: PiperKinematics
) -> None:
    # A box around the TCP halfway along the line (a shelf edge in the way, say).
    mid = (GRASP_Q + np.asarray(base.holding_pose)) / 2
    tcp = kin.tcp_pose(mid)[:3, 3]
    box = KeepOutBox("shelf_edge", tuple(tcp - 0.03), tuple(tcp + 0.03))
    blocked = dataclasses.replace(
        arm, safety=dataclasses.replace(arm.safety, keep_out=(*arm.safety.keep_out, box))
    )
    kin_b = PiperKinematics(blocked)
    assert not kin_b.keep_out_hits(GRASP_Q) and not kin_b.keep_out_hits(base.holding_pose)
    plan = plan_stow(GRASP_Q, base.holding_pose, 0.0, blocked, kin_b)
    assert not plan.ok and "shelf_edge" in plan.reason and len(plan.actions) == 0

    fakes = Fakes(blocked)
    seq = fakes.sequencer(blocked, base, kin_b)
    seq.start()
    events = fakes.grasp(seq)
    assert StagingEvent.STOW_REFUSED in events and state_of(seq) is StagingState.STOW_REFUSED
    assert "shelf_edge" in seq.refusal
    assert fakes.arm.pushes == [] and fakes.arm.flushes == 1  # flushed, then nothing sent
    assert fakes.log[-3:] == ["pause_inference", "flush_queue", "drop_rtc_leftover"]


# --- the sequence against fakes ---------------------------------------------------------------------


class FakeArm:
    def __init__(self, log: list[str], arm: ArmProfile) -> None:
        self.log = log
        self.pushes: list[npt.NDArray[np.float32]] = []
        self.flushes = 0
        self.buffered = 0
        self.hold = np.array([*GRASP_Q, 0.0])
        self.gripper_width = arm.gripper.width_min

    def flush_queue(self) -> int:
        self.log.append("flush_queue")
        self.flushes += 1
        self.buffered = 0
        return 3

    def push_actions(self, actions: npt.NDArray[np.float32]) -> bool:
        self.log.append("push_actions")
        self.pushes.append(actions)
        self.buffered = len(actions)
        return True

    def buffered_steps(self) -> int:
        return self.buffered

    def hold_target(self) -> FloatArray:
        return self.hold.copy()


class FakeInference:
    def __init__(self, log: list[str]) -> None:
        self.log = log
        self.running = False

    def pause_inference(self) -> None:
        self.log.append("pause_inference")
        self.running = False

    def resume_inference(self) -> None:
        self.log.append("resume_inference")
        self.running = True

    def drop_rtc_leftover(self) -> None:
        self.log.append("drop_rtc_leftover")

    def request_reground(self) -> None:
        self.log.append("request_reground")


class Fakes:
    def __init__(self, arm: ArmProfile) -> None:
        self.log: list[str] = []
        self.arm = FakeArm(self.log, arm)
        self.inference = FakeInference(self.log)
        self.base = SimulatedBase()
        self.frames = Frames()
        self.q = GRASP_Q.copy()
        self.profile = arm
        self.cycles = 0

    def sequencer(
        self, arm: ArmProfile, base: BaseProfile, kin: PiperKinematics, checks: int = 16
    ) -> StagingSequencer:
        return StagingSequencer(
            arm, base, arm=self.arm, inference=self.inference, base=self.base,
            kinematics=kin, checks_per_update=checks,
        )  # fmt: skip

    def feedback(self, width: float = 0.012, effort: float = 1.0) -> ArmFeedback:
        return ArmFeedback(self.frames.next(width, effort), self.q.copy(), 0.001)

    def grasp(self, seq: StagingSequencer, cycles: int = 400) -> list[StagingEvent]:
        """Squeeze until the stow is queued or refused."""
        events: list[StagingEvent] = []
        self.cycles = 0
        for _ in range(cycles):
            events.extend(seq.update(self.feedback()).events)
            self.cycles += 1
            if seq.state in (StagingState.STOWING, StagingState.STOW_REFUSED):
                break
        return events


def test_the_sequence_pauses_flushes_stows_waits_regrounds_and_places(
    arm: ArmProfile, base: BaseProfile, kin: PiperKinematics
) -> None:
    fakes = Fakes(arm)
    seq = fakes.sequencer(arm, base, kin, checks=8)
    assert seq.update(fakes.feedback()).state is StagingState.IDLE  # not started: drives nothing
    seq.start()
    assert fakes.log == ["resume_inference"]
    # Open jaws while the policy reaches: nothing happens.
    for _ in range(20):
        assert seq.update(fakes.feedback(width=0.04, effort=0.0)).event is StagingEvent.NONE
    events = fakes.grasp(seq)
    assert events == [StagingEvent.GRASP_DETECTED, StagingEvent.STOW_STARTED]
    # Checking took many cycles at 8 checks each, and nothing was queued before it ended.
    assert seq.plan is not None and seq.plan.checked_commands > 8 * 5
    assert fakes.cycles == arm.staging.samples_on - 1 + math.ceil(seq.plan.checked_commands / 8)
    assert fakes.log[1:] == ["pause_inference", "flush_queue", "drop_rtc_leftover", "push_actions"]
    plan = fakes.arm.pushes[0]
    np.testing.assert_allclose(plan[-1, :6], base.holding_pose, atol=1e-6)
    assert np.all(plan[:, 6] == 0.0)  # the commanded grip (hold target 0.0 < measured 0.012)

    # Midway, what is left of the move is re-asserted well inside the bridge's command timeout
    # (the same actions for the same steps), so a move longer than it is not braked.
    fakes.arm.buffered = 20
    refresh = int(arm.safety.command_timeout_s * arm.rates.command_hz) // 4
    for _ in range(refresh):
        assert seq.update(fakes.feedback()).state is StagingState.STOWING
    assert len(fakes.arm.pushes) == 2
    np.testing.assert_array_equal(fakes.arm.pushes[1], plan[-20:])
    del fakes.arm.pushes[1]
    # The plan runs out before the arm is measured at the holding pose: the pose is re-queued.
    fakes.arm.buffered = 1
    assert seq.update(fakes.feedback()).state is StagingState.STOWING
    assert len(fakes.arm.pushes) == 2 and np.allclose(fakes.arm.pushes[1][:, :6], base.holding_pose)
    fakes.q = np.asarray(base.holding_pose) + 0.5 * arm.staging.holding_tolerance
    assert seq.update(fakes.feedback()).event is StagingEvent.HOLDING_POSE_REACHED
    assert state_of(seq) is StagingState.WAITING_FOR_NAVIGATION

    fakes.base.drive(30)
    n_log = len(fakes.log)
    for _ in range(29):
        fakes.base.step()
        assert seq.update(fakes.feedback()).state is StagingState.WAITING_FOR_NAVIGATION
        with pytest.raises(BaseMovingError):
            seq.navigation_done()
    assert "resume_inference" not in fakes.log[n_log:] and not fakes.inference.running
    fakes.base.step()
    assert fakes.base.arrivals == 1 and fakes.base.base_moving() is False
    seq.navigation_done()
    assert fakes.log[-2:] == ["request_reground", "resume_inference"]
    assert state_of(seq) is StagingState.PLACING
    pushes = len(fakes.arm.pushes)
    fakes.arm.buffered = 0
    seq.update(fakes.feedback())
    assert len(fakes.arm.pushes) == pushes  # the policy owns the queue again
    # The policy opens the gripper at the placement site.
    events = [seq.update(fakes.feedback(width=0.03, effort=0.0)).event for _ in range(30)]
    assert events.count(StagingEvent.PLACED) == 1 and state_of(seq) is StagingState.DONE


def test_manipulation_is_refused_while_the_base_moves(
    arm: ArmProfile, base: BaseProfile, kin: PiperKinematics
) -> None:
    fakes = Fakes(arm)
    seq = fakes.sequencer(arm, base, kin)
    fakes.base.drive(1000)
    with pytest.raises(BaseMovingError, match="moving"):
        seq.start()
    fakes.base.report_lost()
    with pytest.raises(BaseMovingError, match="does not report"):
        seq.start()
    assert fakes.log == [] and state_of(seq) is StagingState.IDLE
    with pytest.raises(StagingStateError):
        seq.navigation_done()

    fakes.base = SimulatedBase()
    seq.base = fakes.base
    seq.start()
    fakes.base.drive(50)  # someone drives the base while the arm manipulates
    status = seq.update(fakes.feedback(width=0.04, effort=0.0))
    assert status.event is StagingEvent.BASE_MOVED and status.state is StagingState.INTERRUPTED
    assert fakes.log[-3:] == ["pause_inference", "flush_queue", "drop_rtc_leftover"]
    # A grasp-looking gripper while interrupted starts nothing.
    for _ in range(40):
        fakes.base.step()
        assert seq.update(fakes.feedback()).state is StagingState.INTERRUPTED
    assert fakes.arm.pushes == []
    with pytest.raises(BaseMovingError):
        seq.resume()
    while fakes.base.base_moving():
        fakes.base.step()
    seq.resume()
    assert fakes.log[-2:] == ["request_reground", "resume_inference"]
    assert state_of(seq) is StagingState.MANIPULATING
    # The grip it still has is confirmed afresh and starts the stow.
    assert StagingEvent.GRASP_DETECTED in fakes.grasp(seq)
    assert state_of(seq) is StagingState.STOWING


# --- the whole sequence on the emulated arm -----------------------------------------------------------


class RecordingPort(BridgeArmPort):
    def __init__(self, rig: Lockstep, log: list[str]) -> None:
        super().__init__(rig.bridge)
        self.log = log

    def flush_queue(self) -> int:
        self.log.append("flush_queue")
        return super().flush_queue()

    def push_actions(self, actions: npt.NDArray[np.float32]) -> bool:
        self.log.append("push_actions")
        return super().push_actions(actions)


class ScriptedPolicy(FakeInference):
    """Stands in for the inference loop: while running, a fresh chunk toward its goal every 13
    ticks (about 15 Hz): reach the handle with the jaws open, then close on it; after the
    re-ground, open them where the arm is (the placement)."""

    def __init__(self, rig: Lockstep, log: list[str]) -> None:
        super().__init__(log)
        self.rig = rig
        self.goal = np.array([*GRASP_Q, 0.04])
        self.regrounded = False
        self.pushes = 0

    def request_reground(self) -> None:
        super().request_reground()
        self.regrounded = True

    def on_tick(self) -> None:
        bridge = self.rig.bridge
        assert bridge.queue is not None
        joints = bridge.link.joints()
        if not self.running or joints is None or bridge.timer.ticks % 13:
            return
        q = np.asarray(joints[0])
        if self.regrounded:
            self.goal = np.array([*q, 0.05])
        elif np.max(np.abs(q - GRASP_Q)) < 0.02:
            self.goal = np.array([*GRASP_Q, 0.0])
        start = bridge.queue.hold_target.astype(np.float64)
        steps = 2 + int(np.max(np.abs(self.goal[:6] - start[:6])) / 0.04)  # 0.6 rad/s
        chunk = np.linspace(start, self.goal, steps + 1)[1:].astype(np.float32)
        bridge.push_chunk(chunk, bridge.queue.next_step)
        self.pushes += 1


@pytest.fixture
def lockstep() -> Iterator[Lockstep]:
    # The feedback timeout of the real profile (50 ms): with the shared clock it is exact. The
    # arm starts a little short of the handle with its jaws open (the policy's approach).
    ls = Lockstep(load_arm_profile("piper_emulated"), list(GRASP_Q + APPROACH), gripper_width=0.04)
    try:
        ls.start()
        ls.lock()
        yield ls
    finally:
        ls.close()


def test_the_sequence_on_the_emulated_arm(lockstep: Lockstep, base: BaseProfile) -> None:
    rig = lockstep
    arm = rig.profile
    rig.emulator.dynamics.object_width = 0.012  # a bag handle between the jaws
    log: list[str] = []
    port = RecordingPort(rig, log)
    policy = ScriptedPolicy(rig, log)
    moving_base = SimulatedBase()
    seq = StagingSequencer(
        arm, base, arm=port, inference=policy, base=moving_base, kinematics=rig.bridge.kinematics
    )
    seq.start()
    sent: list[tuple[StagingState, FloatArray]] = []
    events: list[StagingEvent] = []
    refused_while_moving = 0
    finished = (StagingState.DONE, StagingState.STOW_REFUSED, StagingState.GRASP_LOST)
    for _ in range(int(30 * arm.rates.command_hz)):  # 30 s of arm time at most
        res = lockstep.step()
        status = seq.update(port.feedback())
        events.extend(status.events)
        if res.sent is not None:
            sent.append((status.state, res.sent))
        if status.event is StagingEvent.HOLDING_POSE_REACHED:
            moving_base.drive(60)  # the operator drives to the placement site
        if state_of(seq) is StagingState.WAITING_FOR_NAVIGATION and moving_base.drives:
            moving_base.step()
            try:
                seq.navigation_done()
            except BaseMovingError:
                refused_while_moving += 1
        policy.on_tick()
        if seq.state in finished:
            break

    assert state_of(seq) is StagingState.DONE, (seq.state, seq.refusal, events)
    assert events == [
        StagingEvent.GRASP_DETECTED,
        StagingEvent.STOW_STARTED,
        StagingEvent.HOLDING_POSE_REACHED,
        StagingEvent.PLACED,
    ]
    assert not rig.bridge.fault_counts, rig.bridge.fault_counts  # no hold, no timeout, no e-stop
    assert rig.emulator.dynamics.gripper_target > 0.012  # opening to place
    i = log.index("pause_inference")
    assert log[i : i + 4] == ["pause_inference", "flush_queue", "drop_rtc_leftover", "push_actions"]
    last_resume = len(log) - 1 - log[::-1].index("resume_inference")
    assert log.index("request_reground") == last_resume - 1
    assert refused_while_moving == 59 and moving_base.arrivals == 1

    # What the bridge sent while stowing and waiting: inside the safe range, clear of every
    # keep-out box, the grip never opened past the object, and it arrived at the holding pose.
    kin = rig.bridge.kinematics
    carrying = [
        s for st, s in sent if st in (StagingState.STOWING, StagingState.WAITING_FOR_NAVIGATION)
    ]
    assert len(carrying) > arm.rates.command_hz  # more than a second of commands
    lo, hi = arm.limits.safe_lower - JOINT_LSB, arm.limits.safe_upper + JOINT_LSB
    for s in carrying:
        assert np.all(s[:6] >= lo) and np.all(s[:6] <= hi)
        assert not kin.keep_out_hits(s[:6])
        assert s[6] <= 0.012 + 1e-6
    np.testing.assert_allclose(
        carrying[-1][:6], base.holding_pose, atol=arm.staging.holding_tolerance
    )
    # And on the bus: every joint command of the run decodes inside the vendor limits, and the
    # gripper stayed enabled throughout.
    frames = rig.frames()
    commands = joint_commands(frames)
    assert len(commands) >= len(sent)
    for _, q in commands:
        assert np.all(q >= np.asarray(arm.limits.lower) - JOINT_LSB)
        assert np.all(q <= np.asarray(arm.limits.upper) + JOINT_LSB)
    grips = [decode(i, d) for _, i, d in frames if i == 0x159]
    assert grips and all(g["enable"] == "enable" for g in grips)


def test_abort_stops_the_scripted_move_and_hands_the_arm_back(
    arm: ArmProfile, base: BaseProfile, kin: PiperKinematics
) -> None:
    fakes = Fakes(arm)
    seq = fakes.sequencer(arm, base, kin)
    seq.start()
    fakes.grasp(seq)
    assert state_of(seq) is StagingState.STOWING and len(fakes.arm.pushes) == 1
    seq.abort()
    assert state_of(seq) is StagingState.IDLE
    assert fakes.log[-3:] == ["pause_inference", "flush_queue", "drop_rtc_leftover"]
    fakes.arm.buffered = 0
    for _ in range(50):  # nothing re-queued once aborted
        assert seq.update(fakes.feedback()).state is StagingState.IDLE
    assert len(fakes.arm.pushes) == 1
    seq.start()  # and it can start over
    assert state_of(seq) is StagingState.MANIPULATING and fakes.log[-1] == "resume_inference"
