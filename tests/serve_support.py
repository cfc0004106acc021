"""Helpers of the serve tests: a real uvicorn server on a free port, in a thread."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager

import uvicorn
from fastapi import FastAPI

#: How long the test server keeps an idle connection, s. uvicorn closes one after 5 s by
#: default; a request Playwright sends on it at that instant is reset (ECONNRESET, seen
#: with a busy core) and, unlike a browser, Playwright's request context does not send it
#: again. Tests pause longer than 5 s between requests (screenshots on a slow machine).
KEEP_ALIVE_S = 600


@contextmanager
def running_server(app: FastAPI, *, timeout_s: float = 30.0, host: str = "127.0.0.1",
                   port: int = 0, ws: str = "websockets",
                   tls: tuple[str, str] | None = None) -> Iterator[str]:
    """Serve ``app`` under uvicorn in a thread; yields the base URL; always shuts down
    (and joins the thread), a server that failed to start included.

    ``host``: the address to bind (only the network-bind tests pass ``0.0.0.0``); the URL
    always names 127.0.0.1, so nothing leaves loopback. ``port``: 0 picks a free one (a
    test that restarts a server passes the port of the one before). ``ws``: uvicorn's
    websocket implementation. ``tls``: (certificate, key) PEM files to serve HTTPS.
    """
    ssl = {"ssl_certfile": tls[0], "ssl_keyfile": tls[1]} if tls else {}
    config = uvicorn.Config(app, host=host, port=port, log_level="warning",
                            lifespan="on", ws=ws, timeout_keep_alive=KEEP_ALIVE_S, **ssl)
    server = uvicorn.Server(config)
    thread = threading.Thread(target=server.run, name="test-uvicorn", daemon=True)
    thread.start()
    try:
        deadline = time.monotonic() + timeout_s
        while not server.started:
            if not thread.is_alive() or time.monotonic() > deadline:
                raise RuntimeError(f"the test server did not start on {host}:{port}")
            time.sleep(0.02)
        bound = server.servers[0].sockets[0].getsockname()[1]
        yield f"{'https' if tls else 'http'}://127.0.0.1:{bound}"
    finally:
        server.should_exit = True
        thread.join(timeout_s)


def wait_for(predicate, *, timeout_s: float, interval_s: float = 0.1, what: str = "condition"):
    """Poll ``predicate()`` until it returns a truthy value; AssertionError on timeout."""
    deadline = time.monotonic() + timeout_s
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
        time.sleep(interval_s)
