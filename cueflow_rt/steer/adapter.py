"""The cue adapter: everything that trains while the base stays frozen.

Per chunk, :meth:`CueAdapter.prepare` encodes the cue once, E(h) and E(0) (in sampling E(0) is
a cached constant of the weights), and the FiLM head's cue term from the residual E(h) - E(0)
(the paper's deployment form) plus the time terms of the chunk's flow times. Per flow step,
:meth:`CueAdapter.modulation` adds only the feature term. The
projection heads P_c, P_a, P_delta serve the contrastive losses in training and are unused at
deployment.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, cast

import torch
from torch import nn

from cueflow_rt.policy.checkpoint import load_checkpoint, save_checkpoint
from cueflow_rt.steer.config import AdapterConfig
from cueflow_rt.steer.modules import CueEncoder, FiLMHead, ProjectionHead

if TYPE_CHECKING:
    from cueflow_rt.grounding.cue import CueConfig, CueFormat

ADAPTER_KIND = "cueflow_adapter"


@dataclass(frozen=True, eq=False)
class CueContext:
    """What one chunk's cue contributes, computed once: E(h), E(0) (both (B, cue_dim)), the FiLM
    head's cue term (B, film_hidden), and - when the flow times are known in advance, as in
    sampling - cue term plus time term for each of them, so a flow step adds only its feature."""

    encoded: torch.Tensor
    encoded_zero: torch.Tensor
    cue_term: torch.Tensor
    step_terms: dict[float, torch.Tensor] = field(default_factory=dict)

    @property
    def residual(self) -> torch.Tensor:
        return self.encoded - self.encoded_zero


class CueAdapter(nn.Module):
    def __init__(self, config: AdapterConfig) -> None:
        super().__init__()
        self.config = config
        c = config
        self.encoder = CueEncoder(c)
        self.film = FiLMHead(c)
        self.proj_cue = ProjectionHead(c.cue_dim, c.proj_hidden, c.proj_dim)  # P_c
        self.proj_action = ProjectionHead(c.feature_dim + c.cue_dim, c.proj_hidden, c.proj_dim)
        self.proj_residual = ProjectionHead(c.cue_dim, c.proj_hidden, c.proj_dim)  # P_delta
        self._constant_cache: dict[object, tuple[torch.Tensor, torch.Tensor | None]] = {}
        self._parameter_list = list(self.parameters())

    def prepare(self, cue: torch.Tensor, taus: Sequence[float] = ()) -> CueContext:
        """cue (B, rows, cols) -> the chunk's cue context; ``taus``: the flow times the chunk
        will be sampled at (their time terms are added to the cue term here, once).

        Under autograd (training) everything is computed fresh, E(h) and E(0) in one batched
        call. Without it (sampling), E(0) and the time terms - constants of the trained
        adapter - come from a cache keyed by every parameter's in-place version counter (and
        the device and dtype), so an optimizer step or ``load_state_dict`` invalidates it."""
        if tuple(cue.shape[1:]) != self.config.cue_grid:
            raise ValueError(
                f"cue grid {tuple(cue.shape[1:])}, adapter expects {self.config.cue_grid}"
            )
        b = cue.shape[0]
        if torch.is_grad_enabled():
            both = self.encoder(torch.cat([cue, torch.zeros_like(cue)]))
            encoded, encoded_zero = both[:b], both[b:]
            time_terms = self._time_terms(taus, cue.device) if taus else None
        else:
            encoded = self.encoder(cue)
            zero, time_terms = self._constants(tuple(taus), cue.device)
            encoded_zero = zero.expand(b, -1)
        cue_term = self.film.cue_term(encoded - encoded_zero)
        steps: dict[float, torch.Tensor] = {}
        if time_terms is not None:
            terms = cue_term[None] + time_terms[:, None, :]  # (N, B, hidden)
            steps = {float(t): term for t, term in zip(taus, terms.unbind(0), strict=True)}
        return CueContext(encoded, encoded_zero, cue_term, steps)

    def weights_version(self) -> tuple[int, ...]:
        """Changes whenever any parameter is updated in place (optimizer step, load_state_dict):
        the key of everything cached from the weights. Parameters are fixed at construction."""
        return tuple(p._version for p in self._parameter_list)

    def _time_terms(self, taus: Sequence[float], device: torch.device) -> torch.Tensor:
        times = torch.tensor(list(taus), dtype=torch.float32, device=device)
        return self.film.time_term(times)

    def _constants(
        self, taus: tuple[float, ...], device: torch.device
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        key = (self.weights_version(), taus, str(device), self._parameter_list[0].dtype)
        cached = self._constant_cache.get(key)
        if cached is None:
            grid = (1, *self.config.cue_grid)
            zero = self.encoder(torch.zeros(grid, device=device))
            cached = (zero, self._time_terms(taus, device) if taus else None)
            self._constant_cache = {key: cached}  # one entry: the latest weights and times
        return cached

    def modulation(
        self, context: CueContext, feature: torch.Tensor, tau: float | torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """gamma, beta for one flow step: (B, D) or (B, H, D) per the config's form. ``tau`` is
        a float (one time for the batch; uses the context's cached time term when it has it)
        or a (B,) tensor."""
        if isinstance(tau, float):
            step_term = context.step_terms.get(tau)
            if step_term is None:
                t = torch.full((feature.shape[0],), tau, device=feature.device)
                step_term = context.cue_term + self.film.time_term(t)
        else:
            step_term = context.cue_term + self.film.time_term(tau)
        modulation: tuple[torch.Tensor, torch.Tensor] = self.film(step_term, feature)
        return modulation

    # ---- contrastive representations -------------------------------------------------------

    def z_cue(self, encoded: torch.Tensor) -> torch.Tensor:
        """z_c = P_c(E(h)) for encoded cues (..., cue_dim)."""
        return self.proj_cue(encoded)  # type: ignore[no-any-return]

    def z_action(self, feature: torch.Tensor, encoded: torch.Tensor) -> torch.Tensor:
        """z_a = P_a(a_t, E(h)); the feature is pooled over the chunk positions."""
        return self.proj_action(torch.cat([feature.mean(dim=1), encoded], dim=-1))  # type: ignore[no-any-return]

    def z_residual(self, context: CueContext) -> torch.Tensor:
        """z_res = P_delta(E(h) - E(0))."""
        return self.proj_residual(context.residual)  # type: ignore[no-any-return]

    def deployment_parameters(self) -> int:
        """Parameters that run at deployment (E and the FiLM head; the projections do not)."""
        return sum(p.numel() for m in (self.encoder, self.film) for p in m.parameters())


def save_adapter(directory: str | Path, adapter: CueAdapter) -> Path:
    return save_checkpoint(directory, adapter, adapter.config, ADAPTER_KIND)


def load_adapter(directory: str | Path, device: torch.device | str = "cpu") -> CueAdapter:
    config, state = load_checkpoint(directory, AdapterConfig, ADAPTER_KIND)
    adapter = CueAdapter(config)
    adapter.load_state_dict(state, strict=True)
    return adapter.to(device).eval()


def cue_config_for(adapter: CueAdapter | None) -> CueConfig:
    """How System 2 builds the cue for ``adapter``: in the format it was trained on (the
    default, gaussian, without an adapter). Imported here: nothing else here needs OpenCV."""
    from cueflow_rt.grounding.cue import CueConfig

    if adapter is None:
        return CueConfig()
    return CueConfig(format=cast("CueFormat", adapter.config.cue_format))
