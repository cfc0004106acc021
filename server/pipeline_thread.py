"""The processing thread of the runtime: the one thread that owns all pipeline state.

NodeLink reader threads only enqueue ``(node name, message)`` (:meth:`PipelineThread.put`,
never blocked by the disk or a browser); this thread takes them in batches and hands each
to ``handle``, then calls ``after_batch``. Requests that change pipeline state (a T-pose
capture, a heading, the start or stop of a take) run *on* this thread between two batches
(:meth:`PipelineThread.call`), so there are no locks around the fusion objects.

Time: :meth:`PipelineThread.now` is the host time (``time.monotonic()`` s) of the newest
sample processed, so that a pipeline running behind judges stillness on the data it has,
not on the wall clock.
"""

from __future__ import annotations

import concurrent.futures
import logging
import queue
import threading
import time
from collections.abc import Callable
from typing import Any, TypeVar

from ahrs_mocap.server.domain_errors import PipelineBusy
from ahrs_mocap.server.links.sample import Message
from ahrs_mocap.server.os_thread_name import name_os_thread

log = logging.getLogger(__name__)

T = TypeVar("T")

#: Most messages taken from the queue before the requests and the batch hooks run.
BATCH_SIZE = 256


class PipelineThread:
    """The processing thread. ``handle(name, message)`` runs for every message,
    ``after_batch(backlog)`` after every batch (``backlog``: messages are still queued),
    ``wait_s()`` says how long to wait for a message at most (None: until one comes).
    ``idle()`` does one small slice of deferred work while no message is queued (called
    again while it returns True and the queue stays empty), so no sample waits behind
    more than one slice."""

    def __init__(self, *, handle: Callable[[str, Message], None],
                 after_batch: Callable[[bool], None],
                 wait_s: Callable[[], float | None],
                 idle: Callable[[], bool] | None = None) -> None:
        self._handle = handle
        self._after_batch = after_batch
        self._idle = idle
        self._wait_s = wait_s
        self._queue: queue.SimpleQueue[tuple[str | None, Any]] = queue.SimpleQueue()
        self._calls: queue.SimpleQueue[tuple[Callable[[], Any], Any]] = queue.SimpleQueue()
        self._thread: threading.Thread | None = None
        self._stopping = threading.Event()
        self._latest_host_time = 0.0

    # ------------------------------------------------------------------ lifecycle

    def start(self) -> None:
        if self._thread is not None:
            return
        self._stopping.clear()
        self._thread = threading.Thread(target=self._loop, name="mocap-pipeline", daemon=True)
        self._thread.start()

    def stop(self, *, timeout_s: float = 5.0) -> None:
        """Stop after the messages queued so far."""
        self._stopping.set()
        self._queue.put((None, None))
        if self._thread is not None:
            self._thread.join(timeout_s)
            self._thread = None

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    # ------------------------------------------------------------------ in

    def put(self, name: str, message: Message) -> None:
        """A link's message (any thread): enqueued, handled on the processing thread."""
        self._queue.put((name, message))

    def call(self, fn: Callable[[], T], *, timeout_s: float = 10.0) -> T:
        """Run ``fn`` on the processing thread before its next batch; return its result
        (or raise its exception). Runs directly when the thread is not running (or when
        called from it). PipelineBusy after ``timeout_s``."""
        if not self.running or threading.current_thread() is self._thread:
            return fn()
        future: concurrent.futures.Future[T] = concurrent.futures.Future()
        self._calls.put((fn, future))
        self._queue.put((None, None))  # wake the thread if it waits for samples
        try:
            return future.result(timeout=timeout_s)
        except concurrent.futures.TimeoutError:
            future.cancel()
            raise PipelineBusy(
                f"the pipeline did not answer within {timeout_s:g} s; try again") from None

    def post(self, fn: Callable[[], Any]) -> None:
        """Run ``fn`` on the processing thread before its next batch, without waiting for
        it (its exception is logged). Runs directly when the thread is not running."""
        if not self.running or threading.current_thread() is self._thread:
            fn()
            return
        future: concurrent.futures.Future[Any] = concurrent.futures.Future()
        future.add_done_callback(_log_failure)
        self._calls.put((fn, future))
        self._queue.put((None, None))  # wake the thread if it waits for samples

    # ------------------------------------------------------------------ time

    def observe(self, host_time: float) -> None:
        """A sample taken at ``host_time`` was processed (processing thread)."""
        if host_time > self._latest_host_time:
            self._latest_host_time = host_time

    def now(self) -> float:
        """Host time of the newest processed sample (the wall clock before any), s."""
        return self._latest_host_time or time.monotonic()

    def wait_processed(self, host_time: float, *, timeout_s: float) -> None:
        """Wait until the samples read up to ``host_time`` are processed (or the queue is
        empty, or ``timeout_s`` passed)."""
        deadline = time.monotonic() + timeout_s
        while self.running and time.monotonic() < deadline:
            if self._queue.empty() or self._latest_host_time >= host_time + 0.05:
                return
            time.sleep(0.01)

    # ------------------------------------------------------------------ the thread

    def _loop(self) -> None:
        name_os_thread()
        get = self._queue.get
        while True:
            timeout = self._wait_s()
            try:
                batch = [get(timeout=timeout) if timeout is not None else get()]
            except queue.Empty:
                batch = []
            try:
                while len(batch) < BATCH_SIZE:
                    batch.append(self._queue.get_nowait())
            except queue.Empty:
                pass
            while True:
                try:
                    _run_call(*self._calls.get_nowait())
                except queue.Empty:
                    break
            for name, item in batch:
                if name is None:
                    if self._stopping.is_set():
                        return
                    continue
                try:
                    self._handle(name, item)
                except Exception:
                    log.exception("%s: failed to process %s", name, type(item).__name__)
            self._after_batch(not self._queue.empty())
            idle = self._idle
            if idle is not None:
                try:
                    while self._queue.empty() and idle():
                        pass
                except Exception:
                    log.exception("deferred work of the processing thread failed")


def _log_failure(future: concurrent.futures.Future[Any]) -> None:
    exc = future.exception()
    if exc is not None:
        log.error("a posted call failed", exc_info=exc)


def _run_call(fn: Callable[[], Any], future: concurrent.futures.Future[Any]) -> None:
    if future.set_running_or_notify_cancel():
        try:
            future.set_result(fn())
        except BaseException as exc:
            future.set_exception(exc)
