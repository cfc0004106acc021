"""The verdict on the newest T-pose capture (``GET /api/calibration`` ``body_check``):
``checking`` from the capture, then ``accepted`` or ``refused`` with the reason, from the
forward lean and the first knee bend that follow (:mod:`fusion.calibration_check`).

A refused capture does not stay in force: the calibration in force before it comes back
(and is saved again), or none (the skeleton returns to the preview). The verdict is
shown (:meth:`TposeCheckWatch.info`) once that is done, so a client that reads the
refusal finds the calibration before it in force and on disk.

Runs on the processing thread, after every batch (:meth:`TposeCheckWatch.watch`).
Orientations ``q_earth_sensor`` NWU; times host s.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from ahrs_mocap.fusion.body import BodyModel
from ahrs_mocap.fusion.calibration_check import CHECKING, CalibrationCheck, CheckSettings
from ahrs_mocap.fusion.network_calibration import CalibrationRefused, NetworkCalibration

if TYPE_CHECKING:
    from ahrs_mocap.server.services.body_calibration import BodyCalibrationService

log = logging.getLogger(__name__)

#: How often the held lean is looked for, s.
LEAN_POLL_S = 0.2
#: How often the legs (while checking) and the knees (once accepted) are looked at, s:
#: a leg turning the 15 deg that refuse a capture, or a first knee bend, takes longer.
WATCH_POLL_S = 0.02


@dataclass(frozen=True, slots=True)
class BodyCheckInfo:
    """The verdict on the newest T-pose capture (fields of server.api.models.BodyCheckInfo)."""

    state: str  # checking, accepted or refused
    reason: str | None  # why refused
    created: str | None  # the checked capture's creation time (UTC ISO)
    knees_checked: list[str]  # shanks whose first bend agreed with the knee axis


class TposeCheckWatch:
    """The check of ``body``'s captures (one per body-calibration service)."""

    def __init__(self, body: BodyCalibrationService, model: BodyModel, *,
                 settings: CheckSettings | None = None) -> None:
        self._body = body
        self._model = model
        self.settings = settings or CheckSettings()
        self._check: CalibrationCheck | None = None
        self._created: str | None = None
        #: The calibration in force before the checked capture (back if it is refused).
        self._previous: NetworkCalibration | None = None
        self._lean_tried_at = 0.0
        self._watched_at = -WATCH_POLL_S
        #: What :meth:`info` shows, one tuple (read by other threads): (the check, its
        #: state and reason, the capture's creation time). A verdict is shown once its
        #: consequence is done (a refused capture's predecessor back in force and saved).
        self._shown: tuple[CalibrationCheck, str, str | None, str | None] | None = None

    def start(self, captured: NetworkCalibration, previous: NetworkCalibration | None,
              now: float) -> None:
        """A new capture is in force (processing thread): check it from ``now``."""
        self._check = CalibrationCheck(
            reference=dict(captured.reference_q_earth_sensor),
            segment_of=dict(captured.segment_of), body=self._model, started_at=now,
            settings=self.settings)
        self._created = captured.created
        self._previous = previous
        self._lean_tried_at = 0.0
        self._watched_at = -WATCH_POLL_S
        self._shown = (self._check, CHECKING, None, self._created)

    def forget(self) -> None:
        """No capture to check any more (the calibration was cleared)."""
        self._check = None
        self._previous = None
        self._shown = None

    def info(self) -> BodyCheckInfo | None:
        shown = self._shown
        if shown is None:
            return None
        check, state, reason, created = shown
        return BodyCheckInfo(state=state, reason=reason, created=created,
                             knees_checked=list(check.knees_checked))

    def watch(self) -> None:
        """One step of the check (processing thread, after every batch; it looks at most
        every WATCH_POLL_S of the pipeline's time)."""
        check = self._check
        body = self._body
        if check is None or check.state not in (CHECKING, "accepted"):
            return
        now = body.now()
        if 0.0 <= now - self._watched_at < WATCH_POLL_S:
            return
        self._watched_at = now
        was = check.state
        if check.state == CHECKING:
            check.observe_legs(now, body.nodes.newest_orientations())
            calibration = body.calibration
            if (check.state == CHECKING and calibration is not None
                    and not calibration.heading_pending
                    and now - self._lean_tried_at >= LEAN_POLL_S):
                self._lean_tried_at = now
                self._look_for_lean(check, now, calibration)
        else:
            check.observe_knees(now, body.q_person_segments)
        if check.state != was:
            if check.state == "refused":
                log.warning("T-pose capture refused: %s", check.reason)
                body.restore(self._previous)
            else:
                log.info("T-pose capture accepted (the forward lean agrees)")
            self._shown = (check, check.state, check.reason, self._created)

    def _look_for_lean(self, check: CalibrationCheck, now: float,
                       calibration: NetworkCalibration) -> None:
        lean = self._body.feed.lean()
        trunk = [n for n in check.trunk_nodes if lean is not None and n in lean.segment_of]
        if not trunk:  # no trunk node: nothing pitches, the legs and time decide
            check.observe_lean(now, {}, calibration.q_earth_person)
            return
        try:
            held: dict[str, Any] = lean.held_orientations(now, trunk)
        except CalibrationRefused:
            return  # not held still yet
        check.observe_lean(now, held, calibration.q_earth_person)
