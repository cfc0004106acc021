"""A CPU budget for the background magnetometer fits of all nodes together.

A fit costs milliseconds to tens of milliseconds of CPU (16 ms on average for a bank of
3,000 samples on the reference machine) and a node in constant motion asks for one about
every second: some 1.6 % of a core per node. Five nodes stay far below
:data:`FIT_CPU_SHARE`; at 17 or 64 nodes the fits alone would take a quarter of a core
to the whole of one, the GIL with it, and every pose would wait. The budget is a token
bucket of CPU seconds: it fills at ``share`` seconds per second up to ``burst_s``; a fit
may start while it holds any, and its thread CPU time is taken from it afterwards. A fit
that may not start waits for the node's next sample (the bank keeps growing meanwhile),
so at high node counts the fits come less often, never stop.
"""

from __future__ import annotations

import time
from collections.abc import Callable

#: Share of one core all background fits may use together, over time.
FIT_CPU_SHARE = 0.15
#: CPU seconds of fits that may run back to back after a quiet spell.
FIT_BURST_S = 0.2


class FitBudget:
    """Token bucket of CPU seconds (``share`` of a core, up to ``burst_s``) on the
    ``clock`` (s, monotonic)."""

    def __init__(self, *, share: float = FIT_CPU_SHARE, burst_s: float = FIT_BURST_S,
                 clock: Callable[[], float] = time.monotonic) -> None:
        if not share > 0.0 or not burst_s > 0.0:
            raise ValueError(f"share and burst_s must be > 0, got {share}, {burst_s}")
        self.share = float(share)
        self.burst_s = float(burst_s)
        self._clock = clock
        self._tokens_s = self.burst_s
        self._at = clock()
        #: fits asked for while the bucket was empty (each waited for a later sample)
        self.deferred = 0

    def _refill(self) -> None:
        now = self._clock()
        self._tokens_s = min(self.burst_s, self._tokens_s + self.share * (now - self._at))
        self._at = now

    def allowed(self) -> bool:
        """May a fit start now? (Counts a refusal in :attr:`deferred`.)"""
        self._refill()
        if self._tokens_s > 0.0:
            return True
        self.deferred += 1
        return False

    def charge(self, cpu_s: float) -> None:
        """A fit took ``cpu_s`` of CPU (the bucket may go below zero: the next fits wait
        until it refilled)."""
        self._refill()
        self._tokens_s -= max(float(cpu_s), 0.0)
