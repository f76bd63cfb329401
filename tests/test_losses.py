"""The adapter's losses: InfoNCE by hand, same-target masking, spatial-shift negatives, the
regularizer and the shuffled-feature diagnostic."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F  # noqa: N812

from cueflow_rt.policy.data import Batch
from cueflow_rt.policy.errors import AugmentConfigError
from cueflow_rt.steer import AdapterConfig, CueAdapter
from cueflow_rt.steer.losses import (
    derangement,
    info_nce,
    modulation_regularizer,
    same_target_mask,
    steered_velocity,
)
from cueflow_rt.steer.objective import ContrastiveConfig, contrastive_terms
from cueflow_rt.steer.shifts import SHIFT_MAGNITUDES, shift_negatives
from cueflow_rt.steer.train import nearest_neighbour_swap

torch.set_num_threads(1)


def gaussian(rows: int, cols: int, r: int, c: int) -> torch.Tensor:
    rr, cc = torch.meshgrid(torch.arange(rows), torch.arange(cols), indexing="ij")
    return torch.exp(-((rr - r) ** 2 + (cc - c) ** 2) / 2.0).to(torch.float32)


def test_info_nce_matches_the_formula_by_hand() -> None:
    g = torch.Generator().manual_seed(0)
    a = F.normalize(torch.randn(3, 4, generator=g), dim=-1)
    p = F.normalize(torch.randn(3, 4, generator=g), dim=-1)
    neg = F.normalize(torch.randn(3, 2, 4, generator=g), dim=-1)
    t = 0.2
    exclude = torch.zeros(3, 3, dtype=torch.bool)
    exclude[0, 2] = True
    want = 0.0
    for i in range(3):
        terms = [math.exp(float(a[i] @ p[j]) / t) for j in range(3) if not exclude[i, j]]
        terms += [math.exp(float(a[i] @ neg[i, k]) / t) for k in range(2)]
        want += -math.log(math.exp(float(a[i] @ p[i]) / t) / sum(terms))
    got = info_nce(a, p, t, exclude, neg)
    assert abs(float(got) - want / 3) < 1e-5


def test_same_target_pairs_are_not_negatives() -> None:
    cue = torch.stack([gaussian(8, 8, 2, 2), gaussian(8, 8, 2, 2), gaussian(8, 8, 5, 5)])
    mask = same_target_mask(cue)
    assert mask.tolist() == [[False, True, False], [True, False, False], [False, False, False]]
    by_episode = same_target_mask(
        cue[[0, 2, 2]] * torch.tensor([1.0, 1.0, 0.5])[:, None, None], torch.tensor([4, 7, 7])
    )
    assert by_episode[1, 2] and by_episode[2, 1] and not by_episode[0, 1]
    # Two copies of one positive: unmasked, each is the other's "negative" at equal logit, so the
    # loss cannot drop below log 2; masked, a perfect match drives it to ~0.
    z = F.normalize(torch.tensor([[1.0, 0.0], [1.0, 0.0], [0.0, 1.0]]), dim=-1)
    unmasked = info_nce(z, z, 0.05)
    masked = info_nce(z, z, 0.05, mask)
    assert float(unmasked) > 0.6 * math.log(2) and float(masked) < 1e-6


def test_shift_negatives_follow_the_paper_rule() -> None:
    rows = cols = 16
    cues = torch.stack(
        [gaussian(rows, cols, 1, 14), gaussian(rows, cols, 8, 8), torch.zeros(rows, cols)]
    )
    neg, valid = shift_negatives(cues, 32, torch.Generator().manual_seed(0))
    assert neg.shape == (3, 32, rows, cols)
    assert valid[:2].all() and not valid[2].any()  # the zero cue has no peak to shift
    for b in range(2):
        pr, pc = divmod(int(cues[b].argmax()), cols)
        for k in range(32):
            qr, qc = divmod(int(neg[b, k].argmax()), cols)
            dr, dc = qr - pr, qc - pc
            assert abs(dr) in SHIFT_MAGNITUDES and abs(dc) in SHIFT_MAGNITUDES
            # A zero-padded translation of the cue by (dr, dc).
            want = np.zeros((rows, cols), dtype=np.float32)
            src = cues[b].numpy()
            for r in range(rows):
                for c in range(cols):
                    if 0 <= r - dr < rows and 0 <= c - dc < cols:
                        want[r, c] = src[r - dr, c - dc]
            np.testing.assert_array_equal(neg[b, k].numpy(), want)


def _centroid(cue: torch.Tensor) -> tuple[float, float]:
    rr, cc = torch.meshgrid(
        torch.arange(cue.shape[0], dtype=torch.float64),
        torch.arange(cue.shape[1], dtype=torch.float64),
        indexing="ij",
    )
    w = cue.double()
    return float((w * rr).sum() / w.sum()), float((w * cc).sum() / w.sum())


def test_sub_patch_shift_negatives_move_the_centroid_and_keep_the_peak() -> None:
    # Far from the border a bilinear shift moves the centroid by exactly (dr, dc), and each
    # negative is scaled back to the positive's peak, so peak height cannot give it away.
    rows = cols = 16
    cue = gaussian(rows, cols, 8, 7)[None]
    magnitudes = (0.5, 1.5)
    neg, valid = shift_negatives(cue, 64, torch.Generator().manual_seed(1), magnitudes)
    assert valid.all()
    r0, c0 = _centroid(cue[0])
    seen = set()
    for k in range(64):
        assert float(neg[0, k].max()) == pytest.approx(float(cue.max()), abs=1e-6)
        r, c = _centroid(neg[0, k])
        dr, dc = round(r - r0, 4), round(c - c0, 4)
        assert abs(dr) in magnitudes and abs(dc) in magnitudes
        seen.add((dr, dc))
    assert len(seen) == 16  # every signed pair drawn


def test_sub_patch_shifts_keep_the_peak_on_the_grid() -> None:
    # A peak on the last row can move up by 0.5 but not down: every negative stays on the grid.
    cue = gaussian(16, 16, 15, 0)[None]
    neg, valid = shift_negatives(cue, 32, torch.Generator().manual_seed(2), (0.5,))
    assert valid.all()
    for k in range(32):
        r, c = _centroid(neg[0, k])
        r0, c0 = _centroid(cue[0])
        assert r < r0 and c > c0


@pytest.mark.parametrize("magnitudes", [(), (0.0,), (-1.0,), (float("nan"),)])
def test_shift_magnitudes_must_be_positive(magnitudes: tuple[float, ...]) -> None:
    with pytest.raises(AugmentConfigError):
        shift_negatives(gaussian(16, 16, 8, 8)[None], 4, None, magnitudes)


def test_regularizer_and_steered_velocity() -> None:
    gamma = torch.tensor([[1.0, 2.0], [0.0, 0.0]])
    beta = torch.tensor([[0.0, 1.0], [3.0, 0.0]])
    assert float(modulation_regularizer(gamma, beta)) == pytest.approx(((1 + 4 + 1) + 9) / 2)
    v = torch.ones(2, 3, 2)
    out = steered_velocity(v, gamma, beta)
    assert out.shape == (2, 3, 2)
    assert out[0, 2].tolist() == [2.0, 4.0] and out[1, 0].tolist() == [4.0, 1.0]


def test_shuffled_feature_diagnostic_reveals_an_unused_feature() -> None:
    torch.manual_seed(0)
    config = AdapterConfig(feature_dim=12, action_dim=7, horizon=4, cue_grid=(16, 16))
    adapter = CueAdapter(config)
    cue = torch.stack([gaussian(16, 16, r, c) for r, c in [(3, 3), (12, 4), (8, 12), (4, 10)]])
    feature = torch.randn(4, 4, 12)
    g = torch.Generator().manual_seed(1)
    torch.set_grad_enabled(False)
    context = adapter.prepare(cue)
    uses = contrastive_terms(adapter, context, feature, cue, None, ContrastiveConfig(), g)
    assert float(uses["sp"]) != pytest.approx(float(uses["sp_shuffled"]))
    with torch.no_grad():  # P_a blind to the feature: shuffling it cannot change L_sp
        adapter.proj_action.net[0].weight[:, :12] = 0.0
    g = torch.Generator().manual_seed(1)
    blind = contrastive_terms(adapter, context, feature, cue, None, ContrastiveConfig(), g)
    assert float(blind["sp"]) == pytest.approx(float(blind["sp_shuffled"]), abs=1e-6)
    torch.set_grad_enabled(True)
    assert torch.all(derangement(5, torch.Generator().manual_seed(2)) != torch.arange(5))


def test_nearest_neighbour_swap_takes_a_different_target() -> None:
    cue = torch.stack([gaussian(8, 8, 1, 1), gaussian(8, 8, 1, 1), gaussian(8, 8, 6, 6)])
    batch = Batch(
        images=torch.zeros(3, 2, 3, 8, 8, dtype=torch.uint8),
        state=torch.tensor([[0.0], [0.1], [0.3]]),
        actions=torch.arange(3.0)[:, None, None].expand(3, 2, 1),
        cue=cue,
        episode=torch.tensor([0, 0, 1]),
        instructions=("a", "b", "c"),
        deploy_instructions=(None, None, None),
    )
    cue2, actions2, episode2 = nearest_neighbour_swap(batch, 1.0, torch.Generator().manual_seed(0))
    # 0 and 1 share a target, so both swap with 2; 2's nearest other-target sample is 1.
    assert actions2[:, 0, 0].tolist() == [2.0, 2.0, 1.0]
    assert episode2.tolist() == [1, 1, 0]
    assert torch.equal(cue2[0], cue[2])
    unchanged = nearest_neighbour_swap(batch, 0.0, torch.Generator().manual_seed(0))
    assert torch.equal(unchanged[1], batch.actions)
