"""The heading-aids service (``mocap serve --heading-aids``, docs/heading-aids.md): the
background magnetometer calibration of every node and the hinge-joint heading
correction of the pose.

- ``magnetometer`` (and ``auto``): every raw sample of a node whose magnetometer the host
  calibrates goes to its :class:`fusion.background_magcal.BackgroundMagCalibrator` (one
  :class:`~fusion.background_magcal.SharedField` per body). A fit clearly better than the
  one in force is put in force through the magnetometer service's accept path
  (:meth:`MagnetometerService.adopt_background`, which logs it in a running take) and the
  body calibration's captures are carried over to it
  (:meth:`BodyCalibrationService.rebase_for_fit`).
- ``constraints`` (and ``auto``): the pose service turns the child segment of every
  hinge (knee, elbow) about the vertical by the constraint's estimate
  (:class:`fusion.hinge_heading.HingeHeadingCorrector`, weighted against the
  magnetometer's trust in ``auto``).

Each node's raw field of the last RAW_WINDOW_S is kept for the captures (their still
moments). Units: uT, m/s^2, rad/s, host s.

Threads: the processing thread hands the samples it took to the background calibrators
through a :class:`~server.services.worker_thread.WorkerThread` (``heading-aids``), at
most every HAND_OFF_INTERVAL_S (:meth:`hand_off`): their cost (a few
microseconds a sample, a fit of milliseconds to tens of milliseconds every 100 banked
samples) never delays a pose, and all nodes' fits together keep within a CPU budget
there (:class:`~server.services.fit_budget.FitBudget`: 15 % of a core; a fit over it
waits for a later sample). An adoption comes back to the processing thread through
``adopt`` (the runtime posts it to the pipeline). Until :meth:`start` the work is done
inline, on the caller's thread.
"""

from __future__ import annotations

import logging
from collections import deque
from collections.abc import Callable
from typing import Any

import numpy as np

from ahrs_mocap.fusion.background_magcal import (
    Adoption,
    BackgroundMagCalibrator,
    SharedField,
)
from ahrs_mocap.fusion.hinge_heading import (
    HEADING_AIDS,
    HingeHeadingCorrector,
    hinges_of,
    magnetometer_trust,
)
from ahrs_mocap.server.links.sample import Sample
from ahrs_mocap.server.node_pipeline import NodeOutput
from ahrs_mocap.server.services.fit_budget import FitBudget
from ahrs_mocap.server.services.fit_process import FitProcess
from ahrs_mocap.server.services.nodes import NodeState
from ahrs_mocap.server.services.worker_thread import WorkerThread

log = logging.getLogger(__name__)

#: Raw field kept per node for the captures' still moments, s.
RAW_WINDOW_S = 0.5
#: How often a segment's magnetometer trust (for the hinge correction) is computed, s.
TRUST_REFRESH_S = 0.1
#: Shortest interval between two hand-offs of samples to the worker, s. Handing them
#: after every processing batch woke the worker some 240 times a second at 17 x 240 Hz,
#: each wake-up a switch of the GIL in the middle of the pipeline's work; nothing waits
#: for the fits (a fit is due every 100 banked samples, an adoption comes 20 ms later).
HAND_OFF_INTERVAL_S = 0.02


class HeadingAidsService:
    """Heading aids ``aid`` (one of :data:`fusion.hinge_heading.HEADING_AIDS`) for a body
    whose segments have the parents ``parents``. ``adopt(node, adoption)`` puts a
    background fit in force (wired to the magnetometer service and the body
    calibration by the runtime, on the processing thread); it is called from the
    worker thread once :meth:`start` ran."""

    def __init__(self, *, aid: str, parents: dict[str, str | None],
                 adopt: Callable[[NodeState, Adoption], None]) -> None:
        if aid not in HEADING_AIDS:
            raise ValueError(f"heading aids must be one of {', '.join(HEADING_AIDS)}, "
                             f"got {aid!r}")
        self.aid = aid
        self.background = aid in ("auto", "magnetometer")
        self.constraints = aid in ("auto", "constraints")
        self._adopt = adopt
        self.shared = SharedField()
        self._calibrators: dict[str, BackgroundMagCalibrator] = {}
        self._raw: dict[str, deque[tuple[float, np.ndarray]]] = {}
        self._corrector = HingeHeadingCorrector(
            hinges_of(parents), aid="auto" if aid == "auto" else "constraints"
        ) if self.constraints else None
        self._corrected_at: float | None = None
        #: the segments of the hinges (parents and children): the ones trust is asked for
        self._hinge_segments = sorted({segment for spec in (
            self._corrector.hinges if self._corrector is not None else [])
            for segment in (spec.parent, spec.child)})
        self._trust_cache: dict[str, tuple[float, float]] = {}  # segment -> (time, trust)
        #: every background fit put in force: (node, adoption)
        self.adoptions: list[tuple[str, Adoption]] = []
        self.worker = WorkerThread(name="heading-aids")
        #: the helper process the worker's fits are evaluated in once started (before,
        #: inline, they run in the calling thread)
        self.fit_process = FitProcess()
        #: the CPU the fits of all nodes may take together, while the worker runs
        #: (inline, as on recorded input, every fit runs when it is due)
        self.fit_budget = FitBudget()
        self._batch: list[tuple[Any, ...]] = []  # samples for the worker's next job
        self._handed_at = float("-inf")  # processing thread's clock at the last hand-off, s
        #: node -> (the calibrations in force before its adoption, the adopted one):
        #: samples still carry one of the first until the adoption reaches the pipeline
        self._adopting: dict[str, tuple[tuple[Any, ...], Any]] = {}

    def start(self) -> None:
        """Run the background fits on their own thread from now on, evaluated in the
        helper process (:mod:`server.services.fit_process`)."""
        if self.background:
            self.fit_process.start()
            self.worker.start()

    def stop(self) -> None:
        """Finish the queued samples' fits, then end the thread and the helper (after
        the processing thread stopped: the batch is the processing thread's own until
        then)."""
        self.flush()
        self.worker.stop()
        self.fit_process.stop()

    def calibrator(self, name: str) -> BackgroundMagCalibrator:
        """The node's background calibrator (made at its first sample)."""
        found = self._calibrators.get(name)
        if found is None:
            found = self._calibrators[name] = BackgroundMagCalibrator(
                name=name, shared=self.shared, evaluate=self.fit_process.evaluate)
        return found

    # ------------------------------------------------------------------ samples

    def take_sample(self, node: NodeState, sample: Sample, out: NodeOutput | None) -> None:
        """One processed sample (processing thread)."""
        if sample.mag is None or out is None or sample.mag_calibrated:
            return  # no field, no orientation, or the node calibrates on board
        name = node.spec.name
        raw = np.asarray(sample.mag, dtype=np.float64)
        ring = self._raw.setdefault(name, deque())
        ring.append((out.taken_at, raw))
        while ring[0][0] < out.taken_at - RAW_WINDOW_S:
            ring.popleft()
        if not self.background:
            return
        job = (node, out.taken_at, raw, sample.acc, sample.gyr, out.q_earth_sensor,
               node.pipeline.mag_calibration)
        if not self.worker.running:
            self._feed_background(*job)
            return
        self._batch.append(job)

    def hand_off(self, now: float) -> None:
        """After a processing batch at ``now`` (s, monotonic): hand the samples taken
        since the last hand-off to the worker, unless it had some within the last
        HAND_OFF_INTERVAL_S (processing thread: one wake-up of the worker per interval,
        not per batch or per sample)."""
        if self._batch and now - self._handed_at >= HAND_OFF_INTERVAL_S:
            self._handed_at = now
            self.flush()

    def flush(self) -> None:
        """Hand the samples taken since the last hand-off to the worker in one job, now
        (processing thread)."""
        if self._batch:
            batch, self._batch = self._batch, []
            self.worker.submit(self._feed_batch, batch)

    def _feed_batch(self, batch: list[tuple[Any, ...]]) -> None:
        for job in batch:
            self._feed_background(*job)

    def _feed_background(self, node: NodeState, taken_at: float, raw: np.ndarray,
                         acc: Any, gyr: Any, q_earth_sensor: np.ndarray,
                         in_force: Any) -> None:
        """One sample into the node's background calibrator (worker thread); ``in_force``
        the calibration the pipeline applied to it."""
        name = node.spec.name
        calibrator = self.calibrator(name)
        adopting = self._adopting.get(name)
        if adopting is not None:
            superseded, adopted = adopting
            if in_force is adopted:
                del self._adopting[name]  # the pipeline applies it now
            elif any(in_force is old for old in superseded):
                in_force = calibrator.in_force  # the adoption is on its way: not replaced
        if in_force is not calibrator.in_force:
            # the wizard or a stored calibration replaced it: that one is now in force
            self._adopting.pop(name, None)
            calibrator.in_force = in_force
            calibrator.in_force_is_auto = False
        before = calibrator.in_force
        spent = calibrator.fit_cpu_s
        budget = self.fit_budget if self.worker.running else None
        adoption = calibrator.feed(taken_at, raw, acc, gyr, q_earth_sensor=q_earth_sensor,
                                   fit_allowed=None if budget is None else budget.allowed)
        if budget is not None and calibrator.fit_cpu_s != spent:
            budget.charge(calibrator.fit_cpu_s - spent)
        if adoption is None:
            return
        superseded = () if adopting is None else adopting[0]
        self._adopting[name] = ((*superseded, before), adoption.calibration)
        self.adoptions.append((name, adoption))
        log.info("background magnetometer fit of %s: %s", name, adoption.summary())
        self._adopt(node, adoption)

    def raw_field(self, name: str) -> np.ndarray | None:
        """The node's raw field averaged over the last RAW_WINDOW_S (uT), None without."""
        ring = self._raw.get(name)
        if not ring:
            return None
        return np.mean([u for _, u in ring], axis=0)

    # ------------------------------------------------------------------ the pose

    def correct(self, q_person_segment: dict[str, np.ndarray], *, now: float,
                trust_of: Callable[[str], float]) -> dict[str, np.ndarray]:
        """The segment orientations with the hinge children corrected (pose service);
        ``trust_of(segment)`` the magnetometer trust 0..1 of the segment's node."""
        corrector = self._corrector
        if corrector is None:
            return q_person_segment
        dt = 0.0 if self._corrected_at is None else max(now - self._corrected_at, 0.0)
        self._corrected_at = now
        trust = {segment: self._trust(segment, now, trust_of)
                 for segment in self._hinge_segments if segment in q_person_segment}
        return corrector.correct(q_person_segment, dt, trust)

    def _trust(self, segment: str, now: float, trust_of: Callable[[str], float]) -> float:
        """The segment's magnetometer trust, computed again every TRUST_REFRESH_S (it
        follows the raw field averaged over RAW_WINDOW_S: nothing faster to follow)."""
        cached = self._trust_cache.get(segment)
        if cached is not None and 0.0 <= now - cached[0] < TRUST_REFRESH_S:
            return cached[1]
        value = trust_of(segment)
        self._trust_cache[segment] = (now, value)
        return value


def node_trust(node: NodeState, raw: Any) -> float:
    """Magnetometer trust 0..1 of a node from its calibration in force and its newest raw
    field (:func:`fusion.hinge_heading.magnetometer_trust`: 0 uncalibrated, else by the
    calibrated norm's deviation from the fit's field strength)."""
    calibration = node.pipeline.mag_calibration
    if node.pipeline.mag_calibrated_on_board:
        return 1.0
    if calibration is None or raw is None:
        return 0.0
    m = np.asarray(calibration.apply(np.asarray(raw, dtype=np.float64)))
    strength = float(getattr(calibration, "field_strength", 0.0)) or float(np.linalg.norm(m))
    return magnetometer_trust(calibrated=True,
                              norm_deviation=abs(float(np.linalg.norm(m)) / strength - 1.0),
                              dip_deviation_deg=0.0)
