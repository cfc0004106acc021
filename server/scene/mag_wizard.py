"""The magnetometer calibration wizard in viser's panel and scene (paper §III.D).

Panel folder "Magnetometer calibration": what to do, the node, Start collecting, a
progress bar toward the coverage target with the coverage and sample count, Fit, the
result (RMS error as % of the field M, iterations, coverage, which start was used) with
a plain verdict, then Accept or Retry. The scene shows the samples as points on a
sphere beside the person (directions about the current centre estimate, coloured by
region), with the 100 regions' centres as small markers: green once hit, grey while
missing. The steps are :class:`server.scene.mag_wizard_flow.MagWizardFlow`, which calls
the runtime exactly as the HTTP API does.
"""

from __future__ import annotations

import logging
import threading
from typing import TYPE_CHECKING, Any

import numpy as np

from ahrs_mocap.server.scene.mag_wizard_flow import (
    MagFitReport,
    MagProgress,
    MagStep,
    MagWizardFlow,
    MagWizardSettings,
    region_centres,
    region_colours,
)
from ahrs_mocap.server.scene.node_panel import plain

if TYPE_CHECKING:
    import viser

    from ahrs_mocap.server.runtime import Runtime

log = logging.getLogger(__name__)

#: The sample sphere: its radius, how far to the left of the person it sits in the
#: initial view (the panel is on the right) and its height, m (person frame).
SPHERE_RADIUS_M = 0.3
SPHERE_SIDE_OFFSET_M = 1.0
SPHERE_HEIGHT_M = 1.05
#: Colours, RGB: regions hit, regions missing.
HIT_COLOUR = (40, 170, 90)
MISSING_COLOUR = (165, 165, 170)

INSTRUCTIONS = """\
**Calibrate a node's magnetometer** (once per node, away from metal).

1. Choose the node and press **Start collecting**.
2. Take the node in your hand and **rotate it slowly through every direction**: \
turn it over, on its sides, upside down, until the bar is full. The sphere beside \
the person fills with points; grey dots are directions still missing.
3. Press **Fit**, then **Accept** when the verdict is good (or **Retry**). \
**Close** leaves the wizard at any step.
"""


class MagWizardPanel:
    """The widgets of the magnetometer wizard; :meth:`refresh` updates them (any thread)."""

    def __init__(
        self,
        viser_server: viser.ViserServer,
        runtime: Runtime,
        *,
        settings: MagWizardSettings | None = None,
        order: float = 200.0,
    ) -> None:
        self.server = viser_server
        self.flow = MagWizardFlow(runtime.magnetometer, settings=settings)
        self._lock = threading.Lock()
        self._shown_count = -1
        self._shown_step: MagStep | None = None
        gui = viser_server.gui
        self.folder = gui.add_folder(
            "Magnetometer calibration", order=order, expand_by_default=True
        )
        with self.folder:
            self.instructions = gui.add_markdown(INSTRUCTIONS)
            # nodes by their plain names ("right upper arm"), as in the node table
            self._node_of_label = {plain(n): n for n in runtime.nodes.names()}
            self.node = gui.add_dropdown("Node", tuple(self._node_of_label),
                                         initial_value=plain(self.flow.node))
            self.start_button = gui.add_button("Start collecting", icon="player-play", color="blue")
            self.progress = gui.add_progress_bar(0.0, color="blue", visible=False)
            self.progress_text = gui.add_markdown("", visible=False)
            self.fit_button = gui.add_button("Fit", icon="math-function", disabled=True)
            self.result = gui.add_markdown("", visible=False)
            self.accept_button = gui.add_button(
                "Accept", icon="check", color="green", visible=False
            )
            self.retry_button = gui.add_button("Retry", icon="refresh", visible=False)
            self.close_button = gui.add_button(
                "Close", icon="x", color="gray", visible=False,
                hint="Leave the wizard: a collection is dropped, an accepted calibration stays",
            )
        self.node.on_update(lambda _: self._guard(self._on_node))
        self.start_button.on_click(lambda _: self._guard(self._on_start))
        self.fit_button.on_click(lambda _: self._guard(self._on_fit))
        self.accept_button.on_click(lambda _: self._guard(self._on_accept))
        self.retry_button.on_click(lambda _: self._guard(self._on_start))
        self.close_button.on_click(lambda _: self._guard(self.flow.close))
        self._build_scene()
        self.refresh(force=True)

    # ------------------------------------------------------------------ scene

    def _build_scene(self) -> None:
        scene = self.server.scene
        self._root = scene.add_frame(
            "/wizards/magnetometer",
            position=sphere_centre(self.server),
            show_axes=False,
            visible=False,
        )
        self._centres = region_centres()
        from ahrs_mocap.fusion.magcal import sphere_region_index

        self._centre_regions = np.asarray(sphere_region_index(self._centres), dtype=np.int64)
        self._markers = scene.add_point_cloud(
            "/wizards/magnetometer/regions",
            points=SPHERE_RADIUS_M * 1.08 * self._centres,
            colors=np.tile(np.array(MISSING_COLOUR, dtype=np.uint8), (len(self._centres), 1)),
            point_size=0.025,
            point_shape="circle",
            precision="float32",
        )
        self._cloud = scene.add_point_cloud(
            "/wizards/magnetometer/samples",
            points=np.zeros((1, 3), dtype=np.float32),
            colors=np.zeros((1, 3), dtype=np.uint8),
            point_size=0.01,
            point_shape="circle",
            precision="float32",
            visible=False,
        )
        self._label = scene.add_label(
            "/wizards/magnetometer/label", "", position=(0.0, 0.0, SPHERE_RADIUS_M + 0.12)
        )

    def _draw_samples(self) -> None:
        directions, regions = self.flow.directions()
        hit = set(int(r) for r in regions)
        marker_colours = np.array(
            [HIT_COLOUR if int(r) in hit else MISSING_COLOUR for r in self._centre_regions],
            dtype=np.uint8,
        )
        with self.server.atomic():
            self._markers.colors = marker_colours
            if len(directions):
                self._cloud.points = (SPHERE_RADIUS_M * directions).astype(np.float32)
                self._cloud.colors = region_colours(regions)
                self._cloud.visible = True
            else:
                self._cloud.visible = False

    # ------------------------------------------------------------------ callbacks

    def _guard(self, action: Any) -> None:
        """Run a button's action; an error goes on screen rather than into the log."""
        try:
            action()
        except Exception as exc:  # noqa: BLE001 - shown to the user, logged
            log.exception("magnetometer wizard")
            self.flow.message = f"{type(exc).__name__}: {exc}"
        self.refresh(force=True)

    def _on_node(self) -> None:
        label = str(self.node.value)
        self.flow.select(self._node_of_label.get(label, label))

    def _on_start(self) -> None:
        self.flow.start()

    def _on_fit(self) -> None:
        self.fit_button.disabled = True
        self.fit_button.label = "Fitting..."
        try:
            self.flow.fit()
        finally:
            self.fit_button.label = "Fit"

    def _on_accept(self) -> None:
        self.flow.accept()

    # ------------------------------------------------------------------ refresh

    def refresh(self, *, force: bool = False) -> None:
        """Update the widgets and the sphere from the flow (cheap when nothing changed)."""
        with self._lock:
            flow = self.flow
            step = flow.step
            progress = flow.progress()
            if (
                not force
                and step == self._shown_step
                and (step != MagStep.COLLECTING or progress.samples == self._shown_count)
            ):
                return
            self._shown_step, self._shown_count = step, progress.samples
            active = step != MagStep.IDLE
            self.instructions.visible = step in (MagStep.IDLE, MagStep.COLLECTING)
            collecting = step == MagStep.COLLECTING
            self.start_button.label = "Start again" if collecting else "Start collecting"
            self.start_button.visible = step in (MagStep.IDLE, MagStep.COLLECTING, MagStep.ACCEPTED)
            # after a fit the bar and counts of the running collection would only confuse
            counting = step == MagStep.COLLECTING
            self.progress.visible = counting
            self.progress.value = progress.progress_percent
            self.progress.color = "green" if progress.target_reached else "blue"
            self.progress.animated = collecting
            self.progress_text.visible = counting
            self.progress_text.content = self._progress_markdown(progress)
            self.fit_button.visible = step in (MagStep.IDLE, MagStep.COLLECTING)
            self.fit_button.disabled = not flow.can_fit_at(progress)
            self.fit_button.color = "green" if progress.target_reached else None
            self.result.visible = bool(
                step in (MagStep.FITTED, MagStep.FIT_FAILED, MagStep.ACCEPTED) or flow.message
            )
            self.result.content = self._result_markdown()
            self.accept_button.visible = step == MagStep.FITTED
            report = flow.fit_report
            good = report is not None and report.good
            self.accept_button.label = "Accept" if good else "Accept anyway"
            self.accept_button.color = "green" if good else "orange"
            self.retry_button.visible = step in (MagStep.FITTED, MagStep.FIT_FAILED)
            self.close_button.visible = active
            self.close_button.label = "Cancel" if collecting else "Close"
            self._root.visible = active  # the sphere goes when the wizard closes
            self._label.text = (
                f"{flow.node}: {progress.samples} samples, "
                f"{progress.coverage_percent:.0f} % of directions"
            )
            if active:
                self._draw_samples()

    def _progress_markdown(self, progress: MagProgress) -> str:
        coverage, target = progress.coverage_percent, progress.target_percent
        lines = [
            f"**Coverage {coverage:.0f} %** of the 100 directions (target {target:.0f} %)"
            f" · **{progress.samples}** samples"
        ]
        if self.flow.step == MagStep.COLLECTING:
            if progress.target_reached:
                lines.append("Enough directions: press **Fit** (or keep turning for a better fit).")
            else:
                lines.append(f"Turn it more: **{coverage:.0f} % of {target:.0f} %**. Keep "
                             "rotating the node slowly; fill the grey directions. **Fit** "
                             "opens when the bar is full.")
        return "  \n".join(lines)

    def _result_markdown(self) -> str:
        flow = self.flow
        if flow.step == MagStep.ACCEPTED and flow.accept_report is not None:
            a = flow.accept_report
            where = (
                "written to the node (" + a.node_detail + ")"
                if a.written_to_node
                else a.node_detail
            )
            report = flow.fit_report
            fit = "" if report is None else f"{_fit_table(report)}\n\n"
            return (
                f"{fit}### ✓ Calibration of {a.node} accepted\n"
                f"Applied now and saved to `{a.saved_to}`; {where}. The node table "
                "shows it as magnetometer calibrated."
            )
        if flow.step == MagStep.FIT_FAILED:
            return f"### ✗ No calibration\n{flow.message}"
        report = flow.fit_report
        if report is None:
            return flow.message
        if report.good:
            verdict = "### ✓ Good fit\nPress **Accept** to use it."
        else:
            verdict = "### ⚠ Redo\n" + "\n".join(f"- {a}" for a in report.advice)
        return f"{_fit_table(report)}\n\n{verdict}"


def sphere_centre(viser_server: viser.ViserServer) -> tuple[float, float, float]:
    """Where the sample sphere goes (person frame, m): ``SPHERE_SIDE_OFFSET_M`` to the
    left of the initial view's target, seen from the initial camera, at
    ``SPHERE_HEIGHT_M``."""
    camera = viser_server.initial_camera
    target = np.asarray(camera.look_at, dtype=np.float64)
    view = target - np.asarray(camera.position, dtype=np.float64)
    view[2] = 0.0
    if np.linalg.norm(view) < 1e-6:
        view = np.array([-1.0, 0.0, 0.0])
    view /= np.linalg.norm(view)
    screen_right = np.cross(view, np.array([0.0, 0.0, 1.0]))
    centre = target - SPHERE_SIDE_OFFSET_M * screen_right
    return (float(centre[0]), float(centre[1]), SPHERE_HEIGHT_M)


def _fit_table(report: MagFitReport) -> str:
    start = {"paper": "the paper's (eq. 28)", "algebraic": "algebraic ellipsoid fit"}.get(
        report.start, report.start
    )
    return (
        "| Fit | |\n|---|---|\n"
        f"| RMS error | **{report.rms_error_percent:.2f} %** of the field |\n"
        f"| Coverage | {report.coverage_percent:.0f} % |\n"
        f"| Iterations | {report.iterations} |\n"
        f"| Start | {start} |\n"
        f"| Samples | {report.samples} |"
    )
