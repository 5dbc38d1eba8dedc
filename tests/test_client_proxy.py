"""ContextFlowClient through an HTTP CONNECT proxy from the environment (client/proxy.py), as websockets' clients
honour HTTP(S)_PROXY / NO_PROXY: a real forwarding proxy on 127.0.0.1 in front of a real server."""

from __future__ import annotations

import base64
import socket
import threading

import numpy as np
import pytest
from conftest import ServerProcess, expected_actions, make_episode, make_obs

from contextflow.client import ContextFlowClient
from contextflow.client.proxy import ProxyError, proxy_for
from contextflow.client.transport import Connection

PROXY_VARS = ("http_proxy", "https_proxy", "ws_proxy", "wss_proxy", "all_proxy", "socks_proxy", "no_proxy")


class ConnectProxy:
    """A forwarding HTTP proxy that only speaks CONNECT; records each request head. With `auth`, it answers 407
    unless the request carries that Proxy-Authorization."""

    def __init__(self, auth: str | None = None) -> None:
        self.heads: list[str] = []
        self.auth = auth
        self._listener = socket.create_server(("127.0.0.1", 0))
        self.port = self._listener.getsockname()[1]
        self.url = f"http://127.0.0.1:{self.port}"
        threading.Thread(target=self._accept, daemon=True).start()

    def _accept(self) -> None:
        while True:
            try:
                client, _ = self._listener.accept()
            except OSError:
                return
            threading.Thread(target=self._serve, args=(client,), daemon=True).start()

    def _serve(self, client: socket.socket) -> None:
        head = b""
        while b"\r\n\r\n" not in head:
            chunk = client.recv(1)
            if not chunk:
                return client.close()
            head += chunk
        text = head.decode("latin-1")
        self.heads.append(text)
        method, target, _ = text.split("\r\n", 1)[0].split(" ", 2)
        if method != "CONNECT":
            client.sendall(b"HTTP/1.1 405 Method Not Allowed\r\n\r\n")
            return client.close()
        if self.auth is not None and f"Proxy-Authorization: {self.auth}" not in text:
            client.sendall(b"HTTP/1.1 407 Proxy Authentication Required\r\nContent-Length: 0\r\n\r\n")
            return client.close()
        host, port = target.rsplit(":", 1)
        upstream = socket.create_connection((host.strip("[]"), int(port)))
        client.sendall(b"HTTP/1.1 200 Connection established\r\n\r\n")
        for a, b in ((client, upstream), (upstream, client)):
            threading.Thread(target=self._pipe, args=(a, b), daemon=True).start()

    @staticmethod
    def _pipe(src: socket.socket, dst: socket.socket) -> None:
        try:
            while data := src.recv(1 << 16):
                dst.sendall(data)
        except OSError:
            pass
        finally:
            for s in (src, dst):
                try:
                    s.shutdown(socket.SHUT_RDWR)
                except OSError:
                    pass

    def close(self) -> None:
        self._listener.close()


@pytest.fixture(scope="module")
def server(tiny_ckpt):
    srv = ServerProcess(["--ckpt", str(tiny_ckpt)])
    yield srv
    srv.stop()


@pytest.fixture
def env(monkeypatch):
    """A clean proxy environment for the test (lower and upper case), set through the returned function."""
    for name in PROXY_VARS:
        monkeypatch.delenv(name, raising=False)
        monkeypatch.delenv(name.upper(), raising=False)
    return lambda **values: [monkeypatch.setenv(k.upper(), v) for k, v in values.items()]


@pytest.fixture
def proxy():
    p = ConnectProxy()
    yield p
    p.close()


def test_client_reaches_the_server_through_the_http_proxy(server, env, proxy, tiny_policy, meta):
    env(http_proxy=proxy.url)
    ep, obs = make_episode(meta, seed=1), make_obs(meta, seed=2)
    with ContextFlowClient(server.url) as client:
        client.set_demo(ep)
        actions = client.infer(obs, seed=3)
    np.testing.assert_allclose(actions, expected_actions(tiny_policy, meta, ep, obs, 3), atol=1e-5)
    assert len(proxy.heads) == 1 and proxy.heads[0].startswith(f"CONNECT 127.0.0.1:{server.port} HTTP/1.1\r\n")


def test_no_proxy_exempts_the_server(server, env, proxy, meta):
    env(http_proxy=proxy.url, no_proxy="127.0.0.1")
    with ContextFlowClient(server.url) as client:
        client.set_demo(make_episode(meta, seed=1))
    assert proxy.heads == []


def test_proxy_choice_follows_websockets(env):
    env(http_proxy="http://h:1", https_proxy="http://s:2")
    assert proxy_for("example.org", 80, secure=False) == "http://s:2"  # https before http, as websockets picks
    assert proxy_for("example.org", 443, secure=True) == "http://s:2"
    env(ws_proxy="http://w:3", wss_proxy="http://ws:4")
    assert proxy_for("example.org", 80, secure=False) == "http://w:3"
    assert proxy_for("example.org", 443, secure=True) == "http://ws:4"
    env(no_proxy="example.org")
    assert proxy_for("example.org", 80, secure=False) is None


def test_proxy_credentials_and_a_refusal(server, env, meta):
    auth = "Basic " + base64.b64encode(b"robot:p@ss").decode()
    strict = ConnectProxy(auth=auth)
    try:
        env(http_proxy=f"http://robot:p%40ss@127.0.0.1:{strict.port}")  # percent-escaped in the URL, sent decoded
        conn = Connection.connect(server.url, timeout=10)
        assert conn.recv(timeout=10)  # the server's metadata, through the tunnel
        conn.close()
        env(http_proxy=strict.url)  # no credentials: refused, and the error says by whom and why
        with pytest.raises(ProxyError, match=rf"proxy http://127.0.0.1:{strict.port} refused .* 407"):
            Connection.connect(server.url, timeout=10)
        assert len(strict.heads) == 2
    finally:
        strict.close()


@pytest.mark.parametrize("url, secure, match", [
    ("socks5h://127.0.0.1:1080", False, "only http:// and https:// proxies"),
    ("https://127.0.0.1:3129", True, "TLS inside TLS"),
])
def test_unsupported_proxies_are_refused_before_connecting(env, url, secure, match):
    if url.startswith("socks"):
        env(socks_proxy=url)
    else:
        env(wss_proxy=url)
    with pytest.raises(ValueError, match=match) as info:
        Connection.connect(("wss" if secure else "ws") + "://127.0.0.1:9", timeout=2)
    assert "NO_PROXY" in str(info.value)
