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


class _Pending:
    """One capture and the outputs kept for it until it is asked."""

    __slots__ = ("capture", "outputs", "asked_at")

    def __init__(self, capture: Any) -> None:
        self.capture = capture
        #: (node, host time, q_earth_sensor, gyr) of the last CAPTURE_FEED_S
        self.outputs: deque[tuple[str, float, np.ndarray, Any]] = deque()
        self.asked_at = -math.inf  # host time of the newest output when last asked

    def keep(self, output: tuple[str, float, np.ndarray, Any]) -> None:
        outputs = self.outputs
        outputs.append(output)
        horizon = output[1] - CAPTURE_FEED_S
        while outputs[0][1] < horizon:
            outputs.popleft()

    def feed(self, count: int) -> None:
        outputs, capture = self.outputs, self.capture
        for _ in range(count):
            name, taken_at, q, gyr = outputs.popleft()
            capture.feed(name, taken_at, q, gyr)

    def ask(self) -> Any:
        """The capture, fed with every output kept since it was last asked."""
        if self.outputs:
            self.asked_at = self.outputs[-1][1]
        self.feed(len(self.outputs))
        return self.capture


class CaptureFeed:
    """The captures of the nodes in ``segment_of`` (node -> segment); None when no node
    is on a segment (the T-pose) or on the trunk (the lean). Each capture has the
    outputs kept for it (the lean's: the trunk nodes' only) and is fed only when it is
    asked, or ahead while it was asked recently (:meth:`digest`): the check of a capture
    looking for the lean every 0.2 s feeds the trunk nodes' lean capture, not every
    node's T-pose capture."""

    def __init__(self, segment_of: Mapping[str, str]) -> None:
        from ahrs_mocap.fusion.tpose import TRUNK_SEGMENTS, StillnessSettings, TposeCapture

        segment_of = dict(segment_of)
        # no node on a body segment (spare nodes only): nothing to capture
        self._tpose = _Pending(TposeCapture(segment_of=segment_of)) if segment_of else None
        # The forward lean is held for a short moment only: judge its stillness over a
        # shorter window (trunk nodes only; the T-pose keeps the stricter 1 s window).
        trunk = {n: s for n, s in segment_of.items() if s in TRUNK_SEGMENTS}
        self._lean = _Pending(TposeCapture(
            segment_of=trunk, settings=StillnessSettings(window_s=LEAN_WINDOW_S),
        )) if trunk else None
        self._trunk = frozenset(trunk)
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
        output = (name, taken_at, q, gyr)
        self._tpose.keep(output)
        if self._lean is not None and name in self._trunk:
            self._lean.keep(output)

    def tpose(self) -> Any:
        """The T-pose capture (None: no node on a segment), fed with every output kept
        since it was last asked (the same samples in the same order as feeding each one
        at once: a capture keeps only its last ``history_s``; CAPTURE_FEED_S is longer)."""
        return None if self._tpose is None else self._tpose.ask()

    def lean(self) -> Any:
        """The forward-lean capture (None: no node on the trunk), fed likewise."""
        return None if self._lean is None else self._lean.ask()

    def digest(self, *, max_outputs: int) -> bool:
        """Feed up to ``max_outputs`` kept outputs to each capture asked within
        ASKED_RECENTLY_S, ahead of its next ask (processing thread, when no sample
        waits); True when such a capture has more left to feed. The captures end up
        exactly as asking them would leave them."""
        more = False
        for pending in (self._tpose, self._lean):
            if pending is None or not pending.outputs:
                continue
            if pending.outputs[-1][1] - pending.asked_at > ASKED_RECENTLY_S:
                continue
            pending.feed(min(max_outputs, len(pending.outputs)))
            more = more or bool(pending.outputs)
        return more

    def forget(self) -> None:
        """Drop every sample held (the captures and the outputs kept): a capture now
        refuses as missing until new samples arrive."""
        self._kept_at.clear()
        for pending in (self._tpose, self._lean):
            if pending is not None:
                pending.outputs.clear()
                pending.capture.clear()
