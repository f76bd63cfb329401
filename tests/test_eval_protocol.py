"""The evaluation protocol: the paper's 24 episodes per setting, the seeded random mode, oracle
labels, resumption, workers, and the cue-swap and reactivity tests (with the scripted expert)."""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from cueflow_rt.eval import runner
from cueflow_rt.eval.cli import eval_main, methods_from_args, parser
from cueflow_rt.eval.episode import EpisodeRecord, EpisodeSpec, EvalTest
from cueflow_rt.eval.methods import MethodSpec
from cueflow_rt.eval.protocol import (
    PAPER_TASKS,
    TAG_PROMPTS,
    build_plan,
    fill_prompt,
    paper_protocol,
    random_protocol,
)
from cueflow_rt.eval.report import markdown, success_table
from cueflow_rt.grounding.templates import (
    PAPER_DESCRIPTOR_TEMPLATES,
    PAPER_TAG_TEMPLATES,
    paper_prompts,
)
from cueflow_rt.sim.scene import Setting, Viewpoint

EXPERT = MethodSpec("expert (oracle)", "expert")


@pytest.mark.parametrize("setting", list(Setting))
def test_the_paper_protocol_is_six_prompts_two_layouts_two_tasks(setting: Setting) -> None:
    plan = paper_protocol(setting, Viewpoint.TRAINING, 10_000)
    assert len(plan) == 24
    assert [e.index for e in plan] == list(range(24))
    tasks = Counter(e.task for e in plan)
    assert tasks == {0: 12, 1: 12}
    # Four configurations (layouts), two per task, distinct scenes; six prompts each.
    layouts = {(e.task, e.layout): e.seed for e in plan}
    assert sorted(layouts) == [(0, 0), (0, 1), (1, 0), (1, 1)]
    assert len(set(layouts.values())) == 4
    for (task, layout), seed in layouts.items():
        cell = [e for e in plan if e.task == task and e.layout == layout]
        assert {e.seed for e in cell} == {seed} and len({e.target for e in cell}) == 1
        assert [e.prompt for e in cell] == list(range(6))
        value = PAPER_TASKS[setting][task]
        pool = TAG_PROMPTS if setting is Setting.III else PAPER_DESCRIPTOR_TEMPLATES
        assert [e.instruction for e in cell] == [fill_prompt(t, value) for t in pool]
    # The instructed bag is in the scene and is the task's bag.
    for e in plan:
        scene = runner.build_episode_scene(e)
        bag = scene.world.bag(e.target)
        value = PAPER_TASKS[setting][e.task]
        assert value in (str(bag.spec.tag_value), bag.spec.descriptor.value)
    prompts = {e.instruction for e in plan}
    if setting is Setting.III:
        # The paper's three tag templates are all there, for both order numbers.
        assert {t.format(v=v) for t in PAPER_TAG_TEMPLATES for v in (1, 2)} <= prompts
        assert len(prompts) == 12
    else:
        assert prompts == set(paper_prompts(setting))  # 6 templates x the 2 descriptors


def test_the_plan_uses_the_same_scenes_and_prompts_on_both_viewpoints() -> None:
    plan = build_plan([Setting.I], list(Viewpoint), protocol="paper", episodes=0, first_seed=10_000)
    training = [e for e in plan if e.viewpoint == "training"]
    mobile = [e for e in plan if e.viewpoint == "mobile_base"]
    assert len(training) == len(mobile) == 24
    strip = [(e.seed, e.instruction, e.target) for e in training]
    assert strip == [(e.seed, e.instruction, e.target) for e in mobile]
    assert len({e.key for e in plan}) == 48


def test_the_random_protocol_is_seeded_and_draws_from_the_settings_prompts() -> None:
    a = random_protocol(Setting.III, Viewpoint.TRAINING, 6, seed=5)
    assert a == random_protocol(Setting.III, Viewpoint.TRAINING, 6, seed=5)
    assert a != random_protocol(Setting.III, Viewpoint.TRAINING, 6, seed=6)
    assert len(a) == 6 and len({e.seed for e in a}) == 6
    for e in a:
        scene = runner.build_episode_scene(e)
        assert e.target == scene.target
        value = str(scene.target_bag.spec.tag_value)
        assert e.instruction in [fill_prompt(t, value) for t in TAG_PROMPTS]


def test_ground_truth_rows_must_say_oracle() -> None:
    with pytest.raises(ValueError, match="oracle"):
        MethodSpec("expert", "expert")
    with pytest.raises(ValueError, match="oracle"):
        MethodSpec("Ours", "policy", "ckpt/base", "ckpt/adapter", oracle_cue=True)
    with pytest.raises(ValueError):
        MethodSpec("Base (oracle)", "policy", "ckpt/base", oracle_cue=True)  # no adapter
    args = parser().parse_args(
        ["--base", "b", "--adapter", "a", "--oracle-cue", "--geometric", "--vp", "v", "--expert"]
    )
    specs = methods_from_args(args)
    labels = [s.label for s in specs]
    assert labels == [
        "Base",
        "MOKA-like (geometric)",
        "VP-VLA-style",
        "Ours",
        "Ours (oracle)",
        "expert (oracle)",
    ]
    for spec in specs:
        assert spec.reads_ground_truth == ("(oracle)" in spec.label)
    ablation = methods_from_args(
        parser().parse_args(["--base", "b", "--ablation", "no-swap=a1", "--ablation", "full=a2"])
    )
    assert [(s.label, s.adapter) for s in ablation] == [
        ("Ours [no-swap]", "a1"),
        ("Ours [full]", "a2"),
    ]


def _expert_plan() -> list[EpisodeSpec]:
    return random_protocol(Setting.I, Viewpoint.TRAINING, 3, seed=1)


@pytest.mark.slow
def test_resuming_skips_finished_episodes_and_gives_the_same_table(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    plan = _expert_plan()
    settings = runner.RunSettings(max_steps=200)
    first = runner.run_plan([EXPERT], plan, tmp_path / "a", settings, progress=False)
    assert [r.episode.index for r in first] == [0, 1, 2]
    assert all(r.success for r in first), [r.outcome for r in first]

    # Interrupted after the first episode, in the middle of writing the second line.
    path = tmp_path / "b" / runner.RESULTS_FILE
    path.parent.mkdir()
    lines = (tmp_path / "a" / runner.RESULTS_FILE).read_text().splitlines()
    path.write_text(lines[0] + "\n" + lines[1][:25])
    calls: list[str] = []
    real = runner.run_one

    def counting(
        method: MethodSpec, episode: EpisodeSpec, cfg: runner.RunSettings
    ) -> EpisodeRecord:
        calls.append(episode.key)
        return real(method, episode, cfg)

    monkeypatch.setattr(runner, "run_one", counting)
    resumed = runner.run_plan([EXPERT], plan, tmp_path / "b", settings, progress=False)
    assert calls == [plan[1].key, plan[2].key]
    assert resumed == first
    assert markdown(success_table(resumed)) == markdown(success_table(first))
    # Everything done: a third run runs nothing.
    calls.clear()
    runner.run_plan([EXPERT], plan, tmp_path / "b", settings, progress=False)
    assert calls == []


@pytest.mark.slow
def test_workers_give_the_same_results_as_one_process(tmp_path: Path) -> None:
    import torch

    from cueflow_rt.policy.checkpoint import save_base
    from cueflow_rt.policy.config import tiny_base_config
    from cueflow_rt.policy.model import CueflowVLA

    torch.manual_seed(0)
    save_base(tmp_path / "base", CueflowVLA(tiny_base_config()))
    base = MethodSpec("Base", "policy", str(tmp_path / "base"))
    plan = random_protocol(Setting.II, Viewpoint.MOBILE_BASE, 2, seed=3)
    settings = runner.RunSettings(execution_horizon=4, max_steps=12)
    one = runner.run_plan([base, EXPERT], plan, tmp_path / "one", settings, progress=False)
    two = runner.run_plan(
        [base, EXPERT], plan, tmp_path / "two", settings, workers=2, progress=False
    )
    assert one == two
    assert [r.chunks for r in one[:2]] == [3, 3]  # 12 steps at 4 per chunk
    written = [json.loads(x) for x in (tmp_path / "two" / runner.RESULTS_FILE).open()]
    assert sorted(r["key"] for r in written) == sorted(r.key for r in one)
    assert sorted(written, key=lambda r: r["key"]) == [
        r.to_json() for r in sorted(one, key=lambda r: r.key)
    ]


def test_the_cue_swap_test_judges_the_cued_bag(tmp_path: Path) -> None:
    plan = build_plan(
        [Setting.I],
        [Viewpoint.TRAINING],
        protocol="random",
        episodes=2,
        first_seed=4,
        test=EvalTest.CUE_SWAP,
    )
    assert len(plan) == 2
    for e in plan:
        assert e.cue_target is not None and e.cue_target != e.target
        assert e.judged_target == e.cue_target
        assert e.cue_instruction is not None and e.instruction != e.cue_instruction
    records = runner.run_plan(
        [EXPERT], plan, tmp_path, runner.RunSettings(max_steps=200), progress=False
    )
    # The expert is told the cued bag: it delivers B, never grasps A.
    for r in records:
        assert r.success and r.first_grasp == r.episode.cue_target
    cue = success_table(records, "cue_followed")["training"]["expert (oracle)"]
    words = success_table(records, "language_followed")["training"]["expert (oracle)"]
    assert (cue["I"].successes, words["I"].successes) == (2, 0)


def test_the_reactivity_test_moves_the_target_after_grounding(tmp_path: Path) -> None:
    plan = build_plan(
        [Setting.I],
        [Viewpoint.TRAINING],
        protocol="random",
        episodes=2,
        first_seed=1,
        test=EvalTest.REACTIVITY,
    )
    records = runner.run_plan(
        [EXPERT], plan, tmp_path, runner.RunSettings(max_steps=200), progress=False
    )
    for r, e in zip(records, plan, strict=True):
        assert r.moved
        # The expert's plan is fixed at the start: the bag is no longer where it reaches.
        assert not r.success and r.first_grasp is None
        before = runner.build_episode_scene(e).target_bag.pose.position
        scene = runner.build_episode_scene(e)
        from cueflow_rt.sim.world import SimWorld

        ctx = runner._context()
        world = SimWorld(scene, ctx.recorder.kinematics, ctx.recorder.profile)
        move = runner.mover(scene, e.move_after_steps or 0, e.move_distance_m)
        assert not move(world, 1) and move(world, e.move_after_steps or 0)
        after = scene.target_bag.pose.position
        assert np.isclose(np.linalg.norm(after - before), e.move_distance_m)


def _record(
    method: str, vp: str, setting: str, i: int, success: bool, first: str | None
) -> EpisodeRecord:
    episode = EpisodeSpec(
        setting, vp, seed=i, instruction="", target="bag_a", index=i, cue_target="bag_b"
    )
    return EpisodeRecord(
        key=f"{method}|{episode.key}",
        method=method,
        episode=episode,
        success=success,
        outcome="success" if success else "wrong_bag",
        refusal=None,
        steps=10,
        chunks=2,
        closest_approach_m=0.01,
        closest_other_m=0.1,
        first_grasp=first,
        delivered=(),
        moved=False,
    )


@pytest.mark.slow
def test_reports_have_the_table_2_shape(tmp_path: Path) -> None:
    from cueflow_rt.eval.report import build_report, write_report

    records = []
    for vp in ("mobile_base", "training"):  # the tabletop half comes first anyway
        for setting in ("III", "I", "II"):
            for i in range(4):
                ours = i < (3 if vp == "training" else 2)
                records.append(_record("Ours", vp, setting, i, ours, "bag_b" if ours else "bag_a"))
                records.append(_record("Base", vp, setting, i, i == 0, "bag_a"))
    text = write_report(build_report(records, EvalTest.TABLE), tmp_path / "t")
    header = text.splitlines()[2]
    assert header.startswith("| method | Tabletop (training viewpoint): setting I |")
    assert header.count("Average") == 2 and header.index("Mobile base") > header.index("Tabletop")
    row = next(line for line in text.splitlines() if line.startswith("| Ours |"))
    assert row.count("75.0 [") == 4 and row.count("50.0 [") == 4  # 3/4 and 2/4, and averages
    report = json.loads((tmp_path / "t" / "results.json").read_text())
    average = report["success"]["training"]["Ours"]["Average"]
    assert (average["successes"], average["trials"]) == (9, 12)
    assert report["outcomes"]["Base"]["training/I"] == {"success": 1, "wrong_bag": 3}
    assert (tmp_path / "t" / "success.png").stat().st_size > 0
    swap = write_report(build_report(records, EvalTest.CUE_SWAP), tmp_path / "s")
    assert "the cued bag B delivered" in swap and "the named bag A grasped first" in swap
    words = json.loads((tmp_path / "s" / "results.json").read_text())["language_followed"]
    assert words["training"]["Base"]["I"]["successes"] == 4
    assert words["training"]["Ours"]["I"]["successes"] == 1
    assert "reactivity" in write_report(build_report(records, EvalTest.REACTIVITY), tmp_path / "r")


def test_the_run_settings_are_written_beside_the_tables(tmp_path: Path) -> None:
    base = Path(__file__).resolve().parents[1] / "checkpoints" / "base"
    out = tmp_path / "run"
    argv = ["--base", str(base), "--protocol", "random", "--episodes", "1", "--settings", "I"]
    argv += ["--viewpoints", "training", "--max-steps", "8", "--flow-steps", "3"]
    argv += ["--chunk-samples", "2", "--noise-scale", "0.5", "--out", str(out), "--no-progress"]
    assert eval_main(argv) == 0
    run = json.loads((out / "run.json").read_text())
    (row,) = run["methods"]
    assert row["base"] == str(base) and row["adapter"] is None
    assert (row["flow_steps"], row["chunk_samples"], row["noise_scale"]) == (3, 2, 0.5)
    assert run["run"]["max_steps"] == 8 and run["run"]["noise_seed"] is None
    assert run["scenes"]["first_seed"] == 10_000 and run["scenes"]["settings"] == ["I"]
