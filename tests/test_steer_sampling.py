"""Steered sampling: the Rust integrator and the torch loop give the same chunk, with the
per-chunk strength, per-step weights and the RTC mask; the phase schedule of the strength."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import torch

from cueflow_rt.policy import CueflowVLA, WordTokenizer, collate_samples, tiny_base_config
from cueflow_rt.policy.synthetic import SyntheticFlowDataset
from cueflow_rt.steer import (
    AdapterConfig,
    ConstantStrength,
    CueAdapter,
    PhaseSchedule,
    SteeredSampler,
    SteerOptions,
)
from cueflow_rt.steer.config import ModulationForm
from cueflow_rt.steer.schedule import batch_strength

torch.set_num_threads(1)


def steered_pair(
    form: ModulationForm,
) -> tuple[SteeredSampler, SteeredSampler, object, torch.Tensor]:
    torch.manual_seed(0)
    cfg = tiny_base_config()
    base = CueflowVLA(cfg).eval()
    adapter = CueAdapter(AdapterConfig.for_policy(base.spec, cfg.cue_grid, form)).eval()
    with torch.no_grad():  # a trained-looking head: modulation of order 0.1-1
        adapter.film.out.weight.normal_(0.0, 0.3, generator=torch.Generator().manual_seed(1))
        adapter.film.out.bias.normal_(0.0, 0.1, generator=torch.Generator().manual_seed(2))
    ds = SyntheticFlowDataset(cfg, episodes=3, frames_per_episode=1)
    batch = collate_samples([ds[i] for i in range(3)])
    obs = batch.observation(WordTokenizer(cfg.vocab, cfg.max_tokens))
    rust = SteeredSampler(base, adapter, "rust")  # type: ignore[arg-type]
    torch_loop = SteeredSampler(base, adapter, "torch")  # type: ignore[arg-type]
    return rust, torch_loop, obs, batch.cue


OPTIONS = {
    "plain": SteerOptions(),
    "strength": SteerOptions(strength=torch.tensor([0.0, 0.5, 1.5])),
    "scalar_strength_weights": SteerOptions(
        strength=0.7, step_weights=torch.linspace(1.0, 0.1, 10)
    ),
    "rtc_mask": SteerOptions(
        strength=torch.tensor([1.0, 0.3, 2.0]),
        step_weights=torch.linspace(0.5, 1.5, 10),
        mask=torch.tensor([0.0, 0.0, 0.5] + [1.0] * 5),
    ),
}


@pytest.mark.parametrize("form", ["per_dim", "per_position"])
@pytest.mark.parametrize("case", list(OPTIONS))
def test_rust_and_torch_integrators_agree(form: ModulationForm, case: str) -> None:
    rust, torch_loop, obs, cue = steered_pair(form)
    noise = torch.randn(3, 8, 7, generator=torch.Generator().manual_seed(3))
    noise_before = noise.clone()
    a = rust.sample(obs, cue, noise, options=OPTIONS[case])  # type: ignore[arg-type]
    b = torch_loop.sample(obs, cue, noise, options=OPTIONS[case])  # type: ignore[arg-type]
    assert a.dtype == b.dtype == torch.float32
    assert float((a - b).abs().max()) <= 1e-5
    assert torch.equal(noise, noise_before)
    # The modulation is not a no-op in this test (otherwise agreement would be trivial).
    unsteered = SteeredSampler(rust.policy, None, "rust").sample(obs, None, noise)  # type: ignore[arg-type]
    assert float((a - unsteered).abs().max()) > 1e-2


def test_zero_strength_and_masked_positions_follow_the_frozen_flow() -> None:
    rust, _, obs, cue = steered_pair("per_dim")
    noise = torch.randn(3, 8, 7, generator=torch.Generator().manual_seed(4))
    frozen = SteeredSampler(rust.policy, None, "rust").sample(obs, None, noise)  # type: ignore[arg-type]
    off = rust.sample(obs, cue, noise, options=SteerOptions(strength=0.0))  # type: ignore[arg-type]
    assert torch.equal(off, frozen)
    half = rust.sample(
        obs, cue, noise, options=SteerOptions(strength=torch.tensor([0.0, 1.0, 0.0]))
    )  # type: ignore[arg-type]
    assert torch.equal(half[0], frozen[0]) and torch.equal(half[2], frozen[2])
    assert not torch.equal(half[1], frozen[1])


def test_phase_schedule_lowers_strength_near_the_target() -> None:
    s = PhaseSchedule(near=0.03, far=0.15, min_strength=0.3, max_strength=1.0)
    target = np.array([0.4, 0.0, 0.1])
    far = s(target + np.array([0.5, 0, 0]), target)
    near = s(target + np.array([0.01, 0, 0]), target)
    assert far == pytest.approx(1.0) and near == pytest.approx(0.3)
    distances = np.linspace(0.0, 0.3, 31)
    values = [s.strength_at(float(d)) for d in distances]
    assert all(b >= a for a, b in itertools.pairwise(values))
    assert 0.3 < s.strength_at(0.09) < 1.0
    assert ConstantStrength(0.8)(target, target) == 0.8
    batch = batch_strength(
        s, np.stack([target, target + np.array([0.3, 0, 0])]), np.stack([target, target])
    )
    assert batch.dtype == np.float32 and batch.tolist() == pytest.approx([0.3, 1.0])
    with pytest.raises(ValueError):
        PhaseSchedule(near=0.2, far=0.1)
