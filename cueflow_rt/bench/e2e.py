"""Benchmark: observation -> chunk over the real websocket, at the 15 Hz action rate.

``cueflow bench e2e``. The policy server (the steered built-in policy: System 2 once, then
steered chunks) runs in this process on loopback; a client sends one observation per action
period and waits for the chunk. An injected network round trip (``--delay-ms``, split evenly
before the send and after the reply) stands in for the paper's workstation link. Reported per
delay: latency p50/p99/max including the injected delay, the server's own inference time, and
deadline misses (a chunk later than one action period, 66.7 ms at 15 Hz).

With ``--base``/``--adapter`` it serves those checkpoints; otherwise randomly initialized models
of the default size (timing does not depend on the weights).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any

import numpy as np


def _predictor(base: Path | None, adapter: Path | None) -> Any:
    import torch

    from cueflow_rt.policy.config import BaseConfig
    from cueflow_rt.policy.model import CueflowVLA
    from cueflow_rt.steer import AdapterConfig, CueAdapter
    from cueflow_rt.steer.predictor import ChunkPredictor

    if base is not None:
        return ChunkPredictor.from_checkpoints(base, adapter)
    torch.manual_seed(0)
    model = CueflowVLA(BaseConfig())
    steer = CueAdapter(AdapterConfig.for_policy(model.spec, model.config.cue_grid, "per_dim"))
    return ChunkPredictor(model, steer)


def _scene_frame() -> tuple[np.ndarray, str]:
    from cueflow_rt.arm.kinematics import PiperKinematics
    from cueflow_rt.sim.render import Renderer
    from cueflow_rt.sim.scene import Setting, Viewpoint
    from cueflow_rt.sim.setup import CameraSetup, build_scene

    scene = build_scene(Setting.III, 4, Viewpoint.TRAINING, CameraSetup.from_profiles())
    frame = Renderer(PiperKinematics.from_profile("piper")).render(
        scene.world, scene.third_person.camera(0)
    )
    return frame.rgb, f"give me the bag with order number {scene.target_bag.spec.tag_value}"


def run(
    cycles: int, delays_ms: list[float], base: Path | None, adapter: Path | None
) -> list[dict[str, float]]:
    import torch

    from cueflow_rt.grounding import OfflineBackend
    from cueflow_rt.runtime.client import PolicyClient
    from cueflow_rt.runtime.server import PolicyServer, ServerConfig, ServerThread
    from cueflow_rt.runtime.service import CueSteeredPolicy

    torch.set_num_threads(1)  # the policy on one core, as the budget says
    predictor = _predictor(base, adapter)
    config = predictor.base.config
    frame, instruction = _scene_frame()
    view = config.image_transform(frame.shape[1], frame.shape[0]).apply(frame)
    obs: dict[str, Any] = {
        "observation/images": np.stack([view] * config.num_cameras).astype(np.uint8),
        "observation/state": np.zeros(config.state_dim, np.float32),
        "prompt": instruction,
        "task/id": "bench",
    }
    period = 1.0 / 15.0
    rows = []
    policy = CueSteeredPolicy(predictor, OfflineBackend())
    with ServerThread(PolicyServer(policy, ServerConfig(port=0))) as server:
        client = PolicyClient(server.uri)
        client.infer({**obs, "task/first_frame": frame})  # System 2 once, as at task start
        for delay_ms in delays_ms:
            half = delay_ms / 2000.0
            latencies, infer_ms = [], []
            next_tick = time.perf_counter()
            for _ in range(cycles):
                start = time.perf_counter()
                time.sleep(half)
                reply = client.infer(obs)
                time.sleep(half)
                latencies.append((time.perf_counter() - start) * 1e3)
                infer_ms.append(float(reply["server_timing"]["infer_ms"]))
                next_tick += period
                time.sleep(max(0.0, next_tick - time.perf_counter()))
            lat = np.asarray(latencies)
            rows.append(
                {
                    "delay_ms": delay_ms,
                    "p50_ms": float(np.percentile(lat, 50)),
                    "p99_ms": float(np.percentile(lat, 99)),
                    "max_ms": float(lat.max()),
                    "server_infer_p50_ms": float(np.percentile(infer_ms, 50)),
                    "deadline_misses": int((lat > period * 1e3).sum()),
                    "cycles": cycles,
                }
            )
        client.close()
    return rows


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="cueflow bench e2e", description=__doc__)
    parser.add_argument("--cycles", type=int, default=1000)
    parser.add_argument("--delay-ms", type=float, nargs="+", default=[0.0, 40.0, 80.0])
    parser.add_argument("--base", type=Path)
    parser.add_argument("--adapter", type=Path)
    args = parser.parse_args(argv)
    rows = run(args.cycles, args.delay_ms, args.base, args.adapter)
    print("| injected RTT ms | p50 ms | p99 ms | max ms | server infer p50 ms | misses / cycles |")
    print("|---:|---:|---:|---:|---:|---:|")
    for r in rows:
        print(
            f"| {r['delay_ms']:.0f} | {r['p50_ms']:.1f} | {r['p99_ms']:.1f} | {r['max_ms']:.1f} | "
            f"{r['server_infer_p50_ms']:.1f} | {r['deadline_misses']} / {r['cycles']} |"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
