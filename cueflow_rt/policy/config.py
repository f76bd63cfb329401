"""Configuration of the built-in flow-matching VLA, and JSON for frozen dataclasses.

Timing (docs/design.md, "Timing budgets" and "Steering and real-time chunking"): actions come
at the profile's action rate of 15 Hz (66.7 ms a step). With the paper's 80 ms round trip plus
up to 40 ms of sampling, a chunk arrives d = ceil(120 / 66.7) = 2 action steps after its
observation. Real-time chunking needs d <= s <= H - d; ``horizon = 16`` and
``execution_horizon = 8`` give 2 <= 8 <= 14, and leave room for delays up to H - s = 8 steps
(533 ms) before the inequality breaks.
"""

from __future__ import annotations

import dataclasses
import json
import math
import types
import typing
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypeVar

from cueflow_rt.policy.action_frame import check_action_frame
from cueflow_rt.policy.errors import ViewConfigError
from cueflow_rt.policy.tokenizer import DEFAULT_VOCAB

if TYPE_CHECKING:
    from cueflow_rt.grounding.transform import Mode, PolicyImageTransform

ACTION_RATE_HZ = 15.0
ROUND_TRIP_S = 0.080
SAMPLING_BUDGET_S = 0.040
CAMERA_NAMES = ("third_person", "wrist")  # the order of ``num_cameras`` in the images
WRIST_FITS = ("letterbox", "crop")
# The fields that change what the images show but no weight's shape: a trained base can be
# fine-tuned into other views (``cueflow train base --init B --model-config views.json``).
VIEW_FIELDS = ("third_person_roi", "wrist_fit")


@dataclass(frozen=True)
class BaseConfig:
    """The built-in policy. Sizes are chosen for one CPU thread: the action expert (the part that
    runs at every flow step) stays under about a million parameters."""

    # Observation.
    num_cameras: int = 2  # third-person, wrist
    image_size: int = 64  # square, after PolicyImageTransform (letterbox) to the policy's view
    cue_patch: int = 4  # the cue's patch grid is image_size / cue_patch = 16 x 16
    state_dim: int = 7  # 6 joint positions (rad) + gripper opening (m)
    max_tokens: int = 16
    vocab: tuple[str, ...] = DEFAULT_VOCAB
    # Actions: 6 joint positions + gripper, normalized with the dataset's mean and std.
    action_dim: int = 7
    horizon: int = 16
    execution_horizon: int = 8
    num_steps: int = 10
    # Prefix encoder (the "VLM" half): conv stem per camera + a small transformer.
    width: int = 128
    prefix_depth: int = 2
    prefix_heads: int = 4
    image_channels: tuple[int, ...] = (32, 64, 128, 128)  # stride-2 convs: 64 -> 4 x 4 tokens
    # Action expert: self-attention over the chunk, cross-attention to the cached prefix.
    expert_depth: int = 4
    expert_heads: int = 4
    expert_mlp: int = 320
    time_embed_dim: int = 64
    # Training-time real-time chunking: weights of the delays d = 0, 1, ... drawn in training (the
    # first d positions clean, tau = 0, no loss on them). Empty: trained without prefixes.
    rtc_prefix_delays: tuple[float, ...] = ()
    # Views (docs/policy.md, "View and stem options"; the shipped checkpoints use none of them).
    # A fixed region of the third-person frame, (x, y, width, height) in its source pixels, that
    # the policy's image is cut from with no padding (``sim.workspace.WORKSPACE_ROI`` is the
    # simulator's workspace); None: the whole frame, letterboxed.
    third_person_roi: tuple[int, int, int, int] | None = None
    wrist_fit: str = "letterbox"  # "crop": fill the square, cut the sides (no padding)
    stem_group_norm: bool = False  # GroupNorm after each stem conv
    # The chunk's frame (policy/action_frame.py): "absolute" joint targets, or "delta", the
    # joints relative to the observation's state. Served chunks are absolute either way.
    action_frame: str = "absolute"

    def __post_init__(self) -> None:
        self._check_views()
        check_action_frame(self.action_frame)
        if self.image_size % self.cue_patch:
            raise ValueError("image_size must be a whole number of cue patches")
        if self.image_size % (1 << len(self.image_channels)):
            raise ValueError("image_size must be divisible by the stem's total stride")
        if self.width % self.expert_heads or self.width % self.prefix_heads:
            raise ValueError("width must be divisible by the number of heads")
        if not 0 < self.execution_horizon <= self.horizon:
            raise ValueError("execution_horizon must be in 1..horizon")
        if self.rtc_prefix_delays:
            check_delay_weights(self.rtc_prefix_delays, self.horizon)

    def _check_views(self) -> None:
        if self.wrist_fit not in WRIST_FITS:
            raise ViewConfigError(f"wrist_fit {self.wrist_fit!r}: one of {', '.join(WRIST_FITS)}")
        roi = self.third_person_roi
        if roi is None:
            return
        cells = self.image_size // self.cue_patch
        if len(roi) != 4 or not all(isinstance(v, int) and v >= 0 for v in roi):
            raise ViewConfigError(f"third_person_roi {roi!r}: four integers x, y, width, height")
        if roi[2] != roi[3] or roi[2] % cells or roi[2] == 0:
            raise ViewConfigError(
                f"third_person_roi {roi}: the policy's image is square, so the region must be "
                f"too, with a side that is a positive multiple of the {cells}-patch cue grid"
            )

    @property
    def cue_grid(self) -> tuple[int, int]:
        """(rows, cols) of the patch grid the spatial cue lives on."""
        n = self.image_size // self.cue_patch
        return n, n

    def image_transform(
        self, source_width: int, source_height: int, camera: str = "third_person"
    ) -> PolicyImageTransform:
        """A camera's transform to the policy's view, whose patch grid is this policy's cue
        grid: System 2 builds the cue through the third-person one, the policy's images come
        from both. Letterbox (as openpi) unless the view options say otherwise; a frame that
        does not hold ``third_person_roi`` raises ``ImageGeometryError``. Imported here, not at
        module level: policy/ does not need OpenCV otherwise."""
        from cueflow_rt.grounding.transform import PolicyImageTransform

        if camera not in CAMERA_NAMES:
            raise ViewConfigError(f"camera {camera!r}: one of {', '.join(CAMERA_NAMES)}")
        size = self.image_size
        if camera == "wrist":
            mode: Mode = "crop" if self.wrist_fit == "crop" else "letterbox"
            return PolicyImageTransform(
                source_width, source_height, size, size, self.cue_patch, mode
            )
        return PolicyImageTransform(
            source_width, source_height, size, size, self.cue_patch, roi=self.third_person_roi
        )

    @property
    def view_options(self) -> dict[str, Any]:
        """The options that decide what the policy's images show (JSON): a corpus records them,
        a server announces them, and both must equal the policy's."""
        roi = self.third_person_roi
        return {"third_person_roi": None if roi is None else list(roi), "wrist_fit": self.wrist_fit}

    @property
    def image_tokens_per_camera(self) -> int:
        side = self.image_size // (1 << len(self.image_channels))
        return side * side

    @property
    def num_visual_tokens(self) -> int:
        return self.num_cameras * self.image_tokens_per_camera

    def rtc_delay_steps(
        self, round_trip_s: float = ROUND_TRIP_S, sampling_s: float = SAMPLING_BUDGET_S
    ) -> int:
        """Inference delay d in action steps for a round trip plus sampling time."""
        return math.ceil((round_trip_s + sampling_s) * ACTION_RATE_HZ - 1e-9)

    def rtc_feasible(self, delay_steps: int) -> bool:
        """Real-time chunking's condition d <= s <= H - d."""
        return delay_steps <= self.execution_horizon <= self.horizon - delay_steps


def check_delay_weights(weights: tuple[float, ...], horizon: int) -> None:
    """Weights of the delays 0, 1, ..., K (K <= H // 2, some weight > 0); ValueError if not."""
    if len(weights) - 1 > horizon // 2:
        raise ValueError(f"prefix delays go up to {len(weights) - 1} steps; real-time chunking "
                         f"needs d <= H / 2 = {horizon // 2}")  # fmt: skip
    if any(not (w >= 0 and math.isfinite(w)) for w in weights) or not sum(weights) > 0:
        raise ValueError(f"prefix delay weights must be finite, >= 0, not all 0: {weights}")


def tiny_base_config(**overrides: Any) -> BaseConfig:
    """A very small model for tests and smoke runs (seconds, not minutes)."""
    small: dict[str, Any] = dict(
        image_size=32,
        cue_patch=4,
        width=32,
        prefix_depth=1,
        prefix_heads=2,
        image_channels=(8, 16, 32),
        expert_depth=2,
        expert_heads=2,
        expert_mlp=64,
        time_embed_dim=16,
        horizon=8,
        execution_horizon=4,
        max_tokens=12,
    )
    small.update(overrides)
    return BaseConfig(**small)


# ---- JSON for frozen dataclasses ------------------------------------------------------------

C = TypeVar("C")


def config_to_dict(config: object) -> dict[str, Any]:
    if not dataclasses.is_dataclass(config) or isinstance(config, type):
        raise TypeError("expected a dataclass instance")
    return {f.name: _to_json(getattr(config, f.name)) for f in dataclasses.fields(config)}


def _to_json(value: object) -> object:
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return config_to_dict(value)
    if isinstance(value, tuple):
        return [_to_json(v) for v in value]
    return value


def config_from_dict(cls: type[C], data: dict[str, Any]) -> C:
    """Build ``cls`` from JSON data: unknown keys are an error (a typo must not pass silently),
    missing keys take the defaults, lists become tuples, nested dataclasses are rebuilt."""
    if not dataclasses.is_dataclass(cls):
        raise TypeError(f"{cls} is not a dataclass")
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = set(data) - names
    if unknown:
        raise ValueError(f"unknown {cls.__name__} fields: {sorted(unknown)}")
    kwargs = {k: _from_json(hints[k], v) for k, v in data.items()}
    return cls(**kwargs)


def _from_json(hint: Any, value: Any) -> Any:
    origin = typing.get_origin(hint)
    if dataclasses.is_dataclass(hint) and isinstance(value, dict):
        return config_from_dict(typing.cast(type, hint), value)
    if origin is tuple and isinstance(value, list):
        args = typing.get_args(hint)
        inner = args[0] if args else Any
        return tuple(_from_json(inner, v) for v in value)
    if origin in (typing.Union, types.UnionType):
        for arg in typing.get_args(hint):
            if (
                arg is not type(None)
                and (typing.get_origin(arg) is tuple)
                and isinstance(value, list)
            ):
                return _from_json(arg, value)
    return value


def write_config(config: object, path: Path, kind: str) -> None:
    payload = {"kind": kind, "format_version": 1, "config": config_to_dict(config)}
    path.write_text(json.dumps(payload, indent=2, sort_keys=True) + "\n")


def read_config(cls: type[C], path: Path, kind: str) -> C:
    payload = json.loads(path.read_text())
    if payload.get("kind") != kind:
        raise ValueError(f"{path} holds a {payload.get('kind')!r} config, expected {kind!r}")
    if payload.get("format_version") != 1:
        raise ValueError(f"{path}: unsupported format_version {payload.get('format_version')}")
    return config_from_dict(cls, payload["config"])


def with_views(config: BaseConfig, overrides: dict[str, Any]) -> BaseConfig:
    """``config`` with its view fields set from ``overrides`` (JSON values); any other field is
    a :class:`ViewConfigError`, since the weights of ``config`` fix every other one."""
    others = sorted(set(overrides) - set(VIEW_FIELDS))
    if others:
        raise ViewConfigError(
            f"a fine-tuned base keeps its architecture: {', '.join(others)} cannot change "
            f"(only {', '.join(VIEW_FIELDS)})"
        )
    # The JSON round trip converts the values and checks them as any config file's are.
    return config_from_dict(BaseConfig, {**config_to_dict(config), **overrides})
