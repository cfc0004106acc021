"""The T-pose and forward-lean captures (:class:`fusion.tpose.TposeCapture`) of the nodes
worn on body segments, fed with the filter outputs of the last seconds only when they are
asked (cheap per sample: one append).

Units: host times s (``time.monotonic()``), orientations ``q_earth_sensor`` (4,) NWU,
angular rates rad/s (sensor frame).
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Mapping
from typing import Any

import numpy as np

#: Stillness window of the held forward lean (the default heading step), s.
LEAN_WINDOW_S = 0.5
#: Filter outputs kept for the captures until they are asked, s (longer than a capture's
#: own history, fusion.tpose.StillnessSettings.history_s).
CAPTURE_FEED_S = 4.0
#: A node's outputs closer than this to the last one kept are not kept, s: the captures
#: judge stillness over 0.5 to 1 s, for which 125 outputs a second are plenty, and a node
#: at 240 Hz then costs the captures what one at 100 Hz does (every output kept below
#: 125 Hz). The gyroscope rates of the outputs skipped are not looked at.
MIN_INTERVAL_S = 0.008
#: The captures are fed ahead, in the processing thread's idle moments
#: (:meth:`CaptureFeed.digest`), while they were asked within this long, s: a watch that
#: asks every 0.2 s then finds them fed instead of feeding 0.2 s of outputs at once.
ASKED_RECENTLY_S = 1.0


class CaptureFeed:
    """The captures of the nodes in ``segment_of`` (node -> segment); None when no node
    is on a segment (the T-pose) or on the trunk (the lean)."""

    def __init__(self, segment_of: Mapping[str, str]) -> None:
        from ahrs_mocap.fusion.tpose import TRUNK_SEGMENTS, StillnessSettings, TposeCapture

        segment_of = dict(segment_of)
        # no node on a body segment (spare nodes only): nothing to capture
        self._tpose: Any = TposeCapture(segment_of=segment_of) if segment_of else None
        # The forward lean is held for a short moment only: judge its stillness over a
        # shorter window (trunk nodes only; the T-pose keeps the stricter 1 s window).
        trunk = {n: s for n, s in segment_of.items() if s in TRUNK_SEGMENTS}
        self._lean: Any = TposeCapture(
            segment_of=trunk, settings=StillnessSettings(window_s=LEAN_WINDOW_S),
        ) if trunk else None
        #: (node, host time, q_earth_sensor, gyr) of the last CAPTURE_FEED_S
        self._feed: deque[tuple[str, float, np.ndarray, Any]] = deque()
        self._asked_at = -math.inf  # host time of the newest output when last asked
        self._kept_at: dict[str, float] = {}  # node -> host time of its last output kept

    @property
    def has_tpose(self) -> bool:
        return self._tpose is not None

    @property
    def has_lean(self) -> bool:
        return self._lean is not None

    def append(self, name: str, taken_at: float, q: np.ndarray, gyr: Any) -> None:
        """Keep one filter output of a worn node (processing thread), unless the node's
        last one kept is less than MIN_INTERVAL_S older (a time that went back is kept)."""
        if self._tpose is None:
            return
        kept_at = self._kept_at.get(name)
        if kept_at is not None and 0.0 <= taken_at - kept_at < MIN_INTERVAL_S:
            return
        self._kept_at[name] = taken_at
        feed = self._feed
        feed.append((name, taken_at, q, gyr))
        horizon = taken_at - CAPTURE_FEED_S
        while feed[0][1] < horizon:
            feed.popleft()

    def captures(self) -> tuple[Any, Any]:
        """The T-pose and forward-lean captures, fed with every output kept since they
        were last asked (the same samples in the same order as feeding each one at once:
        a capture keeps only its last ``history_s``; CAPTURE_FEED_S is longer)."""
        feed = self._feed
        if feed:
            self._asked_at = feed[-1][1]
        self._feed_captures(len(feed))
        return self._tpose, self._lean

    def digest(self, *, max_outputs: int) -> bool:
        """Feed up to ``max_outputs`` kept outputs to the captures ahead of the next ask
        (processing thread, when no sample waits), while they were asked within
        ASKED_RECENTLY_S; True when more are left to feed. The captures end up exactly
        as :meth:`captures` would leave them."""
        feed = self._feed
        if not feed or feed[-1][1] - self._asked_at > ASKED_RECENTLY_S:
            return False
        self._feed_captures(min(max_outputs, len(feed)))
        return bool(feed)

    def _feed_captures(self, count: int) -> None:
        feed = self._feed
        tpose, lean = self._tpose, self._lean
        for _ in range(count):
            name, taken_at, q, gyr = feed.popleft()
            if tpose is not None:
                tpose.feed(name, taken_at, q, gyr)
            if lean is not None:
                lean.feed(name, taken_at, q, gyr)

    def forget(self) -> None:
        """Drop every sample held (the captures and the feed): a capture now refuses as
        missing until new samples arrive."""
        self._feed.clear()
        self._kept_at.clear()
        tpose, lean = self._tpose, self._lean
        for capture in (tpose, lean):
            if capture is not None:
                capture.clear()
