"""One chunk with real-time chunking, in the robot's units: :meth:`ChunkPredictor.predict` plus
the previous chunk's leftover and the inference delay.

``predict_rtc`` builds the same observation and draws the noise from the same seeded generator
as ``ChunkPredictor.predict``, normalizes the leftover (raw units, (n, 7) with n >= 1, padded
with its last real action to the horizon) with the base's statistics and samples through
:class:`~cueflow_rt.steer.sampling.SteeredSampler` with :class:`~cueflow_rt.steer.rtc.RtcInputs`:
the first ``delay_steps`` actions are guided onto the leftover and left unmodulated by the cue.

A base trained with committed prefixes (``BaseConfig.rtc_prefix_delays``: training-time real-time
chunking) gets the leftover's first ``delay_steps`` rows as its clean prefix instead
(:class:`~cueflow_rt.steer.rtc.CommittedPrefix`): no guidance, so a chunk costs what plain
sampling costs. Policies trained without prefixes (LeRobot ones, our older bases) keep the
guidance; a base trained with prefixes can still be guided (``method="guided"``), which is how
the benchmarks compare the two on one set of weights.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
import numpy.typing as npt
import torch

from cueflow_rt._rust import CueflowError
from cueflow_rt.steer.predictor import ChunkPredictor, ImageLayout
from cueflow_rt.steer.rtc import CommittedPrefix, RtcInputs, pad_leftover
from cueflow_rt.steer.sampling import SteerOptions


class RtcRequestError(CueflowError, ValueError):
    """A real-time-chunking request that cannot be honoured (shapes, d/s out of range)."""


RtcMethod = Literal["guided", "trained"]
RTC_METHODS: tuple[RtcMethod, ...] = ("guided", "trained")


def default_rtc_method(predictor: ChunkPredictor) -> RtcMethod:
    """What a base was trained for: ``trained`` (committed prefixes) or ``guided``."""
    return "trained" if predictor.base.config.rtc_prefix_delays else "guided"


def supported_rtc_methods(predictor: ChunkPredictor) -> tuple[RtcMethod, ...]:
    """Guidance works on any flow policy; a committed prefix only on one trained with them."""
    return RTC_METHODS if predictor.base.config.rtc_prefix_delays else ("guided",)


def check_rtc_method(predictor: ChunkPredictor, method: str) -> RtcMethod:
    """``method`` if this base can sample with it; RtcRequestError if not."""
    for known in supported_rtc_methods(predictor):
        if method == known:
            return known
    if method in RTC_METHODS:
        raise RtcRequestError(
            "real-time chunking 'trained' needs a base trained with committed prefixes "
            "(BaseConfig.rtc_prefix_delays); this one was not: ask for 'guided'"
        )
    raise RtcRequestError(f"unknown real-time-chunking method {method!r}; one of {RTC_METHODS}")


def rtc_bounds(horizon: int, delay_steps: int, execution_horizon: int) -> int:
    """``s`` clipped into ``[max(1, d), H - d]``; raises when no such ``s`` exists (d > H/2)."""
    if delay_steps < 0:
        raise RtcRequestError(f"the delay must be >= 0 steps, got {delay_steps}")
    low, high = max(1, delay_steps), horizon - delay_steps
    if low > high:
        raise RtcRequestError(
            f"a delay of {delay_steps} steps leaves no execution horizon s with d <= s <= H - d "
            f"(H = {horizon}): real-time chunking needs d <= H / 2"
        )
    return min(max(execution_horizon, low), high)


def predict_rtc(
    predictor: ChunkPredictor,
    images: npt.ArrayLike,
    state: npt.ArrayLike,
    instruction: str,
    cue: npt.ArrayLike | None,
    leftover: npt.ArrayLike,
    delay_steps: int,
    execution_horizon: int,
    *,
    layout: ImageLayout = "chw",
    strength: float | None = None,
    max_guidance: float = 5.0,
    method: str | None = None,
) -> npt.NDArray[np.float32]:
    """As ``predictor.predict``, inpainted onto ``leftover`` ((n, 7) raw units, the plan for
    steps ``k_obs, k_obs + 1, ...``) with ``delay_steps`` frozen; ``execution_horizon`` is
    clipped into ``[max(1, d), H - d]``. ``method`` is ``guided`` or ``trained`` (None: what
    the base was trained for). Returns (H, 7) float32 in raw units."""
    c = predictor.base.config
    chosen = (
        default_rtc_method(predictor) if method is None else check_rtc_method(predictor, method)
    )
    real = np.asarray(leftover, dtype=np.float32)
    if real.ndim != 2 or real.shape[0] == 0 or real.shape[1] != c.action_dim:
        raise RtcRequestError(f"the leftover must be (n >= 1, {c.action_dim}), got {real.shape}")
    if not np.isfinite(real).all():
        raise RtcRequestError("the leftover contains NaN or infinity")
    s = rtc_bounds(c.horizon, int(delay_steps), int(execution_horizon))
    try:
        obs, cue_t = predictor.model_inputs(images, state, instruction, cue, layout=layout)
    except ValueError as error:
        raise RtcRequestError(str(error)) from error
    padded = torch.as_tensor(pad_leftover(real, c.horizon))[None].to(predictor.device)
    with torch.no_grad():
        target = predictor.base.normalize_actions(padded, obs.state)
    noise, options = predictor.next_noise(), SteerOptions(strength)
    if chosen == "trained":  # trained with committed prefixes: the leftover is the prefix
        # No longer a prefix than training drew: the queue drops the rows for steps already run.
        committed = CommittedPrefix(target, min(int(delay_steps), len(c.rtc_prefix_delays) - 1))
        normalized = predictor.sampler.sample(
            obs, cue_t, noise, predictor.num_steps, options, committed=committed
        )
    else:
        rtc = RtcInputs(target, int(delay_steps), s, max_guidance)
        normalized = predictor.sampler.sample(obs, cue_t, noise, predictor.num_steps, options, rtc)
    return predictor.to_raw(normalized, obs.state)
