"""Hinge-joint heading correction: the relative heading of two segments from a kinematic
constraint (after Laidig, Schauer, Seel et al., ICORR 2017, for one-axis hinges, and
Laidig, Weygers, Seel, Sensors 22(24) 9850, 2022, for two-axis joints such as the elbow).

The filters' outputs of two nodes share the earth frame only as well as their
magnetometers agree; a magnetic disturbance or a poor calibration turns one of them about
the vertical by an unknown ``delta``. The joint constrains ``delta``:

- one-axis hinge (knee): the axis ``j`` is the same line in both segments, so in the
  person frame ``R_p j_p = R_z(delta) R_c j_c``. Over a window, ``delta`` maximising
  ``sum w u . R_z(delta) v`` (``u = R_p j_p``, ``v = R_c j_c``) is
  ``atan2(sum (u_y v_x - u_x v_y), sum (u_x v_x + u_y v_y))``: the horizontal parts'
  angle, weighted by their lengths (none when the axis is vertical, the singularity
  the paper names).
- two-axis joint (elbow: flexion axis fixed in the upper arm, pronation axis fixed in
  the forearm): the angle between the two axes is constant, ``u . R_z(delta) v = k``
  (``k = 0`` for the body model's perpendicular axes). Each sample gives
  ``a cos(delta) + b sin(delta) + e = 0`` with ``a = u_x v_x + u_y v_y``,
  ``b = u_y v_x - u_x v_y``, ``e = u_z v_z - k``; ``delta`` minimises the windowed
  sum of squares, found from the six sufficient statistics by a grid and Newton steps.
  It is observable only while the joint moves (flexion changes).

The window is exponential with time constant ``time_constant_s``: the sums are the
sufficient statistics, so an update costs a few multiplications (realtime, as in the
papers). The axes come from the body model in the segment frames (``y`` mediolateral for
knee and elbow flexion, ``z`` longitudinal for pronation), i.e. through the T-pose
mounting; they are not estimated from motion.

Fusion with the magnetometer: the child's corrected orientation is
``R_z(alpha delta) q_person_child`` with ``alpha = c / (c + m)``: ``c`` the constraint's
confidence (0..1, how well the window determines ``delta``), ``m`` the magnetometer's
trust (0..1 from :func:`magnetometer_trust`); ``alpha = 0`` for the ``magnetometer`` aid
and ``1`` (where observable) for ``constraints``.

Frames: ``q_person_segment`` [w, x, y, z], person frame (x forward, y left, z up);
angles rad unless named ``_deg``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike

from ahrs_mocap.fusion import pose_plan as fq  # the same formulas on plain floats

HingeKind = Literal["one_axis", "two_axis"]
HeadingAid = Literal["auto", "magnetometer", "constraints"]
HEADING_AIDS: tuple[str, ...] = ("auto", "magnetometer", "constraints")

_Y = np.array([0.0, 1.0, 0.0])
_Z = np.array([0.0, 0.0, 1.0])

#: The two-axis cost's search grid (rad) and its cosines and sines, computed once.
_GRID = np.linspace(-math.pi, math.pi, 144, endpoint=False)
_GRID_C, _GRID_S = np.cos(_GRID), np.sin(_GRID)
_GRID_CC, _GRID_CS, _GRID_SS = _GRID_C * _GRID_C, _GRID_C * _GRID_S, _GRID_S * _GRID_S
#: Each grid point's neighbours on the circle (np.roll by one, without its cost).
_GRID_PREV = np.roll(np.arange(len(_GRID)), 1)
_GRID_NEXT = np.roll(np.arange(len(_GRID)), -1)


@dataclass(frozen=True, slots=True)
class HingeSpec:
    """A constrained joint: ``child`` segment on ``parent``; ``parent_axis`` (3,) in the
    parent's segment frame, ``child_axis`` (3,) in the child's; ``k`` the constant dot
    product of the two (1 for a one-axis hinge, 0 for perpendicular two-axis joints)."""

    parent: str
    child: str
    kind: HingeKind
    parent_axis: np.ndarray
    child_axis: np.ndarray
    k: float


#: Joints treated as hinges, keyed by the child segment without its side prefix.
HINGE_JOINTS: dict[str, tuple[HingeKind, np.ndarray, np.ndarray, float]] = {
    "shank": ("one_axis", _Y, _Y, 1.0),  # knee flexion about the mediolateral axis
    "forearm": ("two_axis", _Y, _Z, 0.0),  # elbow flexion (upper arm y), pronation (forearm z)
}


def hinges_of(parents: dict[str, str | None]) -> list[HingeSpec]:
    """The hinges among ``parents`` (segment -> parent segment), parents before children."""
    out = []
    for segment, parent in parents.items():
        base = segment.split("_", 1)[1] if segment.startswith(("right_", "left_")) else segment
        if parent is None or base not in HINGE_JOINTS:
            continue
        kind, a_p, a_c, k = HINGE_JOINTS[base]
        out.append(HingeSpec(parent=parent, child=segment, kind=kind, parent_axis=a_p,
                             child_axis=a_c, k=k))
    return out


def magnetometer_trust(*, calibrated: bool, norm_deviation: float, dip_deviation_deg: float
                       ) -> float:
    """Trust 0..1 of a node's magnetometer heading: 0 without calibration; else
    ``exp(-(n / 0.05)^2 - (d / 3)^2)`` of the calibrated field's norm deviation ``n``
    (fraction of its expected norm) and dip deviation ``d`` (deg) from the expected."""
    if not calibrated:
        return 0.0
    return math.exp(-(norm_deviation / 0.05) ** 2 - (dip_deviation_deg / 3.0) ** 2)


@dataclass(slots=True)
class HingeHeadingEstimator:
    """Windowed estimate of one hinge's heading offset ``delta`` (rad) of the child.

    ``update(q_parent, q_child, dt)`` with person-frame orientations returns
    ``(delta, confidence)``; ``confidence`` 0..1 is how well the window determines
    ``delta``: for one axis the weighted length of the summed horizontal products per
    unit weight; for two axes the cost's curvature at the minimum per unit weight against
    ``curvature_scale``, zero while a second minimum is nearly as deep (ambiguous).
    Both are solved again at most every ``solve_interval_s`` of ``dt``, held between."""

    spec: HingeSpec
    time_constant_s: float = 4.0
    curvature_scale: float = 0.05
    #: s: ``delta`` and ``confidence`` are solved from the window at most this often
    #: (the sums are updated at every call); 0 solves at every call. The window spans
    #: seconds, so a solve every 20 ms follows it, and the two-axis solve (a grid search,
    #: about 25 us) then costs one pose in five at 240 poses a second
    solve_interval_s: float = 0.02
    delta: float = 0.0
    confidence: float = 0.0
    #: [weight, A, B, Saa, Sab, Sbb, Sae, Sbe, See]
    _s: list[float] = field(default_factory=lambda: [0.0] * 9)
    #: s of ``dt`` since the last solve (infinite before the first: it solves at once)
    _since_solve: float = math.inf
    #: the spec's parent and child axes as floats (the update works on plain floats,
    #: fusion.pose_plan: numpy's per-call cost on 3-vectors is many times the arithmetic)
    _axes: tuple[fq.Vector, fq.Vector] = field(init=False)

    def __post_init__(self) -> None:
        px, py, pz = (float(c) for c in self.spec.parent_axis)
        cx, cy, cz = (float(c) for c in self.spec.child_axis)
        self._axes = ((px, py, pz), (cx, cy, cz))

    def update(self, q_parent: ArrayLike, q_child: ArrayLike, dt: float) -> tuple[float, float]:
        spec = self.spec
        parent_axis, child_axis = self._axes
        u = fq.rotate(fq.as_floats(q_parent, name="q_parent"), parent_axis)
        v = fq.rotate(fq.as_floats(q_child, name="q_child"), child_axis)
        a = u[0] * v[0] + u[1] * v[1]
        b = u[1] * v[0] - u[0] * v[1]
        e = u[2] * v[2] - spec.k
        # exponential window: every sum decays by exp(-dt / tau) per step
        dt = max(float(dt), 0.0)
        decay = math.exp(-dt / self.time_constant_s)
        sums = self._s
        for index, term in enumerate((1.0, a, b, a * a, a * b, b * b, a * e, b * e, e * e)):
            sums[index] = sums[index] * decay + term
        self._since_solve += dt
        if self._since_solve < self.solve_interval_s:
            return self.delta, self.confidence  # solved less than solve_interval_s ago
        self._since_solve = 0.0
        if spec.kind == "one_axis":
            self._solve_one_axis()
        else:
            self._solve_two_axis()
        return self.delta, self.confidence

    def _solve_one_axis(self) -> None:
        w, big_a, big_b = self._s[:3]
        if w <= 0.0:
            return
        # delta = atan2(sum b, sum a) maximises sum u . R_z(delta) v
        self.delta = math.atan2(big_b, big_a)
        self.confidence = min(1.0, math.hypot(big_a, big_b) / w / 0.5)

    def _cost(self, d: float) -> float:
        _, _, _, saa, sab, sbb, sae, sbe, see = self._s
        c, s = math.cos(d), math.sin(d)
        # J = sum (a c + b s + e)^2
        return c * c * saa + 2 * c * s * sab + s * s * sbb + 2 * c * sae + 2 * s * sbe + see

    def _grid_cost(self) -> np.ndarray:
        """The cost on the search grid :data:`_GRID` (the same formula as :meth:`_cost`)."""
        _, _, _, saa, sab, sbb, sae, sbe, see = self._s
        return (_GRID_CC * saa + 2 * _GRID_CS * sab + _GRID_SS * sbb + 2 * _GRID_C * sae
                + 2 * _GRID_S * sbe + see)

    def _solve_two_axis(self) -> None:
        w = self._s[0]
        if w <= 0.0:
            return
        grid = _GRID
        cost = self._grid_cost()
        # local minima on the circular grid
        minima = np.flatnonzero((cost <= cost[_GRID_PREV]) & (cost <= cost[_GRID_NEXT]))
        order = minima[np.argsort(cost[minima])].tolist()
        costs = cost.tolist()
        # minima about as deep as the best are told apart by continuity: the one
        # nearest the previous estimate (0 at first: the magnetometer's heading)
        close = [i for i in order
                 if (costs[i] - costs[order[0]]) / w < 0.5 * self.curvature_scale]
        nearest = min(close, key=lambda i: abs(
            (float(grid[i]) - self.delta + math.pi) % (2 * math.pi) - math.pi))
        best = float(grid[nearest])
        order = [nearest, *[i for i in order if i != nearest]]
        cost_at = self._cost
        for _ in range(4):  # Newton on J(delta) from finite differences
            h = 1e-3
            j0, jp, jm = cost_at(best), cost_at(best + h), cost_at(best - h)
            curvature = (jp - 2 * j0 + jm) / (h * h)
            if curvature <= 0.0:
                break
            best -= (jp - jm) / (2 * h) / curvature
        j0, jp, jm = cost_at(best), cost_at(best + 1e-3), cost_at(best - 1e-3)
        curvature = max(0.0, (jp - 2 * j0 + jm) / 1e-6) / w
        confidence = min(1.0, curvature / self.curvature_scale)
        if len(order) > 1:
            second = costs[order[1]]
            # a second minimum nearly as deep: the window does not tell the two apart
            gap = (second - j0) / w
            confidence *= min(1.0, max(0.0, gap / (0.5 * self.curvature_scale)))
        self.delta = (best + math.pi) % (2 * math.pi) - math.pi
        self.confidence = confidence


@dataclass(slots=True)
class HingeHeadingCorrector:
    """Corrects the children of every hinge of a body, sample by sample.

    ``aid``: ``"magnetometer"`` (no correction), ``"constraints"`` (``alpha = 1`` once the
    confidence exceeds ``min_confidence``; the last estimate is held while it does not)
    or ``"auto"`` (``alpha = c / (c + m)``). ``correct(q_person_segment, dt, trust)``
    takes segment -> q (4,) and node-magnetometer trust per segment (missing: 0) and
    returns a new dict with the children turned by ``alpha delta`` about the vertical."""

    hinges: list[HingeSpec]
    aid: HeadingAid = "auto"
    time_constant_s: float = 4.0
    min_confidence: float = 0.2
    estimators: dict[str, HingeHeadingEstimator] = field(default_factory=dict)
    applied: dict[str, float] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.aid not in HEADING_AIDS:
            raise ValueError(f"heading aid must be one of {HEADING_AIDS}, got {self.aid!r}")
        for spec in self.hinges:
            self.estimators[spec.child] = HingeHeadingEstimator(
                spec, time_constant_s=self.time_constant_s)
            self.applied[spec.child] = 0.0

    def correct(self, q_person_segment: dict[str, np.ndarray], dt: float,
                trust: dict[str, float] | None = None) -> dict[str, np.ndarray]:
        out = dict(q_person_segment)
        if self.aid == "magnetometer":
            return out
        trust = trust or {}
        for spec in self.hinges:
            if spec.parent not in out or spec.child not in out:
                continue
            estimator = self.estimators[spec.child]
            delta, confidence = estimator.update(out[spec.parent], out[spec.child], dt)
            if self.aid == "constraints":
                if confidence >= self.min_confidence:
                    self.applied[spec.child] = delta
            else:
                m = min(trust.get(spec.parent, 0.0), trust.get(spec.child, 0.0))
                c = confidence if confidence >= self.min_confidence else 0.0
                alpha = c / (c + m) if c + m > 0.0 else 0.0
                if alpha > 0.0 or m > 0.0:
                    self.applied[spec.child] = alpha * delta
            # R_z(applied) * q_person_child, R_z(a) = [cos(a/2), 0, 0, sin(a/2)]
            half = 0.5 * self.applied[spec.child]
            yaw = (math.cos(half), 0.0, 0.0, math.sin(half))
            out[spec.child] = np.array(fq.multiply(
                yaw, fq.as_floats(out[spec.child], name=spec.child)))
        return out
