"""The policy server of the end-to-end benchmark, in its own process (as on the workstation).

``python -m cueflow_rt.bench.e2e_server [--base CKPT [--adapter CKPT]] [--tiny]`` serves the
steered policy on loopback (a free port) with torch on one thread and prints one JSON line,
``{"port": N}``, once it listens; it serves until stdin closes or SIGTERM.

It serves ``cueflow serve``'s policy (:class:`~cueflow_rt.runtime.service.CueSteeredPolicy`),
real-time chunking included: ``rtc/leftover`` ((n, 7) float32, raw units: the robot's plan from
the observation's step on), ``rtc/delay_steps`` and ``rtc/execution_horizon`` (ints; see
:mod:`cueflow_rt.runtime.rtc_fields`). With them the chunk is inpainted onto the leftover
(:func:`cueflow_rt.steer.rtc_predict.predict_rtc`); the reply says ``rtc: true``.

Without checkpoints the models are randomly initialized at the default size (timing does not
depend on the weights) with action statistics centred on the arm's rest pose and a small
spread, so the chunks the benchmark's bridge executes stay inside the safe workspace.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
from pathlib import Path
from types import FrameType

from cueflow_rt.runtime.service import CueSteeredPolicy
from cueflow_rt.steer.predictor import ChunkPredictor

# The rest pose of the PiPER profile and a small open gripper: where untrained chunks land.
SAFE_CENTRE = (0.0, 0.04, -0.04, 0.0, 0.0, 0.0, 0.02)
SAFE_SPREAD = (0.01, 0.01, 0.01, 0.01, 0.01, 0.01, 0.002)


def build_predictor(
    base: Path | None = None,
    adapter: Path | None = None,
    *,
    tiny: bool = False,
    num_steps: int | None = None,
    seed: int = 0,
) -> ChunkPredictor:
    """The served predictor: checkpoints, or untrained models centred on a safe pose."""
    # torch loads when the benchmark runs, not when `cueflow bench` lists or helps.
    import torch

    from cueflow_rt.policy.config import BaseConfig, tiny_base_config
    from cueflow_rt.policy.model import CueflowVLA
    from cueflow_rt.steer import AdapterConfig, CueAdapter

    if base is not None:
        return ChunkPredictor.from_checkpoints(base, adapter, num_steps=num_steps)
    torch.manual_seed(seed)
    model = CueflowVLA(tiny_base_config() if tiny else BaseConfig())
    centre = torch.tensor(SAFE_CENTRE)
    model.set_normalization(centre, torch.tensor(SAFE_SPREAD), centre, torch.full((7,), 0.1))
    steer = CueAdapter(AdapterConfig.for_policy(model.spec, model.config.cue_grid, "per_dim"))
    with torch.no_grad():  # a non-zero head, so steering does real work (bench policy does too)
        steer.film.out.weight.normal_(0.0, 0.05)
    return ChunkPredictor(model, steer, num_steps=num_steps)


def main(argv: list[str] | None = None) -> int:
    # torch loads when the benchmark runs, not when `cueflow bench` lists or helps.
    import torch

    from cueflow_rt.grounding import OfflineBackend
    from cueflow_rt.runtime.server import PolicyServer, ServerConfig, ServerThread

    parser = argparse.ArgumentParser(prog="python -m cueflow_rt.bench.e2e_server")
    parser.add_argument("--base", type=Path)
    parser.add_argument("--adapter", type=Path)
    parser.add_argument("--tiny", action="store_true", help="a tiny untrained model (tests)")
    parser.add_argument(
        "--flow-steps", type=int, help="Euler steps per chunk (default: the base's)"
    )
    parser.add_argument("--compile", action="store_true", help="compile the action expert")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)  # the policy on one core, as the budget says
    predictor = build_predictor(args.base, args.adapter, tiny=args.tiny, num_steps=args.flow_steps)
    if args.compile:
        predictor.compile_expert()  # before the port is printed: no request waits for it
    policy = CueSteeredPolicy(predictor, OfflineBackend())
    stop = threading.Event()

    def on_term(signum: int, frame: FrameType | None) -> None:
        stop.set()

    signal.signal(signal.SIGTERM, on_term)
    with ServerThread(PolicyServer(policy, ServerConfig(port=0))) as server:
        print(json.dumps({"port": server.port}), flush=True)

        def watch_stdin() -> None:
            sys.stdin.read()
            stop.set()

        watcher = threading.Thread(target=watch_stdin, daemon=True)
        watcher.start()  # the parent closing our stdin (or dying) ends the server
        stop.wait()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
