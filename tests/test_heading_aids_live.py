"""Background magnetometer fits (gyroscope-aided) and the live heading-aids switch
(docs/heading-aids.md), offline on the simulator's samples through the batch API."""

from __future__ import annotations

import time
from functools import cache

import numpy as np
import pytest

from ahrs_mocap.fusion.background_magcal import BackgroundMagCalibrator
from ahrs_mocap.fusion.magcal import MagCalibration
from ahrs_mocap.server.bench.joints import NodeRecording, simulate_recordings
from ahrs_mocap.server.links.sample import Sample
from ahrs_mocap.server.runtime import Runtime
from ahrs_mocap.server.services.heading_aids import HAND_OFF_INTERVAL_S
from ahrs_mocap.server.settings import load_settings
from ahrs_mocap.server.simulation.network import Simulation
from ahrs_mocap.server.simulation.settings import SimulationSettings

ARM = "right_upper_arm"
SECONDS = 16.0  # the arm moves from about 5 s on; its fit comes at about 13 s (seed 0)


@cache
def _arm() -> tuple[NodeRecording, MagCalibration]:
    """The simulated right upper arm (seed 0, default iron) and its exact calibration."""
    simulation = Simulation(settings=SimulationSettings(rate_hz=100, seed=0))
    try:
        _, recordings = simulate_recordings(simulation, seconds=SECONDS)
        k, b = simulation.mag_calibration_truth(ARM)
    finally:
        simulation.motion.close()
    exact = MagCalibration(soft_iron=k, hard_iron=np.linalg.solve(k, b), offset_b=b,
                           field_strength=47.0, rms_error_percent=0.0,
                           coverage_percent=100.0, iterations=0, samples=0, start="paper")
    return recordings[ARM], exact


def _angle_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    cos = np.sum(a * b, axis=1) / np.linalg.norm(a, axis=1) / np.linalg.norm(b, axis=1)
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def _feed(calibrator: BackgroundMagCalibrator, rec: NodeRecording, mag: np.ndarray) -> list:
    adoptions = []
    for k in range(len(rec.t)):
        adoption = calibrator.feed(float(rec.t[k]), mag[k], rec.acc[k], rec.gyr[k])
        if adoption is not None:
            adoptions.append(adoption)
    return adoptions


def test_a_gyro_aided_fit_from_little_coverage_is_adopted_and_points_the_field_right() -> None:
    rec, _ = _arm()
    calibrator = BackgroundMagCalibrator(name=ARM)
    adoptions = _feed(calibrator, rec, rec.mag)
    assert adoptions, "no background fit adopted from 16 s of arm motion"
    first = adoptions[0]
    assert first.kind == "gyro"
    assert first.quality.coverage_percent < 35.0  # too little for the full fit
    assert first.summary().startswith("auto (RMS ")
    # the calibrated field points where the exact calibration's does
    error = _angle_deg(calibrator.in_force.apply(rec.mag), rec.mag_calibrated)
    assert float(np.mean(error)) < 3.0  # no filter tilt given: quiet samples only
    raw_error = _angle_deg(rec.mag, rec.mag_calibrated)
    assert float(np.mean(raw_error)) > 10.0


def test_a_good_calibration_in_force_is_never_replaced() -> None:
    rec, exact = _arm()
    calibrator = BackgroundMagCalibrator(name=ARM, in_force=exact)
    assert _feed(calibrator, rec, rec.mag) == []
    assert calibrator.in_force is exact


def test_a_disturbed_field_does_not_replace_the_fit_in_force() -> None:
    rec, _ = _arm()
    calibrator = BackgroundMagCalibrator(name=ARM)
    _feed(calibrator, rec, rec.mag)
    fit = calibrator.in_force
    assert fit is not None
    # a magnet moving near the node: a large field changing in the sensor frame
    t = rec.t
    magnet = 30.0 * np.column_stack([np.sin(0.7 * t), np.cos(1.3 * t), np.sin(0.4 * t + 1)])
    again = _feed(calibrator, rec, rec.mag + magnet)
    assert again == []
    assert calibrator.in_force is fit


def _runtime(tmp_path, aids: str) -> Runtime:
    settings = load_settings(overrides={"heading_aids": aids, "data_dir": tmp_path / aids})
    return Runtime(settings)


def _feed_runtime(runtime: Runtime, rec: NodeRecording) -> None:
    """The arm's samples through the node pipeline and the heading aids, as the
    processing thread does (the runtime is not started: no clock, no links)."""
    node = runtime.nodes.node(ARM)
    base = time.monotonic()
    for k in range(len(rec.t)):
        sample = Sample(host_time=base + float(rec.t[k]), gyr=rec.gyr[k], acc=rec.acc[k],
                        mag=rec.mag[k])
        out = runtime.nodes.process(node, sample)
        if out is not None:
            runtime.pipeline.observe(out.taken_at)  # the pipeline's "now"
        runtime.heading_aids.take_sample(node, sample, out)


@pytest.mark.parametrize("aids", ["magnetometer", "constraints"])
def test_the_serve_switch_changes_the_live_pipeline(tmp_path, aids: str) -> None:
    rec, _ = _arm()
    runtime = _runtime(tmp_path, aids)
    assert runtime.heading_aids.constraints is (aids == "constraints")
    recorder = runtime.recording.start()
    try:
        _feed_runtime(runtime, rec)
    finally:
        runtime.recording.stop(recorder.id)
    info = runtime.nodes.info(ARM)
    changes = recorder.metadata.get("calibration_changes", [])
    if aids == "constraints":
        assert runtime.nodes.node(ARM).pipeline.mag_calibration is None
        assert info.mag_auto is None and not info.mag_calibrated
        assert changes == []
        return
    assert runtime.nodes.node(ARM).pipeline.mag_calibration is not None
    assert info.mag_calibrated and info.mag_auto is not None
    assert info.mag_auto.startswith("auto (RMS ") and "% of directions" in info.mag_auto
    # the adoption is logged in the take with its time (s since the take's start)
    assert changes and changes[0]["kind"] == "magnetometer" and changes[0]["node"] == ARM
    assert "background" in changes[0]["what"]
    adopted_at = runtime.heading_aids.adoptions[0][1].time_s
    assert changes[0]["t"] == pytest.approx(adopted_at - recorder.start_host_time)
    assert changes[0]["calibration"]["start"] == "gyro"
    # and never saved under the node's identity: the wizard stays the explicit way
    assert runtime.calibrations.load_magnetometer(runtime.nodes.node(ARM).key) is None


def test_the_fits_run_on_their_own_thread_and_give_the_inline_result(tmp_path) -> None:
    """With its worker started, the service fits off the processing thread (evaluated in
    the helper process): the same adoption as inline (same sample, same fit), handed to
    ``adopt`` from the worker; the
    samples still carrying the old calibration meanwhile do not undo it, a wizard's does."""
    import threading

    from ahrs_mocap.server.services.fit_budget import FitBudget
    from ahrs_mocap.server.services.heading_aids import HeadingAidsService

    rec, exact = _arm()
    inline = _runtime(tmp_path, "magnetometer")
    _feed_runtime(inline, rec)
    assert inline.heading_aids.adoptions
    expected = inline.heading_aids.adoptions[0][1]

    runtime = _runtime(tmp_path, "constraints")  # its own service is not used
    adopted: list[tuple[str, object, str]] = []
    service = HeadingAidsService(
        aid="magnetometer", parents={}, adopt=lambda node, adoption: adopted.append(
            (node.spec.name, adoption, threading.current_thread().name)))
    # fed faster than real time: no CPU budget here (tests/test_fit_budget.py has its own)
    service.fit_budget = FitBudget(share=1.0, burst_s=3600.0)
    service.start()
    try:
        node = runtime.nodes.node(ARM)
        base = time.monotonic()
        samples = [Sample(host_time=base + float(rec.t[k]), gyr=rec.gyr[k], acc=rec.acc[k],
                          mag=rec.mag[k]) for k in range(len(rec.t))]
        for sample in samples:  # the adoption never reaches this pipeline
            service.take_sample(node, sample, runtime.nodes.process(node, sample))
            service.hand_off(sample.host_time)  # the runtime does after each batch
        # one job per HAND_OFF_INTERVAL_S of samples, not one per batch
        span_s = samples[-1].host_time - samples[0].host_time
        assert service.worker.submitted <= span_s / HAND_OFF_INTERVAL_S + 1
        assert service.worker.submitted >= 0.5 * span_s / HAND_OFF_INTERVAL_S
        service.flush()
        assert service.worker.drain(timeout_s=60.0)
        assert len(adopted) >= 1 and adopted[0][0] == ARM
        assert adopted[0][2] == "heading-aids"  # not the caller's thread
        # evaluated in the helper process (server/services/fit_process.py)
        assert service.fit_process.evaluations >= 1 and service.fit_process.failure is None
        first = adopted[0][1]
        assert first.kind == expected.kind
        np.testing.assert_allclose(first.calibration.offset_b, expected.calibration.offset_b)
        calibrator = service.calibrator(ARM)
        assert calibrator.in_force is adopted[-1][1].calibration and calibrator.in_force_is_auto
        # a calibration put in force by the wizard replaces the background one
        node.pipeline.set_mag_calibration(exact)
        service.take_sample(node, samples[-1], runtime.nodes.process(node, samples[-1]))
        assert service.calibrator(ARM).in_force is not exact  # not handed over yet
        service.flush()
        assert service.worker.drain(timeout_s=10.0)
        assert calibrator.in_force is exact and not calibrator.in_force_is_auto
    finally:
        service.stop()
    assert not service.worker.running and service.fit_process.pid is None
