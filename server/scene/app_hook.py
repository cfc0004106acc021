"""The scene of ``mocap serve``: ``attach_scene(app, runtime)`` puts the live skeleton, its
panel and the wizards at ``/`` of the app's origin.

``mocap serve`` finds this hook (``server.commands.serve.scene_hooks``) and passes it to
``create_app(runtime, attach=[attach_scene])``. It:

1. starts a viser server on a free loopback port and mounts the bridge
   (:mod:`server.scene.viser_bridge`) so ``/`` is the scene, on the app's one origin;
   adds ``GET /recordings`` (:mod:`server.api.pages`);
2. builds the :class:`~server.scene.live_scene.LiveScene` for the runtime's body
   (coloured: segments with a node; free axes: nodes named unlike any segment) and
   draws the newest pose ``display_rate_hz`` times a second (with the true pose as a
   ghost in simulation);
3. builds the panel: status line, Recording, Joint angles, Nodes, the wizards
   (:func:`server.scene.wizards.attach_wizards`), Outputs and View, refreshed by one
   thread;
4. returns the function that stops all of it (the app calls it at shutdown).
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from ahrs_mocap.server.recording_store import RecordingStore
from ahrs_mocap.server.scene.joint_plot import JointPlot
from ahrs_mocap.server.scene.live_scene import LiveScene
from ahrs_mocap.server.scene.node_panel import NodePanel
from ahrs_mocap.server.scene.outputs_panel import OutputsPanel
from ahrs_mocap.server.scene.periodic_jobs import PeriodicJob, PeriodicJobs
from ahrs_mocap.server.scene.preview_pose import PreviewPose
from ahrs_mocap.server.scene.recording_panel import RecordingPanel, format_count, format_duration
from ahrs_mocap.server.scene.replay_panel import DisplayedPoseSource, ReplayPanel, replay_status
from ahrs_mocap.server.scene.viser_bridge import mount_viser, start_viser_server

if TYPE_CHECKING:
    import viser
    from fastapi import FastAPI

    from ahrs_mocap.server.replay.display import DisplayedPose
    from ahrs_mocap.server.runtime import Runtime

log = logging.getLogger(__name__)

#: Panel order of the folders (smaller first); the status line sits at -1000.
#: The order of a session: see the nodes, calibrate, then record and watch the angles.
ORDER_NODES = 10.0
ORDER_WIZARDS = 20.0  # magnetometer, then T-pose at +1
ORDER_RECORDING = 30.0
ORDER_REPLAY = 35.0
ORDER_JOINT_PLOT = 40.0
ORDER_OUTPUTS = 50.0
ORDER_VIEW = 60.0


@dataclass(frozen=True, slots=True)
class SceneSettings:
    """Rates of the scene's loops, Hz."""

    display_rate_hz: float = 30.0  # skeleton frames (viser delivers <= ~60 per second)
    panel_rate_hz: float = 2.0  # status line, node table, recording state
    plot_sample_hz: float = 20.0  # joint angles added to the plot's history
    plot_push_hz: float = 4.0  # plot curves sent to the browsers
    replay_panel_hz: float = 5.0  # the replay's playhead, slider and timeline


class PoseFeed:
    """The display loop's view of the runtime: ``(pose, truth)`` of the newest
    snapshot (truth as a ``fusion.pose.BodyPose``, converted once per truth update) and
    the node orientations for the axes. ``display`` (``runtime.replay.display``): the
    pose shown, a replayed take's during a replay (no preview, no live axes then)."""

    def __init__(self, runtime: Runtime, *, display: DisplayedPose | None = None) -> None:
        self.runtime = runtime
        self.display = display
        self.show_node_axes = False
        self.spare_nodes: tuple[str, ...] = ()
        self._truth_dict: Mapping[str, Any] | None = None
        self._truth: Any = None
        self._preview = PreviewPose(runtime.body)
        #: Draw the uncalibrated preview instead of the runtime's pose (which stays the
        #: rest pose until the T-pose is captured); set from the status line's refresh.
        self.previewing = False

    def pose_and_truth(self) -> tuple[Any, Any]:
        from ahrs_mocap.fusion.pose import BodyPose

        snapshot = self.runtime.pose() if self.display is None else self.display.snapshot
        if snapshot.truth is not self._truth_dict:
            self._truth_dict = snapshot.truth
            self._truth = None if snapshot.truth is None else BodyPose.from_dict(snapshot.truth)
        if self.previewing and not self.replaying:  # no T-pose yet: the preview (display only)
            return self._preview.pose(self.runtime.body_calibration.person_orientations()), (
                self._truth)
        return snapshot.pose, self._truth

    @property
    def replaying(self) -> bool:
        return self.display is not None and self.display.replaying

    def node_axes(self) -> dict[str, np.ndarray] | None:
        """``{segment or spare node: q_person_sensor}``, or None when nothing shows them."""
        if self.replaying or not (self.show_node_axes or self.spare_nodes or self.previewing):
            return None  # (a replayed take has no live node axes)
        q = self.runtime.body_calibration.person_orientations()
        out = {name: q[name] for name in self.spare_nodes if name in q}
        for node, segment in self.runtime.nodes.segment_of.items():
            if node in q:
                out[segment] = q[node]
        return out


def recording_text(store: RecordingStore) -> str | None:
    """The status line's recording part: ``0:12 · 6 012 samples``, None when off."""
    active = store.active
    if active is None:
        return None
    return f"{format_duration(active.elapsed_s)} · {format_count(active.rows)} samples"


def _attach_wizards(viser_server: viser.ViserServer, runtime: Runtime) -> Any:
    """The wizards' handles, or None (logged) when their module cannot be imported."""
    try:
        from ahrs_mocap.server.scene.wizards import attach_wizards
    except ImportError as exc:
        log.warning("the calibration wizards are unavailable (%s): the scene runs without "
                    "them", exc)
        return None
    return attach_wizards(viser_server, runtime, order=ORDER_WIZARDS)


def attach_scene(
    app: FastAPI, runtime: Runtime, *, settings: SceneSettings | None = None
) -> Callable[[], None]:
    """Mount the scene of ``runtime`` at ``/`` of ``app`` (see the module docstring);
    return the function that stops it."""
    from ahrs_mocap.server.api import pages

    settings = settings or SceneSettings()
    viser_server = start_viser_server(label="mocap")
    try:
        return _build(app, runtime, viser_server, settings, pages.router)
    except BaseException:
        viser_server.stop()
        raise


def _build(app: FastAPI, runtime: Runtime, viser_server: viser.ViserServer,
           settings: SceneSettings, pages_router: Any) -> Callable[[], None]:
    mount_viser(app, viser_server)
    app.include_router(pages_router)
    body = runtime.body
    spare = tuple(n for n in runtime.nodes.names() if n not in body.segments)
    scene = LiveScene(viser_server, body, instrumented=runtime.nodes.segment_of.values(),
                      spare_nodes=spare, show_ghost=runtime.has_truth)
    # a wider panel than the scene's default: the node table has six columns
    viser_server.gui.configure_theme(show_share_button=False, control_width="large")
    feed = PoseFeed(runtime, display=runtime.replay.display)
    feed.spare_nodes = spare

    def update_status() -> None:
        status = runtime.status()
        replay = runtime.replay.current()
        feed.previewing = not status.body_calibrated
        scene.set_preview(feed.previewing and replay is None)  # a replay is no preview
        scene.set_status(
            nodes_connected=status.nodes_connected, nodes_total=status.nodes_total,
            recording=recording_text(runtime.recordings), filter_name=status.filter,
            body_calibrated=status.body_calibrated, simulated=runtime.has_truth,
            warnings=status.warnings, replay=replay_status(replay),
        )

    update_status()

    def watched() -> bool:
        return bool(viser_server.get_clients())

    # no browser on the scene (a headless capture, the API or LSL only): nothing drawn
    scene.start_display_loop(feed.pose_and_truth, rate_hz=settings.display_rate_hz,
                             get_node_axes=feed.node_axes, is_watched=watched)
    recording = RecordingPanel(viser_server, runtime.recording, order=ORDER_RECORDING)
    replay = ReplayPanel(viser_server, runtime.replay, recording=recording, order=ORDER_REPLAY)
    shown = DisplayedPoseSource(runtime.joint_names, runtime.replay)
    plot = JointPlot(viser_server, shown, with_truth=runtime.has_truth,
                     order=ORDER_JOINT_PLOT, history=shown.history)
    nodes = NodePanel(viser_server, runtime.nodes, order=ORDER_NODES,
                      on_moved=lambda: scene.set_instrumented(runtime.nodes.segment_of.values()))
    outputs = OutputsPanel(viser_server, runtime.outputs, order=ORDER_OUTPUTS)
    view = _add_view_folder(viser_server, scene, feed, simulated=runtime.has_truth)
    wizards = _attach_wizards(viser_server, runtime)
    # the scene's and the wizards' handles (tests follow their state)
    app.state.scene, app.state.wizards = scene, wizards

    def refresh_panel() -> None:
        update_status()
        nodes.refresh(runtime.nodes.infos())
        recording.refresh()
        outputs.refresh()

    # the plot keeps sampling the joint angles with nobody watching (its history is what
    # a browser arriving sees); the rest only updates what a browser shows
    jobs = PeriodicJobs([
        PeriodicJob(1.0 / settings.panel_rate_hz, refresh_panel, viewers_only=True),
        PeriodicJob(1.0 / settings.plot_sample_hz, plot.sample),
        PeriodicJob(1.0 / settings.plot_push_hz, plot.push, viewers_only=True),
        PeriodicJob(1.0 / settings.replay_panel_hz, replay.refresh, viewers_only=True),
    ], name="scene-panel-refresh", is_watched=watched)
    jobs.start()

    def close() -> None:
        jobs.stop()
        if wizards is not None:
            wizards.close()
        for part in (replay, recording, plot, nodes, outputs):
            part.close()
        view.remove()
        scene.close()
        viser_server.stop()

    return close


def _add_view_folder(viser_server: viser.ViserServer, scene: LiveScene, feed: PoseFeed,
                     *, simulated: bool) -> Any:
    gui = viser_server.gui
    folder = gui.add_folder("View", order=ORDER_VIEW, expand_by_default=False)
    with folder:
        axes = gui.add_checkbox("Show node axes", initial_value=scene.show_node_axes,
                                hint="Each node's own x (red), y (green), z (blue) axes")

        def toggle_axes(_event: Any) -> None:
            feed.show_node_axes = axes.value
            scene.show_node_axes = axes.value

        axes.on_update(toggle_axes)
        if simulated:
            ghost = gui.add_checkbox(
                "Show the true pose", initial_value=scene.show_ghost,
                hint="Simulation only: the simulated person's true pose, translucent purple",
            )

            def toggle_ghost(_event: Any) -> None:
                scene.show_ghost = ghost.value

            ghost.on_update(toggle_ghost)
        reset = gui.add_button("Reset camera", icon="camera",
                               hint="Back to the default view of the person")

        def reset_camera(event: Any) -> None:
            client = getattr(event, "client", None)
            if client is not None:
                scene.frame_client(client)

        reset.on_click(reset_camera)
    return folder
