"""The VLM + segmenter backend for real deployments: a vision-language model proposes boxes for
the target (Qwen3-VL class, through transformers), a segmenter turns the box into a mask (SAM 2
class). Both load local weights the user points to and never download
(``local_files_only=True``); transformers is imported only when a loader is built.

The pieces behind small protocols:

- ``TextGenerator.generate(image, prompt) -> str``: the model's raw reply;
- ``parse_boxes``: the decode path, reply text -> boxes in the original image's pixels, for the
  coordinate conventions of the Qwen-VL family (Qwen3-VL: 0-1000 relative to the image sent;
  Qwen2.5-VL: absolute pixels of the processor's resized input; plain absolute pixels);
- ``BoxSegmenter.segment(image, box) -> (mask, score)``: ``GrabCutSegmenter`` (OpenCV, no
  weights) or ``Sam2Segmenter`` (transformers' SAM 2 port, local weights).

``VlmBackend`` asks for every instance of the target, merges duplicate boxes, and returns
``NotFound`` for none, ``Ambiguous`` for several, ``Grounded`` for one.
"""

from __future__ import annotations

import importlib
import json
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, Protocol

import cv2
import numpy as np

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

Box = tuple[float, float, float, float]
Convention = Literal["relative_1000", "absolute_resized", "absolute"]


class TextGenerator(Protocol):
    """A vision-language model: the raw reply to one image and prompt. A generator may also
    carry ``convention`` (how its boxes are written) and ``last_input_size`` (the (W', H') its
    processor fed the model for the latest image), which ``VlmBackend`` reads when present."""

    def generate(self, image: RgbImage, prompt: str) -> str: ...


class BoxSegmenter(Protocol):
    def segment(self, image: RgbImage, box: Box) -> tuple[BoolMask, float]: ...


@dataclass(frozen=True)
class ParsedBox:
    box: Box  # x0, y0, x1, y1 in the original image's pixels
    label: str


def grounding_prompt(target: TargetSpec) -> str:
    """The box request, in the form of the Qwen3-VL grounding cookbook."""
    return (
        f'Locate every instance of "{target.phrase()}" in the image. '
        'Report bbox coordinates in JSON format: [{"bbox_2d": [x1, y1, x2, y2], "label": "..."}].'
    )


_FENCE = re.compile(r"```(?:json)?\s*(.*?)(?:```|$)", re.DOTALL)
_BOX_FIELD = re.compile(
    r'"(?:bbox_2d|bbox|box)"\s*:\s*\[\s*([-\d.eE+]+)\s*,\s*([-\d.eE+]+)\s*,'
    r"\s*([-\d.eE+]+)\s*,\s*([-\d.eE+]+)\s*\]"
)


def _items(text: str) -> list[tuple[list[float], str]]:
    fenced = _FENCE.search(text)
    body = fenced.group(1) if fenced else text
    try:
        data: Any = json.loads(body)
    except json.JSONDecodeError:
        # A reply cut at max_new_tokens: keep every complete box field.
        return [([float(v) for v in m.groups()], "") for m in _BOX_FIELD.finditer(body)]
    if isinstance(data, dict):
        data = [data]
    out: list[tuple[list[float], str]] = []
    if not isinstance(data, list):
        return out
    for item in data:
        if not isinstance(item, dict):
            continue
        raw = item.get("bbox_2d", item.get("bbox", item.get("box")))
        if isinstance(raw, list) and len(raw) == 4 and all(isinstance(v, int | float) for v in raw):
            out.append(([float(v) for v in raw], str(item.get("label", ""))))
    return out


def parse_boxes(
    text: str,
    image_size: tuple[int, int],
    convention: Convention = "relative_1000",
    resized_size: tuple[int, int] | None = None,
    min_side_px: float = 2.0,
) -> list[ParsedBox]:
    """Boxes of a Qwen-VL style reply in original-image pixels (``image_size`` = (W, H)).

    ``absolute_resized`` needs ``resized_size``, the (W', H') the processor fed the model
    (``image_grid_thw`` times the patch size). Swapped corners are put in order, boxes are clipped
    to the image, and boxes thinner than ``min_side_px`` are dropped.
    """
    w, h = image_size
    if convention == "relative_1000":
        sx, sy = w / 1000.0, h / 1000.0
    elif convention == "absolute_resized":
        if resized_size is None:
            raise ValueError("absolute_resized boxes need the processor's resized size")
        sx, sy = w / resized_size[0], h / resized_size[1]
    else:
        sx, sy = 1.0, 1.0
    out: list[ParsedBox] = []
    for (x0, y0, x1, y1), label in _items(text):
        x0, x1 = sorted((x0 * sx, x1 * sx))
        y0, y1 = sorted((y0 * sy, y1 * sy))
        x0, x1 = float(np.clip(x0, 0, w)), float(np.clip(x1, 0, w))
        y0, y1 = float(np.clip(y0, 0, h)), float(np.clip(y1, 0, h))
        if x1 - x0 >= min_side_px and y1 - y0 >= min_side_px:
            out.append(ParsedBox((x0, y0, x1, y1), label))
    return out


def box_iou(a: Box, b: Box) -> float:
    ix = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    iy = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    inter = ix * iy
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return inter / union if union > 0 else 0.0


class GrabCutSegmenter:
    """Box -> mask with OpenCV's GrabCut (no weights). The score is the mask's share of the box,
    a plausibility check rather than a calibrated IoU."""

    def __init__(self, iterations: int = 4) -> None:
        self.iterations = iterations

    def segment(self, image: RgbImage, box: Box) -> tuple[BoolMask, float]:
        h, w = image.shape[:2]
        x0, y0 = int(np.floor(box[0])), int(np.floor(box[1]))
        x1, y1 = int(np.ceil(box[2])), int(np.ceil(box[3]))
        # GrabCut needs background around the box, not the whole frame: work on a margin of half
        # the box on each side (much faster on a 1280x720 frame).
        mx, my = max(8, (x1 - x0) // 2), max(8, (y1 - y0) // 2)
        rx0, ry0 = max(0, x0 - mx), max(0, y0 - my)
        rx1, ry1 = min(w, x1 + mx), min(h, y1 + my)
        roi = np.ascontiguousarray(image[ry0:ry1, rx0:rx1])
        rect = (x0 - rx0, y0 - ry0, max(1, x1 - x0), max(1, y1 - y0))
        labels = np.zeros(roi.shape[:2], dtype=np.uint8)
        bgd = np.zeros((1, 65), dtype=np.float64)
        fgd = np.zeros((1, 65), dtype=np.float64)
        cv2.grabCut(
            cv2.cvtColor(roi, cv2.COLOR_RGB2BGR),
            labels,
            rect,
            bgd,
            fgd,
            self.iterations,
            cv2.GC_INIT_WITH_RECT,
        )
        mask = np.zeros((h, w), dtype=bool)
        mask[ry0:ry1, rx0:rx1] = (labels == cv2.GC_FGD) | (labels == cv2.GC_PR_FGD)
        return mask, float(mask.sum()) / max(1, rect[2] * rect[3])


class VlmBackend:
    name = "vlm"
    is_oracle = False

    def __init__(
        self,
        generator: TextGenerator,
        segmenter: BoxSegmenter,
        convention: Convention | None = None,
        duplicate_iou: float = 0.7,
    ) -> None:
        """``convention`` defaults to the generator's own (``Qwen3VlGenerator`` knows it from the
        model's config), else Qwen3-VL's 0-1000 relative boxes."""
        self.generator = generator
        self.segmenter = segmenter
        own = getattr(generator, "convention", None)
        self.convention: Convention = convention or own or "relative_1000"
        self.duplicate_iou = duplicate_iou

    def ground(self, image: RgbImage, target: TargetSpec) -> GroundingResult:
        reply = self.generator.generate(image, grounding_prompt(target))
        h, w = image.shape[:2]
        resized = getattr(self.generator, "last_input_size", None)
        if self.convention == "absolute_resized" and resized is None:
            return NotFound("the generator did not say what size it fed the model", self.name)
        boxes: list[ParsedBox] = []
        for b in parse_boxes(reply, (w, h), self.convention, resized):
            if all(box_iou(b.box, kept.box) < self.duplicate_iou for kept in boxes):
                boxes.append(b)
        if not boxes:
            return NotFound(f"the model found no {target.phrase()}", self.name)
        masks = []
        for b in boxes:
            mask, score = self.segmenter.segment(image, b.box)
            if mask.any():
                masks.append(TargetMask.from_mask(mask, score, b.label or target.phrase()))
        if not masks:
            return NotFound(
                f"the segmenter found no object in the box for {target.phrase()}", self.name
            )
        if len(masks) > 1:
            return Ambiguous(tuple(masks), f"the model found {len(masks)} of them", self.name)
        return Grounded(masks[0], (), self.name)


def _transformers() -> Any:
    try:
        return importlib.import_module("transformers")
    except ImportError as e:  # pragma: no cover - depends on the environment
        raise ImportError("the VLM backend needs `pip install transformers`") from e


# How each Qwen-VL generation writes its boxes (docs/grounding.md, the coordinate table).
MODEL_CONVENTIONS: dict[str, Convention] = {
    "qwen3_vl": "relative_1000",
    "qwen3_vl_moe": "relative_1000",
    "qwen2_5_vl": "absolute_resized",
    "qwen2_vl": "relative_1000",
}


class Qwen3VlGenerator:
    """A Qwen-VL-class model (Qwen3-VL; Qwen2.5-VL and Qwen2-VL load the same way) from a local
    directory, through transformers (imported here). Greedy decoding."""

    def __init__(
        self, model_dir: str | Path, device: str = "cpu", max_new_tokens: int = 256
    ) -> None:
        tf = _transformers()
        path = Path(model_dir)
        if not path.is_dir():
            raise FileNotFoundError(f"no model directory at {path} (weights are never downloaded)")
        self.processor = tf.AutoProcessor.from_pretrained(path, local_files_only=True)
        self.model = tf.AutoModelForImageTextToText.from_pretrained(
            path, local_files_only=True, dtype="auto"
        ).to(device)
        self.model.eval()
        model_type = str(getattr(self.model.config, "model_type", ""))
        if model_type not in MODEL_CONVENTIONS:
            known = ", ".join(MODEL_CONVENTIONS)
            raise ValueError(f"unsupported model type {model_type!r} (known: {known})")
        self.convention: Convention = MODEL_CONVENTIONS[model_type]
        self.device = device
        self.max_new_tokens = max_new_tokens
        self.last_input_size: tuple[int, int] | None = None

    def inputs(self, image: RgbImage, prompt: str) -> Any:
        """The processor's tensors for one image and prompt (chat template, generation prompt
        added); also records the size the image was resized to."""
        pil = importlib.import_module("PIL.Image").fromarray(image)
        messages = [
            {
                "role": "user",
                "content": [{"type": "image", "image": pil}, {"type": "text", "text": prompt}],
            }
        ]
        inputs = self.processor.apply_chat_template(
            messages,
            tokenize=True,
            add_generation_prompt=True,
            return_dict=True,
            return_tensors="pt",
        ).to(self.device)
        _, grid_h, grid_w = (int(v) for v in inputs["image_grid_thw"][0])
        patch = int(self.processor.image_processor.patch_size)
        self.last_input_size = (grid_w * patch, grid_h * patch)
        return inputs

    def decode(self, sequences: Any, prompt_length: int) -> str:
        """The reply text of ``generate``'s output: the prompt's ids stripped, special tokens
        dropped."""
        new_tokens = sequences[:, prompt_length:]
        return str(self.processor.batch_decode(new_tokens, skip_special_tokens=True)[0])

    def generate(self, image: RgbImage, prompt: str) -> str:
        torch = importlib.import_module("torch")
        inputs = self.inputs(image, prompt)
        with torch.no_grad():
            out = self.model.generate(**inputs, max_new_tokens=self.max_new_tokens, do_sample=False)
        return self.decode(out, int(inputs["input_ids"].shape[1]))


class Sam2Segmenter:
    """SAM 2 through transformers' port (``Sam2Model``), from a local directory."""

    def __init__(self, model_dir: str | Path, device: str = "cpu") -> None:
        tf = _transformers()
        path = Path(model_dir)
        if not path.is_dir():
            raise FileNotFoundError(f"no model directory at {path} (weights are never downloaded)")
        self.processor = tf.Sam2Processor.from_pretrained(path, local_files_only=True)
        self.model = tf.Sam2Model.from_pretrained(path, local_files_only=True).to(device)
        self.device = device

    def segment(self, image: RgbImage, box: Box) -> tuple[BoolMask, float]:
        torch = importlib.import_module("torch")
        inputs = self.processor(
            images=image, input_boxes=[[[float(v) for v in box]]], return_tensors="pt"
        ).to(self.device)
        with torch.no_grad():
            out = self.model(**inputs, multimask_output=False)
        masks = self.processor.post_process_masks(out.pred_masks.cpu(), inputs["original_sizes"])
        mask = np.asarray(masks[0][0, 0].numpy(), dtype=bool)
        return mask, float(out.iou_scores[0, 0, 0])
