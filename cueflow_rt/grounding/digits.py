"""Finding order-number tags and reading them, from pixels only.

A tag is dark ink printed on a bright, unsaturated sticker. We look for the ink, not the
sticker's outline, so a sticker partly hidden by the arm or another bag still reads as long as its
digits are whole: an ink blob counts as a glyph only when a ring around it (two pixels out,
past the anti-aliased edge) is all paper. A digit cut by an occluder touches the occluder and is
refused instead of being guessed.

Each glyph is cropped to its box, scaled onto a fixed canvas keeping its aspect, and compared by
normalized correlation with templates of the digits 0-9 printed in every OpenCV Hershey font at
several weights, each also squashed vertically and sheared (the sticker is seen from above and
at an angle). Reading all ten digits, not only the 1-3 the scenes use, keeps the recognizer
honest: a smudge that looks a bit like a "2" must beat nine other explanations. Glyphs on the same
sticker are read left to right as one number.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np
import numpy.typing as npt

from cueflow_rt.grounding.types import BoolMask, RgbImage

_CANVAS = 28  # template side, px
_FONTS = (
    cv2.FONT_HERSHEY_SIMPLEX,
    cv2.FONT_HERSHEY_PLAIN,
    cv2.FONT_HERSHEY_DUPLEX,
    cv2.FONT_HERSHEY_COMPLEX,
    cv2.FONT_HERSHEY_TRIPLEX,
    cv2.FONT_HERSHEY_COMPLEX_SMALL,
)
_WEIGHTS = (2, 4, 6)
_SQUASH = (1.0, 0.8, 0.6)  # vertical scale: a vertical sticker seen from above
_SHEAR = (-0.25, 0.0, 0.25)  # horizontal shear: the same sticker seen from the side

# Paper: unsaturated and at least moderately bright, so a sticker on a face turned from the light
# (or under a dim lamp) still counts; ink is far darker than any paper.
PAPER_HSV = ((0, 0, 100), (180, 45, 255))
INK_MAX_VALUE = 90
# A glyph whose surrounding ring is up to this fraction not-paper (an occluder touching one
# corner) is still read, with the bare-glyph thresholds; beyond it the glyph counts as cut.
TOUCH_MAX_RING_FRACTION = 0.12


@dataclass(frozen=True, eq=False)
class TagReading:
    mask: BoolMask  # the sticker's visible pixels (paper and ink)
    sticker_box: tuple[int, int, int, int]  # the mask's box (x0, y0, x1, y1), exclusive ends
    box: tuple[int, int, int, int]  # the glyphs' box (x0, y0, x1, y1), exclusive ends
    value: int
    score: float  # the weakest glyph's correlation with its best template, in [-1, 1]
    margin: float  # the weakest glyph's lead over the best template of any other digit
    rectified: bool  # read through the sticker's whole outline (else from the bare glyphs)


def _normalize_glyph(ink: npt.NDArray[np.uint8]) -> npt.NDArray[np.float32] | None:
    """Binary ink image -> unit-norm, zero-mean canvas with the glyph's box scaled to fit."""
    ys, xs = np.nonzero(ink)
    if len(xs) < 4:
        return None
    crop = ink[ys.min() : ys.max() + 1, xs.min() : xs.max() + 1].astype(np.float32)
    h, w = crop.shape
    inner = _CANVAS - 4
    s = inner / max(h, w)
    nh, nw = max(1, round(h * s)), max(1, round(w * s))
    glyph = cv2.resize(crop, (nw, nh), interpolation=cv2.INTER_AREA)
    canvas = np.zeros((_CANVAS, _CANVAS), dtype=np.float32)
    y0, x0 = (_CANVAS - nh) // 2, (_CANVAS - nw) // 2
    canvas[y0 : y0 + nh, x0 : x0 + nw] = glyph
    v = canvas.reshape(-1) - canvas.mean()
    return np.asarray((v / (np.linalg.norm(v) + 1e-9)).reshape(_CANVAS, _CANVAS), dtype=np.float32)


@lru_cache(maxsize=1)
def _templates() -> tuple[npt.NDArray[np.float32], npt.NDArray[np.int64]]:
    glyphs, labels = [], []
    for digit in range(10):
        for font in _FONTS:
            for weight in _WEIGHTS:
                img = np.zeros((128, 128), dtype=np.uint8)
                cv2.putText(img, str(digit), (40, 92), font, 2.2, 255, weight, cv2.LINE_AA)
                for squash in _SQUASH:
                    for shear in _SHEAR:
                        warp = np.array(
                            [[1.0, shear, -shear * 64], [0.0, squash, 64 * (1 - squash)]]
                        )
                        warped = cv2.warpAffine(img, warp, (128, 128), flags=cv2.INTER_LINEAR)
                        g = _normalize_glyph((warped > 127).astype(np.uint8))
                        if g is not None:
                            glyphs.append(g.reshape(-1))
                            labels.append(digit)
    return np.stack(glyphs).astype(np.float32), np.asarray(labels)


def read_glyph(ink: npt.NDArray[np.uint8]) -> tuple[int, float, float]:
    """(digit, score, margin) of one binary glyph image; digit -1 when there is no glyph."""
    glyph = _normalize_glyph(ink)
    if glyph is None:
        return -1, -1.0, 0.0
    templates, labels = _templates()
    scores = templates @ glyph.reshape(-1)
    best = np.full(10, -1.0)
    np.maximum.at(best, labels, scores)
    digit = int(np.argmax(best))
    return digit, float(best[digit]), float(best[digit] - np.delete(best, digit).max())


def _order_corners(quad: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    """TL, TR, BR, BL for an upright-ish quad (the camera is never upside down)."""
    s = quad.sum(axis=1)
    d = quad[:, 0] - quad[:, 1]
    return np.array(
        [quad[np.argmin(s)], quad[np.argmax(d)], quad[np.argmax(s)], quad[np.argmin(d)]]
    )


def _sticker_corners(filled: npt.NDArray[np.uint8]) -> npt.NDArray[np.float64] | None:
    """The four corners of a whole sticker, or None when its outline is not a plausible square
    seen in perspective (cut by an occluder, merged with another white thing)."""
    contours, _ = cv2.findContours(filled, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    if not contours:
        return None
    contour = max(contours, key=cv2.contourArea)
    hull = cv2.convexHull(contour)
    quad = cv2.approxPolyDP(hull, 0.08 * cv2.arcLength(hull, True), True)
    if len(quad) != 4 or cv2.contourArea(quad) < 0.85 * cv2.contourArea(contour):
        return None
    corners = _order_corners(quad.reshape(4, 2).astype(np.float64))
    sides = np.linalg.norm(corners - np.roll(corners, 1, axis=0), axis=1)
    across, down = (sides[1] + sides[3]) / 2, (sides[0] + sides[2]) / 2
    if sides.min() < 6 or not 1 / 1.8 <= across / down <= 1.8:
        return None
    return corners


def _read_rectified(
    image: RgbImage, corners: npt.NDArray[np.float64]
) -> list[tuple[int, float, float]] | None:
    """Digits of a whole sticker, read after undoing its perspective."""
    n = 48
    dst = np.array([[0, 0], [n - 1, 0], [n - 1, n - 1], [0, n - 1]], dtype=np.float32)
    homography = cv2.getPerspectiveTransform(corners.astype(np.float32), dst)
    grey = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
    tag = cv2.warpPerspective(grey, homography, (n, n), flags=cv2.INTER_LINEAR)
    m = n // 10  # skip the sticker's edge, where the bag's colour bleeds in
    inner = np.ascontiguousarray(tag[m : n - m, m : n - m])
    if float(inner.min()) > 0.5 * float(np.percentile(inner, 90)):
        return None
    _, ink = cv2.threshold(inner, 0, 1, cv2.THRESH_BINARY_INV + cv2.THRESH_OTSU)
    count, labels, stats, _ = cv2.connectedComponentsWithStats(ink, connectivity=8)
    glyphs = []
    for i in sorted(range(1, count), key=lambda i: int(stats[i, cv2.CC_STAT_LEFT])):
        x, y, bw, bh, area = (int(v) for v in stats[i])
        if bh < 6 or area < 6:
            continue  # speckle
        if x == 0 or y == 0 or x + bw == ink.shape[1] or y + bh == ink.shape[0]:
            return None  # ink runs off the sticker
        glyphs.append(read_glyph((labels == i).astype(np.uint8)))
    return glyphs or None


def _numbers(glyphs: list[_Glyph]) -> list[list[_Glyph]]:
    """Glyphs on one paper component, left to right, grouped into numbers: digits of one number
    sit side by side (gap under one glyph height, rows overlapping). Two stickers can share a
    paper component (a light-grey occluder touching both): their digits are far apart."""
    out: list[list[_Glyph]] = []
    for g in sorted(glyphs, key=lambda g: g[3][0]):
        x, y, _, gh = g[3]
        if out:
            px, py, pw, ph = out[-1][-1][3]
            gap = x - (px + pw)
            rows_overlap = min(y + gh, py + ph) - max(y, py) > 0.5 * min(gh, ph)
            if gap < max(gh, ph) and rows_overlap:
                out[-1].append(g)
                continue
        out.append([g])
    return out


def _overlaps(a: tuple[int, int, int, int], b: tuple[int, int, int, int]) -> bool:
    return a[0] < b[2] and b[0] < a[2] and a[1] < b[3] and b[1] < a[3]


def _similar_glyphs(stats: npt.NDArray[np.int32], i: int) -> npt.NDArray[np.int64]:
    """Ink components that could be another digit next to component ``i``."""
    h, area = int(stats[i, cv2.CC_STAT_HEIGHT]), int(stats[i, cv2.CC_STAT_AREA])
    ok = (stats[:, cv2.CC_STAT_HEIGHT] <= 1.5 * h) & (stats[:, cv2.CC_STAT_AREA] <= 3 * area)
    ok[0] = False  # label 0 is "not ink"
    return np.flatnonzero(ok)


# digit, score, margin, box (x, y, w, h), touched by an occluder
_Glyph = tuple[int, float, float, tuple[int, int, int, int], bool]


@dataclass(frozen=True, eq=False)
class TagScan:
    readings: list[TagReading]
    # Boxes (x0, y0, x1, y1) of ink blobs on paper that were refused because something other
    # than paper touches them: digits an occluder cuts. The number asked for may be one of them.
    cut_glyphs: list[tuple[int, int, int, int]]


def find_tags(image: RgbImage, min_glyph_height_px: int = 6) -> list[TagReading]:
    """Every sticker with whole, readable ink in the image."""
    return scan_tags(image, min_glyph_height_px).readings


def scan_tags(image: RgbImage, min_glyph_height_px: int = 6) -> TagScan:
    """Every sticker with whole, readable ink in the image, and the cut glyphs that were refused."""
    hsv = cv2.cvtColor(image, cv2.COLOR_RGB2HSV)
    paper = cv2.inRange(hsv, PAPER_HSV[0], PAPER_HSV[1])
    ink = (hsv[..., 2] < INK_MAX_VALUE).astype(np.uint8)
    _, paper_labels, paper_stats, _ = cv2.connectedComponentsWithStats(paper, connectivity=8)
    h, w = ink.shape
    glyphs_by_sticker: dict[int, list[_Glyph]] = {}
    cut: list[tuple[int, int, int, int]] = []

    def consider(labels: npt.NDArray[np.int32], stats: npt.NDArray[np.int32], i: int) -> bool:
        """Read blob ``i`` as a glyph; True when it was read (else it may be split below)."""
        x, y, bw, bh, area = (int(v) for v in stats[i])
        if bh < min_glyph_height_px or area < 6 or bw > 3 * bh:
            return False
        x0, y0 = max(x - 3, 0), max(y - 3, 0)
        x1, y1 = min(x + bw + 3, w), min(y + bh + 3, h)
        blob = (labels[y0:y1, x0:x1] == i).astype(np.uint8)
        near = cv2.dilate(blob, np.ones((3, 3), np.uint8))
        far = cv2.dilate(blob, np.ones((5, 5), np.uint8))
        ring = (far > 0) & (near == 0)
        if not ring.any() or x0 == 0 or y0 == 0 or x1 == w or y1 == h:
            return False
        ring_labels = paper_labels[y0:y1, x0:x1][ring]
        if not np.any(ring_labels):
            return False
        # Ring pixels may be paper, or ink of a neighbouring glyph of similar size ("12");
        # anything else (the arm, a bag, the table) means the glyph is cut or not on a sticker.
        neighbours = labels[y0:y1, x0:x1][ring]
        foreign = (ring_labels == 0) & ~np.isin(neighbours, _similar_glyphs(stats, i))
        # Paper around a glyph is one evenly lit surface; a grey occluder next to white paper
        # (the arm passes the paper test when the light is dim) is much darker than it.
        ring_v = hsv[y0:y1, x0:x1, 2][ring].astype(np.float32)
        paper_v = ring_v[ring_labels > 0]
        dim = (ring_labels > 0) & (ring_v < 0.75 * float(np.percentile(paper_v, 90)))
        bad = float(np.mean(foreign | dim))
        on_paper = int(np.bincount(ring_labels[ring_labels > 0]).argmax())
        if area > 0.5 * paper_stats[on_paper, cv2.CC_STAT_AREA]:
            return False  # a dark object in front of something white, not ink on a sticker
        if bad > TOUCH_MAX_RING_FRACTION:
            # Mostly paper around it, and no bigger than a glyph on that paper: a cut digit.
            if np.mean(ring_labels > 0) >= 0.5 and bh <= paper_stats[on_paper, cv2.CC_STAT_HEIGHT]:
                cut.append((x, y, x + bw, y + bh))
            return False
        digit, score, margin = read_glyph(blob)
        if digit < 0:
            return False
        glyphs_by_sticker.setdefault(on_paper, []).append(
            (digit, score, margin, (x, y, bw, bh), bad > 0)
        )
        return True

    n_ink, raw_labels, raw_stats, _ = cv2.connectedComponentsWithStats(ink, connectivity=8)
    ink_labels: npt.NDArray[np.int32] = np.asarray(raw_labels, dtype=np.int32)
    ink_stats: npt.NDArray[np.int32] = np.asarray(raw_stats, dtype=np.int32)
    read = np.zeros(n_ink, dtype=bool)
    for i in range(1, n_ink):
        read[i] = consider(ink_labels, ink_stats, i)
    # A glyph that an occluder's dark outline touches is one ink blob with the occluder. The
    # glyph still lies in a hole of the paper (closed over the one- or two-pixel contact), the
    # occluder outside it: split such blobs along the paper's holes and read the pieces.
    closed = cv2.morphologyEx(paper, cv2.MORPH_CLOSE, np.ones((3, 3), np.uint8))
    _, outside_labels = cv2.connectedComponents((closed == 0).astype(np.uint8), connectivity=4)
    edge = np.unique(
        np.concatenate(
            [outside_labels[0], outside_labels[-1], outside_labels[:, 0], outside_labels[:, -1]]
        )
    )
    holes = ((closed == 0) & ~np.isin(outside_labels, edge)).astype(np.uint8)
    # The closing also takes thin strokes for paper: give the holes their one pixel back.
    holes = cv2.dilate(holes, np.ones((3, 3), np.uint8))
    merged = ~read[ink_labels] & (ink_labels > 0)
    n_split, raw_split_labels, raw_split, _ = cv2.connectedComponentsWithStats(
        (merged & (holes > 0)).astype(np.uint8), connectivity=8
    )
    split_labels: npt.NDArray[np.int32] = np.asarray(raw_split_labels, dtype=np.int32)
    split_stats: npt.NDArray[np.int32] = np.asarray(raw_split, dtype=np.int32)
    for i in range(1, n_split):
        consider(split_labels, split_stats, i)

    out: list[TagReading] = []
    groups = [
        (sticker, group)
        for sticker, glyphs in glyphs_by_sticker.items()
        for group in _numbers(glyphs)
    ]
    for sticker, glyphs in groups:
        xs = [g[3][0] for g in glyphs] + [g[3][0] + g[3][2] for g in glyphs]
        ys = [g[3][1] for g in glyphs] + [g[3][1] + g[3][3] for g in glyphs]
        # The sticker is the paper around the glyphs -- but only near them: a white bag touching
        # the sticker joins its paper component and must not become part of the tag.
        gh = max(g[3][3] for g in glyphs)
        gx0, gx1 = min(xs), max(xs)
        gy0, gy1 = min(ys), max(ys)
        reach = int(1.0 * gh) + 2
        px, py, pw, ph = (int(v) for v in paper_stats[sticker, :4])
        sx, sy = max(px, gx0 - reach), max(py, gy0 - reach)
        sw, sh = min(px + pw, gx1 + reach) - sx, min(py + ph, gy1 + reach) - sy
        region = paper_labels[sy : sy + sh, sx : sx + sw] == sticker
        # The sticker is one evenly lit sheet: a light-grey occluder joined to its paper (it
        # passes the paper test) is much darker than the sheet and stays out of the tag.
        v = hsv[sy : sy + sh, sx : sx + sw, 2]
        if region.any():
            region &= v >= 0.8 * float(np.percentile(v[region], 90))
        mask = np.zeros((h, w), dtype=np.uint8)
        # The sticker with its ink: fill the holes the glyphs leave in the paper.
        filled = region.astype(np.uint8)
        contours, _ = cv2.findContours(filled, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
        cv2.drawContours(filled, contours, -1, 1, thickness=cv2.FILLED)
        mask[sy : sy + sh, sx : sx + sw] = filled
        readings = [(g[0], g[1], g[2]) for g in glyphs]
        rectified = False
        # A glyph an occluder touches is read as it is, never through a rectification (which
        # would need the whole sticker); the stricter thresholds for bare glyphs apply.
        corners = None if any(g[4] for g in glyphs) else _sticker_corners(filled)
        if corners is not None:
            better = _read_rectified(image, corners + np.array([sx, sy]))
            if better is not None and len(better) == len(glyphs):
                readings, rectified = better, True
        value = int("".join(str(r[0]) for r in readings))
        out.append(
            TagReading(
                mask.astype(bool),
                (sx, sy, sx + sw, sy + sh),
                (min(xs), min(ys), max(xs), max(ys)),
                value,
                min(r[1] for r in readings),
                min(r[2] for r in readings),
                rectified,
            )
        )
    unique_cut = [b for k, b in enumerate(cut) if not any(_overlaps(b, c) for c in cut[:k])]
    return TagScan(out, unique_cut)
