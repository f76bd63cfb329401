"""The offline grounding backend: HSV colour classes for descriptors, tag reading for order
numbers, masks from segmentation. Numpy and OpenCV only, no weights.

Colour classes are hue/saturation/value boxes (OpenCV units: H 0-180, S and V 0-255). Red wraps
around hue 0, so it is two boxes. Stickers are removed from the colour masks first (their white
paper and black ink would otherwise read as small "plastic" and "black" blobs). A class mask is
split into connected components; fragments of one object cut apart by an occluder (the arm) are
joined when what lies between them is not background. Two or more object-sized components of
the asked class make the result ``Ambiguous``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np
import numpy.typing as npt

from cueflow_rt.grounding.digits import TagReading, TagScan, scan_tags
from cueflow_rt.grounding.instruction import TargetSpec
from cueflow_rt.grounding.types import (
    Ambiguous,
    BoolMask,
    Grounded,
    GroundingResult,
    NotFound,
    RgbImage,
    TargetMask,
)

HsvBox = tuple[tuple[int, int, int], tuple[int, int, int]]

DEFAULT_COLOUR_CLASSES: dict[str, tuple[HsvBox, ...]] = {
    "black": (((0, 0, 0), (180, 255, 50)),),
    "plastic": (((0, 0, 138), (180, 32, 255)),),
    "red": (((0, 110, 60), (5, 255, 255)), ((168, 110, 60), (180, 255, 255))),
    "brown": (((7, 100, 35), (22, 255, 175)),),
}

# Plain colour words that are not one of the bags' descriptors ("the green bag", "the yellow
# one"): hue bands of the usual colour names (OpenCV hue = degrees / 2), with saturation and value
# floors that keep out the grey arm, the beige table and the olive wall. Where two names share a
# hue they differ in saturation or value: orange is brown's saturated, bright sibling (S >= 205
# against brown's ~176); navy is dark blue, maroon dark red (V <= 118: a face of a bright colour
# turned from the light stays above that under the default light, not under a very dim one);
# pink is red's pale, bright sibling. "white" is the same box as the plastic bag's class. Grey has
# no box: from colour alone it is the arm.
FREE_COLOUR_CLASSES: dict[str, tuple[HsvBox, ...]] = {
    "white": (((0, 0, 138), (180, 32, 255)),),
    "orange": (((8, 205, 90), (22, 255, 255)),),
    "yellow": (((22, 120, 90), (34, 255, 255)),),
    "green": (((35, 100, 45), (80, 255, 255)),),
    "teal": (((80, 100, 45), (100, 255, 255)),),
    "blue": (((100, 80, 45), (128, 255, 255)),),
    "navy": (((105, 140, 30), (130, 255, 118)),),
    "purple": (((128, 80, 45), (148, 255, 255)),),
    "magenta": (((148, 150, 60), (165, 255, 255)),),
    "pink": (((155, 60, 140), (180, 165, 255)), ((0, 60, 140), (4, 165, 255))),
    "maroon": (((165, 170, 30), (180, 255, 118)), ((0, 170, 30), (4, 255, 118))),
}

# Fixtures of the scene that a free colour word must never ground to: the sim's drop-off crate is
# dark green (hue 69, S ~168, V <= 135), inside "green". A deployment lists its own.
DEFAULT_FIXTURES: dict[str, tuple[HsvBox, ...]] = {
    "drop-off crate": (((64, 140, 40), (74, 200, 150)),),
}


@dataclass(frozen=True)
class OfflineConfig:
    colour_classes: dict[str, tuple[HsvBox, ...]] = field(
        default_factory=lambda: dict(DEFAULT_COLOUR_CLASSES)
    )
    free_colour_classes: dict[str, tuple[HsvBox, ...]] = field(
        default_factory=lambda: dict(FREE_COLOUR_CLASSES)
    )
    fixtures: dict[str, tuple[HsvBox, ...]] = field(default_factory=lambda: dict(DEFAULT_FIXTURES))
    # Smallest object, as a fraction of the image area (a bag a quarter hidden by the arm at
    # the far edge of the workspace is still above it at 1280x720).
    min_area_fraction: float = 0.0004
    # A second component at least this fraction of the largest one's area is another object.
    ambiguity_ratio: float = 0.35
    # Fragments are one object when less than this fraction of the gap between them is background.
    merge_background_fraction: float = 0.3
    # A reading must beat every template of every other digit by a margin. Glyphs read without
    # the sticker's outline (partly hidden stickers) are less reliable and must clear more.
    min_tag_score: float = 0.55
    min_tag_margin: float = 0.03
    min_bare_tag_score: float = 0.75
    min_bare_tag_margin: float = 0.05
    # Tag -> bag: how far a bag pixel's chromaticity may be from the sticker's surroundings, and
    # by what factor its brightness may differ (the bag's faces are lit differently).
    bag_chromaticity_tolerance: float = 0.04
    bag_brightness_ratio: float = 1.8


class OfflineBackend:
    """Colour and tag grounding from pixels alone."""

    name = "offline"
    is_oracle = False

    def __init__(self, config: OfflineConfig | None = None) -> None:
        self.config = config or OfflineConfig()

    def ground(self, image: RgbImage, target: TargetSpec) -> GroundingResult:
        if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
            raise ValueError("expected an RGB uint8 image (H, W, 3)")
        cfg = self.config
        scan = scan_tags(image)
        tags = [
            t
            for t in scan.readings
            if (t.rectified and t.score >= cfg.min_tag_score and t.margin >= cfg.min_tag_margin)
            or (t.score >= cfg.min_bare_tag_score and t.margin >= cfg.min_bare_tag_margin)
        ]
        if target.tag_value is not None:
            return self._ground_tag(image, tags, target.tag_value, scan)
        assert target.descriptor is not None
        return self._ground_colour(image, tags, target.descriptor)

    # -- descriptors ----------------------------------------------------------------------------

    def _ground_colour(
        self, image: RgbImage, tags: list[TagReading], descriptor: str
    ) -> GroundingResult:
        cfg = self.config
        boxes = cfg.colour_classes.get(descriptor)
        free = boxes is None
        if boxes is None:
            boxes = cfg.free_colour_classes.get(descriptor)
        if boxes is None:
            known = ", ".join(sorted({*cfg.colour_classes, *cfg.free_colour_classes}))
            return NotFound(f"no colour model for {descriptor!r} (known: {known})", self.name)
        hsv = np.asarray(cv2.cvtColor(image, cv2.COLOR_RGB2HSV), dtype=np.uint8)
        mask = _in_boxes(hsv, boxes)
        if free:
            # A plain colour word names an object, never the scene's fixtures.
            for fixture in cfg.fixtures.values():
                mask[_in_boxes(hsv, fixture) > 0] = 0
        for tag in tags:
            grown = cv2.dilate(tag.mask.astype(np.uint8), np.ones((5, 5), np.uint8))
            mask[grown > 0] = 0
        mask = np.asarray(cv2.morphologyEx(mask, cv2.MORPH_OPEN, np.ones((3, 3), np.uint8)))
        components = self._components(mask, image)
        if not components:
            return NotFound(f"nothing {descriptor} in view", self.name)
        components.sort(key=lambda m: -int(m.sum()))
        areas = [int(m.sum()) for m in components]
        total = float(sum(areas))
        # Score: the candidate's share of all the class's pixels in view (1.0 when alone).
        candidates = [
            TargetMask.from_mask(m, a / total, descriptor)
            for m, a in zip(components, areas, strict=True)
        ]
        rivals = [c for c in candidates[1:] if c.area >= self.config.ambiguity_ratio * areas[0]]
        if rivals:
            return Ambiguous(
                (candidates[0], *rivals),
                f"{len(rivals) + 1} {descriptor} objects of similar size",
                self.name,
            )
        return Grounded(candidates[0], tuple(candidates[1:]), self.name)

    def _components(self, mask: npt.NDArray[np.uint8], image: RgbImage) -> list[BoolMask]:
        h, w = mask.shape
        min_area = self.config.min_area_fraction * h * w
        n, labels, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
        # Keep fragments down to a quarter of the object size: they may join a bigger piece.
        pieces = [i for i in range(1, n) if stats[i, cv2.CC_STAT_AREA] >= min_area / 4]
        pieces.sort(key=lambda i: -int(stats[i, cv2.CC_STAT_AREA]))
        masks = [labels == i for i in pieces]
        background = _background_like(image) if len(masks) > 1 else None
        merged: list[BoolMask] = []
        for m in masks:
            for j, big in enumerate(merged):
                if background is not None and self._same_object(big, m, background):
                    merged[j] = big | m
                    break
            else:
                merged.append(m)
        return [m for m in merged if m.sum() >= min_area]

    def _same_object(self, a: BoolMask, b: BoolMask, background: BoolMask) -> bool:
        union = (a | b).astype(np.uint8)
        points = cv2.findNonZero(union)
        hull = cv2.convexHull(points)
        region = np.zeros_like(union)
        cv2.fillConvexPoly(region, hull, 1)
        gap = (region > 0) & ~(a | b)
        n_gap = int(gap.sum())
        if n_gap == 0:
            return True
        return float(background[gap].mean()) < self.config.merge_background_fraction

    # -- tags -----------------------------------------------------------------------------------

    def _ground_tag(
        self, image: RgbImage, tags: list[TagReading], value: int, scan: TagScan
    ) -> GroundingResult:
        matches = [i for i, t in enumerate(tags) if t.value == value]
        if not matches:
            seen = sorted({t.value for t in tags})
            what = ", ".join(map(str, seen)) if seen else "none"
            # A digit that something cuts is refused, not guessed; it may be the one asked for.
            cut = len(scan.cut_glyphs)
            hidden = f"; {cut} partly hidden digit{'s' if cut > 1 else ''}" if cut else ""
            return NotFound(f"no tag reads {value} (legible tags: {what}{hidden})", self.name, cut)
        bags = self._bags_of_tags(image, tags)
        masks = [TargetMask.from_mask(bags[i], tags[i].score, f"order {value}") for i in matches]
        masks.sort(key=lambda m: -m.score)
        if len(masks) > 1:
            return Ambiguous(tuple(masks), f"{len(masks)} tags read {value}", self.name)
        others = tuple(
            TargetMask.from_mask(bags[i], t.score, f"order {t.value}")
            for i, t in enumerate(tags)
            if t.value != value
        )
        return Grounded(masks[0], others, self.name)

    def _bags_of_tags(self, image: RgbImage, tags: list[TagReading]) -> list[BoolMask]:
        """The bag under each sticker: the pixels of the sticker's surrounding colour, connected
        to the sticker, within a window sized from the sticker (a bag is about two stickers wide
        and high, plus its top and side faces). Touching bags of one colour are split between
        their stickers, so a bag whose own sticker is hidden cannot join a neighbour's beyond
        the window."""
        cfg = self.config
        h, w = image.shape[:2]
        centres, sides = [], []
        for t in tags:
            bx0, by0, bx1, by1 = t.sticker_box
            ys, xs = np.nonzero(t.mask[by0:by1, bx0:bx1])
            centres.append((float(xs.mean()) + bx0, float(ys.mean()) + by0))
            sides.append(float(np.sqrt(len(xs))))
        out = []
        for i, tag in enumerate(tags):
            (tx, ty), side = centres[i], sides[i]
            x0, x1 = max(int(tx - 2.3 * side), 0), min(int(tx + 2.3 * side) + 1, w)
            y0, y1 = max(int(ty - 3.1 * side), 0), min(int(ty + 1.4 * side) + 1, h)
            # Chromaticity (r, g) / (r + g + b) does not change with shading, so every lit face
            # of one bag has the same value; brightness is only loosely bounded.
            rgb = image[y0:y1, x0:x1].astype(np.float32) + 1.0
            total = rgb.sum(axis=2)
            chroma = rgb[..., :2] / total[..., None]
            sticker = tag.mask[y0:y1, x0:x1].astype(np.uint8)
            k = max(3, int(side * 0.25) | 1)
            inner = cv2.dilate(sticker, np.ones((3, 3), np.uint8))
            seed = cv2.dilate(sticker, np.ones((k, k), np.uint8)) > 0
            ring = seed & (inner == 0)
            ref, ref_total = _surrounding_colour(chroma, total, ring, (tx - x0, ty - y0), cfg)
            d = chroma - ref
            bag_like = (
                (d[..., 0] ** 2 + d[..., 1] ** 2 < cfg.bag_chromaticity_tolerance**2)
                & (total > ref_total / cfg.bag_brightness_ratio)
                & (total < ref_total * cfg.bag_brightness_ratio)
            ) | (sticker > 0)
            # Each pixel goes to the nearest sticker, in sticker sides, stretched below the
            # sticker (a bag rises above its sticker more than it extends under it).
            rows, cols = np.mgrid[y0:y1, x0:x1].astype(np.float32)
            best = np.full((y1 - y0, x1 - x0), np.inf, dtype=np.float32)
            mine = np.zeros_like(bag_like)
            for j, ((cx, cy), s) in enumerate(zip(centres, sides, strict=True)):
                dx = (cols - cx) / s
                dy = (rows - cy) / s
                dy = np.where(dy > 0, 2.0 * dy, 0.7 * dy)
                cost = dx * dx + dy * dy
                cost[(np.abs(dx) > 2.2) | (dy > 2.6) | (dy < -2.1)] = np.inf
                closer = cost < best
                best = np.where(closer, cost, best)
                mine = np.where(closer, j == i, mine)
            keep = (bag_like & mine & np.isfinite(best)) | (seed & bag_like)
            _, labels = cv2.connectedComponents(keep.astype(np.uint8), connectivity=4)
            ids = np.unique(labels[seed & keep])
            region = np.asarray(
                cv2.morphologyEx(
                    np.isin(labels, ids[ids > 0]).astype(np.uint8),
                    cv2.MORPH_OPEN,
                    np.ones((3, 3), np.uint8),
                )
            )
            full = np.zeros((h, w), dtype=bool)
            full[y0:y1, x0:x1] = (region > 0) | (sticker > 0)
            out.append(full)
        return out


def _surrounding_colour(
    chroma: npt.NDArray[np.float32],
    total: npt.NDArray[np.float32],
    ring: BoolMask,
    centre: tuple[float, float],
    cfg: OfflineConfig,
) -> tuple[npt.NDArray[np.float32], float]:
    """Chromaticity and brightness of what surrounds a sticker: the bag it is stuck on. An
    occluder (the arm) can fill part of the ring; the bag is what lies around the sticker on the
    most sides. The ring's pixels are split in two by colour; when the two differ, the one that
    covers more of the directions around the sticker is the bag."""
    pixels = chroma[ring]
    bright = total[ring]
    ref = np.median(pixels, axis=0)
    if len(pixels) < 16:
        return np.asarray(ref, dtype=np.float32), float(np.median(bright))
    criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 10, 1e-4)
    _, labels, centres = cv2.kmeans(
        np.ascontiguousarray(pixels, dtype=np.float32), 2, None, criteria, 1, cv2.KMEANS_PP_CENTERS
    )
    if float(np.linalg.norm(centres[0] - centres[1])) < cfg.bag_chromaticity_tolerance:
        return np.asarray(ref, dtype=np.float32), float(np.median(bright))
    ys, xs = np.nonzero(ring)
    angle = np.arctan2(ys - centre[1], xs - centre[0])
    sector = ((angle + np.pi) / (2 * np.pi) * 12).astype(np.int64) % 12
    labels = labels.reshape(-1)
    cover = [len(np.unique(sector[labels == c])) for c in (0, 1)]
    best = int(np.argmax(cover)) if cover[0] != cover[1] else int(np.bincount(labels).argmax())
    mine = labels == best
    return (
        np.asarray(np.median(pixels[mine], axis=0), dtype=np.float32),
        float(np.median(bright[mine])),
    )


def _in_boxes(hsv: npt.NDArray[np.uint8], boxes: tuple[HsvBox, ...]) -> npt.NDArray[np.uint8]:
    mask = np.zeros(hsv.shape[:2], dtype=np.uint8)
    for lo, hi in boxes:
        mask |= np.asarray(cv2.inRange(hsv, lo, hi), dtype=np.uint8)
    return mask


def _background_like(image: RgbImage) -> BoolMask:
    """Pixels close to one of the two most common colours (the table and the wall behind it, in
    any view where the workspace fills the frame)."""
    small = cv2.resize(image, (64, 36), interpolation=cv2.INTER_AREA)
    q = (small // 32).reshape(-1, 3).astype(np.int64)
    keys = q[:, 0] * 64 + q[:, 1] * 8 + q[:, 2]
    counts = np.bincount(keys, minlength=512)
    top = np.argsort(counts)[-2:]
    lab = cv2.cvtColor(image, cv2.COLOR_RGB2LAB).astype(np.float32)
    small_lab = cv2.cvtColor(small, cv2.COLOR_RGB2LAB).reshape(-1, 3).astype(np.float32)
    out = np.zeros(image.shape[:2], dtype=bool)
    for key in top:
        ref = np.median(small_lab[keys == key], axis=0)
        out |= np.linalg.norm(lab - ref, axis=2) < 14.0
    return out
