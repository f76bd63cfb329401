"""A small painter's-algorithm rasterizer (numpy + OpenCV) for the delivery scene.

Every object is a union of convex solids (cuboids) or capsules (the arm's links). Convex solids are
drawn face by face after back-face culling, which is exact within a solid; solids are sorted far to
near by the distance of their centre to the camera, which is right for the scene's separated
objects. Faces crossing the near plane are clipped, so the wrist camera can get close to a bag.

The renderer also writes an id buffer (which object is visible at each pixel). Only the oracle
grounding backend, the dataset's ground-truth masks and the measurements read it; the policy and
the offline grounding see the RGB image only.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import cv2
import numpy as np
import numpy.typing as npt

from cueflow_rt.sim.camera import NEAR_PLANE_M, Camera
from cueflow_rt.sim.geometry import Array, Cuboid, Pose
from cueflow_rt.sim.objects import (
    ARM_COLOUR,
    CRATE_COLOUR,
    INK_COLOUR,
    RGB,
    TABLE_COLOUR,
    TAG_COLOUR,
    WALL_COLOUR,
    BagSpec,
    WorldState,
)

# Id-buffer values: 0 is the table and the background, objects are numbered from 1 in
# ``WorldState.object_names()`` order, and these two fixed ids mark the arm and the crate.
BACKGROUND_ID = 0
ARM_ID = 250
CRATE_ID = 251

# Fonts the tags are printed in (a scene picks one per bag), all OpenCV Hershey fonts.
TAG_FONTS: tuple[int, ...] = (
    cv2.FONT_HERSHEY_SIMPLEX,
    cv2.FONT_HERSHEY_DUPLEX,
    cv2.FONT_HERSHEY_TRIPLEX,
)
TAG_SIZE_M = 0.06
_TAG_TEXTURE_PX = 64
_SUBPIXEL_SHIFT = 4  # cv2 fixed-point vertex precision: 1/16 px
_SCALE = float(1 << _SUBPIXEL_SHIFT)
_LIMIT = float(1 << 20)  # px; projected vertices are clamped here before fixed-point conversion


class ArmModel(Protocol):
    """What the renderer needs from the arm's kinematics (``cueflow_rt.arm``)."""

    # (n, 3) base-frame points: base_link, link1..link6, then the TCP
    def link_origins(self, q: Array) -> Array: ...

    def tcp_pose(self, q: Array) -> Array: ...  # (4, 4) gripper frame, z along the approach


@dataclass(frozen=True)
class RenderOptions:
    # Light from above and behind the third-person camera; a high ambient term keeps every
    # visible face of a bag within its colour class (no face of the white bag darker than the
    # arm). ``gain`` scales all shading (exposure).
    light_direction: tuple[float, float, float] = (-0.6, 0.1, 1.0)
    ambient: float = 0.65
    gain: float = 1.0
    arm_radius_m: float = 0.032
    table_extent: tuple[float, float, float, float] = (-0.45, 1.0, -0.8, 0.8)  # x0, x1, y0, y1
    noise_std: float = 0.0  # additive pixel noise (uint8 levels); 0 keeps frames deterministic
    antialias: bool = True


@dataclass(frozen=True, eq=False)
class Frame:
    """One rendered view. ``rgb`` is (H, W, 3) uint8 in RGB order; ``ids`` (H, W) uint8 when asked
    for (see the id constants above), with ``names[i - 1]`` naming object id i."""

    rgb: npt.NDArray[np.uint8]
    camera: Camera
    ids: npt.NDArray[np.uint8] | None
    names: tuple[str, ...]

    def object_mask(self, name: str) -> npt.NDArray[np.bool_]:
        if self.ids is None:
            raise ValueError("this frame was rendered without an id buffer")
        return np.asarray(self.ids == self.names.index(name) + 1)


@dataclass
class _Drawable:
    distance: float
    draw: Callable[[], None]


def _tag_texture(value: int, font_index: int) -> npt.NDArray[np.uint8]:
    """A white square sticker with a black digit centred on it, printed with an OpenCV font."""
    size = _TAG_TEXTURE_PX
    tex = np.full((size, size, 3), TAG_COLOUR, dtype=np.uint8)
    font = TAG_FONTS[font_index % len(TAG_FONTS)]
    text = str(value)
    # The digit covers about half the sticker's height, leaving a clear white margin around it.
    scale = 1.4
    thickness = 4
    (tw, th), _ = cv2.getTextSize(text, font, scale, thickness)
    org = ((size - tw) // 2, (size + th) // 2)
    cv2.putText(tex, text, org, font, scale, INK_COLOUR, thickness, cv2.LINE_AA)
    return tex


def _clip_near(poly_cam: Array) -> Array:
    """Sutherland-Hodgman clip of a camera-frame polygon against z = NEAR_PLANE_M."""
    out: list[Array] = []
    n = len(poly_cam)
    for i in range(n):
        a, b = poly_cam[i], poly_cam[(i + 1) % n]
        a_in, b_in = a[2] >= NEAR_PLANE_M, b[2] >= NEAR_PLANE_M
        if a_in:
            out.append(a)
        if a_in != b_in:
            t = (NEAR_PLANE_M - a[2]) / (b[2] - a[2])
            out.append(a + t * (b - a))
    return np.array(out) if out else np.zeros((0, 3))


class Renderer:
    """Renders a ``WorldState`` through a ``Camera``. Stateless apart from cached tag textures."""

    def __init__(self, arm: ArmModel, options: RenderOptions | None = None) -> None:
        self.arm = arm
        self.options = options or RenderOptions()
        self._textures: dict[tuple[int, int], npt.NDArray[np.uint8]] = {}

    # -- public ---------------------------------------------------------------------------------

    def render(
        self,
        world: WorldState,
        camera: Camera,
        *,
        with_ids: bool = False,
        rng: np.random.Generator | None = None,
        draw_arm: bool = True,
    ) -> Frame:
        """One view of the world. ``draw_arm=False`` leaves the arm out (to measure how much of an
        object the arm hides); ``rng`` drives the pixel noise when the options ask for it."""
        k = camera.intrinsics
        rgb = np.empty((k.height, k.width, 3), dtype=np.uint8)
        rgb[:] = WALL_COLOUR
        ids = np.zeros((k.height, k.width), dtype=np.uint8) if with_ids else None
        ctx = _Context(rgb, ids, camera, self.options)

        x0, x1, y0, y1 = self.options.table_extent
        table = Cuboid((x1 - x0, y1 - y0, 0.02), ((x0 + x1) / 2, (y0 + y1) / 2, -0.01))
        ctx.draw_solid(table, Pose.identity(), TABLE_COLOUR, BACKGROUND_ID)

        box = world.drop_box
        panels = box.panels()
        # The crate floor lies on the table under everything else: draw it first.
        ctx.draw_solid(panels[0], box.pose, CRATE_COLOUR, CRATE_ID)

        drawables: list[_Drawable] = []
        for panel in panels[1:]:
            drawables.append(ctx.deferred_solid(panel, box.pose, CRATE_COLOUR, CRATE_ID))
        names = world.object_names()
        for bag in world.bags:
            drawables.append(self._bag_drawable(ctx, bag.spec, bag.pose, names.index(bag.name) + 1))
        for item in world.clutter:
            oid = names.index(item.name) + 1
            drawables.append(ctx.deferred_solid(item.spec.shape, item.pose, item.spec.colour, oid))
        if draw_arm:
            drawables.extend(self._arm_drawables(ctx, world))

        for d in sorted(drawables, key=lambda d: -d.distance):
            d.draw()

        if self.options.noise_std > 0:
            gen = rng if rng is not None else np.random.default_rng()
            noise = gen.normal(0.0, self.options.noise_std, rgb.shape)
            rgb = np.clip(rgb + noise, 0, 255).astype(np.uint8)
        return Frame(rgb, camera, ids, tuple(names))

    # -- objects --------------------------------------------------------------------------------

    def _texture(self, value: int, font: int) -> npt.NDArray[np.uint8]:
        key = (value, font)
        if key not in self._textures:
            self._textures[key] = _tag_texture(value, font)
        return self._textures[key]

    def _bag_drawable(self, ctx: _Context, spec: BagSpec, pose: Pose, oid: int) -> _Drawable:
        body, handle = spec.body, spec.handle
        distance = ctx.distance(pose.apply(np.asarray(body.centre)[None])[0])

        def draw() -> None:
            alpha = 1.0 - spec.translucency
            ctx.draw_solid(body, pose, spec.colour, oid, alpha=alpha)
            if spec.tag_value is not None:
                self._draw_tag(ctx, spec, pose)
            ctx.draw_solid(handle, pose, spec.colour, oid, alpha=alpha)

        return _Drawable(distance, draw)

    def _draw_tag(self, ctx: _Context, spec: BagSpec, pose: Pose) -> None:
        d, _, h = spec.size
        s, zc, x = TAG_SIZE_M / 2, 0.55 * h, -d / 2 - 1e-3
        # Seen from outside the -x face the viewer's right is -y: corners TL, TR, BR, BL.
        corners = np.array([[x, s, zc + s], [x, -s, zc + s], [x, -s, zc - s], [x, s, zc - s]])
        normal_world = pose.rotation @ np.array([-1.0, 0.0, 0.0])
        assert spec.tag_value is not None
        ctx.draw_texture(
            self._texture(spec.tag_value, spec.tag_font), pose.apply(corners), normal_world
        )

    def _arm_drawables(self, ctx: _Context, world: WorldState) -> list[_Drawable]:
        q = world.arm.q
        # Base, link1..link6, then the TCP last: draw links up to the flange, then the gripper.
        points = np.asarray(self.arm.link_origins(q), dtype=np.float64)[:-1]
        tcp = Pose.from_matrix(self.arm.tcp_pose(q))
        chain = points
        out: list[_Drawable] = []
        radius = self.options.arm_radius_m
        for i in range(len(chain) - 1):
            a, b = chain[i], chain[i + 1]
            if np.linalg.norm(b - a) < 1e-6:
                continue
            r = radius * (1.0 if i < 3 else 0.75)
            out.append(ctx.deferred_capsule(a, b, r, ARM_COLOUR, ARM_ID))
        # The palm and two fingers, opened along the gripper's y axis.
        half = max(world.arm.gripper_opening, 0.0) / 2
        palm = Cuboid((0.05, 2 * half + 0.03, 0.07), (0.0, 0.0, -0.075))
        out.append(ctx.deferred_solid(palm, tcp, ARM_COLOUR, ARM_ID))
        for sign in (-1.0, 1.0):
            finger = Cuboid((0.02, 0.01, 0.055), (0.0, sign * (half + 0.005), -0.01))
            out.append(ctx.deferred_solid(finger, tcp, ARM_COLOUR, ARM_ID))
        return out


class _Context:
    """Per-frame drawing state: the target images and the camera."""

    def __init__(
        self,
        rgb: npt.NDArray[np.uint8],
        ids: npt.NDArray[np.uint8] | None,
        camera: Camera,
        options: RenderOptions,
    ) -> None:
        self.rgb = rgb
        self.ids = ids
        self.camera = camera
        self.line_type = cv2.LINE_AA if options.antialias else cv2.LINE_8
        light = np.asarray(options.light_direction, dtype=np.float64)
        self.light = light / np.linalg.norm(light)
        self.ambient = options.ambient
        self.gain = options.gain

    def shade(self, normals: Array) -> Array:
        """Lambert shading with an ambient floor, times the exposure gain."""
        lit = np.maximum(0.0, np.asarray(normals) @ self.light)
        return np.asarray(self.gain * (self.ambient + (1 - self.ambient) * lit))

    def distance(self, point_world: Array) -> float:
        return float(np.linalg.norm(np.asarray(point_world) - self.camera.pose.position))

    def deferred_solid(
        self, shape: Cuboid, pose: Pose, colour: RGB, oid: int, alpha: float = 1.0
    ) -> _Drawable:
        centre = pose.apply(np.asarray(shape.centre)[None])[0]
        return _Drawable(
            self.distance(centre), lambda: self.draw_solid(shape, pose, colour, oid, alpha)
        )

    def deferred_capsule(
        self, a: Array, b: Array, radius: float, colour: RGB, oid: int
    ) -> _Drawable:
        return _Drawable(
            self.distance((a + b) / 2), lambda: self.draw_capsule(a, b, radius, colour, oid)
        )

    def _fill(self, pixels: Array, colour: tuple[float, float, float], oid: int) -> None:
        # Fixed-point vertices, kept well inside int32 even for nearly-grazing faces.
        pts = (np.minimum(np.maximum(pixels, -_LIMIT), _LIMIT) * _SCALE + 0.5).astype(np.int32)
        cv2.fillConvexPoly(self.rgb, pts, colour, self.line_type, _SUBPIXEL_SHIFT)
        if self.ids is not None:
            cv2.fillConvexPoly(self.ids, pts, int(oid), cv2.LINE_8, _SUBPIXEL_SHIFT)

    def _visible_faces(self, verts_world: Array) -> list[tuple[Array, float]]:
        """Projected visible faces of a convex cuboid, each with its Lambert shade."""
        faces = Cuboid.faces()
        polys_w = verts_world[faces]  # (6, 4, 3)
        a = polys_w[:, 1] - polys_w[:, 0]
        b = polys_w[:, 2] - polys_w[:, 0]
        # np.cross is general and slow for (6, 3): spell the cross product out.
        normals = np.empty((6, 3))
        normals[:, 0] = a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1]
        normals[:, 1] = a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2]
        normals[:, 2] = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]
        normals /= np.sqrt((normals * normals).sum(axis=1, keepdims=True))
        facing = np.einsum("ij,ij->i", normals, polys_w[:, 0] - self.camera.pose.position) < 0
        if not facing.any():
            return []
        shades = self.shade(normals)
        cam = self.camera.to_camera(verts_world)
        k = self.camera.intrinsics
        z = np.maximum(cam[:, 2], NEAR_PLANE_M)
        pix = np.stack([k.fx * cam[:, 0] / z + k.cx, k.fy * cam[:, 1] / z + k.cy], axis=1)
        behind = cam[:, 2] < NEAR_PLANE_M
        out: list[tuple[Array, float]] = []
        for i in np.flatnonzero(facing):
            face = faces[i]
            if behind[face].any():
                poly_c = _clip_near(cam[face])
                if len(poly_c) < 3:
                    continue
                out.append((self.camera.project_camera(poly_c), float(shades[i])))
            else:
                out.append((pix[face], float(shades[i])))
        return out

    def draw_solid(
        self, shape: Cuboid, pose: Pose, colour: RGB, oid: int, alpha: float = 1.0
    ) -> None:
        faces = self._visible_faces(pose.apply(shape.vertices()))
        if not faces:
            return
        base = np.asarray(colour, dtype=np.float64)
        if alpha >= 1.0:
            for pixels, shade in faces:
                self._fill(pixels, tuple(base * shade), oid)
            return
        # Translucent: paint into a copy of the bounding region, then blend it back.
        allpix = np.vstack([p for p, _ in faces])
        h, w = self.rgb.shape[:2]
        x0 = int(np.clip(np.floor(allpix[:, 0].min()) - 1, 0, w))
        x1 = int(np.clip(np.ceil(allpix[:, 0].max()) + 2, 0, w))
        y0 = int(np.clip(np.floor(allpix[:, 1].min()) - 1, 0, h))
        y1 = int(np.clip(np.ceil(allpix[:, 1].max()) + 2, 0, h))
        if x1 <= x0 or y1 <= y0:
            return
        roi = self.rgb[y0:y1, x0:x1]
        layer = roi.copy()
        offset = np.array([x0, y0], dtype=np.float64)
        for pixels, shade in faces:
            pts = np.round((pixels - offset) * _SCALE).astype(np.int32)
            np.clip(pts, -(1 << 26), 1 << 26, out=pts)
            c = tuple(base * shade)
            cv2.fillConvexPoly(layer, pts, c, self.line_type, _SUBPIXEL_SHIFT)
            if self.ids is not None:
                pts_full = np.round(pixels * _SCALE).astype(np.int32)
                np.clip(pts_full, -(1 << 26), 1 << 26, out=pts_full)
                cv2.fillConvexPoly(self.ids, pts_full, int(oid), cv2.LINE_8, _SUBPIXEL_SHIFT)
        cv2.addWeighted(layer, alpha, roi, 1.0 - alpha, 0.0, dst=roi)

    def draw_capsule(self, a: Array, b: Array, radius: float, colour: RGB, oid: int) -> None:
        cam = self.camera.to_camera(np.stack([a, b]))
        if cam[0, 2] < NEAR_PLANE_M and cam[1, 2] < NEAR_PLANE_M:
            return
        if cam[0, 2] < NEAR_PLANE_M or cam[1, 2] < NEAR_PLANE_M:
            i_in = 0 if cam[0, 2] >= NEAR_PLANE_M else 1
            p, o = cam[i_in], cam[1 - i_in]
            t = (p[2] - NEAR_PLANE_M) / (p[2] - o[2])
            cam = np.stack([p, p + t * (o - p)])
        pix = self.camera.project_camera(cam)
        depth = float(np.mean(cam[:, 2]))
        width = max(1, round(2 * radius * self.camera.intrinsics.fx / depth))
        pts = np.round(pix * _SCALE).astype(np.int64)
        np.clip(pts, -(1 << 26), 1 << 26, out=pts)
        p0 = (int(pts[0, 0]), int(pts[0, 1]))
        p1 = (int(pts[1, 0]), int(pts[1, 1]))
        base = np.asarray(colour, dtype=np.float64)
        # A darker rim and a lighter core read as a rounded tube.
        rim, core_colour = tuple(base * 0.6 * self.gain), tuple(base * self.gain)
        cv2.line(self.rgb, p0, p1, rim, width, self.line_type, _SUBPIXEL_SHIFT)
        core = max(1, int(width * 0.55))
        cv2.line(self.rgb, p0, p1, core_colour, core, self.line_type, _SUBPIXEL_SHIFT)
        if self.ids is not None:
            cv2.line(self.ids, p0, p1, int(oid), width, cv2.LINE_8, _SUBPIXEL_SHIFT)

    def draw_texture(
        self, texture: npt.NDArray[np.uint8], corners_world: Array, normal_world: Array
    ) -> None:
        """Maps a square texture onto a world quad (TL, TR, BR, BL), visible side only."""
        if np.dot(normal_world, corners_world[0] - self.camera.pose.position) >= 0:
            return
        pix, depth = self.camera.project(corners_world)
        if np.any(depth < NEAR_PLANE_M):
            return
        h, w = self.rgb.shape[:2]
        x0 = int(np.clip(np.floor(pix[:, 0].min()), 0, w))
        x1 = int(np.clip(np.ceil(pix[:, 0].max()) + 1, 0, w))
        y0 = int(np.clip(np.floor(pix[:, 1].min()), 0, h))
        y1 = int(np.clip(np.ceil(pix[:, 1].max()) + 1, 0, h))
        if x1 - x0 < 2 or y1 - y0 < 2:
            return
        n = texture.shape[0]
        src = np.array([[-0.5, -0.5], [n - 0.5, -0.5], [n - 0.5, n - 0.5], [-0.5, n - 0.5]])
        dst = pix - np.array([x0, y0])
        homography = cv2.getPerspectiveTransform(src.astype(np.float32), dst.astype(np.float32))
        shade = float(self.shade(normal_world))
        shaded = np.clip(texture.astype(np.float32) * shade, 0, 255).astype(np.uint8)
        roi = self.rgb[y0:y1, x0:x1]
        cv2.warpPerspective(
            shaded,
            homography,
            (x1 - x0, y1 - y0),
            dst=roi,
            flags=cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_TRANSPARENT,
        )


class PolicyResize(Protocol):
    """The geometry of a policy's image transform (``grounding.PolicyImageTransform`` has it)."""

    @property
    def source_width(self) -> int: ...
    @property
    def source_height(self) -> int: ...
    @property
    def width(self) -> int: ...
    @property
    def height(self) -> int: ...
    @property
    def resized_size(self) -> tuple[int, int]: ...
    @property
    def offset(self) -> tuple[int, int]: ...
    @property
    def region(self) -> tuple[int, int, int, int]: ...


def render_policy_view(
    renderer: Renderer,
    world: WorldState,
    camera: Camera,
    resize: PolicyResize,
    *,
    with_ids: bool = False,
) -> Frame:
    """The policy's downscaled copy of a camera, rendered directly at the resized size (the
    intrinsics shifted to the transform's region, then scaled) and padded or cropped like the
    policy's transform: the same geometry as transforming the full-resolution frame, at a
    fraction of the cost. The returned frame's camera is the scaled one (before padding)."""
    k = camera.intrinsics
    if (k.width, k.height) != (resize.source_width, resize.source_height):
        raise ValueError("the transform is for another camera resolution")
    rw, rh = resize.resized_size
    region = camera.cropped(*resize.region)
    small = renderer.render(world, region.with_resolution(rw, rh), with_ids=with_ids)
    ox, oy = resize.offset
    x0, y0 = max(ox, 0), max(oy, 0)
    x1, y1 = min(ox + rw, resize.width), min(oy + rh, resize.height)
    rgb = np.zeros((resize.height, resize.width, 3), dtype=np.uint8)
    rgb[y0:y1, x0:x1] = small.rgb[y0 - oy : y1 - oy, x0 - ox : x1 - ox]
    ids = None
    if small.ids is not None:
        ids = np.zeros((resize.height, resize.width), dtype=np.uint8)
        ids[y0:y1, x0:x1] = small.ids[y0 - oy : y1 - oy, x0 - ox : x1 - ox]
    return Frame(rgb, small.camera, ids, small.names)
