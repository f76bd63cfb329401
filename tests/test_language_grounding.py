"""Language grounding: the auxiliary loss that makes the base's prefix find the named bag."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from cueflow_rt.policy.config import BaseConfig, tiny_base_config
from cueflow_rt.policy.data import Batch, FlowSample, collate_samples
from cueflow_rt.policy.grounding_head import GroundingHead, PrefixTap
from cueflow_rt.policy.language_grounding import grounded_samples, language_grounding_loss
from cueflow_rt.policy.model import CueflowVLA
from cueflow_rt.policy.tokenizer import WordTokenizer
from cueflow_rt.policy.train import BaseTrainConfig

COLOURS = {"red": (220, 30, 30), "green": (30, 200, 40)}
GENERIC = "pick up the bag and put it into the box"
STEPS = 400


def _sample(config: BaseConfig, rng: np.random.Generator, named: str) -> FlowSample:
    """A red and a green square at random cells; the instruction names one, the cue marks it.
    Nothing in the image says which one is meant."""
    rows, cols = config.cue_grid
    cells = rng.choice(rows * cols, size=2, replace=False)
    images = np.full((config.num_cameras, 3, config.image_size, config.image_size), 40, np.uint8)
    p = config.cue_patch
    where = {}
    for word, cell in zip(COLOURS, cells, strict=True):
        r, c = divmod(int(cell), cols)
        images[0, :, r * p : (r + 1) * p, c * p : (c + 1) * p] = np.array(COLOURS[word])[
            :, None, None
        ]
        where[word] = (r, c)
    cue = np.zeros((rows, cols), np.float32)
    cue[where[named]] = 1.0
    state = np.zeros(config.state_dim, np.float32)
    state[-1] = 0.07  # the gripper open
    return FlowSample(
        images=images,
        state=state,
        instruction=f"pick up the {named} bag and put it into the box",
        actions=np.zeros((config.horizon, config.action_dim), np.float32),
        cue=cue,
        episode=0,
        deploy_instruction=GENERIC,
    )


def _batch(config: BaseConfig, rng: np.random.Generator, n: int) -> Batch:
    return collate_samples([_sample(config, rng, str(rng.choice(list(COLOURS)))) for _ in range(n)])


def test_only_named_prompts_with_an_open_gripper_count() -> None:
    config = tiny_base_config()
    batch = _batch(config, np.random.default_rng(0), 4)
    state = batch.state.clone()
    state[3, -1] = 0.01  # closed on its bag: the first frame's cue no longer marks it
    batch = replace(batch, state=state)
    prompts = [batch.instructions[0], GENERIC, batch.instructions[2], batch.instructions[3]]
    assert grounded_samples(batch, prompts).tolist() == [True, False, True, False]
    # A sample whose own instruction is the generic prompt names no bag either.
    generic_own = replace(batch, instructions=(GENERIC,) * 4)
    assert not grounded_samples(generic_own, [GENERIC] * 4).any()


@pytest.mark.slow
def test_the_grounding_loss_teaches_the_prefix_to_read_the_colour_word() -> None:
    """Trained a few hundred steps, the head finds the square the word names in held-out
    images, and moves to the other square when the other colour is named."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # one thread: the same float sums, so the same run, everywhere
    try:
        hits, moves, trials = _train_and_probe()
    finally:
        torch.set_num_threads(threads)
    assert hits >= 0.75 * trials and moves >= 0.6 * trials, (hits, moves)


def _train_and_probe() -> tuple[int, int, int]:
    torch.manual_seed(0)
    config = tiny_base_config()
    model = CueflowVLA(config)
    head = GroundingHead(config)
    tap = PrefixTap(model)
    tokenizer = WordTokenizer(config.vocab, config.max_tokens)
    train_config = BaseTrainConfig(generic_prompt_prob=0.0)
    params = [*model.parameters(), *head.parameters()]
    optimizer = torch.optim.Adam(params, lr=2e-3)
    rng, g = np.random.default_rng(1), torch.Generator().manual_seed(1)
    for _ in range(STEPS):
        loss, _ = language_grounding_loss(
            model, head, tap, tokenizer, _batch(config, rng, 16), g, train_config, weight=1.0
        )
        optimizer.zero_grad()
        loss.backward()  # type: ignore[no-untyped-call]
        optimizer.step()

    test = np.random.default_rng(99)
    hits = moves = 0
    trials = 40
    with torch.no_grad():
        for _ in range(trials):
            named = str(test.choice(list(COLOURS)))
            sample = _sample(config, test, named)
            other = next(w for w in COLOURS if w != named)
            found = []
            for word in (named, other):
                batch = collate_samples([sample])
                text = f"pick up the {word} bag and put it into the box"
                model.prefix(batch.observation(tokenizer, [text]))
                assert tap.memory is not None
                found.append(int(head(tap.memory)[0].flatten().argmax()))
            hits += found[0] == int(np.argmax(sample["cue"]))
            moves += found[0] != found[1]
    tap.close()
    return hits, moves, trials


def test_a_batch_of_generic_prompts_adds_no_grounding_term() -> None:
    config = tiny_base_config()
    model, head = CueflowVLA(config), GroundingHead(config)
    tap = PrefixTap(model)
    batch = _batch(config, np.random.default_rng(2), 4)
    batch = replace(batch, instructions=(GENERIC,) * 4)
    _, metrics = language_grounding_loss(
        model, head, tap, WordTokenizer(config.vocab, config.max_tokens), batch,
        torch.Generator().manual_seed(0), BaseTrainConfig(), weight=1.0,
    )  # fmt: skip
    assert metrics["grounding"] == 0.0 and metrics["loss"] == pytest.approx(metrics["flow"])
    tap.close()


def test_train_base_saves_and_resumes_the_head(tmp_path: Path) -> None:
    from cueflow_rt import cli

    argv = ["train", "base", "--tiny", "--dataset", "synthetic:2", "--batch-size", "4",
            "--warmup-steps", "1", "--save-every", "2", "--threads", "1",
            "--language-grounding", "0.5", "--out", str(tmp_path / "run")]  # fmt: skip
    assert cli.main([*argv, "--steps", "2"]) == 0
    head_file = tmp_path / "run" / "grounding_head.safetensors"
    first = head_file.read_bytes()
    assert cli.main([*argv, "--steps", "4"]) == 0  # resumes with the saved head
    assert head_file.read_bytes() != first
