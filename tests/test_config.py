"""Hardware profiles load into typed objects; wrong or missing fields name the file and field."""

from __future__ import annotations

import dataclasses
import re
import shutil
from pathlib import Path

import numpy as np
import pytest

from cueflow_rt._rust import FirmwareVersion, ValueRangeError
from cueflow_rt.config import (
    FaultReaction,
    ProfileError,
    available_profiles,
    load_arm_profile,
    load_base_profile,
    load_camera_profile,
)

PROFILES = Path(__file__).resolve().parent.parent / "hw_profiles"


def test_piper_profile_loads_with_the_vendor_limits_and_safe_defaults() -> None:
    arm = load_arm_profile("piper")
    assert arm.can.interface == "socketcan" and arm.can.bitrate == 1_000_000
    assert arm.rates.command_hz == 200.0 and arm.rates.action_hz == 15.0
    assert arm.limits.upper[1] == pytest.approx(3.14)
    assert arm.limits.lower[2] == pytest.approx(-2.9670597)
    assert np.all(arm.limits.safe_lower > np.asarray(arm.limits.lower))
    assert not arm.firmware.mit_enabled
    assert arm.firmware.accepts(FirmwareVersion.parse("S-V1.6-3"))
    assert not arm.firmware.accepts(FirmwareVersion.parse("S-V1.6-2"))
    assert not arm.firmware.accepts(FirmwareVersion.parse("S-V1.8-8"))
    assert arm.firmware.dh_is_offset == 1
    assert arm.urdf_path.name == "piper_new_zero.urdf" and arm.urdf_path.is_file()
    assert arm.safety.fault_reactions.feedback_stale is FaultReaction.ESTOP
    assert arm.safety.fault_reactions.no_fresh_chunk is FaultReaction.HOLD
    assert {b.name for b in arm.safety.keep_out} >= {"piper_base", "mobile_base_body", "zed2_mast"}
    assert 1 <= arm.safety.speed_percent <= 100


def test_emulated_profile_extends_the_real_one_and_only_changes_the_bus() -> None:
    real, emulated = load_arm_profile("piper"), load_arm_profile("piper_emulated")
    assert emulated.can.interface == "virtual"
    assert emulated.name == "piper_emulated"
    assert emulated.limits == real.limits and emulated.safety == real.safety
    # The URDF path was written by the parent file and resolves against it.
    assert emulated.urdf_path == real.urdf_path


def test_camera_profiles_give_the_used_image_and_its_intrinsics() -> None:
    zed = load_camera_profile("zed2")
    assert (zed.frame_width, zed.frame_height) == (2560, 720)
    assert zed.stereo is not None and zed.stereo.eye == "left"
    assert (zed.width, zed.height) == (1280, 720)
    frame = np.arange(720 * 2560, dtype=np.int32).reshape(720, 2560)
    left = zed.crop(frame)
    assert left.shape == (720, 1280) and left[0, -1] == frame[0, 1279]
    with pytest.raises(ValueError, match="expected 2560x720"):
        zed.crop(frame[:, :1280])
    d435 = load_camera_profile("d435i")
    assert d435.stereo is None and d435.role == "wrist"
    assert (d435.width, d435.height, d435.rate_hz) == (640, 480, 30.0)
    assert d435.camera_matrix[0, 0] == pytest.approx(612.4)
    assert d435.mount.parent == "link6"


def test_base_profile_holding_pose_is_inside_the_arms_safe_limits() -> None:
    base, arm = load_base_profile("lynx_m20"), load_arm_profile("piper")
    q = np.asarray(base.holding_pose)
    assert np.all(q >= arm.limits.safe_lower) and np.all(q <= arm.limits.safe_upper)
    assert base.holding_keeps_grip


def test_available_profiles_lists_what_the_loaders_accept() -> None:
    assert {"piper", "piper_emulated"} <= set(available_profiles("arm"))
    assert {"zed2", "d435i"} <= set(available_profiles("camera"))
    assert "lynx_m20" in available_profiles("base")


# --- errors -------------------------------------------------------------------------------------


def _copy_piper(tmp_path: Path) -> Path:
    """A private copy of the piper profile (with its URDFs) to break on purpose."""
    target = tmp_path / "piper"
    shutil.copytree(PROFILES / "piper", target)
    return target / "arm.toml"


def _edit(path: Path, old: str, new: str) -> None:
    text = path.read_text()
    assert old in text, old
    path.write_text(text.replace(old, new, 1))


def test_wrong_length_names_file_table_and_field(tmp_path: Path) -> None:
    path = _copy_piper(tmp_path)
    _edit(path, "joint_min = [-2.6179938, 0.0,", "joint_min = [0.0,")
    with pytest.raises(ProfileError) as info:
        load_arm_profile(path)
    message = str(info.value)
    assert message.endswith("arm.toml: [limits] joint_min: expected 6 numbers, got 5")
    assert info.value.field == "limits.joint_min"
    assert isinstance(info.value, ValueError)


@pytest.mark.parametrize(
    ("old", "new", "field", "detail"),
    [
        ("bitrate = 1_000_000", "", "can.bitrate", "missing"),
        ('channel = "can0"', "channel = 0", "can.channel", "expected a string"),
        (
            'zero_convention = "new"',
            'zero_convention = "newest"',
            "firmware.zero_convention",
            "expected one of",
        ),
        (
            'min_version = "S-V1.6-3"',
            'min_version = "1.6.3"',
            "firmware.min_version",
            "expected the form",
        ),
        (
            'below_version = "S-V1.8-8"',
            'below_version = "S-V1.9-0"',
            "firmware.below_version",
            "v2 MIT layout",
        ),
        (
            'below_version = "S-V1.8-8"',
            'below_version = "S-V1.8-9"',
            "firmware.below_version",
            "S-V1.8-8, which does not speak the v2 MIT layout",
        ),
        ('mit_layout = "v2"', 'mit_layout = "v3"', "firmware.min_version", "v3 MIT layout"),
        ("speed_percent = 50", "speed_percent = 150", "safety.speed_percent", "outside"),
        (
            "speed_percent = 50",
            "speed_percent = 50.0",
            "safety.speed_percent",
            "expected an integer",
        ),
        ("rest_pose = [0.0, 0.04,", "rest_pose = [0.0, 0.0,", "safety.rest_pose", "margin"),
        (
            'feedback_stale = "estop"',
            'feedback_stale = "ignore"',
            "safety.fault_reactions.feedback_stale",
            "expected one of",
        ),
        (
            'signal = "hold_then_estop"',
            'signal = "hold"',
            "safety.fault_reactions.signal",
            "must end in an e-stop",
        ),
        (
            'user_exception = "hold_then_estop"',
            'user_exception = "hold"',
            "safety.fault_reactions.user_exception",
            "must end in an e-stop",
        ),
        (
            "command_timeout_s = 0.8",
            "command_timeout_s = 0.8\ncomand_timeout = 1.0",
            "safety.comand_timeout",
            "unknown field",
        ),
        (
            "max_speed = [1.5,",
            "max_speed = [0.5,",
            "firmware_limits.max_speed",
            "below the smoothing",
        ),
        (
            "step_clamp_joint = [0.08,",
            "step_clamp_joint = [0.001,",
            "safety.step_clamp_joint",
            "below one tick",
        ),
        (
            'new_zero = "piper_new_zero.urdf"',
            'new_zero = "nope.urdf"',
            "kinematics.urdf.new_zero",
            "not found",
        ),
        (
            "min = [-0.08, -0.08, -0.02]",
            "min = [0.09, -0.08, -0.02]",
            "safety.keep_out[0].max",
            "above min",
        ),
        ("jerk = [15.0,", "jerk = [0.0,", "limits.jerk", "positive"),
    ],
)
def test_each_bad_field_is_a_profile_error_naming_it(
    tmp_path: Path, old: str, new: str, field: str, detail: str
) -> None:
    path = _copy_piper(tmp_path)
    _edit(path, old, new)
    with pytest.raises(ProfileError) as info:
        load_arm_profile(path)
    assert info.value.field == field
    assert detail in info.value.detail
    table, _, key = field.rpartition(".")
    assert f"[{table}] {key}: " in str(info.value)


def test_extends_errors_name_the_file_that_wrote_the_field(tmp_path: Path) -> None:
    parent = _copy_piper(tmp_path)
    child_dir = tmp_path / "mine"
    child_dir.mkdir()
    child = child_dir / "arm.toml"
    child.write_text(
        'schema = 1\nkind = "arm"\nextends = "../piper/arm.toml"\nname = "mine"\n'
        "[rates]\naction_hz = 500.0\n"
    )
    with pytest.raises(ProfileError) as info:
        load_arm_profile(child)
    assert info.value.path == child.resolve() and info.value.field == "rates.action_hz"
    _edit(parent, "jerk = [15.0,", "jerk = [-1.0,")
    child.write_text('schema = 1\nkind = "arm"\nextends = "../piper/arm.toml"\nname = "mine"\n')
    with pytest.raises(ProfileError) as info:
        load_arm_profile(child)
    assert info.value.path == parent.resolve() and info.value.field == "limits.jerk"


def test_extends_cycle_is_reported(tmp_path: Path) -> None:
    a, b = tmp_path / "a.toml", tmp_path / "b.toml"
    a.write_text('schema = 1\nkind = "arm"\nextends = "b.toml"\n')
    b.write_text('schema = 1\nkind = "arm"\nextends = "a.toml"\n')
    with pytest.raises(ProfileError, match="cycle"):
        load_arm_profile(a)


def test_unknown_name_lists_the_available_profiles() -> None:
    with pytest.raises(ProfileError, match=re.escape("available: ")) as info:
        load_arm_profile("no_such_arm")
    assert "piper" in str(info.value)


def test_loading_a_camera_file_as_an_arm_is_refused() -> None:
    with pytest.raises(ProfileError, match="'camera' profile, not a 'arm'"):
        load_arm_profile(PROFILES / "cameras" / "zed2.toml")


def test_invalid_toml_is_a_profile_error(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("schema = = 1\n")
    with pytest.raises(ProfileError, match="not valid TOML"):
        load_camera_profile(bad)


def test_stereo_crop_must_lie_in_the_chosen_eye(tmp_path: Path) -> None:
    path = tmp_path / "zed.toml"
    shutil.copy(PROFILES / "cameras" / "zed2.toml", path)
    _edit(path, 'eye = "left"', 'eye = "right"')
    with pytest.raises(ProfileError) as info:
        load_camera_profile(path)
    assert info.value.field == "stereo.crop"


def test_intrinsics_must_match_the_used_image(tmp_path: Path) -> None:
    path = tmp_path / "zed.toml"
    shutil.copy(PROFILES / "cameras" / "zed2.toml", path)
    _edit(path, "width = 1280", "width = 2560")
    with pytest.raises(ProfileError) as info:
        load_camera_profile(path)
    assert info.value.field == "intrinsics.width"


def test_new_arm_profile_by_search_root_without_code(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    path = _copy_piper(tmp_path)
    (tmp_path / "piper").rename(tmp_path / "piper_x")
    path = tmp_path / "piper_x" / "arm.toml"
    _edit(path, 'name = "piper"', 'name = "piper_x"')
    # PiPER-X: J4 and J5 at +-89 deg.
    _edit(
        path,
        "joint_min = [-2.6179938, 0.0, -2.9670597, -1.7453292, -1.2217304,",
        "joint_min = [-2.6179938, 0.0, -2.9670597, -1.553343, -1.553343,",
    )
    _edit(
        path,
        "joint_max = [2.6179938, 3.14, 0.0, 1.7453292, 1.2217304,",
        "joint_max = [2.6179938, 3.14, 0.0, 1.553343, 1.553343,",
    )
    monkeypatch.setenv("CUEFLOW_HW_PROFILES", str(tmp_path))
    arm = load_arm_profile("piper_x")
    assert arm.limits.upper[4] == pytest.approx(1.553343)
    assert "piper_x" in available_profiles("arm")


def test_firmware_version_parse_and_order() -> None:
    assert FirmwareVersion.parse("S-V1.6-3") < FirmwareVersion.parse("S-V1.8-8")
    assert str(FirmwareVersion.parse("S-V1.10-2")) == "S-V1.10-2"
    with pytest.raises(ValueRangeError):
        FirmwareVersion.parse("V1.6-3")


def _rpy_matrix(rpy: tuple[float, float, float]) -> np.ndarray:
    r, p, y = rpy
    rx = np.array([[1, 0, 0], [0, np.cos(r), -np.sin(r)], [0, np.sin(r), np.cos(r)]])
    ry = np.array([[np.cos(p), 0, np.sin(p)], [0, 1, 0], [-np.sin(p), 0, np.cos(p)]])
    rz = np.array([[np.cos(y), -np.sin(y), 0], [np.sin(y), np.cos(y), 0], [0, 0, 1]])
    return np.asarray(rz @ ry @ rx)


def test_camera_mounts_agree_with_the_arm_profile() -> None:
    """The profiles describe one robot: the ZED sits in its keep-out box and looks forward and
    down at the workspace; the wrist camera is the arm's checked wrist point."""
    arm, zed, wrist = (
        load_arm_profile("piper"),
        load_camera_profile("zed2"),
        load_camera_profile("d435i"),
    )
    mast = next(b for b in arm.safety.keep_out if b.name == "zed2_mast")
    assert mast.contains(zed.mount.xyz).all()
    axes = _rpy_matrix(zed.mount.rpy)  # columns: image right, image down, optical axis
    forward, down = axes[:, 2], axes[:, 1]
    assert forward[0] > 0.7 and forward[2] < -0.3  # toward +x, tilted down
    assert down[2] < 0  # image "down" points down: the picture is upright
    point = next(p for p in arm.safety.checked_points if p.name == "wrist_camera")
    assert (point.frame, point.xyz) == (wrist.mount.parent, wrist.mount.xyz)
    assert _rpy_matrix(wrist.mount.rpy)[2, 2] > 0.9  # looks along the flange's approach axis


@pytest.mark.parametrize("name", ["user_exception", "signal"])
def test_a_program_ending_fault_cannot_be_given_a_plain_hold_in_code_either(name: str) -> None:
    # The loader refuses it in a profile file; a profile built in code is refused the same.
    reactions = load_arm_profile("piper").safety.fault_reactions
    with pytest.raises(ValueError, match="must end in an e-stop"):
        dataclasses.replace(reactions, **{name: FaultReaction.HOLD})
