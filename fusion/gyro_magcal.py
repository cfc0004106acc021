"""Gyroscope-aided magnetometer calibration from limited coverage (background fits).

The Earth's field is constant in the earth frame, so between two samples ``i`` and ``j``
of one node the true field in the sensor frame turns by the rotation the gyroscope
measured: ``m_j = R_ji m_i`` with ``R_ji`` the rotation from sensor frame ``i`` to sensor
frame ``j`` (integrated gyroscope, accurate over a second or two even with the bias).
With the calibration ``m = K u - b`` (raw ``u`` uT, soft iron ``K``, offset ``b``) every
pair gives three equations *linear* in ``(K, b)``::

    K u_j - R_ji K u_i - (I - R_ji) b = 0

and every sample whose up direction ``g`` (sensor frame, unit) is known gives the
constant vertical component ``V`` of the field (the dip)::

    g_i . (K u_i - b) - V = 0          (V unknown, fitted with K and b)

Rotations about one axis only (a trunk turning about the vertical) leave parts of ``K``
undetermined (its column along the axis, a rotation about it); a ridge ``lambda (K - I)
= 0`` keeps those at the identity, which also fixes the scale (the pair equations are
homogeneous). So a node needs neither full coverage of the sphere nor a known field
strength, only rotations of a few tens of degrees about two or more axes; the
heading-relevant part of the calibration is what the rotations observe. Solved as one
linear least squares problem (13 unknowns). This is the linear form of the gyroscope-aided
calibrations of the literature (e.g. Kok and Schon, "Maximum likelihood calibration of a
magnetometer using inertial sensors", IFAC 2014, who estimate the same model with the
orientation).

Frames and units: ``u`` uT and gyroscope rad/s in the sensor frame; ``q_ref_sensor``
[w, x, y, z] the gyroscope-integrated orientation of the sensor in an arbitrary fixed
reference frame; times s.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ahrs_mocap.fusion import pose_plan as fq  # the same formulas on plain floats
from ahrs_mocap.fusion import quaternion as quat
from ahrs_mocap.fusion.magcal import MagCalibration, MagCalibrationError
from ahrs_mocap.fusion.sphere_coverage import coverage_of_directions

FloatArray = NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class GyroFitSettings:
    """Pairs ``lag_s`` apart (within ``lag_tolerance_s``) that turned at least
    ``min_pair_rotation_deg``; at least ``min_pairs`` of them; ridge weight ``ridge``
    (per pair, uT); the fit is refused when the standard error of ``b`` along its worst
    direction (from the residuals and the rows' normal matrix, uT) exceeds
    ``max_offset_error_ut``: the rotations do not determine the offset."""

    lag_s: float = 1.0
    lag_tolerance_s: float = 0.5
    min_pair_rotation_deg: float = 5.0
    min_pairs: int = 150
    ridge: float = 5.0
    max_offset_error_ut: float = 0.5


class GyroIntegrator:
    """Integrates a node's gyroscope into ``q_ref_sensor`` (the reference frame is the
    sensor frame at the first sample): ``q <- q * exp(omega dt / 2)``.

    One sample at a time on Python floats (:mod:`fusion.pose_plan`'s algebra): numpy's
    per-call overhead on 4-vectors is ten times the arithmetic, and this runs for every
    sample of every node."""

    def __init__(self) -> None:
        self._q: fq.Quaternion = fq.IDENTITY
        self._t: float | None = None

    @property
    def q(self) -> FloatArray:
        """``q_ref_sensor`` [w, x, y, z] now (a new array)."""
        return np.array(self._q)

    def update(self, t: float, gyr: ArrayLike) -> FloatArray:
        """Integrate the rate ``gyr`` (rad/s, sensor frame) up to ``t`` s; the new ``q``."""
        return np.array(self.advance(t, gyr))

    def advance(self, t: float, gyr: ArrayLike) -> fq.Quaternion:
        """:meth:`update` with the new ``q`` as 4 floats (no array made)."""
        wx, wy, wz = fq.three_floats(gyr)
        t = float(t)
        if self._t is not None and math.isfinite(wx + wy + wz):
            dt = t - self._t
            if 0.0 < dt <= 0.5:
                # body-frame rate: q_ref_sensor(t + dt) = q_ref_sensor(t) * exp(w dt),
                # exp(r) = [cos(|r|/2), sin(|r|/2) r / |r|] (Taylor series near zero)
                rx, ry, rz = wx * dt, wy * dt, wz * dt
                angle = math.sqrt(rx * rx + ry * ry + rz * rz)
                k = 0.5 - angle * angle / 48.0 if angle < 1e-8 else math.sin(0.5 * angle) / angle
                exp_r = (math.cos(0.5 * angle), k * rx, k * ry, k * rz)
                self._q = fq.normalize(fq.multiply(self._q, exp_r))
        self._t = t
        return self._q


def pair_indices(t: FloatArray, q_ref_sensor: FloatArray, settings: GyroFitSettings
                 ) -> tuple[NDArray[np.intp], NDArray[np.intp], FloatArray]:
    """Pairs ``(i, j, R_ji)``: for each sample ``j`` the one ``i`` nearest ``lag_s`` earlier,
    kept when within the tolerance and turned at least the minimum rotation."""
    j = np.arange(len(t))
    i = np.clip(np.searchsorted(t, t - settings.lag_s), 0, len(t) - 1)
    ok = (i < j) & (np.abs(t[j] - t[i] - settings.lag_s) <= settings.lag_tolerance_s)
    i, j = i[ok], j[ok]
    r = quat.to_matrix(q_ref_sensor)  # (N, 3, 3): sensor -> reference
    # R_ji = R_ref_j^T R_ref_i (sensor i -> reference -> sensor j)
    r_ji = np.einsum("nki,nkl->nil", r[j], r[i])
    cos_angle = np.clip((np.trace(r_ji, axis1=1, axis2=2) - 1.0) / 2.0, -1.0, 1.0)
    turned = np.arccos(cos_angle) >= math.radians(settings.min_pair_rotation_deg)
    return i[turned], j[turned], r_ji[turned]


def fit_gyro_aided(raw: ArrayLike, up: ArrayLike, t: ArrayLike, q_ref_sensor: ArrayLike, *,
                   settings: GyroFitSettings | None = None,
                   created: str | None = None) -> MagCalibration:
    """The calibration ``m = K u - b`` from raw samples ``(N, 3)`` uT, their up directions
    ``(N, 3)`` (NaN rows: unknown), times ``(N,)`` s (increasing) and gyroscope-integrated
    ``q_ref_sensor`` ``(N, 4)`` (module docstring). ``K`` is symmetrised; the result's
    ``field_strength`` is the mean calibrated norm. Raises MagCalibrationError when too
    few pairs turned or the offset is not observed."""
    s = settings or GyroFitSettings()
    u = np.asarray(raw, dtype=np.float64)
    g = np.asarray(up, dtype=np.float64)
    times = np.asarray(t, dtype=np.float64)
    i, j, r_ji = pair_indices(times, np.asarray(q_ref_sensor, dtype=np.float64), s)
    n = len(i)
    if n < s.min_pairs:
        raise MagCalibrationError(f"only {n} sample pairs turned by "
                                  f"{s.min_pair_rotation_deg:g} deg (need {s.min_pairs})")
    # unknowns x = [K row-major (9), b (3), V]
    pair_rows = np.zeros((n, 3, 13))
    for r in range(3):
        # (K u_j)_r = sum_c K[r, c] u_j[c]
        pair_rows[:, r, 3 * r:3 * r + 3] += u[j]
        # -(R_ji K u_i)_r = -sum_s R_ji[r, s] sum_c K[s, c] u_i[c]
        for k in range(3):
            pair_rows[:, r, 3 * k:3 * k + 3] -= r_ji[:, r, k, None] * u[i]
        # -((I - R_ji) b)_r
        pair_rows[:, r, 9:12] -= np.eye(3)[r][None, :] - r_ji[:, r, :]
    pair_rows = pair_rows.reshape(3 * n, 13)
    known = np.all(np.isfinite(g), axis=1)
    uk, gk = u[known], g[known]
    dip_rows = np.zeros((len(uk), 13))
    for r in range(3):
        # g . (K u) = sum_r g_r sum_c K[r, c] u_c
        dip_rows[:, 3 * r:3 * r + 3] = gk[:, r, None] * uk
    dip_rows[:, 9:12] = -gk
    dip_rows[:, 12] = -1.0
    # the dip rows weigh as much in all as the pair rows
    dip_weight = math.sqrt(3 * n / max(len(uk), 1))
    ridge = s.ridge * math.sqrt(n)
    ridge_rows = np.zeros((9, 13))
    ridge_rows[:, :9] = ridge * np.eye(9)
    rows = np.vstack([pair_rows, dip_weight * dip_rows, ridge_rows])
    rhs = np.concatenate([np.zeros(3 * n), np.zeros(len(uk)), ridge * np.eye(3).ravel()])
    x, *_ = np.linalg.lstsq(rows, rhs, rcond=None)
    # standard error of b: sigma^2 (A^T A)^-1 with sigma^2 the residuals' variance
    residual = rows @ x - rhs
    sigma2 = float(residual @ residual) / max(len(rows) - 13, 1)
    covariance_b = sigma2 * np.linalg.inv(rows.T @ rows)[9:12, 9:12]
    offset_error = math.sqrt(max(float(np.linalg.eigvalsh(covariance_b).max()), 0.0))
    if offset_error > s.max_offset_error_ut:
        raise MagCalibrationError(
            f"the rotations do not determine the offset (standard error {offset_error:.2f} uT "
            f"> {s.max_offset_error_ut:g})")
    k_matrix = x[:9].reshape(3, 3)
    k_matrix = 0.5 * (k_matrix + k_matrix.T)
    if np.linalg.det(k_matrix) <= 0.0 or not np.all(np.isfinite(k_matrix)):
        raise MagCalibrationError("the gyroscope-aided fit gave a singular soft iron")
    b = x[9:12]
    m = u @ k_matrix.T - b
    norms = np.linalg.norm(m, axis=1)
    strength = float(np.mean(norms))
    rms = 100.0 * float(np.sqrt(np.mean((norms / strength - 1.0) ** 2)))
    kwargs = {} if created is None else {"created": created}
    return MagCalibration(
        soft_iron=k_matrix, hard_iron=np.linalg.solve(k_matrix, b), offset_b=b.copy(),
        field_strength=strength, rms_error_percent=rms,
        coverage_percent=coverage_of_directions(m), iterations=0, samples=len(u),
        start="gyro", **kwargs)
