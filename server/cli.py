"""`contextflow-serve`: flags -> ServerConfig, load the model, serve until SIGTERM/SIGINT, exit 0."""

from __future__ import annotations

import argparse
import asyncio
import ipaddress
import json
import logging
import os
import signal
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable

from ..protocol.cli_help import HelpFormatter
from .config import DTYPES, EVENT_LOOPS, RETARGETS, ServerConfig

log = logging.getLogger("contextflow.server")

if TYPE_CHECKING:
    from ..protocol import Episode


def build_parser() -> argparse.ArgumentParser:
    d = ServerConfig()
    p = argparse.ArgumentParser(prog="contextflow-serve", description="Serve a ContextFlow policy over websockets (and gRPC with --grpc-port).",
                                formatter_class=HelpFormatter)
    p.add_argument("--ckpt", type=Path, help="checkpoint folder to serve (unset: the bundled checkpoints/default)")
    p.add_argument("--preset", help="serve this model preset with RANDOM weights (smoke tests, benchmarks); "
                                    "ignored with --ckpt")
    p.add_argument("--host", default=d.host, help="address to listen on: 0.0.0.0 (or the LAN address) to serve "
                                                  "robots on other machines, with --auth-token")
    def knob(flag: str, kind: type, help: str, dest: str | None = None) -> None:
        """A flag for a ServerConfig field (`dest`, else the flag's name), defaulting to the field's default."""
        dest = dest or flag[2:].replace("-", "_")
        p.add_argument(flag, type=kind, default=getattr(d, dest), dest=dest, help=help)

    knob("--port", int, "0 picks a free port (printed when listening)")
    p.add_argument("--grpc-port", type=int, help="also serve gRPC (protocol/contextflow.proto) on this port, same "
                                                 "sessions, model and limits; 0 picks a free port (printed); needs "
                                                 "grpcio (the [server] extra)")
    p.add_argument("--tls-cert", type=Path, help="PEM certificate chain: serve wss:// and grpcs:// (with --tls-key)")
    p.add_argument("--tls-key", type=Path, help="PEM private key of --tls-cert")
    p.add_argument("--device", default=d.device, help="auto | cpu | cuda[:N]")
    p.add_argument("--dtype", default=d.dtype, choices=DTYPES,
                   help="compute precision: auto = bf16 autocast on a bf16-capable GPU, fp32 elsewhere")
    p.add_argument("--flow-steps", type=int, help="Euler steps per chunk (unset: the checkpoint's sampling.json, "
                                                  "else its config.json)")
    p.add_argument("--correction-scale", type=float, help="with an action prior: the learned correction's weight, "
                                                          "0 (the prior alone) to 1 (as trained); unset: the "
                                                          "checkpoint's")
    p.add_argument("--retarget", choices=RETARGETS, help="localize: move the demo's path to where its object and "
                                                         "destination are now, read off each episode's first image "
                                                         "through the demo's camera calibration (docs/SERVING.md); "
                                                         "unset: the checkpoint's")
    p.add_argument("--sampling", action="append", default=[], metavar="KEY=JSON",
                   help="one sampling.json setting for this server, over the checkpoint's (repeatable), e.g. "
                        "prior_dwell_m=0 or localize_image_size=[128,128] or localize_image_size=null (docs/ROBOT.md)")
    p.add_argument("--default-demo", type=Path, help="Episode .npz every session starts with (openpi clients)")
    p.add_argument("--torch-threads", type=int, help="torch intra-op threads for CPU serving (unset: torch's)")
    knob("--max-sessions", int, "connections served at once")
    knob("--max-frame-bytes", int, "largest websocket frame accepted (a subsampled demo must fit)")
    knob("--max-frame-elements", int, "msgpack arrays and maps per frame, plus their items: bounds decoding work and "
                                      "memory (numpy-encoded frames hold a few dozen)")
    knob("--max-queued-frames", int, "per session, received but not yet handled (memory bound: this x "
                                     "--max-frame-bytes)")
    knob("--cache-bytes", int, "demo cache budget (LRU eviction)")
    p.add_argument("--event-loop", default=d.event_loop, choices=EVENT_LOOPS,
                   help="auto = uvloop when installed (less Python per request than asyncio's loop), else asyncio")
    p.add_argument("--auth-token", help="require 'Authorization: Api-Key|Bearer <token>' (unset: "
                                        "$CONTEXTFLOW_AUTH_TOKEN, which keeps the token out of the process list; "
                                        "neither: no auth)")
    knob("--request-timeout", float, "seconds an infer or set_demo may take before it is answered with a timeout "
                                     "error", dest="request_timeout_s")
    knob("--max-sessions-per-address", int, "sessions one client IP address may hold (0: no cap; behind a proxy every "
                                            "robot shares one)")
    knob("--session-rate", float, "requests per second a session (a connection) may send on average; past it the "
                                  "server reads it no faster (back-pressure); 0: no budget. Per session, never per "
                                  "address (behind a balancer every robot shares one)")
    knob("--session-burst", float, "requests a session may send at once within --session-rate")
    knob("--rate-close-after", float, "close a session (rate_limited: websocket 1008, gRPC RESOURCE_EXHAUSTED) that "
                                      "stays over --session-rate this many seconds", dest="rate_close_after_s")
    knob("--probe-rate", float, "server-wide requests per second for GET /healthz and /metrics and gRPC Health and "
                                "Metadata (each probe is a connection of its own); over it they wait their turn; 0: "
                                "no budget")
    knob("--handshake-rate", float, "server-wide sessions opened per second (websocket handshakes, gRPC Session "
                                    "streams), in bursts of --max-sessions; over it they wait their turn; 0: no budget")
    knob("--budget-max-wait", float, "longest wait for a turn within --probe-rate or --handshake-rate; a request that "
                                     "would wait longer is refused after it (HTTP 429, gRPC RESOURCE_EXHAUSTED)",
         dest="budget_max_wait_s")
    knob("--max-write-buffer", int, "bytes queued for a peer that does not read (pongs included) before its "
                                    "connection is cut", dest="max_write_buffer_bytes")
    knob("--ping-interval", float, "seconds between keepalive pings", dest="ping_interval_s")
    knob("--ping-timeout", float, "seconds a ping may go unanswered, or replies unread, before the connection is cut",
         dest="ping_timeout_s")
    knob("--idle-timeout", float, "close a session that sent no frame for this many seconds (0: never)",
         dest="idle_timeout_s")
    knob("--max-normalized-abs", float, "refuse demo/observation values more than this many of the checkpoint's "
                                        "standard deviations from its mean (0: no bound; non-finite values are "
                                        "always refused)")
    knob("--batch-window-ms", float, "longest wait for other sessions' requests to batch with (only when requests "
                                     "coincide)")
    knob("--max-batch", int, "most requests in one model call")
    knob("--inline-max-ms", float, "a lone request whose model calls take less than this runs on the event loop "
                                   "thread, saving two thread handoffs; other sessions wait at most one such call "
                                   "(0: never)")
    knob("--drain-timeout", float, "on SIGTERM, seconds in-flight requests may take before sessions are closed",
         dest="drain_timeout_s")
    p.add_argument("--no-warmup", action="store_false", dest="warmup", help="skip the start-up warm-up call")
    p.add_argument("--log-level", default="INFO", help="DEBUG | INFO | WARNING | ERROR")
    return p


def parse_args(argv: list[str] | None = None) -> ServerConfig:
    p = build_parser()
    args = vars(p.parse_args(argv))
    logging.basicConfig(level=args.pop("log_level").upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    for name in ("max_sessions", "max_frame_bytes", "max_frame_elements", "max_queued_frames", "cache_bytes",
                 "max_batch", "max_write_buffer_bytes"):
        if args[name] < 1:
            p.error(f"--{_flag(name)} must be >= 1")
    for name in ("max_sessions_per_address", "idle_timeout_s", "max_normalized_abs", "session_rate", "probe_rate",
                 "handshake_rate", "budget_max_wait_s"):
        if args[name] < 0:
            p.error(f"--{_flag(name)} must be >= 0")
    for name in ("ping_interval_s", "ping_timeout_s", "rate_close_after_s"):
        if args[name] <= 0:
            p.error(f"--{_flag(name)} must be > 0")
    if args["flow_steps"] is not None and args["flow_steps"] < 1:
        p.error("--flow-steps must be >= 1")
    if args["correction_scale"] is not None and not 0 <= args["correction_scale"] <= 1:
        p.error("--correction-scale must be in [0, 1]")
    if args["session_burst"] < 1:
        p.error("--session-burst must be >= 1")
    if (args["tls_cert"] is None) != (args["tls_key"] is None):
        p.error("--tls-cert and --tls-key go together")
    if args["grpc_port"] is not None and not 0 <= args["grpc_port"] <= 65535:
        p.error("--grpc-port must be 0 to 65535")
    args["sampling"] = tuple(_setting(p, item) for item in args["sampling"])
    if args["auth_token"] is None:  # resolved here, not as the flag's default: --help must not print the token
        args["auth_token"] = os.environ.get("CONTEXTFLOW_AUTH_TOKEN") or None
    config = ServerConfig(**args)
    if not is_loopback(config.host) and not config.auth_token:
        log.warning("listening on %s (beyond this machine) without --auth-token: anyone who can reach port %d can "
                    "drive this policy; set --auth-token or $CONTEXTFLOW_AUTH_TOKEN", config.host, config.port)
    return config


def _setting(p: argparse.ArgumentParser, item: str) -> tuple[str, Any]:
    """--sampling KEY=JSON as (key, value); the key and the value are checked when the checkpoint's settings load."""
    key, eq, raw = item.partition("=")
    try:
        if not (eq and key):
            raise ValueError("no '='")
        return key, json.loads(raw)
    except ValueError:
        p.error(f"--sampling: expected KEY=JSON (e.g. prior_dwell_m=0 or localize_image_size=[128,128]), got {item!r}")


def _flag(name: str) -> str:
    return {"max_write_buffer_bytes": "max-write-buffer"}.get(name, name.removesuffix("_s").replace("_", "-"))


def raise_open_files_limit() -> None:
    """Raise the soft RLIMIT_NOFILE to the hard one: every session, handshake and probe is a descriptor, and the
    common soft limit of 1024 locks robots out long before --max-sessions would."""
    try:
        import resource
    except ImportError:  # not POSIX
        return
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    if hard == resource.RLIM_INFINITY or soft == hard:  # nothing to raise to (or no finite hard limit to name)
        return
    try:
        resource.setrlimit(resource.RLIMIT_NOFILE, (hard, hard))
    except (ValueError, OSError) as exc:
        log.warning("could not raise the open-files limit from %d to %d: %s", soft, hard, exc)
        return
    log.info("open-files limit raised from %d to %d", soft, hard)


def is_loopback(host: str) -> bool:
    """Whether `host` (an address or a name) only listens on this machine."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:  # a host name other than localhost: assume it is reachable
        return False


def event_loop_factory(name: str) -> "Callable[[], asyncio.AbstractEventLoop] | None":
    """The event loop to serve on: uvloop's (asked for, or auto and installed) or asyncio's own (None)."""
    if name == "asyncio":
        return None
    try:
        import uvloop
    except ImportError:
        if name == "uvloop":
            raise
        return None
    return uvloop.new_event_loop


async def _serve(config: ServerConfig, default_demo: "Episode | None") -> None:
    from .app import App
    from .loading import load_policy

    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    log.info("event loop: %s", type(loop).__module__.partition(".")[0])  # uvloop | asyncio
    for sig in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(sig, stop.set)
    loaded = await asyncio.to_thread(load_policy, config.ckpt, config.preset, config.device, config.torch_threads,
                                   config.dtype, config.sampling_overrides())
    app = App(loaded, config, default_demo=default_demo)

    def announce(scheme: str, host: str, port: int) -> None:
        if scheme.startswith("ws"):
            print(f"listening on {scheme}://{host}:{port}", flush=True)
        else:  # grpc | grpcs
            print(f"{scheme} listening on {host}:{port}", flush=True)

    await app.run(stop, on_listening=announce)
    print("server stopped", flush=True)


def main(argv: list[str] | None = None) -> int:
    config = parse_args(argv)
    raise_open_files_limit()
    from ..protocol import ContextFlowError, Episode
    from .loading import NoModelError

    try:
        default_demo = Episode.load(config.default_demo) if config.default_demo else None
    except ValueError as exc:  # an unreadable --default-demo file
        print(f"contextflow-serve: --default-demo: {exc}", file=sys.stderr)
        return 2
    if config.grpc_port is not None:
        try:
            # imported where they are used; asked here to fail before loading the model
            import grpc  # noqa: F401
            import grpc_health.v1.health  # noqa: F401
            import grpc_reflection.v1alpha.reflection  # noqa: F401
        except ImportError as exc:
            print(f"contextflow-serve: --grpc-port: {exc} (pip install grpcio grpcio-health-checking "
                  "grpcio-reflection, or the [server] extra)", file=sys.stderr)
            return 2
    try:
        loop_factory = event_loop_factory(config.event_loop)
    except ImportError as exc:
        print(f"contextflow-serve: --event-loop uvloop: {exc} (pip install uvloop, or --event-loop asyncio)",
              file=sys.stderr)
        return 2
    try:
        with asyncio.Runner(loop_factory=loop_factory) as runner:
            runner.run(_serve(config, default_demo))
    except (NoModelError, ContextFlowError) as exc:  # no model to serve, a default demo the model cannot take
        print(f"contextflow-serve: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
