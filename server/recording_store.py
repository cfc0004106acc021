"""The takes under ``<data_dir>/recordings``: start one (at most one runs), stop it, list,
read, delete, and recover the takes a crashed server left ``"running"`` (marked
``"interrupted"``, the CSV's partial last line trimmed).

Durability is the :class:`server.recorder.Recorder`'s; this store keeps the running take,
refuses a start below ``min_free_bytes`` of free space or on a read-only disk, and shows
takes whose JSON could not be written from memory.
"""

from __future__ import annotations

import json
import logging
import threading
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ahrs_mocap.fusion.body import BodyModel
from ahrs_mocap.server.atomic_files import write_json_atomic
from ahrs_mocap.server.domain_errors import ConflictError, NotFoundError
from ahrs_mocap.server.record_writer import CsvOpener, open_for_append
from ahrs_mocap.server.recorder import Recorder, RowFiller
from ahrs_mocap.server.recording_format import (
    RECORDING_ID_RE,
    new_recording_id,
    trim_and_count,
    validate_recording_id,
)
from ahrs_mocap.server.storage_space import (
    MB,
    StorageError,
    describe_write_error,
    format_mb,
    free_bytes,
    writable,
)

log = logging.getLogger(__name__)

#: Default floor of free space below which a take refuses to start, bytes.
DEFAULT_MIN_FREE_BYTES = 100 * MB


class RecordingNotFound(NotFoundError):
    """No recording with this id."""


class RecordingConflict(ConflictError):
    """The operation conflicts with the running recording (start a second, delete it)."""



@dataclass(frozen=True, slots=True)
class RecordingInfo:
    """What the recordings list shows of one take."""

    id: str
    status: str  # running, complete, interrupted, failed (stopped itself: see error)
    started: str | None
    duration_s: float
    rows: int
    nodes: list[str]
    size_bytes: int
    #: Why a failed take stopped itself (None otherwise).
    error: str | None = None
    #: The take this one was re-processed from (``mocap reprocess``), else None.
    reprocessed_from: str | None = None


class RecordingStore:
    """The takes under ``<data_dir>/recordings``; at most one running at a time.
    ``opener`` opens each take's CSV in its writer process
    (:data:`server.record_writer.CsvOpener`)."""

    def __init__(self, data_dir: str | Path, *,
                 min_free_bytes: int = DEFAULT_MIN_FREE_BYTES,
                 opener: CsvOpener = open_for_append) -> None:
        self.directory = Path(data_dir) / "recordings"
        self._opener = opener
        #: A take refuses to start with less free space than this, bytes.
        self.min_free_bytes = int(min_free_bytes)
        self._lock = threading.Lock()
        self._active: Recorder | None = None
        #: Takes being closed by stop(): no longer running, their JSON not yet final (their
        #: live metadata is shown until it is, never the 'running' JSON as 'interrupted').
        self._closing: dict[str, Recorder] = {}
        #: Metadata of takes whose JSON on disk could not be updated (failed on a full
        #: disk, recovered on a read-only one): what the API shows of them instead.
        self._unsaved: dict[str, dict[str, Any]] = {}
        self._last_failure: tuple[str, str] | None = None  # (id, reason)
        self._warnings: list[str] = []

    @property
    def warnings(self) -> list[str]:
        """What the status line should say about the recordings (a take that stopped
        itself, a data directory that cannot be written)."""
        return list(self._warnings)

    def free_bytes(self) -> int | None:
        """Free space where takes are written, bytes (None when unknown)."""
        return free_bytes(self.directory)

    def check_room(self) -> None:
        """StorageError unless a take can start: the directory writable and at least
        :attr:`min_free_bytes` free."""
        if not writable(self.directory):
            raise StorageError(f"cannot record: the data directory {self.directory.parent} "
                               "is read-only")
        free = self.free_bytes()
        if free is not None and free < self.min_free_bytes:
            raise StorageError(
                f"cannot record: only {format_mb(free)} free in {self.directory.parent}; a "
                f"take needs at least {format_mb(self.min_free_bytes)} (setting min_free_mb)")

    def _take_failed(self, recorder: Recorder) -> None:
        with self._lock:
            if self._active is recorder:
                self._active = None
            self._last_failure = (recorder.id, recorder.failure or "unknown")
            self._warnings = [f"recording stopped: {recorder.failure}"]
            if not recorder.metadata_saved:
                self._unsaved[recorder.id] = dict(recorder.metadata)

    # -- paths (ids validated first) ------------------------------------------------

    def csv_path(self, recording_id: str) -> Path:
        validate_recording_id(recording_id)
        path = self.directory / f"{recording_id}.csv"
        if not path.is_file():
            raise RecordingNotFound(f"no recording {recording_id!r}")
        return path

    def json_path(self, recording_id: str) -> Path:
        validate_recording_id(recording_id)
        path = self.directory / f"{recording_id}.json"
        if not path.is_file():
            raise RecordingNotFound(f"no recording {recording_id!r}")
        return path

    # -- running take ---------------------------------------------------------------

    @property
    def active(self) -> Recorder | None:
        return self._active

    def start(
        self,
        *,
        start_host_time: float,
        joint_names: Sequence[str],
        truth_names: Sequence[str] = (),
        metadata: Mapping[str, Any] | None = None,
        fill_rows: RowFiller | None = None,
        body: BodyModel | None = None,
    ) -> Recorder:
        """Open a new take; RecordingConflict while another one runs."""
        with self._lock:
            if self._active is not None:
                raise RecordingConflict(
                    f"recording {self._active.id} is running; stop it first"
                )
            self.check_room()
            for _ in range(20):
                recording_id = new_recording_id()
                if not (self.directory / f"{recording_id}.csv").exists():
                    break
            else:  # pragma: no cover - 20 collisions of 16 random bits in one second
                raise RecordingConflict("could not find a free recording id")
            self._active = Recorder(
                self.directory, recording_id, start_host_time=start_host_time,
                joint_names=joint_names, truth_names=truth_names, metadata=metadata,
                fill_rows=fill_rows, body=body, on_failure=self._take_failed,
                opener=self._opener,
            )
            self._warnings = []
            return self._active

    def stop(self, recording_id: str | None = None) -> dict[str, Any]:
        """Close the running take (``recording_id`` must name it when given)."""
        if recording_id is not None:
            validate_recording_id(recording_id)
        with self._lock:
            active = self._active
            if active is None or (recording_id is not None and active.id != recording_id):
                failed = self._last_failure
                if failed is not None and recording_id in (None, failed[0]) and active is None:
                    raise RecordingConflict(
                        f"recording {failed[0]} is not running: it stopped itself "
                        f"({failed[1]}); its rows up to then are kept")
                if recording_id is not None and (self.directory / f"{recording_id}.json").is_file():
                    raise RecordingConflict(f"recording {recording_id} is not running")
                raise RecordingNotFound(
                    f"no running recording {recording_id!r}" if recording_id
                    else "no recording is running"
                )
            self._active = None
            self._closing[active.id] = active
        try:
            return active.close()
        finally:
            with self._lock:
                self._closing.pop(active.id, None)

    # -- listing, metadata, deletion -----------------------------------------------

    def metadata(self, recording_id: str) -> dict[str, Any]:
        """The JSON of a take, with live figures for the running one."""
        path = self.json_path(recording_id)
        active = self._active
        if active is None or active.id != recording_id:
            active = self._closing.get(recording_id)
        if active is not None:
            meta = dict(active.metadata)
            meta.update(
                duration_s=round(active.elapsed_s, 6), rows=active.rows,
                rows_per_node=active.rows_per_node,
            )
            return meta
        if recording_id in self._unsaved:
            return dict(self._unsaved[recording_id])
        meta = _read_json(path) or {"id": recording_id, "status": "interrupted"}
        if meta.get("status") == "running":
            meta["status"] = "interrupted"
        return meta

    def info(self, recording_id: str) -> RecordingInfo:
        """The list entry of one take (RecordingNotFound, InvalidRecordingId)."""
        meta = self.metadata(recording_id)
        try:
            size = (self.directory / f"{recording_id}.csv").stat().st_size
        except FileNotFoundError:
            size = 0
        return RecordingInfo(
            id=recording_id,
            status=str(meta.get("status", "interrupted")),
            started=meta.get("started"),
            duration_s=float(meta.get("duration_s") or 0.0),
            rows=int(meta.get("rows") or 0),
            nodes=[n.get("name", "") for n in meta.get("nodes", []) if isinstance(n, dict)],
            size_bytes=size,
            error=meta.get("error") if meta.get("status") == "failed" else None,
            reprocessed_from=meta.get("reprocessed_from"),
        )

    def list(self) -> list[RecordingInfo]:
        """Every take, newest first."""
        out: list[RecordingInfo] = []
        if not self.directory.is_dir():
            return out
        for json_path in self.directory.glob("*.json"):
            if not RECORDING_ID_RE.fullmatch(json_path.stem):
                continue
            try:
                out.append(self.info(json_path.stem))
            except RecordingNotFound:  # deleted meanwhile
                continue
        out.sort(key=lambda r: r.id, reverse=True)
        return out

    def delete(self, recording_id: str) -> None:
        validate_recording_id(recording_id)
        with self._lock:
            if (self._active is not None and self._active.id == recording_id) or (
                    recording_id in self._closing):
                raise RecordingConflict(
                    f"recording {recording_id} is running; stop it before deleting"
                )
            # .index.npz: the replay's index of the CSV (server.replay.take_index)
            paths = [self.directory / f"{recording_id}{ext}"
                     for ext in (".csv", ".json", ".index.npz")]
            if not any(p.exists() for p in paths):
                raise RecordingNotFound(f"no recording {recording_id!r}")
            for p in paths:
                try:
                    p.unlink()
                except FileNotFoundError:
                    pass

    # -- crash recovery -------------------------------------------------------------

    def recover(self) -> list[str]:
        """Mark takes left ``running`` (or ``processing``) by a dead server as
        ``interrupted``: trim a partial last line, count rows (per node) and duration from
        the CSV, rewrite the JSON.
        Returns the ids recovered. Call before starting a new take."""
        recovered: list[str] = []
        if not self.directory.is_dir():
            return recovered
        for json_path in sorted(self.directory.glob("*.json")):
            recording_id = json_path.stem
            if not RECORDING_ID_RE.fullmatch(recording_id):
                continue
            if (self._active is not None and self._active.id == recording_id) or (
                    recording_id in self._closing):
                continue
            meta = _read_json(json_path)
            # "processing": a re-processed take (server.reprocess) the server died writing
            if not isinstance(meta, dict) or meta.get("status") not in ("running", "processing"):
                continue
            csv_path = self.directory / f"{recording_id}.csv"
            rows, per_node, duration = trim_and_count(csv_path)
            meta.update(
                status="interrupted", rows=rows, rows_per_node=per_node,
                duration_s=round(duration, 6), stopped=None,
            )
            try:
                write_json_atomic(json_path, meta)
            except OSError as exc:  # a full or read-only disk: serve it from memory
                self._unsaved[recording_id] = meta
                reason = describe_write_error(exc, self.directory)
                log.warning("take %s: cannot mark it interrupted on disk (%s)", recording_id,
                            reason)
                self._warnings = [f"recordings cannot be updated: {reason}"]
            recovered.append(recording_id)
        return recovered


def _read_json(path: Path) -> dict[str, Any] | None:
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        return None
    except (OSError, ValueError) as exc:
        log.warning("unreadable recording metadata %s: %s", path, exc)
        return None
    return data if isinstance(data, dict) else None
