"""A new user's first session (issue 21, "Done when"), walked in headless Chromium against
the app of ``make demo``'s defaults: ``create_app`` of a runtime with no node configured
(the in-process simulated person with its default sensors, hard and soft iron included)
and the scene hook, exactly what ``mocap serve`` builds.

ONE server and ONE page for the module (module-scoped fixtures): the tests run in file
order, each continuing the session where the previous one left it:

1. the page: the translucent preview with its banner "capture the T-pose", moving;
2. the T-pose on request: Capture asks the simulated subject, who takes the pose; the
   wizard says "Checking the calibration..." until the forward lean decides, then
   "Calibrated" (``body_check`` accepted);
3. a deliberately wrong T-pose (the subject fails to comply: on one leg, the right knee
   raised): captured, then refused with its reason on screen; the first calibration is
   back in force; Reset heading while the subject moves waits and is refused with the
   moving nodes named, and is taken at once when it holds still;
4. the magnetometer wizard: Fit is held back with plain words while the coverage is
   short (the early Fit), then Fit, Accept, Close: the sphere goes;
5. a take, stopped, selected; a second take started while the first is selected: the
   running one is selected; the panel's CSV download, the recordings page's CSV and JSON
   downloads (named by the take's id);
6. ``/docs`` and ``/redoc`` render their operations from the package (offline);
7. the calibrated skeleton moves (and the picture at 1280 x 800);
8. the server stops (Ctrl-C): the page says it is disconnected, until a server is back
   on the same address.

Screenshots go to ``test-artifacts/first_session_*.png`` only (docs/images is curated by
hand).
"""

from __future__ import annotations

import contextlib
import csv
import json
import re
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx
import pytest
from browser_support import (
    SCENE_PAGE,
    changed_fraction,
    chromium_page,
    dismiss_notifications,
    non_blank_fraction,
    notifications_hidden,
    require_chromium,
    saturated_fraction,
    save_screenshot,
    serve_in_thread,
    wait_for_screenshot,
    wait_for_webgl,
    wait_until,
)
from fastapi import FastAPI
from scene_support import click, scene_region
from wizards_support import fold_folder as fold

from ahrs_mocap.server.api.app import create_app
from ahrs_mocap.server.recording_format import recording_columns
from ahrs_mocap.server.runtime import Runtime
from ahrs_mocap.server.scene import recording_panel
from ahrs_mocap.server.scene.app_hook import attach_scene
from ahrs_mocap.server.scene.connection_banner import BANNER_ID, DISCONNECTED_TEXT
from ahrs_mocap.server.scene.live_scene import PREVIEW_BANNER
from ahrs_mocap.server.scene.tpose_wizard_flow import TposeStep
from ahrs_mocap.server.scene.viser_bridge import mount_viser, start_viser_server
from ahrs_mocap.server.settings import ServeSettings
from ahrs_mocap.server.simulation.simulated_person import TRUTH_QUATERNION_NAMES

pytestmark = pytest.mark.browser

#: A common laptop's viewport, CSS pixels (the size of the pictures in docs/images).
VIEWPORT = {"width": 1280, "height": 800}
#: Samples each take records at least (five nodes at 100 Hz: about two seconds).
MIN_TAKE_ROWS = 1000
#: Seconds the wizard's steps may take on a busy machine (the T-pose's verdict comes
#: about 14 s after the request: 1.5 s into the pose, the 10 s hold, the lean).
STEP_TIMEOUT_S = 90.0


@dataclass(slots=True)
class Session:
    base_url: str
    runtime: Runtime
    scene: Any  # server.scene.live_scene.LiveScene
    wizards: Any  # server.scene.wizards.WizardHandles
    data_dir: Path
    stack: contextlib.ExitStack  # closing it stops the server (the disconnected test)

    @property
    def sim(self) -> Any:
        return self.runtime.subject.simulation  # type: ignore[attr-defined]

    def phase(self) -> str:
        return str(self.sim.person.phase(self.sim.now()))

    def calibration(self) -> dict[str, Any]:
        reply = httpx.get(self.base_url + "/api/calibration", timeout=10.0)
        reply.raise_for_status()
        return dict(reply.json())


@pytest.fixture(scope="module")
def session(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Session]:
    require_chromium()
    data_dir = tmp_path_factory.mktemp("first-session")
    runtime = Runtime(ServeSettings(data_dir=data_dir))  # no nodes: the simulated person
    app = create_app(runtime, attach=[attach_scene])
    with contextlib.ExitStack() as stack:
        base_url = stack.enter_context(serve_in_thread(app))  # its lifespan runs the runtime
        yield Session(base_url=base_url, runtime=runtime, scene=app.state.scene,
                      wizards=app.state.wizards,
                      data_dir=data_dir, stack=stack)
    assert not runtime.running


@pytest.fixture(scope="module")
def page(session: Session) -> Iterator[Any]:
    with chromium_page(viewport=VIEWPORT) as browser_page:
        browser_page.goto(session.base_url + SCENE_PAGE)
        wait_for_webgl(browser_page)
        browser_page.get_by_role("button", name="Capture T-pose", exact=True).wait_for(
            timeout=120_000)
        yield browser_page


def see(page: Any, text: str, *, timeout_s: float = STEP_TIMEOUT_S) -> None:
    page.get_by_text(text, exact=False).first.wait_for(timeout=timeout_s * 1000)


# ------------------------------------------------------------------------------ 1. page


def test_1_the_page_is_a_moving_preview_that_asks_for_the_tpose(session: Session,
                                                                page: Any) -> None:
    assert not session.runtime.status().body_calibrated
    see(page, "Next: capture the T-pose")  # the status line says what to do
    # translucent, with the banner over the person's head (drawn in the 3D scene)
    assert session.scene.previewing and PREVIEW_BANNER.startswith("Preview: capture the T-pose")
    view = scene_region(page)
    dismiss_notifications(page)
    with notifications_hidden(page):  # only the scene may differ between the shots
        first = wait_for_screenshot(
            page, "first_session_1_preview", lambda png: non_blank_fraction(png, region=view)
            > 0.03, timeout_s=120, what="the preview to be drawn")
        wait_for_screenshot(
            page, "first_session_1_preview_moved",
            lambda png: changed_fraction(first, png, region=view) > 0.005,
            timeout_s=60, what="the preview's node axes to move")
    assert not [e for e in page.console_errors if "WebSocket" in e and "1002" in e]


# ------------------------------------------------------------------------------ 2. T-pose


def test_2_the_tpose_on_request_is_checked_then_accepted(session: Session, page: Any) -> None:
    assert session.calibration()["body_check"] is None
    click(page, "Capture T-pose")
    # the wizard asked the subject: it moves into the T-pose and holds it
    wait_until(lambda: session.phase() in ("transition", "tpose"), timeout_s=30,
               what="the subject to take the T-pose")
    wait_until(lambda: session.phase() == "tpose", timeout_s=30, what="the T-pose held")
    see(page, "Checking the calibration")
    state = session.calibration()  # in force meanwhile (the lean's heading may be in)
    assert state["body"] is not None and state["body_check"]["state"] in ("checking",
                                                                          "accepted")
    dismiss_notifications(page)
    with contextlib.suppress(Exception):  # for the picture only; the text re-renders
        page.get_by_text("T-pose calibration", exact=True).last.scroll_into_view_if_needed(
            timeout=5_000)
    save_screenshot(page, "first_session_2_checking")
    # the routine goes on into the forward lean: the heading, then the verdict
    see(page, "✓ Calibrated")
    see(page, "T-pose done", timeout_s=30)  # the status line
    state = session.calibration()
    assert state["body_check"]["state"] == "accepted", state["body_check"]
    assert state["body"]["method"] == "tpose+forward_pose"
    assert session.runtime.status().body_calibrated
    wait_until(lambda: "Next: capture the T-pose" not in page.evaluate(
        "() => document.body.innerText"), timeout_s=30, what="the preview's advice to go")
    assert not session.scene.previewing
    dismiss_notifications(page)
    save_screenshot(page, "first_session_2_calibrated")


def test_3_a_wrong_tpose_is_refused_with_its_reason(session: Session, page: Any) -> None:
    accepted = session.calibration()["body"]
    session.runtime.subject.fail_to_comply()
    click(page, "Capture the T-pose again")
    wait_until(lambda: session.phase() == "wrong_tpose", timeout_s=30,
               what="the subject to hold a wrong pose")
    see(page, "Checking the calibration")
    state = session.calibration()
    assert state["body"]["created"] != accepted["created"]  # captured: it held still
    see(page, "Calibration refused")
    see(page, "The right leg moved during the lean")  # the reason, on screen
    see(page, "capture again")
    state = session.calibration()
    check = state["body_check"]
    assert check["state"] == "refused"
    assert check["reason"].startswith("the right leg moved during the lean")
    # the refused capture is not in force: the accepted one is back (and on disk)
    assert state["body"]["created"] == accepted["created"]
    saved = json.loads((session.data_dir / "calibrations" / "body.json").read_text())
    assert saved["created"] == accepted["created"]
    dismiss_notifications(page)
    save_screenshot(page, "first_session_3_refused")


#: Phases of the routine in which no second is still (from the arm raises to the squat).
CONTINUOUS_MOTION = ("arm_raise", "elbow_flexion", "forearm_rotation", "trunk_rotation")
#: The reset's wait (10 s) starts in the first of them: at least 19 s of motion follow
#: (a busy machine may show the refusal seconds after the wait).
MOTION_START = CONTINUOUS_MOTION[0]


def test_3b_heading_reset_waits_refuses_while_moving_then_taken_when_still(
        session: Session, page: Any) -> None:
    before = session.calibration()["body"]
    wait_until(lambda: session.phase() == MOTION_START
               and session.runtime.body_calibration.tpose_status().moving_nodes,
               timeout_s=120, what=f"the subject moving in {MOTION_START}")
    moving_at = (session.sim.now(), time.monotonic())
    click(page, "Reset heading")
    clicked_at = (session.sim.now(), time.monotonic())
    # the page asks for stillness while the server waits (10 s); the phase is read when
    # the server refuses, not when the page shows it (seconds later on a busy machine)
    flow = session.wizards.tpose.flow
    asked: list[bool] = [False]
    refusal: list[tuple[str, float, float]] = []  # (phase, simulation s, host s) at it

    def refused() -> bool:
        if flow.step == TposeStep.RESET_REFUSED:
            refusal.append((session.phase(), session.sim.now(), time.monotonic()))
            return True
        asked[0] = asked[0] or page.get_by_text(
            "Heading reset: face the new forward and hold still").count() > 0
        return False

    wait_until(refused, timeout_s=60, what="the heading reset refused")
    phase, *refused_at = refusal[0]
    assert asked[0] and phase in CONTINUOUS_MOTION, (
        f"refused in {phase}: (simulation, host) s seen moving {moving_at}, "
        f"clicked {clicked_at}, refused {tuple(refused_at)}")
    see(page, "Heading reset refused", timeout_s=60)
    text = page.evaluate("() => document.body.innerText")
    assert "moving: " in text and "The heading in force is kept" in text
    assert session.calibration()["body"]["created"] == before["created"]
    dismiss_notifications(page)
    save_screenshot(page, "first_session_3b_reset_refused")
    # held still: the reset is taken at once, the mountings kept
    session.sim.hold_still()
    try:
        wait_until(lambda: session.runtime.body_calibration.tpose_status().ready,
                   timeout_s=30, what="the subject to be seen still")
        click(page, "Reset heading")
        see(page, "heading reset to where the subject faces", timeout_s=30)
        after = session.calibration()["body"]
        assert after["method"] == f"{before['method']}+heading_reset"
        assert after["nodes"] == before["nodes"] and after["created"] != before["created"]
    finally:
        session.sim.keep_moving()


# ------------------------------------------------------------------------------ 4. magnetometer


#: The page's text and whether its Fit button is disabled, read at one instant.
EARLY_LOOK = """() => {
    const fit = [...document.querySelectorAll('button')].find(
        b => b.innerText.trim() === 'Fit');
    return [document.body.innerText,
            fit !== undefined && (fit.disabled || fit.getAttribute('aria-disabled') === 'true')];
}"""


def test_4_magnetometer_wizard_early_fit_then_fit_accept_close(session: Session,
                                                               page: Any) -> None:
    runtime = session.runtime
    fold(page, "T-pose calibration")
    # (the demo's heading aids may have fitted a node in the background already: the
    # wizard's own calibration is what is checked)
    click(page, "Start collecting")

    def taken_in_hand() -> str | None:  # the flow asks the simulated person to take it off
        return next((n for n in runtime.nodes.names() if session.sim.in_hand(n)), None)

    wait_until(lambda: taken_in_hand() is not None, timeout_s=30,
               what="a node taken in the hand")
    node = taken_in_hand()
    assert node is not None
    # too early for a fit: the button waits for the target and says so in plain words
    # (one look at the page: the words and the button of the same refresh, however fast
    # the coverage grows on a busy machine)
    early: list[tuple[str, bool]] = []

    def too_early() -> bool:
        text, fit_disabled = page.evaluate(EARLY_LOOK)
        early[:] = [(text, fit_disabled)]
        return re.search(r"Turn it more: \d+ % of 60 %", text) is not None

    wait_until(too_early, timeout_s=30, what='"Turn it more: N % of 60 %"')
    assert early[0][1], "Fit is offered before the coverage target"
    sphere = session.wizards.mag._root
    assert sphere.visible  # the sphere of directions, in the scene
    see(page, "Enough directions", timeout_s=60)
    dismiss_notifications(page)
    save_screenshot(page, "first_session_4_collected")
    click(page, "Fit")
    see(page, "Good fit", timeout_s=60)
    rms = re.search(r"(\d+\.\d+) %", page.evaluate("() => document.body.innerText"))
    assert rms is not None and float(rms.group(1)) < 2.0
    save_screenshot(page, "first_session_4_fitted")
    click(page, "Accept")
    see(page, "accepted", timeout_s=30)
    info = runtime.nodes.info(node)
    assert info.mag_calibrated
    accepted = session.wizards.mag.flow.accept_report
    assert accepted is not None and accepted.node == node, accepted
    document = json.loads((session.data_dir / accepted.saved_to).read_text())
    assert document["node"] == info.identity == accepted.identity
    assert document["rms_error_percent"] < 2.0
    click(page, "Close")
    page.get_by_role("button", name="Close", exact=True).wait_for(state="hidden",
                                                                  timeout=15_000)
    # the sphere and its label go with the wizard; the calibration stays
    wait_until(lambda: not sphere.visible, timeout_s=15, what="the sphere to go")
    assert runtime.nodes.info(node).mag_calibrated
    wait_until(lambda: not session.sim.in_hand(node), timeout_s=15, what="the node back on")
    fold(page, "Magnetometer calibration")


# ------------------------------------------------------------------------------ 5. takes


def _record(session: Session, page: Any, *, rows: int, watch: bool) -> str:
    """A take of at least ``rows`` samples, started and stopped in the panel; ``watch``:
    the panel shows it running and selected meanwhile."""
    runtime = session.runtime
    click(page, "Start recording")
    wait_until(lambda: runtime.recordings.active is not None, timeout_s=30,
               what="the take to start")
    take_id = runtime.recordings.active.id
    if watch:
        see(page, "Recording ·", timeout_s=30)  # the panel's state line
        # the running take is the one selected: in the dropdown, and its details
        page.locator("input[value$=' · recording']").first.wait_for(timeout=30_000)
        see(page, take_id, timeout_s=30)
    wait_until(lambda: runtime.recordings.active.rows >= rows, timeout_s=60,
               what=f"{rows} recorded samples")
    click(page, "Stop recording")
    wait_until(lambda: runtime.recordings.info(take_id).status != "running", timeout_s=60,
               what="the take to stop and close")
    return take_id


def test_5_a_take_while_another_is_selected_and_its_downloads(
        session: Session, page: Any, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    runtime = session.runtime
    first = _record(session, page, rows=100, watch=False)
    # the first take, stopped, is the one selected (its label in the dropdown)
    label = recording_panel.take_label(runtime.recordings.info(first))
    page.locator(f"input[value='{label}']").first.wait_for(timeout=30_000)
    see(page, first, timeout_s=30)
    # a second take while the first is selected: the running one is selected
    second = _record(session, page, rows=MIN_TAKE_ROWS, watch=True)
    assert second != first
    info = runtime.recordings.info(second)
    assert info.status == "complete" and info.rows >= MIN_TAKE_ROWS
    dismiss_notifications(page)
    save_screenshot(page, "first_session_5_takes")
    # the panel downloads the selected take (the second)
    with page.expect_download(timeout=60_000) as download_info:
        click(page, "Download CSV")
    download = download_info.value
    assert download.suggested_filename == f"{second}.csv"
    path = tmp_path / download.suggested_filename
    download.save_as(path)
    with path.open(newline="", encoding="utf-8") as f:
        reader = csv.reader(f)
        header = next(reader)
        rows = list(reader)
    truth_names = [*TRUTH_QUATERNION_NAMES, *runtime.joint_names]
    assert header == recording_columns(runtime.joint_names, truth_names)
    assert len(rows) == info.rows and all(len(row) == len(header) for row in rows)
    assert {row[header.index("node")] for row in rows} == set(runtime.nodes.names())
    times = [float(row[0]) for row in rows]
    assert min(times) >= 0.0 and max(times) <= info.duration_s + 0.5
    joint = header.index("right_elbow_flexion")
    assert any(row[joint] for row in rows)  # joint angles: calibrated
    # the details' link streams the same file from disk (GET /api/recordings/ID.csv)
    with page.expect_download(timeout=60_000) as link_info:
        page.get_by_role("link", name="CSV file").first.click()
    linked = tmp_path / "linked.csv"
    link_info.value.save_as(linked)
    assert linked.read_bytes() == path.read_bytes()
    # a take over the panel's limit is not pushed through the websocket
    monkeypatch.setattr(recording_panel, "PANEL_DOWNLOAD_LIMIT_BYTES", 1024)
    click(page, "Download CSV")
    see(page, "Large take: use the CSV link", timeout_s=30)

    # the recordings page lists both; CSV and JSON download, named by the take's id
    recordings = page.context.new_page()
    try:
        recordings.goto(session.base_url + "/recordings")
        for take in (first, second):
            recordings.locator(f'tr[data-id="{take}"]').wait_for(timeout=30_000)
        row = recordings.locator(f'tr[data-id="{second}"]')
        cells = row.locator("td").all_inner_texts()
        assert re.sub(r"\D", "", cells[2]) == str(info.rows)  # samples
        assert "right upper arm" in cells[3]
        assert cells[4] == "complete"
        for name, ext in (("CSV", "csv"), ("JSON", "json")):
            with recordings.expect_download(timeout=30_000) as download:
                row.get_by_role("link", name=name).click()
            assert download.value.suggested_filename == f"{second}.{ext}"
            saved = Path(download.value.path()).read_text()
            if ext == "json":
                assert json.loads(saved)["id"] == second
            else:
                assert saved == path.read_text()
        assert recordings.url.endswith("/recordings")  # the page did not navigate away
        save_screenshot(recordings, "first_session_5_recordings_page")
    finally:
        recordings.close()


# ------------------------------------------------------------------------------ 6. /docs


def test_6_the_api_docs_render_their_operations(session: Session, page: Any) -> None:
    docs = page.context.new_page()
    try:
        docs.goto(session.base_url + "/docs")
        docs.locator(".opblock-summary-path", has_text="/api/recordings").first.wait_for(
            timeout=60_000)
        assert docs.locator(".opblock").count() >= 10
        docs.locator(".opblock-summary-path", has_text="/api/calibration").first.wait_for(
            timeout=10_000)
        save_screenshot(docs, "first_session_6_api_docs")
        docs.goto(session.base_url + "/redoc")
        docs.get_by_text("/api/recordings", exact=False).first.wait_for(
            state="attached", timeout=60_000)
    finally:
        docs.close()


# ------------------------------------------------------------------------------ 7. picture


def test_7_the_calibrated_skeleton_moves(session: Session, page: Any) -> None:
    """The coloured skeleton follows the subject; the first shot is the candidate for
    the README's picture (docs/images/app.png, copied by hand)."""
    view = scene_region(page)
    dismiss_notifications(page)
    with notifications_hidden(page):  # only the scene may differ between the shots
        first = wait_for_screenshot(
            page, "first_session_7_app",
            lambda png: saturated_fraction(png, region=view) > 0.003,
            timeout_s=60, what="the coloured, calibrated skeleton")
        assert non_blank_fraction(first, region=view) > 0.03
        seq = session.runtime.pose().seq
        # the shot that shows the move is the one asserted on
        second = wait_for_screenshot(
            page, "first_session_7_app_moved",
            lambda png: changed_fraction(first, png, region=view) > 0.01,
            timeout_s=60, what="the skeleton to move between two screenshots")
    assert non_blank_fraction(second, region=view) > 0.03
    assert session.runtime.pose().seq > seq


# ------------------------------------------------------------------------------ 8. Ctrl-C


def _banner_shown(page: Any) -> bool:
    return bool(page.evaluate(
        f"() => {{ const b = document.getElementById('{BANNER_ID}');"
        " return b !== null && getComputedStyle(b).display !== 'none'; }"))


def test_8_a_stopped_server_shows_as_disconnected_until_one_is_back(session: Session,
                                                                    page: Any) -> None:
    wait_until(lambda: page.evaluate(f"() => !!document.getElementById('{BANNER_ID}')"),
               timeout_s=30, what="the banner element")
    assert not _banner_shown(page)  # connected: no banner
    session.stack.close()  # the server stops, as after Ctrl-C
    assert not session.runtime.running
    wait_until(lambda: _banner_shown(page), timeout_s=30, what="the disconnected banner")
    assert page.locator(f"#{BANNER_ID}").inner_text() == DISCONNECTED_TEXT
    assert page.title().startswith("\u26a0 Disconnected")
    save_screenshot(page, "first_session_8_disconnected")
    # a server back on the same address: viser's client reconnects, the banner goes
    fresh, viser_server = FastAPI(), start_viser_server()
    try:
        mount_viser(fresh, viser_server)
        port = int(session.base_url.rsplit(":", 1)[1])
        with serve_in_thread(fresh, port=port):
            wait_until(lambda: not _banner_shown(page), timeout_s=60,
                       what="viser's client to reconnect and the banner to go")
            assert not page.title().startswith("\u26a0")
    finally:
        viser_server.stop()
