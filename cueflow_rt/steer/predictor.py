"""One observation in, one action chunk out, in the robot's units: what a policy server and the
simulator's evaluation call.

``ChunkPredictor.predict`` tokenizes the instruction, normalizes nothing by hand (the base
holds its statistics), draws the chunk's noise from its own seeded generator, samples with or
without the adapter and returns (H, 7) float32 in raw units (rad, m). It takes the steering
strength per call (the runtime sets it from the rollout's phase, see ``schedule``) and an
optional real-time-chunking mask (0 on frozen positions).

The base is the built-in ``CueflowVLA`` or a LeRobot flow policy (:class:`LeRobotBase`):
:meth:`ChunkPredictor.from_checkpoints` dispatches on the checkpoint's kind
(``policy.checkpoint.base_checkpoint_kind``), so ``--base DIR`` and ``--base lerobot:DIR`` reach
serving, evaluation and the demo through the same call. Both answer ``.config`` with the view the
runtime needs (cameras, square view, cue grid, dims, horizons); the chunk's noise has the
model's (padded) action dims, its result the robot's.
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

import numpy as np
import numpy.typing as npt
import torch

from cueflow_rt.noise_scale import check_chunk_samples, check_noise_scale
from cueflow_rt.policy.checkpoint import BASE_KIND, base_checkpoint_kind, load_base
from cueflow_rt.policy.compiled import compile_expert, is_compiled, warm_up_expert
from cueflow_rt.policy.config import BaseConfig
from cueflow_rt.policy.errors import ExpertCompileError
from cueflow_rt.policy.lerobot_base import LeRobotBase, LeRobotView, load_lerobot_base
from cueflow_rt.policy.lerobot_flow import TextTokenizer
from cueflow_rt.policy.model import CueflowVLA
from cueflow_rt.policy.protocol import Observation
from cueflow_rt.policy.sampling import Integrator
from cueflow_rt.policy.tokenizer import WordTokenizer
from cueflow_rt.steer.adapter import CueAdapter, load_adapter
from cueflow_rt.steer.sampling import SteeredSampler, SteerOptions

ImageLayout = Literal["chw", "hwc"]
ServedBase = CueflowVLA | LeRobotBase
ServedView = BaseConfig | LeRobotView  # what ``ServedBase.config`` answers


def load_served_base(
    reference: str | Path,
    device: str = "cpu",
    cue_grid: tuple[int, int] | None = None,
) -> ServedBase:
    """The base a reference names: a built-in checkpoint or a LeRobot policy (``lerobot:DIR``
    or a directory holding LeRobot's config.json); ``cue_grid`` (the adapter's) places the cue
    on a LeRobot policy's view. A directory that is neither raises ``CheckpointKindError``."""
    kind, path = base_checkpoint_kind(reference)
    if kind == BASE_KIND:
        return load_base(path, device)
    return load_lerobot_base(path, device, cue_grid)


def _tokenizer_for(base: ServedBase) -> TextTokenizer:
    if isinstance(base, LeRobotBase):
        return base.tokenizer
    return WordTokenizer(base.config.vocab, base.config.max_tokens)


class ChunkPredictor:
    def __init__(
        self,
        base: ServedBase,
        adapter: CueAdapter | None = None,
        *,
        integrator: Integrator | None = None,
        num_steps: int | None = None,
        seed: int = 0,
        noise_scale: float = 1.0,
        samples: int = 1,
    ) -> None:
        self.base: ServedBase = base.eval()
        self.adapter = None if adapter is None else adapter.eval()
        self.device = next(base.parameters()).device
        # The Rust integrator works on host memory; on a GPU the torch loop keeps it there.
        chosen: Integrator = integrator or ("rust" if self.device.type == "cpu" else "torch")
        self.sampler = SteeredSampler(base, self.adapter, chosen)
        self.tokenizer = _tokenizer_for(base)
        if num_steps is not None and num_steps < 1:
            raise ValueError(f"num_steps must be at least 1, got {num_steps}")
        self.num_steps = base.config.num_steps if num_steps is None else num_steps
        check_noise_scale(noise_scale)
        check_chunk_samples(samples)
        self.noise_scale = noise_scale
        self.samples = samples
        self.seed = seed
        self.reset()

    @classmethod
    def from_checkpoints(
        cls,
        base_dir: str | Path,
        adapter_dir: str | Path | None = None,
        *,
        device: str = "cpu",
        integrator: Integrator | None = None,
        num_steps: int | None = None,
        seed: int = 0,
        noise_scale: float = 1.0,
        samples: int = 1,
    ) -> ChunkPredictor:
        """``num_steps``: Euler steps per chunk (default: the base's); fewer make a chunk
        cheaper at some cost in accuracy, which only a closed-loop evaluation can tell.
        ``noise_scale``: the standard deviation of the noise a chunk starts from (1: the
        training prior; below 1, a colder sample nearer the mode; 0: the same chunk for the
        same observation). ``samples``: noise draws per chunk, integrated as one batch; the
        chunk is their mean (1: one draw, as sampled)."""
        adapter = None if adapter_dir is None else load_adapter(adapter_dir, device)
        cue_grid = None if adapter is None else adapter.config.cue_grid
        base = load_served_base(base_dir, device, cue_grid)
        return cls(
            base,
            adapter,
            integrator=integrator,
            num_steps=num_steps,
            seed=seed,
            noise_scale=noise_scale,
            samples=samples,
        )

    @property
    def expert_is_compiled(self) -> bool:
        return isinstance(self.base, CueflowVLA) and is_compiled(self.base)

    def compile_expert(self) -> float:
        """Compile the built-in base's action expert (:mod:`cueflow_rt.policy.compiled`) and make
        its graphs now, on an all-zero observation, so that no request pays for them; returns
        the seconds that took. ``ExpertCompileError`` for a LeRobot base."""
        if not isinstance(self.base, CueflowVLA):
            raise ExpertCompileError("only the built-in base's expert compiles, not a LeRobot one")
        compile_expert(self.base)
        c = self.base.config
        images = np.zeros((c.num_cameras, 3, c.image_size, c.image_size), np.uint8)
        cue = None if self.adapter is None else np.zeros(self.adapter.config.cue_grid, np.float32)
        obs, _ = self.model_inputs(images, np.zeros(c.state_dim, np.float32), "", cue)
        prefix = self.base.encode_prefix(obs).broadcast(self.samples)
        return warm_up_expert(self.base, prefix, batch=self.samples)

    def reset(self) -> None:
        """Re-seed the noise: the next chunks repeat those after construction."""
        self._generator = torch.Generator().manual_seed(self.seed)

    def predict(
        self,
        images: npt.ArrayLike,
        state: npt.ArrayLike,
        instruction: str,
        cue: npt.ArrayLike | None = None,
        *,
        layout: ImageLayout = "chw",
        strength: float | None = None,
        rtc_mask: npt.ArrayLike | None = None,
    ) -> npt.NDArray[np.float32]:
        """images (cameras, 3, S, S) uint8 (or (cameras, S, S, 3) with ``layout="hwc"``), state
        (state_dim,), the instruction, the cue (rows, cols) on the policy's patch grid (None:
        unsteered, or the zero cue for "no target") -> (H, action_dim) float32 in raw units."""
        obs, cue_t = self.model_inputs(images, state, instruction, cue, layout=layout)
        options = SteerOptions(
            strength=strength,
            mask=None if rtc_mask is None else torch.as_tensor(np.asarray(rtc_mask, np.float32)),
        )
        normalized = self.sampler.sample(obs, cue_t, self.next_noise(), self.num_steps, options)
        return self.to_raw(normalized, obs.state)

    def model_inputs(
        self,
        images: npt.ArrayLike,
        state: npt.ArrayLike,
        instruction: str,
        cue: npt.ArrayLike | None,
        *,
        layout: ImageLayout = "chw",
    ) -> tuple[Observation, torch.Tensor | None]:
        """The batch-of-one observation and cue the sampler takes (it shares them among the
        chunk's noise draws); ValueError on bad shapes or a steered predictor without a cue."""
        c = self.base.config
        img = torch.as_tensor(np.asarray(images, dtype=np.uint8))
        if layout == "hwc":
            img = img.permute(0, 3, 1, 2)
        want = (c.num_cameras, 3, c.image_size, c.image_size)
        if tuple(img.shape) != want:
            raise ValueError(f"images {tuple(img.shape)} (as CHW), the policy expects {want}")
        tokens, mask = self.tokenizer([instruction])
        st = torch.as_tensor(np.asarray(state, dtype=np.float32))[None]
        obs = Observation(img[None].contiguous(), st, tokens, mask).to(self.device)
        cue_t = None
        if self.adapter is not None:
            if cue is None:
                raise ValueError("a steered predictor needs a cue (the zero cue for none)")
            cue_t = torch.as_tensor(np.asarray(cue, dtype=np.float32))[None].to(self.device)
        return obs, cue_t

    def next_noise(self) -> torch.Tensor:
        """The next chunk's (samples, H, D) noise from the seeded generator, on the model's
        device."""
        s = self.base.spec
        noise = torch.randn(self.samples, s.horizon, s.action_dim, generator=self._generator)
        if self.noise_scale != 1.0:
            noise = noise * self.noise_scale
        return noise.to(self.device)

    def to_raw(self, normalized: torch.Tensor, state: torch.Tensor) -> npt.NDArray[np.float32]:
        """Sampled (samples, H, D) chunks in the normalized space -> their mean, (H, D) float32
        absolute targets in raw units; ``state`` (1, state_dim) is the observation's (a
        delta-frame base's chunk is relative to it). The mean of several draws is a
        lower-variance estimate of the chunk the policy expects for this observation
        (docs/results/chunk_samples.md)."""
        with torch.no_grad():
            mean = normalized.to(self.device).mean(dim=0, keepdim=True)
            actions = self.base.unnormalize_actions(mean, state.to(self.device))
        out: npt.NDArray[np.float32] = actions[0].cpu().numpy().astype(np.float32)
        return out
