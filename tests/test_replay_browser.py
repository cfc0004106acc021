"""Replay in a real browser: record a take in the panel, replay it, play, pause, scrub to
the middle (the pose served is the CSV's row of that instant, and the skeleton drawn
is the same for the same instant), step a frame, change the speed, set in/out marks,
stop; Replay on the recordings page. One app (the simulated person of ``mocap serve``
with the scene) and one browser for the module; screenshots in ``test-artifacts/``
(``replay_*.png``)."""

from __future__ import annotations

import re
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from browser_support import (
    SCENE_PAGE,
    changed_fraction,
    chromium_page,
    dismiss_notifications,
    load_rgb,
    require_chromium,
    save_screenshot,
    serve_in_thread,
    wait_for_screenshot,
    wait_for_webgl,
    wait_until,
)
from replay_support import WholeTake, same_rotation
from scene_support import capture_tpose, click, scene_region
from wizards_support import fold_folder

from ahrs_mocap.server.api.app import create_app
from ahrs_mocap.server.runtime import Runtime
from ahrs_mocap.server.scene.app_hook import attach_scene
from ahrs_mocap.server.scene.live_scene import LiveScene
from ahrs_mocap.server.settings import ServeSettings

pytestmark = pytest.mark.browser

#: Two shots of the view are of the same skeleton when less than this fraction of it
#: changed (software rendering of a still scene is not always the same to the pixel).
SAME_VIEW = 0.001

#: Samples to record at least (five nodes at 100 Hz: about three seconds).
TAKE_ROWS = 1500


@dataclass
class ReplayApp:
    base_url: str
    runtime: Runtime
    scene: LiveScene
    take_id: str = ""


@pytest.fixture(scope="module")
def app(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ReplayApp]:
    require_chromium()
    runtime = Runtime(ServeSettings(data_dir=tmp_path_factory.mktemp("replay-browser")))
    served = create_app(runtime, attach=[attach_scene])
    with serve_in_thread(served) as base_url:
        capture_tpose(runtime)  # joint angles and segment orientations in the take
        yield ReplayApp(base_url=base_url, runtime=runtime, scene=served.state.scene)
    assert not runtime.running


@pytest.fixture(scope="module")
def page(app: ReplayApp) -> Iterator[Any]:
    with chromium_page(viewport={"width": 1100, "height": 760}) as browser_page:
        browser_page.goto(app.base_url + SCENE_PAGE)
        wait_for_webgl(browser_page)
        browser_page.get_by_role("button", name="Start recording", exact=True).wait_for(
            timeout=120_000)
        yield browser_page


def api(page: Any, app: ReplayApp, path: str) -> Any:
    reply = page.request.get(app.base_url + path)
    return reply.status, reply.json()


def replay_state(page: Any, app: ReplayApp) -> dict:
    status, body = api(page, app, "/api/replay")
    assert status == 200, body
    return body


def press(page: Any, label: str) -> None:
    """Click one button of a button group (Play, Pause, -1 frame, Set in, ...)."""
    page.get_by_role("button", name=label, exact=True).first.click()


def time_slider(page: Any) -> Any:
    return page.locator(".mantine-Slider-root").last


def scrub(page: Any, fraction: float) -> None:
    """Click the Time slider at ``fraction`` of its track (as a user drags there)."""
    slider = time_slider(page)
    slider.scroll_into_view_if_needed()
    box = slider.bounding_box()
    assert box is not None
    page.mouse.click(box["x"] + fraction * box["width"], box["y"] + 0.5 * box["height"])


def changed_box(png_a: Path, png_b: Path, *, region: tuple[slice, slice]) -> str:
    """Where two shots differ (rows and columns of the changed pixels within
    ``region``), for a failure message."""
    a, b = load_rgb(png_a)[region], load_rgb(png_b)[region]
    rows, cols = np.nonzero(np.abs(a - b).max(axis=-1) > 24)
    if len(rows) == 0:
        return "nowhere"
    return f"rows {rows.min()}-{rows.max()}, columns {cols.min()}-{cols.max()}"


def shot(page: Any, name: str) -> Path:
    """A screenshot with the pointer off the panel (no hint shown)."""
    page.mouse.move(5, 5)
    return save_screenshot(page, name)


def settled_shot(page: Any, app: ReplayApp, q_person: dict[str, np.ndarray], name: str,
                 *, region: tuple[slice, slice]) -> Path:
    """A shot of the skeleton of ``q_person`` ({segment: q}): once the scene has drawn
    that pose, the first shot of the view that is the same as the shot before it (the
    browser has shown the frame the server sent)."""

    def drawn() -> bool:
        pose = app.scene.last_drawn
        return pose is not None and all(
            same_rotation(pose.segments[segment].q_person, q) for segment, q in q_person.items())

    wait_until(drawn, timeout_s=30, what="the scene to draw the pose")
    previous = [shot(page, name).read_bytes()]

    def same_as_before(path: Path) -> bool:
        now = path.read_bytes()
        same = changed_fraction(previous[0], now, region=region) < SAME_VIEW
        previous[0] = now
        return same

    return wait_for_screenshot(page, name, same_as_before, timeout_s=60,
                               what="the view to settle")


def test_record_a_take_and_replay_it_from_the_panel(app: ReplayApp, page: Any) -> None:
    runtime = app.runtime
    click(page, "Start recording")
    wait_until(lambda: runtime.recordings.active is not None, timeout_s=30,
               what="the take to start")
    app.take_id = runtime.recordings.active.id
    wait_until(lambda: runtime.recordings.active.rows >= TAKE_ROWS, timeout_s=90,
               what=f"{TAKE_ROWS} recorded samples")
    click(page, "Stop recording")
    wait_until(lambda: runtime.recordings.active is None, timeout_s=30, what="the take to stop")
    page.get_by_text(app.take_id).first.wait_for(timeout=30_000)  # the take's details
    click(page, "Replay take")
    wait_until(lambda: api(page, app, "/api/replay")[0] == 200, timeout_s=30,
               what="the replay to start")
    state = replay_state(page, app)
    assert state["recording_id"] == app.take_id and not state["playing"]
    assert state["t"] == 0.0 and state["duration_s"] > 2.0
    # the status line: "Replay <id> 0:00 / 0:03"
    page.get_by_text(f"Replay {app.take_id} 0:00 / ").first.wait_for(timeout=30_000)
    page.get_by_text("Time (s)").first.wait_for(timeout=30_000)
    _, pose = api(page, app, "/api/pose")
    assert pose["source"] == "replay" and pose["recording_id"] == app.take_id
    for folder in ("Nodes", "Magnetometer calibration", "T-pose calibration"):
        fold_folder(page, folder)  # the status line, Recording and Replay in view
    dismiss_notifications(page)
    shot(page, "replay_opened")


def test_play_and_pause(app: ReplayApp, page: Any) -> None:
    press(page, "Play")
    wait_until(lambda: replay_state(page, app)["t"] > 0.8, timeout_s=30,
               what="the replay to play")
    assert replay_state(page, app)["playing"]
    _, pose = api(page, app, "/api/pose")
    assert pose["source"] == "replay" and pose["t"] > 0.0
    page.get_by_text("playing at 1x").first.wait_for(timeout=30_000)
    shot(page, "replay_playing")
    # the status line at the top of the panel: "Replay <id> 0:01 / 0:07"
    status = page.get_by_text(re.compile(rf"Replay {app.take_id} \d+:\d\d / \d+:\d\d")).first
    status.scroll_into_view_if_needed()
    shot(page, "replay_status_line")
    press(page, "Pause")
    wait_until(lambda: not replay_state(page, app)["playing"], timeout_s=30,
               what="the replay to pause")
    paused = replay_state(page, app)["t"]
    assert replay_state(page, app)["t"] == paused
    assert api(page, app, "/api/pose")[1]["t"] == pytest.approx(paused, abs=1e-6)
    page.get_by_text("paused").first.wait_for(timeout=30_000)


def test_scrub_to_the_middle_shows_that_instant(app: ReplayApp, page: Any, tmp_path: Path
                                                ) -> None:
    duration = replay_state(page, app)["duration_s"]
    scrub(page, 0.5)
    try:
        wait_until(lambda: abs(replay_state(page, app)["t"] - 0.5 * duration)
                   < 0.12 * duration, timeout_s=30, what="the playhead in the middle")
    except AssertionError as exc:  # say where it was and what the panel shows
        shot(page, "replay_scrub_missed")
        raise AssertionError(f"{exc}: playhead at {replay_state(page, app)['t']:.3f} s of "
                             f"{duration:.3f} s (test-artifacts/replay_scrub_missed.png)"
                             ) from None
    state = replay_state(page, app)
    t = state["t"]
    # the pose served is the CSV row of that instant
    reply = page.request.get(f"{app.base_url}/api/recordings/{app.take_id}.csv")
    csv_path = tmp_path / "take.csv"
    csv_path.write_bytes(reply.body())
    whole = WholeTake.read(csv_path)
    _, pose = api(page, app, "/api/pose")
    assert pose["t"] == pytest.approx(t, abs=1e-6) and pose["source"] == "replay"
    assert state["row"] == whole.row_at(t)
    joints = app.runtime.joint_names
    recorded = whole.joints_at(t, joints)
    assert set(recorded) == set(joints)  # calibrated: every joint angle recorded
    assert pose["joints"] == pytest.approx(recorded, abs=1e-9)
    q_recorded = whole.q_person_at(t)
    assert set(q_recorded) == set(app.runtime.nodes.segment_of.values())
    for segment, q in q_recorded.items():
        assert same_rotation(pose["segments"][segment]["q_person"], q), segment
    # the skeleton drawn: another instant looks different, the same instant the same
    view = scene_region(page)
    dismiss_notifications(page)
    wait_until(lambda: page.get_by_text(f"Replay {app.take_id}").count() > 0, timeout_s=30,
               what="the status line")
    middle = settled_shot(page, app, q_recorded, "replay_scrubbed_middle", region=view)
    page.request.post(f"{app.base_url}/api/replay/seek", data={"t": 0.1 * duration})
    wait_for_screenshot(page, "replay_scrubbed_early",
                        lambda shot: changed_fraction(middle, shot, region=view) > 0.003,
                        timeout_s=60, what="the skeleton of another instant")
    page.request.post(f"{app.base_url}/api/replay/seek", data={"t": t})
    closest: list[tuple[float, str]] = []  # (fraction changed, where) of every shot

    def same_as_middle(shot: Path) -> bool:
        fraction = changed_fraction(middle, shot, region=view)
        closest.append((fraction, changed_box(middle, shot, region=view)))
        return fraction < SAME_VIEW

    try:
        wait_for_screenshot(page, "replay_scrubbed_back", same_as_middle, timeout_s=60,
                            what="the skeleton of the middle again")
    except AssertionError as exc:  # say what still differed, and where
        fraction, box = min(closest)
        raise AssertionError(f"{exc}; the closest of {len(closest)} shots differed in "
                             f"{100 * fraction:.2f} % of the view, {box}; the playhead "
                             f"{replay_state(page, app)['t']:.3f} s (asked {t:.3f})") from None


def test_step_speed_and_marks(app: ReplayApp, page: Any) -> None:
    before = replay_state(page, app)
    press(page, "+1 frame")
    wait_until(lambda: replay_state(page, app)["t"] > before["t"], timeout_s=30,
               what="one frame forward")
    stepped = replay_state(page, app)
    assert stepped["t"] == pytest.approx(before["t"] + before["frame_s"], abs=1e-5)
    assert not stepped["playing"]
    press(page, "-1 frame")
    wait_until(lambda: replay_state(page, app)["t"] < stepped["t"], timeout_s=30,
               what="one frame back")
    page.locator("input[value='1x']").first.click()  # the Speed dropdown
    page.get_by_role("option", name="2x", exact=True).click()
    wait_until(lambda: replay_state(page, app)["speed"] == 2.0, timeout_s=30,
               what="speed 2x")
    press(page, "Set in")
    wait_until(lambda: replay_state(page, app)["start"] is not None, timeout_s=30,
               what="the in mark")
    start = replay_state(page, app)["start"]
    assert start == pytest.approx(before["t"], abs=1e-6)
    # the slider is built again with its "in" mark: scrub on the new one
    page.locator(".mantine-Slider-markLabel", has_text=re.compile(r"^in$")).first.wait_for(
        timeout=30_000)
    scrub(page, 0.8)
    wait_until(lambda: replay_state(page, app)["t"] > start + 0.2, timeout_s=30,
               what="the playhead after the in mark")
    press(page, "Set out")
    wait_until(lambda: replay_state(page, app)["end"] is not None, timeout_s=30,
               what="the out mark")
    state = replay_state(page, app)
    assert state["start"] == start and state["end"] == pytest.approx(state["t"], abs=1e-6)
    page.get_by_text(re.compile(r"In \d+:\d\d\.\d\d · Out \d+:\d\d\.\d\d")).first.wait_for(
        timeout=30_000)
    # the marks feed the exports: the OpenSim link of the marked range has its frames
    # the link of both marks (the one of the in mark alone is there since "Set in")
    sto = page.locator(f'a[data-format="sto"][href*="start={state["start"]:.6f}"]'
                       f'[href*="end={state["end"]:.6f}"]').first
    sto.wait_for(state="attached", timeout=30_000)
    reply = page.request.get(app.base_url + str(sto.get_attribute("href")))
    assert reply.status == 200, reply.text()
    lines = reply.text().splitlines()
    frames = lines[lines.index("endheader") + 2:]
    span = state["end"] - state["start"]
    assert len(frames) == int(span * 100.0 + 1e-6) + 1  # 100 Hz from the in to the out mark
    assert float(frames[0].split("\t")[0]) == 0.0
    press(page, "Play")  # at the out mark: plays the marked range from the in mark, at 2x
    wait_until(lambda: not replay_state(page, app)["playing"]
               and replay_state(page, app)["t"] == state["end"], timeout_s=60,
               what="playback to stop at the out mark")
    dismiss_notifications(page)
    shot(page, "replay_marks")


def test_stop_goes_back_to_live(app: ReplayApp, page: Any) -> None:
    click(page, "Stop replay")
    wait_until(lambda: api(page, app, "/api/replay")[0] == 404, timeout_s=30,
               what="the replay to stop")
    wait_until(lambda: api(page, app, "/api/pose")[1]["source"] == "live", timeout_s=30,
               what="the live pose")
    page.get_by_text("No replay.").first.wait_for(timeout=30_000)
    wait_until(lambda: page.get_by_text(f"Replay {app.take_id}").count() == 0, timeout_s=30,
               what="the status line without the replay")
    shot(page, "replay_stopped")


def test_replay_from_the_recordings_page(app: ReplayApp, page: Any) -> None:
    recordings = page.context.new_page()
    try:
        recordings.goto(app.base_url + "/recordings")
        row = recordings.locator(f'tr[data-id="{app.take_id}"]')
        row.wait_for(timeout=30_000)
        save_screenshot(recordings, "replay_recordings_page")
        with recordings.expect_navigation(timeout=30_000):
            row.get_by_role("button", name="Replay").click()
        assert recordings.url.rstrip("/") == app.base_url
        assert replay_state(page, app)["recording_id"] == app.take_id
    finally:
        recordings.close()
        page.request.post(f"{app.base_url}/api/replay/stop")
