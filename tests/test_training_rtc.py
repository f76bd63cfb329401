"""Training-time real-time chunking: the delay draw, per-position flow time with a clean prefix,
the loss on the rest only, and at inference the committed leftover as the prefix with no
guidance (through both integrators, steered and unsteered, and through ``predict_rtc``)."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from cueflow_rt.policy import CueflowVLA, tiny_base_config
from cueflow_rt.policy.config import BaseConfig, config_from_dict, config_to_dict
from cueflow_rt.policy.data import Batch
from cueflow_rt.policy.errors import PrefixDriftError
from cueflow_rt.policy.flow import (
    PREFIX_FADE_ROWS,
    committed_positions,
    drifted_prefix_offsets,
    prefix_flow_times,
    sample_prefix_delays,
    velocity_target,
)
from cueflow_rt.policy.flow_loss import base_flow_loss, prefix_masked_mse
from cueflow_rt.policy.tokenizer import WordTokenizer
from cueflow_rt.steer import AdapterConfig, CueAdapter
from cueflow_rt.steer.predictor import ChunkPredictor
from cueflow_rt.steer.rtc import CommittedPrefix, RtcInputs
from cueflow_rt.steer.rtc_predict import predict_rtc
from cueflow_rt.steer.sampling import SteeredSampler, SteerOptions

torch.set_num_threads(1)


def test_delays_are_drawn_from_the_weights_reproducibly() -> None:
    g = torch.Generator().manual_seed(0)
    assert set(sample_prefix_delays(200, (0.0, 0.0, 1.0), g).tolist()) == {2}
    draws = sample_prefix_delays(4000, (1.0, 0.0, 3.0), torch.Generator().manual_seed(1))
    assert set(draws.tolist()) == {0, 2} and draws.dtype == torch.int64
    assert 0.70 < float((draws == 2).float().mean()) < 0.80  # 3 : 1
    again = sample_prefix_delays(4000, (1.0, 0.0, 3.0), torch.Generator().manual_seed(1))
    assert torch.equal(draws, again)


def test_the_prefix_has_flow_time_zero_and_the_rest_the_sample_time() -> None:
    committed = committed_positions(torch.tensor([0, 2, 3]), 5)
    assert committed.tolist() == [[False] * 5, [True, True] + [False] * 3, [True] * 3 + [False] * 2]
    tau = prefix_flow_times(torch.tensor([0.5, 0.7, 0.9]), committed)
    assert tau.shape == (3, 5)
    assert torch.equal(tau[1], torch.tensor([0.0, 0.0, 0.7, 0.7, 0.7]))
    assert torch.equal(tau[0], torch.full((5,), 0.5))


def test_bad_delay_weights_are_refused_and_the_field_round_trips() -> None:
    for weights in ((1.0,) * 10, (0.0, 0.0), (1.0, -1.0), (float("nan"),)):
        with pytest.raises(ValueError):
            tiny_base_config(rtc_prefix_delays=weights)
    config = tiny_base_config(rtc_prefix_delays=(1.0, 2.0, 1.0))
    assert config_from_dict(BaseConfig, config_to_dict(config)) == config
    old = config_to_dict(tiny_base_config())
    del old["rtc_prefix_delays"]  # a checkpoint written before the field: trained without
    assert config_from_dict(BaseConfig, old).rtc_prefix_delays == ()


def batch(config: BaseConfig, size: int = 3) -> Batch:
    g = torch.Generator().manual_seed(3)
    s = config.image_size
    return Batch(
        images=torch.randint(0, 255, (size, config.num_cameras, 3, s, s), generator=g).to(
            torch.uint8
        ),
        state=torch.randn(size, config.state_dim, generator=g),
        actions=torch.randn(size, config.horizon, config.action_dim, generator=g),
        cue=torch.zeros(size, *config.cue_grid),
        episode=torch.arange(size),
        instructions=("give me the red bag",) * size,
        deploy_instructions=(None,) * size,
    )


def test_the_loss_feeds_the_prefix_clean_and_ignores_its_velocity() -> None:
    torch.manual_seed(0)
    model = CueflowVLA(tiny_base_config(rtc_prefix_delays=(0.0, 0.0, 1.0)))  # d = 2 always
    tokenizer = WordTokenizer(model.config.vocab, model.config.max_tokens)
    b = batch(model.config)
    seen: list[tuple[torch.Tensor, torch.Tensor, torch.Tensor]] = []
    original = model.step

    def spy(prefix: Any, x: torch.Tensor, tau: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        v, feature = original(prefix, x, tau)
        seen.append((x.detach(), tau.detach(), v))
        return v, feature

    model.step = spy  # type: ignore[method-assign]
    loss, logs = base_flow_loss(model, tokenizer, b, torch.Generator().manual_seed(5))
    (x, tau, v) = seen[0]
    actions = model.normalize_actions(b.actions)
    torch.testing.assert_close(x[:, :2], actions[:, :2], rtol=0, atol=0)  # clean: tau = 0
    assert tau.shape == (3, model.config.horizon) and torch.all(tau[:, :2] == 0)
    assert torch.all(tau[:, 2:] > 0) and torch.all(tau[:, 2:] == tau[:, 2:3])
    assert logs["prefix_delay"] == 2.0
    # The loss on the positions after the prefix only: the prefix's velocity has no gradient.
    (grad,) = torch.autograd.grad(loss, v)
    assert torch.all(grad[:, :2] == 0) and torch.any(grad[:, 2:] != 0)
    noise = (x[:, 2:] - (1 - tau[:, 2:, None]) * actions[:, 2:]) / tau[:, 2:, None]
    by_hand = ((v[:, 2:] - velocity_target(actions[:, 2:], noise)) ** 2).mean()
    torch.testing.assert_close(loss, by_hand, rtol=1e-4, atol=1e-6)


def test_without_prefix_delays_the_loss_is_the_plain_one() -> None:
    torch.manual_seed(0)
    model = CueflowVLA(tiny_base_config())
    tokenizer = WordTokenizer(model.config.vocab, model.config.max_tokens)
    loss, logs = base_flow_loss(model, tokenizer, batch(model.config), torch.Generator())
    assert "prefix_delay" not in logs and torch.isfinite(loss)
    v, t = torch.randn(2, 4, 7), torch.randn(2, 4, 7)
    none = committed_positions(torch.tensor([0, 0]), 4)
    torch.testing.assert_close(prefix_masked_mse(v, t, none), torch.nn.functional.mse_loss(v, t))


def test_a_drifted_prefix_grows_with_each_row_and_the_free_rows_fade_back() -> None:
    delays = torch.tensor([0, 2, 5])
    offsets = drifted_prefix_offsets(delays, 12, 7, 0.1, torch.Generator().manual_seed(3))
    assert offsets.shape == (3, 12, 7)
    assert torch.all(offsets[0] == 0)  # no prefix, nothing to drift
    assert torch.all(offsets[:, :, 6] == 0)  # the gripper column is never drifted
    for b, d in ((1, 2), (2, 5)):
        v = offsets[b, 0]  # row 0 is off by one step's drift
        assert torch.any(v != 0)
        for i in range(d):
            torch.testing.assert_close(offsets[b, i], v * (i + 1))
        fades = [float(offsets[b, d + j, 0] / (v[0] * d)) for j in range(PREFIX_FADE_ROWS)]
        assert fades == pytest.approx([1 - (j + 1) / PREFIX_FADE_ROWS for j in range(4)])
        assert torch.all(offsets[b, d + PREFIX_FADE_ROWS - 1 :] == 0)
    again = drifted_prefix_offsets(delays, 12, 7, 0.1, torch.Generator().manual_seed(3))
    assert torch.equal(offsets, again)
    draws = drifted_prefix_offsets(torch.full((4000,), 1), 4, 7, 0.1, torch.Generator())
    assert float(draws[:, 0, :6].std()) == pytest.approx(0.1, rel=0.05)
    for bad in (-0.1, float("nan"), float("inf")):
        with pytest.raises(PrefixDriftError):
            drifted_prefix_offsets(delays, 12, 7, bad)


def test_the_loss_sees_the_drifted_prefix_and_learns_the_faded_rows() -> None:
    torch.manual_seed(0)
    model = CueflowVLA(tiny_base_config(rtc_prefix_delays=(0.0, 0.0, 1.0)))  # d = 2 always
    tokenizer = WordTokenizer(model.config.vocab, model.config.max_tokens)
    b = batch(model.config)
    seen: list[torch.Tensor] = []
    original = model.step

    def spy(prefix: Any, x: torch.Tensor, tau: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        seen.append(x.detach())
        return original(prefix, x, tau)

    model.step = spy  # type: ignore[method-assign]
    base_flow_loss(model, tokenizer, b, torch.Generator().manual_seed(5), prefix_drift=0.2)
    actions = model.normalize_actions(b.actions)
    fed = seen[0][:, :2]
    assert not torch.allclose(fed, actions[:, :2])  # the prefix given is not the clean one
    drift = fed[:, 0] - actions[:, 0]
    torch.testing.assert_close(fed[:, 1] - actions[:, 1], 2 * drift)
    assert torch.all(drift[:, 6] == 0)
    plain_loss, _ = base_flow_loss(model, tokenizer, b, torch.Generator().manual_seed(5))
    assert torch.equal(seen[1][:, :2], actions[:, :2])  # drift 0: the clean prefix, as before
    assert torch.isfinite(plain_loss)


def test_prefix_drift_needs_committed_prefixes(tmp_path: Path) -> None:
    from cueflow_rt import cli

    argv = [
        "train", "base", "--tiny", "--dataset", "synthetic:2", "--steps", "1", "--batch-size",
        "2", "--warmup-steps", "1", "--out", str(tmp_path / "b"), "--threads", "1",
    ]  # fmt: skip
    assert cli.main([*argv, "--rtc-prefix-drift", "0.05"]) == 2
    assert cli.main([*argv, "--rtc-prefix-delays", "1,1", "--rtc-prefix-drift", "-1"]) == 2
    assert not (tmp_path / "b").exists()
    ok = [*argv, "--rtc-prefix-delays", "1,1", "--rtc-prefix-drift", "0.05", "--save-every", "1"]
    assert cli.main(ok) == 0


def steered(config: BaseConfig) -> ChunkPredictor:
    torch.manual_seed(0)
    base = CueflowVLA(config)
    adapter = CueAdapter(AdapterConfig.for_policy(base.spec, config.cue_grid))
    for p in adapter.parameters():  # away from the zero init, so the modulation is not 0
        p.data.normal_(0.0, 0.05)
    return ChunkPredictor(base, adapter, seed=0)


def inputs(predictor: ChunkPredictor) -> tuple[Any, torch.Tensor, torch.Tensor, torch.Tensor]:
    c = predictor.base.config
    b = batch(c, 1)
    obs = b.observation(WordTokenizer(c.vocab, c.max_tokens))
    cue = torch.rand(1, *c.cue_grid)
    noise = torch.randn(1, c.horizon, c.action_dim, generator=torch.Generator().manual_seed(2))
    leftover = torch.randn(1, c.horizon, c.action_dim, generator=torch.Generator().manual_seed(4))
    return obs, cue, noise, leftover


@pytest.mark.parametrize("integrator", ["rust", "torch"])
def test_the_committed_prefix_is_kept_exactly_with_no_guidance(integrator: Any) -> None:
    predictor = steered(tiny_base_config(rtc_prefix_delays=(1.0, 1.0, 1.0)))
    obs, cue, noise, leftover = inputs(predictor)
    sampler = SteeredSampler(predictor.base, predictor.adapter, integrator)
    taus: list[torch.Tensor] = []
    original = predictor.base.step

    def spy(prefix: Any, x: torch.Tensor, tau: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        assert not torch.is_grad_enabled()  # no vector-Jacobian product: plain sampling's cost
        taus.append(tau)
        return original(prefix, x, tau)

    predictor.base.step = spy  # type: ignore[method-assign]
    n = predictor.base.config.num_steps
    out = sampler.sample(obs, cue, noise, n, SteerOptions(), committed=CommittedPrefix(leftover, 2))
    assert torch.equal(out[:, :2], leftover[:, :2])
    assert len(taus) == n and all(t.shape == (1, leftover.shape[1]) for t in taus)
    assert all(torch.all(t[:, :2] == 0) and torch.all(t[:, 2:] > 0) for t in taus)
    plain = sampler.sample(obs, cue, noise, n, SteerOptions())
    assert not torch.allclose(out[:, 2:], plain[:, 2:])  # the prefix conditions the rest


def test_a_committed_prefix_of_zero_rows_is_plain_sampling_bit_for_bit() -> None:
    predictor = steered(tiny_base_config(rtc_prefix_delays=(1.0, 1.0)))
    obs, cue, noise, leftover = inputs(predictor)
    sampler = predictor.sampler
    n = predictor.base.config.num_steps
    plain = sampler.sample(obs, cue, noise, n, SteerOptions())
    none = sampler.sample(
        obs, cue, noise, n, SteerOptions(), committed=CommittedPrefix(leftover, 0)
    )
    assert torch.equal(plain, none)
    with pytest.raises(ValueError, match="0 <= d < H"):
        CommittedPrefix(leftover, leftover.shape[1])


def test_predict_rtc_uses_the_prefix_for_a_base_trained_with_prefixes() -> None:
    trained = steered(tiny_base_config(rtc_prefix_delays=(1.0, 1.0, 1.0)))
    guided = steered(tiny_base_config())
    c = trained.base.config
    images = np.zeros((c.num_cameras, 3, c.image_size, c.image_size), np.uint8)
    state = np.zeros(c.state_dim, np.float32)
    cue = np.zeros(c.cue_grid, np.float32)
    leftover = np.linspace(-0.2, 0.2, 5 * 7, dtype=np.float32).reshape(5, 7)
    for predictor, trained_mode in ((trained, True), (guided, False)):
        calls = {"guided": 0}
        original = predictor.sampler._sample_guided

        def count(
            *args: Any, _original: Any = original, _calls: dict[str, int] = calls, **kwargs: Any
        ) -> torch.Tensor:
            _calls["guided"] += 1
            return _original(*args, **kwargs)  # type: ignore[no-any-return]

        predictor.sampler._sample_guided = count  # type: ignore[method-assign]
        chunk = predict_rtc(predictor, images, state, "give me the red bag", cue, leftover, 2, 4)
        assert chunk.shape == (c.horizon, 7)
        assert calls["guided"] == (0 if trained_mode else 1)
        if trained_mode:  # the committed rows come back as the robot's plan (raw units)
            np.testing.assert_allclose(chunk[:2], leftover[:2], atol=1e-5)
            # A delay past what training drew (at most 2 here) commits only 2 rows.
            longer = predict_rtc(
                predictor, images, state, "give me the red bag", cue, leftover, 4, 4
            )
            np.testing.assert_allclose(longer[:2], leftover[:2], atol=1e-5)
            assert not np.allclose(longer[2], leftover[2], atol=1e-3)


def test_guided_and_committed_sampling_are_exclusive() -> None:
    predictor = steered(replace(tiny_base_config(), rtc_prefix_delays=(1.0,)))
    obs, cue, noise, leftover = inputs(predictor)
    with pytest.raises(ValueError, match="pick one"):
        predictor.sampler.sample(
            obs,
            cue,
            noise,
            2,
            SteerOptions(),
            RtcInputs(leftover, 1, 2),
            CommittedPrefix(leftover, 1),
        )


def test_train_base_with_prefix_delays_records_them_in_the_checkpoint(tmp_path: Path) -> None:
    from cueflow_rt import cli
    from cueflow_rt.policy.checkpoint import load_base

    out = tmp_path / "base"
    argv = [
        "train", "base", "--tiny", "--dataset", "synthetic:2", "--rtc-prefix-delays", "1,2,1",
        "--steps", "2", "--batch-size", "2", "--warmup-steps", "1", "--save-every", "2",
        "--out", str(out), "--threads", "1",
    ]  # fmt: skip
    assert cli.main(argv) == 0
    assert load_base(out).config.rtc_prefix_delays == (1.0, 2.0, 1.0)
    with pytest.raises(SystemExit):
        cli.main([*argv[:5], "--rtc-prefix-delays", "one,two", *argv[7:]])


def test_the_server_declares_the_mode_its_base_was_trained_for() -> None:
    from cueflow_rt.grounding import OfflineBackend
    from cueflow_rt.runtime.service import CueSteeredPolicy

    trained = CueSteeredPolicy(
        steered(tiny_base_config(rtc_prefix_delays=(1.0, 3.0))), OfflineBackend()
    )
    assert trained.action_spec.extras["rtc_mode"] == "trained"
    assert trained.action_spec.extras["rtc_prefix_delays"] == [1.0, 3.0]
    guided = CueSteeredPolicy(steered(tiny_base_config()), OfflineBackend())
    assert guided.action_spec.extras["rtc_mode"] == "guided"


# ---- the adapter on a base trained with committed prefixes -------------------------------------


def test_the_adapter_loss_feeds_the_base_a_clean_prefix_and_skips_it() -> None:
    from cueflow_rt.steer.train import AdapterTrainConfig, adapter_batch_loss

    torch.manual_seed(0)
    model = CueflowVLA(tiny_base_config(rtc_prefix_delays=(0.0, 0.0, 1.0)))  # d = 2 always
    c = model.config
    adapter = CueAdapter(AdapterConfig.for_policy(model.spec, c.cue_grid, "per_position"))
    tokenizer = WordTokenizer(c.vocab, c.max_tokens)
    b = batch(c)
    seen: list[tuple[torch.Tensor, torch.Tensor]] = []
    original = model.step

    def spy(prefix: Any, x: torch.Tensor, tau: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        seen.append((x, tau))
        return original(prefix, x, tau)

    model.step = spy  # type: ignore[method-assign]
    config = AdapterTrainConfig(prefix_delays=c.rtc_prefix_delays, generic_prompt_prob=0.0)

    def loss_for(actions: torch.Tensor) -> torch.Tensor:
        g = torch.Generator().manual_seed(3)
        return adapter_batch_loss(model, adapter, tokenizer, replace(b, actions=actions), g,
                                  config, c.num_visual_tokens)[0]  # fmt: skip

    loss = loss_for(b.actions)
    x, tau = seen[0]
    torch.testing.assert_close(x[:, :2], model.normalize_actions(b.actions)[:, :2])
    assert tau.shape == (3, c.horizon) and torch.all(tau[:, :2] == 0) and torch.all(tau[:, 2:] > 0)
    plain = AdapterTrainConfig(generic_prompt_prob=0.0)
    g = torch.Generator().manual_seed(3)
    plain_loss = adapter_batch_loss(model, adapter, tokenizer, b, g, plain, c.num_visual_tokens)[0]
    assert seen[-1][1].shape == (3,)  # without prefixes: one flow time per sample
    assert not torch.isclose(loss, plain_loss)


def test_the_adapter_flow_loss_leaves_the_committed_rows_out() -> None:
    from cueflow_rt.steer.objective import LossWeights, adapter_objective

    torch.manual_seed(0)
    c = tiny_base_config()
    spec = CueflowVLA(c).spec
    adapter = CueAdapter(AdapterConfig.for_policy(spec, c.cue_grid, "per_position"))
    for p in adapter.parameters():
        p.data.normal_(0.0, 0.05)
    h, dim = c.horizon, c.action_dim
    velocity, target = torch.randn(3, h, dim), torch.randn(3, h, dim)
    feature = torch.randn(3, h, spec.feature_dim)
    committed = committed_positions(torch.tensor([2, 2, 2]), h)
    flow_only = LossWeights(sp=0.0, res=0.0, reg=0.0)
    cue = torch.rand(3, *c.cue_grid)

    def flow(target: torch.Tensor) -> float:
        _, metrics = adapter_objective(adapter, velocity=velocity, feature=feature,
                                       tau=torch.full((3,), 0.5), target=target,
                                       cue=cue, episode=None,
                                       weights=flow_only, committed=committed)  # fmt: skip
        return metrics["flow"]

    moved_prefix, moved_free = target.clone(), target.clone()
    moved_prefix[:, :2] += 5.0
    moved_free[:, 2:] += 5.0
    assert flow(moved_prefix) == pytest.approx(flow(target))
    assert flow(moved_free) > flow(target) + 1.0


def test_the_adapter_trainer_trains_on_committed_prefixes_of_a_base_that_has_them(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from cueflow_rt import cli

    run = ["--dataset", "synthetic:2", "--steps", "2", "--batch-size", "4", "--warmup-steps", "1",
           "--threads", "1"]  # fmt: skip
    plain_base, rtc_base = tmp_path / "plain", tmp_path / "rtc"
    assert cli.main(["train", "base", "--tiny", *run, "--out", str(plain_base)]) == 0
    assert cli.main(["train", "base", "--tiny", *run, "--out", str(rtc_base),
                     "--rtc-prefix-delays", "0,1,1"]) == 0  # fmt: skip
    capsys.readouterr()
    refused = ["train", "adapter", *run, "--base", str(plain_base), "--committed-prefixes"]
    assert cli.main([*refused, "--out", str(tmp_path / "a0")]) == 2
    assert "rtc_prefix_delays" in capsys.readouterr().err
    adapter = ["train", "adapter", *run, "--base", str(rtc_base), "--seed", "0"]
    assert cli.main([*adapter, "--out", str(tmp_path / "a1")]) == 0
    assert cli.main([*adapter, "--out", str(tmp_path / "a2"), "--committed-prefixes"]) == 0
    from cueflow_rt.steer.adapter import load_adapter

    one, two = (load_adapter(tmp_path / n).state_dict() for n in ("a1", "a2"))
    assert any(not torch.equal(one[k], two[k]) for k in one)
