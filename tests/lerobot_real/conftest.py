"""Fixtures of the tests against real LeRobot (tests/lerobot_real): a small demonstration
corpus and its ``cueflow export-lerobot`` output. Nothing here imports LeRobot, so the main
venv collects these tests and skips them."""

from __future__ import annotations

from pathlib import Path

import pytest
from export_corpus import FPS, LENGTHS, TASKS, demo

from cueflow_rt.cli import main
from cueflow_rt.sim.dataset import DatasetWriter
from cueflow_rt.sim.record import Demonstration


@pytest.fixture(scope="module")
def demos() -> list[Demonstration]:
    return [demo(i + 1, n, t) for i, (n, t) in enumerate(zip(LENGTHS, TASKS, strict=True))]


@pytest.fixture(scope="module")
def exported(demos: list[Demonstration], tmp_path_factory: pytest.TempPathFactory) -> Path:
    corpus = tmp_path_factory.mktemp("corpus")
    writer = DatasetWriter(corpus, fps=float(FPS), corpus="test")
    for d in demos:
        writer.add(d)
    writer.close()
    out = tmp_path_factory.mktemp("lerobot") / "ds"
    assert main(["export-lerobot", str(corpus), str(out)]) == 0
    return out
