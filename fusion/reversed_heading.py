"""A plausibility check of the person heading: knees that bend the wrong way.

The heading of the person frame (eq. 29) comes from an aligned node, a known yaw, or the
forward lean after the T-pose. If it is 180 degrees off (the person leaned backward, or
faced the other way), every segment orientation is turned about the vertical by that
error: ``q_person_segment' = conj(R) q_person_segment R`` with R the 180-degree yaw, for
mountings captured in the same wrong frame. A joint rotation then reads with its
horizontal axes reversed, so the knee, whose flexion axis is horizontal (lateral),
reads ``-flexion``: every bend of the knee shows as hyperextension.

The knee cannot hyperextend far (a few degrees; beyond about 15 degrees is rare), so a
knee that reads below ``min_knee_flexion_deg`` for ``hold_s`` is taken as a sign that the
heading is reversed. A heading reset does not mend it (the mountings were taken in the
wrong frame): the T-pose must be captured again. Only the knees are watched: the
elbow's flexion axis is vertical in the T-pose (unchanged by a yaw), and the hip and
trunk extend backward legitimately.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field


@dataclass(frozen=True, slots=True)
class ReversedHeadingSettings:
    """Thresholds of :class:`ReversedHeadingCheck`."""

    #: Knee flexion (degrees, ISB sign: flexion positive) below which a knee is implausible.
    min_knee_flexion_deg: float = -25.0
    #: How long (seconds) a knee must stay there before the heading is suspected.
    hold_s: float = 0.5


@dataclass(slots=True)
class ReversedHeadingCheck:
    """Feed it the joint angles of each pose (:meth:`update`); :attr:`suspected` tells
    whether the heading looks reversed, :attr:`evidence` which knee and how far."""

    settings: ReversedHeadingSettings = field(default_factory=ReversedHeadingSettings)
    suspected: bool = False
    evidence: str = ""
    _below_since: dict[str, float] = field(default_factory=dict)

    def reset(self) -> None:
        """Forget what was seen (a new calibration or heading is in force)."""
        self.suspected = False
        self.evidence = ""
        self._below_since.clear()

    def update(self, t_s: float, joints_deg: Mapping[str, float]) -> bool:
        """Account for the joint angles (degrees) of the pose at ``t_s`` (seconds, any
        steady clock); returns :attr:`suspected`. Once suspected it stays so until
        :meth:`reset`."""
        s = self.settings
        for name, value in joints_deg.items():
            if not name.endswith("_knee_flexion"):
                continue
            if value < s.min_knee_flexion_deg:
                since = self._below_since.setdefault(name, t_s)
                if not self.suspected and t_s - since >= s.hold_s:
                    self.suspected = True
                    self.evidence = (f"{name.replace('_', ' ')} read {value:.0f} deg "
                                     f"for {t_s - since:.1f} s")
            else:
                self._below_since.pop(name, None)
        return self.suspected

    def message(self) -> str | None:
        """What to tell the user, or None."""
        if not self.suspected:
            return None
        return (f"The heading looks reversed ({self.evidence}: knees do not bend that "
                "way), so flexion reads as extension. Did the person lean backward after "
                "the T-pose? Capture the T-pose again, then lean forward.")
