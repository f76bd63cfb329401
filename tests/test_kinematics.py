"""Our URDF against the firmware's DH model, the reference check values and piper-sdk's FK; IK,
limits, keep-out and action conversion."""

from __future__ import annotations

import math
from dataclasses import replace
from typing import Literal

import numpy as np
import numpy.typing as npt
import pytest

from cueflow_rt.arm.kinematics import PiperKinematics, pose_from_xyz_rpy, xyz_rpy_from_pose
from cueflow_rt.arm.limits import ArmLimits
from cueflow_rt.config import KeepOutBox, load_arm_profile, load_base_profile

Convention = Literal["new", "old"]
CONVENTIONS: tuple[Convention, ...] = ("new", "old")
FK_TOLERANCE_M = 0.2e-3  # the bound; the measured agreement is far tighter (printed)
ROT_TOLERANCE_RAD = math.radians(0.01)

# Modified (Craig) DH of the firmware, mm and deg (docs/piper_can.md), written out here
# independently of the URDF.
DH_ALPHA = (0.0, -math.pi / 2, 0.0, math.pi / 2, -math.pi / 2, math.pi / 2)
DH_A = (0.0, 0.0, 285.03, -21.98, 0.0, 0.0)
DH_D = (123.0, 0.0, 0.0, 250.75, 0.0, 91.0)
DH_OFFSET_DEG = {
    "new": (0.0, -172.22, -102.78, 0.0, 0.0, 0.0),
    "old": (0.0, -174.22, -100.78, 0.0, 0.0, 0.0),
}


def dh_flange(q: npt.ArrayLike, convention: Convention) -> npt.NDArray[np.float64]:
    """link6 pose (metres) from the DH table: T_i = RotX(alpha) TransX(a) RotZ(theta) TransZ(d)."""
    pose = np.eye(4)
    for i, qi in enumerate(np.asarray(q, dtype=np.float64)):
        ca, sa = math.cos(DH_ALPHA[i]), math.sin(DH_ALPHA[i])
        theta = qi + math.radians(DH_OFFSET_DEG[convention][i])
        ct, st = math.cos(theta), math.sin(theta)
        a, d = DH_A[i] / 1000.0, DH_D[i] / 1000.0
        link = np.array(
            [
                [ct, -st, 0.0, a],
                [st * ca, ct * ca, -sa, -sa * d],
                [st * sa, ct * sa, ca, ca * d],
                [0.0, 0.0, 0.0, 1.0],
            ]
        )
        pose = pose @ link
    return pose


def rotation_angle(a: npt.ArrayLike, b: npt.ArrayLike) -> float:
    """Angle (rad) of the rotation between two rotation matrices."""
    r = np.asarray(a).T @ np.asarray(b)
    # atan2 of sin and cos keeps precision near zero, where acos of the trace does not.
    sin = 0.5 * math.hypot(r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1])
    return math.atan2(sin, 0.5 * (np.trace(r) - 1.0))


def rz_ry_rx_deg(rpy_deg: npt.ArrayLike) -> npt.NDArray[np.float64]:
    r, p, y = np.radians(np.asarray(rpy_deg, dtype=np.float64))
    rx = np.array([[1, 0, 0], [0, math.cos(r), -math.sin(r)], [0, math.sin(r), math.cos(r)]])
    ry = np.array([[math.cos(p), 0, math.sin(p)], [0, 1, 0], [-math.sin(p), 0, math.cos(p)]])
    rz = np.array([[math.cos(y), -math.sin(y), 0], [math.sin(y), math.cos(y), 0], [0, 0, 1]])
    return np.asarray(rz @ ry @ rx, dtype=np.float64)


@pytest.fixture(scope="module", params=CONVENTIONS)
def kin(request: pytest.FixtureRequest) -> PiperKinematics:
    return PiperKinematics(load_arm_profile("piper"), request.param)


@pytest.fixture(scope="module")
def kin_new() -> PiperKinematics:
    return PiperKinematics(load_arm_profile("piper"))


def random_joints(
    kin: PiperKinematics, n: int, seed: int, *, vendor: bool = False
) -> npt.NDArray[np.float64]:
    lo = kin.limits.lower if vendor else kin.limits.safe_lower
    hi = kin.limits.upper if vendor else kin.limits.safe_upper
    return np.random.default_rng(seed).uniform(lo, hi, size=(n, 6))


# --- FK -----------------------------------------------------------------------------------------


def test_urdf_fk_matches_the_dh_model(kin: PiperKinematics) -> None:
    worst_pos = worst_rot = 0.0
    for q in random_joints(kin, 200, seed=1, vendor=True):
        ours, dh = kin.flange_pose(q), dh_flange(q, kin.zero_convention)
        worst_pos = max(worst_pos, float(np.linalg.norm(ours[:3, 3] - dh[:3, 3])))
        worst_rot = max(worst_rot, rotation_angle(ours[:3, :3], dh[:3, :3]))
    print(f"\n[{kin.zero_convention}] URDF vs DH: {worst_pos * 1e3:.2e} mm, {worst_rot:.2e} rad")
    assert worst_pos < FK_TOLERANCE_M
    assert worst_rot < ROT_TOLERANCE_RAD


@pytest.mark.parametrize(
    ("convention", "q", "xyz_mm", "rpy_deg"),
    [
        ("new", [0.0] * 6, (56.128, 0.0, 213.266), (0.0, 85.0, 0.0)),
        (
            "new",
            [0.2, 0.5, -0.6, 0.3, -0.4, 0.5],
            (89.293, 7.415, 409.400),
            (49.759, 33.771, 68.425),
        ),
        ("new", [0.0, 1.57, -1.3485, 0.0, 0.0, 0.0], (379.977, 0.0, 381.483), None),
        ("old", [0.0] * 6, (54.953, 0.0, 203.387), None),
        ("old", [0.2, 0.5, -0.6, 0.3, -0.4, 0.5], (83.640, 6.269, 401.293), None),
    ],
)
def test_fk_check_values_from_the_reference(
    convention: Convention,
    q: list[float],
    xyz_mm: tuple[float, float, float],
    rpy_deg: tuple[float, float, float] | None,
) -> None:
    kin = PiperKinematics(load_arm_profile("piper"), convention)
    pose = kin.flange_pose(np.asarray(q))
    # The table is rounded to 1 um; allow a little more than that.
    np.testing.assert_allclose(pose[:3, 3] * 1000.0, xyz_mm, atol=2e-3)
    if rpy_deg is not None:
        assert rotation_angle(pose[:3, :3], rz_ry_rx_deg(rpy_deg)) < math.radians(2e-3)


def test_urdf_fk_matches_piper_sdk(kin: PiperKinematics) -> None:
    sdk = pytest.importorskip("piper_sdk")
    fk = sdk.C_PiperForwardKinematics(1 if kin.zero_convention == "new" else 0)
    worst_pos = worst_rot = 0.0
    for q in random_joints(kin, 200, seed=2, vendor=True):
        x, y, z, r, p, yaw = fk.CalFK(list(q))[-1]  # link6: mm and deg
        ours = kin.flange_pose(q)
        worst_pos = max(worst_pos, float(np.linalg.norm(ours[:3, 3] * 1000.0 - [x, y, z])) / 1e3)
        worst_rot = max(worst_rot, rotation_angle(ours[:3, :3], rz_ry_rx_deg([r, p, yaw])))
    print(
        f"\n[{kin.zero_convention}] URDF vs piper-sdk: "
        f"{worst_pos * 1e3:.2e} mm, {worst_rot:.2e} rad"
    )
    assert worst_pos < FK_TOLERANCE_M
    assert worst_rot < ROT_TOLERANCE_RAD


# The vendor's CAD export (Piper_ros_moveit), joint origins as published (docs/piper_can.md):
# xyz (m) and rpy (rad) per joint; the new-zero variant changes joint2 and joint3 only.
CAD_JOINTS = {
    "joint1": ("0 0 0.123", "0 0 0"),
    "joint2": ("0 0 0", "1.5708 -0.10095 -3.1416"),
    "joint3": ("0.28503 0 0", "0 0 -1.759"),
    "joint4": ("-0.021984 -0.25075 0", "1.5708 0 0"),
    "joint5": ("0 0 0", "-1.5708 0 0"),
    "joint6": ("8.8259e-5 -0.091 0", "1.5708 0 0"),
}
CAD_NEW_ZERO = {"joint2": "1.5708 -0.1359 -3.1416", "joint3": "0 0 -1.7939"}


def cad_urdf(convention: Convention) -> str:
    links = ["base_link"] + [f"link{i}" for i in range(1, 7)]
    body = "".join(f'<link name="{name}"/>' for name in links)
    for i, (joint, (xyz, rpy)) in enumerate(CAD_JOINTS.items()):
        if convention == "new":
            rpy = CAD_NEW_ZERO.get(joint, rpy)
        body += (
            f'<joint name="{joint}" type="revolute"><parent link="{links[i]}"/>'
            f'<child link="{links[i + 1]}"/><origin xyz="{xyz}" rpy="{rpy}"/>'
            '<axis xyz="0 0 1"/><limit lower="-3.2" upper="3.2" effort="1" velocity="1"/></joint>'
        )
    return f'<robot name="cad">{body}</robot>'


def test_every_link_frame_matches_the_vendor_cad_export(kin: PiperKinematics) -> None:
    """Our DH-derived frames are the vendor's CAD frames (so its meshes would line up), not only
    at the flange: every link origin within 0.2 mm and every axis within 0.02 deg."""
    import pinocchio as pin

    cad = pin.buildModelFromXML(cad_urdf(kin.zero_convention))
    cad_data = cad.createData()
    worst_pos = worst_rot = 0.0
    for q in random_joints(kin, 100, seed=14, vendor=True):
        pin.framesForwardKinematics(cad, cad_data, q)
        for link in ("link1", "link2", "link3", "link4", "link5", "link6"):
            ours = kin.frame_pose(q, link)
            theirs = cad_data.oMf[cad.getFrameId(link)]
            worst_pos = max(worst_pos, float(np.linalg.norm(ours[:3, 3] - theirs.translation)))
            worst_rot = max(worst_rot, rotation_angle(ours[:3, :3], theirs.rotation))
    print(
        f"\n[{kin.zero_convention}] URDF vs CAD export: {worst_pos * 1e3:.3f} mm, "
        f"{math.degrees(worst_rot):.4f} deg"
    )
    assert worst_pos < FK_TOLERANCE_M
    assert worst_rot < math.radians(0.02)


def test_zero_conventions_really_differ(kin_new: PiperKinematics) -> None:
    """Guards against both URDFs being the same file: at zero they differ by ~10 mm."""
    old = PiperKinematics(kin_new.profile, "old")
    gap = np.linalg.norm(
        kin_new.flange_pose(np.zeros(6))[:3, 3] - old.flange_pose(np.zeros(6))[:3, 3]
    )
    assert gap > 5e-3


def test_tcp_is_the_profile_offset_along_the_flange(kin_new: PiperKinematics) -> None:
    q = random_joints(kin_new, 1, seed=3)[0]
    flange, tcp = kin_new.flange_pose(q), kin_new.tcp_pose(q)
    offset = np.asarray(kin_new.profile.kinematics.tcp_xyz)
    np.testing.assert_allclose(tcp[:3, 3], flange[:3, 3] + flange[:3, :3] @ offset, atol=1e-12)


def test_link_origins_shape_and_ends(kin_new: PiperKinematics) -> None:
    q = random_joints(kin_new, 1, seed=4)[0]
    origins = kin_new.link_origins(q)
    assert origins.shape == (len(kin_new.render_names), 3)
    assert kin_new.render_names[0] == "base_link" and kin_new.render_names[-1] == "tcp"
    np.testing.assert_allclose(origins[0], 0.0)
    np.testing.assert_allclose(origins[1], [0.0, 0.0, 0.123], atol=1e-12)
    np.testing.assert_allclose(origins[-1], kin_new.tcp_pose(q)[:3, 3])


def test_jacobian_matches_finite_differences(kin_new: PiperKinematics) -> None:
    for q in random_joints(kin_new, 5, seed=5):
        jac = kin_new.jacobian(q)
        h = 1e-7
        for j in range(6):
            dq = np.zeros(6)
            dq[j] = h
            plus, minus = kin_new.tcp_pose(q + dq), kin_new.tcp_pose(q - dq)
            linear = (plus[:3, 3] - minus[:3, 3]) / (2 * h)
            d_rot = (plus[:3, :3] - minus[:3, :3]) / (2 * h) @ kin_new.tcp_pose(q)[:3, :3].T
            angular = np.array([d_rot[2, 1], d_rot[0, 2], d_rot[1, 0]])
            np.testing.assert_allclose(jac[:3, j], linear, atol=1e-6)
            np.testing.assert_allclose(jac[3:, j], angular, atol=1e-6)


def test_point_jacobians_match_finite_differences(kin_new: PiperKinematics) -> None:
    points = [("link2", (0.1, 0.02, -0.03)), ("link6", (0.0, 0.01, 0.05)), ("tcp", (0.0, 0.0, 0.0))]
    for q in random_joints(kin_new, 3, seed=13):
        positions, jacobians = kin_new.point_jacobians(q, points)
        np.testing.assert_allclose(positions[2], kin_new.tcp_pose(q)[:3, 3], atol=1e-12)
        h = 1e-7
        for j in range(6):
            dq = np.zeros(6)
            dq[j] = h
            plus, _ = kin_new.point_jacobians(q + dq, points)
            minus, _ = kin_new.point_jacobians(q - dq, points)
            np.testing.assert_allclose(jacobians[:, :, j], (plus - minus) / (2 * h), atol=1e-6)
    with pytest.raises(ValueError, match="unknown frame"):
        kin_new.point_jacobians(np.zeros(6), [("nope", (0.0, 0.0, 0.0))])


def test_pose_rpy_round_trip() -> None:
    rng = np.random.default_rng(6)
    for _ in range(20):
        xyz = rng.uniform(-0.5, 0.5, 3)
        rpy = rng.uniform([-3.0, -1.5, -3.0], [3.0, 1.5, 3.0])
        got_xyz, got_rpy = xyz_rpy_from_pose(pose_from_xyz_rpy(xyz, rpy))
        np.testing.assert_allclose(got_xyz, xyz)
        np.testing.assert_allclose(got_rpy, rpy, atol=1e-12)
    # The same convention as the arm's end-pose feedback: R = Rz Ry Rx.
    rpy_deg = (10.0, 20.0, 30.0)
    np.testing.assert_allclose(
        pose_from_xyz_rpy((0, 0, 0), np.radians(rpy_deg))[:3, :3], rz_ry_rx_deg(rpy_deg)
    )


# --- IK -----------------------------------------------------------------------------------------


def test_ik_round_trips_from_cold_start(kin: PiperKinematics) -> None:
    """Random in-limit poses, no warm start. Measured: 995/1000 for either convention (the
    misses fold the elbow past -2.2 rad); the bound leaves room for a different sample."""
    targets = random_joints(kin, 100, seed=7)
    converged = 0
    for q in targets:
        goal = kin.tcp_pose(q)
        result = kin.ik(goal)
        if result.converged:
            converged += 1
            reached = kin.tcp_pose(result.q)
            assert np.linalg.norm(reached[:3, 3] - goal[:3, 3]) < 1e-5
            assert rotation_angle(reached[:3, :3], goal[:3, :3]) < 1e-4
            assert kin.limits.within(result.q)
    print(f"\n[{kin.zero_convention}] cold IK converged {converged}/{len(targets)}")
    assert converged >= 0.97 * len(targets)


def test_ik_warm_start_converges_in_a_few_iterations(kin_new: PiperKinematics) -> None:
    rng = np.random.default_rng(8)
    for q in random_joints(kin_new, 50, seed=9):
        goal = kin_new.flange_pose(q)
        nearby = kin_new.limits.clamp(q + rng.normal(scale=0.01, size=6))
        result = kin_new.ik(goal, nearby, frame="flange")
        assert result.converged and result.seed == 0
        assert result.iterations <= 6
        np.testing.assert_allclose(kin_new.flange_pose(result.q)[:3, 3], goal[:3, 3], atol=1e-5)


def test_ik_reports_unreachable_and_non_finite_targets(kin_new: PiperKinematics) -> None:
    far = pose_from_xyz_rpy((2.0, 0.0, 0.5), (0.0, 0.0, 0.0))
    rest = np.asarray(kin_new.profile.safety.rest_pose)
    result = kin_new.ik(far, rest, max_seeds=3)
    assert not result.converged and result.position_error > 0.5
    assert kin_new.limits.within(result.q)
    bad = np.full((4, 4), np.nan)
    result = kin_new.ik(bad, rest)
    assert not result.converged and result.iterations == 0
    np.testing.assert_allclose(result.q, rest)


# --- limits -------------------------------------------------------------------------------------


def test_limits_clamp_into_the_margin_and_flag_violations(kin_new: PiperKinematics) -> None:
    limits = kin_new.limits
    q = np.asarray(limits.upper) + 0.1
    assert not limits.within(q) and not limits.within(q, margin=False)
    clamped = limits.clamp(q)
    np.testing.assert_allclose(clamped, limits.safe_upper)
    assert limits.within(clamped)
    # Inside the vendor limits but inside the margin: fine as feedback, not as a command.
    edge = np.asarray(limits.lower) + 0.5 * np.asarray(kin_new.profile.limits.margin)
    assert limits.within(edge, margin=False) and not limits.within(edge)
    nan = np.zeros(6)
    nan[3] = np.nan
    violations = limits.violations(nan)
    assert violations[3] and not violations[0]  # NaN is a violation, 0 is inside joint1's range
    assert limits.clamp_gripper(0.5) == kin_new.profile.gripper.width_max
    assert limits.clamp_gripper(-1.0) == kin_new.profile.gripper.width_min


def test_joint_action_passes_through_limits(kin_new: PiperKinematics) -> None:
    inside = np.array([0.1, 1.0, -1.0, 0.2, 0.3, -0.4, 0.03])
    target = kin_new.joint_action_to_target(inside)
    assert target.accepted and not target.clamped
    np.testing.assert_allclose(target.q, inside[:6])
    assert target.gripper == pytest.approx(0.03)

    beyond = inside.copy()
    beyond[3] = 4.0
    beyond[6] = 0.2
    target = kin_new.joint_action_to_target(beyond)
    assert target.accepted and target.clamped
    assert target.q[3] == pytest.approx(kin_new.limits.safe_upper[3])
    assert target.gripper == pytest.approx(kin_new.profile.gripper.width_max)

    hold = np.array([0.0, 0.5, -0.5, 0.0, 0.0, 0.0])
    for bad in (np.r_[np.nan, inside[1:]], np.r_[inside[:6], np.inf], inside[:6]):
        target = kin_new.joint_action_to_target(bad, hold_q=hold, hold_gripper=0.02)
        assert not target.accepted and target.reason
        np.testing.assert_allclose(target.q, hold)
        assert target.gripper == pytest.approx(0.02)


def test_pose_action_becomes_joint_targets_through_ik(kin_new: PiperKinematics) -> None:
    rng = np.random.default_rng(10)
    for q in random_joints(kin_new, 30, seed=11):
        xyz, rpy = xyz_rpy_from_pose(kin_new.flange_pose(q))
        if kin_new.keep_out_hits(q):
            continue
        start = kin_new.limits.clamp(q + rng.normal(scale=0.02, size=6))
        target = kin_new.pose_action_to_target(np.r_[xyz, rpy, 0.05], start)
        assert target.accepted, target.reason
        assert target.ik is not None and target.ik.converged
        np.testing.assert_allclose(kin_new.flange_pose(target.q)[:3, 3], xyz, atol=1e-5)
        assert target.gripper == pytest.approx(0.05)

    current = np.asarray(kin_new.profile.safety.rest_pose)
    refused = kin_new.pose_action_to_target([3.0, 0, 0, 0, 0, 0, 0.0], current, hold_gripper=0.04)
    assert not refused.accepted and "IK did not converge" in refused.reason
    np.testing.assert_allclose(refused.q, current)
    assert refused.gripper == pytest.approx(0.04)


# --- keep-out -----------------------------------------------------------------------------------


def test_rest_and_holding_poses_are_clear_of_every_box(kin_new: PiperKinematics) -> None:
    assert kin_new.keep_out_hits(kin_new.profile.safety.rest_pose) == []
    assert kin_new.keep_out_hits(load_base_profile("lynx_m20").holding_pose) == []


def test_reaching_into_the_mobile_base_is_caught(kin_new: PiperKinematics) -> None:
    # Turned backwards, shoulder tipped far forward: the gripper ends below the mounting plate,
    # behind the arm's front edge, inside the base body.
    q = np.array([2.5, 2.2, -0.6, 0.0, 0.0, 0.0])
    assert kin_new.limits.within(q)
    hits = kin_new.keep_out_hits(q)
    assert any(h.box == "mobile_base_body" for h in hits)
    hit = next(h for h in hits if h.box == "mobile_base_body")
    box = next(b for b in kin_new.profile.safety.keep_out if b.name == hit.box)
    assert box.contains(hit.position).all()
    target = kin_new.joint_action_to_target(np.r_[q, 0.0])
    assert not target.accepted and "mobile_base_body" in target.reason


def test_segment_samples_catch_a_box_between_link_origins(kin_new: PiperKinematics) -> None:
    """A box that only the middle of a link crosses is seen thanks to the segment samples."""
    q = np.asarray(kin_new.profile.safety.rest_pose)
    names, points = kin_new.checked_names, kin_new.checked_points(q)
    # Midpoint of the upper arm (link2 -> link3) at rest.
    i2, i3 = names.index("link2"), names.index("link3")
    middle = 0.5 * (points[i2] + points[i3])
    assert kin_new.limits.keep_out_hits(points, names) == []
    # Samples sit every fifth of the 0.29 m segment: a box 60 mm wide around the middle holds
    # the two nearest ones and neither end.
    lo, hi = middle - 0.03, middle + 0.03
    box = KeepOutBox("probe", (lo[0], lo[1], lo[2]), (hi[0], hi[1], hi[2]))
    profile = replace(kin_new.profile, safety=replace(kin_new.profile.safety, keep_out=(box,)))
    hits = ArmLimits(profile).keep_out_hits(points, names)
    assert hits and all(h.point.startswith("link2-link3@") for h in hits)
    assert not any(h.point in ("link2", "link3") for h in hits)


def test_a_non_finite_point_is_never_reported_clear(kin_new: PiperKinematics) -> None:
    hits = kin_new.limits.keep_out_hits(np.full((1, 3), np.nan), ["broken"])
    assert {h.box for h in hits} == {b.name for b in kin_new.profile.safety.keep_out}


def test_wrist_camera_point_follows_link6(kin_new: PiperKinematics) -> None:
    q = random_joints(kin_new, 1, seed=12)[0]
    names, points = kin_new.checked_names, kin_new.checked_points(q)
    flange = kin_new.flange_pose(q)
    camera = next(p for p in kin_new.profile.safety.checked_points if p.name == "wrist_camera")
    expected = flange[:3, 3] + flange[:3, :3] @ np.asarray(camera.xyz)
    np.testing.assert_allclose(points[names.index("wrist_camera")], expected, atol=1e-12)
