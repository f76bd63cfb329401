"""The VLM + segmenter backend on real transformers models, never downloading anything.

Tiny randomly initialised models (a Qwen3-VL and a SAM 2, a few hundred thousand parameters each)
are built from small configs, with a byte-level tokenizer and image processors constructed from
parameters, saved to a temporary directory, and loaded back through the backend's own loaders
(``local_files_only``; ``HF_HUB_OFFLINE=1`` is set before transformers is imported).

- A canned generation (the ids of a known reply, appended to the real prompt's ids) goes through
  the real chat template, decode, box parsing and segmentation: the parsed box and the mask are
  checked against the rendered scene.
- The random model runs end to end (``model.generate`` included): its reply is garbage, so only
  the typed outcome and the absence of a crash are checked, plus that the tiny SAM 2 returns a
  mask of the image's shape for a box.
"""

from __future__ import annotations

import os

os.environ["HF_HUB_OFFLINE"] = "1"
os.environ["TRANSFORMERS_OFFLINE"] = "1"

from pathlib import Path
from typing import Any

import numpy as np
import pytest

torch = pytest.importorskip("torch")
transformers = pytest.importorskip("transformers")
pytest.importorskip("torchvision")  # the Qwen3-VL and SAM 2 processors need it
tokenizers = pytest.importorskip("tokenizers")

from cueflow_rt.arm.kinematics import PiperKinematics  # noqa: E402
from cueflow_rt.grounding.instruction import TargetSpec  # noqa: E402
from cueflow_rt.grounding.types import Ambiguous, Grounded, NotFound  # noqa: E402
from cueflow_rt.grounding.vlm import (  # noqa: E402
    GrabCutSegmenter,
    Qwen3VlGenerator,
    Sam2Segmenter,
    VlmBackend,
    grounding_prompt,
)
from cueflow_rt.sim.render import Frame, Renderer  # noqa: E402
from cueflow_rt.sim.scene import Scene, Setting, Viewpoint  # noqa: E402
from cueflow_rt.sim.setup import CameraSetup, build_scene  # noqa: E402

SPECIAL_TOKENS = (
    "<|endoftext|>",
    "<|im_start|>",
    "<|im_end|>",
    "<|vision_start|>",
    "<|vision_end|>",
    "<|image_pad|>",
    "<|video_pad|>",
)
# The Qwen chat layout, reduced to what the backend sends (one user turn: image, then text).
CHAT_TEMPLATE = (
    "{% for m in messages %}<|im_start|>{{ m['role'] }}\n"
    "{% if m['content'] is string %}{{ m['content'] }}{% else %}"
    "{% for c in m['content'] %}"
    "{% if c['type'] == 'image' %}<|vision_start|><|image_pad|><|vision_end|>"
    "{% elif c['type'] == 'text' %}{{ c['text'] }}{% endif %}"
    "{% endfor %}{% endif %}<|im_end|>\n{% endfor %}"
    "{% if add_generation_prompt %}<|im_start|>assistant\n{% endif %}"
)


def _tokenizer() -> Any:
    """Byte-level BPE over the 256 byte symbols, no merges, plus Qwen's special tokens."""
    alphabet = sorted(tokenizers.pre_tokenizers.ByteLevel.alphabet())
    vocab = {ch: i for i, ch in enumerate(alphabet)}
    tok = tokenizers.Tokenizer(tokenizers.models.BPE(vocab=vocab, merges=[]))
    tok.pre_tokenizer = tokenizers.pre_tokenizers.ByteLevel(add_prefix_space=False)
    tok.decoder = tokenizers.decoders.ByteLevel()
    tok.add_special_tokens(list(SPECIAL_TOKENS))
    return transformers.PreTrainedTokenizerFast(
        tokenizer_object=tok,
        eos_token="<|im_end|>",
        pad_token="<|endoftext|>",
        chat_template=CHAT_TEMPLATE,
    )


def _save_tiny_qwen3_vl(path: Path) -> None:
    tokenizer = _tokenizer()
    ids = {t: int(tokenizer.convert_tokens_to_ids(t)) for t in SPECIAL_TOKENS}
    image_processor = transformers.Qwen2VLImageProcessor(
        patch_size=16,
        merge_size=2,
        temporal_patch_size=2,
        image_mean=[0.5, 0.5, 0.5],
        image_std=[0.5, 0.5, 0.5],
        # 64-256 merged tokens (32 x 32 px each): a 1280x720 frame becomes 416x224.
        size={"shortest_edge": 64 * 32 * 32, "longest_edge": 96 * 32 * 32},
    )
    processor = transformers.Qwen3VLProcessor(
        image_processor=image_processor,
        tokenizer=tokenizer,
        video_processor=transformers.Qwen3VLVideoProcessor(patch_size=16),
        chat_template=CHAT_TEMPLATE,
    )
    config = transformers.Qwen3VLConfig(
        text_config={
            "vocab_size": len(tokenizer),
            "hidden_size": 64,
            "intermediate_size": 128,
            "num_hidden_layers": 2,
            "num_attention_heads": 4,
            "num_key_value_heads": 2,
            "head_dim": 16,
            "max_position_embeddings": 2048,
            "rope_parameters": {
                "rope_type": "default",
                "rope_theta": 5e6,
                "mrope_section": [2, 3, 3],
                "mrope_interleaved": True,
            },
            "pad_token_id": ids["<|endoftext|>"],
        },
        vision_config={
            "depth": 2,
            "hidden_size": 32,
            "intermediate_size": 64,
            "num_heads": 2,
            "patch_size": 16,
            "out_hidden_size": 64,
            "num_position_embeddings": 64,
            "deepstack_visual_indexes": [0, 1],
        },
        image_token_id=ids["<|image_pad|>"],
        video_token_id=ids["<|video_pad|>"],
        vision_start_token_id=ids["<|vision_start|>"],
        vision_end_token_id=ids["<|vision_end|>"],
    )
    torch.manual_seed(0)
    model = transformers.Qwen3VLForConditionalGeneration(config)
    model.generation_config.eos_token_id = ids["<|im_end|>"]
    model.generation_config.pad_token_id = ids["<|endoftext|>"]
    model.save_pretrained(path)
    processor.save_pretrained(path)


def _save_tiny_sam2(path: Path) -> None:
    config = transformers.Sam2Config(
        vision_config={
            "backbone_config": {
                "model_type": "sam2_hiera_det_model",
                "hidden_size": 16,
                "blocks_per_stage": [1, 1, 2, 1],
                "embed_dim_per_stage": [16, 32, 64, 128],
                "num_attention_heads_per_stage": [1, 1, 1, 1],
                "global_attention_blocks": [3],
            },
            "backbone_channel_list": [128, 64, 32, 16],
            "fpn_hidden_size": 32,
        },
        prompt_encoder_config={"hidden_size": 32},
        mask_decoder_config={"hidden_size": 32},
    )
    torch.manual_seed(0)
    transformers.Sam2Model(config).save_pretrained(path)
    transformers.Sam2Processor(image_processor=transformers.Sam2ImageProcessor()).save_pretrained(
        path
    )


@pytest.fixture(scope="module")
def qwen_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("tiny_qwen3_vl")
    _save_tiny_qwen3_vl(path)
    return path


@pytest.fixture(scope="module")
def sam_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("tiny_sam2")
    _save_tiny_sam2(path)
    return path


@pytest.fixture(scope="module")
def scene_frame() -> tuple[Scene, Frame]:
    scene = build_scene(Setting.II, 21, Viewpoint.TRAINING, CameraSetup.from_profiles())
    # The bags alone (the arm's waiting pose can stand in front of them): these tests are
    # about the decode path, not occlusion.
    frame = Renderer(PiperKinematics.from_profile("piper")).render(
        scene.world, scene.third_person.camera(0), with_ids=True, draw_arm=False
    )
    return scene, frame


class CannedGeneration:
    """Stands in for ``model.generate``: the prompt's ids followed by a fixed reply's ids, as
    the real one returns them."""

    def __init__(self, reply_ids: list[int]) -> None:
        self.reply_ids = reply_ids
        self.calls: list[dict[str, Any]] = []

    def __call__(self, **kwargs: Any) -> Any:
        self.calls.append(kwargs)
        prompt = kwargs["input_ids"]
        reply = torch.tensor([self.reply_ids], dtype=prompt.dtype)
        return torch.cat([prompt, reply], dim=1)


def test_canned_generation_through_the_real_decode_path(
    qwen_dir: Path, scene_frame: tuple[Scene, Frame]
) -> None:
    scene, frame = scene_frame
    generator = Qwen3VlGenerator(qwen_dir, max_new_tokens=64)
    assert generator.convention == "relative_1000"  # read from the model's config (qwen3_vl)
    truth = frame.object_mask(scene.target)
    ys, xs = np.nonzero(truth)
    h, w = truth.shape
    # The target's box, padded by 6 px, in Qwen3-VL's 0-1000 relative coordinates.
    rel = [
        round((xs.min() - 6) / w * 1000),
        round((ys.min() - 6) / h * 1000),
        round((xs.max() + 6) / w * 1000),
        round((ys.max() + 6) / h * 1000),
    ]
    reply = f'```json\n[{{"bbox_2d": {rel}, "label": "red bag"}}]\n```'
    tokenizer = generator.processor.tokenizer
    reply_ids = [*tokenizer.encode(reply, add_special_tokens=False)]
    reply_ids.append(tokenizer.convert_tokens_to_ids("<|im_end|>"))
    canned = CannedGeneration(reply_ids)
    generator.model.generate = canned
    target = TargetSpec(descriptor="red")

    assert generator.generate(frame.rgb, grounding_prompt(target)) == reply
    (call,) = canned.calls
    # What the processor really built: the prompt with the image's pad tokens, its pixels.
    ids = call["input_ids"][0].tolist()
    n_image = ids.count(tokenizer.convert_tokens_to_ids("<|image_pad|>"))
    t, gh, gw = (int(v) for v in call["image_grid_thw"][0])
    assert n_image == t * gh * gw // 4 > 0
    assert generator.last_input_size == (gw * 16, gh * 16)
    assert tokenizer.decode(ids).endswith("<|im_start|>assistant\n")
    assert grounding_prompt(target) in tokenizer.decode(ids)

    result = VlmBackend(generator, GrabCutSegmenter()).ground(frame.rgb, target)
    assert isinstance(result, Grounded), result
    x0, y0, x1, y1 = result.target.box
    # The box went 0-1000 -> pixels (rounding to 1/1000 of the side: <= 1.3 px) and back out.
    assert abs(x0 - xs.min()) <= 9 and abs(y0 - ys.min()) <= 9
    assert abs(x1 - xs.max() - 1) <= 9 and abs(y1 - ys.max() - 1) <= 9
    iou = (truth & result.target.mask).sum() / (truth | result.target.mask).sum()
    assert iou > 0.8


def test_random_models_end_to_end(
    qwen_dir: Path, sam_dir: Path, scene_frame: tuple[Scene, Frame]
) -> None:
    scene, frame = scene_frame
    generator = Qwen3VlGenerator(qwen_dir, max_new_tokens=12)
    segmenter = Sam2Segmenter(sam_dir)
    reply = generator.generate(frame.rgb, grounding_prompt(TargetSpec(descriptor="red")))
    assert isinstance(reply, str)
    assert len(generator.processor.tokenizer.encode(reply, add_special_tokens=False)) <= 12 * 4

    result = VlmBackend(generator, segmenter).ground(frame.rgb, TargetSpec(descriptor="red"))
    # Random weights write no box: a typed "not found", never an exception or an invented cue.
    assert isinstance(result, NotFound | Grounded | Ambiguous)
    if isinstance(result, NotFound):
        assert "found no" in result.reason

    ys, xs = np.nonzero(frame.object_mask(scene.target))
    box = (float(xs.min()), float(ys.min()), float(xs.max() + 1), float(ys.max() + 1))
    mask, score = segmenter.segment(frame.rgb, box)
    assert mask.shape == frame.rgb.shape[:2] and mask.dtype == np.bool_
    assert np.isfinite(score)
