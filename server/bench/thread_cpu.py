"""CPU of each thread of a running process over a window, by thread name: which thread
holds the server's core (``mocap bench speed``, every case).

The server gives its threads their Python names at the OS level
(:mod:`server.os_thread_name`), so ``/proc/<pid>/task/<tid>/comm`` tells them apart;
threads of one name (the node links' ``node-link-*``, cut to 15 bytes) are summed. CPU is
user + system time from psutil, as % of one core over the window's wall time. A thread
that started in the window counts from its start; one that ended in it is not counted
(its time is gone with it), so the shares can add up to less than the process's total.
Linux only (elsewhere :meth:`ThreadCpu.stop` returns no shares).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

#: Label of the threads still named after the process (not ours: viser's, the asyncio
#: executor's, native ones). A thread that does not name itself has the name of the thread
#: that started it (Linux copies it), so a share may hold a helper thread of its own.
UNNAMED = "(unnamed)"


@dataclass(frozen=True, slots=True)
class ThreadShare:
    """The threads of one name and the CPU they used in the window."""

    name: str  # the OS name; "<name> (main)" for the main thread (the event loop)
    threads: int
    cpu_percent: float  # % of one core, mean over the window


class ThreadCpu:
    """Per-thread CPU of process ``pid`` between :meth:`start` and :meth:`stop`."""

    def __init__(self, pid: int) -> None:
        import psutil

        self.pid = pid
        self._process = psutil.Process(pid)
        self._error = psutil.Error
        self._t0 = 0.0
        self._cpu0: dict[int, float] = {}

    def _read(self) -> dict[int, float]:
        try:
            return {t.id: t.user_time + t.system_time for t in self._process.threads()}
        except self._error:
            return {}

    def start(self) -> ThreadCpu:
        self._t0 = time.monotonic()
        self._cpu0 = self._read()
        return self

    def stop(self) -> list[ThreadShare]:
        """The shares, the busiest first."""
        cpu1 = self._read()
        wall = max(time.monotonic() - self._t0, 1e-9)
        process_name = _comm(self.pid, self.pid)
        used: dict[str, list[float]] = {}
        for tid, cpu in cpu1.items():
            comm = _comm(self.pid, tid)
            if comm is None:  # ended since the reading
                continue
            if tid == self.pid:
                name = f"{comm} (main)"
            elif comm == process_name:
                name = UNNAMED
            else:
                name = comm
            used.setdefault(name, []).append(cpu - self._cpu0.get(tid, 0.0))
        shares = [ThreadShare(name=name, threads=len(times),
                              cpu_percent=100.0 * sum(times) / wall)
                  for name, times in used.items()]
        return sorted(shares, key=lambda s: -s.cpu_percent)


def _comm(pid: int, tid: int) -> str | None:
    try:
        return Path(f"/proc/{pid}/task/{tid}/comm").read_text().strip()
    except OSError:
        return None


def shares_line(shares: list[dict[str, float | int | str]], *, top: int = 8) -> str:
    """One line: the ``top`` busiest names and their % of a core, the rest summed."""
    shown = [f"{s['name']}{' x' + str(s['threads']) if int(s['threads']) > 1 else ''} "
             f"{float(s['cpu_percent']):.1f}" for s in shares[:top]]
    rest = sum(float(s["cpu_percent"]) for s in shares[top:])
    if rest > 0.0:
        shown.append(f"others {rest:.1f}")
    return " · ".join(shown)
