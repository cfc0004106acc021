"""The recording's files: ids, the CSV's columns (with their units and frames, written
into the JSON) and the formatting of their fields.

Ids look like ``20261213-173000-ab12`` (UTC start time and 4 random hex digits); any id
that comes from outside is checked against :data:`RECORDING_ID_PATTERN` before a path is
built. Columns, in this order (docs/design.md "Recording CSV")::

    t, node, segment, seq, node_time_us,
    gyr_x, gyr_y, gyr_z, acc_x, acc_y, acc_z, mag_x, mag_y, mag_z,
    qw, qx, qy, qz, pw, px, py, pz,
    <one column per joint angle>, [truth_* columns in simulation]
"""

from __future__ import annotations

import csv
import logging
import os
import re
import secrets
from collections.abc import Iterable, Mapping, Sequence
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from ahrs_mocap.server.domain_errors import InvalidRequestError

log = logging.getLogger(__name__)

#: Recording ids: ``YYYYMMDD-HHMMSS-xxxx`` (UTC start, 4 lowercase hex digits).
RECORDING_ID_PATTERN = r"^[0-9]{8}-[0-9]{6}-[0-9a-f]{4}$"
RECORDING_ID_RE = re.compile(RECORDING_ID_PATTERN)

RAW_COLUMNS: tuple[str, ...] = (
    "gyr_x", "gyr_y", "gyr_z", "acc_x", "acc_y", "acc_z", "mag_x", "mag_y", "mag_z",
)
NODE_QUATERNION_COLUMNS: tuple[str, ...] = ("qw", "qx", "qy", "qz")
SEGMENT_QUATERNION_COLUMNS: tuple[str, ...] = ("pw", "px", "py", "pz")
LEAD_COLUMNS: tuple[str, ...] = ("t", "node", "segment", "seq", "node_time_us")


class InvalidRecordingId(InvalidRequestError):
    """An id that does not match :data:`RECORDING_ID_PATTERN` (never used as a path)."""



def validate_recording_id(recording_id: str) -> str:
    """Return ``recording_id`` if it is a well-formed id, else raise InvalidRecordingId."""
    if not isinstance(recording_id, str) or not RECORDING_ID_RE.fullmatch(recording_id):
        raise InvalidRecordingId(
            f"invalid recording id {recording_id!r}: expected YYYYMMDD-HHMMSS-xxxx"
        )
    return recording_id


def new_recording_id(now: datetime | None = None) -> str:
    """A fresh id from the UTC time ``now`` and 16 random bits."""
    now = now or datetime.now(UTC)
    return f"{now:%Y%m%d-%H%M%S}-{secrets.token_hex(2)}"



def recording_columns(
    joint_names: Sequence[str], truth_names: Sequence[str] = ()
) -> list[str]:
    """The CSV header: fixed columns, one per joint angle, then ``truth_<name>``."""
    return [
        *LEAD_COLUMNS, *RAW_COLUMNS, *NODE_QUATERNION_COLUMNS, *SEGMENT_QUATERNION_COLUMNS,
        *joint_names, *(f"truth_{n}" for n in truth_names),
    ]


def column_descriptions(
    joint_names: Sequence[str], truth_names: Sequence[str] = ()
) -> list[dict[str, Any]]:
    """Name, unit, frame and meaning of every CSV column (written into the JSON)."""
    cols: list[dict[str, Any]] = [
        _col("t", "s", None, "host time since the take started: when the sample was taken "
             "(the node clock mapped onto the host's monotonic clock; the read time for "
             "nodes without a clock)"),
        _col("node", None, None, "node name (--node NAME)"),
        _col("segment", None, None, "segment the node is worn on; empty for a spare node"),
        _col("seq", None, None, "the node's frame counter; empty if the protocol has none"),
        _col("node_time_us", "us", None, "node clock, unwrapped; empty if not sent"),
    ]
    for axis in "xyz":
        cols.append(_col(f"gyr_{axis}", "rad/s", "sensor", "gyroscope as received"))
    for axis in "xyz":
        cols.append(_col(f"acc_{axis}", "m/s^2", "sensor", "accelerometer as received"))
    for axis in "xyz":
        cols.append(_col(
            f"mag_{axis}", "uT", "sensor",
            "magnetometer as received (before host calibration; calibrated on board when "
            "the node says so, see nodes[].mag_calibrated_on_board)",
        ))
    for c in NODE_QUATERNION_COLUMNS:
        cols.append(_col(
            c, None, "earth NWU",
            "q_earth_sensor (rotates sensor vectors into NWU), w first, sign-continuous",
        ))
    for c in SEGMENT_QUATERNION_COLUMNS:
        cols.append(_col(
            c, None, "person",
            "q_person_segment of this row's segment after the update, w first, "
            "sign-continuous; empty for spare nodes",
        ))
    for j in joint_names:
        cols.append(_col(j, "deg", "ISB", "joint angle after this row's update"))
    for t in truth_names:
        unit = "deg" if t in joint_names else None
        frame = {"q": "earth NWU", "p": "person"}.get(t[:1]) if unit is None else "ISB"
        cols.append(_col(f"truth_{t}", unit, frame, "simulator ground truth"))
    return cols


def _col(name: str, unit: str | None, frame: str | None, description: str) -> dict[str, Any]:
    return {"name": name, "unit": unit, "frame": frame, "description": description}


_TEMPLATES: dict[int, str] = {}


def _template(n: int) -> str:
    """``"%.7g,%.7g,..."`` for ``n`` values: one formatting call per group of fields."""
    template = _TEMPLATES.get(n)
    if template is None:
        template = _TEMPLATES[n] = ",".join(["%.7g"] * n)
    return template


def format_floats(values: Sequence[float] | None, n: int) -> str:
    """``n`` comma-separated fields (7 significant digits), empty for None."""
    if values is None:
        return "," * (n - 1)
    return _template(n) % tuple(values)


def format_vector(v: np.ndarray | None, n: int) -> str:
    """``n`` comma-separated fields of a vector (7 significant digits), empty for None."""
    return format_floats(None if v is None else v.tolist(), n)


_RAW_TEMPLATE = _template(9)


def format_raw(gyr: np.ndarray | None, acc: np.ndarray | None, mag: np.ndarray | None) -> str:
    """The nine gyr/acc/mag fields: one formatting call when all three are there."""
    if gyr is not None and acc is not None and mag is not None:
        return _RAW_TEMPLATE % (*gyr.tolist(), *acc.tolist(), *mag.tolist())
    return ",".join((format_vector(gyr, 3), format_vector(acc, 3), format_vector(mag, 3)))


_UNSET = object()


class NamedColumns:
    """The fields of named values (7 significant digits, empty where a value is missing),
    formatted again only where the value object changed since the last row: after one
    node's sample only the joints of its segment change (the tracker keeps the other
    values' objects), and in simulation the rows of one instant share their truth."""

    def __init__(self, names: Sequence[str]) -> None:
        self.names = tuple(names)
        self._last: list[object] = [_UNSET] * len(self.names)
        self._text: list[str] = [""] * len(self.names)

    def format(self, values: Mapping[str, float]) -> str:
        get, last, text = values.get, self._last, self._text
        for i, name in enumerate(self.names):
            value = get(name)
            if value is not last[i]:  # the last value is held: its id cannot be reused
                last[i] = value
                text[i] = "" if value is None else format(value, ".7g")
        return ",".join(text)


class SignContinuity:
    """Per-key sign continuity of quaternions: flip q when it points away from the last."""

    def __init__(self) -> None:
        self._last: dict[str, tuple[float, float, float, float]] = {}

    def floats(self, key: str, q: Sequence[float]) -> tuple[float, float, float, float]:
        """``q`` (4 floats) or ``-q``, whichever is nearer the last one of ``key``."""
        w, x, y, z = q
        last = self._last.get(key)
        if last is not None and last[0] * w + last[1] * x + last[2] * y + last[3] * z < 0.0:
            w, x, y, z = -w, -x, -y, -z
        q = self._last[key] = (w, x, y, z)
        return q

    def __call__(self, key: str, q: np.ndarray | None) -> np.ndarray | None:
        if q is None:
            return None
        return np.array(self.floats(key, q.tolist()))



QUATERNION_TEMPLATE = _template(4)


def iter_csv_rows(path: str | os.PathLike[str]) -> Iterable[dict[str, str]]:
    """Rows of a recording CSV as dicts (for scripts and tests)."""
    with open(path, encoding="utf-8", newline="") as f:
        yield from csv.DictReader(f)


def trim_and_count(csv_path: Path) -> tuple[int, dict[str, int], float]:
    """Cut an incomplete last line off ``csv_path`` (left as it is where the file cannot
    be written: a read-only disk); return (rows, rows per node, last t). Reads the file
    line by line, so an hour-long take is not held in memory."""
    if not csv_path.is_file():
        return 0, {}, 0.0
    rows = 0
    per_node: dict[str, int] = {}
    last_t = 0.0
    complete_end = 0
    with open(csv_path, "rb") as f:
        header_line = f.readline()
        if not header_line.endswith(b"\n"):
            return 0, {}, 0.0
        complete_end = f.tell()
        header = next(csv.reader([header_line.decode("utf-8", errors="replace")]))
        i_t, i_node = header.index("t"), header.index("node")
        for line in f:
            if not line.endswith(b"\n"):
                break  # the partial last line
            complete_end += len(line)
            fields = line.decode("utf-8", errors="replace").rstrip("\r\n").split(",")
            if len(fields) != len(header):
                continue
            rows += 1
            per_node[fields[i_node]] = per_node.get(fields[i_node], 0) + 1
            try:
                last_t = max(last_t, float(fields[i_t]))
            except ValueError:
                pass
        size = f.seek(0, os.SEEK_END)
    if complete_end < size:
        try:
            os.truncate(csv_path, complete_end)
        except OSError as exc:
            log.warning("%s: cannot trim its partial last line (%s)", csv_path, exc)
    return rows, per_node, last_t
