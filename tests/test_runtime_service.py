"""The workstation's policy behind the real server: System 2 once per task, steered chunks after.

The base and the adapter are small randomly initialized models built here (no checkpoint, no
hub); the scene is rendered by the simulator; System 2 is the offline backend.
"""

from __future__ import annotations

import re
from collections.abc import Iterator
from typing import Any

import numpy as np
import numpy.typing as npt
import pytest
import torch

from cueflow_rt.grounding import OfflineBackend
from cueflow_rt.grounding.system2 import CueReady, ground_instruction
from cueflow_rt.policy.config import BaseConfig
from cueflow_rt.policy.model import CueflowVLA
from cueflow_rt.runtime import wire
from cueflow_rt.runtime.client import PolicyClient, ServerError
from cueflow_rt.runtime.server import PolicyServer, ServerConfig, ServerThread
from cueflow_rt.runtime.service import CueSteeredPolicy
from cueflow_rt.sim.scene import Scene
from cueflow_rt.steer.predictor import ChunkPredictor

pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning")


@pytest.fixture(scope="module")
def server() -> Iterator[ServerThread]:
    torch.manual_seed(0)
    torch.set_num_threads(1)
    predictor = ChunkPredictor(CueflowVLA(BaseConfig()), seed=0)
    policy = CueSteeredPolicy(predictor, OfflineBackend(), max_tasks=2)
    with ServerThread(PolicyServer(policy, ServerConfig(port=0))) as running:
        yield running


def policy_images(config: BaseConfig, frame: np.ndarray) -> np.ndarray:
    view = config.image_transform(frame.shape[1], frame.shape[0]).apply(frame)
    return np.stack([view, view]).astype(np.uint8)  # the wrist view stands in: same shape


def request(frame: np.ndarray, instruction: str, task: str, first: bool) -> dict[str, Any]:
    obs: dict[str, Any] = {
        "observation/images": policy_images(BaseConfig(), frame),
        "observation/state": np.zeros(7, np.float32),
        "prompt": instruction,
        "task/id": task,
    }
    if first:
        obs["task/first_frame"] = frame
    return obs


def test_grounds_once_then_serves_steered_chunks(
    server: ServerThread, setting_iii_frame: tuple[Scene, npt.NDArray[np.uint8]]
) -> None:
    scene, frame = setting_iii_frame
    instruction = f"Give me the bag with order number {scene.target_bag.spec.tag_value}"
    client = PolicyClient(server.uri)
    assert client.action_spec.horizon == BaseConfig().horizon
    first = client.infer(request(frame, instruction, "t1", first=True))
    assert first["actions"].shape == (16, 7) and np.isfinite(first["actions"]).all()
    assert first["grounding"]["status"] == "ready"
    # The cue in the reply is System 2's, built through the policy's own image transform.
    expected = ground_instruction(
        frame, instruction, OfflineBackend(), BaseConfig().image_transform(1280, 720)
    )
    assert isinstance(expected, CueReady)
    np.testing.assert_array_equal(first["cue"], expected.cue)
    assert first["grounding"]["prompt"] == expected.prompt
    later = client.infer(request(frame, instruction, "t1", first=False))
    np.testing.assert_array_equal(later["cue"], first["cue"])
    done = client.infer({**request(frame, instruction, "t1", first=False), "task/done": True})
    assert not done["cue"].any()  # the zero cue ends the task
    client.close()


def test_ungroundable_instruction_gets_no_actions_and_a_reason(
    server: ServerThread, setting_iii_frame: tuple[Scene, npt.NDArray[np.uint8]]
) -> None:
    _, frame = setting_iii_frame
    client = PolicyClient(server.uri)
    for instruction, status in (
        ("the bag with order number 8", "not_found"),
        ("put it in the box", "unparsed"),
    ):
        reply = client.infer(request(frame, instruction, "t2", first=True))
        assert reply["actions"].shape == (0, 7)
        assert reply["grounding"]["status"] == status and reply["grounding"]["reason"]
    client.close()


def test_a_task_without_grounding_is_refused(server: ServerThread) -> None:
    client = PolicyClient(server.uri)
    frame = np.zeros((720, 1280, 3), np.uint8)
    with pytest.raises(ServerError, match="no grounding yet"):
        client.infer(request(frame, "give me the red bag", "never-grounded", first=False))


def test_tasks_are_bounded(
    server: ServerThread, setting_iii_frame: tuple[Scene, npt.NDArray[np.uint8]]
) -> None:
    scene, frame = setting_iii_frame
    instruction = f"order {scene.target_bag.spec.tag_value} please"
    client = PolicyClient(server.uri)
    for task in ("a", "b", "c"):  # max_tasks=2: "a" is forgotten
        client.infer(request(frame, instruction, task, first=True))
    client.infer(request(frame, instruction, "c", first=False))
    with pytest.raises(ServerError, match="no grounding yet"):
        client.infer(request(frame, instruction, "a", first=False))


def test_serve_command_serves_saved_checkpoints(tmp_path: Any) -> None:
    """`cueflow serve` in its own process, on checkpoints saved here; a client gets a chunk."""
    import socket
    import subprocess
    import sys
    import time

    from cueflow_rt.policy.checkpoint import save_base

    torch.manual_seed(1)
    save_base(tmp_path / "base", CueflowVLA(BaseConfig()))
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    process = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "cueflow_rt.cli",
            "serve",
            "--base",
            str(tmp_path / "base"),
            "--port",
            str(port),
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
    )
    try:
        client = None
        for _ in range(100):  # the server imports torch first: wait for it, bounded
            try:
                client = PolicyClient(f"ws://127.0.0.1:{port}", retries=0, connect_timeout_s=1)
                break
            except Exception:
                time.sleep(0.2)
        assert client is not None, "the server did not come up"
        frame = np.zeros((720, 1280, 3), np.uint8)
        reply = client.infer(request(frame, "give me the red bag", "t", first=True))
        assert reply["grounding"]["status"] == "not_found"  # an empty table: nothing to ground
        client.close()
    finally:
        process.terminate()
        process.wait(timeout=10)


# ---- task state per connection ----------------------------------------------------------------


def wait_for(condition: Any, what: str) -> None:
    import time

    for _ in range(500):  # the server forgets a client on its own thread: bounded wait
        if condition():
            return
        time.sleep(0.01)
    raise AssertionError(f"never happened: {what}")


def test_task_state_belongs_to_its_connection(
    server: ServerThread, setting_iii_frame: tuple[Scene, npt.NDArray[np.uint8]]
) -> None:
    scene, frame = setting_iii_frame
    instruction = f"Give me the bag with order number {scene.target_bag.spec.tag_value}"
    policy = server.server.policy
    assert isinstance(policy, CueSteeredPolicy)
    before = policy.clients
    a = PolicyClient(server.uri)
    cue = a.infer(request(frame, instruction, "shared-id", first=True))["cue"]
    assert cue.any()
    # Another client's done signal for the same id ends nothing of A's: it names no task of its.
    b = PolicyClient(server.uri)
    with pytest.raises(ServerError, match="no grounding yet"):
        b.infer({**request(frame, instruction, "shared-id", first=False), "task/done": True})
    b.close()
    # Another client grounding more tasks than the bound (2 here) evicts its own, not A's.
    c = PolicyClient(server.uri)
    for task in ("x", "y", "z"):
        c.infer(request(frame, instruction, task, first=True))
    with pytest.raises(ServerError, match="no grounding yet"):
        c.infer(request(frame, instruction, "x", first=False))
    c.close()
    later = a.infer(request(frame, instruction, "shared-id", first=False))
    np.testing.assert_array_equal(later["cue"], cue)
    a.close()
    wait_for(lambda: policy.clients == before, "the closed clients' tasks forgotten")


# ---- typed errors for every bad input ---------------------------------------------------------

ERROR_LINE = re.compile(r"^(bad_message|bad_observation|policy_refused): [A-Za-z]+Error: [^\n]*$")


def raw_map(pairs: list[tuple[str, Any]]) -> bytes:
    """A msgpack map from (key, value) pairs, repeats kept (msgpack allows a key twice)."""
    body = b"".join(wire.pack(k) + wire.pack(v) for k, v in pairs)
    n = len(pairs)
    header = bytes([0x80 | n]) if n < 16 else b"\xde" + n.to_bytes(2, "big")
    return header + body


def refusal(uri: str, first: dict[str, Any] | None, message: bytes) -> str | None:
    """Sends ``first`` (an observation that grounds, or None) then ``message``; the server's
    text reply, or None when it answered with a chunk."""
    from websockets.sync.client import connect

    with connect(uri, max_size=None) as ws:
        ws.recv()  # metadata
        if first is not None:
            ws.send(wire.pack(first))
            assert isinstance(ws.recv(timeout=60), bytes)
        ws.send(message)
        reply = ws.recv(timeout=60)
    return reply if isinstance(reply, str) else None


def fuzz_cases(good: dict[str, Any]) -> Iterator[tuple[str, bytes]]:
    """(name, message): every key missing, doubled, or of another type, shape or extreme."""
    others: list[Any] = ["text", 7, None, [1, 2], {"k": 1}, np.zeros(3, np.float64),
                         np.zeros((0, 0, 3), np.uint8)]  # fmt: skip
    for key in [*good, "task/done", "rtc/leftover", "rtc/delay_steps", "rtc/real_steps"]:
        rest = [(k, v) for k, v in good.items() if k != key]
        if key in good:
            yield f"{key} missing", raw_map(rest)
            yield f"{key} doubled", raw_map([*good.items(), (key, good[key])])
        for i, value in enumerate(others):
            yield f"{key} as other {i}", raw_map([*rest, (key, value)])
    state = good["observation/state"]
    for extreme in (3e38, -3e38, np.inf, np.nan, 1e-45):
        yield (
            f"state {extreme}",
            raw_map([*good.items(), ("observation/state", state * 0 + extreme)]),
        )
    images = good["observation/images"]
    yield (
        "images with an extra axis",
        raw_map([*good.items(), ("observation/images", images[None])]),
    )
    yield "a list, not a map", wire.pack([1, 2, 3])
    yield "int8 of 300", raw_map([*good.items(), ("task/done", {"__npgeneric__": True, "data": 300, "dtype": "|i1"})])  # fmt: skip


def test_every_bad_input_gets_a_typed_one_line_error(
    server: ServerThread, setting_iii_frame: tuple[Scene, npt.NDArray[np.uint8]]
) -> None:
    scene, frame = setting_iii_frame
    instruction = f"Give me the bag with order number {scene.target_bag.spec.tag_value}"
    first = request(frame, instruction, "f", first=True)
    good = request(frame, instruction, "f", first=False)
    seen = set()
    for name, message in fuzz_cases(good):
        text = refusal(server.uri, first, message)
        if text is None:
            continue  # a chunk: the input was fine after all (e.g. an extra key)
        assert ERROR_LINE.match(text), f"{name}: {text!r}"
        assert "Traceback" not in text and ".py" not in text, f"{name}: {text!r}"
        seen.add(text.split(":")[0])
    assert {"bad_message", "bad_observation"} <= seen


@pytest.mark.parametrize(
    ("name", "code"),
    [
        ("int8 of 300", "bad_message"),
        ("first frame of shape (0, 0, 3)", "bad_observation"),
        ("task/done as an array", "bad_observation"),
        ("state of 3e38", "policy_refused"),
    ],
)
def test_the_inputs_that_escaped_as_tracebacks_get_typed_errors(
    server: ServerThread,
    setting_iii_frame: tuple[Scene, npt.NDArray[np.uint8]],
    name: str,
    code: str,
) -> None:
    scene, frame = setting_iii_frame
    instruction = f"Give me the bag with order number {scene.target_bag.spec.tag_value}"
    first = request(frame, instruction, "e", first=True)
    bad = request(frame, instruction, "e", first=False)
    if name == "int8 of 300":
        message = raw_map([*bad.items(), ("task/done", {"__npgeneric__": True, "data": 300, "dtype": "|i1"})])  # fmt: skip
    elif name.startswith("first frame"):
        first, message = None, wire.pack({**bad, "task/first_frame": np.zeros((0, 0, 3), np.uint8)})
    elif name.startswith("task/done"):
        message = wire.pack({**bad, "task/done": np.array([True, False])})
    else:
        message = wire.pack({**bad, "observation/state": np.full(7, 3e38, np.float32)})
    text = refusal(server.uri, first, message)
    assert text is not None and ERROR_LINE.match(text), text
    assert text.startswith(f"{code}: ")


# ---- the spec's example ------------------------------------------------------------------------


def test_the_spec_example_is_an_observation_the_server_takes(server: ServerThread) -> None:
    client = PolicyClient(server.uri)
    example = client.observation_spec.example()
    assert "rtc/leftover" not in example  # it needs rtc/delay_steps, which the spec cannot build
    reply = client.infer(example)  # a ServerError here is the bug
    assert reply["grounding"]["status"] in {"ready", "not_found", "unparsed", "ambiguous"}
    client.close()
