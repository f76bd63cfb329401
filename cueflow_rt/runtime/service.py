"""The workstation's policy: System 2 once per task, then steered chunks at the action rate.

A task is named by ``task/id``. The first observation of a task (or one asking to re-ground)
carries ``task/first_frame``, the third-person camera's full-resolution frame; System 2 grounds
the raw instruction (``prompt``) in it once, as in the paper, and keeps the cue and the
standardized prompt for the task. Every observation after that only needs the policy's images
and state. ``task/done`` switches the cue to the zero cue (the paper's termination signal).

Real-time chunking, when the observation carries the ``rtc/*`` fields
(:mod:`cueflow_rt.runtime.rtc_fields`): the chunk is inpainted onto the robot's leftover plan
with the given delay (:func:`~cueflow_rt.steer.rtc_predict.predict_rtc`), composed with the cue
as docs/design.md ("Steering and real-time chunking") says: steer, then guide; no modulation
on the frozen steps; the leftover padded with its last real action. The reply says
``rtc: true`` then.

Replies carry ``actions`` (H, 7) in raw units, the ``cue`` in use (for the bridge to show) and a
``grounding`` status. An instruction that grounds to nothing, or to several bags, gets no
actions (an empty (0, 7) chunk) and the typed reason, never an invented cue: the bridge holds and
asks again.
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Hashable
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from cueflow_rt.grounding.system2 import CueReady, NoCue, ground_instruction
from cueflow_rt.grounding.types import GroundingBackend
from cueflow_rt.runtime.action_check import ActionSpecMismatchError
from cueflow_rt.runtime.rtc_fields import RTC_ARRAYS, RTC_KEYS, RtcRequest, rtc_request
from cueflow_rt.runtime.spec import (
    PIPER_JOINT_NAMES,
    ActionSpec,
    FieldSpec,
    ObservationError,
    ObservationSpec,
)
from cueflow_rt.steer.adapter import cue_config_for
from cueflow_rt.steer.predictor import ChunkPredictor
from cueflow_rt.steer.rtc_predict import (
    RtcRequestError,
    check_rtc_method,
    default_rtc_method,
    predict_rtc,
    supported_rtc_methods,
)

LOCAL_CLIENT = "local"  # the client of in-process calls to infer()


@dataclass
class _Task:
    prompt: str  # what the base is conditioned on
    cue: npt.NDArray[np.float32]  # (rows, cols) on the policy's grid
    label: str
    done: bool = False


LETTERBOX_VIEWS: dict[str, Any] = {"third_person_roi": None, "wrist_fit": "letterbox"}


class CueSteeredPolicy:
    """A :class:`~cueflow_rt.runtime.policy.Policy` over a :class:`ChunkPredictor` and System 2."""

    def __init__(
        self,
        predictor: ChunkPredictor,
        backend: GroundingBackend,
        *,
        action_rate_hz: float = 15.0,  # the rate the checkpoint's demonstrations were recorded at
        zero_convention: str = "new",
        trained_in: str = "sim",
        max_tasks: int = 64,
    ) -> None:
        self.predictor = predictor
        self.backend = backend
        self._config = predictor.base.config
        if self._config.action_dim != len(PIPER_JOINT_NAMES):
            # A base of another robot (a LeRobot policy may be): its actions are not PiPER's.
            raise ActionSpecMismatchError(
                f"the base acts in {self._config.action_dim} dims; this server speaks PiPER's "
                f"{len(PIPER_JOINT_NAMES)} ({', '.join(PIPER_JOINT_NAMES)})"
            )
        # Per client (a server connection): a task id means something only to the client that
        # grounded it, and each client's tasks are bounded (its oldest forgotten).
        self._clients: dict[Hashable, OrderedDict[str, _Task]] = {}
        self._max_tasks = max_tasks
        side, cameras = self._config.image_size, self._config.num_cameras
        self.observation_spec = ObservationSpec(
            arrays={
                "observation/images": FieldSpec((cameras, side, side, 3), "uint8"),
                "observation/state": FieldSpec((self._config.state_dim,), "float32"),
                "task/first_frame": FieldSpec((-1, -1, 3), "uint8"),
                **RTC_ARRAYS,
            },
            text=("prompt", "task/id"),
            optional=("task/first_frame", *RTC_ARRAYS),
            requires={key: ("rtc/delay_steps",) for key in RTC_ARRAYS},
        )
        self.rtc_chunks = 0  # chunks inpainted with real-time chunking
        self.action_spec = ActionSpec(
            joint_names=PIPER_JOINT_NAMES,
            units=("rad",) * 6 + ("m",),
            action_rate_hz=action_rate_hz,
            horizon=int(self._config.horizon),
            zero_convention=zero_convention,
            trained_in=trained_in,
            execution_horizon=int(self._config.execution_horizon),
            extras={
                "image_size": side,
                "cameras": cameras,
                "cue_grid": list(self._config.cue_grid),
                # How the images are cut from the cameras (a bridge cuts its own the same way);
                # a LeRobot base has no view options: letterbox.
                "views": getattr(self._config, "view_options", LETTERBOX_VIEWS),
                "rtc_inputs": list(RTC_KEYS),  # accepted, optional: see runtime.rtc_fields
                # "trained": the base was trained with committed prefixes of these delay weights
                # (the leftover becomes the prefix, no guidance); "guided": inference-time RTC.
                # The default a request without rtc/method gets, and every method it may ask.
                "rtc_mode": default_rtc_method(predictor),
                "rtc_modes": list(supported_rtc_methods(predictor)),
                "rtc_prefix_delays": list(self._config.rtc_prefix_delays),
                "flow_steps": int(predictor.num_steps),  # Euler steps per chunk, as served
                "noise_scale": float(predictor.noise_scale),  # std of each chunk's start noise
                "chunk_samples": int(predictor.samples),  # noise draws each chunk averages
                "compiled_expert": predictor.expert_is_compiled,
            },
        )

    def infer(self, obs: dict[str, Any]) -> dict[str, Any]:
        """As one client (in-process use; the server calls :meth:`infer_for`)."""
        return self.infer_for(LOCAL_CLIENT, obs)

    def infer_for(self, client: Hashable, obs: dict[str, Any]) -> dict[str, Any]:
        rtc = rtc_request(obs)  # checked before System 2 runs: a bad request costs nothing
        method = None if rtc is None else self._rtc_method(rtc)
        done = _task_done(obs)
        task_id = str(obs["task/id"])
        if "task/first_frame" in obs:
            tasks = self._clients.setdefault(client, OrderedDict())
            grounding = self._ground(tasks, task_id, obs["task/first_frame"], str(obs["prompt"]))
            if grounding is not None:
                return {**grounding, "rtc": False}
        task = self._clients.get(client, OrderedDict()).get(task_id)
        if task is None:
            raise ObservationError(f"task {task_id!r} has no grounding yet: send task/first_frame")
        if done:
            task.done = True
        cue = np.zeros_like(task.cue) if task.done else task.cue
        return {
            "actions": self._chunk(obs, task.prompt, cue, rtc),
            "cue": cue,
            "grounding": {"status": "ready", "prompt": task.prompt, "label": task.label},
            "rtc": rtc is not None,
            "rtc_method": method,  # "guided" or "trained" where it took the RTC path
        }

    def _rtc_method(self, rtc: RtcRequest) -> str:
        """The method a request gets: the one it asks for, else the declared default."""
        if rtc.method is None:
            return default_rtc_method(self.predictor)
        try:
            return check_rtc_method(self.predictor, rtc.method)
        except RtcRequestError as error:
            raise ObservationError(str(error)) from error

    def forget(self, client: Hashable) -> None:
        """Drops a client's tasks (its connection ended)."""
        self._clients.pop(client, None)

    def tasks_of(self, client: Hashable = LOCAL_CLIENT) -> tuple[str, ...]:
        """The task ids a client has grounded, oldest first."""
        return tuple(self._clients.get(client, ()))

    @property
    def clients(self) -> int:
        """Clients with tasks held (each server connection until it ends)."""
        return len(self._clients)

    def _chunk(
        self, obs: dict[str, Any], prompt: str, cue: npt.NDArray[np.float32], rtc: RtcRequest | None
    ) -> npt.NDArray[np.float32]:
        # Arrays off the wire are read-only views of the message; torch wants its own memory.
        images, state = np.array(obs["observation/images"]), np.array(obs["observation/state"])
        if rtc is None:
            return self.predictor.predict(images, state, prompt, cue, layout="hwc")
        try:
            actions = predict_rtc(self.predictor, images, state, prompt, cue, rtc.leftover,
                                  rtc.delay_steps, rtc.execution_horizon, layout="hwc",
                                  method=rtc.method)  # fmt: skip
        except RtcRequestError as error:
            raise ObservationError(str(error)) from error
        self.rtc_chunks += 1
        return actions

    def _ground(
        self,
        tasks: OrderedDict[str, _Task],
        task_id: str,
        frame: npt.NDArray[np.uint8],
        instruction: str,
    ) -> dict[str, Any] | None:
        """Ground a task; returns a reply when there is nothing to act on, else None."""
        transform = self._config.image_transform(frame.shape[1], frame.shape[0])
        result = ground_instruction(
            np.ascontiguousarray(frame),
            instruction,
            self.backend,
            transform,
            cue_config_for(self.predictor.adapter),
        )
        if isinstance(result, NoCue):
            tasks.pop(task_id, None)
            return {
                "actions": np.zeros((0, len(PIPER_JOINT_NAMES)), np.float32),
                "grounding": {"status": result.kind.value, "reason": result.reason},
            }
        assert isinstance(result, CueReady)
        cue = np.asarray(result.cue, dtype=np.float32)
        tasks[task_id] = _Task(result.prompt, cue, result.grounded.target.label)
        tasks.move_to_end(task_id)
        while len(tasks) > self._max_tasks:
            tasks.popitem(last=False)
        return None

    def reset(self) -> None:
        self._clients.clear()
        self.predictor.reset()


def _task_done(obs: dict[str, Any]) -> bool:
    value = obs.get("task/done", False)
    if not isinstance(value, bool | np.bool_):
        raise ObservationError(f"task/done: expected a boolean, got {type(value).__name__}")
    return bool(value)
