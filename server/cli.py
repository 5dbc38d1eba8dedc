"""`contextflow-serve`: flags -> ServerConfig, load the model, serve until SIGTERM/SIGINT, exit 0."""

from __future__ import annotations

import argparse
import asyncio
import logging
import os
import signal
import sys
from pathlib import Path
from typing import TYPE_CHECKING

from .config import ServerConfig

if TYPE_CHECKING:
    from ..protocol import Episode


def parse_args(argv: list[str] | None = None) -> ServerConfig:
    d = ServerConfig()
    p = argparse.ArgumentParser(prog="contextflow-serve", description="Serve a ContextFlow policy over websockets.")
    p.add_argument("--ckpt", type=Path, help="checkpoint to serve (default: the bundled one)")
    p.add_argument("--preset", help="serve this model preset with RANDOM weights (smoke tests, benchmarks); "
                                    "ignored with --ckpt")
    p.add_argument("--host", default=d.host)
    p.add_argument("--port", type=int, default=d.port, help="0 picks a free port (printed when listening)")
    p.add_argument("--device", default=d.device, help="auto | cpu | cuda[:N]")
    p.add_argument("--default-demo", type=Path, help="Episode .npz every session starts with (openpi clients)")
    p.add_argument("--torch-threads", type=int, help="torch intra-op threads for CPU serving (default: torch's)")
    p.add_argument("--max-sessions", type=int, default=d.max_sessions)
    p.add_argument("--max-frame-bytes", type=int, default=d.max_frame_bytes)
    p.add_argument("--max-queued-frames", type=int, default=d.max_queued_frames,
                   help="per session, received but not yet handled (memory bound: this x --max-frame-bytes)")
    p.add_argument("--cache-bytes", type=int, default=d.cache_bytes, help="demo cache budget (LRU eviction)")
    p.add_argument("--auth-token", default=os.environ.get("CONTEXTFLOW_AUTH_TOKEN", d.auth_token),
                   help="require 'Authorization: Api-Key|Bearer <token>' (default: $CONTEXTFLOW_AUTH_TOKEN, "
                        "which keeps the token out of the process list)")
    p.add_argument("--request-timeout", type=float, default=d.request_timeout_s, dest="request_timeout_s")
    p.add_argument("--batch-window-ms", type=float, default=d.batch_window_ms)
    p.add_argument("--max-batch", type=int, default=d.max_batch)
    p.add_argument("--drain-timeout", type=float, default=d.drain_timeout_s, dest="drain_timeout_s")
    p.add_argument("--no-warmup", action="store_false", dest="warmup", help="skip the start-up warm-up call")
    p.add_argument("--log-level", default="INFO")
    args = vars(p.parse_args(argv))
    logging.basicConfig(level=args.pop("log_level").upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    for name in ("max_sessions", "max_frame_bytes", "max_queued_frames", "cache_bytes", "max_batch"):
        if args[name] < 1:
            p.error(f"--{name.replace('_', '-')} must be >= 1")
    return ServerConfig(**args)


async def _serve(config: ServerConfig, default_demo: "Episode | None") -> None:
    from .app import App
    from .loading import load_policy

    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(sig, stop.set)
    policy = await asyncio.to_thread(load_policy, config.ckpt, config.preset, config.device, config.torch_threads)
    app = App(policy, config, default_demo=default_demo)

    def announce(host: str, port: int) -> None:
        print(f"listening on ws://{host}:{port}", flush=True)

    await app.run(stop, on_listening=announce)
    print("server stopped", flush=True)


def main(argv: list[str] | None = None) -> int:
    config = parse_args(argv)
    from ..protocol import ContextFlowError, Episode
    from .loading import NoModelError

    try:
        default_demo = Episode.load(config.default_demo) if config.default_demo else None
    except ValueError as exc:  # an unreadable --default-demo file
        print(f"contextflow-serve: --default-demo: {exc}", file=sys.stderr)
        return 2
    try:
        asyncio.run(_serve(config, default_demo))
    except (NoModelError, ContextFlowError) as exc:  # no model to serve, a default demo the model cannot take
        print(f"contextflow-serve: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
