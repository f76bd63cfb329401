"""Flow matching in the runtime's convention: training-time sampling and the Euler direction."""

from __future__ import annotations

import numpy as np
import torch

from cueflow_rt.integrate import sample_chunk
from cueflow_rt.policy.flow import (
    TAU_MIN,
    noisy_actions,
    sample_training_tau,
    velocity_target,
)
from cueflow_rt.policy.sampling import flow_times, integrate_torch

torch.set_num_threads(1)


def test_training_tau_is_beta_1_5_1_weighted_toward_noise() -> None:
    g = torch.Generator().manual_seed(0)
    tau = sample_training_tau(40_000, g)
    assert float(tau.min()) >= TAU_MIN and float(tau.max()) <= 1.0
    # Kolmogorov-Smirnov distance against the Beta(1.5, 1) CDF u**1.5 of the rescaled draw.
    u = np.sort(((tau - TAU_MIN) / (1 - TAU_MIN)).numpy())
    empirical = np.arange(1, len(u) + 1) / len(u)
    assert np.max(np.abs(empirical - u**1.5)) < 0.012
    # Weighted toward the noise end (tau = 1 is noise): P(tau > 0.5) = 1 - 0.5**1.5 = 0.646.
    assert abs(float((tau > 0.5).float().mean()) - (1 - 0.5**1.5)) < 0.01
    assert float(tau.mean()) > 0.55
    # Seeded: the same generator state gives the same draw.
    assert torch.equal(
        sample_training_tau(8, torch.Generator().manual_seed(3)),
        sample_training_tau(8, torch.Generator().manual_seed(3)),
    )


def test_noise_at_tau_one_and_target_points_from_actions_to_noise() -> None:
    g = torch.Generator().manual_seed(1)
    a, eps = torch.randn(2, 4, 7, generator=g), torch.randn(2, 4, 7, generator=g)
    torch.testing.assert_close(noisy_actions(a, eps, torch.ones(2)), eps)
    torch.testing.assert_close(noisy_actions(a, eps, torch.zeros(2)), a)
    tau = torch.tensor([0.3, 0.8])
    # d x_tau / d tau = eps - a: a finite difference of the interpolation.
    h = 1e-3
    fd = (noisy_actions(a, eps, tau + h) - noisy_actions(a, eps, tau - h)) / (2 * h)
    torch.testing.assert_close(fd, velocity_target(a, eps), atol=1e-3, rtol=0)


def test_euler_with_negative_dtau_takes_noise_to_actions() -> None:
    """With the exact conditional velocity eps - a, 10 Euler steps of dtau = -1/10 from the
    noise land on the actions, in both integrators: the sign convention end to end."""
    rng = np.random.default_rng(2)
    a = rng.standard_normal((1, 16, 7)).astype(np.float32)
    eps = rng.standard_normal((1, 16, 7)).astype(np.float32)
    v = eps - a
    seen: list[float] = []

    def field(x: np.ndarray, tau: float) -> np.ndarray:
        seen.append(tau)
        return v.copy()

    out = sample_chunk(eps, 10, field)
    np.testing.assert_allclose(out, a, atol=1e-5)
    assert seen == flow_times(10) and seen[0] == 1.0
    out_t = integrate_torch(
        torch.from_numpy(eps), 10, lambda x, t: (torch.from_numpy(v), None, None)
    )
    np.testing.assert_allclose(out_t.numpy(), a, atol=1e-5)
