"""LeRobot's flow policies (SmolVLA, pi0; pi0.5 with caller-built inputs) as a ``FlowPolicy``.

LeRobot's flow models share one shape (ref/flow_policies.md §0, §2): ``sample_actions`` embeds
the prefix, runs the VLM once with the KV cache on, then calls ``denoise_step(..., x_t,
timestep)`` N times, each of which runs only the action expert on the suffix against the cache
and returns ``action_out_proj(suffix_out)``. Their time convention is the runtime's (noise at
t = 1, Euler with dt = -1/N, velocity ~ noise - actions), so no conversion of time or sign is
needed; ``tau`` goes to the model as it is.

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
config and tokenizer in the local Hugging Face cache - nothing is downloaded, HF_HUB_OFFLINE is
set) or the CPU stand-in (:mod:`cueflow_rt.policy.lerobot_standin`).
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


@dataclass(frozen=True)
class Normalizer:
    """LeRobot's normalization of one feature: MEAN_STD, QUANTILES (q01/q99), MIN_MAX or
    IDENTITY, over the feature's real dims; ``padded_dim`` zero-pads after normalizing."""

    mode: str
    stats: dict[str, torch.Tensor]
    padded_dim: int

    def __post_init__(self) -> None:
        need = {"MEAN_STD": ("mean", "std"), "QUANTILES": ("q01", "q99"), "MIN_MAX": ("min", "max")}
        if self.mode != "IDENTITY" and self.mode not in need:
            raise ValueError(f"normalization mode {self.mode!r} is not supported")
        missing = [k for k in need.get(self.mode, ()) if k not in self.stats]
        if missing:
            raise ValueError(f"{self.mode} normalization needs statistics {missing}")

    def _affine(self, device: torch.device) -> tuple[torch.Tensor, torch.Tensor] | None:
        """(offset, scale) with normalized = (x - offset) / scale."""
        s = {k: v.to(device=device, dtype=torch.float32) for k, v in self.stats.items()}
        if self.mode == "MEAN_STD":
            return s["mean"], s["std"] + EPS
        if self.mode == "QUANTILES":  # 2 (x - q01) / (q99 - q01) - 1
            half = (s["q99"] - s["q01"] + EPS) / 2
            return s["q01"] + half, half
        if self.mode == "MIN_MAX":
            half = (s["max"] - s["min"] + EPS) / 2
            return s["min"] + half, half
        return None

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        x = x.to(torch.float32)
        affine = self._affine(x.device)
        if affine is not None:
            x = (x - affine[0]) / affine[1]
        return _pad_last(x, self.padded_dim)

    def unnormalize(self, x: torch.Tensor, real_dim: int) -> torch.Tensor:
        x = x[..., :real_dim].to(torch.float32)
        affine = self._affine(x.device)
        return x if affine is None else x * affine[1] + affine[0]


def _pad_last(x: torch.Tensor, dim: int) -> torch.Tensor:
    if x.shape[-1] > dim:
        raise ValueError(f"feature of {x.shape[-1]} dims does not fit the model's {dim}")
    return F.pad(x, (0, dim - x.shape[-1]))


def resize_with_pad(images: torch.Tensor, size: int) -> torch.Tensor:
    """(N, 3, h, w) float in [0, 1] -> (N, 3, size, size): aspect kept, bilinear, padded with
    black on the left and top (where LeRobot's SmolVLA/pi0 pad)."""
    h, w = images.shape[-2:]
    if (h, w) == (size, size):
        return images
    ratio = max(w / size, h / size)
    nh, nw = int(h / ratio), int(w / ratio)
    out = F.interpolate(images, size=(nh, nw), mode="bilinear", align_corners=False)
    return F.pad(out, (size - nw, 0, size - nh, 0), value=0.0)


@dataclass(frozen=True)
class InputConverter:
    """``Observation`` -> ``sample_actions``' positional arguments:
    (images, img_masks, tokens, token_mask[, state]).

    ``visual_keep``, when given, is per camera (B, cameras): LeRobot masks whole images
    (``img_masks``), not single image tokens."""

    image_size: int | None
    state: Normalizer | None  # None: the model takes no state argument (pi0.5)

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
                img = resize_with_pad(img, self.image_size)
            images.append(img * 2.0 - 1.0)
            masks.append(
                torch.ones(b, dtype=torch.bool, device=device) if keep is None else keep[:, c]
            )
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
        """tau (B,), or (B, H) when it is the same at every position (LeRobot 0.4's
        ``denoise_step`` takes one time per sample)."""
        tau = tau.to(device=x.device, dtype=torch.float32)
        if tau.dim() == 2:
            if not bool(torch.all(tau == tau[:, :1])):
                raise ValueError("this LeRobot denoise_step takes one time per sample, not (B, H)")
            tau = tau[:, 0]
        if tau.shape != (x.shape[0],):
            raise ValueError(f"tau {tuple(tau.shape)} for a batch of {x.shape[0]}")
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

    # ---- action space ----------------------------------------------------------------------

    def normalize_actions(self, actions: torch.Tensor) -> torch.Tensor:
        """Raw (B, H, real dims) -> the model's normalized, zero-padded (B, H, D)."""
        if self.actions is None:
            return _pad_last(actions.to(torch.float32), self._spec.action_dim)
        return self.actions.normalize(actions)

    def unnormalize_actions(self, actions: torch.Tensor) -> torch.Tensor:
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


@dataclass(frozen=True)
class LoadedLeRobot:
    policy: LeRobotFlowPolicy
    tokenizer: TextTokenizer
    num_cameras: int
    weights: Path  # the file whose hash identifies the base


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
        raise ValueError(
            f"{kind} uses {mode} normalization but no statistics for {feature!r} were found "
            "(neither the policy's saved normalizer nor the dataset's meta/stats.json)"
        )
    return Normalizer(mode, stats[feature], padded_dim)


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
    model, tokenizer = _build(kind, path, config)
    model = model.to(device)
    action_dim = int(config["max_action_dim"])
    real_action_dim = int(config["output_features"]["action"]["shape"][0])
    state = None
    if kind != "pi05":
        state = _feature_normalizer(
            config, stats, "observation.state", "STATE", int(config["max_state_dim"])
        )
    size = config.get("resize_imgs_with_padding") or config.get("image_resolution")
    inputs = InputConverter(None if size is None else int(size[0]), state)
    actions = _feature_normalizer(config, stats, "action", "ACTION", action_dim)
    steps = config.get("num_steps") or config.get("num_inference_steps") or 10
    cameras = [k for k, f in config.get("input_features", {}).items() if f.get("type") == "VISUAL"]
    policy = LeRobotFlowPolicy(
        model,
        horizon=int(config["chunk_size"]),
        action_dim=action_dim,
        real_action_dim=real_action_dim,
        num_steps=int(steps),
        inputs=inputs,
        actions=actions,
        execution_horizon=max(1, int(config.get("n_action_steps") or config["chunk_size"]) // 2),
    )
    return LoadedLeRobot(policy, tokenizer, max(1, len(cameras)), path / "model.safetensors")


def _build(kind: str, path: Path, config: dict[str, Any]) -> tuple[nn.Module, TextTokenizer]:
    from cueflow_rt.policy.lerobot_standin import STANDIN_TYPE, StandinSmolVLAPolicy
    from cueflow_rt.policy.tokenizer import WordTokenizer

    if kind == STANDIN_TYPE:
        standin = StandinSmolVLAPolicy.from_pretrained(path)
        c = standin.config
        return standin.model, WordTokenizer(c.vocab, c.tokenizer_max_length)
    if kind not in ("smolvla", "pi0"):
        raise ValueError(
            f"policy type {kind!r}: supported are smolvla and pi0 (pi0.5 needs its state "
            "discretized into the prompt; wrap its model with LeRobotFlowPolicy and your own "
            f"InputConverter), or {STANDIN_TYPE}"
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
        newline=kind == "smolvla",
    )
    model: nn.Module = policy.model
    return model, tokenizer


class HFTokenizer:
    """A Hugging Face tokenizer from the local cache only (``local_files_only``), padded to
    ``max_length`` on the right as LeRobot's processors pad. Needs transformers; not exercised
    by the tests (the stand-in uses ``WordTokenizer``)."""

    def __init__(self, name: str, max_length: int, newline: bool = False) -> None:
        auto = importlib.import_module("transformers").AutoTokenizer
        self.tokenizer = auto.from_pretrained(name, local_files_only=True)
        self.max_length = max_length
        self.newline = newline  # SmolVLA ends each task with a newline before tokenizing

    def __call__(self, texts: Sequence[str]) -> tuple[torch.Tensor, torch.Tensor]:
        if self.newline:
            texts = [t if t.endswith("\n") else t + "\n" for t in texts]
        out = self.tokenizer(
            list(texts),
            padding="max_length",
            truncation=True,
            max_length=self.max_length,
            return_tensors="pt",
        )
        return out["input_ids"].to(torch.int64), out["attention_mask"].to(torch.bool)
