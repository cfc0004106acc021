"""The verdict on a T-pose capture (server/services/tpose_check.py) is shown once its
consequence is done: a refused capture's predecessor is back in force and saved before
``info()`` says "refused" (an API client reading the refusal, then the calibration on
disk, found the refused capture's file there in a suite run)."""

from __future__ import annotations

from dataclasses import dataclass, field
from types import SimpleNamespace
from typing import Any

import numpy as np

from ahrs_mocap.fusion import quaternion as quat
from ahrs_mocap.server.runtime import load_body
from ahrs_mocap.server.services.tpose_check import TposeCheckWatch

SEGMENT_OF = {"right_thigh": "right_thigh", "right_shank": "right_shank"}


@dataclass
class _Body:
    """What the watch asks of the body-calibration service; ``restore`` records what the
    watch showed while it ran."""

    newest: dict[str, np.ndarray]
    calibration: Any = None
    shown_during_restore: list[str] = field(default_factory=list)
    watch: TposeCheckWatch | None = None

    def now(self) -> float:
        return 1.0

    @property
    def nodes(self) -> SimpleNamespace:
        return SimpleNamespace(newest_orientations=lambda: dict(self.newest))

    def restore(self, previous: Any) -> None:
        assert self.watch is not None
        info = self.watch.info()
        self.shown_during_restore.append("none" if info is None else info.state)


def test_a_refusal_is_shown_after_the_calibration_before_it_is_back() -> None:
    identity = np.array([1.0, 0.0, 0.0, 0.0])
    body = _Body(newest=dict.fromkeys(SEGMENT_OF, identity))
    watch = TposeCheckWatch(body, load_body("five_node", height_m=1.75))  # type: ignore[arg-type]
    body.watch = watch
    captured = SimpleNamespace(reference_q_earth_sensor=dict.fromkeys(SEGMENT_OF, identity),
                               segment_of=SEGMENT_OF, created="2026-12-18T14:36:25+00:00")
    watch.start(captured, previous=None, now=0.0)  # type: ignore[arg-type]
    watch.watch()
    assert watch.info() is not None and watch.info().state == "checking"
    # the right thigh turns 40 deg about the vertical: the capture is refused
    body.newest["right_thigh"] = quat.from_axis_angle(np.array([0.0, 0.0, 1.0]),
                                                      np.radians(40.0))
    watch._watched_at = -1.0  # look again now (the watch looks at most every 20 ms)
    watch.watch()
    assert body.shown_during_restore == ["checking"]
    info = watch.info()
    assert info is not None and info.state == "refused"
    assert info.reason is not None and info.reason.startswith("the right leg moved")
    assert info.created == captured.created
