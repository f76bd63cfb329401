"""One request to a running ``cueflow serve`` through the project's client (the last step of
scripts/lerobot_end_to_end.sh): wait until the server listens on 127.0.0.1, check its specs
against the emulated arm's profile (the robot side's ``check_server``), send a setting-I
scene's camera views and state, and print what came back."""

from __future__ import annotations

import argparse
import socket
import time

import numpy as np

from cueflow_rt.arm.kinematics import PiperKinematics
from cueflow_rt.bridge.server_check import check_server
from cueflow_rt.config import load_arm_profile
from cueflow_rt.grounding.transform import PolicyImageTransform
from cueflow_rt.runtime.client import PolicyClient
from cueflow_rt.sim.render import Renderer
from cueflow_rt.sim.scene import Setting, Viewpoint
from cueflow_rt.sim.setup import CameraSetup, build_scene

PROMPT = "pick up the black bag and put it into the box"


def wait_for_port(port: int, seconds: float) -> None:
    """Polled: the server prints no readiness line."""
    deadline = time.monotonic() + seconds
    while True:
        try:
            socket.create_connection(("127.0.0.1", port), timeout=1).close()
            return
        except OSError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.5)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--port", type=int, required=True)
    parser.add_argument("--seed", type=int, default=20000, help="the setting-I scene")
    parser.add_argument("--wait", type=float, default=300.0, help="seconds to wait for it")
    args = parser.parse_args()
    wait_for_port(args.port, args.wait)
    client = PolicyClient(f"ws://127.0.0.1:{args.port}")
    spec = client.action_spec
    profile = load_arm_profile("piper_emulated")
    contract = check_server(spec, client.observation_spec, profile)
    print(f"check_server: image_size {contract.image_size}, horizon {contract.horizon}")
    scene = build_scene(Setting.I, args.seed, Viewpoint.TRAINING, CameraSetup.from_profiles())
    frame = Renderer(PiperKinematics(profile)).render(scene.world, scene.third_person.camera(0)).rgb
    # The served view is the camera letterboxed to the policy's side, as the runtime sends it.
    side, rows = contract.image_size, int(spec.extras["cue_grid"][0])
    transform = PolicyImageTransform(frame.shape[1], frame.shape[0], side, side, side // rows)
    view = transform.apply(frame)
    started = time.perf_counter()
    reply = client.infer(
        {
            "observation/images": np.stack([view, view]).astype(np.uint8),
            "observation/state": np.zeros(7, np.float32),
            "prompt": PROMPT,
            "task/id": "end-to-end",
            "task/first_frame": frame,
        }
    )
    elapsed_ms = (time.perf_counter() - started) * 1e3
    actions = np.asarray(reply["actions"])
    grounding = reply.get("grounding", {})
    finite = bool(np.isfinite(actions).all())
    print(f"reply in {elapsed_ms:.0f} ms: actions {actions.shape}, all finite: {finite}")
    print(f"grounding: {grounding.get('status')}, prompt {grounding.get('prompt')!r}")
    print("first action:", np.array2string(actions[0], precision=4))
    client.close()


if __name__ == "__main__":
    main()
