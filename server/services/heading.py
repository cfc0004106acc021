"""The heading of the person frame (eq. 29): its steps (``POST /api/calibration/heading``),
the watch for the held forward lean while a calibration's heading is pending, and the
watch for a reversed heading (knees bending the wrong way).

Headings are ``q_earth_person`` (4,) NWU, a yaw; ``yaw_deg`` degrees from north,
counter-clockwise. Times: host s, the pipeline's (the newest processed sample's).
"""

from __future__ import annotations

import logging
from collections.abc import Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from ahrs_mocap.fusion.network_calibration import CalibrationRefused
from ahrs_mocap.fusion.quaternion import yaw_of
from ahrs_mocap.fusion.reversed_heading import ReversedHeadingCheck
from ahrs_mocap.server.domain_errors import (
    CalibrationConflict,
    CaptureRefused,
    InvalidRequestError,
    NodeUnavailable,
)

if TYPE_CHECKING:
    from ahrs_mocap.server.services.body_calibration import BodyCalibrationService

log = logging.getLogger(__name__)

#: How often a pending heading looks for the forward lean, s.
FORWARD_POSE_POLL_S = 0.2
HEADING_METHODS = ("aligned_node", "forward_pose", "reset", "yaw", "clear")


@dataclass(frozen=True, slots=True)
class HeadingResult:
    """A heading step's outcome (fields of server.api.models.HeadingResult)."""

    method: str
    node: str | None
    yaw_deg: float | None
    q_earth_person: list[float] | None
    applied_to_calibration: bool  # the calibration in force changed; else kept for later


def heading_result(method: str, node: str | None, q_ep: Any, *, applied: bool
                   ) -> HeadingResult:
    q = None if q_ep is None else np.asarray(q_ep, dtype=np.float64)
    return HeadingResult(method=method, node=node,
                         yaw_deg=None if q is None else float(np.degrees(yaw_of(q))),
                         q_earth_person=None if q is None else q.tolist(),
                         applied_to_calibration=applied)


def calibration_pending(calibration: Any) -> bool:
    """A calibration is in force and its heading is still pending."""
    return calibration is not None and calibration.heading_pending


class HeadingSteps:
    """The heading of ``body``'s calibration (one per body-calibration service)."""

    def __init__(self, body: BodyCalibrationService) -> None:
        self._body = body
        self._forward_pose_tried_at = 0.0
        #: Knees bending the wrong way: the heading is probably 180 deg off.
        self._check = ReversedHeadingCheck()
        self._checked_for: Any = None

    def set(self, *, method: str, node: str | None = None,
            yaw_deg: float | None = None) -> HeadingResult:
        """One heading step (see ``server.api.models.HeadingRequest``)."""
        from ahrs_mocap.fusion.tpose import heading_from_aligned_node

        body = self._body
        if node is not None:
            body.nodes.node(node)  # UnknownNode (404) before any change

        def apply() -> HeadingResult:
            calibration = body.calibration
            if method == "clear":
                body.pending_heading = None
                return heading_result("clear", None, None, applied=False)
            if method == "forward_pose":
                if calibration is None:
                    raise CalibrationConflict("capture the T-pose before the forward lean")
                try:
                    lean = body.feed.lean() or body.tpose_capture()
                    new = lean.capture_forward_pose(body.now(), calibration)
                except CalibrationRefused as exc:
                    raise CaptureRefused.from_refusal(exc) from exc
                body.apply(new, what="heading from the forward lean (asked)")
                body.note_lean(new)
                return heading_result(method, None, new.q_earth_person, applied=True)
            if method == "reset":
                if calibration is None:
                    raise CalibrationConflict("no calibration to reset the heading of")
                try:
                    # only while the subject holds still (409 naming who moves): a reset
                    # while turning would take the trunk's yaw of that instant
                    new = body.tpose_capture().capture_heading_reset(body.now(), calibration)
                except CalibrationRefused as exc:
                    raise CaptureRefused.from_refusal(exc) from exc
                body.apply(new, what="heading reset")
                return heading_result(method, None, new.q_earth_person, applied=True)
            if method == "yaw":
                if yaw_deg is None:
                    raise InvalidRequestError("method 'yaw' needs yaw_deg")
                from ahrs_mocap.fusion.quaternion import yaw_quaternion

                q_ep = yaw_quaternion(np.radians(yaw_deg))
                used = None
            elif method == "aligned_node":
                used = node or body.default_heading_node()
                q = body.nodes.node(used).q_earth_sensor
                if q is None:
                    raise NodeUnavailable(f"node {used} has sent no orientation yet")
                q_ep = heading_from_aligned_node(q)
            else:
                raise InvalidRequestError(f"unknown heading method {method!r}")
            applied = calibration is not None and calibration.heading_pending
            if applied:
                body.apply(calibration.rebase_heading(q_ep, method=f"tpose+{method}"),
                           what=f"heading set ({method}"
                                + (f" {yaw_deg:g} deg)" if method == "yaw" else f" {used})"))
                body.pending_heading = None
            result = heading_result(method, used, q_ep, applied=applied)
            if not applied:
                body.pending_heading = result
            return result

        return body.run(apply)

    # ------------------------------------------------------------------ watches

    def watch_forward_lean(self) -> None:
        """While the calibration's heading is pending, watch for the held forward lean
        (the default heading step) and fix the heading as soon as it is seen
        (processing thread, after every batch)."""
        body = self._body
        calibration = body.calibration
        if not body.feed.has_lean or not calibration_pending(calibration):
            return
        now = body.now()
        if now - self._forward_pose_tried_at < FORWARD_POSE_POLL_S:
            return
        self._forward_pose_tried_at = now
        lean = body.feed.lean()
        try:
            new = lean.capture_forward_pose(now, calibration)
        except CalibrationRefused:
            return
        except ValueError as exc:
            log.warning("forward-pose heading failed: %s", exc)
            return
        log.info("heading from the forward lean: %.1f deg", new.heading_deg)
        body.apply(new, what="heading from the forward lean (seen held)")
        body.note_lean(new)

    def check_joints(self, joints: Mapping[str, float], *, now: float | None = None) -> None:
        """Watch the knees of a pose solved with the calibration in force for the sign of a
        reversed heading (a new calibration starts the watch again; a pending heading is
        not judged). ``now``: the pose's host time, s (default: the pipeline's)."""
        calibration = self._body.calibration
        check = self._check
        if calibration is not self._checked_for:
            check.reset()
            self._checked_for = calibration
        if not calibration_pending(calibration) and not check.suspected:
            if check.update(self._body.now() if now is None else now, joints):
                log.warning("%s", check.message())

    def warnings(self) -> list[str]:
        """The reversed-heading warning, while it holds for the calibration in force."""
        message = self._check.message()
        calibration = self._body.calibration
        if message is None or calibration is None or calibration is not self._checked_for:
            return []
        return [message]
