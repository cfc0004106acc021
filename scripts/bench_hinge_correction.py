"""CPU per pose of the hinge heading correction
(:meth:`fusion.hinge_heading.HingeHeadingCorrector.correct`, aid ``auto``): the work the
pose service adds to every solve when constraints are on (docs/heading-aids.md).

The five-node body (one elbow, one knee) at 100 poses a second and the full body (two
elbows, two knees) at 240, each segment on a random orientation that moves a little
with every pose (so the window's sums change as in use). Prints the best of five passes,
us a pose (CPU of this thread).

    .venv/bin/python scripts/bench_hinge_correction.py
"""

from __future__ import annotations

import time

import numpy as np

from ahrs_mocap.fusion.body import preset
from ahrs_mocap.fusion.hinge_heading import HingeHeadingCorrector, hinges_of

POSES = 2400
CASES = (("five_node", 100.0), ("full_body", 240.0))


def _poses(segments: list[str], rng: np.random.Generator) -> list[dict[str, np.ndarray]]:
    """POSES segment orientations (person frame, w first), each a small step from the last."""
    q = rng.normal(size=(len(segments), 4))
    out = []
    for _ in range(POSES):
        q = q + rng.normal(0.0, 0.02, q.shape)
        q /= np.linalg.norm(q, axis=1, keepdims=True)
        out.append({name: q[i].copy() for i, name in enumerate(segments)})
    return out


def main() -> None:
    rng = np.random.default_rng(3)
    for body_name, rate_hz in CASES:
        body = preset(body_name)
        hinges = hinges_of({name: s.parent for name, s in body.segments.items()})
        poses = _poses(list(body.segments), rng)
        trust = {name: 0.5 for name in body.segments}
        best = float("inf")
        for _ in range(5):
            corrector = HingeHeadingCorrector(hinges, aid="auto")
            start = time.thread_time()
            for pose in poses:
                corrector.correct(pose, 1.0 / rate_hz, trust)
            best = min(best, time.thread_time() - start)
        print(f"{body_name} ({len(hinges)} hinges) at {rate_hz:.0f} poses/s: "
              f"{best / POSES * 1e6:.1f} us a pose")


if __name__ == "__main__":
    main()
