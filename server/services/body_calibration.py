"""The body-calibration service: the network calibration in force (paper §V: the person
frame and every node's mounting, :class:`fusion.network_calibration.NetworkCalibration`),
the T-pose capture, and the heading of the person frame (:mod:`.heading`).

It keeps the newest ``q_person_segment`` of every calibrated segment (what the pose is
solved from and what recorded rows carry), loads the stored calibration at start and
saves every new one. Every change runs on the processing thread (``call_in_pipeline``)
and is told to ``note_change`` (the recording service's ``note_calibration_change``: a
running take logs it, docs/services.md).

Frames: ``q_earth_sensor`` NWU; ``q_person_segment`` in the person frame (x forward, y
left, z up); ``q_earth_person`` the person frame's heading in NWU. Times: host s.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any, TypeVar

import numpy as np

from ahrs_mocap.fusion.body import BodyModel
from ahrs_mocap.fusion.capture_rebase import StillMoment, rebase_for_fit
from ahrs_mocap.fusion.network_calibration import CalibrationRefused, NetworkCalibration
from ahrs_mocap.fusion.quaternion import conjugate, multiply
from ahrs_mocap.server.calibration_store import CalibrationStore
from ahrs_mocap.server.domain_errors import (
    CalibrationConflict,
    CaptureRefused,
    InvalidRequestError,
    NodeUnavailable,
)
from ahrs_mocap.server.services.capture_feed import CaptureFeed
from ahrs_mocap.server.services.heading import HeadingResult, HeadingSteps
from ahrs_mocap.server.services.nodes import NodeService, NodeState
from ahrs_mocap.server.services.tpose_check import BodyCheckInfo, TposeCheckWatch
from ahrs_mocap.server.subject import Subject

log = logging.getLogger(__name__)

T = TypeVar("T")

#: Heading methods of a T-pose capture (see ``POST /api/calibration/tpose``).
TPOSE_HEADING_METHODS = (None, "pending", "aligned_node", "forward_pose", "previous", "north")


@dataclass(frozen=True, slots=True)
class TposeStatus:
    """Per-node stillness of the T-pose window (fields of server.api.models.TposeStatus)."""

    ready: bool  # every node present and still: a capture would work
    nodes: dict[str, dict[str, Any]]  # fusion.tpose.TposeCapture.stillness() per node
    moving_nodes: list[str]
    missing_nodes: list[str]


@dataclass(frozen=True, slots=True)
class BodyCalibrationInfo:
    """The network calibration in force (server.api.models.BodyCalibrationInfo)."""

    created: str | None
    method: str | None
    nodes: list[str]
    segment_of: dict[str, str]
    node_ids: dict[str, str]
    q_earth_person: list[float]
    yaw_deg: float  # degrees from north, counter-clockwise (NWU)
    heading_pending: bool


class BodyCalibrationService:
    """The body calibration of the worn nodes of ``nodes``, saved in ``calibrations``.
    ``now()``: host time of the newest processed sample. ``on_change()``: the calibration
    or the segment orientations changed (the pose is solved again at once).
    ``note_change(kind=..., what=..., calibration=..., segments=...)``: a calibration
    change took effect (``RecordingService.note_calibration_change``)."""

    def __init__(self, nodes: NodeService, *, calibrations: CalibrationStore, subject: Subject,
                 body: BodyModel, now: Callable[[], float],
                 call_in_pipeline: Callable[[Callable[[], Any]], Any],
                 on_change: Callable[[], None],
                 note_change: Callable[..., Any] = lambda **_: None,
                 raw_field: Callable[[str], np.ndarray | None] = lambda name: None) -> None:
        self._nodes = nodes
        self._note_change = note_change
        #: a node's raw magnetometer field of the last moment (uT), for the captures
        self._raw_field = raw_field
        #: the captures' still moments, for carrying them over to a new magnetometer fit
        self._tpose_raw: dict[str, np.ndarray] = {}
        self._lean: dict[str, StillMoment] | None = None
        self._calibrations = calibrations
        self._subject = subject
        self._body_root = body.root
        self._now = now
        self._call_in_pipeline = call_in_pipeline
        self._on_change = on_change
        self._feed = CaptureFeed(nodes.segment_of)
        self._calibration: NetworkCalibration | None = None
        #: {segment: q_person} of the newest sample of every calibrated segment
        self._q_person: dict[str, np.ndarray] = {}
        #: A heading taken before the T-pose, for the next capture.
        self.pending_heading: HeadingResult | None = None
        self.heading = HeadingSteps(self)
        #: The verdict on the newest T-pose capture (the lean and the knees check it).
        self.check = TposeCheckWatch(self, body)

    # ------------------------------------------------------------------ state

    @property
    def calibration(self) -> NetworkCalibration | None:
        """The network calibration in force (None: the skeleton keeps its rest pose)."""
        return self._calibration

    @property
    def q_person_segments(self) -> dict[str, np.ndarray]:
        """{segment: q_person_segment (4,)} of the newest sample of every calibrated
        segment (a new dict after every change: a row keeps the one of its sample)."""
        return self._q_person

    @property
    def feed(self) -> CaptureFeed:
        """The T-pose and forward-lean captures of the worn nodes."""
        return self._feed

    @property
    def nodes(self) -> NodeService:
        return self._nodes

    def now(self) -> float:
        """Host time of the newest processed sample, s."""
        return self._now()

    def run(self, fn: Callable[[], T]) -> T:
        """``fn`` on the processing thread (its result, or its exception)."""
        return self._call_in_pipeline(fn)

    def info(self) -> BodyCalibrationInfo | None:
        c = self._calibration
        if c is None:
            return None
        return BodyCalibrationInfo(
            created=c.created, method=c.method, nodes=list(c.mountings),
            segment_of=dict(c.segment_of), node_ids=dict(c.node_ids),
            q_earth_person=c.q_earth_person.tolist(), yaw_deg=c.heading_deg,
            heading_pending=c.heading_pending)

    def person_orientations(self) -> dict[str, np.ndarray]:
        """``{node: q_person_sensor (4,)}``: each node's newest orientation in the person
        frame (the earth frame turned by the calibrated heading; NWU before a T-pose)."""
        calibration = self._calibration
        q_earth_person = None if calibration is None else calibration.q_earth_person
        newest = list(self._nodes.newest_orientations().items())
        if q_earth_person is None or not newest:
            return dict(newest)
        # q_person_sensor = conj(q_earth_person) * q_earth_sensor, every node in one product
        q_person_sensor = multiply(conjugate(q_earth_person),
                                   np.stack([q for _, q in newest]))
        return {name: q for (name, _), q in zip(newest, q_person_sensor, strict=True)}

    # ------------------------------------------------------------------ samples

    def take_orientation(self, node: NodeState, taken_at: float, q_earth_sensor: np.ndarray,
                         gyr: Any) -> np.ndarray | None:
        """A filter output of a worn node (processing thread): kept for the captures, and
        its ``q_person_segment`` (4,) returned when the node is calibrated."""
        if node.segment is None or not self._feed.has_tpose:
            return None
        self._feed.append(node.spec.name, taken_at, q_earth_sensor, gyr)
        calibration = self._calibration
        if calibration is None:
            return None
        found = calibration.segment_orientation(node.spec.name, q_earth_sensor)
        if found is None or found[0] != node.segment:
            return None
        # a new dict each time: rows keep the one of their sample
        self._q_person = {**self._q_person, node.segment: found[1]}
        return found[1]

    # ------------------------------------------------------------------ stored, identities

    def load_stored(self) -> None:
        """The stored calibration, restricted to nodes still on the same segment."""
        stored = self._calibrations.load_body()
        if stored is None:
            return
        try:
            self._calibration = self._for_current_nodes(stored)
        except (KeyError, TypeError, ValueError) as exc:
            log.warning("ignoring the stored body calibration: %s", exc)

    def _for_current_nodes(self, data: dict[str, Any]) -> NetworkCalibration | None:
        """A stored NetworkCalibration, restricted to nodes that still sit on the same
        segment (a mounting belongs to one physical node on one segment; identities are
        checked again as they arrive, :meth:`check_identity`)."""
        calibration = NetworkCalibration.from_dict(data)
        keep = {n for n, seg in calibration.segment_of.items()
                if (node := self._nodes.get(n)) is not None and node.segment == seg}
        if not keep:
            return None
        if keep != set(calibration.mountings):
            calibration = restricted(calibration, keep)
        return calibration

    def check_identity(self, node: NodeState) -> None:
        """Drop a stored mounting when another physical node now sits on its segment."""
        c = self._calibration
        name = node.spec.name
        if c is None or name not in c.mountings:
            return
        stored = c.node_ids.get(name)
        if stored and stored != node.key:
            log.warning("node %s is now %s (calibrated as %s): its mounting is dropped; "
                        "capture the T-pose again", name, node.key, stored)
            keep = set(c.mountings) - {name}
            self._calibration = restricted(c, keep) if keep else None
            segment = c.segment_of.get(name)
            self._q_person = {s: q for s, q in self._q_person.items() if s != segment}
            self._on_change()
            self._note_dropped(f"mounting of {name} dropped (now node {node.key}, "
                               f"calibrated as {stored})", [segment] if segment else [])

    def nodes_moved(self, moved: set[str], touched: set[str]) -> list[str]:
        """Nodes ``moved`` to other segments (processing thread): new captures, their
        mountings dropped (returned), the ``touched`` segments back to rest."""
        self._feed = CaptureFeed(self._nodes.segment_of)  # new captures start empty
        dropped: list[str] = []
        c = self._calibration
        if c is not None:
            dropped = sorted(set(c.mountings) & moved)
            keep = set(c.mountings) - moved
            self._calibration = restricted(c, keep) if keep else None
        self._q_person = {s: q for s, q in self._q_person.items() if s not in touched}
        self._on_change()
        self._note_dropped(f"nodes moved to other segments ({', '.join(sorted(moved))})",
                           sorted(touched))
        return dropped

    def _note_dropped(self, what: str, segments: list[str]) -> None:
        c = self._calibration
        self._note_change(kind="body_mountings_dropped", what=what,
                          calibration=None if c is None else c.to_dict(), segments=segments)

    # ------------------------------------------------------------------ the T-pose

    def request_tpose(self) -> None:
        """Ask the subject to take the T-pose now (the wizard's countdown starts; a real
        subject reads it on screen, a simulated one does it)."""
        self._subject.take_tpose()

    def tpose_status(self) -> TposeStatus:
        """Per-node stillness of the T-pose window (live wizard feedback)."""

        def status() -> TposeStatus:
            tpose = self._feed.tpose()
            if tpose is None:  # spare nodes only: nothing to hold still (capture refuses)
                return TposeStatus(ready=False, nodes={}, moving_nodes=[], missing_nodes=[])
            report = tpose.stillness(self._now())
            moving = [n for n, r in report.items() if r["state"] in ("moving", "collecting")]
            missing = [n for n, r in report.items() if r["state"] in ("missing", "stale")]
            return TposeStatus(ready=not moving and not missing, nodes=report,
                               moving_nodes=moving, missing_nodes=missing)

        return self._call_in_pipeline(status)

    def forget_samples(self) -> None:
        """Drop every sample the captures hold (a capture refuses until new ones come)."""
        self._call_in_pipeline(self._feed.forget)

    def capture_tpose(self, *, heading_method: str | None = None) -> BodyCalibrationInfo:
        """Capture the T-pose now; applied at once and saved, and checked from now on
        (:attr:`check`: ``checking`` until the forward lean decides; a refused capture
        gives way to the calibration in force before it). CaptureRefused (409) when a
        node moves or is missing."""
        if heading_method not in TPOSE_HEADING_METHODS:
            raise InvalidRequestError(f"unknown heading_method {heading_method!r}")

        def capture() -> NetworkCalibration:
            pending = self.pending_heading
            method = heading_method
            q_ep = None
            if method in (None, "pending", "aligned_node"):
                if pending is not None:
                    method, q_ep = "aligned_node", np.asarray(pending.q_earth_person)
                elif method in ("pending", "aligned_node"):
                    raise CalibrationConflict(
                        "no pending heading: POST /api/calibration/heading first")
                else:
                    method = "forward_pose"
            elif method == "previous":
                if self._calibration is None:
                    raise CalibrationConflict("no previous calibration to take the heading of")
                q_ep = self._calibration.q_earth_person
            node_ids = {n.spec.name: n.key for n in self._nodes.states() if n.segment}
            try:
                calibration = self.tpose_capture().capture(
                    self._now(), q_earth_person=q_ep, heading_method=method,
                    node_ids=node_ids,
                )
            except CalibrationRefused as exc:
                raise CaptureRefused.from_refusal(exc) from exc
            if pending is not None and q_ep is not None and pending.method != "aligned_node":
                calibration = replace(calibration, method=f"tpose+{pending.method}")
            self.pending_heading = None
            previous = self._calibration
            self.apply(calibration, what=f"T-pose captured (heading {calibration.method})")
            self._note_tpose(calibration)
            self.check.start(calibration, previous, self._now())
            return calibration

        self._call_in_pipeline(capture)
        info = self.info()
        assert info is not None
        return info

    def tpose_capture(self) -> Any:
        """The T-pose capture, fed up to the newest sample (processing thread)."""
        tpose = self._feed.tpose()
        if tpose is None:
            raise CalibrationConflict("no node is on a body segment: nothing to calibrate")
        return tpose

    def set_heading(self, *, method: str, node: str | None = None,
                    yaw_deg: float | None = None) -> HeadingResult:
        """The heading step (see ``POST /api/calibration/heading`` and :mod:`.heading`)."""
        return self.heading.set(method=method, node=node, yaw_deg=yaw_deg)

    def default_heading_node(self) -> str:
        """The node the aligned-node heading reads by default: the root segment's, else
        the first worn one."""
        states = self._nodes.states()
        for node in states:
            if node.segment == self._body_root:
                return node.spec.name
        for node in states:
            if node.segment is not None:
                return node.spec.name
        raise NodeUnavailable("no node on a body segment to take the heading from")

    # ------------------------------------------------------------------ magnetometer fits

    def _note_tpose(self, calibration: NetworkCalibration) -> None:
        """The T-pose's still moment: each captured node's raw field (processing thread)."""
        self._tpose_raw = {n: raw for n in calibration.reference_q_earth_sensor
                           if (raw := self._raw_field(n)) is not None}
        self._lean = None

    def note_lean(self, calibration: NetworkCalibration) -> None:
        """The forward lean's still moment, after its heading was applied (processing
        thread): each trunk node's orientation and raw field."""
        newest = self._nodes.newest_orientations()
        from ahrs_mocap.fusion.tpose import TRUNK_SEGMENTS

        self._lean = {n: StillMoment(newest[n], raw)
                      for n, s in calibration.segment_of.items()
                      if s in TRUNK_SEGMENTS and n in newest
                      and (raw := self._raw_field(n)) is not None}

    def rebase_for_fit(self, name: str, fit: Any) -> bool:
        """Carry the calibration in force over to node ``name``'s new magnetometer fit
        (processing thread; :func:`fusion.capture_rebase.rebase_for_fit`): its T-pose
        reference and, for a forward-pose heading, the heading. False when the T-pose's
        raw field of the node is not known (a stored calibration): nothing changes."""
        calibration = self._calibration
        raw = self._tpose_raw.get(name)
        if calibration is None or raw is None:
            return False
        lean = self._lean if "forward_pose" in calibration.method else None
        try:
            new, self._lean = rebase_for_fit(calibration, name, fit, tpose_raw_ut=raw,
                                             lean=lean)
        except ValueError as exc:  # CalibrationRefused: the lean no longer gives a heading
            log.warning("T-pose not carried over to the new fit of %s: %s", name, exc)
            return False
        self.apply(new, what=f"T-pose carried over to the new magnetometer fit of {name}")
        return True

    # ------------------------------------------------------------------ apply, clear

    def apply(self, calibration: NetworkCalibration, *,
              what: str = "body calibration applied") -> None:
        """Put ``calibration`` in force at once (processing thread) and save it; ``what``
        names the change in a running take's log."""
        self._calibration = calibration
        self._q_person = calibration.segment_orientations(self._nodes.newest_orientations())
        self._on_change()
        document = calibration.to_dict()
        self._note_change(kind="body", what=what, calibration=document)
        self._calibrations.save_body(document)

    def restore(self, calibration: NetworkCalibration | None) -> None:
        """Put ``calibration`` back in force (processing thread) and save it; None: no
        calibration (the skeleton returns to the preview) and no file. A refused
        capture gives way to the calibration before it this way."""
        what = "T-pose capture refused by its check"
        if calibration is not None:
            self.apply(calibration, what=f"{what}: the calibration before it is back")
            return
        self._calibration = None
        self._q_person = {}
        self._on_change()
        self._note_change(kind="body", what=f"{what}: no calibration", calibration=None)
        self._calibrations.delete_body()

    def check_info(self) -> BodyCheckInfo | None:
        """The verdict on the newest T-pose capture (None: none was taken)."""
        return self.check.info()

    def clear(self) -> None:
        """Drop the calibration (the skeleton returns to its rest pose) and its file."""

        def clear() -> None:
            self._calibration = None
            self.check.forget()
            self._on_change()
            self._note_change(kind="body", what="body calibration cleared", calibration=None)
            self._calibrations.delete_body()

        self._call_in_pipeline(clear)


def restricted(calibration: NetworkCalibration, nodes: set[str]) -> NetworkCalibration:
    """``calibration`` with only the mountings of ``nodes``."""
    return replace(
        calibration,
        mountings={n: q for n, q in calibration.mountings.items() if n in nodes},
        segment_of={n: s for n, s in calibration.segment_of.items() if n in nodes},
        node_ids={n: i for n, i in calibration.node_ids.items() if n in nodes},
        reference_q_earth_sensor={n: q for n, q in calibration.reference_q_earth_sensor.items()
                                  if n in nodes},
        reference_q_person_segment={
            n: q for n, q in calibration.reference_q_person_segment.items() if n in nodes},
    )
