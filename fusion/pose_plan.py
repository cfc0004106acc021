"""A body's tree flattened once, and the pose of one instant solved in plain floats.

:func:`fusion.pose.solve_pose` runs for every published pose (up to 100 times a second)
and the recorder derives joint angles after every sample. On a handful of segments a
numpy call costs more than the arithmetic it does (about a microsecond each), so this
module keeps, per :class:`~fusion.body.BodyModel`, the segments in topological order with
parent indices, offsets and joint-angle readers (:class:`PosePlan`, built once and cached
by :func:`plan_of`), and evaluates the same formulas as :mod:`fusion.quaternion`,
:mod:`fusion.pose` and :mod:`fusion.joint_angles` on Python floats, operation for
operation, so that the results agree with the vectorised functions to rounding
(tests/test_body_pose_plan.py checks 1e-12).

Frames and units as in :mod:`fusion.pose`: quaternions ``(w, x, y, z)`` tuples, person
frame; positions metres, person frame; angles degrees.
"""

from __future__ import annotations

import math
import threading
import weakref
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from ahrs_mocap.fusion.body import BodyModel
from ahrs_mocap.fusion.joint_angles import JointReader, joint_reader

Quaternion = tuple[float, float, float, float]
Vector = tuple[float, float, float]

IDENTITY: Quaternion = (1.0, 0.0, 0.0, 0.0)


# --- scalar quaternion algebra (the formulas of fusion.quaternion, in the same order) ----


def multiply(p: Sequence[float], q: Sequence[float]) -> Quaternion:
    """Hamilton product ``p * q`` of two quaternions (4 floats each)."""
    pw, px, py, pz = p
    qw, qx, qy, qz = q
    return (
        pw * qw - px * qx - py * qy - pz * qz,
        pw * qx + px * qw + py * qz - pz * qy,
        pw * qy - px * qz + py * qw + pz * qx,
        pw * qz + px * qy - py * qx + pz * qw,
    )


def conjugate_multiply(p: Sequence[float], q: Sequence[float]) -> Quaternion:
    """``conj(p) * q`` (eq. 34 corrected: the child relative to its parent)."""
    pw, px, py, pz = p
    px, py, pz = -px, -py, -pz
    qw, qx, qy, qz = q
    return (
        pw * qw - px * qx - py * qy - pz * qz,
        pw * qx + px * qw + py * qz - pz * qy,
        pw * qy - px * qz + py * qw + pz * qx,
        pw * qz + px * qy - py * qx + pz * qw,
    )


def normalize(q: Sequence[float]) -> Quaternion:
    """``q / |q|``; ValueError for a zero or non-finite quaternion."""
    w, x, y, z = q
    n = math.sqrt(w * w + x * x + y * y + z * z)
    if not math.isfinite(n) or n == 0.0:
        raise ValueError("cannot normalise a zero or non-finite quaternion")
    return (w / n, x / n, y / n, z / n)


def rotate(q: Sequence[float], v: Sequence[float]) -> Vector:
    """``q * [0, v] * conj(q)``: ``v + 2 w (u x v) + 2 u x (u x v)`` with ``u = q[1:]``."""
    w, ux, uy, uz = q
    vx, vy, vz = v
    tx = 2.0 * (uy * vz - uz * vy)
    ty = 2.0 * (uz * vx - ux * vz)
    tz = 2.0 * (ux * vy - uy * vx)
    return (
        vx + w * tx + (uy * tz - uz * ty),
        vy + w * ty + (uz * tx - ux * tz),
        vz + w * tz + (ux * ty - uy * tx),
    )


@dataclass(frozen=True, eq=False)
class SolvedPose:
    """One instant in plain floats, segments in :attr:`PosePlan.names` order."""

    q_person: list[Quaternion]
    q_local: list[Quaternion]
    positions: list[Vector]  # m, proximal joints, person frame
    joints: dict[str, float]  # degrees, named as in docs/design.md "Conventions"


class PosePlan:
    """The segments of ``body`` in topological order (root first), with their parent
    indices (-1 for the root), offsets (m) and joint readers; build through
    :func:`plan_of` (cached per body)."""

    def __init__(self, body: BodyModel) -> None:
        self.body = weakref.proxy(body)
        self.names: tuple[str, ...] = tuple(body.segments)
        self.index: dict[str, int] = {name: i for i, name in enumerate(self.names)}
        self.parents: tuple[int, ...] = tuple(
            -1 if seg.parent is None else self.index[seg.parent] for seg in body.segments.values()
        )
        self.offsets: tuple[Vector, ...] = tuple(
            tuple(float(v) for v in seg.offset_m)  # type: ignore[misc]
            for seg in body.segments.values()
        )
        self.readers: tuple[JointReader | None, ...] = tuple(
            joint_reader(seg) for seg in body.segments.values()
        )
        #: Joint-angle names in the order :func:`fusion.joint_angles.joint_angles` reports
        self.joint_names: tuple[str, ...] = tuple(
            name for r in self.readers if r is not None for _, name, _ in r.outputs
        )
        #: Segments whose angles depend on each segment's orientation: itself and its
        #: children (used by :class:`JointAngleTracker`)
        children: list[list[int]] = [[] for _ in self.names]
        for i, parent in enumerate(self.parents):
            if parent >= 0:
                children[parent].append(i)
        self.children: tuple[tuple[int, ...], ...] = tuple(tuple(c) for c in children)

    def complete(self, q_person_segment: Mapping[str, Sequence[float]]) -> list[Quaternion]:
        """Person-frame orientation of every segment (plan order), not normalised:
        missing segments take their parent's (the root: the identity); names that are
        not segments are ignored."""
        out: list[Quaternion] = []
        get = q_person_segment.get
        for name, parent in zip(self.names, self.parents, strict=True):
            q = get(name)
            if q is None:
                out.append(IDENTITY if parent < 0 else out[parent])
            else:
                out.append(q)  # type: ignore[arg-type]
        return out

    def local(self, q_person: Sequence[Quaternion]) -> list[Quaternion]:
        """``q_local = conj(q_person_parent) * q_person`` (the root's: its own)."""
        return [
            q if parent < 0 else conjugate_multiply(q_person[parent], q)
            for q, parent in zip(q_person, self.parents, strict=True)
        ]

    def positions(
        self, q_person: Sequence[Quaternion], *, root_position: Vector | None = None
    ) -> list[Vector]:
        """Proximal joint positions (m): parent's plus ``rotate(q_parent, offset)``."""
        out: list[Vector] = []
        for i, parent in enumerate(self.parents):
            if parent < 0:
                out.append(self.offsets[i] if root_position is None else root_position)
            else:
                px, py, pz = out[parent]
                dx, dy, dz = rotate(q_person[parent], self.offsets[i])
                out.append((px + dx, py + dy, pz + dz))
        return out

    def joint_angles(self, q_local: Sequence[Quaternion]) -> dict[str, float]:
        """Joint angles (degrees) of every segment with a joint definition."""
        out: dict[str, float] = {}
        for reader, q in zip(self.readers, q_local, strict=True):
            if reader is not None:
                reader.read(q, out)
        return out

    def solve(
        self,
        q_person_segment: Mapping[str, Sequence[float]],
        *,
        root_position: Vector | None = None,
    ) -> SolvedPose:
        """The whole pose of one instant (see :func:`fusion.pose.solve_pose`):
        ``q_person_segment`` {segment: 4 floats}; unknown names are ignored."""
        q_person = [normalize(q) for q in self.complete(q_person_segment)]
        q_local = self.local(q_person)
        return SolvedPose(
            q_person=q_person,
            q_local=q_local,
            positions=self.positions(q_person, root_position=root_position),
            joints=self.joint_angles(q_local),
        )


_PLANS: weakref.WeakKeyDictionary[BodyModel, PosePlan] = weakref.WeakKeyDictionary()
_PLANS_LOCK = threading.Lock()


def plan_of(body: BodyModel) -> PosePlan:
    """The (cached) :class:`PosePlan` of ``body``; bodies are immutable."""
    plan = _PLANS.get(body)
    if plan is None:
        with _PLANS_LOCK:
            plan = _PLANS.get(body)
            if plan is None:
                plan = _PLANS[body] = PosePlan(body)
    return plan


def as_floats(q: object, *, name: str) -> Quaternion:
    """One quaternion as 4 floats; ValueError unless its shape is (4,)."""
    if isinstance(q, np.ndarray):
        if q.shape != (4,):
            raise ValueError(f"{name} must have shape (4,), got {q.shape}")
        return tuple(q.tolist())  # type: ignore[return-value]
    if isinstance(q, (tuple, list)) and len(q) == 4:
        try:
            return (float(q[0]), float(q[1]), float(q[2]), float(q[3]))
        except (TypeError, ValueError):
            pass
    arr = np.asarray(q, dtype=np.float64)
    if arr.shape != (4,):
        raise ValueError(f"{name} must have shape (4,), got {arr.shape}")
    return tuple(arr.tolist())  # type: ignore[return-value]


def three_floats(v: object) -> Vector:
    """One vector as 3 floats (an array's ``tolist``: a tenth of the time of indexing it
    element by element); ValueError unless there are 3."""
    x, y, z = v.tolist() if isinstance(v, np.ndarray) else v  # type: ignore[attr-defined,misc]
    return float(x), float(y), float(z)


class JointAngleTracker:
    """Joint angles after each of a stream of updates, recomputing only what changed.

    ``update(q_person_segment)`` takes the {segment: q_person (4,)} of every calibrated
    segment after a sample (a new mapping each sample; unchanged segments keep the same
    array object, a changed one gets a new object) and returns the joint angles (degrees)
    of the whole body, as :func:`fusion.joint_angles.joint_angles` of the completed pose
    (:func:`fusion.pose.complete_orientations`, :func:`fusion.pose.local_rotations`)
    would. Only the joints of segments whose own or parent's orientation changed are
    recomputed: one or two per sample, whatever the size of the body.
    """

    def __init__(self, body: BodyModel) -> None:
        self.plan = plan_of(body)
        n = len(self.plan.names)
        self._source: list[object] = [None] * n  # the object each orientation came from
        self._q_person: list[Quaternion] = [IDENTITY] * n
        self._joints: dict[str, float] | None = None

    def reset(self) -> None:
        """Forget the previous update (the next one recomputes every joint)."""
        self._joints = None

    def update(self, q_person_segment: Mapping[str, object]) -> dict[str, float]:
        """Joint angles (degrees) after this update; a new dict each call."""
        plan = self.plan
        parents = plan.parents
        source, q_person = self._source, self._q_person
        full = self._joints is None
        get = q_person_segment.get
        dirty = [False] * len(parents)
        for i, name in enumerate(plan.names):
            parent = parents[i]
            given = get(name)
            # a missing segment takes its parent's orientation (the root: the identity)
            new = given if given is not None else (IDENTITY if parent < 0 else source[parent])
            if full or new is not source[i]:
                source[i] = new
                if given is not None:
                    q = normalize(as_floats(given, name=f"q_person_segment[{name!r}]"))
                else:
                    q = IDENTITY if parent < 0 else q_person[parent]
                q_person[i] = q
                dirty[i] = True
        joints = {} if full else self._joints
        assert joints is not None
        for i, reader in enumerate(plan.readers):
            parent = parents[i]
            if reader is None or not (dirty[i] or (parent >= 0 and dirty[parent])):
                continue
            q = q_person[i]
            reader.read(q if parent < 0 else conjugate_multiply(q_person[parent], q), joints)
        self._joints = joints
        return dict(joints)
