"""CPU and resident memory of running processes, sampled in the background (psutil).

CPU is reported as a percentage of one core (100 = one core fully busy; a process using
two cores reads 200), from the process's user + system CPU time over the wall time
between :meth:`ProcessSampler.start` and :meth:`ProcessSampler.stop`; the peak is the
highest value over one sampling interval. Resident memory (RSS) in MiB: the peak and the
value at the end.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass
from typing import Any

MIB = 1024.0 * 1024.0


@dataclass(frozen=True, slots=True)
class ProcessStats:
    """What one process used over the sampled interval."""

    pid: int
    wall_s: float
    cpu_percent: float  # mean, % of one core
    cpu_percent_peak: float  # highest over one sampling interval, % of one core
    rss_mib: float  # at the end
    rss_mib_peak: float
    threads: int  # at the end


class ProcessSampler:
    """Samples the CPU time and RSS of ``pid`` every ``interval_s`` seconds in a thread.

    ``start()`` begins the interval, ``stop()`` ends it and returns the
    :class:`ProcessStats`. A process that exits meanwhile keeps its last readings.
    """

    def __init__(self, pid: int, *, interval_s: float = 0.5, with_children: bool = False
                 ) -> None:
        """``with_children``: the CPU time of the process's child processes counts too
        (the server's helpers: a take's writer, the background fits' helper), those
        running at each reading and those ended and reaped."""
        import psutil

        if interval_s <= 0:
            raise ValueError(f"interval_s must be positive, got {interval_s}")
        self.pid = pid
        self.interval_s = interval_s
        self.with_children = with_children
        self._process = psutil.Process(pid)
        self._no_such_process = psutil.Error
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._t0 = 0.0
        self._cpu0 = 0.0
        self._last = (0.0, 0.0)  # (wall, cpu seconds) of the latest reading
        self._peak_cpu = 0.0
        self._rss = 0.0
        self._peak_rss = 0.0
        self._threads = 0

    def _read(self) -> tuple[float, float] | None:
        try:
            with self._process.oneshot():
                times = self._process.cpu_times()
                rss = float(self._process.memory_info().rss)
                self._threads = self._process.num_threads()
        except self._no_such_process:
            return None
        self._rss = rss
        self._peak_rss = max(self._peak_rss, rss)
        cpu = times.user + times.system
        if self.with_children:
            cpu += times.children_user + times.children_system  # ended and reaped
            for child in self._children():
                try:
                    child_times = child.cpu_times()
                except self._no_such_process:  # ended between the listing and now
                    continue
                cpu += child_times.user + child_times.system
        return time.monotonic(), cpu

    def _children(self) -> list[Any]:
        try:
            return list(self._process.children(recursive=True))
        except self._no_such_process:
            return []

    def start(self) -> ProcessSampler:
        reading = self._read()
        if reading is None:
            raise ValueError(f"process {self.pid} is not running")
        self._t0, self._cpu0 = reading
        self._last = reading
        self._thread = threading.Thread(target=self._run, name=f"sample-{self.pid}",
                                        daemon=True)
        self._thread.start()
        return self

    def _run(self) -> None:
        while not self._stop.wait(self.interval_s):
            reading = self._read()
            if reading is None:
                return
            (w0, c0), (w1, c1) = self._last, reading
            if w1 > w0:
                self._peak_cpu = max(self._peak_cpu, 100.0 * (c1 - c0) / (w1 - w0))
            self._last = reading

    def stop(self) -> ProcessStats:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2.0)
        reading = self._read() or self._last
        wall = max(reading[0] - self._t0, 1e-9)
        return ProcessStats(
            pid=self.pid, wall_s=wall, cpu_percent=100.0 * (reading[1] - self._cpu0) / wall,
            cpu_percent_peak=self._peak_cpu, rss_mib=self._rss / MIB,
            rss_mib_peak=self._peak_rss / MIB, threads=self._threads,
        )
