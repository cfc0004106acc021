"""The CPU budget of the background magnetometer fits (server/services/fit_budget.py): a
token bucket of CPU seconds; a fit over it waits for a later sample, never is lost;
inline (recorded input) every fit runs when due."""

from __future__ import annotations

import time

import numpy as np
import pytest
from fake_clock import FakeClock
from test_heading_aids_live import ARM, _arm, _feed

from ahrs_mocap.fusion.background_magcal import BackgroundMagCalibrator
from ahrs_mocap.server.links.sample import Sample
from ahrs_mocap.server.services.fit_budget import FitBudget
from ahrs_mocap.server.services.heading_aids import HeadingAidsService


def test_the_bucket_fills_at_its_share_up_to_its_burst() -> None:
    clock = FakeClock()
    budget = FitBudget(share=0.1, burst_s=0.05, clock=clock)
    assert budget.allowed()
    budget.charge(0.08)  # a fit dearer than the burst: 0.03 s owed
    assert not budget.allowed() and budget.deferred == 1
    clock.now += 0.29  # 0.029 s refilled: still owed
    assert not budget.allowed() and budget.deferred == 2
    clock.now += 0.02
    assert budget.allowed()
    clock.now += 3600.0  # an hour idle refills the burst, no more
    budget.charge(0.05)
    assert not budget.allowed()
    with pytest.raises(ValueError, match="must be > 0"):
        FitBudget(share=0.0)


def test_a_refused_fit_waits_for_a_later_sample_and_always_allowed_changes_nothing() -> None:
    rec, _ = _arm()
    free = BackgroundMagCalibrator(name=ARM)
    expected = _feed(free, rec, rec.mag)
    assert expected and free.fit_cpu_s > 0.0

    gated = BackgroundMagCalibrator(name=ARM)
    asked: list[float] = []

    def allowed() -> bool:
        asked.append(0.0)
        return True

    same = [a for k in range(len(rec.t)) if (a := gated.feed(
        float(rec.t[k]), rec.mag[k], rec.acc[k], rec.gyr[k], fit_allowed=allowed)) is not None]
    assert [a.time_s for a in same] == [a.time_s for a in expected]
    assert asked  # consulted when a fit was due

    refused = BackgroundMagCalibrator(name=ARM)
    refusals = 0

    def every_other() -> bool:
        nonlocal refusals
        refusals += 1
        return refusals % 2 == 0

    later = [a for k in range(len(rec.t)) if (a := refused.feed(
        float(rec.t[k]), rec.mag[k], rec.acc[k], rec.gyr[k], fit_allowed=every_other))
        is not None]
    assert later, "the refused fits never came"
    assert later[0].time_s > expected[0].time_s  # the first one waited for a later sample


def test_the_live_worker_keeps_to_the_budget_inline_never_asks(tmp_path) -> None:
    from test_heading_aids_live import _runtime

    rec, _ = _arm()
    runtime = _runtime(tmp_path, "constraints")
    node = runtime.nodes.node(ARM)
    base = time.monotonic()
    samples = [Sample(host_time=base + float(rec.t[k]), gyr=rec.gyr[k], acc=rec.acc[k],
                      mag=rec.mag[k]) for k in range(len(rec.t))]

    inline = HeadingAidsService(aid="magnetometer", parents={}, adopt=lambda *_: None)
    for sample in samples:
        inline.take_sample(node, sample, runtime.nodes.process(node, sample))
    assert inline.fit_budget.deferred == 0 and inline.calibrator(ARM).fit_cpu_s > 0.0

    live = HeadingAidsService(aid="magnetometer", parents={}, adopt=lambda *_: None)
    live.fit_budget = FitBudget(share=1e-6, burst_s=1e-6)  # one fit, then next to none
    live.start()
    try:
        for k, sample in enumerate(samples):
            live.take_sample(node, sample, runtime.nodes.process(node, sample))
            if k % 5 == 4:
                live.flush()
        live.flush()
        assert live.worker.drain(timeout_s=60.0)
    finally:
        live.stop()
    assert live.fit_budget.deferred > 0
    # the first fit emptied the bucket; the ones due after it waited (CPU seconds are not
    # compared: a loaded machine inflates them)
    assert live.calibrator(ARM).fits == 1 < inline.calibrator(ARM).fits
    np.testing.assert_equal(live.calibrator(ARM).samples, inline.calibrator(ARM).samples)
