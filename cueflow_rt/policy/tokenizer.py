"""A word-level tokenizer with a fixed vocabulary: no hub, no training, the same ids forever.

The vocabulary covers the task's commands, the paper's prompt templates and paraphrases, the
colour, material and object words of the simulated corpora, and digits. Words outside it map to
``<unk>`` (setting III's novel phrasing partly does, which is the point of that setting). The
vocabulary is stored in every checkpoint's config, so a checkpoint never depends on this list
staying the same.
"""

from __future__ import annotations

import re
from collections.abc import Sequence

import torch

PAD, UNK = "<pad>", "<unk>"

_WORDS = """
pick up grab take move put place drop give bring fetch deliver hand over carry lift get set
the a an and it its into in inside onto on to of for me please could you can then that this
one ones with without from at by near next left right front back top bottom middle
bag bags box bin crate basket table shelf order number no tag tagged labelled labeled label
mark marked numbered id
black white red green blue yellow orange purple violet pink brown grey gray silver gold beige
cyan magenta navy teal olive maroon tan cream kraft crimson scarlet
plastic paper cloth fabric leather canvas transparent clear translucent metal wooden glossy
matte striped dotted small large big little tall short round square flat
cup mug bottle can block cube ball bowl plate box toy book phone apple banana carton jar
object item thing takeout package parcel food
zero two three four five six seven eight nine ten
0 1 2 3 4 5 6 7 8 9
"""


def _unique(words: Sequence[str]) -> tuple[str, ...]:
    seen: dict[str, None] = {}
    for w in words:
        seen.setdefault(w, None)
    return tuple(seen)


DEFAULT_VOCAB: tuple[str, ...] = (PAD, UNK, *_unique(_WORDS.split()))

_WORD = re.compile(r"[a-z]+|\d")  # digits one by one: "12" -> "1", "2"


class WordTokenizer:
    def __init__(self, vocab: Sequence[str] = DEFAULT_VOCAB, max_tokens: int = 16) -> None:
        if len(vocab) < 2 or vocab[0] != PAD or vocab[1] != UNK:
            raise ValueError("a vocabulary starts with <pad>, <unk>")
        if len(set(vocab)) != len(vocab):
            raise ValueError("duplicate words in the vocabulary")
        self.vocab = tuple(vocab)
        self.max_tokens = max_tokens
        self._ids = {w: i for i, w in enumerate(self.vocab)}

    @staticmethod
    def words(text: str) -> list[str]:
        return _WORD.findall(text.lower())

    def ids(self, text: str) -> list[int]:
        """Token ids of one text, truncated to ``max_tokens``."""
        unk = self._ids[UNK]
        return [self._ids.get(w, unk) for w in self.words(text)][: self.max_tokens]

    def __call__(self, texts: Sequence[str]) -> tuple[torch.Tensor, torch.Tensor]:
        """(ids (B, max_tokens) int64, mask (B, max_tokens) bool), padded on the right. An empty
        text keeps one ``<pad>`` position valid so attention always has a key."""
        ids = torch.zeros(len(texts), self.max_tokens, dtype=torch.int64)
        mask = torch.zeros(len(texts), self.max_tokens, dtype=torch.bool)
        for i, text in enumerate(texts):
            row = self.ids(text)
            if row:
                ids[i, : len(row)] = torch.tensor(row, dtype=torch.int64)
            mask[i, : max(1, len(row))] = True
        return ids, mask
