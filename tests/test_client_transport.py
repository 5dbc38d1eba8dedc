"""client/transport.py against websockets' own asyncio server (a peer, not our server): keepalive pings answered
while the client sits idle, fragmented and text messages, close codes, timeouts. The client against our server is
tested everywhere else (every ContextFlowClient test runs over this transport)."""

from __future__ import annotations

import asyncio
import threading
import time

import pytest
from websockets.asyncio.server import serve
from websockets.exceptions import ConnectionClosed

from contextflow.client.transport import Connection


class PeerServer:
    """A websockets server on 127.0.0.1 in a thread of its own; `handler(ws)` per connection."""

    def __init__(self, handler, **serve_kwargs) -> None:
        self.closed_codes: list[int | None] = []
        self._handler, self._kwargs = handler, serve_kwargs
        self._ready = threading.Event()
        self._loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self._loop.run_until_complete, args=(self._main(),), daemon=True)
        self._thread.start()
        assert self._ready.wait(10)

    async def _main(self) -> None:
        self._stop = asyncio.Event()

        async def handler(ws):
            try:
                await self._handler(ws)
            finally:
                await ws.wait_closed()
                self.closed_codes.append(ws.close_code)

        async with serve(handler, "127.0.0.1", 0, **self._kwargs) as server:
            self.url = f"ws://127.0.0.1:{server.sockets[0].getsockname()[1]}"
            self._ready.set()
            await self._stop.wait()

    def close(self) -> None:
        self._loop.call_soon_threadsafe(self._stop.set)
        self._thread.join(10)


@pytest.fixture
def echo():
    async def handler(ws):
        async for message in ws:
            await ws.send(message)

    server = PeerServer(handler, ping_interval=0.2, ping_timeout=0.3)
    yield server
    server.close()


def test_idle_connection_survives_the_servers_keepalive(echo):
    conn = Connection.connect(echo.url, keepalive_s=0.05)
    time.sleep(1.5)  # five ping intervals without a request: the keeper answers the pings
    conn.send(b"still here")
    assert conn.recv(timeout=5) == b"still here"
    assert conn.open and echo.closed_codes == []
    conn.close()


def test_without_the_keeper_the_server_drops_an_idle_connection(echo):
    # The control for the test above: nobody reads while idle, the pings go unanswered, the server gives up.
    conn = Connection.connect(echo.url, keepalive_s=3600)
    time.sleep(1.5)
    with pytest.raises(ConnectionClosed) as info:
        conn.send(b"too late")
        conn.recv(timeout=5)
    assert info.value.rcvd.code == 1011  # the server's keepalive ping timeout
    conn.close()


def test_fragmented_and_text_messages_and_the_servers_close():
    async def handler(ws):
        await ws.send([b"ab", b"cd", b"ef"])  # one message in three frames
        await ws.send("a text frame")
        await ws.close(1008, "policy violation: bad frame")

    server = PeerServer(handler)
    try:
        conn = Connection.connect(server.url)
        assert conn.recv(timeout=5) == b"abcdef"
        assert conn.recv(timeout=5) == "a text frame"
        with pytest.raises(ConnectionClosed) as info:
            conn.recv(timeout=5)
        assert (info.value.rcvd.code, info.value.rcvd.reason) == (1008, "policy violation: bad frame")
        assert not conn.open
        conn.close()
    finally:
        server.close()


def test_recv_times_out_and_close_is_a_normal_close():
    async def handler(ws):
        async for _ in ws:
            pass  # never answers

    server = PeerServer(handler)
    try:
        conn = Connection.connect(server.url)
        conn.send(b"hello?")
        started = time.monotonic()
        with pytest.raises(TimeoutError):
            conn.recv(timeout=0.3)
        assert 0.25 < time.monotonic() - started < 5
        conn.close()
        for _ in range(100):
            if server.closed_codes:
                break
            time.sleep(0.05)
        assert server.closed_codes == [1000]
    finally:
        server.close()


def test_wss_through_tls(tmp_path, monkeypatch):
    # What a lab gets with a TLS-terminating proxy in front of the server: wss://, the certificate verified against
    # the default trust store (here a self-signed one, made trusted through SSL_CERT_FILE).
    import shutil
    import ssl
    import subprocess

    from conftest import unavailable

    if shutil.which("openssl") is None:
        unavailable("needs the openssl command to make a certificate (apt-get install openssl)")
    cert, key = tmp_path / "cert.pem", tmp_path / "key.pem"
    subprocess.run(["openssl", "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", str(key), "-out",
                    str(cert), "-days", "1", "-subj", "/CN=localhost", "-addext",
                    "subjectAltName=DNS:localhost,IP:127.0.0.1"], check=True, capture_output=True)
    context = ssl.SSLContext(ssl.PROTOCOL_TLS_SERVER)
    context.load_cert_chain(cert, key)

    async def handler(ws):
        async for message in ws:
            await ws.send(message)

    server = PeerServer(handler, ssl=context, ping_interval=0.2, ping_timeout=0.3)
    try:
        url = server.url.replace("ws://127.0.0.1", "wss://localhost")
        with pytest.raises(ssl.SSLCertVerificationError):  # not trusted yet: refused, not silently accepted
            Connection.connect(url)
        monkeypatch.setenv("SSL_CERT_FILE", str(cert))
        conn = Connection.connect(url, keepalive_s=0.05)
        time.sleep(1.2)  # idle through several pings, which the keeper answers through TLS too
        conn.send(b"over tls")
        assert conn.recv(timeout=5) == b"over tls"
        assert server.closed_codes == []
        conn.close()
    finally:
        server.close()


ECHO = """
import asyncio, sys
from websockets.asyncio.server import serve
async def echo(ws):
    async for message in ws:
        await ws.send(message[:16])
async def main():
    async with serve(echo, "127.0.0.1", 0, max_size=None) as s:
        print(s.sockets[0].getsockname()[1], flush=True)
        await asyncio.Future()
asyncio.run(main())
"""


def test_a_big_send_waits_for_a_paused_server_whatever_the_last_reads_deadline():
    # A read with a short timeout must not leave that deadline on the socket for the next send: a multi-MB demo
    # to a server that is briefly not reading (here: stopped for 1 s) fills the socket buffers and has to wait.
    import signal
    import subprocess
    import sys

    proc = subprocess.Popen([sys.executable, "-c", ECHO], stdout=subprocess.PIPE, text=True)
    try:
        conn = Connection.connect(f"ws://127.0.0.1:{int(proc.stdout.readline())}")
        conn.send(b"x" * 16)
        assert conn.recv(timeout=0.2) == b"x" * 16  # leaves < 0.2 s of that read's deadline
        proc.send_signal(signal.SIGSTOP)
        threading.Timer(1.0, proc.send_signal, (signal.SIGCONT,)).start()
        started = time.monotonic()
        conn.send(b"y" * (64 << 20))  # far beyond the socket buffers: blocks until the server reads again
        assert time.monotonic() - started > 0.5
        assert conn.recv(timeout=30) == b"y" * 16
        conn.close()
    finally:
        proc.send_signal(signal.SIGCONT)
        proc.kill()
        proc.wait(10)
