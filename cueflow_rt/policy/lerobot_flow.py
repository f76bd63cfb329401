"""LeRobot's flow policies (SmolVLA, pi0; pi0.5 with caller-built inputs) as a ``FlowPolicy``.

LeRobot's flow models share one shape (docs/design.md, "The FlowPolicy protocol"):
``sample_actions`` embeds the prefix, runs the VLM once with the KV cache on, then calls
``denoise_step(..., x_t, timestep)`` N times, each of which runs only the action expert on the
suffix against the cache and returns ``action_out_proj(suffix_out)``. Their time convention is
the runtime's (noise at t = 1, Euler with dt = -1/N, velocity ~ noise - actions), so no
conversion of time or sign is needed; ``tau`` goes to the model as it is.

How the wrapper gets there without re-implementing any model's prefix code:

- ``encode_prefix`` runs the model's own ``sample_actions`` with ``denoise_step`` shadowed on
  the instance by a function that records the arguments of its first call and stops the run.
  Those arguments minus ``x_t`` and ``timestep`` (SmolVLA/pi0.5: prefix pad masks and the KV
  cache; pi0 also its state) are the prefix. Whatever the version builds - dict cache,
  ``DynamicCache``, a clone - is what the steps later receive, exactly as the model's loop
  would pass it.
- ``step`` calls the model's ``denoise_step`` with the prefix and (x, tau). The feature is taken
  by a forward pre-hook on ``action_out_proj``: the tensor that layer receives (the last H
  suffix tokens after the expert's final norm, float32). A cache with ``crop`` (transformers'
  ``DynamicCache``, which SmolVLA >= 0.6 appends to in place) is cropped back to its prefix
  length after each step, so the prefix is the same for every step and every call.

Inputs: :class:`InputConverter` maps an ``Observation`` (uint8 images, raw state, token ids)
to ``sample_actions``' positional arguments the way LeRobot's policy classes prepare them:
images resized with padding to the model's resolution and scaled to [-1, 1], one mask per
camera, the state normalized and zero-padded to ``max_state_dim`` (left out for pi0.5, whose
prompt tokens carry the state). Actions live in the model's normalized, zero-padded action
space (``normalize_actions`` / ``unnormalize_actions``), as the adapter does.

``load_lerobot_policy(dir)`` loads a pretrained directory: ``config.json``'s ``type`` picks
LeRobot's policy class (``smolvla``, ``pi0``; lerobot must be installed and the model's VLM
config and tokenizer local - nothing is downloaded, HF_HUB_OFFLINE is set), or a builder
registered for another type with :func:`register_policy_builder` (a policy class of one's own
with LeRobot's model interface).
"""

from __future__ import annotations

import importlib
import inspect
import json
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import torch
import torch.nn.functional as F  # noqa: N812
from safetensors.torch import load_file
from torch import nn

from cueflow_rt.policy.errors import (
    CameraKeyError,
    CheckpointKindError,
    FlowTimeError,
    NormalizationError,
    PolicyInputError,
)
from cueflow_rt.policy.protocol import Observation, PolicySpec

NORMALIZER_GLOB = "policy_preprocessor_step_*_normalizer_processor.safetensors"
EPS = 1e-8  # LeRobot's normalizer epsilon


class TextTokenizer(Protocol):
    """texts -> (ids (B, L) int64, mask (B, L) bool); ``WordTokenizer`` is one."""

    def __call__(self, texts: Sequence[str]) -> tuple[torch.Tensor, torch.Tensor]: ...


class _PrefixReady(Exception):  # noqa: N818 - a control-flow signal, not an error
    pass


@dataclass(frozen=True, eq=False)
class LeRobotPrefix:
    """``denoise_step``'s arguments other than x_t and timestep, as the model's own loop passes
    them; ``length`` the cache's sequence length when it has one (kept by cropping)."""

    arguments: dict[str, Any]
    batch_size: int
    length: int | None


# mode -> (low, high) statistics mapped to [-1, 1]; MEAN_STD and IDENTITY are handled apart.
RANGE_STATS = {"MIN_MAX": ("min", "max"), "QUANTILES": ("q01", "q99"), "QUANTILE10": ("q10", "q90")}
NORMALIZATION_MODES = ("IDENTITY", "MEAN_STD", *RANGE_STATS)


@dataclass(frozen=True)
class Normalizer:
    """LeRobot's normalization of one feature over its real dims (0.4.4's
    ``normalize_processor``): MEAN_STD (x - mean) / (std + eps); MIN_MAX, QUANTILES (q01/q99)
    and QUANTILE10 (q10/q90) map [low, high] to [-1, 1], a zero range becoming eps; IDENTITY.
    ``padded_dim`` zero-pads after normalizing."""

    mode: str
    stats: dict[str, torch.Tensor]
    padded_dim: int

    def __post_init__(self) -> None:
        if self.mode not in NORMALIZATION_MODES:
            raise NormalizationError(
                f"normalization mode {self.mode!r} is not supported "
                f"(supported: {', '.join(NORMALIZATION_MODES)})"
            )
        need = ("mean", "std") if self.mode == "MEAN_STD" else RANGE_STATS.get(self.mode, ())
        missing = [k for k in need if k not in self.stats]
        if missing:
            raise NormalizationError(f"{self.mode} normalization needs statistics {missing}")

    def _stats(self, device: torch.device) -> dict[str, torch.Tensor]:
        return {k: v.to(device=device, dtype=torch.float32) for k, v in self.stats.items()}

    def _range(self, s: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        """(low, high - low) of a range mode, a zero range replaced by eps as LeRobot does."""
        low_name, high_name = RANGE_STATS[self.mode]
        low, span = s[low_name], s[high_name] - s[low_name]
        return low, torch.where(span == 0, torch.full_like(span, EPS), span)

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        x = x.to(torch.float32)
        s = self._stats(x.device)
        if self.mode == "MEAN_STD":
            x = (x - s["mean"]) / (s["std"] + EPS)
        elif self.mode in RANGE_STATS:
            low, span = self._range(s)
            x = 2.0 * (x - low) / span - 1.0
        return _pad_last(x, self.padded_dim)

    def unnormalize(self, x: torch.Tensor, real_dim: int) -> torch.Tensor:
        x = x[..., :real_dim].to(torch.float32)
        s = self._stats(x.device)
        if self.mode == "MEAN_STD":  # LeRobot's inverse leaves eps out
            return x * s["std"] + s["mean"]
        if self.mode in RANGE_STATS:
            low, span = self._range(s)
            return (x + 1.0) * span / 2.0 + low
        return x


def _pad_last(x: torch.Tensor, dim: int) -> torch.Tensor:
    if x.shape[-1] > dim:
        raise ValueError(f"feature of {x.shape[-1]} dims does not fit the model's {dim}")
    return F.pad(x, (0, dim - x.shape[-1]))


@dataclass(frozen=True)
class ImagePadding:
    """How a LeRobot policy letterboxes a camera image into its input resolution (0.4.4):
    ``centred`` or on the left and top, with ``value`` in the [0, 1] image space (the image is
    scaled to [-1, 1] after padding, so the pad ends at 2 * value - 1)."""

    centred: bool
    value: float


# SmolVLA's ``resize_with_pad(..., pad_value=0)``: left and top, -1 after scaling.
SMOLVLA_PADDING = ImagePadding(centred=False, value=0.0)
# pi0's ``resize_with_pad_torch`` on float images: centred (an odd remainder goes to the bottom
# and right), padded with -1 before the scaling, so -3 after it.
PI0_PADDING = ImagePadding(centred=True, value=-1.0)


def resize_with_pad(
    images: torch.Tensor, height: int, width: int, padding: ImagePadding = SMOLVLA_PADDING
) -> torch.Tensor:
    """(N, 3, h, w) float in [0, 1] -> (N, 3, height, width): aspect kept (the sizes truncated
    as LeRobot truncates them), bilinear without antialiasing, then padded."""
    h, w = images.shape[-2:]
    if (h, w) == (height, width):
        return images  # LeRobot's resize to the same size is the identity
    ratio = max(w / width, h / height)
    nh, nw = int(h / ratio), int(w / ratio)
    out = F.interpolate(images, size=(nh, nw), mode="bilinear", align_corners=False)
    pad_h, pad_w = height - nh, width - nw
    top, left = (pad_h // 2, pad_w // 2) if padding.centred else (pad_h, pad_w)
    return F.pad(out, (left, pad_w - left, top, pad_h - top), value=padding.value)


EMPTY_CAMERA_VALUE = -1.0  # an empty camera's pixels after scaling, both pi0 and SmolVLA


@dataclass(frozen=True)
class InputConverter:
    """``Observation`` -> ``sample_actions``' positional arguments:
    (images, img_masks, tokens, token_mask[, state]).

    The observation's cameras are the policy's real ``image_features`` in their order (see
    :func:`match_cameras`); ``empty_cameras`` more are appended after them as LeRobot appends
    the features it finds missing: every pixel -1, mask False. ``visual_keep``, when given, is
    per real camera (B, cameras): LeRobot masks whole images (``img_masks``), not tokens."""

    image_size: int | None
    state: Normalizer | None  # None: the model takes no state argument (pi0.5)
    padding: ImagePadding = SMOLVLA_PADDING
    empty_cameras: int = 0

    def __call__(self, obs: Observation) -> tuple[Any, ...]:
        b, cams = obs.images.shape[:2]
        device = obs.images.device
        keep = obs.visual_keep
        if keep is not None and tuple(keep.shape) != (b, cams):
            raise ValueError(
                f"visual_keep {tuple(keep.shape)}: a LeRobot policy masks whole cameras (B, {cams})"
            )
        images, masks = [], []
        for c in range(cams):
            img = obs.images[:, c].to(torch.float32) / 255.0
            if self.image_size is not None:
                img = resize_with_pad(img, self.image_size, self.image_size, self.padding)
            images.append(img * 2.0 - 1.0)
            masks.append(
                torch.ones(b, dtype=torch.bool, device=device) if keep is None else keep[:, c]
            )
        for _ in range(self.empty_cameras):
            images.append(torch.full_like(images[-1], EMPTY_CAMERA_VALUE))
            masks.append(torch.zeros(b, dtype=torch.bool, device=device))
        args: tuple[Any, ...] = (images, masks, obs.tokens, obs.token_mask.to(torch.bool))
        if self.state is not None:
            args = (*args, self.state.normalize(obs.state))
        return args


class LeRobotFlowPolicy:
    """``FlowPolicy[LeRobotPrefix]`` over a LeRobot flow model (``VLAFlowMatching``,
    ``PI0Pytorch``, ``PI05Pytorch``) or the stand-in. The model is frozen here (no gradients,
    eval mode); ``step`` may still run under autograd for guidance with respect to x."""

    def __init__(
        self,
        model: nn.Module,
        *,
        horizon: int,
        action_dim: int,
        real_action_dim: int,
        num_steps: int,
        inputs: Callable[[Observation], tuple[Any, ...]],
        actions: Normalizer | None = None,
        execution_horizon: int | None = None,
        action_rate_hz: float = 15.0,
        per_position_time: bool = False,
    ) -> None:
        out_proj = getattr(model, "action_out_proj", None)
        if not isinstance(out_proj, nn.Linear):
            raise TypeError("a LeRobot flow model has an nn.Linear action_out_proj")
        for name in ("sample_actions", "denoise_step"):
            if not callable(getattr(model, name, None)):
                raise TypeError(f"a LeRobot flow model has {name}()")
        if actions is not None and actions.padded_dim != action_dim:
            raise ValueError("the action normalizer pads to the model's action dim")
        model.requires_grad_(False)
        model.eval()
        self.model = model
        self._flow: Any = model  # its methods vary by LeRobot version: called dynamically
        self.inputs = inputs
        self.actions = actions
        self.per_position_time = per_position_time
        self._out_proj = out_proj
        self._step_signature = inspect.signature(_method(model, "denoise_step"))
        self._spec = PolicySpec(
            horizon=horizon,
            action_dim=action_dim,
            real_action_dim=real_action_dim,
            feature_dim=out_proj.in_features,
            num_steps=num_steps,
            execution_horizon=execution_horizon or horizon // 2,
            action_rate_hz=action_rate_hz,
        )

    @property
    def spec(self) -> PolicySpec:
        return self._spec

    @property
    def device(self) -> torch.device:
        return self._out_proj.weight.device

    # ---- FlowPolicy ------------------------------------------------------------------------

    def encode_prefix(self, obs: Observation) -> LeRobotPrefix:
        args = self.inputs(obs)
        captured: dict[str, Any] = {}
        signature = self._step_signature

        def record(*a: Any, **kw: Any) -> torch.Tensor:
            captured.update(signature.bind(*a, **kw).arguments)
            raise _PrefixReady

        s = self._spec
        noise = torch.zeros(obs.batch_size, s.horizon, s.action_dim, device=self.device)
        self.model.__dict__["denoise_step"] = record  # shadows the method on this instance only
        try:
            with torch.no_grad():
                self._flow.sample_actions(*args, noise=noise)
        except _PrefixReady:
            pass
        finally:
            del self.model.__dict__["denoise_step"]
        if not captured:
            raise RuntimeError("the model's sample_actions never called denoise_step")
        names = list(signature.parameters)
        x_name, time_name = names[-2], names[-1]  # (..., x_t, timestep) in every version
        arguments = {k: v for k, v in captured.items() if k not in (x_name, time_name)}
        return LeRobotPrefix(arguments, obs.batch_size, _cache_length(arguments))

    def step(
        self, prefix: LeRobotPrefix, x: torch.Tensor, tau: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """tau (B,) or (B, H). A (B, H) time reaches the model as it is when the model takes
        a time per position (``per_position_time``: a denoise_step whose time embedding takes
        (B, H), as training-time real-time chunking needs); otherwise it must be the same at
        every position and goes as (B,) - LeRobot 0.4.4's pi0 and SmolVLA take one time per
        sample."""
        tau = self._model_time(tau.to(device=x.device, dtype=torch.float32), x)
        features: list[torch.Tensor] = []

        def grab(module: nn.Module, inputs: tuple[torch.Tensor, ...]) -> None:
            features.append(inputs[0])

        names = list(self._step_signature.parameters)
        call = {**prefix.arguments, names[-2]: x, names[-1]: tau}
        handle = self._out_proj.register_forward_pre_hook(grab)
        try:
            velocity = self._flow.denoise_step(**call)
        finally:
            handle.remove()
            _restore_cache(prefix)
        if len(features) != 1:
            raise RuntimeError(f"action_out_proj ran {len(features)} times in one step")
        return velocity.to(torch.float32), features[0].to(torch.float32)

    def _model_time(self, tau: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        b, h = x.shape[:2]
        if tau.dim() == 2 and tuple(tau.shape) == (b, h):
            if self.per_position_time:
                return tau
            if bool(torch.all(tau == tau[:, :1])):
                return tau[:, 0]
            raise FlowTimeError(
                "this model's denoise_step takes one time per sample, not a time per position "
                "(B, H); wrap a model that takes (B, H) with per_position_time=True"
            )
        if tuple(tau.shape) != (b,):
            raise FlowTimeError(
                f"tau {tuple(tau.shape)} for x {tuple(x.shape)}: need (B,) or (B, H)"
            )
        return tau

    # ---- action space ----------------------------------------------------------------------

    def normalize_actions(
        self, actions: torch.Tensor, state: torch.Tensor | None = None
    ) -> torch.Tensor:
        """Raw (B, H, real dims) -> the model's normalized, zero-padded (B, H, D); absolute
        targets, so ``state`` is not used (the protocol's delta frame is the built-in base's)."""
        if self.actions is None:
            return _pad_last(actions.to(torch.float32), self._spec.action_dim)
        return self.actions.normalize(actions)

    def unnormalize_actions(
        self, actions: torch.Tensor, state: torch.Tensor | None = None
    ) -> torch.Tensor:
        real = self._spec.real_action_dim
        if self.actions is None:
            return actions[..., :real]
        return self.actions.unnormalize(actions, real)

    def model_sample(self, obs: Observation, noise: torch.Tensor) -> torch.Tensor:
        """The model's own ``sample_actions`` (its loop, its time arithmetic) for the same
        noise - the reference the wrapped, runtime-integrated chunk is checked against."""
        with torch.no_grad():
            out: torch.Tensor = self._flow.sample_actions(*self.inputs(obs), noise=noise.clone())
        return out


def _method(obj: object, name: str) -> Callable[..., Any]:
    method: Callable[..., Any] = getattr(obj, name)
    if not callable(method):
        raise TypeError(f"{name} is not callable")
    return method


def _cache_length(arguments: dict[str, Any]) -> int | None:
    cache = arguments.get("past_key_values")
    if cache is not None and hasattr(cache, "crop") and hasattr(cache, "get_seq_length"):
        return int(cache.get_seq_length())
    return None


def _restore_cache(prefix: LeRobotPrefix) -> None:
    """A ``DynamicCache`` the step appended to goes back to the prefix's length."""
    if prefix.length is None:
        return
    cache = prefix.arguments["past_key_values"]
    if int(cache.get_seq_length()) != prefix.length:
        cache.crop(prefix.length)


# ---- loading a pretrained directory ---------------------------------------------------------


EMPTY_CAMERA_PREFIX = "observation.images.empty_camera_"  # LeRobot's validate_features names


@dataclass(frozen=True)
class LoadedLeRobot:
    policy: LeRobotFlowPolicy
    tokenizer: TextTokenizer
    camera_keys: tuple[str, ...]  # the policy's real cameras, in the order the model takes them
    weights: Path  # the file whose hash identifies the base
    config: dict[str, Any]  # the policy's config.json

    @property
    def num_cameras(self) -> int:
        return len(self.camera_keys)


def policy_camera_keys(config: dict[str, Any]) -> tuple[str, ...]:
    """The VISUAL ``input_features`` keys a caller must supply, in the config's order (the
    order LeRobot's ``prepare_images`` feeds them): all of them but the ``empty_cameras``
    placeholders LeRobot adds itself."""
    empty = {f"{EMPTY_CAMERA_PREFIX}{i}" for i in range(int(config.get("empty_cameras") or 0))}
    features: dict[str, Any] = config.get("input_features") or {}
    keys = tuple(k for k, f in features.items() if f.get("type") == "VISUAL" and k not in empty)
    if not keys:
        raise CameraKeyError("the policy's input_features name no camera (type VISUAL)")
    return keys


def match_cameras(policy_keys: Sequence[str], available: Sequence[str]) -> tuple[str, ...]:
    """The policy's camera keys, each of which ``available`` (a dataset's or a request's
    cameras) must hold, and nothing more: a missing key would leave the model a camera short
    and an extra one means the two disagree on what the cameras are."""
    missing = [k for k in policy_keys if k not in available]
    extra = [k for k in available if k not in policy_keys]
    if missing or extra:
        raise CameraKeyError(
            f"cameras {list(available)} do not match the policy's image_features "
            f"{list(policy_keys)}: missing {missing}, extra {extra}"
        )
    return tuple(policy_keys)


def read_normalizer_stats(directory: Path) -> dict[str, dict[str, torch.Tensor]]:
    """{feature: {stat: tensor}} from the preprocessor's saved normalizer
    (``<feature>.<stat>`` keys), or {} when the directory has none."""
    out: dict[str, dict[str, torch.Tensor]] = {}
    for path in sorted(directory.glob(NORMALIZER_GLOB)):
        for key, value in load_file(str(path)).items():
            feature, _, stat = key.rpartition(".")
            out.setdefault(feature, {})[stat] = value
    return out


def stats_from_json(stats: dict[str, Any]) -> dict[str, dict[str, torch.Tensor]]:
    """A dataset's ``meta/stats.json`` content as tensors (lists -> float32)."""
    return {
        f: {k: torch.tensor(v, dtype=torch.float32) for k, v in s.items()}
        for f, s in stats.items()
        if isinstance(s, dict)
    }


def _feature_normalizer(
    config: dict[str, Any],
    stats: dict[str, dict[str, torch.Tensor]],
    feature: str,
    kind: str,
    padded_dim: int,
) -> Normalizer:
    mode = str(config.get("normalization_mapping", {}).get(kind, "IDENTITY"))
    if mode == "IDENTITY":
        return Normalizer("IDENTITY", {}, padded_dim)
    if feature not in stats:
        raise NormalizationError(
            f"{kind} uses {mode} normalization but no statistics for {feature!r} were found "
            "(neither the policy's saved normalizer nor the dataset's meta/stats.json)"
        )
    return Normalizer(mode, stats[feature], padded_dim)


LEROBOT_TYPES = ("smolvla", "pi0")  # loadable with lerobot installed
# type -> builder of (model, tokenizer) from (directory, config.json), beside LeRobot's own.
PolicyBuilder = Callable[[Path, dict[str, Any]], tuple[nn.Module, TextTokenizer]]
_BUILDERS: dict[str, PolicyBuilder] = {}


def register_policy_builder(kind: str, builder: PolicyBuilder) -> None:
    """Load directories whose config.json ``type`` is ``kind`` with ``builder``: a flow model
    with LeRobot's interface that LeRobot does not ship. LeRobot's own types stay LeRobot's."""
    if kind in LEROBOT_TYPES:
        raise CheckpointKindError(f"policy type {kind!r} is LeRobot's own and loads with lerobot")
    _BUILDERS[kind] = builder


PROMPT_NEWLINE_TYPES = ("smolvla", "pi0")  # their processors end each task with a newline
PADDING_BY_TYPE = {"pi0": PI0_PADDING, "smolvla": SMOLVLA_PADDING}


def load_lerobot_policy(
    directory: str | Path,
    device: str | torch.device = "cpu",
    dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None,
) -> LoadedLeRobot:
    """A pretrained LeRobot flow policy directory, wrapped. Normalization statistics come from
    the directory's saved normalizer, else from ``dataset_stats``."""
    path = Path(directory)
    config: dict[str, Any] = json.loads((path / "config.json").read_text())
    kind = str(config.get("type"))
    stats = read_normalizer_stats(path) or dict(dataset_stats or {})
    cameras = policy_camera_keys(config)
    model, tokenizer = _build(kind, path, config)
    model = model.to(device)
    action_dim = int(config["max_action_dim"])
    real_action_dim = int(config["output_features"]["action"]["shape"][0])
    state = None
    if kind != "pi05":
        state = _feature_normalizer(
            config, stats, "observation.state", "STATE", int(config["max_state_dim"])
        )
    inputs = InputConverter(
        _model_resolution(config),
        state,
        PADDING_BY_TYPE.get(kind, SMOLVLA_PADDING),
        int(config.get("empty_cameras") or 0),
    )
    actions = _feature_normalizer(config, stats, "action", "ACTION", action_dim)
    steps = config.get("num_steps") or config.get("num_inference_steps") or 10
    policy = LeRobotFlowPolicy(
        model,
        horizon=int(config["chunk_size"]),
        action_dim=action_dim,
        real_action_dim=real_action_dim,
        num_steps=int(steps),
        inputs=inputs,
        actions=actions,
        execution_horizon=max(1, int(config.get("n_action_steps") or config["chunk_size"]) // 2),
        per_position_time=bool(config.get("per_position_time", False)),
    )
    return LoadedLeRobot(policy, tokenizer, cameras, path / "model.safetensors", config)


def _model_resolution(config: dict[str, Any]) -> int | None:
    """The square side images are resized with padding to: SmolVLA's
    ``resize_imgs_with_padding`` (width, height), pi0's ``image_resolution`` (height, width)."""
    size = config.get("resize_imgs_with_padding") or config.get("image_resolution")
    if size is None:
        return None
    if int(size[0]) != int(size[1]):
        raise PolicyInputError(f"a model resolution of {list(size)}: only square ones are handled")
    return int(size[0])


def _build(kind: str, path: Path, config: dict[str, Any]) -> tuple[nn.Module, TextTokenizer]:
    if kind in _BUILDERS:
        return _BUILDERS[kind](path, config)
    if kind not in LEROBOT_TYPES:
        registered = "".join(f", {k}" for k in sorted(_BUILDERS))
        raise CheckpointKindError(
            f"policy type {kind!r}: supported are smolvla and pi0{registered} (pi0.5 needs its "
            "state discretized into the prompt; wrap its model with LeRobotFlowPolicy and your "
            "own InputConverter)"
        )
    os.environ.setdefault("HF_HUB_OFFLINE", "1")  # never the hub at run time
    os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")
    try:
        factory = importlib.import_module("lerobot.policies.factory")
    except ImportError as e:
        raise ImportError(f"loading a {kind} checkpoint needs lerobot installed ({e})") from e
    policy = factory.get_policy_class(kind).from_pretrained(str(path))
    tokenizer_name = config.get("vlm_model_name") if kind == "smolvla" else None
    tokenizer = HFTokenizer(
        tokenizer_name or "google/paligemma-3b-pt-224",
        int(config.get("tokenizer_max_length", 48)),
        newline=kind in PROMPT_NEWLINE_TYPES,
        pad_to_longest=config.get("pad_language_to") == "longest",
    )
    model: nn.Module = policy.model
    return model, tokenizer


def with_trailing_newline(texts: Sequence[str]) -> list[str]:
    """Each task ending in exactly the newline pi0's and SmolVLA's processors add (one is
    added only where none ends it)."""
    return [t if t.endswith("\n") else t + "\n" for t in texts]


class HFTokenizer:
    """A Hugging Face tokenizer from the local cache only (``local_files_only``), padded on the
    right as LeRobot's processors pad: to ``max_length``, or to the longest prompt of the batch
    (SmolVLA's ``pad_language_to="longest"``). Needs transformers and the tokenizer's files;
    tests/lerobot_real checks its ids and masks against LeRobot's tokenizer step."""

    def __init__(
        self, name: str, max_length: int, newline: bool = False, pad_to_longest: bool = False
    ) -> None:
        auto = importlib.import_module("transformers").AutoTokenizer
        self.tokenizer = auto.from_pretrained(name, local_files_only=True)
        self.max_length = max_length
        self.newline = newline
        self.padding = "longest" if pad_to_longest else "max_length"

    def __call__(self, texts: Sequence[str]) -> tuple[torch.Tensor, torch.Tensor]:
        if self.newline:
            texts = with_trailing_newline(texts)
        out = self.tokenizer(
            list(texts),
            padding=self.padding,
            truncation=True,
            max_length=self.max_length,
            return_tensors="pt",
        )
        return out["input_ids"].to(torch.int64), out["attention_mask"].to(torch.bool)
