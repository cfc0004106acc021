"""The background fits' helper process (server/services/fit_process.py): the same
evaluation as in the thread, a helper that dies or was never started leaves the fits in
the thread, an error of the evaluation is raised in the caller, and the live heading-aids
service evaluates its fits there."""

from __future__ import annotations

import dataclasses
import os
import signal
from functools import cache

import numpy as np
import pytest

from ahrs_mocap.fusion.background_magcal import (
    BackgroundMagCalibrator,
    BankEvaluation,
    BankFit,
    evaluate_bank,
)
from ahrs_mocap.server.bench.joints import simulate_recordings
from ahrs_mocap.server.services.fit_process import FitProcess
from ahrs_mocap.server.simulation.network import Simulation
from ahrs_mocap.server.simulation.settings import SimulationSettings

ARM = "right_upper_arm"


@cache
def _banks() -> tuple[BankFit, ...]:
    """The banks the simulated right upper arm's calibrator fitted in 16 s (seed 0)."""
    simulation = Simulation(settings=SimulationSettings(rate_hz=100, seed=0))
    try:
        _, recordings = simulate_recordings(simulation, seconds=16.0)
    finally:
        simulation.motion.close()
    rec = recordings[ARM]
    banks: list[BankFit] = []

    def keep(bank: BankFit) -> BankEvaluation:
        banks.append(bank)
        return evaluate_bank(bank)

    calibrator = BackgroundMagCalibrator(name=ARM, evaluate=keep)
    for k in range(len(rec.t)):
        calibrator.feed(float(rec.t[k]), rec.mag[k], rec.acc[k], rec.gyr[k])
    assert calibrator.adoptions, "the arm's calibrator adopted no fit: no bank to compare"
    return tuple(banks)


def _same(a: BankEvaluation, b: BankEvaluation) -> None:
    assert a.kind == b.kind and (a.quality is None) == (b.quality is None)
    # the scores, NaN where there were no quiet samples (NaN == NaN here)
    np.testing.assert_equal(dataclasses.astuple(a.current), dataclasses.astuple(b.current))
    if a.quality is not None and b.quality is not None:
        np.testing.assert_equal(dataclasses.astuple(a.quality),
                                dataclasses.astuple(b.quality))
    assert (a.candidate is None) == (b.candidate is None)
    if a.candidate is not None and b.candidate is not None:
        for name in ("soft_iron", "hard_iron", "offset_b"):
            np.testing.assert_array_equal(getattr(a.candidate, name),
                                          getattr(b.candidate, name))


@pytest.fixture
def helper() -> FitProcess:
    process = FitProcess()
    process.start()
    try:
        yield process
    finally:
        process.stop()


def test_the_helper_gives_the_threads_evaluation(helper: FitProcess) -> None:
    banks = _banks()
    assert helper.pid is None  # started at the first evaluation
    for bank in (banks[0], banks[-1]):
        _same(helper.evaluate(bank), evaluate_bank(bank))
    assert helper.pid is not None and helper.pid != os.getpid()
    assert helper.evaluations == 2 and helper.failure is None
    assert helper.evaluate(banks[-1]).cpu_s > 0.0  # the helper's own CPU time
    pid = helper.pid
    helper.stop()
    assert helper.pid is None
    with pytest.raises(ProcessLookupError):  # reaped, not left a zombie
        os.kill(pid, 0)
    _same(helper.evaluate(banks[-1]), evaluate_bank(banks[-1]))  # in the thread now
    assert helper.evaluations == 3


def test_a_helper_that_dies_leaves_the_fits_in_the_thread(helper: FitProcess) -> None:
    bank = _banks()[-1]
    _same(helper.evaluate(bank), evaluate_bank(bank))
    assert helper.pid is not None
    os.kill(helper.pid, signal.SIGKILL)
    _same(helper.evaluate(bank), evaluate_bank(bank))
    assert helper.failure is not None and helper.pid is None
    assert helper.evaluations == 1
    _same(helper.evaluate(bank), evaluate_bank(bank))  # not started again
    assert helper.pid is None and helper.evaluations == 1


def test_an_error_of_the_evaluation_is_raised_in_the_caller(helper: FitProcess) -> None:
    bank = dataclasses.replace(_banks()[-1], raw=np.zeros((5, 2)))  # not (N, 3)
    with pytest.raises(Exception) as in_thread:
        evaluate_bank(bank)
    with pytest.raises(RuntimeError, match="background fit failed in the helper") as raised:
        helper.evaluate(bank)
    assert type(in_thread.value).__name__ in str(raised.value)
    # the helper carries on
    _same(helper.evaluate(_banks()[0]), evaluate_bank(_banks()[0]))
    assert helper.failure is None and helper.evaluations == 1


def test_the_fits_of_a_never_started_helper_run_in_the_thread() -> None:
    process = FitProcess()
    _same(process.evaluate(_banks()[0]), evaluate_bank(_banks()[0]))
    assert process.pid is None and process.evaluations == 0 and process.failure is None
    process.stop()  # nothing to stop
