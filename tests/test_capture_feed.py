"""The T-pose captures' feed: kept outputs fed ahead in idle slices (CaptureFeed.digest)
leave the captures exactly as feeding them all at the next ask would."""

from __future__ import annotations

import numpy as np

from ahrs_mocap.fusion import quaternion as quat
from ahrs_mocap.server.services.capture_feed import ASKED_RECENTLY_S, CaptureFeed

SEGMENT_OF = {"chest": "lower_chest", "arm": "right_upper_arm", "shank": "right_shank"}


def _outputs(start_s: float, seconds: float, rate_hz: float = 100.0):
    rng = np.random.default_rng(int(start_s * 10))
    for k in range(int(seconds * rate_hz)):
        t = start_s + k / rate_hz
        for name in SEGMENT_OF:
            yield name, t, quat.normalize(rng.normal(size=4)), rng.normal(scale=0.1, size=3)


def _histories(feed: CaptureFeed) -> list[tuple[str, list[float], np.ndarray]]:
    tpose, lean = feed.captures()
    out = []
    for capture in (tpose, lean):
        for node, history in sorted(capture._history.items()):
            out.append((node, list(history.times), np.array(history.quats)))
    return out


def test_digest_feeds_ahead_only_while_asked_and_matches_feeding_at_the_ask() -> None:
    ahead, at_once = CaptureFeed(SEGMENT_OF), CaptureFeed(SEGMENT_OF)
    for feed in (ahead, at_once):
        for output in _outputs(0.0, 1.0):
            feed.append(*output)
        feed.captures()  # asked: feeding ahead starts
    for output in _outputs(1.0, 0.5):
        for feed in (ahead, at_once):
            feed.append(*output)
    slices = 1
    while ahead.digest(max_outputs=4):  # 150 outputs, 4 a slice
        slices += 1
    assert slices == 38 and len(ahead._feed) == 0 and len(at_once._feed) == 150
    got, expected = _histories(ahead), _histories(at_once)
    assert [(n, t) for n, t, _ in got] == [(n, t) for n, t, _ in expected]
    for (_, _, q_got), (_, _, q_expected) in zip(got, expected, strict=True):
        np.testing.assert_array_equal(q_got, q_expected)
    # not asked for longer than ASKED_RECENTLY_S: the outputs wait for the next ask
    for output in _outputs(1.5, ASKED_RECENTLY_S + 0.5):
        ahead.append(*output)
    assert ahead.digest(max_outputs=10_000) is False
    assert len(ahead._feed) == 3 * int((ASKED_RECENTLY_S + 0.5) * 100)
