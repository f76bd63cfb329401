"""The policy side's pieces, timed afterwards in this process on the served models."""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np

from cueflow_rt.bench.e2e.measure import percentiles
from cueflow_rt.bench.e2e.options import Options
from cueflow_rt.bench.e2e.scene import policy_view, scene_first_frame


def policy_components(options: Options) -> dict[str, dict[str, float]]:
    """The policy side's pieces on the served models, here, one torch thread, interleaved."""
    import torch

    from cueflow_rt.bench.e2e_server import build_predictor
    from cueflow_rt.grounding import OfflineBackend
    from cueflow_rt.grounding.system2 import CueReady, ground_instruction
    from cueflow_rt.integrate import sample_chunk
    from cueflow_rt.policy.protocol import Observation
    from cueflow_rt.steer.adapter import cue_config_for
    from cueflow_rt.steer.rtc import CommittedPrefix, RtcInputs
    from cueflow_rt.steer.sampling import SteeredSampler

    torch.set_num_threads(1)
    predictor = build_predictor(
        options.base, options.adapter, tiny=options.tiny, num_steps=options.flow_steps
    )
    if options.compile_expert:  # the components the server ran, compiled as it was
        predictor.compile_expert()
    c = predictor.base.config
    frame, instruction = scene_first_frame()
    view = policy_view(frame, c.image_size)
    transform = c.image_transform(frame.shape[1], frame.shape[0])
    backend = OfflineBackend()
    cue_config = cue_config_for(predictor.adapter)  # the format the adapter was trained on
    grounded = ground_instruction(frame, instruction, backend, transform, cue_config)
    if not isinstance(grounded, CueReady):
        raise RuntimeError(f"the benchmark's scene did not ground: {grounded}")
    images = torch.as_tensor(np.stack([view] * c.num_cameras)).permute(0, 3, 1, 2)[None]
    tokens, mask = predictor.tokenizer([grounded.prompt])
    obs = Observation(images.contiguous(), torch.zeros(1, c.state_dim), tokens, mask)
    cue = torch.as_tensor(np.asarray(grounded.cue, np.float32))[None]
    noise = torch.randn(1, c.horizon, c.action_dim, generator=torch.Generator().manual_seed(0))
    unsteered = SteeredSampler(predictor.base, None, "rust")
    steered = predictor.sampler
    leftover = torch.zeros(1, c.horizon, c.action_dim)
    d = min(2, c.horizon // 2)
    rtc = RtcInputs(leftover, d, max(1, d))
    committed = CommittedPrefix(leftover, d)  # training-time RTC: what any base's step costs
    zeros = np.zeros((1, c.horizon, c.action_dim), np.float32)
    steered_rtc_unsteered = SteeredSampler(predictor.base, None, "rust")
    n = predictor.num_steps  # the served count (--flow-steps), not only the base's

    def prefix() -> None:
        with torch.no_grad():
            predictor.base.encode_prefix(obs)

    tasks: dict[str, Callable[[], object]] = {
        "grounding_system2": lambda: ground_instruction(
            frame, instruction, backend, transform, cue_config
        ),
        "prefix_encoding": prefix,
        "sampling_unsteered": lambda: unsteered.sample(obs, None, noise, n),
        "sampling_steered": lambda: steered.sample(obs, cue, noise, n),
        "sampling_unsteered_rtc": lambda: steered_rtc_unsteered.sample(
            obs, None, noise, n, rtc=rtc
        ),
        "sampling_steered_rtc": lambda: steered.sample(obs, cue, noise, n, rtc=rtc),
        "sampling_steered_committed": lambda: steered.sample(
            obs, cue, noise, n, committed=committed
        ),
        "rust_integrator": lambda: sample_chunk(zeros, n, lambda x, tau: zeros),
    }
    samples: dict[str, list[float]] = {k: [] for k in tasks}
    for fn in tasks.values():  # warm-up
        fn()
    reps = {k: (max(1, options.component_reps // 10) if k == "grounding_system2" else
                options.component_reps) for k in tasks}  # fmt: skip
    t_start = time.perf_counter()
    for i in range(options.component_reps):
        if i > 0 and time.perf_counter() - t_start > options.component_budget_s:
            break  # a loaded machine: fewer rounds (each row says its n)
        for name, fn in _rotated(list(tasks.items()), i):
            if i < reps[name]:
                t0 = time.perf_counter()
                fn()
                samples[name].append(time.perf_counter() - t0)
    return {k: percentiles(v, 1e6) for k, v in samples.items()}


def _rotated(items: list[Any], i: int) -> Iterator[Any]:
    k = i % len(items)
    yield from items[k:] + items[:k]
