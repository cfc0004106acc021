"""One running take ("a recording"): every sample of every node as one CSV row, plus a
JSON beside it (:class:`Recorder`). The takes on disk are
:class:`server.recording_store.RecordingStore`'s; the columns and ids
:mod:`server.recording_format`'s.

Layout: ``<data_dir>/recordings/<id>.csv`` and ``<id>.json``.

Who does what: the processing thread hands each row to :meth:`Recorder.append` (a queue:
it never waits for the disk). The take's writer thread gathers what has queued into one
batch at most every ``flush_interval_s``, completes the rows (the truth in simulation:
``fill_rows``), packs them into plain tuples (with the segment orientations that changed)
and sends them to the take's writer process (:mod:`server.record_writer`), which derives
the joint angles, formats the CSV lines, writes them and flushes them to the operating
system before it answers: most of a take's CPU runs outside the server's GIL, on another
core.

Durability: every batch is flushed before the next is sent (0.05 s: at 500 rows/s a
batch is some 25 rows, and the per-batch work is shared by them), so a crash or ``kill
-9`` of the server loses at most the rows of the last 50 ms (the writer process writes
what it was sent and ends when the server's end of its socket closes), and the file always
ends at a row boundary or with one partial last line, which
:meth:`RecordingStore.recover` trims. A failed write (full disk) is answered with its
error: the take stops itself with its rows kept (:meth:`Recorder._finish_failed`). The
JSON is written atomically at start (``status: "running"``), after every
:meth:`Recorder.update_metadata` (the start state of each node and every calibration
change, written by the writer thread once the rows before them are flushed) and at stop
(``"complete"``); a crash leaves the last whole JSON. A take found ``"running"`` by a
later server is marked ``"interrupted"`` with its row counts taken from the CSV.
"""

from __future__ import annotations

import contextlib
import logging
import marshal
import queue
import subprocess
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from ahrs_mocap.fusion.body import BodyModel
from ahrs_mocap.server.atomic_files import write_json_atomic
from ahrs_mocap.server.os_thread_name import name_os_thread
from ahrs_mocap.server.record_writer import CsvOpener, PackedRow, open_for_append, start_writer
from ahrs_mocap.server.recording_format import (
    column_descriptions,
    recording_columns,
    trim_and_count,
    validate_recording_id,
)
from ahrs_mocap.server.storage_space import (
    StorageError,
    describe_write_error,
    format_mb,
    free_bytes,
)

log = logging.getLogger(__name__)

#: Rows a take may have waiting for the disk before it stops itself (about 3 minutes of
#: the paper's five nodes at 100 Hz): a disk that cannot keep up must not fill the memory.
MAX_QUEUED_ROWS = 100_000


@dataclass(slots=True)
class RecordingRow:
    """One sample of one node as the pipeline saw it (arrays and mappings are not copied:
    pass fresh ones that nobody mutates afterwards)."""

    host_time: float  # s, host clock (time.monotonic()) when the sample was taken
    node: str
    segment: str  # "" for a node beyond the body's segments
    seq: int | None
    node_time_us: int | None
    gyr: np.ndarray | None  # (3,) rad/s, sensor frame, as received
    acc: np.ndarray | None  # (3,) m/s^2, sensor frame, as received
    mag: np.ndarray | None  # (3,) uT, sensor frame, as received
    q_earth_sensor: np.ndarray | None  # (4,) NWU
    q_person_segment: np.ndarray | None  # (4,) person frame
    #: degrees; written as given unless a ``body`` was given to the take and the row
    #: carries ``q_person_segments`` (the writer process computes them then)
    joints: Mapping[str, float] = field(default_factory=dict)
    truth: Mapping[str, float] = field(default_factory=dict)  # keys without "truth_"
    truth_time_s: float | None = None  # simulation time of the sample, for fill_rows
    #: {segment: q_person (4,)} of every calibrated segment after this sample (a changed
    #: segment in a new array), from which the take's writer computes the joint angles
    q_person_segments: Mapping[str, np.ndarray] | None = None

_STOP = object()
#: In the queue: the metadata changed, write the JSON once the rows before are written.
_METADATA = object()
#: Rows the writer thread completes and packs between two offers of the GIL.
YIELD_EVERY_ROWS = 32
#: Longest wait for the writer process to end once its take closed or failed, s.
CLOSE_TIMEOUT_S = 60.0

#: Completes a batch of rows in place before they are written (writer thread): ``truth``
#: in simulation, vectorised over the batch.
RowFiller = Callable[[list["RecordingRow"]], None]


class WriterStopped(RuntimeError):
    """The take's writer process ended or failed other than by a write error."""


class Recorder:
    """One running take: appends rows to ``<id>.csv`` through a writer thread and the
    take's writer process.

    ``append`` is cheap and thread-safe and never blocks on the disk; ``close`` writes
    the queued rows, flushes, closes the file and updates the JSON. ``opener`` opens the
    CSV in the writer process (:data:`server.record_writer.CsvOpener`; picklable).
    """

    def __init__(
        self,
        directory: Path,
        recording_id: str,
        *,
        start_host_time: float,
        joint_names: Sequence[str],
        truth_names: Sequence[str] = (),
        metadata: Mapping[str, Any] | None = None,
        fill_rows: RowFiller | None = None,
        batch_rows: int = 2000,
        flush_interval_s: float = 0.05,
        max_queued_rows: int = MAX_QUEUED_ROWS,
        on_failure: Callable[[Recorder], None] | None = None,
        body: BodyModel | None = None,
        opener: CsvOpener = open_for_append,
    ) -> None:
        validate_recording_id(recording_id)
        try:
            directory.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise StorageError(f"cannot record: {describe_write_error(exc, directory)}") from exc
        self.id = recording_id
        self.csv_path = directory / f"{recording_id}.csv"
        self.json_path = directory / f"{recording_id}.json"
        self.start_host_time = float(start_host_time)
        #: Samples read after this host time are not part of the take (set at stop).
        self.stop_host_time = float("inf")
        self.started = datetime.now(UTC)
        self.joint_names = list(joint_names)
        self.truth_names = list(truth_names)
        self.columns = recording_columns(self.joint_names, self.truth_names)
        self._batch_rows = batch_rows
        self._flush_interval_s = float(flush_interval_s)
        self._fill_rows = fill_rows
        self._body = body
        #: the q_person_segments of the row before (the mapping itself: rows are not
        #: mutated once appended)
        self._sent_segments: Mapping[str, np.ndarray] = {}
        self._queue: queue.SimpleQueue[Any] = queue.SimpleQueue()
        self._lock = threading.Lock()
        self._closed = False
        self._rows = 0
        self._rows_per_node: dict[str, int] = {}
        self._last_t = 0.0
        self._error: BaseException | None = None
        #: Why the take stopped itself (a write failed, the disk fell behind), or None.
        self.failure: str | None = None
        #: False when the JSON of a failed take could not be written (kept in memory).
        self.metadata_saved = True
        self._max_queued_rows = int(max_queued_rows)
        self._queued = 0
        #: Rows handed to :meth:`append` and queued so far: the index of the next row.
        self.appended = 0
        self._on_failure = on_failure
        self.metadata: dict[str, Any] = {
            "id": recording_id,
            "status": "running",
            "started": self.started.isoformat(),
            "stopped": None,
            "duration_s": 0.0,
            "rows": 0,
            "rows_per_node": {},
            "csv": self.csv_path.name,
            "start_state": {"nodes": {}, "body": None},
            "calibration_changes": [],
            **dict(metadata or {}),
            "columns": column_descriptions(self.joint_names, self.truth_names),
        }
        # "x" refuses to overwrite an existing take of the same id.
        try:
            header = open(self.csv_path, "x", encoding="utf-8", newline="")  # noqa: SIM115
        except FileExistsError:
            raise
        except OSError as exc:
            raise StorageError(f"cannot record: {describe_write_error(exc, directory)}") from exc
        try:
            with header:
                header.write(",".join(self.columns) + "\n")
            write_json_atomic(self.json_path, self.metadata)
            self._process, self._connection = start_writer(
                self.csv_path, joint_names=self.joint_names, truth_names=self.truth_names,
                body=body, opener=opener)
        except BaseException as exc:  # nothing is left behind: no empty CSV, no JSON
            for path in (self.csv_path, self.json_path):
                with contextlib.suppress(OSError):
                    path.unlink()
            if isinstance(exc, OSError):
                raise StorageError(
                    f"cannot record: {describe_write_error(exc, directory)}") from exc
            raise
        self._thread = threading.Thread(
            target=self._write_loop, name=f"recorder-{recording_id}", daemon=True
        )
        self._thread.start()

    # -- producer side (pipeline thread) --------------------------------------------

    def append(self, row: RecordingRow) -> bool:
        """Queue one row; False when the take is already closed (the row is not written)."""
        with self._lock:
            if self._closed:
                return False
            if self._queued < self._max_queued_rows:
                self._queue.put(row)
                self._queued += 1
                self.appended += 1
                return True
            # the disk has not kept up for minutes: stop the take rather than the memory
            self.failure = (f"the disk cannot keep up ({self._queued} rows waiting to be "
                            f"written, {format_mb(free_bytes(self.csv_path.parent))} free)")
            self._closed = True
            self._queue.put(_STOP)
            return False

    def update_metadata(self, update: Callable[[dict[str, Any]], None]) -> bool:
        """Change the JSON with ``update(metadata)`` (which must replace, not mutate, the
        values it changes: the writer reads them); the JSON is rewritten atomically by the
        writer thread after the rows appended before. False when the take is closed."""
        with self._lock:
            if self._closed:
                return False
            update(self.metadata)
            self._queue.put(_METADATA)
            return True

    @property
    def rows(self) -> int:
        """Rows written so far (flushed or about to be)."""
        return self._rows

    @property
    def rows_per_node(self) -> dict[str, int]:
        return dict(self._rows_per_node)

    @property
    def elapsed_s(self) -> float:
        return self._last_t

    @property
    def closed(self) -> bool:
        return self._closed

    def close(self, *, status: str = "complete") -> dict[str, Any]:
        """Stop accepting rows, write the queued ones, close the CSV, update the JSON."""
        with self._lock:
            already = self._closed
            self._closed = True
            if not already:
                self._queue.put(_STOP)
        self._thread.join()
        self._wait_process()
        if self.failure is not None:  # the writer finished the take as failed
            return dict(self.metadata)
        if not already:
            self.metadata.update(
                status=status if self._error is None else "interrupted",
                stopped=datetime.now(UTC).isoformat(),
                duration_s=round(self._last_t, 6),
                rows=self._rows,
                rows_per_node=dict(self._rows_per_node),
            )
            if self._error is not None:
                self.metadata["error"] = str(self._error)
            write_json_atomic(self.json_path, self.metadata)
        return dict(self.metadata)

    # -- writer thread --------------------------------------------------------------

    def _write_loop(self) -> None:
        name_os_thread()
        stop = False
        next_write = 0.0
        try:
            while not stop:
                batch = [self._queue.get()]
                # gather the rows of up to flush_interval_s into one batch
                wait = next_write - time.monotonic()
                if wait > 0.0 and batch[0] is not _STOP:
                    time.sleep(wait)
                while len(batch) < self._batch_rows:
                    try:
                        batch.append(self._queue.get_nowait())
                    except queue.Empty:
                        break
                if batch[-1] is _STOP:
                    batch.pop()
                    stop = True
                changed = any(item is _METADATA for item in batch)
                if changed:
                    batch = [item for item in batch if item is not _METADATA]
                with self._lock:
                    self._queued -= len(batch)
                packed: list[PackedRow] = []
                for start in range(0, len(batch), YIELD_EVERY_ROWS):
                    chunk = batch[start:start + YIELD_EVERY_ROWS]
                    if self._fill_rows is not None:
                        try:
                            self._fill_rows(chunk)
                        except Exception:  # derived columns lost, never the rows
                            log.exception("recording %s: cannot derive joint/truth columns",
                                          self.id)
                    packed += [self._pack(row) for row in chunk]
                    # let the pipeline have the GIL now rather than at the next forced
                    # switch
                    time.sleep(0)
                if packed:
                    self._send(marshal.dumps(packed))
                    self._count(packed)
                if changed:
                    self._write_metadata()
                next_write = time.monotonic() + self._flush_interval_s
            self._send(b"")  # the writer process closes the file and ends
        except BaseException as exc:  # keep the file readable; the take stops itself
            log.exception("recording %s: writer failed", self.id)
            self._error = exc
            with self._lock:
                self._closed = True
                self.failure = (describe_write_error(exc, self.csv_path.parent)
                                if isinstance(exc, OSError) else str(exc)
                                if isinstance(exc, WriterStopped) else
                                f"the writer failed: {exc!r}")
        finally:
            self._connection.close()
        if self.failure is not None:
            self._wait_process()  # it closed the file when it answered
            self._finish_failed()

    def _wait_process(self, timeout_s: float = CLOSE_TIMEOUT_S) -> None:
        """Wait for the writer process to end (it ends once its socket closes)."""
        with contextlib.suppress(subprocess.TimeoutExpired):
            self._process.wait(timeout_s)

    def _send(self, message: bytes) -> None:
        """Send one message to the writer process and wait for its answer (the GIL is
        free meanwhile); OSError with the writer's error when a write failed."""
        with contextlib.suppress(OSError):  # it ended: its last answer, if any, says why
            self._connection.send_bytes(message)
        try:
            while not self._connection.poll(1.0):
                if self._process.poll() is not None:
                    break  # ended: what it sent before, or the end of the socket
            answer = marshal.loads(self._connection.recv_bytes())
        except (EOFError, OSError) as exc:
            self._wait_process(1.0)
            raise WriterStopped(
                f"the writer process stopped (exit code {self._process.returncode})") from exc
        if answer[0] != "ok":
            _, error_number, message_text = answer
            if error_number is None:
                raise WriterStopped(message_text)
            raise OSError(error_number, message_text, str(self.csv_path))

    def _pack(self, row: RecordingRow) -> PackedRow:
        """The row as plain values for the writer process (writer thread)."""
        gyr, acc, mag = row.gyr, row.acc, row.mag
        q, p = row.q_earth_sensor, row.q_person_segment
        return (
            row.host_time - self.start_host_time, row.node, row.segment, row.seq,
            row.node_time_us,
            None if gyr is None else gyr.tolist(), None if acc is None else acc.tolist(),
            None if mag is None else mag.tolist(),
            None if q is None else q.tolist(), None if p is None else p.tolist(),
            row.joints, self._changed_segments(row.q_person_segments), row.truth,
        )

    def _changed_segments(self, q_person_segments: Mapping[str, np.ndarray] | None
                          ) -> dict[str, list[float] | None] | None:
        """The segment orientations that changed since the row before, by identity (the
        pipeline gives a changed segment a new array), None where one was dropped; None
        when no body calibration is in force (writer thread)."""
        sent = self._sent_segments
        if not q_person_segments or self._body is None:
            self._sent_segments = {}
            return None
        if q_person_segments is sent:  # the same mapping as the row before: no change
            return {}
        changed: dict[str, list[float] | None] = {
            name: q.tolist() for name, q in q_person_segments.items() if sent.get(name) is not q}
        for name in sent:
            if name not in q_person_segments:
                changed[name] = None
        self._sent_segments = q_person_segments
        return changed

    def _count(self, packed: list[PackedRow]) -> None:
        """Count the rows the writer process has written (writer thread)."""
        per_node = self._rows_per_node
        last_t = self._last_t
        for row in packed:
            node = row[1]
            per_node[node] = per_node.get(node, 0) + 1
            if row[0] > last_t:
                last_t = row[0]
        self._last_t = last_t
        self._rows += len(packed)

    def _write_metadata(self) -> None:
        """The JSON as it is now, atomically (writer thread): the rows it refers to are
        written first. A failed write is logged; the next one (or the stop) retries."""
        with self._lock:
            # a shallow copy: update_metadata replaces the values it changes
            snapshot = dict(self.metadata, rows=self._rows,
                            rows_per_node=dict(self._rows_per_node),
                            duration_s=round(self._last_t, 6))
        try:
            write_json_atomic(self.json_path, snapshot)
        except OSError as exc:
            log.warning("recording %s: cannot update its JSON (%s)", self.id, exc)

    def _finish_failed(self) -> None:
        """The take stopped itself: keep the rows up to the last complete one, mark the
        JSON ``failed`` with the reason (kept in memory when even that cannot be written),
        and tell the store."""
        rows, per_node, duration = trim_and_count(self.csv_path)
        self.metadata.update(
            status="failed", error=self.failure, stopped=datetime.now(UTC).isoformat(),
            duration_s=round(duration, 6), rows=rows, rows_per_node=per_node,
        )
        self._rows, self._rows_per_node = rows, dict(per_node)
        log.error("recording %s stopped itself: %s (%d rows kept)", self.id, self.failure, rows)
        try:
            write_json_atomic(self.json_path, self.metadata)
            self.metadata_saved = True
        except OSError as exc:
            self.metadata_saved = False
            log.error("recording %s: its JSON cannot be updated either (%s): kept in memory",
                      self.id, exc)
        if self._on_failure is not None:
            self._on_failure(self)
