"""The replay's index, reader, pose and playhead on synthetic takes written by the real
recorder, checked against reading the CSV whole (tests/replay_support.py)."""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from fake_clock import FakeClock
from replay_support import WholeTake, same_rotation

from ahrs_mocap.fusion.body import preset
from ahrs_mocap.server.bench.synthetic_take import SyntheticTake, write_synthetic_take
from ahrs_mocap.server.pose_publisher import PoseSnapshot
from ahrs_mocap.server.replay.errors import InvalidReplayRequest
from ahrs_mocap.server.replay.player import Player, Playhead
from ahrs_mocap.server.replay.take_index import (
    TakeUnreadable,
    build_index,
    index_path_for,
    open_index,
)
from ahrs_mocap.server.replay.take_pose import TakePose
from ahrs_mocap.server.replay.take_reader import TakeReader

DURATION_S = 12.0
CALIBRATED_AFTER_S = 1.5
NODES = tuple(preset("five_node", height_m=1.75).segments)  # one node per segment


@pytest.fixture(scope="module")
def take(tmp_path_factory: pytest.TempPathFactory) -> SyntheticTake:
    take = write_synthetic_take(tmp_path_factory.mktemp("takes"), duration_s=DURATION_S,
                                calibrated_from_s=CALIBRATED_AFTER_S)
    # A real take's rows come in the order the samples arrived, a few ms out of time
    # order across nodes: swap neighbouring rows here and there to make this one so.
    lines = take.csv_path.read_bytes().split(b"\n")
    for i in range(1, len(lines) - 2, 7):
        lines[i], lines[i + 1] = lines[i + 1], lines[i]
    take.csv_path.write_bytes(b"\n".join(lines))
    return take


@pytest.fixture(scope="module")
def whole(take: SyntheticTake) -> WholeTake:
    return WholeTake.read(take.csv_path)


def copy_of(take: SyntheticTake, directory: Path) -> Path:
    path = directory / take.csv_path.name
    path.write_bytes(take.csv_path.read_bytes())
    return path


def test_the_index_counts_what_a_full_read_counts(take: SyntheticTake, whole: WholeTake
                                                  ) -> None:
    # small pieces and checkpoints: rows cross piece boundaries, many checkpoints
    index = build_index(take.csv_path, checkpoint_rows=37, chunk_bytes=4096)
    assert index.rows == len(whole.rows) == take.rows
    assert set(index.nodes) == set(NODES)
    assert sum(index.rows_per_node) == index.rows
    assert index.incomplete is None
    assert index.duration_s == pytest.approx(whole.shown_from[-1])
    assert index.data_end == take.csv_path.stat().st_size
    assert len(index.checkpoint_offset) == -(-index.rows // 37)
    assert np.all(np.diff(index.checkpoint_time) >= 0)
    assert index.frame_s == pytest.approx(0.01, rel=0.01)  # 100 Hz nodes
    # the same index whatever the piece size
    other = build_index(take.csv_path, checkpoint_rows=37)
    assert np.array_equal(other.checkpoint_offset, index.checkpoint_offset)
    assert np.array_equal(other.checkpoint_node_last, index.checkpoint_node_last)


def test_the_reader_shows_the_rows_of_any_time(take: SyntheticTake, whole: WholeTake) -> None:
    index = build_index(take.csv_path, checkpoint_rows=37, chunk_bytes=4096)
    reader = TakeReader(take.csv_path, index)
    rng = np.random.default_rng(3)
    jumps = list(rng.uniform(-0.5, DURATION_S + 0.5, 150))  # seeks, back and forth
    playback = list(np.arange(2.0, 4.0, 0.013))  # forward, reading each row once
    edges = [0.0, whole.shown_from[0], whole.shown_from[36], whole.shown_from[37],
             whole.shown_from[-1], 1e9]
    try:
        for t in [*jumps, *playback, *edges]:
            reader.move_to(float(t))
            frame = reader.frame()
            assert frame is not None
            i = whole.row_at(t)
            assert frame.row == i, t
            assert frame.last == whole.rows[i]
            assert frame.latest == whole.latest_at(t), t
            assert frame.shown_from == pytest.approx(whole.shown_from[i])
    finally:
        reader.close()


def test_a_seek_reads_a_few_hundred_rows_not_the_take(take: SyntheticTake) -> None:
    index = build_index(take.csv_path)  # 256 rows between checkpoints
    reader = TakeReader(take.csv_path, index)
    try:
        before = reader.rows_read
        reader.move_to(0.8 * DURATION_S)
        reader.move_to(0.3 * DURATION_S)
        read = reader.rows_read - before
    finally:
        reader.close()
    assert 0 < read <= 2 * (256 + len(NODES) + 1)
    assert read < take.rows / 10


def test_the_index_is_kept_beside_the_take_and_rebuilt_when_it_changes(
        take: SyntheticTake, tmp_path: Path) -> None:
    csv_path = copy_of(take, tmp_path)
    first = open_index(csv_path)
    assert first.built and first.saved
    assert index_path_for(csv_path) == tmp_path / f"{take.id}.index.npz"
    assert index_path_for(csv_path).is_file()
    again = open_index(csv_path)
    assert not again.built
    assert np.array_equal(again.index.checkpoint_offset, first.index.checkpoint_offset)
    assert again.index.header == first.index.header
    with csv_path.open("a", encoding="utf-8") as f:  # one more row: another file
        f.write(",".join(["13.0", *WholeTake.read(csv_path).rows[-1][1:]]) + "\n")
    rebuilt = open_index(csv_path)
    assert rebuilt.built
    assert rebuilt.index.rows == first.index.rows + 1
    index_path_for(csv_path).write_bytes(b"not an index")
    assert open_index(csv_path).built  # unreadable: built again


def test_a_cut_off_take_replays_up_to_its_last_full_row(take: SyntheticTake,
                                                        tmp_path: Path) -> None:
    csv_path = copy_of(take, tmp_path)
    data = csv_path.read_bytes()
    cut = data.rfind(b"\n", 0, len(data) // 2) + 40  # 40 bytes into a row
    csv_path.write_bytes(data[:cut])
    whole = WholeTake.read(csv_path)  # csv keeps the partial line if it has the fields
    full_rows = data[:cut].count(b"\n") - 1
    index = build_index(csv_path)
    assert index.rows == full_rows
    assert "cut off" in (index.incomplete or "")
    assert index.duration_s == pytest.approx(whole.shown_from[full_rows - 1])
    reader = TakeReader(csv_path, index)
    try:
        reader.move_to(1e9)
        frame = reader.frame()
        assert frame is not None and frame.row == full_rows - 1
    finally:
        reader.close()


def test_a_broken_row_ends_the_rows_there(take: SyntheticTake, tmp_path: Path) -> None:
    csv_path = copy_of(take, tmp_path)
    lines = csv_path.read_bytes().split(b"\n")
    lines[1001] = b"1.0,lower_chest,garbage"  # row 1001: too few fields
    csv_path.write_bytes(b"\n".join(lines))
    index = build_index(csv_path, chunk_bytes=8192)
    assert index.rows == 1000
    assert "row 1001" in (index.incomplete or "")
    lines[1001] = b"abc" + lines[1002][lines[1002].index(b","):]  # a time that is no number
    csv_path.write_bytes(b"\n".join(lines))
    assert build_index(csv_path).rows == 1000


def test_a_file_that_is_not_a_take_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "other.csv"
    path.write_text("a,b,c\n1,2,3\n", encoding="utf-8")
    with pytest.raises(TakeUnreadable, match="not a recording CSV"):
        build_index(path)
    empty = tmp_path / "empty.csv"
    empty.write_text("t,node,segment\n", encoding="utf-8")
    index = build_index(empty)
    assert index.rows == 0 and index.duration_s == 0.0


def test_the_pose_of_a_frame_is_the_recorded_one(take: SyntheticTake, whole: WholeTake
                                                 ) -> None:
    body = preset("five_node", height_m=1.75)
    index = build_index(take.csv_path)
    take_pose = TakePose(body, index.header)
    joint_names = [n for n, _ in take_pose.columns.joints]
    assert "right_elbow_flexion" in joint_names
    assert [n for n, _ in take_pose.columns.truth_joints] == joint_names  # simulated
    reader = TakeReader(take.csv_path, index)
    try:
        for t in (0.5, 4.25, 9.9):
            reader.move_to(t)
            frame = reader.frame()
            assert frame is not None
            snapshot = take_pose.snapshot(frame, seq=7, t=t, recording_id=take.id)
            message = snapshot.to_dict()
            assert message["source"] == "replay" and message["t"] == t
            assert message["recording_id"] == take.id
            truth = message["truth"]
            for segment, q in whole.q_person_at(t, prefix="truth_").items():
                assert same_rotation(truth["segments"][segment]["q_person"], q), segment
            true_angles = whole.joints_at(t, [f"truth_{n}" for n in joint_names])
            assert truth["joints"] == pytest.approx(
                {n.removeprefix("truth_"): v for n, v in true_angles.items()})
            recorded = whole.q_person_at(t)
            if t < CALIBRATED_AFTER_S:  # before the T-pose: the rest pose, angles 0
                assert recorded == {}
                assert all(abs(v) < 1e-9 for v in message["joints"].values())
            else:
                assert set(recorded) == set(body.segments)
                for segment, q in recorded.items():
                    assert same_rotation(message["segments"][segment]["q_person"], q)
                assert message["joints"] == pytest.approx(whole.joints_at(t, joint_names))
            row = whole.latest_at(t)["right_thigh"]
            seq, clock = row[whole.column("seq")], row[whole.column("node_time_us")]
            assert message["nodes"]["right_thigh"] == {  # empty cells: not sent
                "seq": int(seq) if seq else None, "node_time_us": int(clock) if clock else None}
    finally:
        reader.close()


def test_the_playhead_plays_at_its_speed_and_stops_at_the_end() -> None:
    clock = FakeClock()
    head = Playhead(10.0, clock=clock)
    head.play()
    clock.now += 2.0
    assert head.now() == pytest.approx(2.0)
    head.set_speed(4.0)
    clock.now += 1.0
    assert head.now() == pytest.approx(6.0)
    clock.now += 5.0
    assert head.now() == 10.0 and not head.playing  # paused at the end
    head.play()  # from the start again
    assert head.now() == 0.0 and head.playing
    head.pause()
    clock.now += 3.0
    assert head.now() == 0.0
    for bad in (0.2, 4.5, 0.0, float("nan"), float("inf")):
        with pytest.raises(InvalidReplayRequest, match="speed must be between 0.25 and 4"):
            head.set_speed(bad)
    for bad in (-0.1, 10.01, float("nan")):
        with pytest.raises(InvalidReplayRequest, match="t must be between 0 and 10.000 s"):
            head.seek(bad)


def test_marks_bound_playback() -> None:
    clock = FakeClock()
    head = Playhead(10.0, clock=clock)
    head.set_marks(2.0, 5.0)
    assert head.range == (2.0, 5.0)
    head.play()  # outside the marks: from the in mark
    assert head.now() == 2.0
    clock.now += 10.0
    assert head.now() == 5.0 and not head.playing  # paused at the out mark
    head.seek(8.0)
    head.play()
    assert head.now() == 2.0
    head.set_marks(None, 4.0)  # playing at 2: in range, goes on
    assert head.playing and head.range == (0.0, 4.0)
    clock.now += 1.0
    head.set_marks(3.5, None)  # playing at 3: before the new in mark: pauses there
    assert not head.playing and head.now() == pytest.approx(3.0)
    for start, end in ((5.0, 5.0), (6.0, 2.0), (None, 0.0), (10.0, None), (-1.0, None),
                       (None, 11.0)):
        with pytest.raises(InvalidReplayRequest):
            head.set_marks(start, end)
    assert head.range == (3.5, 10.0)  # unchanged by the refusals


def _started_player(take: SyntheticTake, *, rate_hz: float, **options: Any
                    ) -> tuple[Player, list[PoseSnapshot], threading.Event]:
    """A started player of ``take``, the snapshots it publishes, and an event set at
    each one."""
    index = build_index(take.csv_path)
    shown: list[PoseSnapshot] = []
    arrived = threading.Event()

    def publish(snapshot: PoseSnapshot) -> None:
        shown.append(snapshot)
        arrived.set()

    player = Player(take.id, TakeReader(take.csv_path, index),
                    TakePose(preset("five_node", height_m=1.75), index.header),
                    publish=publish, status="complete", note=None, rate_hz=rate_hz,
                    **options).start()
    return player, shown, arrived


def test_the_player_shows_frames_while_it_plays(take: SyntheticTake) -> None:
    index = build_index(take.csv_path)
    player, shown, arrived = _started_player(take, rate_hz=50.0)
    try:
        assert len(shown) == 1 and shown[0].t == 0.0  # the first frame, paused
        state = player.seek(6.0)
        assert shown[-1].t == 6.0 and state.t == 6.0 and not state.playing
        assert state.row == WholeTake.read(take.csv_path).row_at(6.0)
        player.set_speed(2.0)
        player.play()
        deadline = time.monotonic() + 20.0
        while not (len(shown) > 5 and shown[-1].t > 6.2):
            assert time.monotonic() < deadline, "no frames while playing"
            arrived.wait(0.5)
        times = [s.t for s in shown[2:]]
        assert times == sorted(times)
        assert len({s.seq for s in shown}) == len(shown)
        state = player.pause()
        assert not state.playing
        assert player.step(1).t == pytest.approx(state.t + index.frame_s)
        assert player.step(-3).t == pytest.approx(state.t - 2 * index.frame_s)
        with pytest.raises(InvalidReplayRequest, match="frames"):
            player.step(0)
        history = player.joint_history(2.0)
        assert len(history) == pytest.approx(41, abs=1)  # 20 Hz over 2 s
        assert history[-1].t <= player.state().t + 1e-6  # the state rounds to 1 us
        assert "right_elbow_flexion" in history[-1].joints
        assert "right_elbow_flexion" in (history[-1].truth or {})  # a simulated take
        assert player.running
    finally:
        player.close()
    assert not player.running  # its thread has ended: nothing more is shown


def test_the_end_noticed_by_a_state_shows_the_end_frame(take: SyntheticTake) -> None:
    """The playhead stops at the end of the take inside ``now()``; when a state (the
    panel's refresh, GET /api/replay) notices it before the thread's next frame, the end
    frame is shown then: the pose shown is the playhead's, not the tick before (a busy
    CI run's replay test read the pose of 10.897 s with the playhead at the end, 10.923)."""
    clock = FakeClock()
    # the thread's next frame 5 s (real) away
    player, shown, arrived = _started_player(take, rate_hz=0.2, clock=clock)
    try:
        duration = player.state().duration_s
        player.seek(duration - 0.05)
        arrived.clear()
        player.play()
        deadline = time.monotonic() + 20.0
        while len(shown) < 4:  # start, seek, play, then the thread's first frame
            assert time.monotonic() < deadline, "the thread showed no frame"
            arrived.wait(0.5)
        assert [s.t for s in shown[2:]] == pytest.approx([duration - 0.05] * 2)
        clock.now += 1.0  # past the end
        state = player.state()
        assert state.t == pytest.approx(duration) and not state.playing
        assert len(shown) == 5 and shown[-1].t == pytest.approx(duration)
    finally:
        player.close()


def test_the_json_of_a_synthetic_take_says_so(take: SyntheticTake) -> None:
    meta = json.loads(take.csv_path.with_suffix(".json").read_text(encoding="utf-8"))
    assert meta["synthetic"] and meta["status"] == "complete"
    assert meta["rows"] == take.rows
