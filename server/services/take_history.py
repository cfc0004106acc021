"""What a take stores so that a re-run can repeat it (docs/reprocess.md): each node's
pipeline state at its first row of the take, the body's segment orientations at the
take's first row, and the log of calibration changes during the take.

One :class:`TakeHistory` per take, driven by the recording service on the processing
thread: :meth:`before_sample` before a sample is processed (a cheap check once every node
has its state), :meth:`after_row` once its row was appended, :meth:`change` for a
calibration change. Everything goes into the take's JSON through
:meth:`server.recorder.Recorder.update_metadata` (written atomically by the writer thread).

Frames: ``q_earth_sensor`` NWU, ``q_person_segment`` person frame, [w, x, y, z]. Times:
``t`` seconds since the take's start (the CSV's ``t``).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from ahrs_mocap.server.node_pipeline import PipelineSnapshot
from ahrs_mocap.server.pipeline_history import snapshot_document
from ahrs_mocap.server.recorder import Recorder

#: Kinds of calibration change (``calibration_changes[].kind``), what a re-run does at it.
CHANGE_KINDS = {
    "magnetometer": "the node's host-side magnetometer calibration is now `calibration` "
                    "(null: none): applied to its samples from this row on",
    "body": "the body calibration is now `calibration` (null: cleared); every calibrated "
            "segment's orientation is recomputed from the nodes' newest orientations",
    "body_mountings_dropped": "the body calibration is now `calibration` (null: none "
                              "left); the newest orientations of `segments` are forgotten",
    "magnetometer_on_board": "from this row on the node's magnetometer samples come "
                             "calibrated by the node itself (`on_board` true: the host "
                             "leaves them as they are) or raw (false); logged by the "
                             "recorder when a row's flag differs from the node's previous",
}


@dataclass(frozen=True, slots=True)
class CalibrationChange:
    """One logged change (an entry of the take's ``calibration_changes``)."""

    row: int  # the take's row index from which the change is in force (rows before: not)
    t: float  # s since the take's start: the pipeline's time when it took effect
    kind: str  # a key of CHANGE_KINDS
    what: str  # for people: "magnetometer calibration accepted (wizard)", "heading reset"
    node: str | None  # the node it concerns (None: the whole body)
    calibration: dict[str, Any] | None  # the calibration document now in force
    segments: list[str]  # body_mountings_dropped: the segments forgotten
    on_board: bool | None = None  # magnetometer_on_board: the node's samples' flag


def _quaternions(q: Mapping[str, Any]) -> dict[str, list[float]]:
    return {k: [float(x) for x in np.asarray(v, dtype=np.float64)] for k, v in q.items()}


class TakeHistory:
    """The history of one running take ``recorder`` (processing thread only)."""

    def __init__(self, recorder: Recorder) -> None:
        self.recorder = recorder
        self._started: set[str] = set()
        self._pending: dict[str, PipelineSnapshot] = {}
        self._body_done = False
        self._body_state: dict[str, Any] | None = None
        self._on_board: dict[str, bool] = {}

    def before_sample(self, name: str, snapshot: Callable[[], PipelineSnapshot], *,
                      body: Callable[[], tuple[Mapping[str, Any], Mapping[str, Any]]]
                      ) -> None:
        """Before a sample of node ``name`` is processed: keep the pipeline's state
        (``snapshot()``, called only while the node has no row yet) and, before the take's
        first row, the body's (``body()`` -> (q_person_segments, newest q_earth_sensor))."""
        if name in self._started:
            return
        self._pending[name] = snapshot()
        if not self._body_done:
            q_person, newest = body()
            self._body_state = {
                "q_person_segments": {"value": _quaternions(q_person),
                                      "unit": "1 (q_person_segment w, x, y, z per segment)"},
                "q_earth_sensor": {"value": _quaternions(newest),
                                   "unit": "1 (newest q_earth_sensor w, x, y, z, NWU, per "
                                           "node)"},
            }

    def after_row(self, name: str, *, row: int, t: float, on_board: bool) -> None:
        """Node ``name``'s row ``row`` (at ``t`` s) was appended, its sample's magnetometer
        calibrated by the node when ``on_board``: at its first row, store the state kept
        before it; later, log a change of the flag (the node took a calibration written
        to it, or dropped one)."""
        if name in self._started:
            if self._on_board.get(name) != on_board:
                self._on_board[name] = on_board
                self.change(t=t, kind="magnetometer_on_board", node=name, calibration=None,
                            segments=(), on_board=on_board, row=row,
                            what="the node's samples come " + (
                                "calibrated on board" if on_board else "raw (not calibrated "
                                                                        "on board)"))
            return
        self._started.add(name)
        self._on_board[name] = on_board
        snapshot = self._pending.pop(name, None)
        if snapshot is None:
            return
        t = float(format(t, ".6f"))  # as the CSV's t column (formatted here, not per row)
        document = snapshot_document(snapshot, row=row, t=t,
                                     zero_host_time=self.recorder.start_host_time)
        document["mag_calibrated_on_board"] = on_board
        body = None if self._body_done else self._body_state
        self._body_done = True

        def update(meta: dict[str, Any]) -> None:
            state = dict(meta.get("start_state") or {})
            state["nodes"] = {**(state.get("nodes") or {}), name: document}
            if body is not None:
                state["body"] = {"row": row, "t": t, **body}
            meta["start_state"] = state

        self.recorder.update_metadata(update)

    def change(self, *, t: float, kind: str, what: str, node: str | None,
               calibration: Mapping[str, Any] | None, segments: Sequence[str],
               on_board: bool | None = None, row: int | None = None
               ) -> CalibrationChange | None:
        """Log one change, in force from row ``row`` (default: the next row appended)."""
        if kind not in CHANGE_KINDS:
            raise ValueError(f"unknown calibration change kind {kind!r}; "
                             f"kinds: {', '.join(CHANGE_KINDS)}")
        entry = CalibrationChange(
            row=self.recorder.appended if row is None else row, t=float(format(t, ".6f")),
            kind=kind, what=what, node=node,
            calibration=None if calibration is None else dict(calibration),
            segments=list(segments), on_board=on_board)
        document = asdict(entry)

        def update(meta: dict[str, Any]) -> None:
            meta["calibration_changes"] = [*(meta.get("calibration_changes") or []), document]

        return entry if self.recorder.update_metadata(update) else None
