"""The writer process of a take: turns packed rows into CSV lines and writes them, so the
formatting of thousands of rows a second never holds the server's GIL.

The server's :class:`server.recorder.Recorder` packs each batch of rows into plain
tuples (:data:`PackedRow`: floats, ints, strings, None) and sends it with
:func:`marshal.dumps` over a socket pair (framed by ``multiprocessing``'s
``Connection``); this process
formats them (:class:`PackedRowFormat`), writes them, flushes them to the operating
system and answers ``("ok",)``, or ``("error", errno, strerror)`` after a failed write
(the file is closed and the process ends: the server stops the take with its rows kept).
An empty message closes the file. End of file on the pipe (the server died) closes the
file too: every batch sent was written and flushed before its answer.
"""

from __future__ import annotations

import contextlib
import marshal
import pickle
import socket
import subprocess
import sys
from collections.abc import Callable, Sequence
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Protocol

#: One row for the writer: (t s since the take's start, node, segment, seq, node_time_us,
#: gyr, acc, mag (3 floats or None each), q_earth_sensor, q_person_segment (4 floats or
#: None each), joint values in the take's joint order (degrees, None where missing) or
#: None, truth values in the take's truth order or None).
PackedRow = tuple[float, str, str, int | None, int | None,
                  list[float] | None, list[float] | None, list[float] | None,
                  list[float] | None, list[float] | None,
                  list[float | None] | None, list[float | None] | None]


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


_G7 = "%.7g"


_TEMPLATES = {n: ",".join([_G7] * n) for n in (3, 4)}


def _fields(values: Sequence[float] | None, n: int) -> str:
    """``n`` comma-separated fields (7 significant digits), empty for None."""
    if values is None:
        return "," * (n - 1)
    return _TEMPLATES[n] % tuple(values)


class PackedRowFormat:
    """The CSV line of each packed row, in the order rows are written: quaternions made
    sign-continuous per node (``q`` and ``-q`` are one rotation; a plotted take should not
    jump between them), the truth's quaternions likewise, named values formatted again
    only where they changed since the row before."""

    def __init__(self, joint_names: Sequence[str], truth_names: Sequence[str]) -> None:
        self._n_joints = len(joint_names)
        self._n_truth = len(truth_names)
        truth_index = {name: i for i, name in enumerate(truth_names)}
        #: (key prefix, indices of w, x, y, z) of the truth's quaternions
        self._truth_quaternions = [
            (prefix, tuple(truth_index[k] for k in keys))
            for prefix, keys in (("tq", ("qw", "qx", "qy", "qz")), ("tp", ("pw", "px", "py", "pz")))
            if all(k in truth_index for k in keys)
        ]
        self._last_sign: dict[str, tuple[float, float, float, float]] = {}
        self._joint_cache: tuple[list[float | None], list[str]] = (
            [None] * self._n_joints, [""] * self._n_joints)
        self._truth_cache: tuple[list[float | None], list[str]] = (
            [None] * self._n_truth, [""] * self._n_truth)

    def _continuous(self, key: str, q: Sequence[float]) -> tuple[float, float, float, float]:
        """``q`` or ``-q``, whichever is nearer the last one of ``key``."""
        w, x, y, z = q
        last = self._last_sign.get(key)
        if last is not None and last[0] * w + last[1] * x + last[2] * y + last[3] * z < 0.0:
            w, x, y, z = -w, -x, -y, -z
        q = self._last_sign[key] = (w, x, y, z)
        return q

    @staticmethod
    def _named(values: Sequence[float | None] | None,
               cache: tuple[list[float | None], list[str]]) -> str:
        last, text = cache
        if values is None:
            values = [None] * len(last)
        for i, value in enumerate(values):
            if value != last[i] or (value is None) != (last[i] is None):
                last[i] = value
                text[i] = "" if value is None else format(value, ".7g")
        return ",".join(text)

    def line(self, row: PackedRow) -> str:
        """The CSV line (with its newline) of one packed row."""
        t, node, segment, seq, node_time_us, gyr, acc, mag, q, p, joints, truth = row
        fields = [
            format(t, ".6f"), node, segment,
            "" if seq is None else str(seq),
            "" if node_time_us is None else str(node_time_us),
            _fields(gyr, 3), _fields(acc, 3), _fields(mag, 3),
            _fields(None if q is None else self._continuous("q" + node, q), 4),
            _fields(None if p is None else self._continuous("p" + node, p), 4),
        ]
        if self._n_joints:
            fields.append(self._named(joints, self._joint_cache))
        if self._n_truth:
            if truth is not None and self._truth_quaternions:
                truth = list(truth)
                for prefix, indices in self._truth_quaternions:
                    values = [truth[i] for i in indices]
                    if values[0] is not None and None not in values:
                        for i, v in zip(indices, self._continuous(prefix + node, values),
                                        strict=True):
                            truth[i] = v
            fields.append(self._named(truth, self._truth_cache))
        return ",".join(fields) + "\n"


def write_take(connection: Connection, csv_path: Path, joint_names: Sequence[str],
               truth_names: Sequence[str], opener: CsvOpener) -> None:
    """The writer's loop (see the module's docstring)."""
    out: CsvFile | None = None
    try:
        out = opener(csv_path)
        row_format = PackedRowFormat(joint_names, truth_names)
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
                 opener: CsvOpener = open_for_append) -> tuple[subprocess.Popen[bytes], Connection]:
    """Start the writer process of one take; returns it and the server's end of its
    socket. The process is a fresh interpreter (``python -m`` this module: nothing of the
    server's threads or state is copied into it) in a session of its own (Ctrl-C in the
    server's terminal stops the server, which ends the take in order, not the writer
    under it); it learns its take, and the server's ``sys.path`` (for an ``opener`` of
    the server's), from the first two messages."""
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
    connection.send_bytes(pickle.dumps(
        (str(csv_path), list(joint_names), list(truth_names), list(sys.path))))
    connection.send_bytes(pickle.dumps(opener))
    return process, connection


def _main(fd: int) -> None:
    connection = Connection(fd)
    csv_path, joint_names, truth_names, sys_path = pickle.loads(connection.recv_bytes())
    sys.path[:] = sys_path
    try:
        opener = pickle.loads(connection.recv_bytes())
    except Exception as exc:  # noqa: BLE001 - said to the server, which stops the take
        connection.send_bytes(marshal.dumps(("error", None, f"cannot open the CSV: {exc!r}")))
        return
    write_take(connection, Path(csv_path), joint_names, truth_names, opener)


if __name__ == "__main__":
    _main(int(sys.argv[1]))
