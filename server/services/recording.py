"""The recording service: the take in progress (start, stop, the row of every sample read
while it runs) over the recordings on disk (:class:`server.recording_store.RecordingStore`, which
lists, serves and deletes them).

Each row holds the sample, the node's ``q_earth_sensor`` (NWU), its segment's
``q_person_segment`` and every calibrated segment's (person frame), the subject's time for
the truth; the take's writer fills in the truth and the joint angles (degrees).

It also keeps the take's history for re-processing (:mod:`.take_history`): each node's
pipeline state at its first row, and the log of calibration changes
(:meth:`RecordingService.note_calibration_change`, called by every calibration path).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np

from ahrs_mocap.fusion import filters
from ahrs_mocap.fusion.body import BodyModel
from ahrs_mocap.server import __version__
from ahrs_mocap.server.links.sample import Sample
from ahrs_mocap.server.node_pipeline import NodeOutput
from ahrs_mocap.server.recorder import Recorder, RecordingRow
from ahrs_mocap.server.recording_store import RecordingInfo, RecordingStore
from ahrs_mocap.server.services.body_calibration import BodyCalibrationService
from ahrs_mocap.server.services.nodes import NodeService, NodeState
from ahrs_mocap.server.services.take_history import CalibrationChange, TakeHistory
from ahrs_mocap.server.settings import ServeSettings
from ahrs_mocap.server.subject import Subject

#: Longest wait at the stop of a take for queued samples read before the stop, s.
STOP_DRAIN_TIMEOUT_S = 5.0

#: The frames of the recorded quaternions (the take's JSON, "frames").
FRAMES = {
    "earth": "NWU: x magnetic north (horizontal), y west, z up",
    "person": "x forward (the way the subject faced in the T-pose), y left, z up",
    "sensor": "the node's own axes",
    "quaternions": "w, x, y, z; Hamilton; q_a_b rotates b-frame vectors into a",
}


class RecordingService:
    """Takes of the nodes of ``nodes`` into ``store``. ``wait_processed(host_time,
    timeout_s=...)`` waits for the processing thread to reach a host time."""

    def __init__(self, store: RecordingStore, *, nodes: NodeService,
                 body_calibration: BodyCalibrationService, subject: Subject,
                 settings: ServeSettings, body: BodyModel, filter_preset: str,
                 segment_names: Sequence[str], joint_names: Sequence[str],
                 wait_processed: Callable[..., None], now: Callable[[], float]) -> None:
        self.store = store
        self._nodes = nodes
        self._body_calibration = body_calibration
        self._subject = subject
        self._settings = settings
        self._body = body
        self._filter_preset = filter_preset
        self._segment_names = list(segment_names)
        self._joint_names = list(joint_names)
        self._truth_names = subject.truth_names(self._joint_names)
        self._wait_processed = wait_processed
        self._now = now
        self._recorder: Recorder | None = None  # read by the processing thread
        self._history: TakeHistory | None = None  # the processing thread's
        #: the take running when the sample now processed was looked at by before_sample
        self._sampled_for: Recorder | None = None

    @property
    def active(self) -> Recorder | None:
        """The take in progress (None: none, or it stopped itself)."""
        return self.store.active

    def start(self) -> Recorder:
        """Start a take (RecordingConflict while one runs). Every sample read from now on
        is written; samples still queued from before are not."""
        recorder = self.store.start(
            start_host_time=time.monotonic(), joint_names=self._joint_names,
            truth_names=self._truth_names, metadata=self._metadata(),
            fill_rows=self._row_filler(), body=self._body,
        )
        self._recorder = recorder  # the processing thread picks it up at its next sample
        return recorder

    def _history_of(self, recorder: Recorder) -> TakeHistory:
        history = self._history
        if history is None or history.recorder is not recorder:
            history = self._history = TakeHistory(recorder)
        return history

    def before_sample(self, node: NodeState) -> None:
        """Before a sample of ``node`` is processed (processing thread): while a take runs
        and the node has no row in it yet, its pipeline state is kept (stored at its first
        row)."""
        recorder = self._sampled_for = self._recorder
        if recorder is None or recorder.closed:
            return
        self._history_of(recorder).before_sample(
            node.spec.name, node.pipeline.snapshot,
            body=lambda: (self._body_calibration.q_person_segments
                          if self._body_calibration.calibration is not None else {},
                          self._nodes.newest_orientations()))

    def note_calibration_change(self, *, kind: str, what: str, node: str | None = None,
                                calibration: Mapping[str, Any] | None = None,
                                segments: Sequence[str] = ()) -> CalibrationChange | None:
        """Log a calibration change in the running take's JSON (None: no take runs).

        Call it on the processing thread (``runtime.call_in_pipeline``) right after the
        change took effect: it is in force from the take's next row. ``kind``: one of
        :data:`~server.services.take_history.CHANGE_KINDS` (``"magnetometer"`` with
        ``node`` and the calibration document now applied, None when removed; ``"body"``
        with the NetworkCalibration document now in force, None when cleared;
        ``"body_mountings_dropped"`` with ``segments``); ``what``: for people, e.g.
        ``"magnetometer calibration adopted (background)"``. See docs/services.md."""
        recorder = self._recorder or self.store.active
        if recorder is None or recorder.closed:
            return None
        t = self._now() - recorder.start_host_time
        return self._history_of(recorder).change(
            t=max(t, 0.0), kind=kind, what=what, node=node, calibration=calibration,
            segments=segments)

    def stop(self, recording_id: str | None = None) -> RecordingInfo:
        """Stop the running take (``recording_id`` must name it, when given): rows queued
        for it are written, then the CSV is closed and the JSON completed."""
        active = self.store.active
        if active is not None and (recording_id is None or recording_id == active.id):
            stop_time = time.monotonic()
            active.stop_host_time = stop_time
            self._wait_processed(stop_time, timeout_s=STOP_DRAIN_TIMEOUT_S)
            self._recorder = None
        closed = self.store.stop(recording_id)
        return self.store.info(str(closed["id"]))

    @property
    def writing(self) -> bool:
        """The processing thread still writes rows of a take."""
        return self._recorder is not None

    def take_sample(self, node: NodeState, sample: Sample, out: NodeOutput | None,
                    q_person_segment: np.ndarray | None) -> None:
        """The row of one sample, when a take runs (processing thread)."""
        recorder = self._recorder
        if recorder is not None and recorder.failure is not None:  # it stopped itself
            self._recorder = recorder = None
        # a take that started while this sample was processed begins with the next one
        # (its state before it is what the take stores). The take holds the samples whose
        # time (the row's t) lies within it: a sample read after the start but taken
        # before it (its node clock maps it earlier, by over a second under CPU load)
        # would give a row with t < 0
        row_time = node.sample_times[-1]
        if recorder is None or recorder is not self._sampled_for or not (
                recorder.start_host_time <= sample.host_time <= recorder.stop_host_time
                and row_time >= recorder.start_host_time):
            return
        calibrated = self._body_calibration.calibration is not None
        row = recorder.appended
        queued = recorder.append(RecordingRow(
            host_time=row_time, node=node.spec.name, segment=node.segment or "",
            seq=sample.seq, node_time_us=sample.node_time_us,
            gyr=sample.gyr, acc=sample.acc, mag=sample.mag,
            q_earth_sensor=None if out is None else out.q_earth_sensor,
            q_person_segment=q_person_segment,
            q_person_segments=self._body_calibration.q_person_segments if calibrated else None,
            truth_time_s=self._subject.sample_time(node.spec.name, sample),
        ))
        if queued:
            self._history_of(recorder).after_row(
                node.spec.name, row=row, on_board=sample.mag_calibrated,
                t=row_time - recorder.start_host_time)

    def _row_filler(self) -> Callable[[list[RecordingRow]], None] | None:
        """The recorder hook of one take (writer thread): the subject's truth, when it
        has any (the joint angles are the writer process's)."""
        if not self._truth_names:
            return None
        subject = self._subject

        def fill_rows(rows: list[RecordingRow]) -> None:
            truths = subject.truth_rows(
                [(r.node, r.segment, r.truth_time_s or 0.0) for r in rows])
            for row, truth in zip(rows, truths, strict=True):
                row.truth = truth

        return fill_rows

    def _metadata(self) -> dict[str, Any]:
        """The take's JSON (docs/recordings.md): software, filter, body, frames, nodes and
        the calibrations in force."""
        nodes = []
        mag: dict[str, Any] = {}
        for node in self._nodes.states():
            cal = node.pipeline.mag_calibration
            nodes.append({
                "name": node.spec.name, "segment": node.segment, "url": node.spec.url,
                "protocol": node.spec.protocol, "identity": node.key,
                "firmware": node.firmware,
                "mag_calibrated_on_board": node.pipeline.mag_calibrated_on_board,
                "orientation_source": node.pipeline.last_source or "filter",
            })
            if cal is not None and hasattr(cal, "to_dict"):
                mag[node.spec.name] = {"identity": node.key, **cal.to_dict()}
        calibration = self._body_calibration.calibration
        settings = self._settings
        return {
            "software": {"name": "mocap", "version": __version__},
            "simulated": settings.simulated,
            "filter": {"preset": self._filter_preset,
                       "description": filters.preset_description(self._filter_preset)},
            "body": {"preset": settings.body, "height_m": settings.height_m,
                     "segments": self._segment_names, "joints": self._joint_names},
            "frames": dict(FRAMES),
            "nodes": nodes,
            "calibrations": {
                "magnetometer": mag,
                "body": None if calibration is None else calibration.to_dict(),
            },
        }
