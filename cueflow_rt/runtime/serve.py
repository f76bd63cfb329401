"""``cueflow serve``: the steered policy behind openpi's websocket protocol.

    cueflow serve --base CKPT_DIR [--adapter CKPT_DIR] [--host 127.0.0.1] [--port 8000]
    cueflow serve --base lerobot:POLICY_DIR [--adapter CKPT_DIR] ...

``--base`` is a built-in base checkpoint or a LeRobot flow policy directory (SmolVLA, pi0,
with its saved normalizer statistics), with or without the ``lerobot:`` prefix.

Binds loopback by default; any other address needs an API key. The key comes from
``CUEFLOW_API_KEY`` or ``--api-key-file PATH`` (a file holding only the key); ``--api-key KEY``
works too but puts the key in every user's ``ps``. With ``--tls-cert``/``--tls-key`` (PEM) the
server speaks ``wss://``, so the key does not cross the network in clear.
Torch gets one thread by default: on a 2-core robot bridge the control loop needs the other.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
from pathlib import Path

from cueflow_rt.noise_scale import add_chunk_samples_argument, check_noise_scale
from cueflow_rt.runtime.server import PolicyServer, ServerConfig, ServerConfigError, is_loopback

log = logging.getLogger("cueflow.serve")


def serve_main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="cueflow serve", description=__doc__)
    parser.add_argument(
        "--base", required=True, help="base checkpoint directory, or lerobot:DIR (a LeRobot policy)"
    )
    parser.add_argument("--adapter", type=Path, help="adapter checkpoint directory (steering)")
    parser.add_argument("--host", default="127.0.0.1")
    parser.add_argument("--port", type=int, default=8000)
    parser.add_argument("--api-key", help="visible in ps: prefer CUEFLOW_API_KEY or a key file")
    parser.add_argument("--api-key-file", type=Path, help="a file holding the API key")
    parser.add_argument("--tls-cert", help="PEM certificate chain: serve wss://")
    parser.add_argument("--tls-key", help="the certificate's PEM private key")
    parser.add_argument(
        "--idle-timeout", type=float, default=ServerConfig.idle_timeout_s, metavar="S",
        help="close a connection that sends no request for S seconds",
    )  # fmt: skip
    parser.add_argument("--threads", type=int, default=1, help="torch threads")
    parser.add_argument(
        "--flow-steps", type=int, help="Euler steps per chunk (default: the base's)"
    )
    parser.add_argument(
        "--noise-scale",
        type=float,
        default=1.0,
        help="std of the noise a chunk starts from (1: the training prior; 0.5: colder)",
    )
    add_chunk_samples_argument(parser)
    parser.add_argument(
        "--compile", action="store_true",
        help="compile the built-in base's action expert (torch.compile) before serving",
    )  # fmt: skip
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    try:  # refused before anything loads: a one-line reason, no traceback
        config = _server_config(args)
        config.check()
        if args.flow_steps is not None and args.flow_steps < 1:
            raise ServerConfigError(f"--flow-steps must be at least 1, got {args.flow_steps}")
        try:
            check_noise_scale(args.noise_scale)
        except ValueError:
            raise ServerConfigError(f"--noise-scale must be >= 0, got {args.noise_scale}") from None
        config.ssl_context()
    except ServerConfigError as error:
        print(f"cueflow serve: {error}", file=sys.stderr)
        return 2
    return _serve(args, config)


def _server_config(args: argparse.Namespace) -> ServerConfig:
    return ServerConfig(
        host=args.host,
        port=args.port,
        api_key=_api_key(args),
        idle_timeout_s=args.idle_timeout,
        tls_cert=args.tls_cert,
        tls_key=args.tls_key,
    )


def _api_key(args: argparse.Namespace) -> str | None:
    """The key from the file, the command line or ``CUEFLOW_API_KEY``, at most one of the first
    two."""
    if args.api_key_file is not None and args.api_key is not None:
        raise ServerConfigError("pass --api-key or --api-key-file, not both")
    if args.api_key_file is not None:
        try:
            key = args.api_key_file.read_text().strip()
        except OSError as error:
            raise ServerConfigError(f"cannot read the API key file: {error}") from None
        if not key:
            raise ServerConfigError(f"the API key file {args.api_key_file} is empty")
        return str(key)
    if args.api_key is not None:
        log.warning("--api-key is visible to every user in ps: prefer CUEFLOW_API_KEY")
        return str(args.api_key)
    return os.environ.get("CUEFLOW_API_KEY") or None


def _serve(args: argparse.Namespace, config: ServerConfig) -> int:
    # torch and the steered policy load after the configuration checks: `--help` and a refused
    # configuration answer at once.
    import torch

    from cueflow_rt.grounding import OfflineBackend
    from cueflow_rt.policy.errors import ExpertCompileError
    from cueflow_rt.runtime.service import CueSteeredPolicy
    from cueflow_rt.steer.predictor import ChunkPredictor

    torch.set_num_threads(args.threads)
    predictor = ChunkPredictor.from_checkpoints(
        args.base,
        args.adapter,
        device=args.device,
        num_steps=args.flow_steps,
        seed=args.seed,
        noise_scale=args.noise_scale,
        samples=args.chunk_samples,
    )
    if args.compile:
        try:
            log.info("action expert compiled in %.1f s", predictor.compile_expert())
        except ExpertCompileError as error:
            print(f"cueflow serve: {error}", file=sys.stderr)
            return 2
    server = PolicyServer(CueSteeredPolicy(predictor, OfflineBackend()), config)
    scheme = "wss" if config.tls else "ws"
    if config.api_key and not config.tls and not is_loopback(config.host):
        log.warning("the API key crosses the network in clear: pass --tls-cert/--tls-key")
    log.info("serving on %s://%s:%d", scheme, args.host, args.port)
    try:
        server.serve_forever()
    except KeyboardInterrupt:
        pass
    finally:
        server.close()
    return 0
