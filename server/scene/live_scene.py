"""The live skeleton in viser: batched meshes updated once per displayed frame.

World frame of the scene = person frame (x forward, y left, z up; metres). Drawn:

- the skeleton (``skeleton_meshes``): one batched mesh of limb shapes (instrumented
  segments in the side palette, the others grey) and one of joint balls; a body with
  fewer segments than a person (the paper's five) is drawn whole, its missing segments
  grey in their rest pose relative to their nearest posed ancestor (``mannequin``);
- optionally the simulator's true pose as a translucent ghost (same limb shape);
- optionally each node's orientation as axes at the middle of its segment;
- spare nodes (names that are not segments) as free axes in a row beside the person,
  each with its name;
- a ground grid under the feet, and a default camera framing the person (set as
  viser's initial camera and on every client connect);
- a status line at the top of the panel (nodes connected, recording, filter).

Each :meth:`LiveScene.update` sends a fixed number of messages whatever the number of
segments (one per batched array that changed: limb orientations, limb positions,
joint positions, and the same for the ghost and the axes when shown), grouped with
``server.atomic()`` so a client never draws orientations of one frame with positions
of another. viser handles are thread-safe; this class adds a lock so ``update`` and
the visibility toggles may be called from any thread.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable, Iterable, Mapping, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from ahrs_mocap.fusion import quaternion as quat
from ahrs_mocap.server.scene.display_loop import DisplayLoop, NodeAxesSource, PoseSource
from ahrs_mocap.server.scene.mannequin import DEFAULT_FULLER_BODY, Mannequin, fuller_body_of
from ahrs_mocap.server.scene.scene_framing import (
    CAMERA_FOV_DEG,
    BodyPoseLike,
    RestPose,
    RestSegmentPose,
    frame_person,
    rest_pose_of,
)
from ahrs_mocap.server.scene.skeleton_meshes import (
    BodyLike,
    SkeletonLayout,
    segment_shapes,
    unit_limb_mesh,
    unit_sphere_mesh,
)
from ahrs_mocap.server.scene.status_line import format_status

if TYPE_CHECKING:
    import viser

logger = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]

#: Colour of the ghost of the true pose, RGB 0..255, and its opacity 0..1.
GHOST_COLOUR = (70, 40, 200)
GHOST_OPACITY = 0.6
#: Opacity of the skeleton while it is the uncalibrated preview (before the T-pose).
PREVIEW_OPACITY = 0.45
#: The banner over the person's head while the skeleton is a preview.
PREVIEW_BANNER = "Preview: capture the T-pose to calibrate (panel: T-pose calibration)"
#: Height of the banner above the rest pose's top, m.
PREVIEW_BANNER_RISE_M = 0.35
#: Length and radius of node axes, metres.
NODE_AXES_LENGTH_M = 0.14
NODE_AXES_RADIUS_M = 0.007
#: Spare nodes: gap between neighbours along x and distance to the person's right, m.
SPARE_SPACING_M = 0.3
SPARE_SIDE_OFFSET_M = 0.8




class LiveScene:
    """The skeleton of ``body`` in ``viser_server``'s scene, updated with batched calls.

    Args:
        viser_server: the viser server (its scene and GUI are shared by all clients).
        body: the body model (``fusion.body.BodyModel``): segment names, tree, lengths.
        instrumented: segments that carry a node (coloured; the rest are grey).
        spare_nodes: node names that are not segments, drawn as free axes.
        show_ghost: draw the true pose when ``update`` is given one.
        show_node_axes: draw node orientations when ``update`` is given them.
        rest_pose: the body's rest pose (default: :func:`rest_pose_of`); used for the
            camera framing and the ground height.
        mannequin: the fuller body (a ``fusion.body`` preset name or a body) whose
            segments that ``body`` lacks are drawn too, grey, following their nearest
            posed ancestor (:class:`~server.scene.mannequin.Mannequin`; display only);
            None draws ``body`` alone.
    """

    def __init__(
        self,
        viser_server: viser.ViserServer,
        body: BodyLike,
        *,
        instrumented: Iterable[str],
        spare_nodes: Sequence[str] = (),
        show_ghost: bool = True,
        show_node_axes: bool = False,
        rest_pose: BodyPoseLike | None = None,
        mannequin: BodyLike | str | None = DEFAULT_FULLER_BODY,
    ) -> None:
        instrumented = set(instrumented)
        unknown = instrumented - set(body.segments)
        if unknown:
            raise ValueError(f"instrumented segments not in the body: {sorted(unknown)}")
        clash = set(spare_nodes) & set(body.segments)
        if clash:
            raise ValueError(f"spare nodes must not be named like segments: {sorted(clash)}")
        self._server = viser_server
        self._body = body
        self._lock = threading.Lock()
        #: What is drawn: ``body`` and the segments of the fuller body it lacks.
        self.mannequin = Mannequin(body, fuller_body_of(body, mannequin))
        self.shapes = segment_shapes(self.mannequin, instrumented=instrumented)
        self.layout = SkeletonLayout(self.shapes)
        self.instrumented: tuple[str, ...] = tuple(
            n for n in self.layout.names if n in instrumented
        )
        self.spare_nodes: tuple[str, ...] = tuple(spare_nodes)
        rest = rest_pose if rest_pose is not None else rest_pose_of(body)
        q_rest, p_rest = self._arrays(rest)
        self.framing = frame_person(
            RestPose({n: RestSegmentPose(q_rest[i], p_rest[i])
                      for i, n in enumerate(self.layout.names)}),
            self.shapes,
        )
        self.frames_drawn = 0
        #: The pose of the last frame drawn (None before the first).
        self.last_drawn: BodyPoseLike | None = None
        self._show_ghost = show_ghost
        self._show_node_axes = show_node_axes
        self._display = DisplayLoop(
            lambda pose, truth, axes: self.update(pose, truth=truth, node_axes=axes))

        scene = viser_server.scene
        self._configure_view()
        self._grid = scene.add_grid(
            "/ground",
            width=6.0,
            height=6.0,
            plane="xy",
            cell_size=0.25,
            section_size=1.0,
            position=(0.0, 0.0, self.framing.ground_z_m),
        )
        wxyz, positions = self.layout.limb_transforms(*self._arrays(rest))
        limb = unit_limb_mesh()
        self._limbs = scene.add_batched_meshes_simple(
            "/skeleton/limbs",
            limb.vertices,
            limb.faces,
            batched_wxyzs=wxyz,
            batched_positions=positions,
            batched_scales=self.layout.scales,
            batched_colors=self.layout.colours,
            lod="off",
        )
        sphere = unit_sphere_mesh()
        joints = self.layout.joint_positions(self._arrays(rest)[1])
        self._joints = scene.add_batched_meshes_simple(
            "/skeleton/joints",
            sphere.vertices,
            sphere.faces,
            batched_wxyzs=np.tile(quat.IDENTITY, (len(joints), 1)),
            batched_positions=joints,
            batched_scales=self.layout.joint_scales,
            batched_colors=self.layout.joint_colours,
            lod="off",
            visible=len(joints) > 0,
        )
        self._ghost = scene.add_batched_meshes_simple(
            "/ghost/limbs",
            limb.vertices,
            limb.faces,
            batched_wxyzs=wxyz,
            batched_positions=positions,
            batched_scales=self.layout.scales * 0.9,
            batched_colors=GHOST_COLOUR,
            opacity=GHOST_OPACITY,
            cast_shadow=False,
            receive_shadow=False,
            lod="off",
            visible=False,
        )
        self._ghost_drawn = False
        n_axes = max(len(self.instrumented), 1)
        self._node_axes = scene.add_batched_axes(
            "/skeleton/node_axes",
            batched_wxyzs=np.tile(quat.IDENTITY, (n_axes, 1)),
            batched_positions=np.zeros((n_axes, 3)),
            axes_length=NODE_AXES_LENGTH_M,
            axes_radius=NODE_AXES_RADIUS_M,
            visible=False,
        )
        self._node_axes_q = np.tile(quat.IDENTITY, (n_axes, 1))
        self._spare_positions = self._spare_slots()
        self._spare_axes = scene.add_batched_axes(
            "/spare_nodes/axes",
            batched_wxyzs=np.tile(quat.IDENTITY, (max(len(self.spare_nodes), 1), 1)),
            batched_positions=(self._spare_positions if self.spare_nodes else np.zeros((1, 3))),
            axes_length=2 * NODE_AXES_LENGTH_M,
            axes_radius=1.5 * NODE_AXES_RADIUS_M,
            visible=bool(self.spare_nodes),
        )
        self._spare_q = np.tile(quat.IDENTITY, (max(len(self.spare_nodes), 1), 1))
        for name, position in zip(self.spare_nodes, self._spare_positions, strict=True):
            scene.add_label(
                f"/spare_nodes/labels/{name}",
                name,
                position=tuple(position + np.array([0.0, 0.0, 0.33])),
            )
        top = self.framing.ground_z_m + float(np.max(p_rest[:, 2]) - np.min(p_rest[:, 2]))
        self._banner_position = (0.0, 0.0, top + PREVIEW_BANNER_RISE_M)
        self._banner: Any = None
        #: Whether the skeleton is drawn as the uncalibrated preview (see set_preview).
        self.previewing = False
        self.status = viser_server.gui.add_markdown(
            format_status(nodes_connected=0, nodes_total=len(self.instrumented)), order=-1000.0
        )
        viser_server.on_client_connect(self.frame_client)

    # ---- view ------------------------------------------------------------------

    def _configure_view(self) -> None:
        server = self._server
        server.scene.set_up_direction("+z")
        # No environment map (its bluish wash pales the palette, and prefiltering it
        # is the slowest part of the first frame in a software renderer): a white sky,
        # grey ground hemisphere light on top of viser's default lights instead.
        server.scene.configure_environment_map(None)
        self._sky = server.scene.add_light_hemisphere(
            "/lights/sky", sky_color=(255, 255, 255), ground_color=(90, 90, 90), intensity=1.5
        )
        server.gui.configure_theme(show_share_button=False, control_width="medium")
        framing = self.framing
        server.initial_camera.fov = float(np.radians(CAMERA_FOV_DEG))
        server.initial_camera.position = framing.position
        server.initial_camera.look_at = framing.look_at
        server.initial_camera.up = (0.0, 0.0, 1.0)

    def frame_client(self, client: Any) -> None:
        """Point a newly connected client's camera at the person."""
        with client.atomic():
            client.camera.up_direction = (0.0, 0.0, 1.0)
            client.camera.fov = float(np.radians(CAMERA_FOV_DEG))
            client.camera.position = self.framing.position
            client.camera.look_at = self.framing.look_at

    def _spare_slots(self) -> FloatArray:
        """Places (S, 3) of the spare nodes: a row along x to the person's right."""
        n = len(self.spare_nodes)
        x = (np.arange(n) - 0.5 * (n - 1)) * SPARE_SPACING_M
        z = self.framing.look_at[2]
        return np.stack([x, np.full(n, -SPARE_SIDE_OFFSET_M), np.full(n, z)], axis=-1)

    # ---- toggles ---------------------------------------------------------------

    @property
    def show_ghost(self) -> bool:
        """Whether the true pose is drawn (when ``update`` receives one)."""
        return self._show_ghost

    @show_ghost.setter
    def show_ghost(self, value: bool) -> None:
        with self._lock:
            self._show_ghost = bool(value)
            self._ghost.visible = self._show_ghost and self._ghost_drawn

    @property
    def show_node_axes(self) -> bool:
        """Whether node orientations are drawn on their segments."""
        return self._show_node_axes

    @show_node_axes.setter
    def show_node_axes(self, value: bool) -> None:
        with self._lock:
            self._show_node_axes = bool(value)
            self._node_axes.visible = self._axes_shown()

    def _axes_shown(self) -> bool:
        """Node axes are drawn when asked for, and always in the preview."""
        return (self._show_node_axes or self.previewing) and bool(self.instrumented)

    def set_status(
        self,
        *,
        nodes_connected: int,
        nodes_total: int,
        recording: str | None = None,
        filter_name: str | None = None,
        body_calibrated: bool | None = None,
        simulated: bool = False,
        warnings: Sequence[str] = (),
        replay: str | None = None,
    ) -> None:
        """Replace the status line (see :func:`format_status`); any thread. Nothing is
        sent when the text is unchanged."""
        content = format_status(
            nodes_connected=nodes_connected,
            nodes_total=nodes_total,
            recording=recording,
            filter_name=filter_name,
            body_calibrated=body_calibrated,
            simulated=simulated,
            warnings=warnings,
            replay=replay,
        )
        if content != self.status.content:
            self.status.content = content

    def set_preview(self, previewing: bool) -> None:
        """Draw the skeleton as the uncalibrated preview (translucent, with a banner over
        the head asking for the T-pose) or as the calibrated pose (opaque, no banner).
        Any thread; nothing is sent when the state is unchanged."""
        previewing = bool(previewing)
        with self._lock:
            if previewing == self.previewing:
                return
            self.previewing = previewing
            opacity = PREVIEW_OPACITY if previewing else None
            self._limbs.opacity = opacity
            self._joints.opacity = opacity
            self._node_axes.visible = self._axes_shown()
            if previewing:
                self._banner = self._server.scene.add_label(
                    "/skeleton/preview_banner", PREVIEW_BANNER,
                    position=self._banner_position,
                )
            elif self._banner is not None:
                self._banner.remove()
                self._banner = None

    def set_instrumented(self, instrumented: Iterable[str]) -> None:
        """Recolour the skeleton after nodes moved: ``instrumented`` segments in the
        palette, the others grey; node axes follow the new set. Any thread."""
        instrumented = set(instrumented)
        unknown = instrumented - set(self._body.segments)
        if unknown:
            raise ValueError(f"instrumented segments not in the body: {sorted(unknown)}")
        shapes = segment_shapes(self.mannequin, instrumented=instrumented)
        colours = np.array([shapes[n].colour for n in self.layout.names], dtype=np.uint8)
        names = tuple(n for n in self.layout.names if n in instrumented)
        with self._lock:
            self._limbs.batched_colors = colours
            if len(names) != len(self.instrumented):
                self._node_axes.remove()
                n_axes = max(len(names), 1)
                self._node_axes_q = np.tile(quat.IDENTITY, (n_axes, 1))
                self._node_axes = self._server.scene.add_batched_axes(
                    "/skeleton/node_axes",
                    batched_wxyzs=self._node_axes_q,
                    batched_positions=np.zeros((n_axes, 3)),
                    axes_length=NODE_AXES_LENGTH_M,
                    axes_radius=NODE_AXES_RADIUS_M,
                    visible=(self._show_node_axes or self.previewing) and bool(names),
                )
            self.instrumented = names
            self.shapes = shapes

    # ---- per frame ---------------------------------------------------------------

    def _arrays(self, pose: BodyPoseLike) -> tuple[FloatArray, FloatArray]:
        """Segment orientations (N, 4) and proximal positions (N, 3) in layout order,
        from the pose of the body's segments (the mannequin's others follow them)."""
        segments = pose.segments
        posed = self.mannequin.posed
        try:
            q = np.array([segments[name].q_person for name in posed], dtype=float)
            p = np.array([segments[name].position for name in posed], dtype=float)
        except KeyError as missing:
            raise ValueError(f"pose has no segment {missing.args[0]!r}") from None
        if q.shape != (len(posed), 4) or p.shape != (len(posed), 3):
            raise ValueError(f"pose arrays must be (N, 4) and (N, 3), got {q.shape}, {p.shape}")
        return self.mannequin.complete(q, p)

    def update(
        self,
        pose: BodyPoseLike,
        *,
        truth: BodyPoseLike | None = None,
        node_axes: Mapping[str, FloatArray] | None = None,
    ) -> None:
        """Draw one frame.

        Args:
            pose: the estimated pose; every body segment must be present.
            truth: the true pose (simulation), drawn as a ghost when ``show_ghost``.
            node_axes: ``{name: q_person_node (4,)}`` node orientations in the person
                frame, for segments (drawn at the segment's middle when
                ``show_node_axes``) and spare nodes (always drawn); missing names keep
                their last orientation.
        """
        q, p = self._arrays(pose)
        wxyz, positions = self.layout.limb_transforms(q, p)
        joints = self.layout.joint_positions(p)
        ghost = None
        if truth is not None and self._show_ghost:
            ghost = self.layout.limb_transforms(*self._arrays(truth))
        with self._lock, self._server.atomic():
            self._limbs.batched_wxyzs = wxyz
            self._limbs.batched_positions = positions
            if len(joints):
                self._joints.batched_positions = joints
            if ghost is not None:
                self._ghost.batched_wxyzs, self._ghost.batched_positions = ghost
                if not self._ghost_drawn:
                    self._ghost_drawn = True
                    self._ghost.visible = self._show_ghost
            if node_axes:
                self._draw_node_axes(node_axes, q, p)
            self.frames_drawn += 1
            self.last_drawn = pose

    def _draw_node_axes(
        self, node_axes: Mapping[str, FloatArray], q: FloatArray, p: FloatArray
    ) -> None:
        if self.spare_nodes:
            for i, name in enumerate(self.spare_nodes):
                if name in node_axes:
                    self._spare_q[i] = quat.as_quaternion(node_axes[name], name=name)
            self._spare_axes.batched_wxyzs = self._spare_q
        if self._axes_shown():
            for i, name in enumerate(self.instrumented):
                if name in node_axes:
                    self._node_axes_q[i] = quat.as_quaternion(node_axes[name], name=name)
            index = [self.layout.names.index(n) for n in self.instrumented]
            middle = self.layout.distal_positions(q, p)[index] + p[index]
            self._node_axes.batched_wxyzs = self._node_axes_q
            self._node_axes.batched_positions = 0.5 * middle

    # ---- display loop ------------------------------------------------------------

    def start_display_loop(
        self,
        get_pose: PoseSource,
        *,
        rate_hz: float = 30.0,
        get_node_axes: NodeAxesSource | None = None,
        is_watched: Callable[[], bool] | None = None,
    ) -> None:
        """Draw the newest pose ``rate_hz`` times a second in a daemon thread
        (:class:`~server.scene.display_loop.DisplayLoop`: a frame only when ``get_pose()``
        returns a new pose or truth, and none while ``is_watched()`` says nobody looks).
        Stop with :meth:`stop_display_loop`."""
        self._display.start(get_pose, rate_hz=rate_hz, get_node_axes=get_node_axes,
                            is_watched=is_watched)

    def stop_display_loop(self, *, timeout_s: float = 2.0) -> None:
        """Stop the display loop and wait for its thread (no-op when not running)."""
        self._display.stop(timeout_s=timeout_s)

    @property
    def display_running(self) -> bool:
        """The display loop's thread is running."""
        return self._display.running

    def close(self) -> None:
        """Stop the display loop and remove the scene nodes and the status line."""
        self.stop_display_loop()
        if self._banner is not None:
            self._banner.remove()
        for handle in (
            self._sky,
            self._grid,
            self._limbs,
            self._joints,
            self._ghost,
            self._node_axes,
            self._spare_axes,
            self.status,
        ):
            handle.remove()
        self._server.scene.remove_by_name("/spare_nodes")
