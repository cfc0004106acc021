"""Thread names at the OS level (server.os_thread_name) and the bench's per-thread CPU
(server.bench.thread_cpu)."""

from __future__ import annotations

import os
import sys
import threading
import time
from pathlib import Path

import pytest

from ahrs_mocap.server.bench.thread_cpu import UNNAMED, ThreadCpu
from ahrs_mocap.server.os_thread_name import MAX_NAME_BYTES, name_os_thread

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"),
                                reason="thread names through /proc are Linux only")


def _comm(tid: int) -> str:
    return Path(f"/proc/self/task/{tid}/comm").read_text().strip()


def test_a_thread_is_named_for_the_os_after_its_python_name_cut_to_15_bytes() -> None:
    seen: dict[str, str] = {}

    def run() -> None:
        name_os_thread()
        seen["comm"] = _comm(threading.get_native_id())

    thread = threading.Thread(target=run, name="recorder-20261218-160000-abcd")
    thread.start()
    thread.join()
    assert seen["comm"] == "recorder-20261218-160000-abcd"[:MAX_NAME_BYTES]


def test_thread_cpu_puts_the_busy_thread_first_and_the_sleeping_one_near_zero() -> None:
    stop = threading.Event()
    worked = threading.Event()
    ready = threading.Barrier(4)

    def busy() -> None:
        name_os_thread()
        ready.wait()
        # a fifth of a second of this thread's own CPU, however slow the machine, then
        # alive and idle until the reading
        start = time.thread_time()
        while time.thread_time() - start < 0.2:
            sum(range(2000))
        worked.set()
        stop.wait()

    def sleeping() -> None:
        name_os_thread()
        ready.wait()
        stop.wait()

    def not_renamed() -> None:
        ready.wait()
        stop.wait()

    threads = [threading.Thread(target=busy, name="busy-thread"),
               threading.Thread(target=sleeping, name="sleeping-thread"),
               threading.Thread(target=not_renamed, name="not-renamed")]
    for thread in threads:
        thread.start()
    meter = ThreadCpu(os.getpid())
    ready.wait()
    meter.start()
    try:
        assert worked.wait(60.0)
        ranked = meter.stop()
    finally:
        stop.set()
        for thread in threads:
            thread.join()
    assert ranked[0].name == "busy-thread", ranked
    by_name = {s.name: s for s in ranked}
    assert by_name["sleeping-thread"].cpu_percent < 0.2 * by_name["busy-thread"].cpu_percent
    assert UNNAMED in by_name  # a thread that kept the process's name
    assert any(s.name.endswith("(main)") for s in ranked)
