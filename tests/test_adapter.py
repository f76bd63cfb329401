"""The cue adapter: zero-init identity (bit-exact), both modulation forms, per-chunk cue
encoding, and a frozen base under adapter training."""

from __future__ import annotations

import pytest
import torch

from cueflow_rt.policy import (
    CueflowVLA,
    Observation,
    WordTokenizer,
    collate_samples,
    tiny_base_config,
)
from cueflow_rt.policy.data import Batch
from cueflow_rt.policy.loop import LoopConfig
from cueflow_rt.policy.synthetic import SyntheticFlowDataset
from cueflow_rt.steer import AdapterConfig, CueAdapter, SteeredSampler, SteerOptions
from cueflow_rt.steer.config import ModulationForm
from cueflow_rt.steer.train import AdapterTrainConfig, train_adapter

torch.set_num_threads(1)
FORMS: list[ModulationForm] = ["per_dim", "per_position"]


def tiny(form: ModulationForm = "per_dim") -> tuple[CueflowVLA, CueAdapter, Batch, Observation]:
    torch.manual_seed(0)
    cfg = tiny_base_config()
    base = CueflowVLA(cfg).eval()
    adapter = CueAdapter(AdapterConfig.for_policy(base.spec, cfg.cue_grid, form)).eval()
    ds = SyntheticFlowDataset(cfg, episodes=3, frames_per_episode=1)
    batch = collate_samples([ds[i] for i in range(3)])
    return base, adapter, batch, batch.observation(WordTokenizer(cfg.vocab, cfg.max_tokens))


def perturb(adapter: CueAdapter, scale: float = 0.3) -> None:
    g = torch.Generator().manual_seed(5)
    with torch.no_grad():
        w = adapter.film.out.weight
        w.copy_(scale * torch.randn(w.shape, generator=g))


@pytest.mark.parametrize("form", FORMS)
@pytest.mark.parametrize("integrator", ["rust", "torch"])
def test_untrained_adapter_is_the_identity_bit_exact(form: ModulationForm, integrator: str) -> None:
    base, adapter, batch, obs = tiny(form)
    noise = torch.randn(3, base.spec.horizon, base.spec.action_dim)
    frozen = SteeredSampler(base, None, integrator).sample(obs, None, noise)  # type: ignore[arg-type]
    steered_sampler = SteeredSampler(base, adapter, integrator)  # type: ignore[arg-type]
    steered = steered_sampler.sample(obs, batch.cue, noise)
    assert torch.equal(steered, frozen)
    options = SteerOptions(
        strength=torch.tensor([0.5, 1.0, 2.0]), step_weights=torch.linspace(1, 0.2, 10)
    )
    assert torch.equal(steered_sampler.sample(obs, batch.cue, noise, options=options), frozen)
    # ...and the same adapter with a non-zero head does steer (the test can fail).
    perturb(adapter)
    assert not torch.allclose(steered_sampler.sample(obs, batch.cue, noise), frozen)


@pytest.mark.parametrize("form", FORMS)
def test_modulation_shapes_per_form(form: ModulationForm) -> None:
    base, adapter, batch, obs = tiny(form)
    perturb(adapter)
    prefix = base.encode_prefix(obs)
    x = torch.randn(3, base.spec.horizon, base.spec.action_dim)
    _, feature = base.step(prefix, x, torch.full((3,), 0.5))
    context = adapter.prepare(batch.cue, [0.5])
    gamma, beta = adapter.modulation(context, feature, 0.5)
    want = (3, 7) if form == "per_dim" else (3, base.spec.horizon, 7)
    assert gamma.shape == want and beta.shape == want
    if form == "per_position":
        assert not torch.allclose(gamma[:, 0], gamma[:, 1])  # positions really differ
    # The cached time term equals the one computed from a tensor tau.
    g2, b2 = adapter.modulation(context, feature, torch.full((3,), 0.5))
    torch.testing.assert_close(gamma, g2)
    torch.testing.assert_close(beta, b2)


def test_cue_is_encoded_once_per_chunk_not_per_step() -> None:
    base, adapter, batch, obs = tiny()
    calls: list[int] = []
    adapter.encoder.register_forward_hook(lambda m, i, o: calls.append(int(i[0].shape[0])))
    cue_term_calls: list[int] = []
    adapter.film.cue_in.register_forward_hook(lambda m, i, o: cue_term_calls.append(1))
    noise = torch.randn(3, base.spec.horizon, base.spec.action_dim)
    for integrator in ("rust", "torch"):
        sampler = SteeredSampler(base, adapter, integrator)  # type: ignore[arg-type]
        calls.clear()
        cue_term_calls.clear()
        first = sampler.sample(obs, batch.cue, noise, num_steps=10)
        # E(h) once for the batch of 3 and E(0) once (cached with the flow times; the previous
        # round ended with N = 5): once per chunk, not per step.
        assert calls == [3, 1]
        assert cue_term_calls == [1]
        # The same cue again (an episode grounded once): the context is reused.
        again = sampler.sample(obs, batch.cue, noise, num_steps=10)
        assert torch.equal(first, again)
        assert calls == [3, 1] and cue_term_calls == [1]
        # A new cue or another N is a new context.
        sampler.sample(obs, batch.cue.flip(1), noise, num_steps=10)
        sampler.sample(obs, batch.cue.flip(1), noise, num_steps=5)
        assert cue_term_calls == [1, 1, 1]
    # A change of the weights (an optimizer step, load_state_dict) recomputes E(0) and E(h).
    calls.clear()
    with torch.no_grad():
        adapter.encoder.out.bias.add_(0.1)
    sampler.sample(obs, batch.cue, noise)
    assert calls == [3, 1]
    # Under autograd (training) E(h) and E(0) go through the encoder together, once.
    calls.clear()
    adapter.prepare(batch.cue)
    assert calls == [6]


def test_cached_constants_equal_fresh_ones() -> None:
    _, adapter, batch, _ = tiny()
    perturb(adapter)
    taus = [1.0, 0.5]
    fresh = adapter.prepare(batch.cue, taus)
    with torch.no_grad():
        cached = adapter.prepare(batch.cue, taus)
        cached_again = adapter.prepare(batch.cue, taus)
    for t in taus:
        torch.testing.assert_close(cached.step_terms[t], fresh.step_terms[t].detach())
        assert torch.equal(cached.step_terms[t], cached_again.step_terms[t])
    torch.testing.assert_close(cached.encoded_zero, fresh.encoded_zero.detach())


def test_residual_cue_of_the_zero_cue_is_zero() -> None:
    _, adapter, batch, _ = tiny()
    context = adapter.prepare(torch.zeros_like(batch.cue))
    assert torch.equal(context.residual, torch.zeros_like(context.residual))
    assert not torch.equal(adapter.prepare(batch.cue).residual, context.residual)


def test_only_the_adapter_trains_and_the_base_stays_frozen(tmp_path: object) -> None:
    from pathlib import Path

    base, adapter_template, _, _ = tiny()
    cfg = base.config
    before = {k: v.clone() for k, v in base.state_dict().items()}
    base.train()  # training must put the base back in eval mode and freeze it
    ds = SyntheticFlowDataset(cfg, episodes=4, frames_per_episode=2)
    train_config = AdapterTrainConfig(
        loop=LoopConfig(steps=4, batch_size=4, lr=1e-2, warmup_steps=1, save_every=100),
        swap_prob=0.5,
        visual_mask_prob=0.3,
    )
    adapter = train_adapter(
        ds,
        base,
        WordTokenizer(cfg.vocab, cfg.max_tokens),
        adapter_template.config,
        train_config,
        Path(str(tmp_path)) / "adapter",
        num_visual_tokens=cfg.num_visual_tokens,
    )
    assert not base.training
    for name, p in base.named_parameters():
        assert p.grad is None, name
        assert not p.requires_grad, name
    after = base.state_dict()
    assert all(torch.equal(before[k], after[k]) for k in before)
    # The adapter did move, starting with the zero-initialized output layer.
    assert adapter.film.out.weight.abs().sum() > 0


def test_adapter_size() -> None:
    from cueflow_rt.policy import BaseConfig
    from cueflow_rt.policy.model import count_parameters

    base = CueflowVLA(BaseConfig())
    adapter = CueAdapter(AdapterConfig.for_policy(base.spec, BaseConfig().cue_grid))
    n_adapter, n_base = count_parameters(adapter), count_parameters(base)
    assert adapter.deployment_parameters() < n_adapter < 0.1 * n_base
