"""Which episodes an evaluation runs: the paper's fixed 24-episode protocol per setting, or a
seeded random draw, and the variants for the cue-swap and reactivity tests.

The paper (§4.1 and the appendix "Evaluation Setup"): per setting two tasks, each with two
spatial configurations (layouts) and six prompts, 6 x 2 x 2 = 24 episodes, the same for every
method. Here:

- tasks: setting I the black and the plastic bag, setting II the red and the brown bag (the
  descriptors of the paper's prompt table), setting III the bags with order numbers 1 and 2;
- layouts: the first scene seeds from ``first_seed`` on whose scene holds the task's bag,
  two per task, configurations 0-1 for the first task and 2-3 for the second as in the paper's
  figure; the same seeds on both viewpoints (a seed fixes the bags' layout; the viewpoint only
  moves the camera);
- prompts: settings I and II the paper's six descriptor templates. The paper lists only three
  setting-III templates; the other three are our first three unseen tag paraphrases
  (``grounding.templates.PARAPHRASE_TAG_TEMPLATES``), so that setting III also has six.

The random mode draws N episodes per setting: a layout seed and a prompt from the same pool,
filled with the scene's own target, from ``numpy.random.default_rng([seed, setting, i])``; a
drawn layout seed inside a training corpus's seed span is drawn again from the same generator.
Every plan is held out: :func:`build_plan` refuses one with a scene seed of a training corpus
(:class:`TrainingSeedError`), so a closed-loop check can never run on its training scenes.

An :class:`EpisodeSpec` is plain data (picklable, JSON-able): worker processes rebuild the scene
from it, and its ``key`` names the episode in the resumable results file.
"""

from __future__ import annotations

import functools
from dataclasses import replace

import numpy as np

from cueflow_rt._rust import CueflowError
from cueflow_rt.domain import TARGET_DESCRIPTORS
from cueflow_rt.eval.episode import EpisodeSpec, EvalTest
from cueflow_rt.grounding.templates import (
    NUMBER_WORDS,
    PAPER_DESCRIPTOR_TEMPLATES,
    PAPER_TAG_TEMPLATES,
    PARAPHRASE_TAG_TEMPLATES,
)
from cueflow_rt.sim.corpora import is_training_seed
from cueflow_rt.sim.objects import Bag
from cueflow_rt.sim.scene import Scene, Setting, Viewpoint
from cueflow_rt.sim.setup import CameraSetup, build_scene


class TrainingSeedError(CueflowError, ValueError):
    """An evaluation plan named a scene seed that a training corpus draws from."""


# Setting III's six prompts: the paper's three, then three of our unseen paraphrases.
TAG_PROMPTS: tuple[str, ...] = (*PAPER_TAG_TEMPLATES, *PARAPHRASE_TAG_TEMPLATES[:3])
PAPER_TASKS: dict[Setting, tuple[str, str]] = {
    Setting.I: ("black", "plastic"),
    Setting.II: ("red", "brown"),
    Setting.III: ("1", "2"),
}
LAYOUTS_PER_TASK = 2
# The cue-swap test grounds its cue from this instruction naming the other bag.
CUE_SWAP_TEMPLATE = PAPER_DESCRIPTOR_TEMPLATES[0]
CUE_SWAP_TAG_TEMPLATE = PAPER_TAG_TEMPLATES[0]
# The reactivity test: when and how far the instructed bag moves (after grounding).
MOVE_AFTER_STEPS = 12  # 0.8 s at 15 Hz: the arm is on its way, nowhere near the bag yet
MOVE_DISTANCE_M = 0.07


def prompt_pool(setting: Setting) -> tuple[str, ...]:
    """The six prompt templates of a setting ({d} a descriptor, {v} / {w} an order number)."""
    return TAG_PROMPTS if setting is Setting.III else PAPER_DESCRIPTOR_TEMPLATES


def fill_prompt(template: str, value: str) -> str:
    if "{d}" in template:
        return template.format(d=value)
    v = int(value)
    return template.format(v=v, w=NUMBER_WORDS.get(v, str(v)))


def bag_value(bag: Bag) -> str:
    """What an instruction calls a bag: its order number, or its descriptor word."""
    return str(bag.spec.tag_value) if bag.spec.tag_value is not None else bag.spec.descriptor.value


def bag_for_value(scene: Scene, value: str) -> Bag | None:
    for bag in scene.world.bags:
        if bag_value(bag) == value:
            return bag
    return None


def _scene(setting: Setting, seed: int, viewpoint: Viewpoint = Viewpoint.TRAINING) -> Scene:
    return build_scene(setting, seed, viewpoint, _cameras())


@functools.cache
def _cameras() -> CameraSetup:
    return CameraSetup.from_profiles()


def paper_layouts(setting: Setting, first_seed: int) -> list[tuple[int, int, str]]:
    """(task, seed, target bag name) for the setting's four configurations."""
    out: list[tuple[int, int, str]] = []
    seed = first_seed
    for task, value in enumerate(PAPER_TASKS[setting]):
        for _ in range(LAYOUTS_PER_TASK):
            while True:
                bag = bag_for_value(_scene(setting, seed), value)
                seed += 1
                if bag is not None:
                    out.append((task, seed - 1, bag.name))
                    break
    return out


def paper_protocol(setting: Setting, viewpoint: Viewpoint, first_seed: int) -> list[EpisodeSpec]:
    """The 24 episodes: for each task, each of its two layouts, each of the six prompts."""
    pool = prompt_pool(setting)
    specs: list[EpisodeSpec] = []
    for layout_index, (task, seed, target) in enumerate(paper_layouts(setting, first_seed)):
        value = PAPER_TASKS[setting][task]
        for p, template in enumerate(pool):
            specs.append(
                EpisodeSpec(
                    setting=setting.value,
                    viewpoint=viewpoint.value,
                    seed=seed,
                    instruction=fill_prompt(template, value),
                    target=target,
                    index=len(specs),
                    task=task,
                    layout=layout_index % LAYOUTS_PER_TASK,
                    prompt=p,
                )
            )
    return specs


def random_protocol(
    setting: Setting, viewpoint: Viewpoint, episodes: int, seed: int
) -> list[EpisodeSpec]:
    """N episodes: a random layout (scene seed) and a random prompt of the setting's pool,
    naming the scene's own target; the same draws on every viewpoint and for every method."""
    pool = prompt_pool(setting)
    specs = []
    for i in range(episodes):
        rng = np.random.default_rng([seed, list(Setting).index(setting), i])
        scene_seed = int(rng.integers(0, 2**31 - 1))
        while is_training_seed(scene_seed):
            scene_seed = int(rng.integers(0, 2**31 - 1))
        template = pool[int(rng.integers(0, len(pool)))]
        scene = _scene(setting, scene_seed)
        specs.append(
            EpisodeSpec(
                setting=setting.value,
                viewpoint=viewpoint.value,
                seed=scene_seed,
                instruction=fill_prompt(template, bag_value(scene.target_bag)),
                target=scene.target,
                index=i,
            )
        )
    return specs


def _swap_partner(scene: Scene, target: str) -> Bag | None:
    """Another bag System 2 can be asked for: of the setting's own kind (the other seen bag,
    another order number), else any other bag."""
    setting = scene.setting
    others = [b for b in scene.world.bags if b.name != target]
    own = [b for b in others if b.spec.descriptor in TARGET_DESCRIPTORS[setting]]
    pool = own or others
    return pool[0] if pool else None


def cue_swap_variant(spec: EpisodeSpec) -> EpisodeSpec | None:
    """The same episode with the cue on another bag (None when the scene has no other bag)."""
    scene = _scene(Setting(spec.setting), spec.seed)
    partner = _swap_partner(scene, spec.target)
    if partner is None:
        return None
    template = CUE_SWAP_TAG_TEMPLATE if partner.spec.tag_value is not None else CUE_SWAP_TEMPLATE
    return replace(
        spec,
        test=EvalTest.CUE_SWAP.value,
        cue_target=partner.name,
        cue_instruction=fill_prompt(template, bag_value(partner)),
    )


def reactivity_variant(
    spec: EpisodeSpec,
    after_steps: int = MOVE_AFTER_STEPS,
    distance_m: float = MOVE_DISTANCE_M,
) -> EpisodeSpec:
    return replace(
        spec,
        test=EvalTest.REACTIVITY.value,
        move_after_steps=after_steps,
        move_distance_m=distance_m,
    )


def build_plan(
    settings: list[Setting],
    viewpoints: list[Viewpoint],
    *,
    protocol: str,
    episodes: int,
    first_seed: int,
    test: EvalTest = EvalTest.TABLE,
) -> list[EpisodeSpec]:
    """Every episode of an evaluation, per viewpoint and setting, for one test."""
    plan: list[EpisodeSpec] = []
    for viewpoint in viewpoints:
        for setting in settings:
            if protocol == "paper":
                base = paper_protocol(setting, viewpoint, first_seed)
            elif protocol == "random":
                base = random_protocol(setting, viewpoint, episodes, first_seed)
            else:
                raise ValueError(f"unknown protocol {protocol!r} (paper or random)")
            used = sorted({s.seed for s in base if is_training_seed(s.seed)})
            if used:
                raise TrainingSeedError(
                    f"scene seeds {used[:5]} belong to a training corpus; pick another first seed"
                )
            if test is EvalTest.CUE_SWAP:
                plan += [s for s in map(cue_swap_variant, base) if s is not None]
            elif test is EvalTest.REACTIVITY:
                plan += [reactivity_variant(s) for s in base]
            else:
                plan += base
    return plan
