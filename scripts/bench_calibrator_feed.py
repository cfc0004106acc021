"""CPU per sample of a background magnetometer calibrator's feed
(:meth:`fusion.background_magcal.BackgroundMagCalibrator.feed`), fits off: the work the
heading-aids worker does for every sample of every node (docs/heading-aids.md).

The node turns slowly about the vertical (0.5 rad/s, 100 Hz, 20,000 samples), so about
one sample in seven is banked, as a worn node in slow motion; the filter's orientation is
given with each sample. Prints the best of three passes, us a sample (CPU of this
thread).

    .venv/bin/python scripts/bench_calibrator_feed.py
"""

from __future__ import annotations

import time

import numpy as np

from ahrs_mocap.fusion.background_magcal import BackgroundMagCalibrator, SharedField

SAMPLES = 20_000
RATE_HZ = 100.0


def main() -> None:
    rng = np.random.default_rng(1)
    t = np.arange(SAMPLES) / RATE_HZ
    gyr = np.column_stack([rng.normal(0, 0.01, SAMPLES), rng.normal(0, 0.01, SAMPLES),
                           0.5 + rng.normal(0, 0.01, SAMPLES)])
    heading = 0.5 * t
    mag = np.column_stack([30 * np.cos(heading), -30 * np.sin(heading),
                           np.full(SAMPLES, -40.0)]) + rng.normal(0, 0.3, (SAMPLES, 3))
    acc = np.tile([0.0, 0.0, 9.81], (SAMPLES, 1)) + rng.normal(0, 0.05, (SAMPLES, 3))
    q = np.column_stack([np.cos(heading / 2), np.zeros(SAMPLES), np.zeros(SAMPLES),
                         np.sin(heading / 2)])
    samples = [(t[i], mag[i].copy(), acc[i].copy(), gyr[i].copy(), q[i].copy())
               for i in range(SAMPLES)]
    best = float("inf")
    banked = 0
    for _ in range(3):
        calibrator = BackgroundMagCalibrator(name="node", shared=SharedField())
        start = time.thread_time()
        for ti, m, a, g, q_earth_sensor in samples:
            calibrator.feed(ti, m, a, g, q_earth_sensor=q_earth_sensor,
                            fit_allowed=lambda: False)
        best = min(best, time.thread_time() - start)
        banked = len(calibrator.bank()[0])
    print(f"calibrator feed: {1e6 * best / SAMPLES:.2f} us a sample (best of 3 passes of "
          f"{SAMPLES} samples, {banked} banked, fits off)")


if __name__ == "__main__":
    main()
