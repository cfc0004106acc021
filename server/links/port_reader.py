"""One thread reading every open port that has a file descriptor (epoll / select).

A reader thread per node costs little at five nodes; at sixty they wake 6,000 times a
second between them and queue for the GIL, which is most of the server's time. The
:class:`PortReader` waits on all registered descriptors at once (``selectors``), so one
wake-up serves every node whose bytes arrived together, and reads each ready port once.

Each :class:`NodeLink <server.links.transport.NodeLink>` still owns its port's life
(open, reconnect, backoff, close) on its own thread, which sleeps while the port is
registered here. The reader calls the link's ``receive(data, now)`` with what it read
(host time ``now``: ``time.monotonic()`` just after the read) and tells the link, by
:meth:`Registration.wait`, that its port failed: a read error, end of file, or no byte
for longer than the link's silence timeout while data is expected. A failed port is
unregistered before the link hears of it, so the link may close it at once.

Ports without a descriptor (``loop://``, the in-process ``sim://``) keep a reader thread
in the link.
"""

from __future__ import annotations

import contextlib
import logging
import os
import queue
import selectors
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import serial

from ahrs_mocap.server.os_thread_name import name_os_thread

log = logging.getLogger(__name__)

#: Largest read from a port in one call, bytes.
READ_CHUNK = 4096
#: Longest wait in the selector, seconds: how often silence is checked.
POLL_INTERVAL_S = 0.05


class PortSilent(Exception):
    """The port stayed silent longer than its silence timeout."""


def _read_function(port: Any) -> Callable[[], bytes]:
    """How to read what is waiting on a ready ``port``: ``os.read`` on the descriptor of
    a POSIX serial port (opened non-blocking by pyserial; b"" means the device is gone),
    else the port's own ``read`` without waiting."""
    fd = int(port.fileno())
    if os.name == "posix" and isinstance(port, serial.Serial):
        def read_fd() -> bytes:
            try:
                data = os.read(fd, READ_CHUNK)
            except BlockingIOError:
                return b""  # spurious readiness: nothing to read, no fault
            if not data:
                raise serial.SerialException(
                    "device reports readiness to read but returned no data "
                    "(device disconnected?)")
            return data
        return read_fd
    port.timeout = 0.0

    def read_port() -> bytes:
        return bytes(port.read(READ_CHUNK))
    return read_port


@dataclass(eq=False, slots=True)
class Registration:
    """One port being read. ``receive(data, now)`` gets its bytes on the reader thread;
    ``expects_data()`` says whether silence is a fault now."""

    fd: int
    read: Callable[[], bytes]
    receive: Callable[[bytes, float], None]
    expects_data: Callable[[], bool]
    silence_timeout_s: float
    last_rx: float = field(default_factory=time.monotonic)
    error: BaseException | None = None
    _done: threading.Event = field(default_factory=threading.Event)

    def wait(self, timeout_s: float) -> bool:
        """Block until the port failed (True; see :attr:`error`) or ``timeout_s`` passed."""
        return self._done.wait(timeout_s)

    @property
    def failed(self) -> bool:
        return self._done.is_set()


class PortReader:
    """The reader thread and its selector; started on the first registration."""

    def __init__(self, *, name: str = "port-reader") -> None:
        self._name = name
        self._lock = threading.Lock()
        self._thread: threading.Thread | None = None
        self._selector: selectors.BaseSelector | None = None
        self._wake_r = self._wake_w = -1
        self._requests: queue.SimpleQueue[tuple[str, Registration, threading.Event]] = (
            queue.SimpleQueue())
        self._registered: dict[int, Registration] = {}
        self._closing = False

    # ------------------------------------------------------------------ callers' side

    def register(self, port: Any, *, receive: Callable[[bytes, float], None],
                 expects_data: Callable[[], bool], silence_timeout_s: float,
                 done: threading.Event | None = None) -> Registration:
        """Start reading ``port`` (it must have ``fileno()``); returns once it is read.

        ``done``: the event set when the port fails or the reader closes (one of the
        caller's own, which it may also set to wake its wait: a link stopping); a new
        one by default."""
        registration = Registration(
            fd=int(port.fileno()), read=_read_function(port), receive=receive,
            expects_data=expects_data, silence_timeout_s=float(silence_timeout_s),
            _done=done if done is not None else threading.Event())
        self._request("add", registration)
        return registration

    def unregister(self, registration: Registration) -> None:
        """Stop reading; once this returns the port is no longer touched (close it)."""
        if threading.current_thread() is self._thread:
            self._drop(registration, None)
            return
        self._request("remove", registration)

    def close(self, *, timeout_s: float = 5.0) -> None:
        """Stop the reader thread (its registrations are dropped without an error) and
        release its selector and wake-up pipe. The process's shared reader is never
        closed; a reader made for one job (a test, a tool) is. A later registration
        starts a new thread."""
        with self._lock:
            thread = self._thread
            if thread is None:
                return
            self._closing = True
            with contextlib.suppress(OSError):
                os.write(self._wake_w, b"x")
        thread.join(timeout_s)
        with self._lock:
            if thread.is_alive():
                raise RuntimeError(f"the port reader did not stop within {timeout_s:g} s")
            for registration in list(self._registered.values()):
                registration._done.set()
            self._registered.clear()
            if self._selector is not None:
                self._selector.close()
            for fd in (self._wake_r, self._wake_w):
                with contextlib.suppress(OSError):
                    os.close(fd)
            self._thread, self._selector = None, None
            self._wake_r = self._wake_w = -1
            self._closing = False

    def _request(self, what: str, registration: Registration) -> None:
        self._ensure_running()
        done = threading.Event()
        self._requests.put((what, registration, done))
        with contextlib.suppress(OSError):
            os.write(self._wake_w, b"x")
        while not done.wait(1.0):
            thread = self._thread
            if thread is None or not thread.is_alive():
                raise RuntimeError("the port reader thread is not running")

    def _ensure_running(self) -> None:
        with self._lock:
            if self._thread is not None and self._thread.is_alive():
                return
            self._selector = selectors.DefaultSelector()
            self._wake_r, self._wake_w = os.pipe()
            os.set_blocking(self._wake_r, False)
            os.set_blocking(self._wake_w, False)
            self._selector.register(self._wake_r, selectors.EVENT_READ, None)
            self._thread = threading.Thread(target=self._run, name=self._name, daemon=True)
            self._thread.start()

    # ------------------------------------------------------------------ reader thread

    def _run(self) -> None:
        name_os_thread()
        selector = self._selector
        assert selector is not None
        next_silence_check = time.monotonic() + POLL_INTERVAL_S
        while not self._closing:
            try:
                for key, _ in selector.select(POLL_INTERVAL_S):
                    registration = key.data
                    if registration is None:
                        self._serve_requests()
                        continue
                    self._read(registration)
                now = time.monotonic()
                if now >= next_silence_check:
                    next_silence_check = now + POLL_INTERVAL_S
                    self._check_silence(now)
            except Exception:  # the thread every link depends on must not end
                log.exception("port reader: unexpected error; carrying on")
                time.sleep(POLL_INTERVAL_S)

    def _read(self, registration: Registration) -> None:
        if registration.failed:
            return
        try:
            data = registration.read()
        except Exception as exc:  # SerialException, OSError: the link reopens the port
            self._drop(registration, exc)
            return
        if not data:
            return
        now = time.monotonic()
        registration.last_rx = now
        try:
            registration.receive(data, now)
        except Exception as exc:  # a bug below the link must not end the reader
            log.exception("port reader: handling bytes of fd %d failed", registration.fd)
            self._drop(registration, exc)

    def _check_silence(self, now: float) -> None:
        for registration in list(self._registered.values()):
            if (now - registration.last_rx > registration.silence_timeout_s
                    and registration.expects_data()):
                self._drop(registration, PortSilent(
                    f"silent for more than {registration.silence_timeout_s:g} s"))
            elif not registration.expects_data():
                registration.last_rx = now  # silence while not streaming is no fault

    def _serve_requests(self) -> None:
        with contextlib.suppress(BlockingIOError):
            while os.read(self._wake_r, 4096):
                pass
        while True:
            try:
                what, registration, done = self._requests.get_nowait()
            except queue.Empty:
                return
            try:
                if what == "add":
                    registration.last_rx = time.monotonic()
                    assert self._selector is not None
                    self._selector.register(registration.fd, selectors.EVENT_READ,
                                            registration)
                    self._registered[registration.fd] = registration
                else:
                    self._drop(registration, None)
            except Exception as exc:  # e.g. a descriptor closed before it was added
                registration.error = exc
                registration._done.set()
            finally:
                done.set()

    def _drop(self, registration: Registration, error: BaseException | None) -> None:
        """Unregister (reader thread); with an ``error``, tell the link its port failed."""
        if self._registered.get(registration.fd) is registration:
            del self._registered[registration.fd]
            assert self._selector is not None
            with contextlib.suppress(KeyError, ValueError, OSError):
                self._selector.unregister(registration.fd)
        if error is not None and registration.error is None:
            registration.error = error
        registration._done.set()


_shared: PortReader | None = None
_shared_lock = threading.Lock()


def shared_port_reader() -> PortReader:
    """The process's one :class:`PortReader` (its thread starts on first use)."""
    global _shared
    with _shared_lock:
        if _shared is None:
            _shared = PortReader()
        return _shared
