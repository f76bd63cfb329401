"""A noise-at-0 model (GR00T's convention) wrapped for the runtime samples the same chunk as
the equivalent noise-at-1 model."""

from __future__ import annotations

import torch

from cueflow_rt.policy.protocol import FlowPolicy, Observation, PolicySpec
from cueflow_rt.policy.sampling import sample_actions
from cueflow_rt.policy.wrappers import NoiseAtZeroPolicy

SPEC = PolicySpec(
    horizon=4, action_dim=3, real_action_dim=3, feature_dim=3, num_steps=10, execution_horizon=2
)
TARGET = torch.tensor([0.5, -1.0, 2.0])


class NoiseAtOne:
    """Exact velocity field for a point-mass target a: x_tau = tau*eps + (1-tau)*a, so
    dx/dtau = (x - a) / tau."""

    spec = SPEC

    def encode_prefix(self, obs: Observation) -> None:
        return None

    def step(
        self, prefix: None, x: torch.Tensor, tau: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        v = (x - TARGET) / tau[:, None, None]
        return v, x.clone()


class NoiseAtZero:
    """The same flow written with noise at t = 0: x_t = (1-t)*eps + t*a, dx/dt = (a - x)/(1-t)."""

    spec = SPEC

    def encode_prefix(self, obs: Observation) -> None:
        return None

    def model_step(
        self, prefix: None, x: torch.Tensor, t: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        v = (TARGET - x) / (1.0 - t)[:, None, None]
        return v, x.clone()


def test_noise_at_zero_model_matches_runtime_convention() -> None:
    wrapped = NoiseAtZeroPolicy(NoiseAtZero())
    assert isinstance(wrapped, FlowPolicy)
    assert wrapped.spec.time_convention == "noise_at_0"
    noise = torch.randn(2, 4, 3, generator=torch.Generator().manual_seed(0))
    reference = sample_actions(NoiseAtOne(), None, noise)  # type: ignore[arg-type]
    converted = sample_actions(wrapped, None, noise)
    torch.testing.assert_close(converted, reference, atol=1e-6, rtol=0)
    # Both land on the target (the exact field reaches it in N Euler steps).
    torch.testing.assert_close(reference, TARGET.expand(2, 4, 3), atol=1e-5, rtol=0)

    # Without the conversion the chunk would go the wrong way.
    class Unconverted(NoiseAtZeroPolicy[None]):
        def step(
            self, prefix: None, x: torch.Tensor, tau: torch.Tensor
        ) -> tuple[torch.Tensor, torch.Tensor]:
            return self.model.model_step(prefix, x, tau)

    # tau = 1 would divide by 1 - 1 = 0 here, so only the converted wrapper can run at all; the
    # sign check: one unconverted step at tau = 0.5 points away from the target.
    x = torch.zeros(1, 4, 3)
    v_ok, _ = wrapped.step(None, x, torch.tensor([0.5]))
    v_bad, _ = Unconverted(NoiseAtZero()).step(None, x, torch.tensor([0.5]))
    assert torch.all(torch.sign(v_ok) == -torch.sign(TARGET)) and torch.all(
        torch.sign(v_bad) == torch.sign(TARGET)
    )
