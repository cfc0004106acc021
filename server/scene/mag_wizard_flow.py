"""The magnetometer calibration wizard's steps, without any widget (paper §III.D).

Steps of one node::

    idle --start--> collecting --fit--> fitted --accept--> accepted
                        ^                 |  \\--retry--> collecting
                        |                 v
                        +----retry---- fit_failed

Every step calls the same :class:`server.runtime.Runtime` methods as the HTTP API
(``mag_start``, ``mag_status``, ``mag_samples``, ``mag_fit``, ``mag_accept``,
``mag_cancel``), so a calibration made here is applied, saved and written to the node
exactly as ``/api/calibration/mag/{node}/...`` would.

Directions shown to the user (the sphere in the scene): before a fit, the raw samples
minus a first estimate of the centre (the algebraic ellipsoid fit's), normalised; after
a fit, the calibrated field ``K u - b`` normalised. Coverage (docs/design.md "Conventions"): the
of 100 equal-area regions (10 bands in z times 10 sectors in azimuth) hit by those
directions.
"""

from __future__ import annotations

import enum
import logging
import threading
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from ahrs_mocap.server.domain_errors import ServerDomainError
from ahrs_mocap.server.services.magnetometer import (
    MAG_GOOD_COVERAGE_PERCENT,
    MAG_GOOD_RMS_PERCENT,
    MagAcceptResult,
    MagFitResult,
    MagStatus,
)

FloatArray = NDArray[np.float64]

#: Equal-area sphere regions (docs/design.md "Conventions"): 10 z bands x 10 azimuth sectors.
REGION_COUNT = 100


log = logging.getLogger(__name__)


class MagRuntime(Protocol):
    """What the wizard needs of the runtime's magnetometer calibration
    (:class:`server.services.magnetometer.MagnetometerService`)."""

    def node_names(self) -> list[str]: ...
    def calibrated(self, name: str) -> bool: ...
    def start(self, name: str) -> MagStatus: ...
    def status(self, name: str) -> MagStatus: ...
    def samples(self, name: str) -> np.ndarray: ...
    def fit(self, name: str) -> MagFitResult: ...
    def accept(self, name: str) -> MagAcceptResult: ...
    def cancel(self, name: str) -> MagStatus: ...


class MagStep(enum.StrEnum):
    IDLE = "idle"
    COLLECTING = "collecting"
    FITTED = "fitted"
    FIT_FAILED = "fit_failed"
    ACCEPTED = "accepted"


@dataclass(frozen=True, slots=True)
class MagWizardSettings:
    """Targets of the wizard: % of the 100 regions, % of the field, sample counts."""

    coverage_target_percent: float = MAG_GOOD_COVERAGE_PERCENT
    rms_limit_percent: float = MAG_GOOD_RMS_PERCENT
    min_samples_to_fit: int = 100
    max_points_shown: int = 2500

    def __post_init__(self) -> None:
        if not 0.0 < self.coverage_target_percent <= 100.0:
            raise ValueError("coverage_target_percent must be in (0, 100]")
        if self.rms_limit_percent <= 0.0:
            raise ValueError("rms_limit_percent must be > 0")
        if self.min_samples_to_fit < 10 or self.max_points_shown < 1:
            raise ValueError("min_samples_to_fit must be >= 10 and max_points_shown >= 1")


@dataclass(frozen=True, slots=True)
class MagProgress:
    """The collection so far: samples, coverage (% of 100 regions), regions hit."""

    node: str
    collecting: bool
    samples: int
    coverage_percent: float
    regions: tuple[int, ...]
    target_percent: float

    @property
    def progress_percent(self) -> float:
        """Coverage toward the target, 0..100 (the progress bar)."""
        return float(min(100.0, 100.0 * self.coverage_percent / self.target_percent))

    @property
    def target_reached(self) -> bool:
        return self.coverage_percent >= self.target_percent


@dataclass(frozen=True, slots=True)
class MagFitReport:
    """A fit and its plain verdict: ``good`` and one advice line per problem."""

    node: str
    rms_error_percent: float
    iterations: int
    coverage_percent: float
    start: str
    samples: int
    field_strength: float
    good: bool
    advice: tuple[str, ...]
    calibration: dict[str, Any]

    @property
    def verdict(self) -> str:
        return "good" if self.good else " ".join(self.advice)


@dataclass(frozen=True, slots=True)
class MagAcceptReport:
    node: str
    identity: str
    saved_to: str
    written_to_node: bool
    node_detail: str


class MagWizardFlow:
    """The wizard of one node at a time; thread-safe (GUI callbacks run concurrently).

    The last error (a failed fit, a node that vanished) is in :attr:`message`.
    """

    def __init__(self, runtime: MagRuntime, *, settings: MagWizardSettings | None = None) -> None:
        self.runtime = runtime
        self.settings = settings or MagWizardSettings()
        self._lock = threading.RLock()
        names = runtime.node_names()
        if not names:
            raise ValueError("the runtime has no node to calibrate")
        self.node: str = names[0]
        self.step = MagStep.IDLE
        self.fit_report: MagFitReport | None = None
        self.accept_report: MagAcceptReport | None = None
        #: What the user reads when a step is refused (plain words, no fitting jargon).
        self.message: str = ""
        #: The fit's own reason for a refusal (logged; for support, not for the panel).
        self.technical_reason: str = ""

    # ------------------------------------------------------------------ steps

    def select(self, node: str) -> None:
        """Work on ``node`` from now (a collection of the previous node is stopped)."""
        with self._lock:
            if node not in self.runtime.node_names():
                raise ValueError(f"no node {node!r}")
            if node == self.node:
                return
            if self.step in (MagStep.COLLECTING, MagStep.FITTED, MagStep.FIT_FAILED):
                self.runtime.cancel(self.node)
            self.node = node
            self._reset(MagStep.IDLE)

    def start(self) -> MagProgress:
        """Forget earlier samples and collect from now (also the Retry of a fit)."""
        with self._lock:
            self.runtime.start(self.node)
            self._reset(MagStep.COLLECTING)
            return self.progress()

    retry = start

    def cancel(self) -> None:
        """Close the wizard at any step: a running collection is stopped and its samples
        dropped (an accepted calibration stays in force); back to the first step."""
        with self._lock:
            if self.step in (MagStep.COLLECTING, MagStep.FITTED, MagStep.FIT_FAILED):
                self.runtime.cancel(self.node)
            self._reset(MagStep.IDLE)

    close = cancel

    def fit(self) -> MagFitReport | None:
        """Fit the collected samples; None (and :attr:`message`) when they cannot be."""
        with self._lock:
            try:
                result = self.runtime.fit(self.node)
            except ServerDomainError as exc:
                self.step = MagStep.FIT_FAILED
                self.fit_report = None
                self.technical_reason = str(exc)
                log.info("magnetometer fit of %s refused: %s", self.node, exc)
                self.message = plain_refusal(self.progress(), settings=self.settings)
                return None
            report = self._report(result)
            self.fit_report = report
            self.step = MagStep.FITTED
            self.message = ""
            return report

    def accept(self) -> MagAcceptReport:
        """Apply the fit at once, save it, write it to the node where possible."""
        with self._lock:
            if self.step != MagStep.FITTED:
                raise RuntimeError("accept needs a fit first")
            result = self.runtime.accept(self.node)
            self.accept_report = MagAcceptReport(
                node=self.node,
                identity=result.identity,
                saved_to=result.saved_to,
                written_to_node=result.written_to_node,
                node_detail=result.node_detail,
            )
            self.step = MagStep.ACCEPTED
            return self.accept_report

    # ------------------------------------------------------------------ views

    @property
    def can_fit(self) -> bool:
        """Fit is offered once the collection reaches the coverage target (the bar is
        full) with enough samples: a fit from fewer directions is refused or poor."""
        return self.can_fit_at(self.progress())

    def can_fit_at(self, progress: MagProgress) -> bool:
        """:attr:`can_fit` by ``progress`` (a panel shows the bar, the words and the
        button of one progress: they never disagree)."""
        return (self.step == MagStep.COLLECTING and progress.target_reached
                and progress.samples >= self.settings.min_samples_to_fit)

    def progress(self) -> MagProgress:
        status = self.runtime.status(self.node)
        return MagProgress(
            node=self.node,
            collecting=status.collecting,
            samples=status.samples,
            coverage_percent=status.coverage_percent,
            regions=tuple(status.regions),
            target_percent=self.settings.coverage_target_percent,
        )

    def directions(self) -> tuple[FloatArray, NDArray[np.int64]]:
        """Unit directions (N, 3) of the newest samples (at most ``max_points_shown``)
        about the current centre estimate, and the region (N,) of each (0..99)."""
        from ahrs_mocap.fusion.magcal import sphere_region_index

        samples = self.runtime.samples(self.node)
        report = self.fit_report
        if report is not None and self.step in (MagStep.FITTED, MagStep.ACCEPTED):
            directions = calibrated_directions(samples, report.calibration)
        else:
            directions = centred_directions(samples)
        directions = directions[-self.settings.max_points_shown :]
        if len(directions) == 0:
            return directions, np.zeros(0, dtype=np.int64)
        regions = np.atleast_1d(np.asarray(sphere_region_index(directions), dtype=np.int64))
        return directions, regions

    def mag_calibrated(self) -> bool:
        """What the node table shows for this node."""
        return self.runtime.calibrated(self.node)

    # ------------------------------------------------------------------ helpers

    def _count(self) -> int:
        return self.runtime.status(self.node).samples

    def _reset(self, step: MagStep) -> None:
        self.step = step
        self.fit_report = None
        self.accept_report = None
        self.message = ""
        self.technical_reason = ""

    def _report(self, result: MagFitResult) -> MagFitReport:
        cal = result.calibration
        rms = float(cal["rms_error_percent"])
        coverage = float(cal["coverage_percent"])
        advice = fit_advice(
            rms_error_percent=rms, coverage_percent=coverage, settings=self.settings
        )
        return MagFitReport(
            node=self.node,
            rms_error_percent=rms,
            iterations=int(cal["iterations"]),
            coverage_percent=coverage,
            start=str(cal["start"]),
            samples=int(cal["samples"]),
            field_strength=float(cal["field_strength"]),
            good=not advice,
            advice=advice,
            calibration=dict(cal),
        )


def plain_refusal(progress: MagProgress, *, settings: MagWizardSettings) -> str:
    """Why a fit was refused, in the user's words: too few directions, or samples that
    do not fit one field (metal, a magnet, or the node not turned freely)."""
    if progress.coverage_percent < settings.coverage_target_percent:
        return (
            f"Not enough directions yet: {progress.coverage_percent:.0f} % of the "
            f"{settings.coverage_target_percent:.0f} % needed. Press Retry and turn the "
            "node slowly through every direction, upside down too, until the bar is full."
        )
    return (
        "The readings do not fit one steady magnetic field: metal or a magnet is near, or "
        "the node did not turn freely. Press Retry away from desks, laptops and phones, "
        "and turn the node slowly in your hand."
    )


def fit_advice(
    *, rms_error_percent: float, coverage_percent: float, settings: MagWizardSettings
) -> tuple[str, ...]:
    """What to redo, one sentence per problem (empty when the fit is good), like
    MotionCal's gaps and fit error."""
    advice = []
    if coverage_percent < settings.coverage_target_percent:
        advice.append(
            f"Coverage {coverage_percent:.0f} % (target {settings.coverage_target_percent:.0f}"
            " %): press Retry and rotate the node through the missing directions "
            "(shown grey on the sphere)."
        )
    if rms_error_percent > settings.rms_limit_percent:
        advice.append(
            f"Fit error {rms_error_percent:.1f} % > {settings.rms_limit_percent:.0f} %: move "
            "away from metal (desks, laptops, magnets, motors) and press Retry."
        )
    return tuple(advice)


def centred_directions(samples: FloatArray) -> FloatArray:
    """(N, 3) raw samples uT -> unit directions about a first estimate of the field's
    centre: the algebraic ellipsoid fit's (as the coverage of ``mag_status``), or the
    midpoint of the per-axis extremes while the samples outline no ellipsoid yet."""
    from ahrs_mocap.fusion.magcal import MagCalibrationError, algebraic_ellipsoid_fit

    samples = _samples(samples)
    if len(samples) == 0:
        return samples
    centre = 0.5 * (samples.min(axis=0) + samples.max(axis=0))
    if len(samples) >= 9:
        try:
            fitted, _ = algebraic_ellipsoid_fit(samples)
            if np.all(np.isfinite(fitted)):
                centre = fitted
        except (MagCalibrationError, np.linalg.LinAlgError):
            pass
    return _unit_rows(samples - centre)


def calibrated_directions(samples: FloatArray, calibration: dict[str, Any]) -> FloatArray:
    """(N, 3) raw samples uT -> unit directions of the calibrated field ``K u - b``
    (paper eq. 20) of a calibration JSON: ``soft_iron`` K (3, 3) and ``hard_iron`` the
    raw-space offset ``h = K^-1 b`` (3,) uT, so ``K u - b = K (u - h)``."""
    samples = _samples(samples)
    k = np.asarray(calibration["soft_iron"], dtype=np.float64).reshape(3, 3)
    h = np.asarray(calibration["hard_iron"], dtype=np.float64).reshape(3)
    # m = K u - b = K (u - h), row-wise
    return _unit_rows((samples - h) @ k.T)


def region_centres() -> FloatArray:
    """(100, 3) unit vectors at the middle of each of the 10 x 10 equal-area regions
    (band centres equally spaced in z, sector centres every 36 degrees)."""
    z = -1.0 + 0.2 * (np.arange(10) + 0.5)
    azimuth = np.radians(36.0) * (np.arange(10) + 0.5)
    zz, aa = np.meshgrid(z, azimuth, indexing="ij")
    r = np.sqrt(1.0 - zz**2)
    return np.stack([r * np.cos(aa), r * np.sin(aa), zz], axis=-1).reshape(-1, 3)


def region_colours(regions: NDArray[np.int64]) -> NDArray[np.uint8]:
    """(N,) region indices -> (N, 3) RGB: neighbouring regions get distinct hues."""
    regions = np.asarray(regions, dtype=np.int64)
    hue = np.mod(regions * 0.618034, 1.0)
    # hue to RGB on a bright, saturated wheel (HSV with s = 0.75, v = 0.95)
    h6 = hue * 6.0
    x = 1.0 - np.abs(np.mod(h6, 2.0) - 1.0)
    sector = np.floor(h6).astype(int) % 6
    one, zero = np.ones_like(x), np.zeros_like(x)
    table = [
        (one, x, zero),
        (x, one, zero),
        (zero, one, x),
        (zero, x, one),
        (x, zero, one),
        (one, zero, x),
    ]
    rgb = np.zeros((len(regions), 3))
    for i, (r, g, b) in enumerate(table):
        pick = sector == i
        rgb[pick] = np.stack([r[pick], g[pick], b[pick]], axis=-1)
    rgb = 0.95 * (1.0 - 0.75 + 0.75 * rgb)
    return np.clip(np.round(255.0 * rgb), 0, 255).astype(np.uint8)


def _samples(samples: FloatArray) -> FloatArray:
    arr = np.asarray(samples, dtype=np.float64)
    if arr.size == 0:
        return np.zeros((0, 3))
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise ValueError(f"samples must have shape (N, 3), got {arr.shape}")
    return arr


def _unit_rows(v: FloatArray) -> FloatArray:
    norms = np.linalg.norm(v, axis=1)
    keep = norms > 1e-9
    return v[keep] / norms[keep, None]
