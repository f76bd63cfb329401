"""``cueflow demo`` end to end on loopback with tiny randomly initialised checkpoints saved here:
the emulator on a virtual bus, the sim and its cameras, the server and the bridge; a short
episode (a 2 s time limit: it need not succeed). Checks the run folder and that the bus carried
only checked frames. The timeouts of the link and of the feedback watchdog are generous: the
test is about the pieces working together, and a shared machine may starve any of its threads."""

from __future__ import annotations

import time
import uuid
from pathlib import Path

import can
import numpy as np
import pytest
import torch
from bus_doubles import BusRecorder

from cueflow_rt import _rust as r
from cueflow_rt.config import load_arm_profile
from cueflow_rt.demo.cli import DEFAULT_SEED, DemoOptions, demo_main, run_demo
from cueflow_rt.demo.world import SimTask
from cueflow_rt.policy.checkpoint import save_base
from cueflow_rt.policy.config import tiny_base_config
from cueflow_rt.policy.model import CueflowVLA
from cueflow_rt.sim.scene import Setting, Viewpoint
from cueflow_rt.sim.setup import CameraSetup, build_scene
from cueflow_rt.steer import AdapterConfig, CueAdapter
from cueflow_rt.steer.adapter import save_adapter

JOINT_LSB = np.pi / 180_000.0
HOST_IDS = {0x151, 0x155, 0x156, 0x157, 0x159, 0x471, 0x472, 0x474, 0x475, 0x477, 0x47A,
            0x47D, 0x4AF}  # fmt: skip
FEEDBACK_IDS = set(range(0x2A1, 0x2A9)) | set(range(0x251, 0x257)) | set(range(0x261, 0x267))
FEEDBACK_IDS |= {0x473, 0x476, 0x47B, 0x47C, 0x47E, 0x4AF}


@pytest.fixture(scope="module")
def checkpoints(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """A tiny random base whose action statistics sit at the demo scene's waiting pose (so its
    random chunks stay near it), and a tiny random adapter."""
    torch.manual_seed(0)
    root = tmp_path_factory.mktemp("ckpt")
    base = CueflowVLA(tiny_base_config())
    scene = build_scene(Setting.III, DEFAULT_SEED, Viewpoint.TRAINING, CameraSetup.from_profiles())
    q = torch.tensor([*scene.world.arm.q, 0.03], dtype=torch.float32)
    spread = torch.tensor([0.05] * 6 + [0.005])
    base.set_normalization(q, spread, q, torch.full((7,), 0.5))
    save_base(root / "base", base)
    adapter = CueAdapter(AdapterConfig.for_policy(base.spec, base.config.cue_grid, "per_dim"))
    save_adapter(root / "adapter", adapter)
    return root / "base", root / "adapter"


def _decode_all(frames: list[tuple[float, int, bytes]]) -> list[tuple[int, r.Frame]]:
    out = []
    for _, can_id, data in frames:
        frame = r.decode_frame(can_id, data)  # a malformed frame of a known ID raises here
        assert isinstance(frame, r.Frame), hex(can_id)
        out.append((can_id, frame))
    return out


@pytest.mark.slow
@pytest.mark.filterwarnings("ignore::ResourceWarning", "ignore::DeprecationWarning")
def test_demo_runs_a_short_episode_and_writes_its_run_folder(
    checkpoints: tuple[Path, Path], tmp_path: Path
) -> None:
    base, adapter = checkpoints
    channel = f"demo_test_{uuid.uuid4().hex[:8]}"
    recorder = BusRecorder(can.Bus(interface="virtual", channel=channel))
    try:
        result = run_demo(DemoOptions(base=base, adapter=adapter, out=tmp_path / "run",
                                      time_limit_s=2.0, channel=channel,
                                      feedback_timeout_s=2.0, request_timeout_s=5.0,
                                      first_request_timeout_s=120.0))  # fmt: skip
        frames = recorder.frames()
        for _ in range(100):  # let the recorder's thread take what is left on the bus
            time.sleep(0.1)
            if len(recorder.frames()) == len(frames):
                break
            frames = recorder.frames()
    finally:
        recorder.close()
    assert result.error is None, result.error
    assert result.grounding is not None and result.grounding["status"] == "ready"
    assert result.grounding["label"] == "order 2"
    assert result.outcome is not None and not result.success  # 2 s: not enough to deliver
    for name in ("overlay.png", "trajectory.png", "latency.png", "strip.png", "result.json"):
        path = tmp_path / "run" / name
        assert path.is_file() and path.stat().st_size > 0, name
    assert result.timing["done_s"] is not None  # back at the waiting pose
    # Replies went into the queue by their stamps: used, or (on a starved machine, after their
    # whole horizon had run) dropped as expired; never executed late.
    assert result.timing["observations"]
    accepted, stale = result.timing["chunks_accepted"], result.timing["stale_steps_dropped"]
    assert isinstance(accepted, int) and isinstance(stale, int)
    assert accepted > 0 or stale >= tiny_base_config().horizon

    # The bus: known frames only, every one decodes; nothing that drops or e-stops the arm.
    decoded = _decode_all(frames)
    ids = {i for i, _ in decoded}
    assert ids <= HOST_IDS | FEEDBACK_IDS, sorted(hex(i) for i in ids - HOST_IDS - FEEDBACK_IDS)
    assert not any(i == 0x150 for i, _ in decoded)  # no e-stop, no reset
    assert not any(i == 0x471 and f["action"] == "disable" for i, f in decoded)
    # Every joint command inside the vendor limits and within the step clamp of the feedback.
    profile = load_arm_profile("piper_emulated")
    lower, upper = np.asarray(profile.limits.lower), np.asarray(profile.limits.upper)
    clamp = np.asarray(profile.safety.step_clamp_joint)
    feedback: dict[int, tuple[float, ...]] = {}
    command: dict[int, tuple[float, ...]] = {}
    checked = 0
    for can_id, frame in decoded:
        if can_id in (0x2A5, 0x2A6, 0x2A7):
            feedback[can_id] = tuple(frame["q_rad"])  # type: ignore[arg-type]
        elif can_id in (0x155, 0x156, 0x157):
            command[can_id] = tuple(frame["q_rad"])  # type: ignore[arg-type]
            if can_id == 0x157 and len(command) == 3 and len(feedback) == 3:
                q = np.array([v for k in (0x155, 0x156, 0x157) for v in command[k]])
                fb = np.array([v for k in (0x2A5, 0x2A6, 0x2A7) for v in feedback[k]])
                assert np.all(q >= lower - JOINT_LSB) and np.all(q <= upper + JOINT_LSB)
                assert np.all(np.abs(q - fb) <= clamp + 0.005), (q, fb)
                checked += 1
                command = {}
    assert checked > 100  # the 200 Hz tick ran


def test_the_demo_names_a_missing_checkpoint(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    missing = tmp_path / "nowhere" / "base"
    assert demo_main(["--base", str(missing), "--adapter", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "no base checkpoint" in err and str(missing) in err
    with pytest.raises(SystemExit):
        demo_main(["--flow-steps", "0"])
    assert "--flow-steps must be at least 1" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        demo_main(["--noise-scale", "-1"])
    assert "--noise-scale must be" in capsys.readouterr().err


def test_the_emulated_arm_starts_as_every_demonstration_does() -> None:
    """Joints at the scene's waiting pose and the gripper at its opening (not closed): the
    policy's first state is one it was trained from."""
    profile = load_arm_profile("piper_emulated")
    sim = SimTask.build("Give me the bag with order number 2", "III", DEFAULT_SEED, profile, 64)
    emulator = sim.start_emulator(profile, channel=f"start_{uuid.uuid4().hex[:8]}")
    try:
        opening = sim.scene.world.arm.gripper_opening
        assert opening > 0.05  # open, as the scripted expert starts
        assert emulator.dynamics.gripper_width == pytest.approx(opening)
        np.testing.assert_allclose(emulator.dynamics.q, sim.waiting_q, atol=2e-3)  # unpowered sag
    finally:
        sim.stop_emulator()


def test_the_demo_refuses_a_method_the_server_does_not_offer(
    checkpoints: tuple[Path, Path], tmp_path: Path
) -> None:
    """A base trained without committed prefixes offers guided real-time chunking only: asking
    for trained is refused at connect, before the arm starts (the error is the run's result)."""
    base, adapter = checkpoints
    result = run_demo(DemoOptions(base=base, adapter=adapter, out=tmp_path / "run",
                                  rtc_method="trained", video=False))  # fmt: skip
    assert not result.success and result.outcome is None
    assert result.error is not None and "offers ['guided']" in result.error
