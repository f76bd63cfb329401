"""``cueflow ground IMAGE "instruction"``: parse, ground with the offline backend, print, and
write the cue overlay as a PNG.

Exit status: 0 grounded; 2 not grounded (the instruction names no single bag, or the image has
none or several matching ones: the printout says which and why); 1 bad arguments or unreadable
image.
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np

from cueflow_rt.grounding.cue import CueConfig, make_cue
from cueflow_rt.grounding.instruction import ParseFailure, parse_instruction
from cueflow_rt.grounding.offline import OfflineBackend
from cueflow_rt.grounding.overlay import draw_overlay
from cueflow_rt.grounding.transform import PolicyImageTransform
from cueflow_rt.grounding.types import Ambiguous, Grounded, GroundingBackend, NotFound


def _size(text: str) -> tuple[int, int]:
    w, _, h = text.lower().partition("x")
    return int(w), int(h)


def _roi(text: str) -> tuple[int, int, int, int]:
    parts = [int(v) for v in text.split(",")]
    if len(parts) != 4:
        raise argparse.ArgumentTypeError(f"--roi {text!r}: expected X,Y,W,H")
    return parts[0], parts[1], parts[2], parts[3]


def _backend(kind: str, vlm: Path | None, sam: Path | None) -> GroundingBackend:
    if kind == "offline":
        return OfflineBackend()
    if vlm is None:
        raise ValueError("--backend vlm needs --vlm DIR (local weights; nothing is downloaded)")
    from cueflow_rt.grounding.vlm import (  # transformers loads only on this path
        BoxSegmenter,
        GrabCutSegmenter,
        Qwen3VlGenerator,
        Sam2Segmenter,
        VlmBackend,
    )

    segmenter: BoxSegmenter = Sam2Segmenter(sam) if sam is not None else GrabCutSegmenter()
    return VlmBackend(Qwen3VlGenerator(vlm), segmenter)


def ground_main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="cueflow ground", description="Ground an instruction in an image (System 2)."
    )
    parser.add_argument("image", type=Path, help="the full-resolution first frame (PNG, JPEG)")
    parser.add_argument("instruction", help='e.g. "give me the bag with order number 2"')
    parser.add_argument("-o", "--output", type=Path, help="overlay PNG (default: IMAGE_cue.png)")
    parser.add_argument("--cue", choices=("gaussian", "binary", "bbox"), default="gaussian")
    parser.add_argument("--sigma", type=float, default=1.0, help="Gaussian sigma in patches")
    parser.add_argument("--policy-size", default="224x224", help="policy image WxH")
    parser.add_argument("--patch", type=int, default=14, help="policy patch size, px")
    parser.add_argument("--mode", choices=("letterbox", "crop", "stretch"), default="letterbox")
    parser.add_argument(
        "--roi",
        type=_roi,
        metavar="X,Y,W,H",
        help="cut this box of the image first (a policy trained on the workspace crop: "
        "sim.workspace.WORKSPACE_ROI is 242,48,672,672)",
    )
    parser.add_argument("--backend", choices=("offline", "vlm"), default="offline")
    parser.add_argument("--vlm", type=Path, help="local Qwen3-VL-class model directory")
    parser.add_argument("--sam", type=Path, help="local SAM 2 directory (default: GrabCut)")
    args = parser.parse_args(argv)

    bgr = cv2.imread(str(args.image), cv2.IMREAD_COLOR)
    if bgr is None:
        print(f"error: cannot read {args.image}")
        return 1
    image = np.ascontiguousarray(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), dtype=np.uint8)
    try:
        width, height = _size(args.policy_size)
        transform = PolicyImageTransform(
            image.shape[1], image.shape[0], width, height, args.patch, args.mode, args.roi
        )
    except ValueError as e:
        print(f"error: {e}")
        return 1

    parsed = parse_instruction(args.instruction)
    print(f"instruction: {args.instruction!r}")
    if isinstance(parsed, ParseFailure):
        print(f"parse: failed ({parsed.kind.value}): {parsed.reason}")
        return 2
    target = parsed.target
    setting = target.setting.value if target.setting else "none"
    print(f"target: descriptor={target.descriptor} tag={target.tag_value} (setting {setting})")
    print(f"command: {parsed.command!r}")
    print(f"generic command: {parsed.generic_command!r}")

    try:
        backend = _backend(args.backend, args.vlm, args.sam)
    except (ImportError, FileNotFoundError, ValueError) as e:
        print(f"error: {e}")
        return 1
    result = backend.ground(image, target)
    cue = None
    match result:
        case Grounded(target=mask):
            cue = make_cue(transform, mask.mask, CueConfig(args.cue, args.sigma))
            row, col = transform.patch_index(mask.centroid)
            x0, y0, x1, y1 = mask.box
            print(f"grounded: {mask.label} score={mask.score:.2f} box=({x0},{y0},{x1},{y1})")
            cx, cy = mask.centroid
            rows, cols = transform.grid_shape
            print(
                f"centroid: ({cx:.1f}, {cy:.1f}) px -> patch (row {row}, col {col}) of {rows}x{cols}"
            )
        case Ambiguous(candidates=candidates, reason=reason):
            print(f"ambiguous: {reason}; boxes: {[c.box for c in candidates]}")
        case NotFound(reason=reason):
            print(f"not found: {reason}")

    output = args.output or args.image.with_name(args.image.stem + "_cue.png")
    overlay = draw_overlay(image, result, transform, cue, title=args.instruction)
    if not cv2.imwrite(str(output), cv2.cvtColor(overlay, cv2.COLOR_RGB2BGR)):
        print(f"error: cannot write {output}")
        return 1
    print(f"overlay: {output}")
    return 0 if isinstance(result, Grounded) else 2


if __name__ == "__main__":
    raise SystemExit(ground_main())
