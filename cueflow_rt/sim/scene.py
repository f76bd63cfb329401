"""Seeded random delivery scenes for the paper's three settings and two viewpoint conditions.

A scene is a ``WorldState`` plus the cameras and the task's target. Everything random comes from
``numpy.random.default_rng(seed)`` (and, for the base's per-frame vibration, ``(seed, step)``), so
a seed names a scene exactly.

Settings (paper §4.1): I seen objects (the black and the plastic bag, both always present, as in
the fine-tuning demonstrations); II unseen objects with known words (the red and the brown bag);
III unseen objects with novel language (two or three bags tagged with distinct order numbers
1-3). Any setting may add one bag of another setting and up to two non-bag distractors.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field, replace

import numpy as np

# Setting is re-exported: scenes are built per setting, and their callers name both together.
from cueflow_rt.domain import TARGET_DESCRIPTORS, Descriptor
from cueflow_rt.domain import Setting as Setting
from cueflow_rt.sim.camera import Camera, Intrinsics
from cueflow_rt.sim.geometry import Array, Cuboid, Pose, rot_z, rpy_matrix, small_rotation
from cueflow_rt.sim.objects import (
    CLUTTER_COLOURS,
    ArmState,
    Bag,
    BagSpec,
    Clutter,
    ClutterItem,
    DropBox,
    WorldState,
)


class Viewpoint(enum.Enum):
    TRAINING = "training"
    MOBILE_BASE = "mobile_base"


@dataclass(frozen=True)
class ViewpointSpec:
    """How a condition moves the third-person camera away from its mounted pose.

    ``shift_*`` is the same for every scene of the condition (the base stands elsewhere);
    ``jitter_*`` is drawn once per scene (standard deviations); ``vibration_*`` once per frame.
    """

    shift_xyz_m: tuple[float, float, float] = (0.0, 0.0, 0.0)  # world frame
    shift_yaw_rad: float = 0.0  # about the world z axis through the camera
    shift_pitch_rad: float = 0.0  # about the camera's x axis (positive looks further down)
    jitter_xyz_m: float = 0.008
    jitter_rot_rad: float = 0.012
    vibration_xyz_m: float = 0.0
    vibration_rot_rad: float = 0.0


VIEWPOINTS: dict[Viewpoint, ViewpointSpec] = {
    Viewpoint.TRAINING: ViewpointSpec(),
    # The legged base stands 6 cm lower and to the side, turned 9 degrees, and shakes.
    Viewpoint.MOBILE_BASE: ViewpointSpec(
        shift_xyz_m=(0.05, -0.09, -0.06),
        shift_yaw_rad=np.deg2rad(9.0),
        shift_pitch_rad=np.deg2rad(-4.0),
        jitter_xyz_m=0.015,
        jitter_rot_rad=0.02,
        vibration_xyz_m=0.003,
        vibration_rot_rad=np.deg2rad(0.4),
    ),
}


@dataclass(frozen=True)
class ViewpointRange:
    """Per-scene draws of the third-person camera's placement, for corpora recorded from many
    viewpoints: each shift uniform in +-its bound, vibration uniform up to its bound. The
    defaults hold the mobile base's shift (5, -9, -6 cm, 9 deg yaw, -4 deg pitch) well inside,
    so no evaluation condition lies at an edge of what the corpus saw."""

    shift_xyz_m: tuple[float, float, float] = (0.08, 0.12, 0.08)
    shift_yaw_rad: float = float(np.deg2rad(12.0))
    shift_pitch_rad: float = float(np.deg2rad(6.0))
    jitter_xyz_m: float = 0.015
    jitter_rot_rad: float = 0.02
    vibration_xyz_m: float = 0.003
    vibration_rot_rad: float = float(np.deg2rad(0.4))

    def draw(self, rng: np.random.Generator) -> ViewpointSpec:
        xyz = rng.uniform(-1.0, 1.0, 3) * np.asarray(self.shift_xyz_m)
        return ViewpointSpec(
            shift_xyz_m=(float(xyz[0]), float(xyz[1]), float(xyz[2])),
            shift_yaw_rad=float(rng.uniform(-1.0, 1.0) * self.shift_yaw_rad),
            shift_pitch_rad=float(rng.uniform(-1.0, 1.0) * self.shift_pitch_rad),
            jitter_xyz_m=self.jitter_xyz_m,
            jitter_rot_rad=self.jitter_rot_rad,
            vibration_xyz_m=float(rng.uniform(0.0, self.vibration_xyz_m)),
            vibration_rot_rad=float(rng.uniform(0.0, self.vibration_rot_rad)),
        )


@dataclass(frozen=True)
class SceneConfig:
    # Where bag centres may go (world x, y ranges), and the gap between bag footprints.
    bag_region: tuple[float, float, float, float] = (0.25, 0.47, -0.24, 0.14)
    gap_range_m: tuple[float, float] = (0.025, 0.12)
    size_jitter: float = 0.1  # relative, per bag dimension
    # Bags face the third-person camera (tags readable) within this yaw spread.
    yaw_spread_rad: float = np.deg2rad(25.0)
    # Bags may overlap in the camera's view by at most this much of their summed angular
    # half-widths (1.0: never overlap): a bag hidden behind another cannot be asked for.
    min_bag_separation: float = 0.8
    extra_bag_probability: float = 0.4
    max_clutter: int = 2
    drop_box_xy_yaw: tuple[float, float, float] = (0.13, 0.34, 0.0)
    plastic_translucency: float = 0.22
    # The arm waits raised and turned to the crate's side, behind its own base, where the mounted
    # camera sees none of it in front of a bag (a pose folded in front of the base hid the
    # target's tag in 37-49 % of setting-III first frames). Every jittered draw is a pose the real
    # arm's profile accepts (inside the joint margins, the TCP clear of every keep-out box,
    # the camera mast included), so the bridge can start an episode from it; tests check both.
    ready_q: tuple[float, ...] = (-0.8, 0.3, -1.5, 0.0, 0.0, 0.0)
    q_jitter_rad: tuple[float, ...] = (0.2, 0.06, 0.15, 0.3, 0.3, 0.5)


@dataclass(frozen=True, eq=False)
class CameraRig:
    """The third-person camera: its intrinsics, the scene's static pose, and frame vibration."""

    intrinsics: Intrinsics
    pose: Pose
    vibration_xyz_m: float
    vibration_rot_rad: float
    seed: int

    def camera(self, step: int = 0) -> Camera:
        if self.vibration_xyz_m <= 0 and self.vibration_rot_rad <= 0:
            return Camera(self.intrinsics, self.pose)
        rng = np.random.default_rng([self.seed, step, 7])
        shake = Pose(
            small_rotation(rng.normal(0.0, self.vibration_rot_rad, 3)),
            rng.normal(0.0, self.vibration_xyz_m, 3),
        )
        return Camera(self.intrinsics, self.pose.compose(shake))


@dataclass
class Scene:
    seed: int
    setting: Setting
    viewpoint: Viewpoint
    world: WorldState
    target: str  # name of the instructed bag
    third_person: CameraRig
    wrist_intrinsics: Intrinsics
    wrist_mount: Pose  # optical frame in the flange (link6) frame
    notes: dict[str, float] = field(default_factory=dict)

    @property
    def target_bag(self) -> Bag:
        return self.world.bag(self.target)


def mount_pose(xyz: tuple[float, float, float], rpy: tuple[float, float, float]) -> Pose:
    return Pose(rpy_matrix(*rpy), np.asarray(xyz, dtype=np.float64))


def shifted_camera_pose(nominal: Pose, spec: ViewpointSpec, rng: np.random.Generator) -> Pose:
    pitch = Pose(rpy_matrix(spec.shift_pitch_rad, 0.0, 0.0), np.zeros(3))
    pose = nominal.compose(pitch)
    yaw = rot_z(spec.shift_yaw_rad)
    pose = Pose(yaw @ pose.rotation, pose.position + np.asarray(spec.shift_xyz_m))
    jitter = Pose(
        small_rotation(rng.normal(0.0, spec.jitter_rot_rad, 3)),
        rng.normal(0.0, spec.jitter_xyz_m, 3),
    )
    return pose.compose(jitter)


def _bag_specs(setting: Setting, rng: np.random.Generator, cfg: SceneConfig) -> list[BagSpec]:
    def sized(name: str, d: Descriptor, tag: int | None = None) -> BagSpec:
        base = np.array([0.08, 0.11, 0.12])
        size = base * (1 + rng.uniform(-cfg.size_jitter, cfg.size_jitter, 3))
        return BagSpec(
            name,
            d,
            (float(size[0]), float(size[1]), float(size[2])),
            tag_value=tag,
            tag_font=int(rng.integers(0, 3)),
            translucency=cfg.plastic_translucency if d is Descriptor.PLASTIC else 0.0,
        )

    specs: list[BagSpec] = []
    if setting is Setting.III:
        values = rng.permutation([1, 2, 3])[: int(rng.integers(2, 4))]
        specs += [sized(f"bag_order_{v}", Descriptor.TAGGED, int(v)) for v in values]
    else:
        specs += [sized(f"bag_{d.value}", d) for d in TARGET_DESCRIPTORS[setting]]
    if rng.random() < cfg.extra_bag_probability:
        others = [d for d in Descriptor if d not in TARGET_DESCRIPTORS[setting]]
        d = others[int(rng.integers(0, len(others)))]
        if d is Descriptor.TAGGED:
            used = {s.tag_value for s in specs}
            free = [v for v in (1, 2, 3) if v not in used]
            v = free[int(rng.integers(0, len(free)))]
            specs.append(sized(f"bag_order_{v}", d, v))
        else:
            specs.append(sized(f"bag_{d.value}", d))
    order = rng.permutation(len(specs))
    return [specs[i] for i in order]


def _hides(
    p: tuple[float, float],
    rp: float,
    q: tuple[float, float],
    rq: float,
    viewer: Array,
    separation: float,
) -> bool:
    """Whether two bags overlap too much in azimuth as seen from the camera's mount."""
    dp, dq = np.hypot(*(np.asarray(p) - viewer)), np.hypot(*(np.asarray(q) - viewer))
    ap = np.arctan2(p[1] - viewer[1], p[0] - viewer[0])
    aq = np.arctan2(q[1] - viewer[1], q[0] - viewer[0])
    half = np.arcsin(min(1.0, rp / dp)) + np.arcsin(min(1.0, rq / dq))
    return bool(abs(ap - aq) < separation * half)


def _place(
    footprints: list[float],
    n_bags: int,
    viewer: Array,
    rng: np.random.Generator,
    cfg: SceneConfig,
    tries: int = 200,
) -> list[tuple[float, float]]:
    """Rejection-sample centres so footprints (radii) keep a per-scene random gap and bags (the
    first ``n_bags``) do not stand behind one another as seen from the camera. Bags are placed
    first and must fit; a distractor that does not fit is left out (fewer centres returned)."""
    x0, x1, y0, y1 = cfg.bag_region
    gap = rng.uniform(*cfg.gap_range_m)
    separation = cfg.min_bag_separation
    for attempt in range(tries):
        placed: list[tuple[float, float]] = []
        for i, r in enumerate(footprints):
            for _ in range(60):
                p = (float(rng.uniform(x0, x1)), float(rng.uniform(y0, y1)))
                if all(
                    np.hypot(p[0] - q[0], p[1] - q[1]) >= r + rq + gap
                    and not (i < n_bags and j < n_bags and _hides(p, r, q, rq, viewer, separation))
                    for j, (q, rq) in enumerate(zip(placed, footprints, strict=False))
                ):
                    placed.append(p)
                    break
            else:
                break
        if len(placed) >= n_bags:
            return placed
        # Crowded: shrink the gap, and late on let bags overlap a little more in view.
        gap = max(cfg.gap_range_m[0], gap * 0.9)
        if attempt > tries // 2:
            separation = max(0.5, separation * 0.98)
    raise RuntimeError("could not place the scene's bags; widen SceneConfig.bag_region")


def make_scene(
    setting: Setting,
    seed: int,
    viewpoint: Viewpoint,
    *,
    third_person: Intrinsics,
    third_person_mount: Pose,
    wrist: Intrinsics,
    wrist_mount: Pose,
    config: SceneConfig | None = None,
) -> Scene:
    cfg = config or SceneConfig()
    rng = np.random.default_rng([seed, list(Setting).index(setting), 11])
    specs = _bag_specs(setting, rng, cfg)
    n_clutter = int(rng.integers(0, cfg.max_clutter + 1))
    clutter_specs = []
    for i in range(n_clutter):
        dims = rng.uniform([0.04, 0.04, 0.04], [0.08, 0.08, 0.10])
        colour = CLUTTER_COLOURS[int(rng.integers(0, len(CLUTTER_COLOURS)))]
        clutter_specs.append(
            Clutter(
                f"clutter_{i}",
                Cuboid((float(dims[0]), float(dims[1]), float(dims[2])), (0, 0, dims[2] / 2)),
                colour,
            )
        )
    radii = [0.5 * float(np.hypot(s.size[0], s.size[1])) for s in specs]
    radii += [0.5 * float(np.hypot(c.shape.size[0], c.shape.size[1])) for c in clutter_specs]
    centres = _place(radii, len(specs), third_person_mount.position[:2], rng, cfg)

    rig_pose = shifted_camera_pose(third_person_mount, VIEWPOINTS[viewpoint], rng)
    # Face each bag's -x side (the tag) towards the mounted camera, give or take.
    cam_xy = third_person_mount.position[:2]
    bags = []
    for spec, (x, y) in zip(specs, centres[: len(specs)], strict=True):
        towards = np.arctan2(cam_xy[1] - y, cam_xy[0] - x)
        yaw = towards + np.pi + rng.uniform(-cfg.yaw_spread_rad, cfg.yaw_spread_rad)
        bags.append(Bag(spec, Pose.from_xyz_yaw(x, y, 0.0, float(yaw))))
    clutter = [
        ClutterItem(c, Pose.from_xyz_yaw(x, y, 0.0, float(rng.uniform(-np.pi, np.pi))))
        for c, (x, y) in zip(clutter_specs, centres[len(specs) :], strict=False)
    ]
    bx, by, byaw = cfg.drop_box_xy_yaw
    spread = np.asarray(cfg.q_jitter_rad)
    q = np.asarray(cfg.ready_q) + rng.uniform(-spread, spread)
    world = WorldState(
        bags=bags,
        clutter=clutter,
        drop_box=DropBox(Pose.from_xyz_yaw(bx, by, 0.0, byaw)),
        arm=ArmState(q=q),
    )
    candidates = [b.name for b in bags if b.spec.descriptor in TARGET_DESCRIPTORS[setting]]
    target = candidates[int(rng.integers(0, len(candidates)))]
    view = VIEWPOINTS[viewpoint]
    rig = CameraRig(third_person, rig_pose, view.vibration_xyz_m, view.vibration_rot_rad, seed)
    return Scene(seed, setting, viewpoint, world, target, rig, wrist, wrist_mount)


def moved_third_person(
    scene: Scene, mount: Pose, views: ViewpointRange, rng: np.random.Generator
) -> Scene:
    """``scene`` with its third-person camera placed by a draw from ``views`` around ``mount``
    (the profile's mounted pose) instead of its condition's; bags, arm and target unchanged."""
    view = views.draw(rng)
    pose = shifted_camera_pose(mount, view, rng)
    rig = CameraRig(
        scene.third_person.intrinsics, pose, view.vibration_xyz_m, view.vibration_rot_rad,
        scene.seed,
    )  # fmt: skip
    return replace(scene, third_person=rig)


def wrist_camera(scene: Scene, flange_pose: Array) -> Camera:
    """The wrist camera given the flange (link6) pose in the world as a 4x4 matrix."""
    return Camera(scene.wrist_intrinsics, Pose.from_matrix(flange_pose).compose(scene.wrist_mount))
