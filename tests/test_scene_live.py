"""The live skeleton: mesh geometry, batched updates, the display loop, and a real browser."""

from __future__ import annotations

import threading
import time
from typing import Any

import numpy as np
import pytest
from browser_support import (
    SCENE_PAGE,
    changed_fraction,
    chromium_page,
    dismiss_notifications,
    non_blank_fraction,
    notifications_hidden,
    saturated_fraction,
    save_screenshot,
    serve_in_thread,
    wait_for_screenshot,
    wait_for_webgl,
    wait_until,
)
from fastapi import FastAPI

from ahrs_mocap.fusion import quaternion as quat
from ahrs_mocap.fusion.body import PAPER_NODE_SEGMENTS, preset
from ahrs_mocap.fusion.pose import solve_pose
from ahrs_mocap.fusion.synthetic_motion import SyntheticPerson
from ahrs_mocap.server.scene.display_loop import UNWATCHED_POLL_S
from ahrs_mocap.server.scene.live_scene import LiveScene
from ahrs_mocap.server.scene.scene_framing import rest_pose_of
from ahrs_mocap.server.scene.skeleton_meshes import (
    SIDE_PALETTE,
    UNINSTRUMENTED_GREY,
    SkeletonLayout,
    segment_shapes,
    unit_limb_mesh,
    unit_sphere_mesh,
)
from ahrs_mocap.server.scene.status_line import format_status
from ahrs_mocap.server.scene.viser_bridge import mount_viser

viser = pytest.importorskip("viser")
from viser._scene_handles import SceneNodeHandle  # noqa: E402  (the setter spy's target)

FULL_BODY = preset("full_body")
FIVE_NODE = preset("five_node")



def _instance_vertices(layout: SkeletonLayout, pose: Any, name: str) -> np.ndarray:
    """World vertices (V, 3) of one segment's limb instance, as the client draws it."""
    q = np.array([pose.segments[n].q_person for n in layout.names])
    p = np.array([pose.segments[n].position for n in layout.names])
    wxyz, positions = layout.limb_transforms(q, p)
    i = layout.names.index(name)
    local = unit_limb_mesh().vertices.astype(float) * layout.scales[i]
    return positions[i] + quat.rotate(wxyz[i], local)


# ---- meshes -------------------------------------------------------------------------


def test_unit_limb_mesh_is_watertight_and_one_across() -> None:
    limb = unit_limb_mesh().to_trimesh()
    assert limb.is_watertight and limb.is_winding_consistent and limb.volume > 0
    lo, hi = limb.bounds
    np.testing.assert_allclose([lo[2], hi[2]], [0.0, 1.0], atol=1e-9)
    np.testing.assert_allclose(hi[:2] - lo[:2], [1.0, 1.0], atol=0.01)
    assert unit_limb_mesh() is unit_limb_mesh()  # cached
    sphere = unit_sphere_mesh().to_trimesh()
    np.testing.assert_allclose(np.linalg.norm(sphere.vertices, axis=1), 1.0, atol=1e-9)


def test_limbs_span_their_joints_at_rest() -> None:
    shapes = segment_shapes(FULL_BODY, instrumented=PAPER_NODE_SEGMENTS)
    layout = SkeletonLayout(shapes)
    rest = rest_pose_of(FULL_BODY)
    positions = FULL_BODY.rest_positions()
    for name in ("right_thigh", "right_shank", "left_upper_arm", "lower_chest", "head"):
        seg = FULL_BODY.segments[name]
        vertices = _instance_vertices(layout, rest, name)
        proximal, distal = positions[name], positions[name] + seg.distal_offset_m
        np.testing.assert_allclose(vertices[:, 2].max(), max(proximal[2], distal[2]), atol=1e-6)
        np.testing.assert_allclose(vertices[:, 2].min(), min(proximal[2], distal[2]), atol=1e-6)
        centre = vertices.mean(axis=0)
        np.testing.assert_allclose(centre[:2], (0.5 * (proximal + distal))[:2], atol=0.01)
    # The feet stand on the floor, heel behind the ankle, toes forward.
    foot = _instance_vertices(layout, rest, "right_foot")
    assert abs(foot[:, 2].min()) < 0.005
    ankle = positions["right_foot"]
    assert foot[:, 0].min() < ankle[0] - 0.04 and foot[:, 0].max() > ankle[0] + 0.15
    # The trunk is wider (y) than deep (x); the forearm is round.
    chest = _instance_vertices(layout, rest, "lower_chest")
    assert np.ptp(chest[:, 1]) > 1.3 * np.ptp(chest[:, 0])
    forearm = _instance_vertices(layout, rest, "right_forearm")
    np.testing.assert_allclose(np.ptp(forearm[:, 0]), np.ptp(forearm[:, 1]), rtol=0.02)


def test_limbs_follow_the_segment_orientation() -> None:
    layout = SkeletonLayout(segment_shapes(FULL_BODY, instrumented=()))
    # Right elbow flexed 90 degrees: the forearm points forward (+x) from the elbow.
    flexed = quat.from_axis_angle([0.0, 1.0, 0.0], -np.pi / 2)
    pose = solve_pose(FULL_BODY, {"right_forearm": flexed})
    vertices = _instance_vertices(layout, pose, "right_forearm")
    elbow = pose.segments["right_forearm"].position
    length = FULL_BODY.segments["right_forearm"].length_m
    np.testing.assert_allclose(vertices[:, 0].max() - elbow[0], length, atol=1e-6)
    assert np.ptp(vertices[:, 2]) < 0.1


def test_instrumented_segments_take_the_palette_others_grey() -> None:
    shapes = segment_shapes(FULL_BODY, instrumented=PAPER_NODE_SEGMENTS)
    right = set(SIDE_PALETTE["right"])
    for name, shape in shapes.items():
        if name in PAPER_NODE_SEGMENTS:
            assert shape.instrumented and shape.colour != UNINSTRUMENTED_GREY
            if name.startswith("right_"):
                assert shape.colour in right
        else:
            assert not shape.instrumented and shape.colour == UNINSTRUMENTED_GREY
    layout = SkeletonLayout(shapes)
    assert "pelvis" not in layout.joint_names  # no ball at the root
    assert len(layout.joint_names) == len(FULL_BODY.segments) - 1


def test_taller_people_get_bigger_limbs() -> None:
    small = segment_shapes(preset("full_body", height_m=1.50), instrumented=())
    tall = segment_shapes(preset("full_body", height_m=2.00), instrumented=())
    ratio = tall["right_thigh"].extent_m[0] / small["right_thigh"].extent_m[0]
    np.testing.assert_allclose(ratio, 2.0 / 1.5, rtol=1e-6)


# ---- LiveScene ----------------------------------------------------------------------


class _SetterSpy:
    """Counts every property update a scene-node handle queues for the clients."""

    def __init__(self, monkeypatch: pytest.MonkeyPatch) -> None:
        self.calls: list[tuple[str, str]] = []
        original = SceneNodeHandle._queue_update
        spy = self

        def counting(handle: SceneNodeHandle, name: str, value: Any) -> None:
            spy.calls.append((handle.name, name))
            original(handle, name, value)

        monkeypatch.setattr(SceneNodeHandle, "_queue_update", counting)

    def take(self) -> list[tuple[str, str]]:
        calls, self.calls = self.calls, []
        return calls


@pytest.mark.parametrize("body", [FULL_BODY, FIVE_NODE], ids=["full_body", "five_node"])
def test_one_batched_call_per_array_per_frame(viser_server, monkeypatch, body) -> None:
    person = SyntheticPerson(body, tpose_hold_s=2.0)
    scene = LiveScene(viser_server, body, instrumented=PAPER_NODE_SEGMENTS, spare_nodes=["spare_1"])
    spy = _SetterSpy(monkeypatch)
    start, end = person.phase_window("arm_raise")
    for k, t in enumerate(np.linspace(start + 1.0, end - 1.0, 10)):
        scene.update(person.pose(float(t)))
        calls = spy.take()
        expected = [
            ("/skeleton/limbs", "batched_wxyzs"),
            ("/skeleton/limbs", "batched_positions"),
            ("/skeleton/joints", "batched_positions"),
        ]
        assert calls == expected, f"frame {k}: {calls}"
    # With the truth, the ghost appears and adds its two arrays.
    t = float(np.mean(person.phase_window("squat")))
    assert not scene._ghost.visible
    scene.update(person.pose(t), truth=person.pose(t + 0.1))
    assert scene._ghost.visible
    spy.take()
    scene.update(person.pose(t + 0.2), truth=person.pose(t + 0.3))
    assert spy.take() == [
        ("/skeleton/limbs", "batched_wxyzs"),
        ("/skeleton/limbs", "batched_positions"),
        ("/skeleton/joints", "batched_positions"),
        ("/ghost/limbs", "batched_wxyzs"),
        ("/ghost/limbs", "batched_positions"),
    ]
    # The same pose again changes nothing, so nothing is sent.
    pose = person.pose(t + 0.4)
    scene.update(pose)
    spy.take()
    scene.update(pose)
    assert spy.take() == []
    assert scene.frames_drawn == 14


def test_node_axes_and_spare_nodes_are_batched(viser_server, monkeypatch) -> None:
    scene = LiveScene(
        viser_server,
        FULL_BODY,
        instrumented=PAPER_NODE_SEGMENTS,
        spare_nodes=["spare_1", "spare_2"],
        show_node_axes=True,
    )
    spy = _SetterSpy(monkeypatch)
    q = quat.from_axis_angle([0.0, 0.0, 1.0], 0.3)
    axes = {name: q for name in (*PAPER_NODE_SEGMENTS, "spare_1", "spare_2")}
    pose = solve_pose(FULL_BODY, {"right_forearm": q})
    scene.update(pose, node_axes=axes)
    names = [name for name, _ in spy.take()]
    assert names.count("/skeleton/node_axes") == 2  # orientations + positions
    assert names.count("/spare_nodes/axes") == 1  # orientations only; slots are fixed
    np.testing.assert_allclose(scene._spare_axes.batched_wxyzs, np.tile(q, (2, 1)), atol=1e-6)


def test_bad_inputs_are_refused(viser_server) -> None:
    with pytest.raises(ValueError, match="not in the body"):
        LiveScene(viser_server, FIVE_NODE, instrumented=["left_foot"])
    with pytest.raises(ValueError, match="spare nodes"):
        LiveScene(viser_server, FIVE_NODE, instrumented=[], spare_nodes=["right_shank"])
    scene = LiveScene(viser_server, FULL_BODY, instrumented=PAPER_NODE_SEGMENTS)
    with pytest.raises(ValueError, match="no segment"):
        scene.update(solve_pose(FIVE_NODE, {}))
    with pytest.raises(ValueError, match="rate_hz"):
        scene.start_display_loop(lambda: (None, None), rate_hz=0)


def test_status_line(viser_server) -> None:
    scene = LiveScene(viser_server, FIVE_NODE, instrumented=PAPER_NODE_SEGMENTS)
    assert scene.status.content == format_status(nodes_connected=0, nodes_total=5)
    scene.set_status(nodes_connected=4, nodes_total=5, recording="take-2 0:12", filter_name="vqf")
    assert scene.status.content == (
        "**Nodes** 4/5 connected · **Recording** take-2 0:12 · **Filter** vqf"
    )


def test_display_loop_draws_only_new_poses(viser_server) -> None:
    scene = LiveScene(viser_server, FULL_BODY, instrumented=PAPER_NODE_SEGMENTS)
    person = SyntheticPerson(FULL_BODY)
    lock = threading.Lock()
    current: dict[str, Any] = {"pose": None}
    calls = {"n": 0}

    def get_pose() -> tuple[Any, Any]:
        with lock:
            calls["n"] += 1
            return current["pose"], None

    scene.start_display_loop(get_pose, rate_hz=60)
    try:
        with pytest.raises(RuntimeError, match="already running"):
            scene.start_display_loop(get_pose)
        wait_until(lambda: calls["n"] >= 5, timeout_s=20, what="the loop to poll")
        assert scene.frames_drawn == 0  # no pose yet
        with lock:
            current["pose"] = person.pose(1.0)
        wait_until(lambda: scene.frames_drawn == 1, timeout_s=20, what="one frame")
        polled = calls["n"]
        wait_until(lambda: calls["n"] >= polled + 5, timeout_s=20, what="more polls")
        assert scene.frames_drawn == 1  # the same pose is not sent again
        with lock:
            current["pose"] = person.pose(2.0)
        wait_until(lambda: scene.frames_drawn == 2, timeout_s=20, what="the next frame")
    finally:
        scene.stop_display_loop()
    assert not scene.display_running


def test_display_loop_draws_nothing_while_nobody_watches(viser_server) -> None:
    """No browser on the scene: no frame; a viewer arriving gets the pose at once, the same
    pose object included (drawn again after the gap)."""
    scene = LiveScene(viser_server, FULL_BODY, instrumented=PAPER_NODE_SEGMENTS)
    pose = SyntheticPerson(FULL_BODY).pose(1.0)
    watched = threading.Event()
    asked = {"n": 0}

    def is_watched() -> bool:
        asked["n"] += 1
        return watched.is_set()

    scene.start_display_loop(lambda: (pose, None), rate_hz=60, is_watched=is_watched)
    try:
        wait_until(lambda: asked["n"] >= 1, timeout_s=20, what="the loop to ask")
        first, started = asked["n"], time.monotonic()
        wait_until(lambda: asked["n"] >= first + 5, timeout_s=20, what="more asks")
        # while nobody looks it asks every UNWATCHED_POLL_S, not at the 60 Hz frame rate
        assert (asked["n"] - first) / (time.monotonic() - started) <= 1.5 / UNWATCHED_POLL_S
        assert scene.frames_drawn == 0
        watched.set()
        wait_until(lambda: scene.frames_drawn == 1, timeout_s=20, what="the first frame")
        watched.clear()
        seen = asked["n"]
        wait_until(lambda: asked["n"] >= seen + 5, timeout_s=20, what="more asks")
        watched.set()  # the same pose object: drawn again for the viewer who came back
        wait_until(lambda: scene.frames_drawn == 2, timeout_s=20, what="the frame after")
    finally:
        scene.stop_display_loop()


# ---- in the browser -----------------------------------------------------------------


@pytest.mark.browser
def test_skeleton_is_drawn_and_moves_in_chromium(viser_server) -> None:
    body = FULL_BODY
    person = SyntheticPerson(body, tpose_hold_s=3.0)
    scene = LiveScene(viser_server, body, instrumented=PAPER_NODE_SEGMENTS, spare_nodes=["spare"])
    scene.set_status(nodes_connected=5, nodes_total=5, recording=None, filter_name="paper")
    t_tpose = 1.0
    t_squat = float(np.mean(person.phase_window("squat")))
    scene.update(person.pose(t_tpose), truth=person.pose(t_tpose))
    app = FastAPI()
    mount_viser(app, viser_server)
    with serve_in_thread(app) as base_url, chromium_page() as page:
        page.goto(base_url + SCENE_PAGE)
        wait_for_webgl(page)
        page.get_by_text("5/5 connected").first.wait_for(timeout=60_000)
        view = (slice(None), slice(0, int(0.6 * page.viewport_size["width"])))  # not the panel
        wait_for_screenshot(
            page,
            "scene_live_tpose",
            lambda png: saturated_fraction(png, region=view) > 0.003,
            timeout_s=90,
            what="the coloured segments to be drawn",
        )
        dismiss_notifications(page)
        with notifications_hidden(page):  # only the scene may differ between the shots
            scene.update(person.pose(t_tpose), truth=person.pose(t_tpose))
            tpose = save_screenshot(page, "scene_live_tpose")
            assert non_blank_fraction(tpose, region=view) > 0.03
            scene.update(person.pose(t_squat), truth=person.pose(t_squat + 0.4))
            squat = wait_for_screenshot(
                page,
                "scene_live_squat",
                lambda png: changed_fraction(tpose, png, region=view) > 0.01,
                timeout_s=60,
                what="the skeleton to move",
            )
        assert non_blank_fraction(squat, region=view) > 0.03
