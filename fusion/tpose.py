"""T-pose capture and the person heading (paper section V, eq. 29-32).

Workflow (the server's wizard):

1. Heading, either
   - *aligned node* (the paper): hold one node aligned with the person (x forward,
     y left, z up) and take :func:`heading_from_aligned_node` of its quaternion; or
   - *forward pose* (the default, no precise alignment needed): after the T-pose capture,
     the subject bends the trunk forward at the hips by 20-60 degrees, legs straight, and
     holds still; :meth:`TposeCapture.capture_forward_pose` finds the heading from the
     axis about which the trunk nodes turned (:func:`heading_from_forward_pose`).
2. T-pose: the subject stands in a T-pose (arms abducted 90 degrees, palms down, elbows
   straight) and holds still; :meth:`TposeCapture.capture` checks that every node is
   still and fresh, averages each node's quaternion over the window and computes each
   mounting with eq. 32 (the arms through eq. 30's ``q_h``, see
   :mod:`fusion.network_calibration`). Without a heading it returns a calibration marked
   ``tpose+heading_pending`` (the person assumed to face magnetic north) until step 1's
   forward pose fixes it.
3. During a session: :func:`reset_heading` re-aims the person frame at the direction the
   subject now faces (mountings kept; :meth:`TposeCapture.capture_heading_reset` once
   the subject holds still); a repeat T-pose is another :meth:`capture`, with
   ``q_earth_person`` of the previous calibration and ``heading_method="previous"``.

Why a forward lean rather than "arms forward after the T-pose": swinging straight arms
from the T-pose to the front is a rotation about the vertical axis, and a rotation about
the vertical carries no information about where the person faces; bending forward turns
the trunk about the person's left axis, which is horizontal and points 90 degrees to the
left of the heading.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from ahrs_mocap.fusion import pose_plan as fq  # the same formulas on plain floats
from ahrs_mocap.fusion import quaternion as quat
from ahrs_mocap.fusion.network_calibration import (
    ARM_SEGMENTS,
    CalibrationRefused,
    NetworkCalibration,
    mountings_from_reference,
    utc_now_iso,
    yaw_only,
)

#: Segments that turn about the person's left axis in the forward lean.
TRUNK_SEGMENTS: tuple[str, ...] = ("pelvis", "lower_chest", "head")

#: Share of the window the samples must cover (one sample period of slack at 25 Hz).
_HELD_FRACTION = 0.95

HEADING_METHODS: tuple[str, ...] = ("auto", "aligned_node", "forward_pose", "previous", "north")


def tpose_orientation(segment: str) -> np.ndarray:
    """``q_person_segment`` (4,) of ``segment`` in the T-pose: arms abducted 90 degrees
    (palms down, elbows straight), everything else in the rest pose (identity)."""
    side = ARM_SEGMENTS.get(segment)
    if side is None:
        return quat.IDENTITY.copy()
    # abduction of the right arm is a negative rotation about x (the arm swings to -y)
    angle = -0.5 * np.pi if side == "right" else 0.5 * np.pi
    return quat.from_axis_angle(np.array([1.0, 0.0, 0.0]), angle)


@dataclass(frozen=True)
class StillnessSettings:
    """When a node counts as still (all over the last ``window_s``)."""

    window_s: float = 1.0  # s, how long the subject must hold still
    max_rate_rad_s: float = 0.35  # rad/s, peak angular rate (gyro, else from quaternions)
    max_orientation_change_deg: float = 5.0  # deg, largest angle from the window's mean
    max_age_s: float = 0.5  # s, newest sample older than this: stale; also the largest gap
    rate_baseline_s: float = 0.1  # s, baseline of the rate estimated from quaternions
    history_s: float = 3.0  # s, samples kept per node

    def __post_init__(self) -> None:
        for name in ("window_s", "max_rate_rad_s", "max_orientation_change_deg", "max_age_s"):
            value = getattr(self, name)
            if not np.isfinite(value) or value <= 0.0:
                raise ValueError(f"StillnessSettings.{name} must be > 0, got {value!r}")
        if self.history_s < self.window_s:
            raise ValueError("StillnessSettings.history_s must be >= window_s")


@dataclass
class _NodeHistory:
    times: deque[float]
    quats: deque[np.ndarray]
    rates: deque[float | None]


class TposeCapture:
    """Rolling per-node windows of filter output, stillness feedback and captures.

    ``segment_of``: node -> segment for every node the capture needs (samples of other
    nodes are ignored). ``reference_pose``: segment -> ``q_person_segment`` (4,) assumed
    during the capture; the T-pose (:func:`tpose_orientation`) by default.
    """

    def __init__(
        self,
        *,
        segment_of: Mapping[str, str],
        settings: StillnessSettings | None = None,
        reference_pose: Mapping[str, ArrayLike] | None = None,
    ) -> None:
        if not segment_of:
            raise ValueError("segment_of must name at least one node")
        self.segment_of = {str(n): str(s) for n, s in segment_of.items()}
        self.settings = settings or StillnessSettings()
        self.reference_pose = {
            str(s): quat.normalize(quat.as_quaternion(q, name=f"reference_pose[{s!r}]"))
            for s, q in (reference_pose or {}).items()
        }
        self._history: dict[str, _NodeHistory] = {
            node: _NodeHistory(deque(), deque(), deque()) for node in self.segment_of
        }

    def reference_orientation(self, segment: str) -> np.ndarray:
        """The segment's assumed ``q_person_segment`` (4,) during the capture."""
        if segment in self.reference_pose:
            return self.reference_pose[segment]
        return tpose_orientation(segment)

    def feed(
        self,
        node: str,
        host_time: float,
        q_earth_sensor: ArrayLike,
        gyr: ArrayLike | None = None,
    ) -> None:
        """Add one filter output: host time s, ``q_earth_sensor`` (4,), ``gyr`` (3,) rad/s.

        Samples of nodes outside ``segment_of`` are ignored; a time that goes backwards
        (a restarted clock) starts the node's window afresh.
        """
        history = self._history.get(node)
        if history is None:
            return
        # on floats (fusion.pose_plan): this runs for every output of every worn node, and
        # numpy's per-call cost on 4-vectors is many times the arithmetic
        w, x, y, z = fq.normalize(fq.as_floats(q_earth_sensor, name="q_earth_sensor"))
        t = float(host_time)
        if history.times and t < history.times[-1]:
            history.times.clear()
            history.quats.clear()
            history.rates.clear()
        if history.quats:
            # the sign nearer the previous output (q and -q are the same rotation)
            pw, px, py, pz = history.quats[-1]
            if pw * w + px * x + py * y + pz * z < 0.0:
                w, x, y, z = -w, -x, -y, -z
        q = np.array([w, x, y, z])
        rate = None
        if gyr is not None:
            g = np.asarray(gyr, dtype=np.float64)
            if g.shape != (3,):
                raise ValueError(f"gyr must have shape (3,), got {g.shape}")
            gx, gy, gz = (float(c) for c in g)
            rate = math.sqrt(gx * gx + gy * gy + gz * gz)
        history.times.append(t)
        history.quats.append(q)
        history.rates.append(rate)
        while history.times and history.times[0] < t - self.settings.history_s:
            history.times.popleft()
            history.quats.popleft()
            history.rates.popleft()

    def clear(self) -> None:
        """Forget every buffered sample."""
        for history in self._history.values():
            history.times.clear()
            history.quats.clear()
            history.rates.clear()

    def _window(self, node: str, now: float) -> tuple[np.ndarray, np.ndarray, list[float | None]]:
        """All buffered times (N,) and quaternions (N, 4), and the gyro rates of the window."""
        history = self._history[node]
        times = np.fromiter(history.times, dtype=np.float64, count=len(history.times))
        quats = np.array(history.quats) if history.quats else np.zeros((0, 4))
        keep = (times >= now - self.settings.window_s) & (times <= now)
        rates = [r for r, k in zip(history.rates, keep, strict=True) if k]
        return times, quats, rates

    def _node_stillness(self, node: str, now: float) -> dict[str, Any]:
        s = self.settings
        report: dict[str, Any] = {
            "segment": self.segment_of[node],
            "still": False,
            "state": "missing",
            "rate_rad_s": None,
            "change_deg": None,
            "age_s": None,
            "held_s": 0.0,
            "samples": 0,
            "reason": "missing: no samples received",
        }
        times_all, quats_all, rates = self._window(node, now)
        past = times_all <= now
        if not past.any():
            return report
        age = now - float(times_all[past][-1])
        report["age_s"] = age
        if age > s.max_age_s:
            report.update(state="stale", reason=f"stale: last sample {age:.1f} s ago")
            return report
        in_window = past & (times_all >= now - s.window_s)
        times = times_all[in_window]
        quats = quats_all[in_window]
        report["samples"] = int(len(times))
        # held: the latest run of samples without a gap longer than max_age_s, up to now
        times_past = times_all[past]
        gaps = np.nonzero(np.diff(times_past) > s.max_age_s)[0]
        run_start = float(times_past[gaps[-1] + 1 if len(gaps) else 0])
        held = min(s.window_s, now - run_start)
        report["held_s"] = held
        # orientation change: the largest angle of any sample from the window's mean
        mean = quat.average(quats)
        change = float(np.degrees(np.max(quat.angle_between(mean, quats))))
        report["change_deg"] = change
        # angular rate: the gyroscope when fed, else quaternion differences over a baseline
        gyro_rates = [r for r in rates if r is not None]
        if gyro_rates:
            rate = float(max(gyro_rates))
        else:
            rate = _rate_from_quaternions(
                times_all[past], quats_all[past], times[0], s.rate_baseline_s
            )
        report["rate_rad_s"] = rate
        if rate is not None and rate > s.max_rate_rad_s:
            report.update(
                state="moving",
                reason=f"moving: rotating at {rate:.2f} rad/s (limit {s.max_rate_rad_s:.2f})",
            )
        elif change > s.max_orientation_change_deg:
            report.update(
                state="moving",
                reason=(
                    f"moving: orientation varied by {change:.1f} deg"
                    f" (limit {s.max_orientation_change_deg:.1f})"
                ),
            )
        elif held < _HELD_FRACTION * s.window_s:
            report.update(
                state="collecting",
                reason=f"hold still: {held:.1f} of {s.window_s:.1f} s",
            )
        else:
            report.update(still=True, state="still", reason="still")
        return report

    def stillness(self, now: float) -> dict[str, dict[str, Any]]:
        """Per node: ``still`` (bool), ``state`` (still, moving, collecting, stale,
        missing), ``rate_rad_s``, ``change_deg``, ``age_s``, ``held_s``, ``samples``,
        ``segment`` and a human ``reason`` (JSON-ready; None where unknown)."""
        return {node: self._node_stillness(node, float(now)) for node in self.segment_of}

    def _require_still(self, now: float, nodes: list[str], what: str) -> dict[str, np.ndarray]:
        """Averaged ``q_earth_sensor`` per node, or CalibrationRefused naming the culprits."""
        reports = {node: self._node_stillness(node, now) for node in nodes}
        moving = [n for n, r in reports.items() if r["state"] in ("moving", "collecting")]
        stale = [n for n, r in reports.items() if r["state"] == "stale"]
        missing = [n for n, r in reports.items() if r["state"] in ("missing", "stale")]
        if moving or missing:
            problems = "; ".join(
                f"{n} ({reports[n]['segment']}): {reports[n]['reason']}"
                for n in nodes
                if not reports[n]["still"]
            )
            raise CalibrationRefused(
                f"{what} refused: {problems}",
                moving_nodes=moving,
                missing_nodes=missing,
                stale_nodes=stale,
                details=reports,
            )
        averaged: dict[str, np.ndarray] = {}
        for node in nodes:
            times, quats, _ = self._window(node, now)
            keep = (times >= now - self.settings.window_s) & (times <= now)
            averaged[node] = quat.average(quats[keep])
        return averaged

    def held_orientations(self, now: float, nodes: list[str]) -> dict[str, np.ndarray]:
        """``q_earth_sensor`` (4,) of each of ``nodes`` averaged over the window ending at
        host time ``now`` (s) when all of them hold still; CalibrationRefused naming the
        ones that move or send nothing otherwise."""
        return self._require_still(float(now), nodes, "held pose")

    def capture(
        self,
        now: float,
        *,
        q_earth_person: ArrayLike | None = None,
        heading_method: str = "auto",
        node_ids: Mapping[str, str] | None = None,
        created: str | None = None,
    ) -> NetworkCalibration:
        """Capture the reference pose of every node in ``segment_of`` at host time ``now``.

        ``heading_method``: ``"aligned_node"`` / ``"previous"`` use ``q_earth_person``
        (required; eq. 29, yaw only, NWU); ``"forward_pose"`` keeps it pending (the
        identity unless ``q_earth_person`` is given) until :meth:`capture_forward_pose`;
        ``"north"`` uses the identity; ``"auto"`` is ``"aligned_node"`` when
        ``q_earth_person`` is given, else ``"forward_pose"``. Raises CalibrationRefused
        when a node moves, has not been held long enough, is missing or stale.
        """
        if heading_method not in HEADING_METHODS:
            raise ValueError(
                f"heading_method must be one of {HEADING_METHODS}, got {heading_method!r}"
            )
        if heading_method == "auto":
            heading_method = "aligned_node" if q_earth_person is not None else "forward_pose"
        if heading_method in ("aligned_node", "previous") and q_earth_person is None:
            raise ValueError(f"heading_method {heading_method!r} needs q_earth_person")
        if heading_method == "north":
            q_ep = quat.IDENTITY.copy()
        else:
            q_ep = quat.IDENTITY.copy() if q_earth_person is None else yaw_only(q_earth_person)
        method = (
            "tpose+heading_pending"
            if heading_method == "forward_pose"
            else f"tpose+{heading_method}"
        )
        nodes = list(self.segment_of)
        averaged = self._require_still(float(now), nodes, "T-pose capture")
        reference = {n: self.reference_orientation(self.segment_of[n]) for n in nodes}
        return NetworkCalibration(
            q_earth_person=q_ep,
            mountings=mountings_from_reference(q_ep, averaged, reference),
            segment_of=dict(self.segment_of),
            node_ids=dict(node_ids or {}),
            created=created or utc_now_iso(),
            method=method,
            reference_q_earth_sensor=averaged,
            reference_q_person_segment=reference,
        )

    def capture_forward_pose(
        self,
        now: float,
        calibration: NetworkCalibration,
        *,
        min_lean_deg: float = 15.0,
        max_axis_tilt_deg: float = 30.0,
        created: str | None = None,
    ) -> NetworkCalibration:
        """Fix the heading of ``calibration`` from a held forward lean (trunk nodes only).

        Returns ``calibration`` with the heading of :func:`heading_from_forward_pose` and
        its mountings recomputed from its T-pose (method ``tpose+forward_pose``). Raises
        CalibrationRefused when no trunk node is calibrated, one moves, or the lean is too
        small or not a forward bend.
        """
        trunk = [
            n
            for n, s in calibration.segment_of.items()
            if s in TRUNK_SEGMENTS and n in calibration.reference_q_earth_sensor
        ]
        if not trunk:
            raise CalibrationRefused(
                "forward-pose heading needs a calibrated node on the pelvis, lower_chest or head"
            )
        unknown = [n for n in trunk if n not in self._history]
        if unknown:
            raise CalibrationRefused(
                f"forward-pose heading: nodes {unknown} are not followed by this capture",
                missing_nodes=unknown,
            )
        averaged = self._require_still(float(now), trunk, "forward-pose heading")
        q_ep = heading_from_forward_pose(
            {n: calibration.reference_q_earth_sensor[n] for n in trunk},
            averaged,
            segment_of=calibration.segment_of,
            min_lean_deg=min_lean_deg,
            max_axis_tilt_deg=max_axis_tilt_deg,
        )
        return calibration.rebase_heading(q_ep, method="tpose+forward_pose", created=created)

    def capture_heading_reset(
        self, now: float, calibration: NetworkCalibration, *, created: str | None = None
    ) -> NetworkCalibration:
        """The heading reset of a session, once the subject holds still facing the new
        forward: every calibrated node this capture follows must be still over the window
        (as for the T-pose: a reset taken while the subject turns would take whatever
        yaw the trunk had at that instant); the person frame then turns to the yaw of the
        trunk's averaged orientation (:func:`reset_heading`), mountings kept. Raises
        CalibrationRefused naming the nodes that move or send nothing.
        """
        nodes = [n for n in calibration.mountings if n in self._history]
        if not nodes:
            raise CalibrationRefused("heading reset: no calibrated node is followed")
        averaged = self._require_still(float(now), nodes, "heading reset")
        return reset_heading(calibration, q_earth_sensor=averaged, created=created)


def _rate_from_quaternions(
    times: np.ndarray, quats: np.ndarray, window_start: float, baseline_s: float
) -> float | None:
    """Peak rate (rad/s) over the window from orientation changes across ``baseline_s``."""
    rates = []
    for i in np.nonzero(times >= window_start)[0]:
        j = int(np.searchsorted(times, times[i] - baseline_s, side="right")) - 1
        if j < 0 or times[i] - times[j] < 0.5 * baseline_s:
            continue
        rates.append(float(quat.angle_between(quats[j], quats[i])) / (times[i] - times[j]))
    return max(rates) if rates else None


def heading_from_aligned_node(q_earth_sensor: ArrayLike) -> np.ndarray:
    """eq. 29: yaw-only ``q_earth_person`` (4,) of a node held aligned with the person
    (sensor x forward, y left, z up): ``normalise([q_w, 0, 0, q_z])`` of its (4,) NWU
    quaternion (the twist about the vertical; a small tilt of the node does not matter)."""
    return yaw_only(q_earth_sensor)


def heading_from_forward_pose(
    q_earth_sensor_tpose: Mapping[str, ArrayLike],
    q_earth_sensor_forward: Mapping[str, ArrayLike],
    *,
    segment_of: Mapping[str, str],
    min_lean_deg: float = 15.0,
    max_axis_tilt_deg: float = 30.0,
) -> np.ndarray:
    """Yaw-only ``q_earth_person`` (4,) from a forward lean of the trunk, any mounting.

    Per trunk node (segment pelvis, lower_chest or head), its earth-frame rotation from
    the T-pose to the held lean, ``R = q_forward * conj(q_tpose)``, equals
    ``q_earth_person * R_y(lean) * conj(q_earth_person)``: a rotation by the lean about
    the person's left axis ``q_earth_person * y``. The horizontal parts of the nodes'
    rotation vectors are summed (weighting each by its lean) and the heading is
    ``atan2(-r_x, r_y)``. Raises CalibrationRefused without a trunk node, when the lean is
    below ``min_lean_deg``, or when the axis is tilted more than ``max_axis_tilt_deg``
    from horizontal (a twist rather than a bend).
    """
    nodes = [
        n
        for n in q_earth_sensor_tpose
        if n in q_earth_sensor_forward and segment_of.get(n) in TRUNK_SEGMENTS
    ]
    if not nodes:
        raise CalibrationRefused(
            "forward-pose heading needs a node on the pelvis, lower_chest or head in both poses"
        )
    total = np.zeros(3)
    for node in nodes:
        q_t = quat.normalize(quat.as_quaternion(q_earth_sensor_tpose[node], name=node))
        q_f = quat.normalize(quat.as_quaternion(q_earth_sensor_forward[node], name=node))
        rotvec = quat.to_rotation_vector(quat.multiply(q_f, quat.conjugate(q_t)))
        lean = float(np.linalg.norm(rotvec))
        if np.degrees(lean) < min_lean_deg:
            raise CalibrationRefused(
                f"forward pose: {node} turned only {np.degrees(lean):.0f} deg;"
                f" bend forward by at least {min_lean_deg:.0f} deg"
            )
        tilt = np.degrees(np.arcsin(min(1.0, abs(rotvec[2]) / lean)))
        if tilt > max_axis_tilt_deg:
            raise CalibrationRefused(
                f"forward pose: {node} turned about an axis {tilt:.0f} deg from horizontal;"
                " bend straight forward without twisting"
            )
        total += rotvec
    heading = np.arctan2(-total[0], total[1])
    return quat.yaw_quaternion(heading)


def reset_heading(
    calibration: NetworkCalibration,
    *,
    q_earth_sensor: Mapping[str, ArrayLike] | None = None,
    q_earth_person: ArrayLike | None = None,
    segment: str | None = None,
    created: str | None = None,
) -> NetworkCalibration:
    """Heading reset during a session; the mountings are kept.

    Either ``q_earth_person`` (4,) (e.g. :func:`heading_from_aligned_node`), or
    ``q_earth_sensor`` (node -> (4,)) while the subject faces the new forward direction:
    the person frame turns by the current yaw of ``segment`` (default the first
    calibrated of pelvis, lower_chest, head), which then reads zero yaw. To correct a
    heading that was wrong at the T-pose itself use
    :meth:`NetworkCalibration.rebase_heading` instead.
    """
    if (q_earth_sensor is None) == (q_earth_person is None):
        raise ValueError("give exactly one of q_earth_sensor and q_earth_person")
    if q_earth_person is not None:
        q_ep = yaw_only(q_earth_person)
    else:
        assert q_earth_sensor is not None
        q_person = calibration.segment_orientations(q_earth_sensor)
        if segment is None:
            candidates = [s for s in TRUNK_SEGMENTS if s in q_person] or list(q_person)
            if not candidates:
                raise CalibrationRefused("heading reset: no calibrated node among the samples")
            segment = candidates[0]
        if segment not in q_person:
            raise CalibrationRefused(f"heading reset: no calibrated node on {segment!r}")
        q_seg = quat.as_quaternion(q_person[segment])
        if q_seg.shape != (4,):
            raise ValueError("heading reset takes one (4,) quaternion per node")
        q_ep = quat.multiply(calibration.q_earth_person, quat.yaw_quaternion(quat.yaw_of(q_seg)))
        q_ep = yaw_only(q_ep)
    method = calibration.method
    if not method.endswith("+heading_reset"):
        method = f"{method}+heading_reset"
    return replace(
        calibration, q_earth_person=q_ep, method=method, created=created or utc_now_iso()
    )
