"""HTTP CONNECT proxies for the sync client's transport, chosen from the environment as websockets chooses them.

websockets' clients (from 15.0) honour the proxy variables (`HTTP_PROXY`, `HTTPS_PROXY`, `WS_PROXY`/`WSS_PROXY`,
`NO_PROXY`, or the system's settings, through urllib); client/transport.py opens its own socket, so it picks the
proxy by the same rule: for wss:// `wss_proxy`, else `socks_proxy`, else `https_proxy`; for ws:// `ws_proxy`, else
`socks_proxy`, `https_proxy`, `http_proxy`; none when `NO_PROXY` covers host:port. http:// and https:// proxies are tunnelled with CONNECT; SOCKS proxies and
wss:// through an https:// proxy (TLS inside TLS) are refused with a ValueError that says what to do instead.
No torch."""

from __future__ import annotations

import base64
import socket
import ssl
import time
import urllib.parse
import urllib.request

_MAX_RESPONSE_BYTES = 64 * 1024


class ProxyError(ConnectionError):
    """The proxy refused the tunnel or answered something else than HTTP; the message names the proxy."""


def proxy_for(host: str, port: int, secure: bool) -> str | None:
    """The proxy URL to reach host:port through, or None (no proxy configured, or NO_PROXY covers it)."""
    if urllib.request.proxy_bypass(f"{host}:{port}"):
        return None
    proxies = urllib.request.getproxies()
    for scheme in (("wss", "socks", "https") if secure else ("ws", "socks", "https", "http")):
        if proxies.get(scheme):
            return proxies[scheme]
    return None


def open_socket(host: str, port: int, secure: bool, timeout: float) -> socket.socket:
    """A TCP connection to host:port, directly or through the environment's proxy (a CONNECT tunnel)."""
    proxy = proxy_for(host, port, secure)
    if proxy is None:
        return socket.create_connection((host, port), timeout=timeout)
    return tunnel(proxy, host, port, secure, timeout)


def tunnel(proxy: str, host: str, port: int, secure: bool, timeout: float) -> socket.socket:
    """Connect to the proxy and ask it for a tunnel to host:port; the socket then carries the websocket."""
    parts = urllib.parse.urlsplit(proxy if "://" in proxy else f"http://{proxy}")
    name = f"{parts.scheme}://{parts.hostname}:{parts.port or ''}".rstrip(":")
    if parts.scheme not in ("http", "https"):
        raise ValueError(f"proxy {name}: only http:// and https:// proxies are supported by ContextFlowClient, not "
                         f"{parts.scheme}:// (exempt the server with NO_PROXY, or use AsyncContextFlowClient, whose "
                         "websockets client speaks SOCKS with python-socks installed)")
    if parts.scheme == "https" and secure:
        raise ValueError(f"proxy {name}: wss:// through an https:// proxy (TLS inside TLS) is not supported by "
                         "ContextFlowClient; use an http:// proxy, NO_PROXY, or AsyncContextFlowClient")
    if not parts.hostname:
        raise ValueError(f"proxy {proxy!r}: expected a URL like http://host:port")
    deadline = time.monotonic() + timeout
    sock = socket.create_connection((parts.hostname, parts.port or (443 if parts.scheme == "https" else 80)),
                                    timeout=timeout)
    try:
        if parts.scheme == "https":
            sock = ssl.create_default_context().wrap_socket(sock, server_hostname=parts.hostname)
        target = f"[{host}]:{port}" if ":" in host else f"{host}:{port}"
        lines = [f"CONNECT {target} HTTP/1.1", f"Host: {target}"]
        if parts.username is not None:
            user = urllib.parse.unquote(parts.username)
            password = urllib.parse.unquote(parts.password or "")
            lines.append("Proxy-Authorization: Basic " + base64.b64encode(f"{user}:{password}".encode()).decode())
        sock.sendall(("\r\n".join(lines) + "\r\n\r\n").encode())
        status = _read_status(sock, deadline, name)
        if status[0] != 200:
            raise ProxyError(f"proxy {name} refused the tunnel to {target}: {status[0]} {status[1]}")
    except BaseException:
        sock.close()
        raise
    return sock


def _read_status(sock: socket.socket, deadline: float, name: str) -> tuple[int, str]:
    # Read the response head byte by byte: what follows it is the websocket's and must stay in the socket.
    head = bytearray()
    while not head.endswith(b"\r\n\r\n"):
        remaining = deadline - time.monotonic()
        if remaining <= 0:
            raise TimeoutError(f"proxy {name} did not answer the CONNECT in time")
        sock.settimeout(remaining)
        byte = sock.recv(1)
        if not byte:
            raise ProxyError(f"proxy {name} closed the connection before answering the CONNECT")
        head += byte
        if len(head) > _MAX_RESPONSE_BYTES:
            raise ProxyError(f"proxy {name} sent a response head over {_MAX_RESPONSE_BYTES} bytes")
    first = head.split(b"\r\n", 1)[0].decode("latin-1")
    version, _, rest = first.partition(" ")
    code, _, reason = rest.partition(" ")
    if not version.startswith("HTTP/1.") or not code.isdigit():
        raise ProxyError(f"proxy {name} answered the CONNECT with something else than HTTP: {first[:80]!r}")
    return int(code), reason
