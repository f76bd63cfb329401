"""Phase strength in the evaluation: the gripper's projected patch, the schedule's ends, the
constant default's bit-exact chunks, bad cues, and the command line's rows."""

from __future__ import annotations

import numpy as np
import numpy.typing as npt
import pytest
import torch

from cueflow_rt.arm.kinematics import PiperKinematics
from cueflow_rt.config import load_arm_profile
from cueflow_rt.eval.cli import methods_from_args, parser
from cueflow_rt.eval.methods import MethodSpec, PolicyMethod
from cueflow_rt.eval.phase import (
    PATCH_SCHEDULE,
    ConstantRule,
    GripperProjector,
    NoCuePeakError,
    PhaseRule,
    cue_peak,
)
from cueflow_rt.grounding import OfflineBackend
from cueflow_rt.grounding.cue import gaussian_cue, zero_cue
from cueflow_rt.grounding.system2 import CueReady, ground_instruction
from cueflow_rt.grounding.transform import PolicyImageTransform
from cueflow_rt.policy import CueflowVLA, tiny_base_config
from cueflow_rt.policy.config import BaseConfig
from cueflow_rt.sim.camera import Camera
from cueflow_rt.sim.expert import grasp_rotation
from cueflow_rt.sim.record import RecordConfig, Recorder
from cueflow_rt.sim.render import ARM_ID, Renderer
from cueflow_rt.sim.scene import Scene, Setting, Viewpoint
from cueflow_rt.sim.setup import CameraSetup, build_scene
from cueflow_rt.steer import AdapterConfig, CueAdapter
from cueflow_rt.steer.predictor import ChunkPredictor

torch.set_num_threads(1)
FloatArray = npt.NDArray[np.float64]


@pytest.fixture(scope="module")
def projector(kinematics: PiperKinematics) -> GripperProjector:
    cameras = CameraSetup.from_profiles()
    return GripperProjector(kinematics, Camera(cameras.third_person, cameras.third_person_mount))


def scene(seed: int, setting: Setting = Setting.I) -> Scene:
    return build_scene(setting, seed, Viewpoint.TRAINING, CameraSetup.from_profiles())


def transform_for(s: Scene, config: BaseConfig | None = None) -> PolicyImageTransform:
    k = s.third_person.intrinsics
    return (config or BaseConfig()).image_transform(k.width, k.height)


def reach(
    kin: PiperKinematics, s: Scene, above_m: float, aside_m: tuple[float, float] = (0.0, 0.0)
) -> FloatArray:
    """Joints putting the TCP ``above_m`` over the target's grasp point (moved ``aside_m`` in
    x, y), grasp-oriented (tipped outward as far as a far bag needs, as the expert does)."""
    bag = s.target_bag
    goal = np.eye(4)
    goal[:3, 3] = bag.grasp_point + np.array([*aside_m, above_m])
    for pitch_deg in range(0, 75, 15):
        goal[:3, :3] = grasp_rotation(bag, np.zeros(2), np.deg2rad(pitch_deg))
        result = kin.ik(goal, s.world.arm.q)
        if result.converged:
            return np.asarray(result.q, dtype=np.float64)
    raise AssertionError(f"no grasp pose reaches {bag.name}")


class GripperOnly:
    """The renderer's arm with every link folded into the TCP (zero-length links are skipped):
    the id buffer's arm pixels are then the palm and fingers alone."""

    def __init__(self, kin: PiperKinematics) -> None:
        self.kin = kin

    def link_origins(self, q: FloatArray) -> FloatArray:
        tcp = self.kin.tcp_pose(q)[:3, 3]
        return np.repeat(tcp[None], 8, axis=0)

    def tcp_pose(self, q: FloatArray) -> FloatArray:
        return self.kin.tcp_pose(q)


def drawn_gripper_patch(kin: PiperKinematics, s: Scene) -> tuple[float, float] | None:
    """(col, row) patch of the drawn gripper's pixel centroid in the scene's first frame (its
    jittered camera, full resolution), or None when none of it is in view."""
    frame = Renderer(GripperOnly(kin)).render(s.world, s.third_person.camera(0), with_ids=True)
    assert frame.ids is not None
    ys, xs = np.nonzero(frame.ids == ARM_ID)
    if len(xs) == 0:
        return None
    col, row = transform_for(s).to_patch(np.array([[xs.mean(), ys.mean()]]))[0]
    return float(col), float(row)


def state_of(q: FloatArray) -> FloatArray:
    return np.array([*q, 0.06])  # six joints and an open gripper


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_projected_gripper_lands_on_the_drawn_gripper(
    kinematics: PiperKinematics, projector: GripperProjector, seed: int
) -> None:
    s = scene(seed)
    # In the waiting pose the TCP is above the frame (at most the palm shows at its top edge).
    ready = projector.pixel(state_of(s.world.arm.q), 1280, 720)
    assert ready is not None and ready[1] < 0.0
    for above in (0.15, 0.08):  # approaching, pre-grasp
        s.world.arm.q = reach(kinematics, s, above)
        drawn = drawn_gripper_patch(kinematics, s)
        projected = projector.patch(state_of(s.world.arm.q), transform_for(s))
        assert drawn is not None and projected is not None
        # Nominal camera vs the scene's jittered one, TCP vs the palm's centroid: within 1 patch.
        assert np.hypot(drawn[0] - projected[0], drawn[1] - projected[1]) < 1.0, (drawn, projected)


def test_phase_strength_is_full_far_and_floor_at_the_target(
    kinematics: PiperKinematics, projector: GripperProjector
) -> None:
    rule, sched = PhaseRule(projector), PATCH_SCHEDULE
    s = scene(4)
    t = transform_for(s)
    _, cue = Recorder(kinematics, load_arm_profile("piper")).ground_truth_cue(s, s.target)
    assert rule(state_of(s.world.arm.q), cue, t) == sched.max_strength  # waiting, out of view
    path = [(0.2, (0.0, 0.3)), (0.15, (0.0, 0.15)), (0.1, (0.0, 0.1)), (0.0, (0.0, 0.0))]
    strengths = [rule(state_of(reach(kinematics, s, h, a)), cue, t) for h, a in path]
    assert strengths == sorted(strengths, reverse=True), strengths  # lower as it closes in
    # At the grasp point: the floor, give or take the cue's peak cell vs the handle in view.
    assert strengths[-1] < sched.min_strength + 0.05, strengths
    # A cue peaked on the gripper's own pixel: exactly the floor; 5 patches off: exactly full.
    state = state_of(reach(kinematics, s, 0.08))
    pixel = projector.pixel(state, t.source_width, t.source_height)
    assert pixel is not None
    assert rule(state, gaussian_cue(t, (pixel[0], pixel[1])), t) == sched.min_strength
    far = gaussian_cue(t, (pixel[0] + 5 * 80.0, pixel[1]))  # 80 source px per patch
    assert rule(state, far, t) == sched.max_strength


def test_a_cue_without_a_peak_is_typed_and_steers_at_full_strength(
    projector: GripperProjector,
) -> None:
    t = PolicyImageTransform(1280, 720, 64, 64, 4)
    with pytest.raises(NoCuePeakError):
        cue_peak(zero_cue(t))
    assert PhaseRule(projector)(np.zeros(7), zero_cue(t), t) == PATCH_SCHEDULE.max_strength
    bad = zero_cue(t)
    bad[3, 3] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        cue_peak(bad)
    with pytest.raises(ValueError, match="rows, cols"):
        cue_peak(np.ones(16))
    flat = zero_cue(t)
    flat[2:4, 5:9] = 1.0  # a flat top (binary, bbox cue) peaks at its middle
    assert cue_peak(flat) == (6.5, 2.5)


def steered_predictor(config: BaseConfig) -> ChunkPredictor:
    """A tiny base with a random (not zero-initialized) adapter: strength changes its chunks."""
    torch.manual_seed(0)
    base = CueflowVLA(config)
    adapter = CueAdapter(AdapterConfig.for_policy(base.spec, config.cue_grid, "per_dim"))
    with torch.no_grad():
        for p in adapter.parameters():
            p.add_(0.2 * torch.randn_like(p))
    return ChunkPredictor(base, adapter, seed=5)


def test_constant_default_reproduces_the_unscheduled_chunks(
    kinematics: PiperKinematics, projector: GripperProjector
) -> None:
    config = tiny_base_config()
    predictor = steered_predictor(config)
    recorder = Recorder(
        kinematics, load_arm_profile("piper"), RecordConfig(image_size=32, cue_patch=4)
    )
    s = scene(2, Setting.II)
    instruction = f"give me the {s.target_bag.spec.descriptor.value} bag"
    first = recorder.renderer.render(s.world, s.third_person.camera(0)).rgb
    t = transform_for(s, config)
    grounded = ground_instruction(first, instruction, OfflineBackend(), t)
    assert isinstance(grounded, CueReady)
    # Near the target, so the phase rule's strength is well below 1.
    s.world.arm.q = reach(kinematics, s, 0.0)
    views = recorder.observe(s, 0)
    state = state_of(s.world.arm.q).astype(np.float32)

    def chunks(method: PolicyMethod | None) -> list[npt.NDArray[np.float32]]:
        if method is None:  # the call the evaluation made before strength rules
            predictor.reset()
            return [predictor.predict(views, state, grounded.prompt, grounded.cue) for _ in (1, 2)]
        assert method.begin(s, first, instruction) is None
        return [method.chunk(views, state) for _ in (1, 2)]

    before = chunks(None)
    default = PolicyMethod(predictor, OfflineBackend())
    assert isinstance(default.strength, ConstantRule) and default.strength.strength == 1.0
    for a, b in zip(before, chunks(default), strict=True):
        assert np.array_equal(a, b)
    assert default.strengths == [1.0, 1.0]
    phase = PolicyMethod(predictor, OfflineBackend(), strength=PhaseRule(projector))
    phased = chunks(phase)
    assert all(v < 0.5 for v in phase.strengths), phase.strengths
    assert not np.array_equal(phased[0], before[0])  # the strength reaches the sampler


def test_strength_rows_on_the_command_line() -> None:
    args = ["--base", "b", "--adapter", "a", "--oracle-cue", "--strength", "constant", "phase"]
    specs = methods_from_args(parser().parse_args(args))
    rows = [(s.label, s.strength) for s in specs]
    assert rows == [
        ("Base", "constant"),
        ("Ours", "constant"),
        ("Ours (oracle)", "constant"),
        ("Ours [phase]", "phase"),
        ("Ours (oracle) [phase]", "phase"),
    ]
    ablation = ["--base", "b", "--ablation", "full=c:/x/a", "--ablation", "phase=c:/x/a:phase"]
    specs = methods_from_args(parser().parse_args(ablation))
    assert [(s.label, s.adapter, s.strength) for s in specs] == [
        ("Ours [full]", "c:/x/a", "constant"),
        ("Ours [phase]", "c:/x/a", "phase"),
    ]
    with pytest.raises(SystemExit):  # one label twice would share its records
        methods_from_args(parser().parse_args([*ablation, "--adapter", "a", "--strength", "phase"]))
    with pytest.raises(ValueError, match="steered"):
        MethodSpec("Base", "policy", "b", strength="phase")
    with pytest.raises(ValueError, match="unknown strength"):
        MethodSpec("Ours", "policy", "b", "a", strength="ramp")


def test_the_noise_scale_reaches_the_learned_rows_only() -> None:
    args = ["--base", "b", "--adapter", "a", "--expert", "--geometric", "--noise-scale", "0.5"]
    specs = methods_from_args(parser().parse_args(args))
    assert {s.label: s.noise_scale for s in specs} == {
        "Base": 0.5,
        "MOKA-like (geometric)": 1.0,
        "Ours": 0.5,
        "expert (oracle)": 1.0,
    }
    with pytest.raises(ValueError, match="learned policy"):
        MethodSpec("expert", "expert", noise_scale=0.5)


@pytest.mark.parametrize("bad", ["-0.5", "nan", "inf", "cold"])
def test_a_bad_noise_scale_is_refused_by_both_evaluation_commands(
    bad: str, capsys: pytest.CaptureFixture[str]
) -> None:
    from cueflow_rt.eval.latency import main as latency_success_main

    with pytest.raises(SystemExit) as exit_info:
        parser().parse_args(["--base", "b", "--noise-scale", bad])
    assert exit_info.value.code == 2 and "--noise-scale" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exit_info:
        latency_success_main(["--base", "b", "--noise-scale", bad])
    assert exit_info.value.code == 2 and "--noise-scale" in capsys.readouterr().err
    with pytest.raises(ValueError, match="noise_scale"):
        MethodSpec("Base", "policy", "b", noise_scale=-1.0)
