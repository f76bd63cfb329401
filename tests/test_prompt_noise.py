"""Phrasing noise on the base's training prompts keeps the words that name the target."""

from __future__ import annotations

import pytest
import torch

from cueflow_rt.policy.errors import AugmentConfigError
from cueflow_rt.policy.prompt_noise import (
    PHRASING_WORDS,
    check_prompt_noise,
    noisy_prompt,
    with_prompt_noise,
)
from cueflow_rt.policy.tokenizer import DEFAULT_VOCAB

COMMAND = "pick up the black bag and put it into the box"


def test_the_target_words_stay_in_order_and_only_phrasing_words_change() -> None:
    g = torch.Generator().manual_seed(0)
    seen = set()
    for _ in range(200):
        noisy = noisy_prompt(COMMAND, g)
        seen.add(noisy)
        content = [w for w in noisy.split() if w not in PHRASING_WORDS]
        assert content == ["black", "bag", "box"]
    assert len(seen) > 50  # the phrasing really varies


def test_every_phrasing_word_is_in_the_vocabulary() -> None:
    assert set(PHRASING_WORDS) <= set(DEFAULT_VOCAB)
    assert not {"black", "plastic", "red", "bag", "box", "2", "two"} & set(PHRASING_WORDS)


def test_probability_zero_changes_nothing_and_draws_nothing() -> None:
    g = torch.Generator().manual_seed(3)
    state = g.get_state()
    assert with_prompt_noise([COMMAND] * 4, 0.0, g) == [COMMAND] * 4
    assert torch.equal(g.get_state(), state)


def test_the_same_generator_seed_draws_the_same_prompts() -> None:
    a = with_prompt_noise([COMMAND] * 16, 0.5, torch.Generator().manual_seed(7))
    b = with_prompt_noise([COMMAND] * 16, 0.5, torch.Generator().manual_seed(7))
    assert a == b and COMMAND in a and any(p != COMMAND for p in a)


@pytest.mark.parametrize("prob", [-0.1, 1.5])
def test_a_probability_outside_0_1_is_a_typed_error(prob: float) -> None:
    with pytest.raises(AugmentConfigError):
        check_prompt_noise(prob)
