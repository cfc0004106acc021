"""A full or read-only data directory: the take stops itself with its rows kept and the
reason said, requests get 507/409 with the reason (not 500), nothing half-made is left,
and the app still starts and serves (server/storage_space.py, recorder.py).

The full disk is a real 256 KB tmpfs where the test may mount one (root on Linux), else
those tests skip with the reason; the same failure is also injected at the write."""

from __future__ import annotations

import contextlib
import csv
import errno
import json
import subprocess
import time
from collections.abc import Iterator
from functools import partial
from pathlib import Path

import pytest
import storage_fault_files
from fastapi.testclient import TestClient
from polling import wait_for
from test_serve_recorder import JOINTS, row

from ahrs_mocap.server.api.app import create_app
from ahrs_mocap.server.calibration_store import CalibrationStore
from ahrs_mocap.server.recording_store import RecordingConflict, RecordingStore
from ahrs_mocap.server.settings import ServeSettings
from ahrs_mocap.server.storage_space import StorageError, describe_write_error


def test_injected_full_disk_stops_the_take_and_keeps_its_rows(tmp_path: Path) -> None:
    store = RecordingStore(tmp_path, min_free_bytes=0,
                           opener=partial(storage_fault_files.filling, room=20_000))
    rec = store.start(start_host_time=100.0, joint_names=JOINTS)
    appended = 0
    for i in range(5000):
        if not rec.append(row(i)):
            break
        appended += 1
        time.sleep(0.0002 if i % 50 == 0 else 0)
    assert wait_for(lambda: store.active is None, timeout_s=20)
    assert rec.failure is not None and rec.failure.startswith("disk full (")
    meta = store.metadata(rec.id)
    assert meta["status"] == "failed" and meta["error"] == rec.failure
    with open(store.csv_path(rec.id), newline="") as f:
        rows = list(csv.DictReader(f))
    assert 0 < len(rows) == meta["rows"] < 5000  # every row up to the last written
    assert [int(r["seq"]) for r in rows] == list(range(len(rows)))
    assert store.warnings == [f"recording stopped: {rec.failure}"]
    assert not rec.append(row(9999))  # no more rows queue up for a dead take
    with pytest.raises(RecordingConflict, match="stopped itself"):
        store.stop(rec.id)
    assert rec.close()["status"] == "failed"  # closing again is harmless


def test_a_take_refuses_to_start_below_the_floor(tmp_path: Path) -> None:
    store = RecordingStore(tmp_path, min_free_bytes=10**18)
    with pytest.raises(StorageError, match="a take needs at least"):
        store.start(start_host_time=0.0, joint_names=JOINTS)
    assert not list((tmp_path / "recordings").glob("*"))  # nothing left behind


def test_write_errors_read_plainly(tmp_path: Path) -> None:
    assert describe_write_error(OSError(errno.ENOSPC, "x"), tmp_path).startswith("disk full (")
    assert "read-only" in describe_write_error(OSError(errno.EROFS, "x"), tmp_path)
    assert describe_write_error(OSError(errno.EIO, "x"), tmp_path).startswith("input/output")


# ---- a real small disk ---------------------------------------------------------------------


@contextlib.contextmanager
def small_disk(path: Path, *, size_kb: int) -> Iterator[Path]:
    path.mkdir(parents=True, exist_ok=True)
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size_kb}k", "tmpfs", str(path)],
                          capture_output=True, text=True)
    if done.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here ({done.stderr.strip() or 'not root'}): the "
                    "injected full disk above covers the same code")
    try:
        yield path
    finally:
        subprocess.run(["umount", "-l", str(path)], check=False)


def _remount(path: Path, mode: str) -> None:
    subprocess.run(["mount", "-o", f"remount,{mode}", str(path)], check=True)


def _client(data_dir: Path, *, nodes: int = 5) -> TestClient:
    settings = ServeSettings(simulate=nodes, data_dir=data_dir, min_free_mb=0.001)
    return TestClient(create_app(settings), base_url="http://127.0.0.1")


@pytest.mark.slow
def test_full_disk_end_to_end(tmp_path: Path) -> None:
    with small_disk(tmp_path / "disk", size_kb=256) as disk:
        with _client(disk) as client:
            status = client.get("/api/status").json()
            assert status["free_bytes"] > 0 and status["min_free_bytes"] > 0
            take = client.post("/api/recordings")
            assert take.status_code == 201, take.text
            rid = take.json()["id"]
            assert wait_for(lambda: client.get("/api/status").json()["recording"] is None,
                            timeout_s=60)
            status = client.get("/api/status").json()
            assert any(w.startswith("recording stopped: disk full (") for w in status["warnings"])
            info = client.get(f"/api/recordings/{rid}").json()
            assert info["status"] == "failed" and info["rows"] > 100
            rows = list(csv.DictReader(client.get(f"/api/recordings/{rid}.csv").text
                                       .splitlines()))
            assert len(rows) == info["rows"]  # the CSV ends at its last full row
            stop = client.post(f"/api/recordings/{rid}/stop")
            assert stop.status_code == 409 and "stopped itself" in stop.json()["detail"]
            again = client.post("/api/recordings")
            assert again.status_code == 507, again.text
            assert "free" in again.json()["detail"] or "disk full" in again.json()["detail"]
            assert sorted(p.name for p in (disk / "recordings").iterdir()) == [
                f"{rid}.csv", f"{rid}.json"]  # no 0-byte CSV of the refused take
        # a restart on the still-full disk serves, and lists the take
        with _client(disk, nodes=1) as client:
            assert client.get("/api/status").status_code == 200
            assert [t["id"] for t in client.get("/api/recordings").json()] == [rid]


@pytest.mark.slow
def test_read_only_data_dir_serves_with_warnings(tmp_path: Path) -> None:
    with small_disk(tmp_path / "disk", size_kb=512) as disk:
        with _client(disk, nodes=1) as client:  # a take left running by a killed server
            rid = client.post("/api/recordings").json()["id"]
            meta_path = disk / "recordings" / f"{rid}.json"
            wait_for(lambda: client.get(f"/api/recordings/{rid}").json()["rows"] > 20,
                     timeout_s=20)
            saved = json.loads(meta_path.read_text())
            client.post(f"/api/recordings/{rid}/stop")
        meta_path.write_text(json.dumps({**saved, "status": "running"}))
        _remount(disk, "ro")
        try:
            with _client(disk, nodes=1) as client:  # starts: recovery cannot write the JSON
                assert client.get(f"/api/recordings/{rid}").json()["status"] == "interrupted"
                status = client.get("/api/status").json()
                assert any("cannot be updated" in w for w in status["warnings"])
                refused = client.post("/api/recordings")
                assert refused.status_code == 507 and "read-only" in refused.json()["detail"]
                cleared = client.delete("/api/calibration/tpose")
                assert cleared.status_code < 500, cleared.text
        finally:
            _remount(disk, "rw")


def test_calibrations_on_a_read_only_disk_stay_in_memory_with_a_warning(tmp_path: Path,
                                                                        monkeypatch) -> None:
    store = CalibrationStore(tmp_path)

    def refuse(*args, **kwargs):  # noqa: ANN002, ANN003
        raise OSError(errno.EROFS, "Read-only file system")

    monkeypatch.setattr("ahrs_mocap.server.calibration_store.write_json_atomic", refuse)
    store.save_body({"method": "tpose"})
    [warning] = store.warnings
    assert warning.startswith("the T-pose calibration is in force but not saved")
    assert "lost when the server stops" in warning
    monkeypatch.undo()
    store.save_body({"method": "tpose"})
    assert store.warnings == []


def test_a_disk_that_cannot_keep_up_stops_the_take_not_the_memory(tmp_path: Path) -> None:
    from ahrs_mocap.server.recorder import Recorder

    release = tmp_path / "release"
    rec = Recorder(tmp_path, "20261217-120000-abcd", start_host_time=100.0, joint_names=JOINTS,
                   max_queued_rows=50, opener=partial(storage_fault_files.stuck, release=release))
    accepted = sum(rec.append(row(i)) for i in range(500))
    assert accepted < 200  # bounded: the queue (50) and the batch in hand, not all 500
    assert rec.failure is not None and "cannot keep up" in rec.failure
    release.touch()
    assert rec.close()["status"] == "failed"


def test_a_writer_process_that_dies_stops_the_take_with_its_rows_kept(tmp_path: Path) -> None:
    """The take's CSV is written by a process of its own (server/record_writer.py): if it
    dies, the take stops itself like on a full disk, every row it wrote kept."""
    import os
    import signal

    store = RecordingStore(tmp_path, min_free_bytes=0)
    rec = store.start(start_host_time=100.0, joint_names=JOINTS)
    writer = rec._process
    # a session of its own: Ctrl-C in the server's terminal does not reach it
    assert os.getsid(writer.pid) != os.getsid(0)
    for i in range(300):
        assert rec.append(row(i))
    assert wait_for(lambda: rec.rows == 300, timeout_s=20)
    os.kill(writer.pid, signal.SIGKILL)
    i = 300
    while store.active is not None and i < 100_000:
        rec.append(row(i))
        i += 1
        time.sleep(0.001)
    assert store.active is None
    assert rec.failure is not None and rec.failure.startswith("the writer process stopped")
    meta = store.metadata(rec.id)
    assert meta["status"] == "failed" and meta["error"] == rec.failure
    with open(store.csv_path(rec.id), newline="") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == meta["rows"] >= 300
    assert [int(r["seq"]) for r in rows] == list(range(len(rows)))


def test_a_writer_that_cannot_open_the_csv_stops_the_take_with_the_reason(
        tmp_path: Path) -> None:
    store = RecordingStore(tmp_path, min_free_bytes=0, opener=storage_fault_files.refusing)
    rec = store.start(start_host_time=100.0, joint_names=JOINTS)
    i = 0
    while store.active is not None and i < 100_000:
        rec.append(row(i))
        i += 1
        time.sleep(0.001)
    assert rec.failure is not None and rec.failure.startswith("disk full (")
    assert store.metadata(rec.id)["status"] == "failed"


def test_an_opener_that_cannot_reach_the_writer_leaves_nothing_behind(tmp_path: Path) -> None:
    store = RecordingStore(tmp_path, min_free_bytes=0, opener=lambda path: open(path, "a"))
    with pytest.raises((AttributeError, TypeError), match="pickle|local object"):
        store.start(start_host_time=100.0, joint_names=JOINTS)
    assert store.active is None
    assert not list((tmp_path / "recordings").iterdir())
