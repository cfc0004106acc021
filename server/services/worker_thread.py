"""One daemon thread running a service's background jobs in the order they came.

Work that the pose does not wait for (the background magnetometer fits: tens of
microseconds a sample and now and then a fit of tens of milliseconds) runs here instead
of on the processing thread, so no sample waits behind it. Jobs are plain callables; a
job that must change pipeline state hands a callable back to the processing thread
(:meth:`server.pipeline_thread.PipelineThread.post`).

Until :meth:`WorkerThread.start` (and after :meth:`WorkerThread.stop`) :meth:`submit`
runs the job at once on the caller's thread, so a runtime that is not started (tests,
tools) behaves exactly as it did with the work inline. The queue is bounded at
``max_backlog`` jobs: beyond it new jobs are dropped and counted (``dropped``), never
held in memory without end.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections.abc import Callable
from typing import Any

from ahrs_mocap.server.os_thread_name import name_os_thread

log = logging.getLogger(__name__)

Job = tuple[Callable[..., Any], tuple[Any, ...]]


class WorkerThread:
    """Runs ``submit``-ted jobs in order on one daemon thread named ``name``."""

    def __init__(self, *, name: str, max_backlog: int = 100_000) -> None:
        self.name = name
        self.max_backlog = int(max_backlog)
        self.dropped = 0
        self._queue: queue.SimpleQueue[Job | None] = queue.SimpleQueue()
        self._thread: threading.Thread | None = None
        self._submitted = 0
        self._done = 0
        self._progress = threading.Condition()

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    @property
    def submitted(self) -> int:
        """Jobs handed to the thread so far (not counting those run at once or dropped)."""
        return self._submitted

    @property
    def backlog(self) -> int:
        """Jobs submitted to the thread and not yet run."""
        return self._submitted - self._done

    def start(self) -> None:
        if self.running:
            return
        self._thread = threading.Thread(target=self._loop, name=self.name, daemon=True)
        self._thread.start()

    def stop(self, *, timeout_s: float = 5.0) -> None:
        """Run the jobs queued so far, then end the thread."""
        thread = self._thread
        if thread is None:
            return
        self._queue.put(None)
        thread.join(timeout_s)
        if thread.is_alive():
            log.warning("%s: %d jobs still queued after %g s", self.name, self.backlog,
                        timeout_s)
        self._thread = None

    def submit(self, fn: Callable[..., Any], *args: Any) -> None:
        """Run ``fn(*args)`` on the thread after the jobs before it (at once when the
        thread is not running)."""
        if not self.running:
            fn(*args)
            return
        if self.backlog >= self.max_backlog:
            self.dropped += 1
            if self.dropped == 1:
                log.warning("%s: more than %d jobs behind; dropping new ones",
                            self.name, self.max_backlog)
            return
        self._submitted += 1
        self._queue.put((fn, args))

    def drain(self, *, timeout_s: float = 10.0) -> bool:
        """Wait until every job submitted so far has run; False after ``timeout_s``."""
        target = self._submitted
        deadline = time.monotonic() + timeout_s
        with self._progress:
            while self._done < target and self.running:
                left = deadline - time.monotonic()
                if left <= 0.0:
                    return False
                self._progress.wait(left)
        return self._done >= target or not self.running

    def _loop(self) -> None:
        name_os_thread()
        while True:
            job = self._queue.get()
            if job is None:
                return
            fn, args = job
            try:
                fn(*args)
            except Exception:  # one bad job must not end the others' thread
                log.exception("%s: a background job failed", self.name)
            finally:
                with self._progress:
                    self._done += 1
                    self._progress.notify_all()
