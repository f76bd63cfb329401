"""A VP-VLA-style baseline: the grounded cue drawn into the policy's image as a visual prompt.

The paper adapts VP-VLA to a flow-matching policy by feeding System 2's visual prompt to the VLA
as visual input and training the policy with an auxiliary grounding objective. Here:

- :func:`draw_visual_prompt`: a ring and a centre dot in a colour far from every object's, at the
  cue's peak, drawn into the third-person view at the policy's resolution. Training (the
  fine-tune corpus' cue, grounded once from each episode's first frame) and evaluation (System
  2's cue, grounded once from the first frame) use this one function, so the mark a trained
  policy sees at deployment is the one it was trained on.
- ``GroundingHead`` (``policy/grounding_head.py``): the auxiliary grounding objective, the cue
  heatmap predicted from the prefix's third-person tokens. It trains the prefix to locate the
  prompted region; it is not used at inference.
- :class:`VisualPromptObjective`: the base trainer's objective for such a base (``cueflow train
  base --visual-prompt``, the flags in :class:`VisualPromptOption`): flow loss on overlaid
  images plus ``--grounding-weight`` times this loss. The run writes ``visual_prompt.json``
  beside the weights; :class:`VisualPromptMethod` refuses a base without it (a plain base is not
  the VP-VLA row).
"""

from __future__ import annotations

import argparse
import json
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
import numpy.typing as npt
import torch

from cueflow_rt.grounding.instruction import ParseFailure, parse_instruction
from cueflow_rt.grounding.system2 import NoCue, ground_instruction
from cueflow_rt.grounding.types import GroundingBackend
from cueflow_rt.policy.checkpoint import save_base, write_file
from cueflow_rt.policy.config import BaseConfig
from cueflow_rt.policy.data import Batch
from cueflow_rt.policy.errors import CheckpointKindError
from cueflow_rt.policy.flow_loss import base_flow_loss
from cueflow_rt.policy.grounding_head import (
    GroundingHead,
    PrefixTap,
    grounding_loss,
    head_for_run,
    save_head,
)
from cueflow_rt.policy.model import CueflowVLA
from cueflow_rt.policy.tokenizer import WordTokenizer
from cueflow_rt.policy.train import BaseObjective, BaseTrainConfig, ObjectiveParts
from cueflow_rt.sim.scene import Scene
from cueflow_rt.steer.predictor import ChunkPredictor

MARKER_FILE = "visual_prompt.json"


@dataclass(frozen=True)
class PromptStyle:
    colour: tuple[int, int, int] = (0, 255, 255)  # pure cyan: far from every bag, crate, clutter
    radius_patches: float = 1.5  # ring radius in cue patches
    thickness_px: float = 1.0
    dot_radius_px: float = 1.0
    camera: int = 0  # the third-person view


def cue_peak(cue: npt.ArrayLike) -> tuple[int, int] | None:
    """(row, col) of the cue's maximum; None for the zero cue (nothing to mark)."""
    heat = np.asarray(cue, dtype=np.float32)
    if not np.any(heat > 0):
        return None
    r, c = np.unravel_index(int(np.argmax(heat)), heat.shape)
    return int(r), int(c)


def peak_pixel(cue: npt.ArrayLike, image_size: int) -> tuple[float, float] | None:
    """The centre (x, y) of the peak's patch in the policy image (pixel centres at integers)."""
    peak = cue_peak(cue)
    if peak is None:
        return None
    rows, cols = np.asarray(cue).shape
    py, px = image_size / rows, image_size / cols
    return (peak[1] + 0.5) * px - 0.5, (peak[0] + 0.5) * py - 0.5


def draw_visual_prompt(
    image: npt.NDArray[np.uint8], cue: npt.ArrayLike, style: PromptStyle | None = None
) -> npt.NDArray[np.uint8]:
    """A copy of one (3, S, S) uint8 view with the prompt drawn at the cue's peak (unchanged for
    the zero cue)."""
    st = style or PromptStyle()
    if image.ndim != 3 or image.shape[0] != 3 or image.shape[1] != image.shape[2]:
        raise ValueError(f"expected a (3, S, S) view, got {image.shape}")
    size = image.shape[1]
    centre = peak_pixel(cue, size)
    out = image.copy()
    if centre is None:
        return out
    cols = np.asarray(cue).shape[1]
    radius = st.radius_patches * size / cols
    yy, xx = np.mgrid[0:size, 0:size]
    d = np.hypot(xx - centre[0], yy - centre[1])
    on = (np.abs(d - radius) <= 0.5 * st.thickness_px + 0.25) | (d <= st.dot_radius_px)
    for channel, value in enumerate(st.colour):
        out[channel][on] = value
    return out


def overlay_images(
    images: torch.Tensor, cues: torch.Tensor, style: PromptStyle | None = None
) -> torch.Tensor:
    """(B, cameras, 3, S, S) uint8 and (B, rows, cols) cues -> the images with the prompt drawn
    into the prompted camera of each sample."""
    st = style or PromptStyle()
    out = images.clone()
    array = out.cpu().numpy()
    cue_np = cues.detach().cpu().numpy()
    for b in range(array.shape[0]):
        array[b, st.camera] = draw_visual_prompt(array[b, st.camera], cue_np[b], st)
    return torch.from_numpy(array).to(images.device)


def write_marker(directory: str | Path, style: PromptStyle, grounding_weight: float) -> None:
    path = Path(directory)
    path.mkdir(parents=True, exist_ok=True)
    data = {"style": asdict(style), "grounding_weight": grounding_weight}
    text = json.dumps(data, indent=2) + "\n"
    write_file(path, MARKER_FILE, lambda tmp: tmp.write_text(text))  # in the checkpoint's unit


def read_style(directory: str | Path) -> PromptStyle:
    path = Path(directory) / MARKER_FILE
    if not path.exists():
        raise FileNotFoundError(
            f"{directory} is not a visual-prompt base (no {MARKER_FILE}); "
            "train one with `cueflow train base --visual-prompt`"
        )
    style = json.loads(path.read_text())["style"]
    return PromptStyle(
        colour=(int(style["colour"][0]), int(style["colour"][1]), int(style["colour"][2])),
        radius_patches=float(style["radius_patches"]),
        thickness_px=float(style["thickness_px"]),
        dot_radius_px=float(style["dot_radius_px"]),
        camera=int(style["camera"]),
    )


class VisualPromptMethod:
    """System 2 grounds once from the first frame; every chunk the policy sees its third-person
    view with the prompt drawn at the cue's peak, and the standardized prompt (generic by
    default: the mark carries the target, as the cue does for Ours)."""

    def __init__(
        self,
        predictor: ChunkPredictor,
        backend: GroundingBackend,
        style: PromptStyle | None = None,
        generic_prompt: bool = True,
    ) -> None:
        if predictor.adapter is not None:
            raise ValueError("the visual-prompt baseline runs the base alone, no adapter")
        if not isinstance(predictor.base, CueflowVLA):
            raise CheckpointKindError(
                "the visual-prompt baseline is trained on a 'cueflow_base' checkpoint only"
            )
        self._config = predictor.base.config
        self.predictor = predictor
        self.backend = backend
        self.style = style or PromptStyle()
        self.generic_prompt = generic_prompt
        self._prompt = ""
        self._cue: npt.NDArray[np.float32] | None = None

    @property
    def reads_ground_truth(self) -> bool:
        return bool(self.backend.is_oracle)

    @property
    def policy_config(self) -> BaseConfig:
        return self._config

    def begin(
        self,
        scene: Scene,
        first_frame: npt.NDArray[np.uint8],
        instruction: str,
        cue_instruction: str | None = None,
    ) -> str | None:
        self.predictor.reset()
        config = self.predictor.base.config
        transform = config.image_transform(first_frame.shape[1], first_frame.shape[0])
        cued = ground_instruction(
            first_frame,
            cue_instruction or instruction,
            self.backend,
            transform,
            generic_prompt=self.generic_prompt,
        )
        if isinstance(cued, NoCue):
            return f"{cued.kind.value}: {cued.reason}"
        self._cue = np.asarray(cued.cue, dtype=np.float32)
        self._prompt = cued.prompt
        if cue_instruction is not None and not self.generic_prompt:
            # Cue swap with named prompts: the words still come from the user's bag A.
            own = parse_instruction(instruction)
            if isinstance(own, ParseFailure):
                return f"unparsed: {own.reason}"
            self._prompt = own.command
        return None

    def chunk(
        self, images: npt.NDArray[np.uint8], state: npt.NDArray[np.float32]
    ) -> npt.NDArray[np.float32]:
        assert self._cue is not None, "begin() first"
        prompted = images.copy()
        cam = self.style.camera
        prompted[cam] = draw_visual_prompt(images[cam], self._cue, self.style)
        return self.predictor.predict(prompted, state, self._prompt)


# -- training ---------------------------------------------------------------------------------


def visual_prompt_loss(
    model: CueflowVLA,
    head: GroundingHead,
    tap: PrefixTap,
    tokenizer: WordTokenizer,
    batch: Batch,
    generator: torch.Generator,
    *,
    grounding_weight: float,
    generic_prompt_prob: float = 0.0,
    generic_prompt: str | None = None,
    style: PromptStyle | None = None,
) -> tuple[torch.Tensor, dict[str, float]]:
    """The base's flow loss on images carrying the visual prompt of each sample's cue, plus
    ``grounding_weight`` times the auxiliary grounding loss on the same prefix."""
    prompted = replace(batch, images=overlay_images(batch.images, batch.cue, style))
    tap.memory = None
    flow, metrics = base_flow_loss(
        model, tokenizer, prompted, generator, generic_prompt_prob, generic_prompt
    )
    if tap.memory is None:
        raise RuntimeError("the prefix tap saw no forward pass")
    aux = grounding_loss(head(tap.memory), batch.cue)
    loss = flow + grounding_weight * aux
    return loss, {**metrics, "grounding": float(aux.detach()), "loss": float(loss.detach())}


@dataclass(frozen=True)
class VisualPromptObjective:
    """The base trainer's objective for the VP-VLA-style base: :func:`visual_prompt_loss`, the
    grounding head trained beside the base, and a checkpoint with the head and the marker."""

    grounding_weight: float = 0.1
    style: PromptStyle = field(default_factory=PromptStyle)

    def parts(
        self,
        model: CueflowVLA,
        tokenizer: WordTokenizer,
        config: BaseTrainConfig,
        out: Path,
        resuming: bool,
    ) -> ObjectiveParts:
        head, tap = head_for_run(model, out, resuming)

        def loss_fn(batch: Batch, g: torch.Generator) -> tuple[torch.Tensor, dict[str, float]]:
            return visual_prompt_loss(
                model,
                head,
                tap,
                tokenizer,
                batch,
                g,
                grounding_weight=self.grounding_weight,
                generic_prompt_prob=config.generic_prompt_prob,
                generic_prompt=config.generic_prompt,
                style=self.style,
            )

        def save(directory: Path) -> None:
            save_base(directory, model)
            save_head(directory, head)
            write_marker(directory, self.style, self.grounding_weight)

        return ObjectiveParts(loss_fn, list(head.parameters()), save)


class VisualPromptOption:
    """``--visual-prompt`` and ``--grounding-weight`` for ``cueflow train base``."""

    def add_arguments(self, parser: argparse.ArgumentParser) -> None:
        parser.add_argument(
            "--visual-prompt",
            action="store_true",
            help="the VP-VLA-style baseline: cue drawn into the image + auxiliary grounding loss",
        )
        parser.add_argument(
            "--grounding-weight", type=float, default=VisualPromptObjective.grounding_weight
        )

    def objective(self, args: argparse.Namespace) -> BaseObjective | None:
        if not args.visual_prompt:
            return None
        return VisualPromptObjective(grounding_weight=args.grounding_weight)
