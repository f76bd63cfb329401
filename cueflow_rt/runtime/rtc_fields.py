"""The real-time-chunking fields of an observation, as a client sends them and the server reads
them (``cueflow serve`` and the benchmark's server alike).

* ``rtc/leftover`` ((n, 7) float32, raw units): the robot's plan from the observation's step on.
  Its presence asks for real-time chunking; without it the chunk is sampled plainly.
* ``rtc/real_steps`` (int, optional, 1..n): how many rows of the leftover are the plan; the rest
  is the client's padding and is dropped. The server pads to the horizon itself with the last
  real action (docs/design.md, "Steering and real-time chunking", rule 3: a zero pad decodes
  to the dataset mean).
* ``rtc/delay_steps`` (int): the inference delay ``d``, counted by the client from the action
  steps its queue consumed while earlier requests were out, not from wall-clock latency (rule 4).
  The first ``d`` actions are frozen to the leftover and get no cue modulation (rule 2).
* ``rtc/execution_horizon`` (int, optional): ``s``; default ``max(1, d)``, as a client that asks
  every action step executes about ``d`` steps of a chunk before the next replaces it. Clipped
  into ``[max(1, d), H - d]`` by :func:`~cueflow_rt.steer.rtc_predict.rtc_bounds`.
* ``rtc/method`` (text, optional): ``guided`` (inference-time guidance onto the leftover) or
  ``trained`` (the leftover given as the clean prefix a base trained with committed prefixes
  expects; no guidance). Default: the server's declared ``rtc_mode``; a server refuses a method
  its base was not trained for (its action spec lists ``rtc_modes``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from cueflow_rt.runtime.spec import FieldSpec, ObservationError

__all__ = ["RTC_ARRAYS", "RTC_KEYS", "RtcRequest", "rtc_request"]

LEFTOVER = "rtc/leftover"
RTC_ARRAYS = {LEFTOVER: FieldSpec((-1, 7), "float32")}
METHOD = "rtc/method"
RTC_KEYS = (LEFTOVER, "rtc/real_steps", "rtc/delay_steps", "rtc/execution_horizon", METHOD)


@dataclass(frozen=True, eq=False)
class RtcRequest:
    leftover: npt.NDArray[np.float32]  # (n, 7) the real plan, raw units, unpadded
    delay_steps: int
    execution_horizon: int
    method: str | None = None  # "guided" or "trained"; None: the server's declared mode


def rtc_request(obs: dict[str, Any]) -> RtcRequest | None:
    """The request in ``obs`` (already checked against the observation spec), or None when it
    asks for none; ObservationError for fields that do not make one."""
    if LEFTOVER not in obs:
        stray = [k for k in RTC_KEYS if k in obs]
        if stray:
            raise ObservationError(f"{stray[0]} without {LEFTOVER}: nothing to inpaint onto")
        return None
    leftover = np.asarray(obs[LEFTOVER], dtype=np.float32)
    real = _int_field(obs, "rtc/real_steps", len(leftover))
    if not 1 <= real <= len(leftover):
        raise ObservationError(f"rtc/real_steps: expected 1..{len(leftover)}, got {real}")
    delay = _int_field(obs, "rtc/delay_steps", None)
    horizon = _int_field(obs, "rtc/execution_horizon", max(1, delay))
    method = obs.get(METHOD)
    if method is not None and not isinstance(method, str):
        raise ObservationError(f"{METHOD}: expected text, got {type(method).__name__}")
    return RtcRequest(np.array(leftover[:real]), delay, horizon, method)


def _int_field(obs: dict[str, Any], key: str, default: int | None) -> int:
    if key not in obs and default is not None:
        return default
    value = obs.get(key)
    if isinstance(value, bool) or not isinstance(value, int | np.integer):
        raise ObservationError(f"{key}: expected an integer, got {type(value).__name__}")
    return int(value)
