"""A MOKA-like dual system: System 2 grounds the target once, a geometric controller executes.

The paper's MOKA row pairs the same VLM + segmenter planner with a geometric low-level controller:
2D points in the image are deprojected into 3D and a scripted motion executes them. Here:

1. System 2 (the same ``ground_instruction`` Ours uses, on the full-resolution first frame)
   returns the target's mask; no cue, no mask: the method refuses (it never falls back on the
   simulator's state).
2. Back-projection through the calibrated third-person camera (intrinsics and the scene's static
   camera pose, as a real robot has them from calibration; the per-frame shake of the mobile
   base is unknown to it): the bottom edge of the mask under its centroid column is where the
   bag stands on the table plane (z = 0); the bag's centre lies half a nominal bag depth behind
   that point along the viewing ray. When something in front hides the bottom edge (the foot
   then lands too far), the centre comes from the top edge instead: the handle's top at the
   nominal bag height stands over the centre. The mask's top edge, intersected with the
   vertical line through the centre, gives the top of the handle (bounded by the nominal bag's
   height +-15 %), and the grasp point sits half a handle height below it. The bag's heading is taken as facing the camera (delivery bags are set down
   with their label towards the robot; the scenes draw them within 25 degrees of that).
3. Execution: the scripted expert's motion primitives (IK key poses, straight vertical descent
   and lift, joint-space carry, release over the fixed drop-off crate) planned on an *estimated*
   world that holds only the estimated bag and the crate, then played open loop. The plan never
   sees the true bag, so grounding or deprojection errors show up as misses, and a bag that
   moves after grounding is missed too (the paper's point about fixed geometric plans).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from cueflow_rt.arm.kinematics import PiperKinematics
from cueflow_rt.domain import Descriptor
from cueflow_rt.grounding.system2 import NoCue, ground_instruction
from cueflow_rt.grounding.types import GroundingBackend, TargetMask
from cueflow_rt.policy.config import BaseConfig
from cueflow_rt.sim.camera import Camera
from cueflow_rt.sim.expert import PlanError, ScriptedExpert
from cueflow_rt.sim.geometry import Pose
from cueflow_rt.sim.objects import ArmState, Bag, BagSpec, DropBox, WorldState
from cueflow_rt.sim.scene import Scene

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True)
class GeometricConfig:
    # The nominal delivery bag (the planner's object prior): depth, width, height (m).
    nominal_size: tuple[float, float, float] = (0.08, 0.11, 0.12)
    handle_height_m: float = 0.03  # the handle bar's height; the grasp is at its middle
    table_z_m: float = 0.0
    height_tolerance: float = 0.15  # of the nominal height: the bags' size range and a margin
    # Bottom-edge and top-edge estimates of the centre further apart than this (the bottom one
    # further away): the bottom edge is hidden, use the top one.
    occlusion_tolerance_m: float = 0.03
    # The mask's central band of columns, where the bottom and top edges are read.
    band: tuple[float, float] = (0.35, 0.65)
    horizon: int = 16  # chunk length handed back (one target, held)


@dataclass(frozen=True)
class GraspEstimate:
    """What the geometric planner believes about the target (world frame)."""

    centre_xy: tuple[float, float]
    grasp_point: tuple[float, float, float]
    yaw: float
    pixel: tuple[float, float] = (0.0, 0.0)  # the mask centroid it started from
    notes: dict[str, float] = field(default_factory=dict)


def pixel_ray(camera: Camera, u: float, v: float) -> tuple[FloatArray, FloatArray]:
    """Origin and unit direction (world) of the ray through pixel (u, v)."""
    k = camera.intrinsics
    direction = camera.pose.rotation @ np.array([(u - k.cx) / k.fx, (v - k.cy) / k.fy, 1.0])
    origin = np.asarray(camera.pose.position, dtype=np.float64)
    return origin, direction / float(np.linalg.norm(direction))


def ray_plane_z(origin: FloatArray, direction: FloatArray, z: float) -> FloatArray | None:
    """Where the ray meets the horizontal plane at height z (None: parallel or behind)."""
    if abs(float(direction[2])) < 1e-9:
        return None
    t = (z - float(origin[2])) / float(direction[2])
    if t <= 0:
        return None
    out: FloatArray = origin + t * direction
    return out


def estimate_grasp(
    mask: TargetMask, camera: Camera, config: GeometricConfig | None = None
) -> GraspEstimate | None:
    """Deproject a grounded bag mask to a grasp point, from the mask and the camera only."""
    cfg = config or GeometricConfig()
    x0, _, x1, _ = mask.box
    cu, _ = mask.centroid
    lo = int(np.floor(x0 + cfg.band[0] * (x1 - x0)))
    hi = int(np.ceil(x0 + cfg.band[1] * (x1 - x0)))
    columns = mask.mask[:, max(lo, x0) : max(hi, lo + 1)]
    filled = columns.any(axis=0)
    if not filled.any():
        return None
    rows = np.arange(columns.shape[0])[:, None]
    bottom = float(np.median(np.where(columns, rows, -1).max(axis=0)[filled]))
    top = float(np.median(np.where(columns, rows, columns.shape[0]).min(axis=0)[filled]))
    nominal_top = cfg.nominal_size[2] + cfg.handle_height_m
    # From the bottom: the bottom edge of a pixel row is half a pixel below its centre.
    origin, down = pixel_ray(camera, cu, bottom + 0.5)
    foot = ray_plane_z(origin, down, cfg.table_z_m)
    # From the top: the handle's top edge, at the nominal bag's height, stands over the centre.
    origin_t, up = pixel_ray(camera, cu, top - 0.5)
    crown = ray_plane_z(origin_t, up, nominal_top)
    if foot is None or crown is None:
        return None
    heading = foot[:2] - origin[:2]
    heading /= float(np.linalg.norm(heading))
    centre = foot[:2] + 0.5 * cfg.nominal_size[0] * heading
    # Something in front (another bag, the arm) hides the bottom edge: the mask then ends
    # higher and the foot lands too far. The top edge is rarely hidden; when the two disagree
    # by more than the bags' size range explains, the centre comes from the top.
    from_top = crown[:2]
    occluded = (
        float(np.linalg.norm(centre - origin[:2])) - float(np.linalg.norm(from_top - origin[:2]))
        > cfg.occlusion_tolerance_m
    )
    if occluded:
        centre = from_top
    # Handle top: the top-edge ray where it passes above the bag's centre (horizontally).
    reach = float(np.linalg.norm(centre - origin_t[:2])) / max(1e-9, float(np.linalg.norm(up[:2])))
    handle_top = float(origin_t[2] + reach * up[2])
    # The object prior bounds the height (bags come within a size range): a top edge read off
    # the far rim of the lid, or a mask cut by an occluder, cannot put the grasp anywhere.
    spread = cfg.height_tolerance * cfg.nominal_size[2]
    handle_top = float(np.clip(handle_top, nominal_top - spread, nominal_top + spread))
    grasp_z = handle_top - 0.5 * cfg.handle_height_m
    yaw = float(np.arctan2(heading[1], heading[0]))  # bag x axis points away from the camera
    return GraspEstimate(
        (float(centre[0]), float(centre[1])),
        (float(centre[0]), float(centre[1]), grasp_z),
        yaw,
        (cu, float(mask.centroid[1])),
        {"bottom_row": bottom, "top_row": top, "bottom_occluded": float(occluded)},
    )


def estimated_world(
    estimate: GraspEstimate, arm_q: FloatArray, drop_box: DropBox, config: GeometricConfig
) -> WorldState:
    """The planner's world: one nominal bag where the estimate puts it, the fixed crate, the
    arm's own joint state. Its height is chosen so the nominal grasp point is the estimate's."""
    d, w, _ = config.nominal_size
    height = estimate.grasp_point[2] - 0.5 * config.handle_height_m
    spec = BagSpec("estimated_target", Descriptor.BLACK, (d, w, max(0.02, height)))
    x, y = estimate.centre_xy
    bag = Bag(spec, Pose.from_xyz_yaw(x, y, 0.0, estimate.yaw))
    crate = DropBox(Pose(drop_box.pose.rotation.copy(), drop_box.pose.position.copy()))
    return WorldState([bag], [], crate, ArmState(np.asarray(arm_q, dtype=np.float64).copy()))


class GeometricMethod:
    """System 2 + deprojection + the expert's scripted motion (see the module docstring).

    It reads from the scene only what a robot knows without perception: the calibrated camera
    (intrinsics, static pose), the fixed drop-off place and its own joint state."""

    uses_images = False  # scripted: plays its plan open loop
    reads_ground_truth = False

    def __init__(
        self,
        backend: GroundingBackend,
        kinematics: PiperKinematics,
        config: GeometricConfig | None = None,
        policy_config: BaseConfig | None = None,
    ) -> None:
        if backend.is_oracle:
            raise ValueError("the geometric baseline grounds from pixels; use a pixel backend")
        self.backend = backend
        self.config = config or GeometricConfig()
        self.policy_config = policy_config or BaseConfig()
        self.expert = ScriptedExpert(kinematics)
        self.estimate: GraspEstimate | None = None

    def begin(
        self,
        scene: Scene,
        first_frame: npt.NDArray[np.uint8],
        instruction: str,
        cue_instruction: str | None = None,
    ) -> str | None:
        self.estimate = None
        transform = self.policy_config.image_transform(first_frame.shape[1], first_frame.shape[0])
        result = ground_instruction(
            first_frame, cue_instruction or instruction, self.backend, transform
        )
        if isinstance(result, NoCue):
            return f"{result.kind.value}: {result.reason}"
        rig = scene.third_person
        camera = Camera(rig.intrinsics, rig.pose)  # the calibration, not the frame's shake
        estimate = estimate_grasp(result.grounded.target, camera, self.config)
        if estimate is None:
            return "deprojection: the mask's edges do not meet the table plane"
        world = estimated_world(
            estimate, np.asarray(scene.world.arm.q), scene.world.drop_box, self.config
        )
        try:
            self.expert.reset(world, "estimated_target")
        except PlanError as error:
            return f"no plan: {error}"
        self.estimate = estimate
        return None

    def chunk(
        self, images: npt.NDArray[np.uint8], state: npt.NDArray[np.float32]
    ) -> npt.NDArray[np.float32]:
        target = self.expert.act(state.astype(np.float64)).astype(np.float32)
        return np.repeat(target[None, :], self.config.horizon, axis=0)
