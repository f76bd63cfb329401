"""The demo's request on chosen seeds in the fast simulation: every seed gets its noise draws,
the first one seeded as the demo seeds it, a seed without the asked-for bag is a refusal, and
the report's expectation is the sum of the seeds' rates."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from cueflow_rt.eval import demo_seeds
from cueflow_rt.eval.demo_seeds import SeedResult, noise_seeds, report
from cueflow_rt.policy import CueflowVLA, tiny_base_config
from cueflow_rt.policy.checkpoint import save_base
from cueflow_rt.steer import AdapterConfig, CueAdapter
from cueflow_rt.steer.adapter import save_adapter

torch.set_num_threads(1)


def test_the_first_draw_is_the_demos_own_noise_seed() -> None:
    assert noise_seeds(8303, 3) == [8303, 1001, 1002]
    assert noise_seeds(12, 1) == [12]


def test_the_report_sums_the_seed_rates_and_lists_refusals() -> None:
    results = [
        SeedResult(1, "bag_order_2", (True, False)),
        SeedResult(2, None, ()),
        SeedResult(3, "bag_order_2", (True, True)),
    ]
    out = report(results, 2)
    assert out["expected_deliveries"] == pytest.approx(1.5)
    assert out["refused"] == [2] and out["seeds_asked"] == 2
    assert out["episodes"]["delivered"] == 3 and out["episodes"]["runs"] == 4  # type: ignore[index]


def test_a_tiny_pair_runs_every_draw_of_every_seed(tmp_path: Path) -> None:
    torch.manual_seed(0)
    base = CueflowVLA(tiny_base_config())
    save_base(tmp_path / "base", base)
    adapter = CueAdapter(AdapterConfig.for_policy(base.spec, base.config.cue_grid, "per_dim"))
    save_adapter(tmp_path / "adapter", adapter)
    out = tmp_path / "report.json"
    argv = ["--base", str(tmp_path / "base"), "--adapter", str(tmp_path / "adapter"),
            "--seeds", "12,1", "--draws", "2", "--max-steps", "8", "--out", str(out)]  # fmt: skip
    assert demo_seeds.main(argv) == 0
    written = json.loads(out.read_text())
    by_seed = {s["seed"]: s for s in written["seeds"]}
    assert len(by_seed[12]["delivered"]) == 2  # seed 12 holds an order-2 bag
    assert written["refused"] == [1] and by_seed[1]["target"] is None  # bags 3 and 1 only
    assert written["expected_deliveries"] == 0.0  # 8 steps deliver nothing


def test_bad_arguments_are_refused(tmp_path: Path) -> None:
    assert demo_seeds.main(["--base", str(tmp_path / "no"), "--adapter", str(tmp_path)]) == 2
    with pytest.raises(SystemExit):
        demo_seeds.main(["--base", "a", "--adapter", "b", "--seeds", "one"])
    with pytest.raises(SystemExit):
        demo_seeds.main(["--base", "a", "--adapter", "b", "--draws", "0"])
