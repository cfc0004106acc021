"""Compile (or load) every filter preset's numba kernels into numba's on-disk cache before
the test suite, in two processes at once (``make test`` runs it).

On a fresh clone the kernels are compiled once, then every pytest worker loads them. One
process took 47 s on the 2-core development machine (default 17 s, imu6 18 s, offline
16 s and paper 9 s when each compiled alone). Presets of one filter module share their
kernels (default and imu6 together: 18 s), so each module's presets are one job, and two
processes take the jobs, longest first: 30 s in all.
"""

from __future__ import annotations

import sys
import time
from concurrent.futures import ProcessPoolExecutor


def _compile(presets: list[str]) -> tuple[list[str], float]:
    from ahrs_mocap.fusion import filters

    return presets, filters.warm_up(presets)


def main() -> int:
    from ahrs_mocap.fusion import filters

    by_module: dict[str, list[str]] = {}
    for name in filters.preset_names():
        by_module.setdefault(filters.preset_module(name).__name__, []).append(name)
    # the module with the most presets first (its kernels take longest), then by name
    jobs = sorted(by_module.values(), key=lambda presets: (-len(presets), presets))
    start = time.perf_counter()
    with ProcessPoolExecutor(max_workers=2) as pool:
        for presets, seconds in pool.map(_compile, jobs):
            print(f"filter kernels of {', '.join(presets)}: {seconds:.1f} s")
    print(f"filter kernels compiled or loaded in {time.perf_counter() - start:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
