"""Background magnetometer calibration: fits made from the samples of normal use.

A :class:`BackgroundMagCalibrator` per node keeps a bank of raw field samples (sensor
frame, uT), each with the direction of gravity when the node was quiet (from the
accelerometer; NaN while it moves), adds a sample only when the field moved by
``min_spacing_ut`` or the gyroscope turned by ``min_spacing_deg`` since the last one
kept (so long still periods do not crowd the bank)
and drops the oldest when full (so a changed environment is followed). Every
``fit_every`` new samples it tries, in order:

1. the full soft- and hard-iron fit of :func:`fusion.magcal.fit_magnetometer` (the
   paper's Gauss-Newton with its refusals) when the directions cover at least
   ``min_full_coverage_percent`` of the sphere;
2. the gyroscope-aided fit of :func:`fusion.gyro_magcal.fit_gyro_aided` (soft and hard
   iron from the rotations the gyroscope measured between samples and the constant dip;
   no coverage of the sphere needed, rotations about two or more axes are);
3. when a :class:`SharedField` of the same body knows the field strength ``B`` and
   its vertical component ``V`` (in raw units, from a node with a good full fit), a
   hard-iron-only fit (``K = I``): ``h`` minimising
   ``sum (|u_i - h| - B)^2 + sum ((u_j - h) . up_j - V)^2``. The vertical term makes
   ``h`` observable from a node that only turns about the vertical (trunk, thigh).

The candidate scoring best on the bank is the one considered for adoption.

A candidate is adopted only when it is clearly better than the calibration in force
(:func:`adoption_verdict`): both are scored on the same bank by :func:`calibration_quality`
(RMS spread of the calibrated norms and of the calibrated field's angle to gravity), and
the candidate must score below ``improvement_ratio`` times the one in force, below
``max_score_percent``, and not cover clearly fewer directions than the one in force,
unless that one no longer fits the data at all. So a bad fit never replaces a good one.
A soft- and hard-iron fit may replace a background hard-iron-only fit when it scores no
worse (``upgrade_ratio``): the hard-iron fit is the stopgap of a node without rotations
enough for the richer model.

Frames and units: raw magnetometer ``u`` uT, accelerometer m/s^2 and gyroscope rad/s, all
in the sensor frame; times s; RMS figures in percent of the mean calibrated norm (the
angle term in percent of a radian, 1 % = 0.57 deg).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ahrs_mocap.fusion import pose_plan as fq  # the same formulas on plain floats
from ahrs_mocap.fusion import quaternion as quat
from ahrs_mocap.fusion.gyro_magcal import GyroFitSettings, GyroIntegrator, fit_gyro_aided
from ahrs_mocap.fusion.magcal import (
    MagCalibration,
    MagCalibrationError,
    fit_magnetometer,
)
from ahrs_mocap.fusion.sphere_coverage import coverage_of_directions

FloatArray = NDArray[np.float64]
FitKind = Literal["full", "gyro", "hard_iron"]
STANDARD_GRAVITY = 9.80665


@dataclass(frozen=True, slots=True)
class BackgroundSettings:
    """Tuning of :class:`BackgroundMagCalibrator` (uT, percent, samples, rad/s)."""

    min_spacing_ut: float = 1.5
    #: ... or the gyroscope turned by this much since the last sample kept
    min_spacing_deg: float = 1.0
    max_samples: int = 3000
    fit_every: int = 100
    min_samples: int = 200
    min_full_coverage_percent: float = 35.0
    max_score_percent: float = 4.0
    improvement_ratio: float = 0.7
    #: ... or this times, for a soft- and hard-iron fit replacing a hard-iron-only one
    #: (the richer model, and the gyroscope's or the coverage's evidence, at no loss)
    upgrade_ratio: float = 1.0
    #: a candidate may cover this many points fewer than the calibration in force
    coverage_slack_percent: float = 10.0
    #: quiet: |acc| within this share of g and |gyr| below quiet_gyro_rad_s
    quiet_acc_fraction: float = 0.02
    quiet_gyro_rad_s: float = 0.15
    min_vertical_samples: int = 50
    #: smallest eigenvalue of the hard-iron fit's J^T J / rows: every axis of h observed
    min_hard_iron_observability: float = 0.02
    gyro: GyroFitSettings = field(default_factory=GyroFitSettings)


@dataclass(frozen=True, slots=True)
class Quality:
    """Score of a calibration on a bank: ``norm_rms_percent`` RMS of ``|m| / mean|m| - 1``;
    ``dip_rms_percent`` RMS spread of the angle between ``m`` and gravity (percent of a
    rad; NaN without quiet samples); ``score_percent`` their root sum of squares;
    ``coverage_percent`` share of the 100 sphere regions hit by the calibrated
    directions."""

    norm_rms_percent: float
    dip_rms_percent: float
    score_percent: float
    coverage_percent: float


@dataclass(frozen=True, slots=True)
class Adoption:
    """A background fit put in force at ``time_s`` (the sample time that triggered it).

    ``kind``: ``"full"`` (soft and hard iron, coverage), ``"gyro"`` (soft and hard iron,
    gyroscope-aided) or ``"hard_iron"``; ``quality``: its score
    on the bank; ``replaced``: the score of the calibration it replaced on the same bank
    (None when there was none); ``reason``: one line for the log."""

    time_s: float
    calibration: MagCalibration
    kind: FitKind
    quality: Quality
    replaced: Quality | None
    reason: str

    def summary(self) -> str:
        """``auto (RMS 0.8 %, 74 % of directions)`` for the node table."""
        extra = ", hard iron only" if self.kind == "hard_iron" else ""
        return (f"auto (RMS {self.quality.norm_rms_percent:.1f} %, "
                f"{self.quality.coverage_percent:.0f} % of directions{extra})")

    def to_dict(self) -> dict[str, object]:
        """JSON for a take's log (``calibration`` as in docs/design.md "Calibration files")."""
        return {
            "time_s": self.time_s, "kind": self.kind, "reason": self.reason,
            "rms_percent": self.quality.norm_rms_percent,
            "dip_rms_percent": _finite_or_none(self.quality.dip_rms_percent),
            "coverage_percent": self.quality.coverage_percent,
            "calibration": self.calibration.to_dict(),
        }


def _finite_or_none(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


@dataclass(slots=True)
class SharedField:
    """Field strength ``B`` and vertical component ``V`` (raw uT, ``V = m . up``, negative
    where the field dips down) shared by the nodes of one body, from the best full fit so
    far (lowest score)."""

    strength_ut: float | None = None
    vertical_ut: float | None = None
    score_percent: float = math.inf
    source: str | None = None

    def offer(self, *, strength_ut: float, vertical_ut: float, score_percent: float,
              source: str) -> None:
        if score_percent < self.score_percent:
            self.strength_ut, self.vertical_ut = strength_ut, vertical_ut
            self.score_percent, self.source = score_percent, source

    @property
    def known(self) -> bool:
        return self.strength_ut is not None and self.vertical_ut is not None


def quiet_up(acc: ArrayLike, gyr: ArrayLike | None, settings: BackgroundSettings) -> FloatArray:
    """Unit up direction (3,) in the sensor frame from ``acc`` when quiet, else NaN (3,).
    On floats: it runs for every sample kept, of every node."""
    ax, ay, az = fq.three_floats(acc)
    norm = math.sqrt(ax * ax + ay * ay + az * az)
    moving = abs(norm - STANDARD_GRAVITY) > settings.quiet_acc_fraction * STANDARD_GRAVITY
    if gyr is not None:
        gx, gy, gz = fq.three_floats(gyr)
        if math.sqrt(gx * gx + gy * gy + gz * gz) > settings.quiet_gyro_rad_s:
            moving = True
    if moving or norm == 0.0:
        return np.full(3, np.nan)
    # a node at rest reads +g along its up axis (specific force)
    return np.array((ax / norm, ay / norm, az / norm))


def calibration_quality(calibration: MagCalibration | None, raw: ArrayLike,
                        up: ArrayLike) -> Quality:
    """Score of ``calibration`` (None: the raw field) on raw samples ``(N, 3)`` uT with
    their quiet up directions ``(N, 3)`` (NaN rows: not quiet)."""
    u = np.asarray(raw, dtype=np.float64)
    m = u if calibration is None else calibration.apply(u)
    norms = np.linalg.norm(m, axis=1)
    mean = float(np.mean(norms))
    norm_rms = 100.0 * float(np.sqrt(np.mean((norms / mean - 1.0) ** 2)))
    up_a = np.asarray(up, dtype=np.float64)
    quiet = np.all(np.isfinite(up_a), axis=1)
    if np.count_nonzero(quiet) >= 10:
        # angle between field and up: its spread is the heading-relevant error
        cos_angle = np.clip(np.sum(m[quiet] * up_a[quiet], axis=1) / norms[quiet], -1.0, 1.0)
        angle = np.arccos(cos_angle)
        dip_rms = 100.0 * float(np.std(angle))
    else:
        dip_rms = math.nan
    score = math.hypot(norm_rms, 0.0 if math.isnan(dip_rms) else dip_rms)
    return Quality(norm_rms_percent=norm_rms, dip_rms_percent=dip_rms, score_percent=score,
                   coverage_percent=coverage_of_directions(m))


def fit_hard_iron(raw: ArrayLike, up: ArrayLike, *, strength_ut: float, vertical_ut: float,
                  min_observability: float = 0.02, iterations: int = 20,
                  created: str | None = None) -> MagCalibration:
    """Hard-iron-only calibration ``m = u - h`` (``K = I``) with known ``B`` and ``V``.

    Residuals: ``|u_i - h| - B`` for every sample and ``(u_j - h) . up_j - V`` for the
    quiet ones (``up`` rows not NaN). Start: the linear least squares of
    ``2 u_i . h - c = |u_i|^2 - B^2`` (``c = |h|^2 - B^2``) with ``up_j . h = u_j . up_j - V``;
    then Gauss-Newton. Raises MagCalibrationError when an axis of ``h`` is not observed
    (smallest eigenvalue of ``J^T J / rows`` below ``min_observability``) or the
    fit leaves an RMS above 15 % of ``B``."""
    u = np.asarray(raw, dtype=np.float64)
    up_a = np.asarray(up, dtype=np.float64)
    quiet = np.all(np.isfinite(up_a), axis=1)
    uq, upq = u[quiet], up_a[quiet]
    b = float(strength_ut)
    v = float(vertical_ut)
    rows_a = np.hstack([2.0 * u, -np.ones((len(u), 1))])
    rhs_a = np.sum(u * u, axis=1) - b * b
    rows_v = np.hstack([upq, np.zeros((len(uq), 1))]) * b  # same scale as the norm rows
    rhs_v = (np.sum(uq * upq, axis=1) - v) * b
    solution, *_ = np.linalg.lstsq(np.vstack([rows_a, rows_v]), np.concatenate([rhs_a, rhs_v]),
                                   rcond=None)
    h = solution[:3]
    for _ in range(iterations):
        d = u - h
        n = np.linalg.norm(d, axis=1)
        # d/dh |u - h| = -(u - h) / |u - h|;  d/dh (u - h) . up = -up
        jac = np.vstack([-d / n[:, None], -upq])
        res = np.concatenate([n - b, np.sum((uq - h) * upq, axis=1) - v])
        step, *_ = np.linalg.lstsq(jac, -res, rcond=None)
        h = h + step
        if float(np.linalg.norm(step)) < 1e-6 * b:
            break
    d = u - h
    n = np.linalg.norm(d, axis=1)
    jac = np.vstack([-d / n[:, None], -upq])
    observability = float(np.linalg.eigvalsh(jac.T @ jac / len(jac)).min())
    if observability < min_observability:
        raise MagCalibrationError(
            f"the samples do not determine every axis of the hard iron (observability "
            f"{observability:.3f} < {min_observability})")
    rms = 100.0 * float(np.sqrt(np.mean((n - b) ** 2))) / b
    if rms > 15.0:
        raise MagCalibrationError(f"the hard-iron fit leaves RMS {rms:.1f} % of B")
    kwargs = {} if created is None else {"created": created}
    return MagCalibration(
        soft_iron=np.eye(3), hard_iron=h.copy(), offset_b=h.copy(), field_strength=b,
        rms_error_percent=rms, coverage_percent=coverage_of_directions(d), iterations=0,
        samples=len(u), start="hard_iron", **kwargs)


def adoption_verdict(candidate: Quality, current: Quality | None, *,
                     settings: BackgroundSettings, upgrade: bool = False) -> str | None:
    """Why ``candidate`` is adopted over ``current`` (both scored on one bank), or None.
    ``upgrade``: the candidate fits soft and hard iron and ``current`` is a background
    hard-iron-only fit (``upgrade_ratio`` instead of ``improvement_ratio``)."""
    if candidate.score_percent > settings.max_score_percent:
        return None
    if current is None:
        return f"first fit (score {candidate.score_percent:.1f} %)"
    ratio = settings.upgrade_ratio if upgrade else settings.improvement_ratio
    if candidate.score_percent >= ratio * current.score_percent:
        return None
    current_broken = current.score_percent > 2.0 * settings.max_score_percent
    fewer = candidate.coverage_percent < current.coverage_percent - settings.coverage_slack_percent
    if fewer and not current_broken:
        return None
    return (f"score {candidate.score_percent:.1f} % vs {current.score_percent:.1f} % of the "
            "calibration in force on the same samples")


@dataclass(frozen=True, slots=True)
class BankFit:
    """What one fit of a bank needs, nothing of the calibrator itself (so it can be
    evaluated in another process): the bank's raw field ``raw`` (N, 3) uT, quiet up
    ``up`` (N, 3) (NaN rows: moving), times ``t`` (N,) s, gyroscope orientations
    ``q_gyro`` (N, 4) (NaN: no gyroscope), the filter's up ``up_filter`` (N, 3), the
    calibration ``in_force`` (None: the raw field), the shared field strength and
    vertical component in raw units (None: unknown) and the settings."""

    raw: FloatArray
    up: FloatArray
    t: FloatArray
    q_gyro: FloatArray
    up_filter: FloatArray
    in_force: MagCalibration | None
    shared_strength_ut: float | None
    shared_vertical_ut: float | None
    settings: BackgroundSettings


@dataclass(frozen=True, slots=True)
class BankEvaluation:
    """What :func:`evaluate_bank` found: ``current`` the score of the calibration in
    force (or of the raw field) on the bank; ``candidate`` the best scoring fit the bank
    allows (None: none could be made), its ``kind`` and ``quality`` on the bank;
    ``cpu_s`` the thread CPU time the evaluation took, s."""

    current: Quality
    candidate: MagCalibration | None
    kind: FitKind
    quality: Quality | None
    cpu_s: float


def evaluate_bank(bank: BankFit) -> BankEvaluation:
    """Score the calibration in force on the bank and make the fits the bank allows
    (module docstring, 1. to 3.); the best scoring one is the candidate. A pure function
    of ``bank``: the calibrator decides on the adoption."""
    started = time.thread_time()
    raw, up, settings = bank.raw, bank.up, bank.settings
    current = calibration_quality(bank.in_force, raw, up)
    fits: list[tuple[MagCalibration, FitKind]] = []
    try:
        fits.append((fit_magnetometer(
            raw, min_coverage_percent=settings.min_full_coverage_percent), "full"))
    except MagCalibrationError:
        pass
    if np.all(np.isfinite(bank.q_gyro)):
        try:
            fits.append((fit_gyro_aided(raw, bank.up_filter, bank.t, bank.q_gyro,
                                        settings=settings.gyro), "gyro"))
        except MagCalibrationError:
            pass
    quiet = int(np.count_nonzero(np.all(np.isfinite(up), axis=1)))
    if (not fits and bank.shared_strength_ut is not None
            and bank.shared_vertical_ut is not None
            and quiet >= settings.min_vertical_samples):
        try:
            fits.append((fit_hard_iron(
                raw, up, strength_ut=bank.shared_strength_ut,
                vertical_ut=bank.shared_vertical_ut,
                min_observability=settings.min_hard_iron_observability), "hard_iron"))
        except MagCalibrationError:
            pass
    candidate: MagCalibration | None = None
    kind: FitKind = "full"
    quality: Quality | None = None
    for fit, fit_kind in fits:  # the first of the best scoring
        scored = calibration_quality(fit, raw, up)
        if quality is None or scored.score_percent < quality.score_percent:
            candidate, kind, quality = fit, fit_kind, scored
    return BankEvaluation(current=current, candidate=candidate, kind=kind, quality=quality,
                          cpu_s=time.thread_time() - started)


@dataclass(slots=True)
class BackgroundMagCalibrator:
    """Collects one node's field samples and adopts background fits (module docstring).

    ``in_force``: the calibration in force (a wizard's, a stored one or None); it is
    only replaced by a clearly better fit. ``shared``: the body's :class:`SharedField`
    (None: no hard-iron-only fits). ``name`` labels the shared field's source."""

    name: str = "node"
    settings: BackgroundSettings = field(default_factory=BackgroundSettings)
    in_force: MagCalibration | None = None
    shared: SharedField | None = None
    in_force_is_auto: bool = False
    adoptions: list[Adoption] = field(default_factory=list)
    _raw: list[FloatArray] = field(default_factory=list)
    _up: list[FloatArray] = field(default_factory=list)
    _t: list[float] = field(default_factory=list)
    _q_gyro: list[FloatArray] = field(default_factory=list)
    _up_filter: list[FloatArray] = field(default_factory=list)
    _integrator: GyroIntegrator = field(default_factory=GyroIntegrator)
    _last: tuple[float, float, float] | None = None  # the raw field of the last kept sample
    _last_q: tuple[float, float, float, float] | None = None  # its q_gyro
    _since_fit: int = 0
    #: how a bank is evaluated: :func:`evaluate_bank` here, or the same function in
    #: another process (server.services.fit_process.FitProcess.evaluate)
    evaluate: Callable[[BankFit], BankEvaluation] = evaluate_bank
    #: CPU time the fits' evaluations took, wherever they ran, s (for a budget over
    #: nodes)
    fit_cpu_s: float = 0.0
    #: fits :meth:`feed` ran
    fits: int = 0

    @property
    def samples(self) -> int:
        return len(self._raw)

    def bank(self) -> tuple[FloatArray, FloatArray]:
        """The bank: raw field ``(N, 3)`` uT and quiet up ``(N, 3)`` (NaN rows: moving)."""
        if not self._raw:
            return np.empty((0, 3)), np.empty((0, 3))
        return np.array(self._raw), np.array(self._up)

    def feed(self, t: float, mag: ArrayLike, acc: ArrayLike | None,
             gyr: ArrayLike | None = None, *,
             q_earth_sensor: ArrayLike | None = None,
             fit_allowed: Callable[[], bool] | None = None) -> Adoption | None:
        """One raw sample (uT, m/s^2, rad/s, sensor frame) at ``t`` s; an Adoption when a
        background fit was put in force by it. ``q_earth_sensor`` (4,): the filter's
        orientation, whose tilt gives the up direction of every sample for the
        gyroscope-aided fit (None: only the quiet samples' up). ``fit_allowed``: asked
        when a fit is due; False puts it off to the next sample kept (a CPU budget over
        many nodes: :class:`server.services.fit_budget.FitBudget`)."""
        q_gyro = None if gyr is None else self._integrator.advance(float(t), gyr)
        u = np.asarray(mag, dtype=np.float64)
        if u.shape != (3,):
            return None
        ux, uy, uz = u.tolist()
        if not math.isfinite(ux + uy + uz):
            return None
        # the spacing test on floats (it runs for every sample; numpy's per-call cost on
        # 3- and 4-vectors is many times the arithmetic): kept when the gyroscope turned
        # by min_spacing_deg, angle = 2 acos(|p . q|), or the field moved min_spacing_ut
        last, last_q = self._last, self._last_q
        turned = False
        if q_gyro is not None and last_q is not None:
            dot = abs(last_q[0] * q_gyro[0] + last_q[1] * q_gyro[1]
                      + last_q[2] * q_gyro[2] + last_q[3] * q_gyro[3])
            turned = 2.0 * math.acos(min(dot, 1.0)) >= math.radians(
                self.settings.min_spacing_deg)
        if last is not None and not turned and math.sqrt(
                (ux - last[0]) ** 2 + (uy - last[1]) ** 2 + (uz - last[2]) ** 2) < \
                self.settings.min_spacing_ut:
            return None
        self._last = (ux, uy, uz)
        self._last_q = q_gyro
        up = np.full(3, np.nan) if acc is None else quiet_up(acc, gyr, self.settings)
        if q_earth_sensor is None:
            up_filter = up
        else:
            # the filter's up in the sensor frame, conj(q) * [0, e_z] * q (the formula of
            # quat.rotate_inverse, on floats: numpy's cross products cost 40 us here)
            w, x, y, z = fq.as_floats(q_earth_sensor, name="q_earth_sensor")
            up_filter = np.array(fq.rotate((w, -x, -y, -z), (0.0, 0.0, 1.0)))
        self._raw.append(u.copy())
        self._up.append(up)
        self._t.append(float(t))
        self._q_gyro.append(np.full(4, np.nan) if q_gyro is None else np.array(q_gyro))
        self._up_filter.append(up_filter)
        if len(self._raw) > self.settings.max_samples:
            del self._raw[0], self._up[0], self._t[0], self._q_gyro[0], self._up_filter[0]
        self._since_fit += 1
        if self._since_fit < self.settings.fit_every or len(self._raw) < self.settings.min_samples:
            return None
        if fit_allowed is not None and not fit_allowed():
            return None
        self._since_fit = 0
        self.fits += 1
        return self.try_fit(t)

    def try_fit(self, t: float) -> Adoption | None:
        """Fit the bank now (:attr:`evaluate`); adopt and return the fit when clearly
        better."""
        raw, up = self.bank()
        if len(raw) < self.settings.min_samples:
            return None
        shared = self.shared
        strength, vertical = ((shared.strength_ut, shared.vertical_ut)
                              if shared is not None and shared.known else (None, None))
        evaluation = self.evaluate(BankFit(
            raw=raw, up=up, t=np.array(self._t), q_gyro=np.array(self._q_gyro),
            up_filter=np.array(self._up_filter), in_force=self.in_force,
            shared_strength_ut=strength, shared_vertical_ut=vertical,
            settings=self.settings))
        self.fit_cpu_s += evaluation.cpu_s
        current = evaluation.current
        candidate, kind, quality = evaluation.candidate, evaluation.kind, evaluation.quality
        if candidate is None or quality is None:
            return None
        upgrade = (self.in_force_is_auto and kind != "hard_iron" and self.in_force is not None
                   and self.in_force.start == "hard_iron")
        reason = adoption_verdict(quality, current, settings=self.settings, upgrade=upgrade)
        if (kind != "hard_iron" and shared is not None
                and math.isfinite(quality.dip_rms_percent)
                and quality.score_percent <= self.settings.max_score_percent):
            self._offer_field(candidate, raw, up, quality)
        if reason is None:
            return None
        adoption = Adoption(time_s=float(t), calibration=candidate, kind=kind, quality=quality,
                            replaced=current if self.in_force is not None else None,
                            reason=reason)
        self.in_force = candidate
        self.in_force_is_auto = True
        self.adoptions.append(adoption)
        return adoption

    def _offer_field(self, calibration: MagCalibration, raw: FloatArray, up: FloatArray,
                     quality: Quality) -> None:
        # B and V in raw units about the fitted hard iron (soft iron near I)
        d = raw - calibration.hard_iron
        quiet = np.all(np.isfinite(up), axis=1)
        assert self.shared is not None
        self.shared.offer(
            strength_ut=float(np.mean(np.linalg.norm(d, axis=1))),
            vertical_ut=float(np.mean(np.sum(d[quiet] * up[quiet], axis=1))),
            score_percent=quality.score_percent, source=self.name)


def heading_change_rad(old: MagCalibration | None, new: MagCalibration, raw: ArrayLike,
                       q_earth_sensor: ArrayLike) -> float:
    """How far the filter's heading moves when ``new`` replaces ``old`` for a node at
    ``q_earth_sensor`` (4,) reading ``raw`` (3,) uT: ``psi_old - psi_new``, rad, with
    ``psi`` the azimuth (NWU, counter-clockwise from north) of the calibrated field
    rotated into the earth frame; the corrected orientation is
    ``yaw(psi_old - psi_new) * q_earth_sensor``."""
    u = np.asarray(raw, dtype=np.float64)
    m_old = u if old is None else old.apply(u)
    m_new = new.apply(u)
    e_old = quat.rotate(q_earth_sensor, m_old)
    e_new = quat.rotate(q_earth_sensor, m_new)
    # psi = atan2(y, x) of the horizontal part, NWU
    psi_old = math.atan2(float(e_old[1]), float(e_old[0]))
    psi_new = math.atan2(float(e_new[1]), float(e_new[0]))
    return (psi_old - psi_new + math.pi) % (2.0 * math.pi) - math.pi


def heading_correction_rad(new: MagCalibration, raw: ArrayLike, q_earth_sensor: ArrayLike
                           ) -> float:
    """The yaw (rad) that turns a node at ``q_earth_sensor`` (4,) into the earth frame of
    ``new``: the filter's earth frame has the horizontal field along north (NWU +x), so
    the node's corrected orientation is ``yaw(-psi_new) * q_earth_sensor`` with ``psi_new``
    the azimuth of ``new.apply(raw)`` rotated into the earth frame. Unlike
    :func:`heading_change_rad` it does not assume the filter had settled on the old
    calibration's heading; ``raw`` (3,) uT should be averaged over a still moment."""
    e_new = quat.rotate(q_earth_sensor, new.apply(np.asarray(raw, dtype=np.float64)))
    # psi = atan2(y, x) of the horizontal part, NWU
    return -math.atan2(float(e_new[1]), float(e_new[0]))
