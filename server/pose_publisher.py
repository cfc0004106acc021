"""The newest pose, shared with readers that never block the pipeline.

The processing thread replaces one immutable :class:`PoseSnapshot` after every sample
(a reference assignment) and calls :meth:`PosePublisher.notify` after each batch;
readers (``GET /api/pose``, each ``/ws/pose`` client, the scene) take the current
snapshot whenever they are ready. Nothing is queued per reader, so a slow reader only
ever skips to the newest pose and costs no memory (docs/design.md "Threads").
"""

from __future__ import annotations

import asyncio
import threading
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import msgspec
import numpy as np

from ahrs_mocap.server.stream_tap import StreamTap


def _builtin(value: Any) -> Any:
    """numpy scalars and arrays as Python numbers and lists (msgspec's hook for types it
    does not encode itself)."""
    if isinstance(value, np.generic | np.ndarray):
        return value.tolist()
    raise TypeError(f"cannot encode {type(value).__name__} as JSON")


#: Compact JSON of the pose messages: msgspec's encoder, several times faster than the
#: standard library's for these dicts of floats (every ``/ws/pose`` message is encoded
#: once, at up to the pipeline's rate). Floats keep their shortest round-trip digits
#: (``1e-05`` is written ``0.00001``); NaN and infinities become ``null``, which
#: ``JSON.parse`` accepts (the standard library's ``NaN`` is not JSON).
_ENCODER = msgspec.json.Encoder(enc_hook=_builtin)


def compact_json(value: Any) -> str:
    """``value`` (dicts, lists, tuples, str, numbers, None, numpy values) as compact
    JSON text."""
    return _ENCODER.encode(value).decode("utf-8")


class SharedJson(dict):
    """A JSON-ready dict shared by many snapshots (the simulator's truth, which changes
    less often than the pose): encoded once, however many snapshots and clients send it.
    Treat as read-only."""

    __slots__ = ("_text",)

    def json(self) -> str:
        """Compact JSON text of this dict (cached)."""
        try:
            return self._text
        except AttributeError:
            self._text: str = compact_json(self)
            return self._text


@dataclass(slots=True)
class PoseSnapshot:
    """One published pose (docs/design.md "HTTP API": the ``/api/pose`` shape). Treat as read-only.

    ``pose`` is a :class:`fusion.pose.BodyPose` or None before the first update;
    ``truth`` the simulator's true pose in the same shape, or None. ``source`` is
    ``"live"`` (the pipeline) or ``"replay"`` (a take, ``recording_id``; docs/replay.md).
    """

    seq: int
    t: float  # s, host clock since the runtime started (a replay: s of the take)
    pose: Any
    nodes: Mapping[str, Mapping[str, int | None]]  # {name: {seq, node_time_us}}
    truth: Mapping[str, Any] | None = None
    source: str = "live"
    recording_id: str | None = None
    _dict: dict[str, Any] | None = field(default=None, repr=False)
    _text: str | None = field(default=None, repr=False)

    def to_dict(self) -> dict[str, Any]:
        """The JSON-ready message (computed once, then cached)."""
        if self._dict is None:
            body = self.pose.to_dict() if self.pose is not None else {}
            message: dict[str, Any] = {
                "seq": self.seq,
                "t": round(self.t, 6),
                "segments": body.get("segments", {}),
                "joints": body.get("joints", {}),
                "nodes": {k: dict(v) for k, v in self.nodes.items()},
                "source": self.source,
                "recording_id": self.recording_id,
                "truth": self.truth,
            }
            self._dict = message
        return self._dict

    def to_json(self) -> str:
        """``to_dict()`` as compact JSON text (cached: one encoding for all clients; a
        :class:`SharedJson` truth is encoded once for all the snapshots that carry it)."""
        if self._text is None:
            message = self.to_dict()
            truth = message["truth"]
            if isinstance(truth, SharedJson):
                head = compact_json({**message, "truth": None})
                # the "truth" key comes last: replace its null by the shared text
                self._text = head[: -len("null}")] + truth.json() + "}"
            else:
                self._text = compact_json(message)
        return self._text


class PosePublisher:
    """Holds the newest snapshot and wakes asyncio readers when it changes."""

    def __init__(self) -> None:
        self._snapshot = PoseSnapshot(seq=0, t=0.0, pose=None, nodes={})
        self._lock = threading.Lock()
        self._waiters: dict[int, tuple[asyncio.AbstractEventLoop, asyncio.Event]] = {}
        self._next_id = 0
        #: Listeners of every published snapshot, called on the processing thread
        #: (server.outputs subscribes here).
        self.tap: StreamTap[PoseSnapshot] = StreamTap("pose")

    @property
    def snapshot(self) -> PoseSnapshot:
        return self._snapshot

    def publish(self, snapshot: PoseSnapshot) -> None:
        """Replace the snapshot (processing thread); readers see it at once, listeners
        of :attr:`tap` get it now."""
        self._snapshot = snapshot
        if self.tap:
            self.tap.emit(snapshot)

    def notify(self) -> None:
        """Wake every waiting reader once (cheap when nobody waits)."""
        with self._lock:
            waiters = list(self._waiters.values())
        for loop, event in waiters:
            if not event.is_set():
                try:
                    loop.call_soon_threadsafe(event.set)
                except RuntimeError:  # loop closed under us
                    pass

    def subscribe(self) -> tuple[int, asyncio.Event]:
        """Register the running event loop's reader; returns (token, event)."""
        loop = asyncio.get_running_loop()
        event = asyncio.Event()
        with self._lock:
            token = self._next_id
            self._next_id += 1
            self._waiters[token] = (loop, event)
        return token, event

    def unsubscribe(self, token: int) -> None:
        with self._lock:
            self._waiters.pop(token, None)

    @property
    def subscriber_count(self) -> int:
        return len(self._waiters)
