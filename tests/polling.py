"""Waiting for a condition in tests: poll it, return whether it came true in time."""

from __future__ import annotations

import time
from collections.abc import Callable


def wait_for(condition: Callable[[], object], timeout_s: float = 20.0, *,
             interval_s: float = 0.01) -> bool:
    """Poll ``condition()`` every ``interval_s`` until it is truthy (True) or ``timeout_s``
    passed (its last value, as a bool). Deadlines are generous: assertions are on what
    happened, not on how fast."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if condition():
            return True
        time.sleep(interval_s)
    return bool(condition())
