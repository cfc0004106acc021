"""Recorder and recording store: CSV columns, every row, sign continuity, metadata,
conflicts, id validation and crash recovery."""

from __future__ import annotations

import csv
import json
import threading
from pathlib import Path

import numpy as np
import pytest
from polling import wait_for

from ahrs_mocap.fusion.pose_plan import JointAngleTracker
from ahrs_mocap.server.calibration_store import CalibrationStore, identity_file_stem
from ahrs_mocap.server.recorder import RecordingRow
from ahrs_mocap.server.recording_format import (
    InvalidRecordingId,
    recording_columns,
    validate_recording_id,
)
from ahrs_mocap.server.recording_store import RecordingConflict, RecordingNotFound, RecordingStore
from ahrs_mocap.server.runtime import load_body

JOINTS = ["right_elbow_flexion", "right_knee_flexion"]


def row(i: int, node: str = "right_forearm", *, q_sign: float = 1.0) -> RecordingRow:
    return RecordingRow(
        host_time=100.0 + 0.01 * i, node=node, segment=node, seq=i, node_time_us=10_000 * i,
        gyr=np.array([0.1, 0.2, 0.3]), acc=np.array([0.0, 0.0, 9.81]),
        mag=None if i % 2 else np.array([20.0, 0.0, -40.0]),
        q_earth_sensor=q_sign * np.array([1.0, 0.0, 0.0, 0.0]),
        q_person_segment=np.array([0.0, 1.0, 0.0, 0.0]) * q_sign,
        joints={"right_elbow_flexion": 12.5},
    )


def test_columns_are_the_contract() -> None:
    cols = recording_columns(JOINTS, ["right_elbow_flexion"])
    assert cols[:5] == ["t", "node", "segment", "seq", "node_time_us"]
    assert cols[5:14] == ["gyr_x", "gyr_y", "gyr_z", "acc_x", "acc_y", "acc_z",
                          "mag_x", "mag_y", "mag_z"]
    assert cols[14:22] == ["qw", "qx", "qy", "qz", "pw", "px", "py", "pz"]
    assert cols[22:] == [*JOINTS, "truth_right_elbow_flexion"]


def test_take_writes_every_row_with_sign_continuity(tmp_path: Path) -> None:
    store = RecordingStore(tmp_path)
    rec = store.start(start_host_time=100.0, joint_names=JOINTS,
                      metadata={"nodes": [{"name": "right_forearm"}]})
    for i in range(1000):
        assert rec.append(row(i, q_sign=-1.0 if i % 3 == 0 else 1.0))
    with pytest.raises(RecordingConflict):
        store.start(start_host_time=0.0, joint_names=JOINTS)
    with pytest.raises(RecordingConflict):
        store.delete(rec.id)
    meta = store.stop(rec.id)
    assert not rec.append(row(1000))  # closed: refused, not written
    assert meta["status"] == "complete" and meta["rows"] == 1000
    with open(store.csv_path(rec.id), newline="") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 1000
    assert [int(r["seq"]) for r in rows] == list(range(1000))
    assert rows[1]["mag_x"] == "" and rows[0]["mag_x"] == "20"
    assert rows[0]["right_knee_flexion"] == "" and rows[0]["right_elbow_flexion"] == "12.5"
    qw = np.array([float(r["qw"]) for r in rows])
    px = np.array([float(r["px"]) for r in rows])
    assert np.all(qw == qw[0]) and np.all(px == px[0])  # flips removed
    assert float(rows[-1]["t"]) == pytest.approx(9.99)
    on_disk = json.loads(store.json_path(rec.id).read_text())
    assert on_disk["rows_per_node"] == {"right_forearm": 1000}
    assert {c["name"] for c in on_disk["columns"]} >= {"t", "qw", "pw", *JOINTS}
    [info] = store.list()
    assert info.id == rec.id and info.status == "complete" and info.nodes == ["right_forearm"]
    store.delete(rec.id)
    assert store.list() == []
    with pytest.raises(RecordingNotFound):
        store.delete(rec.id)


def test_joint_columns_follow_every_change_of_value_or_presence(tmp_path: Path) -> None:
    # the writer formats a value again only when its object changed: rows that share
    # value objects, change one, lose one or get an equal new float must all be right
    rng = np.random.default_rng(5)
    names = [f"j{k}" for k in range(6)]
    start = rng.normal(0, 50, 6)
    joints: dict[str, float] = {n: float(v) for n, v in zip(names, start, strict=True)}
    expected: list[dict[str, str]] = []
    store = RecordingStore(tmp_path)
    rec = store.start(start_host_time=100.0, joint_names=names)
    for i in range(300):
        joints = dict(joints)  # a new mapping per row; unchanged values keep their object
        kind = i % 5
        if kind == 1:
            joints[names[i % 6]] = float(rng.normal(0, 50))
        elif kind == 2:
            joints.pop(names[(i + 1) % 6], None)
        elif kind == 3:
            joints[names[(i + 1) % 6]] = float(rng.normal(0, 50))  # back, or new
        elif kind == 4:
            name = names[i % 6]
            if name in joints:
                joints[name] = float(str(joints[name]))  # equal value, another object
        r = row(i)
        r.joints = joints
        rec.append(r)
        expected.append({n: "" if n not in joints else format(joints[n], ".7g") for n in names})
    store.stop(rec.id)
    with open(store.csv_path(rec.id), newline="") as f:
        rows = list(csv.DictReader(f))
    assert [{n: r[n] for n in names} for r in rows] == expected


def test_joint_angles_from_segment_mappings_shared_changed_or_dropped(tmp_path: Path) -> None:
    # the take's writer computes the joint angles from each row's segment orientations:
    # the recorder sends only the segments whose array changed since the row before, and
    # nothing for a row that carries the very mapping of the row before (a spare node's
    # sample); a dropped segment is sent as dropped
    body = load_body("five_node", height_m=1.75)
    segments = list(body.segments)
    rng = np.random.default_rng(11)

    def turned() -> np.ndarray:
        q = rng.normal(size=4)
        return q / np.linalg.norm(q)

    mapping = {name: turned() for name in segments}
    store = RecordingStore(tmp_path)
    joint_names = list(JointAngleTracker(body).update(mapping))
    rec = store.start(start_host_time=100.0, joint_names=joint_names, body=body)
    expected: list[dict[str, float]] = []
    for i in range(400):
        kind = i % 4
        if kind == 1:  # one segment's orientation changed: a new mapping
            mapping = {**mapping, segments[i % len(segments)]: turned()}
        elif kind == 2 and i % 40 == 2:  # a segment dropped
            mapping = {k: v for k, v in mapping.items() if k != segments[(i // 40) % 5]}
        elif kind == 3 and len(mapping) < len(segments):  # back again
            mapping = {**mapping, **{k: turned() for k in segments if k not in mapping}}
        # kind 0 (and 2 otherwise): the same mapping object as the row before
        r = row(i)
        r.joints = {}
        r.q_person_segments = mapping
        rec.append(r)
        expected.append(JointAngleTracker(body).update(mapping))  # from scratch
    store.stop(rec.id)
    with open(store.csv_path(rec.id), newline="") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == len(expected)
    for got, want in zip(rows, expected, strict=True):
        assert {n: float(got[n]) for n in joint_names} == pytest.approx(want, abs=1e-4)


@pytest.mark.parametrize("bad", ["..%2F..%2Fetc%2Fpasswd", "../../etc/passwd", "", "x",
                                 "20261213-173000-AB12", "20261213-173000-ab12/..",
                                 "20261213-173000-ab12.csv"])
def test_bad_ids_never_become_paths(tmp_path: Path, bad: str) -> None:
    store = RecordingStore(tmp_path)
    with pytest.raises(InvalidRecordingId):
        validate_recording_id(bad)
    for op in (store.csv_path, store.json_path, store.delete, store.metadata):
        with pytest.raises(InvalidRecordingId):
            op(bad)


def test_interrupted_take_is_recovered(tmp_path: Path) -> None:
    store = RecordingStore(tmp_path)
    rec = store.start(start_host_time=100.0, joint_names=JOINTS)
    for i in range(50):
        rec.append(row(i))
    rec.close()  # written and flushed ...
    meta_path = store.json_path(rec.id)
    meta = json.loads(meta_path.read_text())
    meta.update(status="running", rows=0)  # ... but as a killed server leaves the JSON
    meta_path.write_text(json.dumps(meta))
    with open(store.csv_path(rec.id), "a") as f:
        f.write("0.5,right_forearm,right_fo")  # a partial last line
    fresh = RecordingStore(tmp_path)
    assert fresh.info(rec.id).status == "interrupted"
    assert fresh.recover() == [rec.id]
    info = fresh.info(rec.id)
    assert info.status == "interrupted" and info.rows == 50
    with open(fresh.csv_path(rec.id), newline="") as f:
        assert len(list(csv.DictReader(f))) == 50
    assert fresh.recover() == []


def test_calibration_store_by_identity(tmp_path: Path) -> None:
    store = CalibrationStore(tmp_path)
    cal = {"soft_iron": np.eye(3).tolist(), "hard_iron": [1.0, 2.0, 3.0],
           "field_strength": 47.0, "rms_error_percent": 0.5, "coverage_percent": 80.0,
           "iterations": 4, "samples": 900, "start": "paper", "created": "2026-12-13"}
    path = store.save_magnetometer("AHRS-0042", cal)
    assert path.parent == tmp_path / "calibrations" / "magnetometer"
    store.save_magnetometer("../../evil", cal)
    assert identity_file_stem("../../evil").startswith("id-")
    assert all(p.parent == store.magnetometer_dir for p in store.magnetometer_dir.iterdir())
    loaded = store.magnetometer_all()
    assert set(loaded) == {"AHRS-0042", "../../evil"}
    assert loaded["AHRS-0042"]["hard_iron"] == [1.0, 2.0, 3.0]
    # a file written by `mocap magcal -o <dir>/<identity>.json` has no "node" key
    (store.magnetometer_dir / "right_forearm.json").write_text(json.dumps(cal))
    assert store.load_magnetometer("right_forearm") is not None
    (store.magnetometer_dir / "broken.json").write_text("{")
    assert "broken" not in store.magnetometer_all()
    assert store.load_body() is None
    store.save_body({"method": "tpose"})
    assert store.load_body() == {"method": "tpose"}


def test_a_take_being_stopped_is_never_listed_as_interrupted(tmp_path: Path) -> None:
    """Between stop() taking the take off 'running' and its JSON being final (the writer
    still drains its queue: seconds on a busy machine) the take shows its live figures,
    not the 'running' JSON on disk read as a dead server's take."""
    release = threading.Event()
    writing = threading.Event()

    def slow_writer(rows: list[RecordingRow]) -> None:  # the derived columns' hook
        writing.set()
        assert release.wait(30.0), "the test never released the writer"

    store = RecordingStore(tmp_path)
    rec = store.start(start_host_time=100.0, joint_names=JOINTS, fill_rows=slow_writer)
    for i in range(20):
        assert rec.append(row(i))
    assert writing.wait(30.0)  # the writer is busy with the first rows
    stopper = threading.Thread(target=store.stop, args=(rec.id,))
    stopper.start()
    try:
        assert wait_for(lambda: store.active is None)  # stopped, still closing
        assert stopper.is_alive()
        assert store.info(rec.id).status == "running"
        assert [i.status for i in store.list()] == ["running"]
        assert store.recover() == []
        with pytest.raises(RecordingConflict):
            store.delete(rec.id)
    finally:
        release.set()
        stopper.join(30.0)
    info = store.info(rec.id)
    assert info.status == "complete" and info.rows == 20
