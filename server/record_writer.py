"""The writer process of a take: turns packed rows into CSV lines and writes them, so the
formatting of thousands of rows a second never holds the server's GIL.

The server's :class:`server.recorder.Recorder` packs each batch of rows into plain
tuples (:data:`PackedRow`: floats, ints, strings, None) and sends it with
:func:`marshal.dumps` over a socket pair (framed by ``multiprocessing``'s
``Connection``); this process
completes and formats them (:class:`PackedRowFormat`: the joint angles from the
segment orientations, sign-continuous quaternions), writes them, flushes them to the operating
system and answers ``("ok",)``, or ``("error", errno, strerror)`` after a failed write
(the file is closed and the process ends: the server stops the take with its rows kept).
An empty message closes the file. End of file on the socket (the server died) closes
the file too: every batch sent was written and flushed before its answer.
"""

from __future__ import annotations

import contextlib
import marshal
import pickle
import socket
import subprocess
import sys
from collections.abc import Callable, Mapping, Sequence
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Protocol

from ahrs_mocap.fusion.body import BodyModel
from ahrs_mocap.fusion.pose_plan import JointAngleTracker
from ahrs_mocap.server.recording_format import NamedColumns, SignContinuity, format_floats

#: One row for the writer: (t s since the take's start, node, segment, seq, node_time_us,
#: gyr, acc, mag (3 floats or None each), q_earth_sensor, q_person_segment (4 floats or
#: None each), {joint: degrees} as given with the row, {segment: q_person (4 floats) or
#: None where it was dropped} of the calibrated segments whose orientation changed since
#: the row before (None: no body calibration in force; the joints given are written), and
#: {truth name: value}; a name is missing where there is no value).
PackedRow = tuple[float, str, str, int | None, int | None,
                  list[float] | None, list[float] | None, list[float] | None,
                  list[float] | None, list[float] | None,
                  Mapping[str, float], Mapping[str, list[float] | None] | None,
                  Mapping[str, float]]


class CsvFile(Protocol):
    """What the writer needs of the CSV it appends to."""

    def write(self, text: str, /) -> int: ...
    def flush(self) -> None: ...
    def close(self) -> None: ...


#: Opens the take's CSV (already holding its header) for appending, in the writer
#: process; it must be picklable (a module-level function or a ``functools.partial``).
CsvOpener = Callable[[Path], CsvFile]


def open_for_append(path: Path) -> CsvFile:
    """The default :data:`CsvOpener`: the file itself, UTF-8, no newline translation."""
    return open(path, "a", encoding="utf-8", newline="")  # noqa: SIM115


class PackedRowFormat:
    """The CSV line of each packed row, in the order rows are written: the joint angles
    from the segment orientations when the take has a body, quaternions made
    sign-continuous per node (``q`` and ``-q`` are one rotation; a plotted take should not
    jump between them), the truth's quaternions likewise, named values formatted again
    only where their value object changed (the joint tracker keeps the unchanged ones)."""

    def __init__(self, joint_names: Sequence[str], truth_names: Sequence[str], *,
                 body: BodyModel | None = None) -> None:
        self._joints = NamedColumns(joint_names) if joint_names else None
        self._truth = NamedColumns(truth_names) if truth_names else None
        #: the joint angles after each row from its segments' orientations
        self._tracker = None if body is None else JointAngleTracker(body)
        #: {segment: q_person} in force after the row before (new list objects where
        #: they changed: the tracker recomputes only their joints)
        self._q_person_segments: dict[str, list[float]] = {}
        #: (key prefix, names of w, x, y, z) of the truth's quaternions
        self._truth_quaternions = [
            (prefix, keys)
            for prefix, keys in (("tq", ("qw", "qx", "qy", "qz")), ("tp", ("pw", "px", "py", "pz")))
            if all(k in truth_names for k in keys)
        ]
        self._sign = SignContinuity()

    def _joint_angles(self, given: Mapping[str, float],
                      changed: Mapping[str, list[float] | None] | None) -> Mapping[str, float]:
        if self._tracker is None:
            return given
        if changed is None:
            self._tracker.reset()
            self._q_person_segments.clear()
            return given
        segments = self._q_person_segments
        for name, q_person in changed.items():
            if q_person is None:
                segments.pop(name, None)
            else:
                segments[name] = q_person
        return self._tracker.update(segments)

    def line(self, row: PackedRow) -> str:
        """The CSV line (with its newline) of one packed row."""
        t, node, segment, seq, node_time_us, gyr, acc, mag, q, p, joints, changed, truth = row
        sign = self._sign.floats
        fields = [
            format(t, ".6f"), node, segment,
            "" if seq is None else str(seq),
            "" if node_time_us is None else str(node_time_us),
            format_floats(gyr, 3), format_floats(acc, 3), format_floats(mag, 3),
            format_floats(None if q is None else sign("q" + node, q), 4),
            format_floats(None if p is None else sign("p" + node, p), 4),
        ]
        joints = self._joint_angles(joints, changed)
        if self._joints is not None:
            fields.append(self._joints.format(joints))
        if self._truth is not None:
            if truth and self._truth_quaternions:
                truth = dict(truth)
                for prefix, keys in self._truth_quaternions:
                    if keys[0] in truth:
                        (truth[keys[0]], truth[keys[1]], truth[keys[2]],
                         truth[keys[3]]) = sign(prefix + node, [truth[k] for k in keys])
            fields.append(self._truth.format(truth))
        return ",".join(fields) + "\n"


def write_take(connection: Connection, csv_path: Path, joint_names: Sequence[str],
               truth_names: Sequence[str], opener: CsvOpener, *,
               body: BodyModel | None = None) -> None:
    """The writer's loop (see the module's docstring)."""
    out: CsvFile | None = None
    try:
        out = opener(csv_path)
        row_format = PackedRowFormat(joint_names, truth_names, body=body)
        while True:
            try:
                data = connection.recv_bytes()
            except EOFError:  # the server is gone: what it sent is written
                break
            if not data:
                out.close()
                out = None
                connection.send_bytes(marshal.dumps(("ok",)))
                break
            rows: list[PackedRow] = marshal.loads(data)
            out.write("".join([row_format.line(row) for row in rows]))
            out.flush()
            connection.send_bytes(marshal.dumps(("ok",)))
    except OSError as exc:
        with contextlib.suppress(OSError):
            connection.send_bytes(marshal.dumps(("error", exc.errno, exc.strerror or str(exc))))
    except Exception as exc:  # noqa: BLE001 - the server reports it and stops the take
        with contextlib.suppress(OSError):
            connection.send_bytes(marshal.dumps(("error", None, f"the writer failed: {exc!r}")))
    finally:
        if out is not None:
            with contextlib.suppress(OSError):
                out.close()
        connection.close()


def start_writer(csv_path: Path, *, joint_names: Sequence[str], truth_names: Sequence[str],
                 body: BodyModel | None = None, opener: CsvOpener = open_for_append
                 ) -> tuple[subprocess.Popen[bytes], Connection]:
    """Start the writer process of one take; returns it and the server's end of its
    socket. The process is a fresh interpreter (``python -m`` this module: nothing of the
    server's threads or state is copied into it) in a session of its own (Ctrl-C in the
    server's terminal stops the server, which ends the take in order, not the writer
    under it); it learns its take, and the server's ``sys.path`` (for an ``opener`` of
    the server's), from the first two messages. ``body``: the joint angles are computed
    in the writer process from the rows' segment orientations."""
    ours, theirs = socket.socketpair()
    try:
        process = subprocess.Popen(
            [sys.executable, "-m", __name__, str(theirs.fileno())],
            pass_fds=[theirs.fileno()], start_new_session=True, stdin=subprocess.DEVNULL)
    except BaseException:
        ours.close()
        raise
    finally:
        theirs.close()
    connection = Connection(ours.detach())
    try:
        connection.send_bytes(pickle.dumps(
            (str(csv_path), list(joint_names), list(truth_names), list(sys.path))))
        connection.send_bytes(pickle.dumps((opener, body)))
    except BaseException:  # an opener that does not pickle: no writer left behind
        connection.close()
        process.kill()
        process.wait()
        raise
    return process, connection


def _main(fd: int) -> None:
    connection = Connection(fd)
    csv_path, joint_names, truth_names, sys_path = pickle.loads(connection.recv_bytes())
    sys.path[:] = sys_path
    try:
        opener, body = pickle.loads(connection.recv_bytes())
    except Exception as exc:  # noqa: BLE001 - said to the server, which stops the take
        connection.send_bytes(marshal.dumps(("error", None, f"cannot start: {exc!r}")))
        return
    write_take(connection, Path(csv_path), joint_names, truth_names, opener, body=body)


if __name__ == "__main__":
    _main(int(sys.argv[1]))
