"""A websocket connection whose replies are read by the thread that waits for them. No torch.

websockets' own sync client reads the socket on a background thread and hands every frame to the caller through
a condition variable: one more thread wake-up per reply (its cost: docs/SERVING.md). A robot's client sends
one request at a time and blocks until its answer, so here the blocked caller reads the socket itself, through
websockets' sans-I/O protocol (framing, masking, pings answered, the closing handshake). Between requests nobody
reads, so a keeper thread wakes every `keepalive_s` and, while the connection sits idle, answers the server's
keepalive pings and takes note of a close; it never touches the socket while a request is in flight.

Errors are websockets' own, as from its sync client: InvalidStatus (handshake refused, with the response),
ConnectionClosed (with the close frames), TimeoutError, OSError."""

from __future__ import annotations

import math
import select
import socket
import ssl
import threading
import time
from typing import Any

from websockets.client import ClientProtocol
from websockets.exceptions import ConnectionClosedError
from websockets.frames import Frame, Opcode
from websockets.http11 import Response
from websockets.protocol import State
from websockets.uri import parse_uri

from .proxy import open_socket

_READ_BYTES = 1 << 18
_DATA = (Opcode.TEXT, Opcode.BINARY, Opcode.CONT)


class Connection:
    """One websocket connection, used by one caller at a time (ContextFlowClient holds its lock around each
    request); `send`, `recv`, `close` and `open` are what the client uses of websockets' sync connection."""

    def __init__(self, sock: socket.socket, protocol: ClientProtocol, frames: list[Frame], keepalive_s: float,
                 poller: Any = None) -> None:
        self._sock, self._protocol = sock, protocol
        self._poll = poller if poller is not None else _poller(sock)
        self._frames = frames  # read but not yet returned (e.g. the metadata that came with the 101 response)
        self._io = threading.Lock()  # the caller's send/recv, or the keeper's idle read: never both
        self._closed = threading.Event()
        self._last_io = time.monotonic()
        self._keeper = threading.Thread(target=self._keep_alive, args=(keepalive_s,), daemon=True,
                                        name="contextflow-keepalive")
        self._keeper.start()

    @classmethod
    def connect(cls, url: str, headers: dict[str, str] | None = None, timeout: float = 10.0,
                keepalive_s: float = 5.0) -> "Connection":
        """Open `ws://` or `wss://` (TLS to a proxy in front of the server) and complete the handshake; raises
        InvalidStatus when the server answers it with another status than 101. A proxy from the environment is
        used as websockets' clients use it (client/proxy.py)."""
        uri = parse_uri(url)
        deadline = time.monotonic() + timeout
        sock = open_socket(uri.host, uri.port, uri.secure, timeout)  # directly, or through the environment's proxy
        try:
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)  # a frame goes out at once
            if uri.secure:
                sock = ssl.create_default_context().wrap_socket(sock, server_hostname=uri.host)
            # Blocking from here on, deadlines kept by poll(): no mode switch (one more syscall each) per operation.
            sock.settimeout(None)
            protocol = ClientProtocol(uri, max_size=None)  # the server's replies are not size-limited here
            request = protocol.connect()
            for name, value in (headers or {}).items():
                request.headers[name] = value
            protocol.send_request(request)
            _flush(sock, protocol)
            poller = _poller(sock)
            events: list[Any] = []
            # (getattr: websockets 13 sets handshake_exc on failure only)
            while getattr(protocol, "handshake_exc", None) is None and not any(isinstance(e, Response) for e in events):
                events += _read(sock, protocol, deadline, poller)
            if getattr(protocol, "handshake_exc", None) is not None:
                raise protocol.handshake_exc
        except BaseException:
            sock.close()
            raise
        return cls(sock, protocol, [e for e in events if isinstance(e, Frame)], keepalive_s, poller)

    @property
    def open(self) -> bool:
        return self._protocol.state is State.OPEN

    def send(self, data: bytes) -> None:
        with self._io:
            if self._protocol.state is not State.OPEN:
                raise self._closed_error(time.monotonic() + 1.0)
            self._protocol.send_binary(data)
            _flush(self._sock, self._protocol)
            self._last_io = time.monotonic()

    def recv(self, timeout: float | None = None) -> bytes | str:
        """The next message (bytes, or str for a text frame); TimeoutError after `timeout` seconds."""
        deadline = None if timeout is None else time.monotonic() + timeout
        with self._io:
            parts: list[bytes] = []
            text = False
            while True:
                while self._frames:
                    frame = self._frames.pop(0)
                    if frame.opcode not in _DATA:
                        continue  # pings were answered by the protocol; pongs and the close frame need nothing
                    if frame.opcode is not Opcode.CONT:
                        parts, text = [], frame.opcode is Opcode.TEXT
                    parts.append(frame.data)
                    if frame.fin:
                        data = bytes(parts[0]) if len(parts) == 1 else b"".join(parts)
                        return data.decode() if text else data
                if self._protocol.state is not State.OPEN:
                    raise self._closed_error(deadline)
                self._frames += [e for e in self._read(deadline) if isinstance(e, Frame)]

    def close(self) -> None:
        """Send a normal close (1000), wait briefly for the server's, and release the socket."""
        self._closed.set()
        with self._io:
            try:
                if self._protocol.state is State.OPEN:
                    self._protocol.send_close(1000)
                    _flush(self._sock, self._protocol)
                    self._closed_error(time.monotonic() + 2.0)  # reads on to the server's close
            except OSError:
                pass
            finally:
                self._sock.close()

    def _read(self, deadline: float | None) -> list[Any]:
        events = _read(self._sock, self._protocol, deadline, self._poll)
        self._last_io = time.monotonic()
        return events

    def _closed_error(self, deadline: float | None) -> Exception:
        """The ConnectionClosed to raise once the protocol has left OPEN: reads on to the end of the stream (until
        `deadline`) so that it carries the server's close code and reason."""
        try:
            while self._protocol.state is not State.CLOSED:
                self._read(deadline)
        except (OSError, TimeoutError):
            self._protocol.receive_eof()  # the server went silent or away: the stream ends here
        if self._protocol.state is not State.CLOSED:
            return ConnectionClosedError(None, None)
        return self._protocol.close_exc

    def _keep_alive(self, every_s: float) -> None:
        """While no request is in flight and nothing was read for `every_s`, read what the server sent: its
        keepalive pings are answered (it closes a connection that stays silent), a close is taken in. Data frames
        cannot come then (one request at a time, each answered before the next); any that did are dropped rather
        than handed to the next request as its answer."""
        while not self._closed.wait(every_s):
            if time.monotonic() - self._last_io < every_s or not self._io.acquire(blocking=False):
                continue
            try:
                while self._protocol.state is State.OPEN and _readable(self._sock, 0.0, self._poll):
                    self._read(None)
            except (OSError, ValueError):
                pass  # the caller's next send or recv meets the failure and reconnects
            finally:
                self._io.release()


def _flush(sock: socket.socket, protocol: ClientProtocol) -> None:
    for data in protocol.data_to_send():
        if data:
            sock.sendall(data)  # blocking: a big demo may wait for the server to read
        else:  # the protocol is done writing (the closing handshake)
            try:
                sock.shutdown(socket.SHUT_WR)
            except OSError:
                pass


def _poller(sock: socket.socket) -> Any:
    """A poll object watching `sock` for input (None where the platform has no poll: Windows)."""
    if not hasattr(select, "poll"):
        return None
    poller = select.poll()
    poller.register(sock, select.POLLIN)
    return poller


def _readable(sock: socket.socket, timeout: float, poller: Any = None) -> bool:
    """Whether `sock` has input within `timeout` seconds."""
    if isinstance(sock, ssl.SSLSocket) and sock.pending():  # decrypted bytes poll() cannot see
        return True
    if poller is not None:
        return bool(poller.poll(max(0, math.ceil(timeout * 1000))))
    return bool(select.select([sock], [], [], timeout)[0])


def _read(sock: socket.socket, protocol: ClientProtocol, deadline: float | None, poller: Any = None) -> list[Any]:
    """Read what the socket has (waiting until `deadline`, None: for ever), feed the protocol, send what it answers
    (pongs, a close); the events it parsed."""
    if deadline is not None:
        remaining = deadline - time.monotonic()
        if remaining <= 0 or not _readable(sock, remaining, poller):
            raise TimeoutError("no data before the deadline")
    data = sock.recv(_READ_BYTES)
    if data:
        protocol.receive_data(data)
    else:
        protocol.receive_eof()
    _flush(sock, protocol)
    return protocol.events_received()
