"""``mocap reprocess``: a take recorded from the in-process simulated person, re-run with its
own settings, another filter and a T-pose taken from the take itself; bad input."""

from __future__ import annotations

import csv
import json
import shutil
import time
from collections.abc import Iterator
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import pytest
from polling import wait_for

from ahrs_mocap.fusion import filters
from ahrs_mocap.fusion.magcal import MagCalibration
from ahrs_mocap.server.cli import main
from ahrs_mocap.server.domain_errors import ConflictError, InvalidRequestError
from ahrs_mocap.server.recording_store import RecordingNotFound
from ahrs_mocap.server.reprocess import (
    WARM_UP_S,
    ReprocessOptions,
    TakeFormatError,
    TposeRefused,
    open_take,
    reprocess,
)
from ahrs_mocap.server.runtime import Runtime, load_body
from ahrs_mocap.server.settings import NodeSpec, ServeSettings
from ahrs_mocap.server.simulation.sensor_models import SensorErrorSettings
from ahrs_mocap.server.simulation.simulated_person import InProcessSimulation

#: The simulated person holds the T-pose for this long at the start (simulation time, s),
#: then leans forward (5 s) and raises the arms (10 s).
HOLD_S = 17.0
#: Simulation time at which the take starts (the live filters have run since 0) and ends.
TAKE_START_SIM_S = 9.0
TAKE_END_SIM_S = 30.0
#: A time of the take while the subject still holds the T-pose (simulation 15 s), long
#: enough after the take's start for a filter started there to have settled.
TPOSE_AT_S = 6.0
#: A time of the take while the arms rise (simulation 22-32 s): the subject moves.
MOVING_AT_S = 14.0
#: Simulation times of the calibration changes during the take: a heading reset while
#: the subject holds the T-pose, then a magnetometer calibration accepted for one node.
HEADING_RESET_SIM_S = 11.0
MAG_ACCEPT_SIM_S = 13.0
#: The node whose magnetometer calibration changes during the take.
MAG_NODE = "right_forearm"


@dataclass(frozen=True, slots=True)
class Take:
    data_dir: Path
    id: str
    csv_path: Path


def _sim_now(simulation: InProcessSimulation) -> float:
    return simulation.sim_time_of_host(time.monotonic())


@pytest.fixture(scope="module")
def take(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Take]:
    """One take of the five-node simulated person, the live T-pose captured before it."""
    data_dir = tmp_path_factory.mktemp("reprocess")
    simulation = InProcessSimulation(
        body=load_body("five_node", height_m=1.75), tpose_hold_s=HOLD_S,
        sensor=replace(SensorErrorSettings(), hard_iron_ut=0.0, soft_iron=0.0),
    )
    specs = [NodeSpec(name=n, url=simulation.url(n)) for n in simulation.node_names]
    filters.warm_up(["default", "paper"])  # compile first: the pipeline keeps up from 0
    runtime = Runtime(ServeSettings(nodes=specs, data_dir=data_dir), simulation=simulation)
    with runtime:
        assert wait_for(lambda: runtime.pose().t >= 6.0, timeout_s=120)
        deadline = time.monotonic() + 60
        while True:
            try:
                # heading "north": no forward-lean heading is applied at a moment of its
                # own during the take (the test places its changes itself)
                runtime.body_calibration.capture_tpose(heading_method="north")
                break
            except ConflictError:
                assert time.monotonic() < deadline, "the live T-pose was never accepted"
                time.sleep(0.3)
        captured_at = _sim_now(simulation)
        assert captured_at < TAKE_START_SIM_S, f"the live T-pose came late ({captured_at:.1f} s)"
        assert wait_for(lambda: _sim_now(simulation) >= TAKE_START_SIM_S, timeout_s=60)
        recorder = runtime.recording.start()
        # two calibration changes in the middle of the take, logged in its JSON
        assert wait_for(lambda: _sim_now(simulation) >= HEADING_RESET_SIM_S, timeout_s=60)
        while True:
            try:
                runtime.body_calibration.set_heading(method="reset")
                break
            except ConflictError:
                assert _sim_now(simulation) < HOLD_S, "the heading reset was never accepted"
                time.sleep(0.2)
        assert wait_for(lambda: _sim_now(simulation) >= MAG_ACCEPT_SIM_S, timeout_s=60)
        runtime.nodes.node(MAG_NODE).mag_fit = _small_calibration()
        runtime.magnetometer.accept(MAG_NODE)
        assert wait_for(lambda: _sim_now(simulation) >= TAKE_END_SIM_S, timeout_s=120)
        runtime.recording.stop(recorder.id)
    yield Take(data_dir=data_dir, id=recorder.id, csv_path=recorder.csv_path)


def _small_calibration() -> MagCalibration:
    """A calibration ``m = K u - b`` that turns the field a few degrees (K = 1.02 I,
    b = (4, -3, 1) uT): accepted mid-take, it moves the node's heading from then on."""
    k = np.eye(3) * 1.02
    b = np.array([4.0, -3.0, 1.0])
    return MagCalibration(soft_iron=k, hard_iron=np.linalg.solve(k, b), offset_b=b,
                          field_strength=50.0, rms_error_percent=1.0, coverage_percent=90.0,
                          iterations=3, samples=1000, start="paper")


def _rows(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def _key(row: dict[str, str]) -> tuple[str, str]:
    return row["node"], row["seq"]


def _angle_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Angle between the rotations of quaternions a, b (N, 4), degrees: each normalised
    (seven digits leave a recorded one up to 1e-7 off unit length, which 2 acos |<a, b>|
    would read as 0.03 deg), then 2 atan2(|vec(conj(a) b)|, |w(conj(a) b)|)."""
    a = a / np.linalg.norm(a, axis=1, keepdims=True)
    b = b / np.linalg.norm(b, axis=1, keepdims=True)
    w = np.sum(a * b, axis=1)
    # vec(conj(a) b) = a_w b_v - b_w a_v - a_v x b_v
    v = a[:, :1] * b[:, 1:] - b[:, :1] * a[:, 1:] - np.cross(a[:, 1:], b[:, 1:])
    return np.degrees(2.0 * np.arctan2(np.linalg.norm(v, axis=1), np.abs(w)))


def _quats(rows: list[dict[str, str]], prefix: str = "q") -> np.ndarray:
    """The q_earth_sensor columns (prefix "q") or q_person_segment's ("p")."""
    return np.array([[float(r[f"{prefix}{c}"]) for c in "wxyz"] for r in rows])


def _joint_names(path: Path) -> list[str]:
    header = next(csv.reader(open(path, newline="")))  # noqa: SIM115
    start = header.index("pz") + 1
    return [c for c in header[start:] if not c.startswith("truth_")]


def _settled(rows: list[dict[str, str]]) -> list[dict[str, str]]:
    return [r for r in rows if float(r["t"]) >= WARM_UP_S]


def _joint_errors(a_rows: list[dict[str, str]], b_rows: list[dict[str, str]],
                  joints: list[str]) -> np.ndarray:
    """|a - b| (deg) of every joint column of paired rows; an empty field must be empty
    in both."""
    err = []
    for a, b in zip(a_rows, b_rows, strict=True):
        for j in joints:
            assert (a[j] == "") == (b[j] == ""), (a["t"], a["node"], j, a[j], b[j])
            if a[j]:
                err.append(abs(float(a[j]) - float(b[j])))
    return np.array(err)


def test_the_take_logs_its_start_state_and_calibration_changes(take: Take) -> None:
    meta = json.loads(take.csv_path.with_suffix(".json").read_text())
    nodes = meta["start_state"]["nodes"]
    assert set(nodes) == set(meta["rows_per_node"])
    for doc in nodes.values():
        assert doc["filter"]["preset"] == "default"
        q = doc["filter"]["state"]["q_earth_sensor"]
        assert len(q["value"]) == 4 and q["unit"].startswith("1 (unit quaternion")
        assert doc["filter"]["state"]["bias"]["b"]["unit"] == "rad/s"
    assert meta["start_state"]["body"]["q_person_segments"]["value"]
    changes = meta["calibration_changes"]
    # the reset, the accepted calibration, then the node's samples calibrated on board
    # (the simulated node stores the calibration written to it)
    kinds = ["body", "magnetometer", "magnetometer_on_board"]
    assert [c["kind"] for c in changes] == kinds, changes
    assert changes[0]["what"] == "heading reset" and changes[0]["calibration"]
    assert changes[1]["node"] == changes[2]["node"] == MAG_NODE
    assert changes[1]["calibration"]["offset_b"] == [4.0, -3.0, 1.0]
    assert changes[2]["on_board"] is True
    assert 0 < changes[0]["row"] < changes[1]["row"] < changes[2]["row"] < meta["rows"]
    assert 0.5 < changes[0]["t"] < changes[1]["t"] < meta["duration_s"] - 5


def test_own_settings_match_the_recorded_columns(take: Take, tmp_path: Path) -> None:
    out = tmp_path / "same.csv"
    assert main(["reprocess", take.id, "--data-dir", str(take.data_dir), "-o", str(out),
                 "-q"]) == 0
    recorded, again = _rows(take.csv_path), _rows(out)
    assert [_key(r) for r in again] == [_key(r) for r in recorded]  # every row, in order
    assert list(again[0]) == list(recorded[0])  # the same columns
    meta = json.loads(out.with_suffix(".json").read_text())
    assert meta["reprocessed_from"] == take.id and meta["status"] == "complete"
    assert meta["reprocess"]["changed"] == []
    # every node continued from its stored state: no warm-up; both changes replayed
    assert meta["reprocess"]["warm_up_rows"] == 0 and meta["reprocess"]["cold_started"] == []
    assert meta["reprocess"]["warm_up"]["until"] == {}
    assert meta["reprocess"]["calibration_changes_replayed"] == 3
    assert meta["reprocess"]["calibration_changed_at"] is None
    q_err = _angle_deg(_quats(recorded), _quats(again))
    p_rows = [i for i, r in enumerate(recorded) if r["pw"]]
    assert [i for i, r in enumerate(again) if r["pw"]] == p_rows
    p_err = _angle_deg(_quats([recorded[i] for i in p_rows], "p"),
                       _quats([again[i] for i in p_rows], "p"))
    j_err = _joint_errors(recorded, again, _joint_names(out))
    print(f"\nown settings, every row from t = 0: q_earth_sensor max {q_err.max():.2e} deg "
          f"(median {np.median(q_err):.2e}), q_person_segment max {p_err.max():.2e} deg, "
          f"joints max {j_err.max():.2e} deg (median {np.median(j_err):.2e}) over "
          f"{len(recorded)} rows")
    # within the CSV's rounding (seven significant digits)
    assert q_err.max() < 0.05 and p_err.max() < 0.05 and j_err.max() < 0.05


def test_an_old_take_without_its_history_starts_cold(take: Take, tmp_path: Path) -> None:
    """A take recorded before the state and the log were kept: every filter starts afresh
    at its node's first row (marked as warm-up), the changes are not replayed."""
    old = tmp_path / "old.csv"
    shutil.copyfile(take.csv_path, old)
    meta = json.loads(take.csv_path.with_suffix(".json").read_text())
    del meta["start_state"], meta["calibration_changes"]
    old.with_suffix(".json").write_text(json.dumps(meta))
    # the first 2 s are enough to see the cold start (and keep the test short)
    result = reprocess(open_take(str(old), data_dir=None), options=ReprocessOptions(end=2.0),
                       output=tmp_path / "again.csv")
    info = result.metadata["reprocess"]
    assert sorted(info["cold_started"]) == sorted(meta["rows_per_node"])
    assert info["calibration_changes_replayed"] == 0
    until = info["warm_up"]["until"]
    assert set(until) == set(meta["rows_per_node"])
    assert all(WARM_UP_S <= t < WARM_UP_S + 1.0 for t in until.values()), until
    assert result.warm_up_rows > 0
    assert any("stores no filter state" in n for n in result.notes), result.notes
    again = _rows(result.csv_path)
    recorded = _rows(take.csv_path)[:len(again)]
    err = _angle_deg(_quats(recorded), _quats(again))
    t = np.array([float(r["t"]) for r in recorded])
    print(f"\nold take (cold start): orientation max {err[t < 1.0].max():.3f} deg in the "
          f"first second")
    assert err[t < 1.0].max() > 0.1  # a cold filter is not the take's at first


def test_paper_filter_changes_the_orientation_columns(take: Take, tmp_path: Path) -> None:
    out = tmp_path / "paper.csv"
    assert main(["reprocess", str(take.csv_path), "--filter", "paper", "-o", str(out),
                 "-q"]) == 0
    recorded, again = _settled(_rows(take.csv_path)), _settled(_rows(out))
    err = _angle_deg(_quats(recorded), _quats(again))
    print(f"\n--filter paper vs the take: orientation median {np.median(err):.3f} deg, "
          f"max {err.max():.3f} deg")
    assert np.median(err) > 0.05  # a different filter: not the recorded numbers
    meta = json.loads(out.with_suffix(".json").read_text())
    assert meta["filter"]["preset"] == "paper"
    assert meta["reprocess"]["changed"] == ["filter default -> paper"]
    # the stored states are the default filter's: every paper filter starts afresh, its
    # first 7 s of rows marked; the logged changes are still replayed
    info = meta["reprocess"]
    assert info["warm_started"] == [] and info["warm_up"]["seconds"] == 7.0
    first_t = {}
    for r in _rows(out):
        first_t.setdefault(r["node"], float(r["t"]))
    assert info["warm_up"]["until"] == {n: round(t + 7.0, 6) for n, t in first_t.items()}
    assert info["calibration_changes_replayed"] == 3


def test_the_offline_preset_is_refused_with_a_reason(take: Take, tmp_path: Path,
                                                     capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["reprocess", str(take.csv_path), "--filter", "offline", "-o",
                 str(tmp_path / "off.csv")]) == 1
    assert "cannot run live" in capsys.readouterr().err
    assert not (tmp_path / "off.csv").exists()


def test_a_replaced_magnetometer_calibration_starts_that_node_afresh(take: Take,
                                                                     tmp_path: Path) -> None:
    """--mag-calibration for the node whose calibration the take changed: its logged
    change is not replayed (the user's holds throughout; the on-board flag still is), its
    filter starts afresh; every other node keeps the recorded numbers."""
    # up to 5 s of the take: past the change at 4 s (and the test stays short)
    options = ReprocessOptions(mag_calibrations={MAG_NODE: _small_calibration()}, end=5.0)
    result = reprocess(open_take(str(take.csv_path), data_dir=None), options=options,
                       output=tmp_path / "mag.csv")
    info = result.metadata["reprocess"]
    assert info["cold_started"] == [MAG_NODE] and MAG_NODE not in info["warm_started"]
    assert set(info["warm_up"]["until"]) == {MAG_NODE}
    assert info["calibration_changes_replayed"] == 2
    assert [c["kind"] for c in result.metadata["calibration_changes"]] == [
        "body", "magnetometer_on_board"]
    again = _rows(result.csv_path)
    recorded = _rows(take.csv_path)[:len(again)]
    assert float(again[-1]["t"]) > 4.5
    others = [i for i, r in enumerate(recorded) if r["node"] != MAG_NODE]
    err = _angle_deg(_quats([recorded[i] for i in others]), _quats([again[i] for i in others]))
    assert err.max() < 0.05


def _joint_rms(rows: list[dict[str, str]], joints: list[str]) -> float:
    err = [float(r[j]) - float(r[f"truth_{j}"]) for r in rows for j in joints
           if r[j] and r[f"truth_{j}"]]
    return float(np.sqrt(np.mean(np.square(err))))


def test_tpose_at_gives_joint_angles_that_follow_the_truth(take: Take) -> None:
    result = reprocess(open_take(take.id, data_dir=take.data_dir),
                       options=ReprocessOptions(tpose_at=TPOSE_AT_S), data_dir=take.data_dir)
    assert result.id is not None and result.csv_path.parent == take.data_dir / "recordings"
    joints = _joint_names(result.csv_path)
    live = _settled(_rows(take.csv_path))
    again = _settled(_rows(result.csv_path))
    live_rms, again_rms = _joint_rms(live, joints), _joint_rms(again, joints)
    print(f"\njoint angles vs truth, t >= {WARM_UP_S:g} s: live T-pose {live_rms:.2f} deg rms, "
          f"--tpose-at {TPOSE_AT_S:g} {again_rms:.2f} deg rms")
    # as well as the live T-pose (the shoulders' errors during the arm raise are the
    # body model's, the same in both); the trunk and hip follow the 40 deg lean closely
    assert again_rms < live_rms + 1.0
    for joint in ("trunk_flexion", "right_hip_flexion"):
        ours = np.array([float(r[joint]) for r in again])
        truth = np.array([float(r[f"truth_{joint}"]) for r in again])
        assert np.ptp(truth) > 30.0
        assert np.corrcoef(ours, truth)[0, 1] > 0.99
        assert np.sqrt(np.mean((ours - truth) ** 2)) < 3.0
    meta = json.loads(result.json_path.read_text())
    assert meta["reprocess"]["tpose_at"] == TPOSE_AT_S
    assert meta["calibrations"]["body"]["created"] != json.loads(
        (take.data_dir / "recordings" / f"{take.id}.json").read_text()
    )["calibrations"]["body"]["created"]
    ids = [p.stem for p in (take.data_dir / "recordings").glob("*.json")]
    assert result.id in ids


def test_tpose_at_while_moving_is_refused_with_reasons(take: Take, tmp_path: Path,
                                                       capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(TposeRefused) as info:
        reprocess(open_take(str(take.csv_path), data_dir=None),
                  options=ReprocessOptions(tpose_at=MOVING_AT_S), output=tmp_path / "x.csv")
    assert info.value.moving_nodes
    assert "moving" in str(info.value)
    assert not (tmp_path / "x.csv").exists()  # nothing written
    code = main(["reprocess", str(take.csv_path), "--tpose-at", str(MOVING_AT_S),
                 "-o", str(tmp_path / "y.csv")])
    assert code == 1
    err = capsys.readouterr().err
    assert "T-pose refused" in err and "moving:" in err


def test_unknown_id_and_bad_ids(take: Take, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(RecordingNotFound):
        open_take("20000101-000000-abcd", data_dir=take.data_dir)
    assert main(["reprocess", "20000101-000000-abcd", "--data-dir", str(take.data_dir)]) == 1
    assert "no recording '20000101-000000-abcd'" in capsys.readouterr().err
    assert main(["reprocess", "../etc/passwd", "--data-dir", str(take.data_dir)]) == 1
    assert main(["reprocess", "not-an-id", "--data-dir", str(take.data_dir)]) == 1
    assert "invalid recording id" in capsys.readouterr().err


def test_take_without_raw_samples_says_so(take: Take, tmp_path: Path) -> None:
    rows = _rows(take.csv_path)[:50]
    no_columns = tmp_path / "no_raw.csv"
    keep = [c for c in rows[0] if not c.startswith(("gyr_", "acc_", "mag_"))]
    with open(no_columns, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=keep, extrasaction="ignore", lineterminator="\n")
        w.writeheader()
        w.writerows(rows)
    with pytest.raises(TakeFormatError, match="no raw column gyr_x"):
        reprocess(open_take(str(no_columns), data_dir=None), options=ReprocessOptions(),
                  output=tmp_path / "a.csv")
    quaternions_only = tmp_path / "quat_only.csv"
    with open(quaternions_only, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]), lineterminator="\n")
        w.writeheader()
        w.writerows({**r, **{c: "" for c in r if c.startswith(("gyr_", "acc_", "mag_"))}}
                    for r in rows)
    with pytest.raises(TakeFormatError, match="only their own quaternions"):
        reprocess(open_take(str(quaternions_only), data_dir=None), options=ReprocessOptions(),
                  output=tmp_path / "b.csv")


def test_interrupted_take_is_processed_to_its_last_full_row(take: Take, tmp_path: Path) -> None:
    cut = tmp_path / "cut.csv"
    shutil.copyfile(take.csv_path, cut)
    text = cut.read_bytes()
    lines = text.split(b"\n")
    keep = 1 + 3000  # the header and 3000 rows, then half a row
    cut.write_bytes(b"\n".join(lines[:keep]) + b"\n" + lines[keep][: len(lines[keep]) // 2])
    result = reprocess(open_take(str(cut), data_dir=None), options=ReprocessOptions(),
                       output=tmp_path / "out.csv")
    assert result.rows == 3000
    assert any("interrupted: processed up to its last full row (3000 rows" in n
               for n in result.notes)
    meta = json.loads((tmp_path / "out.json").read_text())
    assert meta["reprocess"]["source_interrupted"] is True and meta["rows"] == 3000
    assert len(_rows(tmp_path / "out.csv")) == 3000


def test_start_and_end_limit_the_rows_written(take: Take, tmp_path: Path) -> None:
    out = tmp_path / "span.csv"
    assert main(["reprocess", str(take.csv_path), "--start", "11", "--end", "12", "-o",
                 str(out), "-q"]) == 0
    ts = [float(r["t"]) for r in _rows(out)]
    assert ts and min(ts) >= 11.0 and max(ts) <= 12.0
    # the filter ran from the take's start: the span's rows are the full run's rows
    full = {_key(r): r for r in _settled(_rows(take.csv_path))}
    for r in _rows(out)[:20]:
        assert abs(float(r["qw"]) - float(full[_key(r)]["qw"])) < 1e-2


def test_api_reprocesses_in_a_worker_with_progress(take: Take) -> None:
    from app_client import AppClient

    from ahrs_mocap.server.api.app import create_app

    app = create_app(ServeSettings(simulate=1, data_dir=take.data_dir))
    with AppClient(app) as client:
        r = client.post(f"/api/recordings/{take.id}/reprocess", json={"filter": "paper"})
        assert r.status_code == 202, r.text
        new_id = r.json()["id"]
        assert new_id != take.id and r.json()["reprocessed_from"] == take.id
        # the 202's take is the one being written (a first GET after it may already find
        # it complete on a fast run)
        assert r.json()["status"] == "processing", r.json()
        busy = client.delete(f"/api/recordings/{new_id}")
        assert busy.status_code in (204, 409)  # 409 unless it finished already
        if busy.status_code == 204:
            pytest.fail("the re-processing finished before the first request")
        assert "being re-processed" in busy.text
        seen: list[dict[str, object]] = [r.json()]

        def complete() -> bool:
            seen.append(client.get(f"/api/recordings/{new_id}").json())
            return seen[-1]["status"] == "complete"

        assert wait_for(complete, timeout_s=300, interval_s=0.05)
        assert seen[-1]["progress"] == 1.0 and seen[-1]["rows"] > 0
        processing = [s for s in seen if s["status"] == "processing"]
        assert processing, f"the take was never seen processing: {seen[:3]}"
        assert all(0.0 <= float(s["progress"]) <= 1.0 for s in processing)  # type: ignore[arg-type]
        listed = {s["id"]: s for s in client.get("/api/recordings").json()}
        assert listed[new_id]["reprocessed_from"] == take.id
        meta = client.get(f"/api/recordings/{new_id}.json").json()
        assert meta["filter"]["preset"] == "paper"
        # bad input: 4xx with a message, nothing started
        r = client.post("/api/recordings/20000101-000000-abcd/reprocess", json={})
        assert r.status_code == 404 and "no recording" in r.text
        r = client.post(f"/api/recordings/{take.id}/reprocess", json={"filter": "nope"})
        assert r.status_code == 422 and "unknown filter" in r.text
        r = client.post(f"/api/recordings/{take.id}/reprocess", json={"filter": "offline"})
        assert r.status_code == 422 and "cannot run sample by sample" in r.text
        r = client.post(f"/api/recordings/{take.id}/reprocess", json={"tpose_at": -1})
        assert r.status_code == 422
        # a refused T-pose: the new take fails with the wizard's reasons
        r = client.post(f"/api/recordings/{take.id}/reprocess",
                        json={"tpose_at": MOVING_AT_S})
        assert r.status_code == 202
        refused = r.json()["id"]
        assert wait_for(lambda: client.get(f"/api/recordings/{refused}").json()["status"]
                        == "failed", timeout_s=300)
        error = client.get(f"/api/recordings/{refused}").json()["error"]
        assert "moving:" in error


def test_a_calibration_change_during_the_take_is_detected_and_said(take: Take,
                                                                   tmp_path: Path) -> None:
    """A heading changed at t = 12 s turns every recorded segment orientation about the
    vertical (q_person' = yaw(25 deg) * q_person); the take's JSON does not log it, so
    the re-run keeps the starting calibration and says where the recorded rows depart."""
    rows = _rows(take.csv_path)
    half = np.radians(25.0) / 2.0
    yw, yz = np.cos(half), np.sin(half)
    for r in rows:
        if float(r["t"]) >= 12.0 and r["pw"]:
            w, x, y, z = (float(r[c]) for c in ("pw", "px", "py", "pz"))
            # yaw * p (Hamilton product, yaw = [cos, 0, 0, sin])
            r.update(pw=f"{yw * w - yz * z:.7g}", px=f"{yw * x - yz * y:.7g}",
                     py=f"{yw * y + yz * x:.7g}", pz=f"{yw * z + yz * w:.7g}")
    changed = tmp_path / "changed.csv"
    with open(changed, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]), lineterminator="\n")
        w.writeheader()
        w.writerows(rows)
    shutil.copyfile(take.csv_path.with_suffix(".json"), changed.with_suffix(".json"))
    result = reprocess(open_take(str(changed), data_dir=None), options=ReprocessOptions(),
                       output=tmp_path / "out.csv")
    departed = result.metadata["reprocess"]["calibration_changed_at"]
    assert departed and set(departed) <= {r["node"] for r in rows}
    assert all(12.0 <= t < 12.1 for t in departed.values()), departed
    assert any("a calibration changed during the take" in n for n in result.notes)


@pytest.mark.browser
def test_recordings_page_shows_the_derived_take(take: Take, tmp_path: Path) -> None:
    from browser_support import chromium_page, require_chromium, save_screenshot, serve_in_thread

    from ahrs_mocap.server.api.app import create_app

    require_chromium()
    data_dir = tmp_path / "data"
    (data_dir / "recordings").mkdir(parents=True)
    for ext in (".csv", ".json"):
        shutil.copyfile(take.csv_path.with_suffix(ext),
                        data_dir / "recordings" / f"{take.id}{ext}")
    result = reprocess(open_take(take.id, data_dir=data_dir),
                       options=ReprocessOptions(filter_preset="paper"), data_dir=data_dir)
    from ahrs_mocap.server.api import pages

    app = create_app(ServeSettings(simulate=1, data_dir=data_dir))
    app.include_router(pages.router)  # the page alone, without the 3D scene
    with serve_in_thread(app) as base_url, chromium_page() as page:
        page.goto(base_url + "/recordings")
        row = page.locator(f'tr[data-id="{result.id}"]')
        row.get_by_text(f"re-processed from {take.id}").wait_for(timeout=60_000)
        assert "complete" in row.inner_text()
        assert page.locator(f'tr[data-id="{take.id}"]').count() == 1
        save_screenshot(page, "recordings_reprocessed")
        # Re-process... on the original: the filter and T-pose time asked, a new take
        answers = iter(["imu6", ""])
        page.on("dialog", lambda dialog: dialog.accept(next(answers, "")))
        page.locator(f'tr[data-id="{take.id}"]').get_by_role(
            "button", name="Re-process…").click()
        derived = page.locator("tr", has_text=f"re-processed from {take.id}")
        assert wait_for(lambda: derived.count() == 2, timeout_s=60)
        newest = [p.stem for p in (data_dir / "recordings").glob("*.json")
                  if p.stem not in (take.id, result.id)]
        assert len(newest) == 1
        page.locator(f'tr[data-id="{newest[0]}"]').get_by_text("complete").wait_for(
            timeout=120_000)
        meta = json.loads((data_dir / "recordings" / f"{newest[0]}.json").read_text())
        assert meta["filter"]["preset"] == "imu6" and meta["reprocess"]["tpose_at"] is None


def test_output_onto_the_take_itself_is_refused(take: Take) -> None:
    before = take.csv_path.stat().st_size
    with pytest.raises(InvalidRequestError, match="is the take itself"):
        reprocess(open_take(str(take.csv_path), data_dir=None), options=ReprocessOptions(),
                  output=take.csv_path)
    assert take.csv_path.stat().st_size == before


def test_a_take_left_processing_by_a_dead_server_is_recovered(take: Take,
                                                              tmp_path: Path) -> None:
    from ahrs_mocap.server.recording_store import RecordingStore

    store = RecordingStore(tmp_path)
    store.directory.mkdir()
    lines = take.csv_path.read_bytes().split(b"\n")
    dead = "20261217-000000-dead"
    (store.directory / f"{dead}.csv").write_bytes(b"\n".join(lines[:101]) + b"\n" + lines[101][:9])
    (store.directory / f"{dead}.json").write_text(json.dumps(
        {"id": dead, "status": "processing", "reprocessed_from": take.id}))
    assert store.recover() == [dead]
    info = store.info(dead)
    assert info.status == "interrupted" and info.rows == 100
    assert info.reprocessed_from == take.id
