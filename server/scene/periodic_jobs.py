"""The scene's periodic jobs: one daemon thread running each job at its own period (the
status line, the panels, the joint plot, the replay panel).

A job marked ``viewers_only`` only updates what a browser would show: while
``is_watched()`` says no browser is on the scene it is skipped (not queued), and it runs at
the first tick after one connects. The panels' refresh of a headless capture (the API, LSL
or VMC only) cost 4 % of the GIL's time at 64 nodes (``py-spy --gil``, docs/benchmarks.md).
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from ahrs_mocap.server.os_thread_name import name_os_thread

log = logging.getLogger(__name__)


@dataclass(frozen=True, slots=True)
class PeriodicJob:
    """``run()`` every ``period_s`` seconds; ``viewers_only``: skipped while nobody looks."""

    period_s: float
    run: Callable[[], Any]
    viewers_only: bool = False


class PeriodicJobs:
    """One daemon thread running ``jobs`` each at its own period; a failing job is logged
    and runs again next time. ``is_watched``: whether a browser is on the scene (None:
    always, every job runs)."""

    def __init__(self, jobs: list[PeriodicJob], *, name: str,
                 is_watched: Callable[[], bool] | None = None) -> None:
        for job in jobs:
            if job.period_s <= 0:
                raise ValueError(f"job periods must be > 0 s, got {job.period_s}")
        self._jobs = jobs
        self._is_watched = is_watched
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)

    def start(self) -> None:
        self._thread.start()

    def _run(self) -> None:
        name_os_thread()
        due = [time.monotonic()] * len(self._jobs)
        tick = min(job.period_s for job in self._jobs)
        while not self._stop.wait(tick):
            now = time.monotonic()
            watched = self._watched()
            for i, job in enumerate(self._jobs):
                if now < due[i]:
                    continue
                if job.viewers_only and not watched:
                    due[i] = now  # due again at the first tick with a viewer
                    continue
                due[i] = max(due[i] + job.period_s, now)
                try:
                    job.run()
                except Exception:
                    log.exception("scene job %s failed", getattr(job.run, "__name__", job.run))

    def _watched(self) -> bool:
        if self._is_watched is None:
            return True
        try:
            return bool(self._is_watched())
        except Exception:
            log.exception("scene jobs: asking whether a browser is on the scene failed")
            return True

    def stop(self, *, timeout_s: float = 2.0) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=timeout_s)
