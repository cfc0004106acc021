"""The calling thread's Python name given to the operating system too, so ``top -H``,
``ps -L``, ``py-spy`` and ``mocap bench speed`` (its per-thread CPU) tell the server's
threads apart: Python 3.11 leaves every thread named after the process.

Linux only (``/proc/self/task/<tid>/comm``, at most 15 bytes: longer names are cut);
elsewhere, or when the write fails, nothing happens.
"""

from __future__ import annotations

import contextlib
import sys
import threading

#: Longest thread name the kernel keeps, bytes (TASK_COMM_LEN - 1).
MAX_NAME_BYTES = 15


def name_os_thread() -> None:
    """Give the calling thread's ``threading`` name to the OS."""
    if not sys.platform.startswith("linux"):
        return
    thread = threading.current_thread()
    text = thread.name.encode("utf-8", "replace")
    with contextlib.suppress(OSError):
        with open(f"/proc/self/task/{thread.native_id}/comm", "wb") as comm:
            comm.write(text[:MAX_NAME_BYTES])
