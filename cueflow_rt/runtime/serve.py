"""``cueflow serve``: the steered policy behind openpi's websocket protocol.

    cueflow serve --base CKPT_DIR [--adapter CKPT_DIR] [--host 127.0.0.1] [--port 8000]
    cueflow serve --base lerobot:POLICY_DIR [--adapter CKPT_DIR] ...

``--base`` is a built-in base checkpoint or a LeRobot flow policy directory (SmolVLA, pi0,
with its saved normalizer statistics), with or without the ``lerobot:`` prefix.

Binds loopback by default; any other address needs ``--api-key`` (or ``CUEFLOW_API_KEY``).
Torch gets one thread by default: on a 2-core robot bridge the control loop needs the other.
"""

from __future__ import annotations

import argparse
import logging
import os
from pathlib import Path


def serve_main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="cueflow serve", description=__doc__)
    parser.add_argument(
        "--base", required=True, help="base checkpoint directory, or lerobot:DIR (a LeRobot policy)"
    )
    parser.add_argument("--adapter", type=Path, help="adapter checkpoint directory (steering)")
    parser.add_argument("--host", default="127.0.0.1")
    parser.add_argument("--port", type=int, default=8000)
    parser.add_argument("--api-key", default=os.environ.get("CUEFLOW_API_KEY"))
    parser.add_argument("--threads", type=int, default=1, help="torch threads")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)

    import torch

    from cueflow_rt.grounding import OfflineBackend
    from cueflow_rt.runtime.server import PolicyServer, ServerConfig
    from cueflow_rt.runtime.service import CueSteeredPolicy
    from cueflow_rt.steer.predictor import ChunkPredictor

    torch.set_num_threads(args.threads)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    predictor = ChunkPredictor.from_checkpoints(
        args.base, args.adapter, device=args.device, seed=args.seed
    )
    config = ServerConfig(host=args.host, port=args.port, api_key=args.api_key)
    server = PolicyServer(CueSteeredPolicy(predictor, OfflineBackend()), config)
    logging.getLogger("cueflow.serve").info("serving on ws://%s:%d", args.host, args.port)
    try:
        server.serve_forever()
    except KeyboardInterrupt:
        pass
    finally:
        server.close()
    return 0
