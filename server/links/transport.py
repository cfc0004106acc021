"""Serial transport: one :class:`NodeLink` per node, with reconnection and health.

Layers (like pyserial's ``threaded`` module): the transport moves bytes and knows nothing
of their meaning; a protocol's parser (:mod:`server.links.protocols`) turns bytes into
messages; the caller's ``on_message`` callback receives them. Ports are opened by URL
(:mod:`server.links.port_urls`: pyserial's URLs and registered schemes); the link's
health and errors are :mod:`server.links.link_health`'s.

Each link runs one thread that opens its port and reopens it after a fault. A port with a
file descriptor (a serial device, ``socket://``) is read by the process's one
:class:`~server.links.port_reader.PortReader` thread, which waits on every port at once
(``read_in_thread=True`` reads it on the link's own thread instead); others (``loop://``,
``sim://``) are read on the link's thread. A port that cannot be opened, raises an error, reaches
end of file, or stays silent longer than ``silence_timeout_s`` while data is expected is
closed and reopened with exponential backoff until it comes back; other links are not
involved. Buffers are bounded: reads take at most :data:`READ_CHUNK` bytes, and the
parser holds at most one incomplete frame.

``on_message(name, message)`` runs on the reader thread and must return quickly (queue
the message; do no I/O): while it runs, the link (and, on the shared reader, every
other link) does not read.

Parsers: a protocol's parser is created once per link. If it has a ``discard_partial()``
method, the link calls it when the port is reopened (half a frame from before the fault
is dropped; counters and sequence state carry on, so frames missed while the node was
away count as lost); otherwise the link makes a fresh parser and adds the old one's
counters to its totals. Acknowledgements: if the protocol's ``commands`` object has
``expected_ack(frame) -> (command, command_seq | None) | None``, :meth:`NodeLink.
send_command` waits for the matching :class:`~server.links.sample.Ack` (an Ack with a
``command_seq`` attribute must match it); without it, commands are written and not
awaited. Requests of the parser: if it has ``due_requests(host_time) -> list[bytes]``,
the link writes what it returns after each arrival of bytes (register polls of
:mod:`server.links.witmotion_ble`); a failed write of those is logged, not raised.
"""

from __future__ import annotations

import contextlib
import logging
import select
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import serial
from numpy.typing import ArrayLike

from ahrs_mocap.server.links.link_health import (
    AckMatcher,
    LinkError,
    LinkHealth,
    NotConnected,
)
from ahrs_mocap.server.links.open_errors import explain_open_error
from ahrs_mocap.server.links.port_reader import (
    READ_CHUNK,
    PortReader,
    PortSilent,
    shared_port_reader,
)
from ahrs_mocap.server.links.port_urls import open_port
from ahrs_mocap.server.links.protocol_check import ProtocolCheck
from ahrs_mocap.server.links.protocols import get_protocol
from ahrs_mocap.server.links.sample import Ack, Identity, Message, ParserCounters, Sample, Status
from ahrs_mocap.server.os_thread_name import name_os_thread

log = logging.getLogger(__name__)

#: Length of the window over which the sample rate is measured, seconds.
RATE_WINDOW_S = 0.5
#: Longest sleep of a link's thread between two looks at its stop flag while the shared
#: port reader reads its port, s (stop() wakes it at once; this only bounds a lost wake)
STOP_CHECK_S = 1.0

_Silent = PortSilent


def _add_counters(total: ParserCounters, part: ParserCounters) -> None:
    total.frames_ok += part.frames_ok
    total.frames_corrupt += part.frames_corrupt
    total.bytes_skipped += part.bytes_skipped
    total.unknown_messages += part.unknown_messages
    if total.frames_lost is None or part.frames_lost is None:
        total.frames_lost = None
    else:
        total.frames_lost += part.frames_lost


class NodeLink:
    """The link to one node: a reader thread, a parser, reconnection and health figures.

    ``url``: a pyserial URL or device path; ``protocol``: a name from
    :data:`server.links.protocols.PROTOCOL_NAMES`; ``baud``: None for the protocol's
    default. ``on_message(name, message)`` gets every decoded message on the reader
    thread (keep it fast); ``on_connection(name, connected)`` each change of state.
    ``reconnect_backoff_s``: (first, longest) wait between attempts to reopen, seconds.
    ``identify_on_connect``: ask the node for its identity each time the port opens.
    ``port_reader``: the reader of ports with a file descriptor (default: the process's
    shared one); ``read_in_thread``: read such ports on this link's thread instead.
    """

    def __init__(
        self,
        *,
        name: str,
        url: str,
        protocol: str = "native",
        baud: int | None = None,
        segment: str | None = None,
        silence_timeout_s: float = 1.0,
        on_message: Callable[[str, Message], None] | None = None,
        on_connection: Callable[[str, bool], None] | None = None,
        reconnect_backoff_s: tuple[float, float] = (0.1, 1.0),
        identify_on_connect: bool = True,
        poll_interval_s: float = 0.05,
        port_reader: PortReader | None = None,
        read_in_thread: bool = False,
    ) -> None:
        if silence_timeout_s <= 0:
            raise ValueError(f"silence_timeout_s must be > 0, got {silence_timeout_s}")
        first, longest = reconnect_backoff_s
        if not 0 < first <= longest:
            raise ValueError(f"reconnect_backoff_s must be 0 < first <= longest, got "
                             f"{reconnect_backoff_s}")
        self.name = name
        self.url = url
        self.segment = segment
        self.spec = get_protocol(protocol)
        self.protocol = self.spec.name
        self.baud = int(baud) if baud else self.spec.default_baud
        self.silence_timeout_s = float(silence_timeout_s)
        self.reconnect_backoff_s = (float(first), float(longest))
        self.identify_on_connect = identify_on_connect
        self.poll_interval_s = float(poll_interval_s)
        self._port_reader = None if read_in_thread else port_reader
        self._read_in_thread = read_in_thread
        self._on_message = on_message
        self._on_connection = on_connection

        self._parser = self.spec.make_parser()
        self._carried = ParserCounters()  # counters of parsers replaced at reconnection
        self._stop = threading.Event()
        #: set by stop() and, on the shared port reader, when the port fails: the link's
        #: thread sleeps on it without waking on a timer (64 links polling their stop
        #: flag ten times a second were 1,600 GIL switches a second)
        self._wake = threading.Event()
        self._thread: threading.Thread | None = None
        self._port: Any = None
        self._port_lock = threading.Lock()
        self._acks = AckMatcher()
        self._connected_event = threading.Event()
        self.expect_data = True  # silence counts as a fault only while streaming

        self.reconnects = 0
        self.last_error = ""
        self._logged_error = ""
        self._protocol_check = ProtocolCheck(self.protocol)
        self._last_seen: float | None = None
        self._battery_percent: float | None = None
        self._mag_calibrated = False
        self._node_id: str | None = None
        self._firmware: str | None = None
        self._rate_hz = 0.0
        self._rate_window_start: float | None = None
        self._rate_count = 0
        self._last_sample: float | None = None

    # ------------------------------------------------------------------ lifecycle

    def start(self) -> NodeLink:
        """Start the reader thread (it opens the port and keeps it open)."""
        if self._thread is not None:
            raise RuntimeError(f"link {self.name} already started")
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name=f"node-link-{self.name}",
                                        daemon=True)
        self._thread.start()
        return self

    def stop(self, timeout_s: float = 2.0) -> None:
        """Stop the reader and close the port."""
        self._stop.set()
        self._wake.set()
        port = self._port
        if port is not None and hasattr(port, "cancel_read"):
            with contextlib.suppress(Exception):
                port.cancel_read()
        if self._thread is not None:
            self._thread.join(timeout_s)
            self._thread = None

    def __enter__(self) -> NodeLink:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    @property
    def connected(self) -> bool:
        return self._connected_event.is_set()

    def wait_connected(self, timeout_s: float) -> bool:
        """Block until the port is open (True) or ``timeout_s`` passed (False)."""
        return self._connected_event.wait(timeout_s)

    @property
    def counters(self) -> ParserCounters:
        """Parser counters summed over the link's lifetime (a copy)."""
        total = ParserCounters()
        _add_counters(total, self._carried)
        _add_counters(total, self._parser.counters)
        return total

    def health(self) -> LinkHealth:
        now = time.monotonic()
        counters = self.counters
        rate = self._rate_hz
        if self._last_sample is None or now - self._last_sample > 1.0:
            rate = 0.0
        return LinkHealth(
            name=self.name,
            segment=self.segment,
            url=self.url,
            protocol=self.protocol,
            connected=self.connected,
            rate_hz=round(rate, 2),
            frames_lost=counters.frames_lost,
            frames_corrupt=counters.frames_corrupt,
            reconnects=self.reconnects,
            last_seen_s=None if self._last_seen is None else now - self._last_seen,
            battery_percent=self._battery_percent,
            mag_calibrated=self._mag_calibrated,
            node_id=self._node_id,
            firmware=self._firmware,
            last_error=None if self.connected or not self.last_error else self.last_error,
            protocol_warning=self._protocol_check.warning(now) if self.connected else None,
            rssi_dbm=getattr(self._port, "rssi_dbm", None),
        )

    # ------------------------------------------------------------------ commands

    def send_command(
        self,
        data: bytes,
        *,
        timeout_s: float = 1.0,
        expect_ack: tuple[int, int | None] | None = None,
    ) -> Ack | None:
        """Write a command frame and wait for its acknowledgement.

        ``expect_ack`` (command type, command seq or None) names the Ack to wait for;
        by default the protocol's ``commands.expected_ack(data)`` decides, and a protocol
        without acknowledgements returns None right after the write. Raises
        :class:`NotConnected`, :class:`CommandTimeout` or :class:`CommandRejected`.
        """
        key = expect_ack
        if key is None:
            expected = getattr(self.spec.commands, "expected_ack", None)
            key = expected(data) if expected is not None else None
        if key is None:
            self._write(data)
            return None
        return self._acks.send_and_wait(lambda: self._write(data), key, name=self.name,
                                        timeout_s=timeout_s)

    def command(self, name: str, *args: Any, timeout_s: float = 1.0) -> Ack | None:
        """Build the protocol's command ``name(*args)`` and send it (see send_command).

        Raises NotImplementedError when the protocol has no such command.
        """
        commands = self.spec.commands
        method = getattr(commands, name, None) if commands is not None else None
        if method is None:
            raise NotImplementedError(f"protocol {self.protocol} has no command {name}")
        return self.send_command(method(*args), timeout_s=timeout_s)

    def start_streaming(self, *, timeout_s: float = 1.0) -> Ack | None:
        ack = self.command("start_streaming", timeout_s=timeout_s)
        self.expect_data = True
        return ack

    def stop_streaming(self, *, timeout_s: float = 1.0) -> Ack | None:
        """Stop the node's samples; silence is no longer treated as a fault."""
        self.expect_data = False
        return self.command("stop_streaming", timeout_s=timeout_s)

    def set_rate(self, rate_hz: int, *, timeout_s: float = 1.0) -> Ack | None:
        return self.command("set_rate", rate_hz, timeout_s=timeout_s)

    def set_mode(self, mode: str, *, timeout_s: float = 1.0) -> Ack | None:
        """``mode``: "raw", "quaternion" or "both" (protocols that have modes)."""
        return self.command("set_mode", mode, timeout_s=timeout_s)

    def identify(self, *, timeout_s: float = 1.0) -> Ack | None:
        return self.command("identify", timeout_s=timeout_s)

    def request_status(self, *, timeout_s: float = 1.0) -> Ack | None:
        return self.command("request_status", timeout_s=timeout_s)

    def write_mag_calibration(self, soft_iron: ArrayLike, hard_iron: ArrayLike, *,
                              timeout_s: float = 1.0) -> Ack | None:
        """Write ``m = K u - b`` (K (3, 3), b (3,) uT) to the node, applied on board."""
        k = np.asarray(soft_iron, dtype=np.float64)
        b = np.asarray(hard_iron, dtype=np.float64)
        return self.command("write_mag_calibration", k, b, timeout_s=timeout_s)

    def write(self, data: bytes) -> None:
        """Write raw bytes to the port (no acknowledgement). Raises NotConnected."""
        self._write(data)

    def _write(self, data: bytes) -> None:
        with self._port_lock:
            port = self._port
            if port is None:
                raise NotConnected(f"{self.name}: port {self.url} is not open")
            try:
                port.write(data)
            except (serial.SerialException, OSError) as exc:
                raise NotConnected(f"{self.name}: write failed: {exc}") from exc

    # ------------------------------------------------------------------ reader thread

    def _run(self) -> None:
        name_os_thread()
        first, longest = self.reconnect_backoff_s
        backoff = first
        ever_open = False
        while not self._stop.is_set():
            try:
                port = open_port(self.url, baudrate=self.baud, timeout=0.0)
            except Exception as exc:  # SerialException, OSError, ValueError (bad settings)
                self.last_error = explain_open_error(exc, self.url)
                if self.last_error != self._logged_error:  # once per change, not per retry
                    self._logged_error = self.last_error
                    log.warning("%s: %s (retrying)", self.name, self.last_error)
                self._stop.wait(backoff)
                backoff = min(backoff * 2.0, longest)
                continue
            if ever_open:
                self.reconnects += 1
            ever_open = True
            self._opened(port)
            try:
                self._read_loop(port)
            except _Silent:
                self.last_error = f"silent for more than {self.silence_timeout_s} s"
            except (serial.SerialException, OSError) as exc:
                self.last_error = str(exc) or type(exc).__name__
            except Exception as exc:  # a bug below the link must not end the reader
                log.exception("%s: unexpected error while reading", self.name)
                self.last_error = f"{type(exc).__name__}: {exc}"
            finally:
                self._closed(port)
            if not self._stop.is_set():
                log.info("%s: link lost (%s); reopening", self.name, self.last_error)
                backoff = first
                self._stop.wait(first)

    def _opened(self, port: Any) -> None:
        discard = getattr(self._parser, "discard_partial", None)
        if discard is not None:
            discard()
        else:
            _add_counters(self._carried, self._parser.counters)
            self._parser = self.spec.make_parser()
        with self._port_lock:
            self._port = port
        self._protocol_check.reset(time.monotonic())
        self._logged_error = ""  # last_error keeps why the link was lost last time
        self._connected_event.set()
        log.info("%s: connected to %s", self.name, self.url)
        self._notify_connection(True)
        if self.identify_on_connect and self.spec.commands is not None:
            with contextlib.suppress(NotImplementedError, LinkError, AttributeError):
                self._write(self.spec.commands.identify())

    def _closed(self, port: Any) -> None:
        with self._port_lock:
            self._port = None
        self._connected_event.clear()
        with contextlib.suppress(Exception):
            port.close()
        self._notify_connection(False)

    def _notify_connection(self, connected: bool) -> None:
        if self._on_connection is None:
            return
        try:
            self._on_connection(self.name, connected)
        except Exception:
            log.exception("%s: on_connection callback failed", self.name)

    def _read_loop(self, port: Any) -> None:
        fd: int | None
        try:
            fd = int(port.fileno())
        except Exception:
            fd = None
        if fd is not None and not self._read_in_thread:
            self._read_on_port_reader(port)
            return
        if fd is None:
            port.timeout = self.poll_interval_s
        poll = self.poll_interval_s
        last_rx = time.monotonic()
        stop = self._stop
        while not stop.is_set():
            if fd is not None:
                ready, _, _ = select.select([fd], [], [], poll)
                data = port.read(READ_CHUNK) if ready else b""
            else:
                data = port.read(1)
                if data:
                    waiting = port.in_waiting
                    if waiting:
                        data += port.read(min(waiting, READ_CHUNK))
            now = time.monotonic()
            if data:
                last_rx = now
                self._receive(data, now)
            elif self.expect_data and now - last_rx > self.silence_timeout_s:
                raise _Silent()

    def _read_on_port_reader(self, port: Any) -> None:
        """Have the shared reader read ``port``; sleep until it fails or the link stops."""
        reader = self._port_reader or shared_port_reader()
        wake = self._wake = threading.Event()
        if self._stop.is_set():  # stopped before the new event was in place
            return
        registration = reader.register(
            port, receive=self._receive, expects_data=lambda: self.expect_data,
            silence_timeout_s=self.silence_timeout_s, done=wake)
        try:
            # woken by the port failing, the reader closing or stop(); the timeout only
            # bounds a wake-up that could ever be missed
            while not wake.wait(STOP_CHECK_S) and not self._stop.is_set():
                pass
            if not self._stop.is_set() and registration.error is not None:
                raise registration.error
        finally:
            reader.unregister(registration)

    def _receive(self, data: bytes, now: float) -> None:
        self._protocol_check.bytes_in(data, now)
        parser = self._parser
        for message in parser.feed(data, now):
            self._handle(message, now)
        due = getattr(parser, "due_requests", None)
        if due is not None:
            for frame in due(now):
                try:
                    self._write(frame)
                except LinkError as exc:
                    log.debug("%s: request not written: %s", self.name, exc)

    def _handle(self, message: Message, now: float) -> None:
        self._last_seen = now
        self._protocol_check.decoded()
        if isinstance(message, Sample):
            self._count_sample(message.host_time)
            self._mag_calibrated = message.mag_calibrated
        elif isinstance(message, Status):
            if message.battery_percent is not None:
                self._battery_percent = message.battery_percent
        elif isinstance(message, Identity):
            self._node_id = message.node_id
            self._firmware = message.firmware
        elif isinstance(message, Ack):
            self._resolve(message)
        if self._on_message is not None:
            try:
                self._on_message(self.name, message)
            except Exception:
                log.exception("%s: on_message callback failed", self.name)

    def _count_sample(self, t: float) -> None:
        self._last_sample = t
        start = self._rate_window_start
        if start is None or t - start > 4 * RATE_WINDOW_S:
            self._rate_window_start = t
            self._rate_count = 0
            return
        self._rate_count += 1
        elapsed = t - start
        if elapsed >= RATE_WINDOW_S:
            measured = self._rate_count / elapsed
            self._rate_hz = measured if self._rate_hz == 0.0 else (
                0.5 * self._rate_hz + 0.5 * measured)
            self._rate_window_start = t
            self._rate_count = 0

    def _resolve(self, ack: Ack) -> None:
        self._acks.resolve(ack)
