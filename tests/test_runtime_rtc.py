"""Real-time chunking through `cueflow serve`'s policy over a real websocket on 127.0.0.1.

The served policy is CueSteeredPolicy over a tiny, randomly initialized, steered predictor (the
benchmark's server builds the same one and serves the same class). A reference predictor with
identical weights and noise seed, called directly through predict_rtc, says what the server
must return: the leftover's real steps padded with the last real action (not the client's
padding), the client's delay, s = max(1, d) by default, the cue steering and RTC composed by the
sampler. Refusals are text frames to the one client; others keep being served.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest
import torch

from cueflow_rt.arm.kinematics import PiperKinematics
from cueflow_rt.bench.e2e_server import build_predictor
from cueflow_rt.grounding import OfflineBackend
from cueflow_rt.runtime.client import PolicyClient, ServerError
from cueflow_rt.runtime.server import PolicyServer, ServerConfig, ServerThread
from cueflow_rt.runtime.service import CueSteeredPolicy
from cueflow_rt.sim.render import Renderer
from cueflow_rt.sim.scene import Setting, Viewpoint
from cueflow_rt.sim.setup import CameraSetup, build_scene
from cueflow_rt.steer.predictor import ChunkPredictor
from cueflow_rt.steer.rtc_predict import predict_rtc

pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning")


@pytest.fixture(scope="module")
def scene() -> tuple[str, np.ndarray]:
    built = build_scene(Setting.III, 4, Viewpoint.TRAINING, CameraSetup.from_profiles())
    frame = Renderer(PiperKinematics.from_profile("piper")).render(
        built.world, built.third_person.camera(0)
    )
    return f"Give me the bag with order number {built.target_bag.spec.tag_value}", frame.rgb


@pytest.fixture
def served() -> Iterator[tuple[ServerThread, CueSteeredPolicy]]:
    torch.set_num_threads(1)
    policy = CueSteeredPolicy(build_predictor(tiny=True), OfflineBackend())
    with ServerThread(PolicyServer(policy, ServerConfig(port=0))) as running:
        yield running, policy


def images(predictor: ChunkPredictor, frame: np.ndarray) -> np.ndarray:
    config = predictor.base.config
    view = config.image_transform(frame.shape[1], frame.shape[0]).apply(frame)
    return np.stack([view] * config.num_cameras).astype(np.uint8)


class Task:
    """One task's observations, and the same requests made directly on a reference predictor."""

    def __init__(self, instruction: str, frame: np.ndarray) -> None:
        self.ref = build_predictor(tiny=True)  # the same weights and noise seed as the server's
        self.instruction, self.frame = instruction, frame
        self.images = images(self.ref, frame)
        self.state = np.array([0.0, 0.04, -0.04, 0.0, 0.0, 0.0, 0.02], np.float32)

    def obs(self, task: str, *, first: bool = False, **extra: Any) -> dict[str, Any]:
        out: dict[str, Any] = {
            "observation/images": self.images,
            "observation/state": self.state,
            "prompt": self.instruction,
            "task/id": task,
            **extra,
        }
        if first:
            out["task/first_frame"] = self.frame
        return out


def padded_with_zeros(real: np.ndarray, horizon: int) -> np.ndarray:
    return np.concatenate([real, np.zeros((horizon - len(real), 7), np.float32)])


def test_the_server_inpaints_onto_the_leftover_as_predict_rtc_does(
    served: tuple[ServerThread, CueSteeredPolicy], scene: tuple[str, np.ndarray]
) -> None:
    server, policy = served
    task = Task(*scene)
    client = PolicyClient(server.uri)
    assert "rtc/leftover" in client.metadata["observation_spec"]["optional"]
    assert "rtc/delay_steps" in client.action_spec.extras["rtc_inputs"]
    # A base trained without committed prefixes: inference-time (guided) RTC.
    assert client.action_spec.extras["rtc_mode"] == "guided"
    assert client.action_spec.extras["rtc_prefix_delays"] == []
    horizon = client.action_spec.horizon

    first = client.infer(task.obs("t", first=True))
    assert first["rtc"] is False and first["grounding"]["status"] == "ready"
    cue = np.array(first["cue"])  # off the wire it is read-only
    assert cue.any()  # steered: the cue is System 2's, not the zero cue
    ref_first = task.ref.predict(task.images, task.state, first["grounding"]["prompt"], cue,
                                 layout="hwc")  # fmt: skip
    np.testing.assert_allclose(first["actions"], ref_first, atol=1e-5)

    # Two steps of the first chunk ran while this request was out; the client pads what is
    # left of its plan with zeros and says how many rows are real.
    d, real = 2, first["actions"][2:].astype(np.float32)
    reply = client.infer(
        task.obs("t", **{"rtc/leftover": padded_with_zeros(real, horizon),
                         "rtc/real_steps": np.int64(len(real)), "rtc/delay_steps": np.int64(d)})
    )  # fmt: skip
    assert reply["rtc"] is True and policy.rtc_chunks == 1
    prompt = first["grounding"]["prompt"]
    expected = predict_rtc(task.ref, task.images, task.state, prompt, cue, real, d, max(1, d),
                           layout="hwc")  # fmt: skip
    np.testing.assert_allclose(reply["actions"], expected, atol=1e-5)
    # Frozen steps are pulled onto the plan the robot is executing: closer than a plain chunk.
    plain = task.ref.predict(task.images, task.state, prompt, cue, layout="hwc")
    err_rtc = np.abs(reply["actions"][:d] - real[:d]).max()
    assert err_rtc < np.abs(plain[:d] - real[:d]).max()

    # The zero padding taken literally (real_steps = H) would be another request: the server
    # used the real steps only.
    literal = predict_rtc(task.ref, task.images, task.state, prompt, cue,
                          padded_with_zeros(real, horizon), d, max(1, d), layout="hwc")  # fmt: skip
    assert not np.allclose(literal, expected, atol=1e-4)

    # The done signal still switches to the zero cue on an RTC request.
    done = client.infer(task.obs("t", **{"rtc/leftover": real, "rtc/delay_steps": np.int64(1),
                                         "task/done": True}))  # fmt: skip
    assert done["rtc"] is True and not done["cue"].any()
    client.close()


LEFTOVER = np.zeros((4, 7), np.float32)
BAD_REQUESTS: list[tuple[dict[str, Any], str]] = [
    ({"rtc/delay_steps": np.int64(1)}, "without rtc/leftover"),
    ({"rtc/leftover": LEFTOVER}, "rtc/leftover needs 'rtc/delay_steps'"),
    ({"rtc/leftover": LEFTOVER, "rtc/delay_steps": np.int64(5)}, "H / 2"),  # H = 8
    ({"rtc/leftover": LEFTOVER, "rtc/delay_steps": 1, "rtc/real_steps": 0}, "rtc/real_steps"),
    ({"rtc/leftover": LEFTOVER[:, :6], "rtc/delay_steps": np.int64(1)}, "shape"),
]


def test_a_bad_rtc_request_is_refused_and_other_clients_are_served(
    served: tuple[ServerThread, CueSteeredPolicy], scene: tuple[str, np.ndarray]
) -> None:
    server, _ = served
    task = Task(*scene)
    good = PolicyClient(server.uri)
    good.infer(task.obs("g", first=True))
    for fields, message in BAD_REQUESTS:
        bad = PolicyClient(server.uri)  # a task is its connection's: this one grounds its own
        bad.infer(task.obs("g", first=True))
        with pytest.raises(ServerError, match=message):
            bad.infer(task.obs("g", **fields))
        bad.close()
        reply = good.infer(task.obs("g", **{"rtc/leftover": LEFTOVER[:3],
                                            "rtc/delay_steps": np.int64(1)}))  # fmt: skip
        assert reply["rtc"] is True and reply["actions"].shape == (8, 7)
    good.close()
