"""Training-time phrasing noise for the base's instruction: the words that name the target stay,
the words around them are dropped and random phrasing words are put in.

Why: the fine-tuning corpora speak one sentence per bag (``pick up the black bag and put it into
the box``), and a base trained from scratch on them learns that sentence, not the word in it
that matters. Asked with another phrasing (a word it never trained, or the colour word at
another position), its prefix changes in ways no sample showed it. Word dropout and random
insertion (as in "EDA", Wei and Zou 2019, without the synonym step) move the target word
around and teach that the other words may be anything. No sentence of any evaluation pool is
used: the inserted words are drawn from :data:`PHRASING_WORDS`, the verbs, articles,
prepositions and politeness words of the tokenizer's vocabulary (which, by design, covers the
evaluation prompts' words too: the tokenizer maps every prompt the project knows to ids).

Per sample, with probability ``prob``: each phrasing word is dropped with probability
``DROP``, then ``0..MAX_INSERTED`` random phrasing words go in at random positions. Target
words (colours, materials, order numbers, "bag", "box") are never touched. Draws come from the
training loop's generator, so a resumed run draws the same.
"""

from __future__ import annotations

import torch

from cueflow_rt.policy.errors import AugmentConfigError

# The words that phrase a request without naming what it is about.
_PHRASING_TEXT = """
pick up grab take move put place drop give bring fetch deliver hand over carry lift get set
the a an and it its into in inside onto on to of for me please could you can then that this
"""
PHRASING_WORDS: tuple[str, ...] = tuple(_PHRASING_TEXT.split())
_PHRASING = frozenset(PHRASING_WORDS)
DROP = 0.3
MAX_INSERTED = 2


def check_prompt_noise(prob: float) -> None:
    if not 0.0 <= prob <= 1.0:
        raise AugmentConfigError(f"--prompt-noise is a probability, got {prob}")


def noisy_prompt(text: str, generator: torch.Generator) -> str:
    """One draw of the noise on ``text`` (lower-cased, split on spaces)."""
    words = text.lower().split()
    kept = [w for w in words if w not in _PHRASING or _uniform(generator) >= DROP]
    for _ in range(_below(MAX_INSERTED + 1, generator)):
        word = PHRASING_WORDS[_below(len(PHRASING_WORDS), generator)]
        kept.insert(_below(len(kept) + 1, generator), word)
    return " ".join(kept) if kept else text


def with_prompt_noise(prompts: list[str], prob: float, generator: torch.Generator) -> list[str]:
    """Each prompt, noised with probability ``prob`` (0: the list unchanged, no draws)."""
    if prob <= 0:
        return prompts
    return [noisy_prompt(p, generator) if _uniform(generator) < prob else p for p in prompts]


def _below(n: int, generator: torch.Generator) -> int:
    return int(torch.randint(0, n, (1,), generator=generator, device=generator.device))


def _uniform(generator: torch.Generator) -> float:
    return float(torch.rand(1, generator=generator, device=generator.device))


__all__ = ["PHRASING_WORDS", "check_prompt_noise", "noisy_prompt", "with_prompt_noise"]
