"""The fixed workspace crop of the third-person view, derived from the scene generator.

Every scene places bags (and clutter) with their centres in ``SceneConfig.bag_region`` and the
crate at ``SceneConfig.drop_box_xy_yaw``. The workspace is the box that holds every such object
(bag footprints of the largest jittered size, handles included, the crate's walls) from the
table up to the tallest handle. Its corners, projected through the training camera's nominal
pose, give a pixel box; a margin covers the training viewpoint's vibration and a bag leaning
out of its footprint, and the box is then made square (the policy's image is square) with a
side that is a whole number of pixels per cue patch. ``WORKSPACE_ROI`` holds the result for
the shipped camera profiles; a test derives it again, so a change of the scene or the camera
profile that moves the workspace fails there rather than cropping a bag away silently.

``python -m cueflow_rt.sim.workspace`` prints the box and what it buys: pixels per 3 cm at the
bags and the fraction of the policy image that is padding, letterbox against the crop.
"""

from __future__ import annotations

import math

import numpy as np

from cueflow_rt.domain import Descriptor
from cueflow_rt.grounding.transform import PolicyImageTransform, Roi
from cueflow_rt.sim.camera import Camera
from cueflow_rt.sim.geometry import Array, Pose
from cueflow_rt.sim.objects import BagSpec, DropBox
from cueflow_rt.sim.scene import SceneConfig
from cueflow_rt.sim.setup import CameraSetup

# (x, y, width, height) in the 1280x720 ZED 2 frame: see ``derive_workspace_roi``.
WORKSPACE_ROI: Roi = (242, 48, 672, 672)

MARGIN_PX = 24  # vibration (0.4 deg is about 7 px at 1280 px), leaning bags, the arm's approach
GRID_CELLS = 16  # the cue grid of the 64 px base (image_size / cue_patch)
_JITTER = SceneConfig().size_jitter


def workspace_corners(config: SceneConfig | None = None) -> Array:
    """(16, 3) world corners of the box that holds every object a scene can place."""
    cfg = config or SceneConfig()
    base = np.asarray(BagSpec("probe", Descriptor.BLACK).size) * (1 + _JITTER)
    radius = 0.5 * float(np.hypot(base[0], base[1]))
    handle_top = float(base[2]) + 0.03
    x0, x1, y0, y1 = cfg.bag_region
    bags = (x0 - radius, x1 + radius, y0 - radius, y1 + radius)
    bx, by, byaw = cfg.drop_box_xy_yaw
    box = DropBox(Pose.from_xyz_yaw(bx, by, 0.0, byaw))
    d, w, h = box.size
    half_d, half_w = d / 2 + box.wall, w / 2 + box.wall
    crate = (bx - half_d, bx + half_d, by - half_w, by + half_w)
    corners = [
        (x, y, z)
        for (xa, xb, ya, yb), top in ((bags, handle_top), (crate, h))
        for x in (xa, xb)
        for y in (ya, yb)
        for z in (0.0, top)
    ]
    return np.asarray(corners, dtype=np.float64)


def derive_workspace_roi(
    camera: Camera, margin_px: int = MARGIN_PX, cells: int = GRID_CELLS
) -> Roi:
    """The square box around the workspace's projection, ``margin_px`` wider on each side, its
    side rounded up to a multiple of ``cells``, centred on the workspace and kept in the frame."""
    pixels, depth = camera.project(workspace_corners())
    if (depth <= 0).any():
        raise ValueError("part of the workspace is behind the camera")
    lo = pixels.min(axis=0) - margin_px
    hi = pixels.max(axis=0) + margin_px
    k = camera.intrinsics
    side = cells * math.ceil(float(max(hi - lo)) / cells)
    if side > min(k.width, k.height):
        raise ValueError(f"the workspace needs a {side} px square, the frame is smaller")
    centre = (lo + hi) / 2
    x = min(max(round(centre[0] - side / 2), 0), k.width - side)
    y = min(max(round(centre[1] - side / 2), 0), k.height - side)
    return int(x), int(y), side, side


def pixels_per_span(
    camera: Camera, transform: PolicyImageTransform, points: Array, span_m: float = 0.03
) -> Array:
    """Policy-image pixels covered by a horizontal ``span_m`` across the camera's view at each
    world point (the 3 cm of the grasp rule, seen at the bags)."""
    right = camera.pose.rotation[:, 0]
    right = right - np.dot(right, [0.0, 0.0, 1.0]) * np.array([0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    a, _ = camera.project(points - right * span_m / 2)
    b, _ = camera.project(points + right * span_m / 2)
    return np.asarray(
        np.linalg.norm(transform.to_policy(b) - transform.to_policy(a), axis=1), dtype=np.float64
    )


def padding_fraction(transform: PolicyImageTransform) -> float:
    """The share of the policy image that no source pixel lands in."""
    rw, rh = transform.resized_size
    ox, oy = transform.offset
    covered_w = min(ox + rw, transform.width) - max(ox, 0)
    covered_h = min(oy + rh, transform.height) - max(oy, 0)
    return 1.0 - covered_w * covered_h / (transform.width * transform.height)


def main() -> int:
    cameras = CameraSetup.from_profiles()
    camera = Camera(cameras.third_person, cameras.third_person_mount)
    k = cameras.third_person
    roi = derive_workspace_roi(camera)
    print(
        f"derived workspace roi {roi} (recorded: {WORKSPACE_ROI}) in the {k.width}x{k.height} frame"
    )
    cfg = SceneConfig()
    x0, x1, y0, y1 = cfg.bag_region
    handles = np.array(
        [(x, y, 0.135) for x in np.linspace(x0, x1, 5) for y in np.linspace(y0, y1, 5)]
    )
    for name, t in (
        ("letterbox", PolicyImageTransform(k.width, k.height, 64, 64, 4)),
        ("workspace crop", PolicyImageTransform(k.width, k.height, 64, 64, 4, roi=WORKSPACE_ROI)),
    ):
        span = pixels_per_span(camera, t, handles)
        cols = t.to_patch(camera.project(handles)[0])
        print(
            f"{name:15s} 3 cm at the bag handles: {span.min():.2f}-{span.max():.2f} px "
            f"(median {np.median(span):.2f}); padding {100 * padding_fraction(t):.1f} %; "
            f"bag region spans {np.ptp(cols[:, 0]) + 1:.1f} x {np.ptp(cols[:, 1]) + 1:.1f} cue "
            f"patches, {(np.ptp(cols[:, 0]) + 1) / 4:.1f} x {(np.ptp(cols[:, 1]) + 1) / 4:.1f} "
            "image tokens"
        )
    _print_wrist_at_pregrasp(cameras)
    return 0


def _print_wrist_at_pregrasp(
    cameras: CameraSetup, seeds: range = range(2_000_000, 2_000_006)
) -> None:
    """The wrist view where the expert starts its descent (fine-tuning scenes): 3 cm across
    the target's handle, letterbox against crop."""
    from cueflow_rt.arm.kinematics import PiperKinematics
    from cueflow_rt.config import load_arm_profile
    from cueflow_rt.sim.expert import Phase, PlanError, ScriptedExpert
    from cueflow_rt.sim.scene import Setting, Viewpoint, wrist_camera
    from cueflow_rt.sim.setup import build_scene
    from cueflow_rt.sim.world import SimWorld

    profile = load_arm_profile("piper")
    kinematics = PiperKinematics(profile)
    k = cameras.wrist
    fits = {
        "letterbox": PolicyImageTransform(k.width, k.height, 64, 64, 4, "letterbox"),
        "crop": PolicyImageTransform(k.width, k.height, 64, 64, 4, "crop"),
    }
    spans: dict[str, list[float]] = {name: [] for name in fits}
    inside = dict.fromkeys(fits, 0)
    for seed in seeds:
        scene = build_scene(Setting.I, seed, Viewpoint.TRAINING, cameras)
        world = SimWorld(scene, kinematics, profile, target=scene.target)
        expert = ScriptedExpert(kinematics)
        try:
            expert.reset(scene.world, scene.target)
        except PlanError:
            continue
        for _ in range(400):
            target = expert.act(world.arm_position)
            if expert.phase is Phase.DESCEND:
                break
            world.step(target)
        camera = wrist_camera(scene, kinematics.flange_pose(scene.world.arm.q))
        handle = scene.world.bag(scene.target).grasp_point[None]
        pixel, _ = camera.project(handle)
        for name, t in fits.items():
            spans[name].extend(pixels_per_span(camera, t, handle).tolist())
            col, row = t.to_policy(pixel)[0]
            inside[name] += int(0 <= col < t.width and 0 <= row < t.height)
    for name, t in fits.items():
        got = np.asarray(spans[name])
        print(
            f"wrist {name:9s} 3 cm at the handle at the pre-grasp pose ({len(got)} scenes): "
            f"{got.min():.1f}-{got.max():.1f} px; padding {100 * padding_fraction(t):.1f} %; "
            f"handle in view in {inside[name]}"
        )


if __name__ == "__main__":
    raise SystemExit(main())
