"""The replay's scene pieces without a browser: the joint plot follows a replay (and
shows the take's window before the playhead after a seek), the status line and the
Replay folder's texts."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from replay_support import WholeTake

from ahrs_mocap.fusion.body import preset
from ahrs_mocap.server.bench.synthetic_take import SyntheticTake, write_synthetic_take
from ahrs_mocap.server.pose_publisher import PosePublisher
from ahrs_mocap.server.recording_store import RecordingStore
from ahrs_mocap.server.replay.player import ReplayState
from ahrs_mocap.server.replay.service import ReplayService
from ahrs_mocap.server.scene.joint_plot import JointPlot
from ahrs_mocap.server.scene.replay_panel import (
    RANGE_COLOUR,
    DisplayedPoseSource,
    export_links,
    marks_text,
    on_step,
    replay_status,
    state_text,
    timeline_html,
)
from ahrs_mocap.server.scene.status_line import format_status


@pytest.fixture(scope="module")
def take(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, SyntheticTake]:
    data_dir = tmp_path_factory.mktemp("replay-panel")
    return data_dir, write_synthetic_take(data_dir, duration_s=16.0, calibrated_from_s=0.5)


def test_the_joint_plot_follows_a_replay(viser_server, take: tuple[Path, SyntheticTake]
                                         ) -> None:
    data_dir, synthetic = take
    body = preset("five_node", height_m=1.75)
    service = ReplayService(RecordingStore(data_dir), body=body, live=PosePublisher())
    joint_names = [n for n in WholeTake.read(synthetic.csv_path).header[22:]
                   if not n.startswith("truth_")]
    source = DisplayedPoseSource(joint_names, service)
    plot = JointPlot(viser_server, source, history=source.history, window_s=10.0)
    whole = WholeTake.read(synthetic.csv_path)
    try:
        plot.sample()  # the live pose before any update: nothing to add
        assert len(plot.history) == 0
        service.open(synthetic.id)
        service.seek(12.0)
        plot.sample()
        t, (flexion,) = plot.history.curves(["right_elbow_flexion"], truth=False)
        # the take's last 10 s up to the playhead, 20 samples a second
        assert len(t) == pytest.approx(201, abs=2)
        assert t[0] == pytest.approx(-10.0, abs=0.06) and t[-1] == 0.0
        assert flexion[-1] == pytest.approx(whole.joints_at(12.0, joint_names)[
            "right_elbow_flexion"])
        assert flexion[0] == pytest.approx(whole.joints_at(2.0, joint_names)[
            "right_elbow_flexion"], abs=1e-6)
        assert np.isfinite(flexion).all()
        service.seek(3.0)  # back: the window before 3 s only
        plot.sample()
        t, _ = plot.history.curves(["right_elbow_flexion"], truth=False)
        assert t[0] == pytest.approx(-3.0, abs=0.06) and len(t) == pytest.approx(61, abs=2)
        service.seek(3.05)  # a small step on: added, the history kept
        plot.sample()
        assert len(plot.history) == len(t) + 1
        plot.push()
        service.stop()
        plot.sample()  # live again: the live pose has none yet, the history is kept
        assert source.pose().source == "live"
    finally:
        plot.close()
        service.close()


def state(**changes: object) -> ReplayState:
    values: dict[str, object] = dict(
        recording_id="20261217-120000-abcd", duration_s=65.4, t=12.345, playing=False,
        speed=1.0, start=None, end=None, frame_s=0.01, rows=32_700, row=6000,
        status="complete", interrupted=False, note=None)
    values.update(changes)
    return ReplayState(**values)  # type: ignore[arg-type]


def test_the_status_line_and_the_folder_say_where_the_replay_is() -> None:
    assert replay_status(None) is None
    assert replay_status(state()) == "20261217-120000-abcd 0:12 / 1:05"
    line = format_status(nodes_connected=5, nodes_total=5, replay=replay_status(state()))
    assert line.startswith("**Replay** 20261217-120000-abcd 0:12 / 1:05 · **Nodes** 5/5")
    assert "paused" in state_text(state())
    assert "playing at 2x" in state_text(state(playing=True, speed=2.0))
    cut = state_text(state(interrupted=True, note="This take was interrupted: ..."))
    assert "**Note:** This take was interrupted" in cut
    assert "Set in" in marks_text(state())
    assert marks_text(state(start=5.2, end=40.0)) == (
        "**In** 0:05.20 · **Out** 0:40.00 (34.80 s)")
    assert marks_text(state(start=5.2)).startswith("**In** 0:05.20 · **Out** 1:05.40")
    bar = timeline_html(state(start=6.54, end=32.7, t=13.08))
    assert "left:10.0%;width:40.0%" in bar and "left:calc(20.0% - 1px)" in bar
    assert RANGE_COLOUR in bar and RANGE_COLOUR not in timeline_html(state())  # no marks
    assert export_links(state()) == ""  # no marks: the Recording folder's exports
    links = export_links(state(start=5.2, end=40.0))
    for ext in ("bvh", "sto", "c3d"):
        assert (f'href="/api/recordings/20261217-120000-abcd.{ext}?start=5.200000'
                f'&end=40.000000"') in links
    assert "?end=40.000000" in export_links(state(end=40.0))
    assert on_step(2.14751, 0.01, 65.4) == 2.15
    assert on_step(70.0, 0.01, 65.4) == 65.4 and on_step(-1.0, 0.01, 65.4) == 0.0


def test_a_scrub_is_not_undone_by_a_refresh_before_its_seek(
        viser_server, take: tuple[Path, SyntheticTake]) -> None:
    """viser applies a user's slider value on its event loop and runs the callback after;
    a refresh in between wrote the old playhead back, and the seek then read that (the
    browser test's scrub once stayed where it was on a busy CI machine). The refresh now
    leaves a slider the user just moved alone until its seek lands (at most
    ``SCRUB_HOLD_S``), and the callback reads the value on the loop."""
    import asyncio
    import time
    from types import SimpleNamespace

    from ahrs_mocap.server.runtime import Runtime
    from ahrs_mocap.server.scene.recording_panel import RecordingPanel
    from ahrs_mocap.server.scene.replay_panel import SCRUB_HOLD_S, ReplayPanel
    from ahrs_mocap.server.settings import ServeSettings

    data_dir, synthetic = take
    runtime = Runtime(ServeSettings(data_dir=data_dir))
    recording = RecordingPanel(viser_server, runtime.recording)
    panel = ReplayPanel(viser_server, runtime.replay, recording=recording, order=10.0)
    try:
        runtime.replay.open(synthetic.id)
        runtime.replay.seek(2.0)
        panel.refresh()
        assert panel.time.value == 2.0

        def user_moves_slider_to(t: float, *, seconds_ago: float = 0.0) -> None:
            # what viser's _handle_gui_updates does with a client's GuiUpdateMessage
            panel.time._impl.value = t
            panel.time._impl.update_timestamp = time.time() - seconds_ago

        user_moves_slider_to(8.0)
        panel.refresh()  # the refresh thread runs before the thread that would seek
        assert panel.time.value == 8.0
        assert runtime.replay.current().t == 2.0
        client_event = SimpleNamespace(client=object(), client_id=1, target=panel.time)
        asyncio.run(panel._on_scrub(client_event))
        assert runtime.replay.current().t == pytest.approx(8.0)
        runtime.replay.seek(3.0)  # the seek landed: the slider follows the playhead again
        panel.refresh()
        assert panel.time.value == 3.0
        # a move whose seek never came is left alone only for SCRUB_HOLD_S
        user_moves_slider_to(9.0, seconds_ago=SCRUB_HOLD_S + 0.1)
        panel.refresh()
        assert panel.time.value == 3.0
        # a move by the server itself (no client) is not a scrub
        server_event = SimpleNamespace(client=None, client_id=None, target=panel.time)
        asyncio.run(panel._on_scrub(server_event))
        assert runtime.replay.current().t == 3.0
    finally:
        runtime.replay.close()
        recording.close()
