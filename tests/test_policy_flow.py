"""Flow matching in the runtime's convention: training-time sampling and the Euler direction."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from cueflow_rt.integrate import sample_chunk
from cueflow_rt.policy.errors import FlowTimeConfigError
from cueflow_rt.policy.flow import (
    LOW_TAU_MAX,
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


def test_a_low_noise_share_moves_that_share_of_flow_times_to_the_action_end() -> None:
    n, share = 40_000, 0.3
    plain = sample_training_tau(n, torch.Generator().manual_seed(5))
    none = sample_training_tau(n, torch.Generator().manual_seed(5), low_share=0.0)
    assert torch.equal(plain, none)  # share 0 takes no further draws
    tau = sample_training_tau(n, torch.Generator().manual_seed(5), low_share=share)
    assert float(tau.min()) >= TAU_MIN and float(tau.max()) <= 1.0
    beta_low = ((LOW_TAU_MAX - TAU_MIN) / (1 - TAU_MIN)) ** 1.5  # Beta(1.5, 1)'s own mass there
    want = share + (1 - share) * beta_low
    assert abs(float((tau <= LOW_TAU_MAX).float().mean()) - want) < 0.01
    # The moved draws are uniform on [TAU_MIN, LOW_TAU_MAX]: half of them below its middle.
    moved = tau[tau != plain]
    middle = (TAU_MIN + LOW_TAU_MAX) / 2
    assert abs(float((moved < middle).float().mean()) - 0.5) < 0.02
    assert abs(len(moved) / n - share) < 0.01


@pytest.mark.parametrize("share", [-0.1, 1.01, float("nan")])
def test_a_low_noise_share_outside_zero_one_is_refused(share: float) -> None:
    with pytest.raises(FlowTimeConfigError, match="low-noise share"):
        sample_training_tau(4, None, low_share=share)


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


@pytest.mark.slow
def test_a_briefly_trained_base_samples_near_its_demonstrations(tmp_path: object) -> None:
    """End to end in the runtime's convention: train by flow matching, sample with the Rust
    integrator from tau = 1 to 0, compare with the demonstrated chunks. A sign or time slip
    anywhere leaves the error at or above the untrained model's."""
    from pathlib import Path

    from cueflow_rt.policy import WordTokenizer, collate_samples, sample_actions, tiny_base_config
    from cueflow_rt.policy.loop import LoopConfig
    from cueflow_rt.policy.synthetic import SyntheticFlowDataset
    from cueflow_rt.policy.train import BaseTrainConfig, train_base

    cfg = tiny_base_config()
    ds = SyntheticFlowDataset(cfg, episodes=16, frames_per_episode=4)
    batch = collate_samples([ds[i] for i in range(0, 64, 4)])
    obs = batch.observation(WordTokenizer(cfg.vocab, cfg.max_tokens))

    def sample_error(steps: int) -> float:
        loop = LoopConfig(steps=steps, batch_size=16, lr=2e-3, warmup_steps=20, save_every=10**6)
        model = train_base(ds, cfg, BaseTrainConfig(loop=loop), Path(str(tmp_path)) / f"s{steps}")
        noise = torch.randn(16, cfg.horizon, 7, generator=torch.Generator().manual_seed(0))
        with torch.no_grad():
            actions = sample_actions(model, model.encode_prefix(obs), noise)
        return float((model.unnormalize_actions(actions) - batch.actions).square().mean())

    untrained, trained = sample_error(1), sample_error(100)
    assert trained < 0.5 * untrained
