"""Helpers of the security tests: websocket handshakes as a browser or an attacker would
send them, and a counter of ``/ws/pose`` messages in a thread."""

from __future__ import annotations

import base64
import faulthandler
import os
import socket
import ssl
import sys
import threading
import time
from dataclasses import dataclass, field

import websockets.exceptions
import websockets.sync.client


@dataclass(frozen=True)
class Handshake:
    """The server's answer to a websocket upgrade request."""

    status: int
    body: bytes


def raw_upgrade(port: int, path: str, headers: dict[str, str], *,
                timeout_s: float = 10.0, tls: ssl.SSLContext | None = None) -> Handshake:
    """Send a websocket upgrade with exactly ``headers`` (Host included, so a forged Host
    can be tried) to 127.0.0.1:``port``; return the status and what followed the headers
    (up to 4 KB, for a refusal's message).

    ``tls``: speak TLS with this client context (a ``wss://`` upgrade). One thread reads
    and writes the TLS socket: ``websockets.sync.client`` reads it in a thread of its own
    while the caller's thread writes the request, and over TLS that lost the server's
    answer in 6 of 1,300 upgrades on the 2-core machine with a busy core (a 30 s
    handshake timeout in CI, the server's connection long closed); this way lost none of
    1,400 (the issue-29 session's note has the runs)."""
    key = base64.b64encode(os.urandom(16)).decode()
    lines = [f"GET {path} HTTP/1.1", "Upgrade: websocket", "Connection: Upgrade",
             f"Sec-WebSocket-Key: {key}", "Sec-WebSocket-Version: 13"]
    lines += [f"{k}: {v}" for k, v in headers.items()]
    with _connected(port, timeout_s, tls) as sock:
        sock.sendall(("\r\n".join(lines) + "\r\n\r\n").encode("latin-1"))
        data = b""
        deadline = time.monotonic() + timeout_s
        while b"\r\n\r\n" not in data and time.monotonic() < deadline:
            chunk = sock.recv(4096)
            if not chunk:
                break
            data += chunk
        head, _, body = data.partition(b"\r\n\r\n")
        if head.startswith(b"HTTP/1.1 101"):
            return Handshake(101, b"")
        sock.settimeout(1.0)
        try:
            while len(body) < 4096:
                chunk = sock.recv(4096)
                if not chunk:
                    break
                body += chunk
        except OSError:
            pass
    status = int(head.split(b" ", 2)[1]) if head.startswith(b"HTTP/") else 0
    return Handshake(status, body)


def _connected(port: int, timeout_s: float, tls: ssl.SSLContext | None) -> socket.socket:
    sock = socket.create_connection(("127.0.0.1", port), timeout=timeout_s)
    if tls is None:
        return sock
    try:
        return tls.wrap_socket(sock, server_hostname="127.0.0.1")
    except BaseException:
        sock.close()
        raise


#: Deadline of a websocket opening handshake, s. It takes 0.12 to 0.26 s on the 2-core
#: machine at load 7 (a browser test and a busy core beside it); one busy-run failure at
#: 10 s was a stall of the whole test process, so the deadline is generous, and a
#: timeout prints every thread's stack to say where the process was.
OPEN_TIMEOUT_S = 30.0


def refused_status(url: str, **kwargs: object) -> int | None:
    """Open a websocket with ``websockets``; the HTTP status it was refused with, or None
    when it was accepted (then closed)."""
    try:
        connection = websockets.sync.client.connect(url, open_timeout=OPEN_TIMEOUT_S,
                                                    **kwargs)
    except websockets.exceptions.InvalidStatus as refused:
        return refused.response.status_code
    except TimeoutError:
        print(f"no handshake answer from {url} within {OPEN_TIMEOUT_S:g} s; threads:",
              file=sys.stderr)
        faulthandler.dump_traceback(file=sys.stderr, all_threads=True)
        raise
    connection.close()
    return None


@dataclass
class PoseCounter:
    """Counts ``/ws/pose`` messages received by a client thread, with arrival times."""

    url: str
    times: list[float] = field(default_factory=list)
    error: BaseException | None = None
    _stop: threading.Event = field(default_factory=threading.Event)
    _thread: threading.Thread | None = None

    def start(self) -> PoseCounter:
        self._thread = threading.Thread(target=self._run, name="pose-counter", daemon=True)
        self._thread.start()
        return self

    def _run(self) -> None:
        try:
            with websockets.sync.client.connect(self.url, open_timeout=OPEN_TIMEOUT_S) as ws:
                while not self._stop.is_set():
                    try:
                        ws.recv(timeout=0.5)
                    except TimeoutError:
                        continue
                    self.times.append(time.monotonic())
        except BaseException as exc:  # noqa: BLE001 - reported by the test
            self.error = exc

    def rate_between(self, start: float, end: float) -> float:
        """Messages per second received in [start, end)."""
        n = sum(1 for t in self.times if start <= t < end)
        return n / max(end - start, 1e-9)

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(10)
