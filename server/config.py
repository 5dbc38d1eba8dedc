"""Every knob of `contextflow-serve`, with its default and why. The CLI fills this; nothing else hides a setting."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any
from pathlib import Path

from ..protocol.codec import DEFAULT_MAX_FRAME_BYTES, DEFAULT_MAX_FRAME_ELEMENTS

DTYPES = ("auto", "fp32", "bf16")
RETARGETS = ("off", "localize")  # model/sampling.py's (the CLI must not import torch to print --help)
EVENT_LOOPS = ("auto", "asyncio", "uvloop")


@dataclass
class ServerConfig:
    # model
    ckpt: Path | None = None  # checkpoint folder/file; None: the bundled one, else --preset
    preset: str | None = None  # build this preset with random weights when there is no checkpoint
    device: str = "auto"  # auto | cpu | cuda[:N]
    default_demo: Path | None = None  # Episode .npz every session starts with (for unmodified openpi clients)
    torch_threads: int | None = None  # CPU serving: intra-op threads; 1 avoids spin-wait collapse on a shared box
    dtype: str = "auto"  # compute precision: auto (bf16 autocast on a bf16-capable GPU, else fp32) | fp32 | bf16
    # sampling (model/sampling.py): None keeps the checkpoint's sampling.json (or its config.json's) setting
    flow_steps: int | None = None  # Euler steps per chunk
    correction_scale: float | None = None  # with an action prior: the learned correction's weight (0: the prior)
    retarget: str | None = None  # off | localize: the demo's path moved to where its objects are now
    sampling: tuple[tuple[str, Any], ...] = ()  # --sampling KEY=JSON: any other sampling.json setting, by name

    # network
    host: str = "127.0.0.1"  # loopback only; 0.0.0.0 serves other machines (robots): then set auth_token
    port: int = 8000  # 0 picks a free port; the real one is printed
    auth_token: str | None = None  # `Authorization: Api-Key <t>` or `Bearer <t>` at the handshake
    grpc_port: int | None = None  # also serve gRPC (protocol/contextflow.proto) here; 0 picks a free port; None: off
    # TLS for both transports (wss://, grpcs://): PEM certificate chain and private key; None: plain
    tls_cert: Path | None = None
    tls_key: Path | None = None
    # uvloop (libuv, in C) runs the websocket path with less Python per request than asyncio's own loop (measured:
    # docs/SERVING.md). auto: uvloop when installed (the [server] extra has it), else asyncio
    event_loop: str = "auto"

    # limits (sent to clients in metadata["limits"])
    max_sessions: int = 64
    # a subsampled 3-camera 224x224 demo is ~4 MB; raw episodes are refused
    max_frame_bytes: int = DEFAULT_MAX_FRAME_BYTES
    # msgpack arrays and maps per frame, plus their items (protocol/codec.py): bounds a frame's decoding work and
    # memory (docs/SERVING.md, "Under hostile load"); numpy-encoded frames hold a few dozen, nested-list matrices
    # ~T x (dim + 1)
    max_frame_elements: int = DEFAULT_MAX_FRAME_ELEMENTS
    max_queued_frames: int = 4  # per session, received but not yet handled; beyond it TCP pushes back
    cache_bytes: int = 4 * 2**30  # demo cache budget, least recently used demos evicted beyond it
    request_timeout_s: float = 30.0  # an infer/set_demo not answered by then (decoding included): `timeout`
    max_sessions_per_address: int = 0  # sessions from one client IP address; 0: no cap (behind a proxy all share one)

    # fair share (server/budget.py): requests a session may send per second on average, in bursts of up to
    # `session_burst`; past it the session is read no faster (back-pressure), and one that stays over it for
    # `rate_close_after_s` is closed (`rate_limited`). 100/s is twice RTC at 50 Hz. 0: no budget
    session_rate: float = 100.0
    session_burst: float = 50.0
    rate_close_after_s: float = 5.0
    # server-wide, for what has no session to charge: GET /healthz and /metrics (and gRPC Health, Metadata), and
    # opening sessions (websocket handshakes, gRPC Session streams). Over it a request waits its turn, at most
    # `budget_max_wait_s`, then is refused (HTTP 429 / RESOURCE_EXHAUSTED). 0: no budget
    probe_rate: float = 50.0  # a balancer probes each replica about once a second, a scraper every 15 s
    handshake_rate: float = 50.0  # and `max_sessions` at once (a fleet reconnecting after a restart)
    budget_max_wait_s: float = 1.0

    # connections: what a peer may hold without using it (server/watchdog.py)
    max_write_buffer_bytes: int = 2**20  # bytes queued for a peer that does not read (pongs included): then cut
    ping_interval_s: float = 20.0  # keepalive ping every this many seconds
    ping_timeout_s: float = 20.0  # no pong within this, or replies unread (write buffer not draining) this long: cut
    idle_timeout_s: float = 300.0  # a session that sends no frame for this long is closed (1000); 0: never

    # inputs the checkpoint's normalization stats allow: |x - mean| / std per dim, for demo and observation states
    # and demo actions. Values far beyond any training data (3e38 passes float32 checks) make the model's activations
    # overflow; this refuses them with invalid_field before they reach it. 0: no bound (finiteness still checked)
    max_normalized_abs: float = 1e6

    # batching: gather requests of different sessions while the worker is busy, or for at most this window
    batch_window_ms: float = 2.0  # only waited when recent batches show requests arriving together
    max_batch: int = 16
    # a lone request whose model calls take less than this runs on the event loop thread, without the two thread
    # handoffs of the worker (server/batcher.py); other sessions' frames wait at most that long. 0: never
    inline_max_ms: float = 30.0

    # start-up: one throwaway encode + infer before "listening", so the first robot does not pay for lazy init
    warmup: bool = True

    # shutdown
    drain_timeout_s: float = 30.0  # SIGTERM: how long in-flight requests may take before sessions are closed

    def sampling_overrides(self) -> dict[str, Any]:
        """The sampling settings the flags set (model/sampling.py names), for load_policy."""
        flags = {k: v for k in ("flow_steps", "correction_scale", "retarget") if (v := getattr(self, k)) is not None}
        return {**dict(self.sampling), **flags}
