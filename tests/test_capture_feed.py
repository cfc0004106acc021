"""The T-pose captures' feed: kept outputs fed ahead in idle slices (CaptureFeed.digest)
leave the captures exactly as feeding them all at the next ask would."""

from __future__ import annotations

import numpy as np

from ahrs_mocap.fusion import quaternion as quat
from ahrs_mocap.server.services.capture_feed import ASKED_RECENTLY_S, MIN_INTERVAL_S, CaptureFeed

SEGMENT_OF = {"chest": "lower_chest", "arm": "right_upper_arm", "shank": "right_shank"}


def _outputs(start_s: float, seconds: float, rate_hz: float = 100.0):
    rng = np.random.default_rng(int(start_s * 10))
    for k in range(int(seconds * rate_hz)):
        t = start_s + k / rate_hz
        for name in SEGMENT_OF:
            yield name, t, quat.normalize(rng.normal(size=4)), rng.normal(scale=0.1, size=3)


def _histories(feed: CaptureFeed) -> list[tuple[str, list[float], np.ndarray]]:
    tpose, lean = feed.tpose(), feed.lean()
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
        feed.tpose(), feed.lean()  # asked: feeding ahead starts
    for output in _outputs(1.0, 0.5):
        for feed in (ahead, at_once):
            feed.append(*output)
    slices = 1
    while ahead.digest(max_outputs=4):  # 150 outputs, 4 a slice
        slices += 1
    assert slices == 38 and len(ahead._tpose.outputs) == len(ahead._lean.outputs) == 0
    assert len(at_once._tpose.outputs) == 150 and len(at_once._lean.outputs) == 50
    got, expected = _histories(ahead), _histories(at_once)
    assert [(n, t) for n, t, _ in got] == [(n, t) for n, t, _ in expected]
    for (_, _, q_got), (_, _, q_expected) in zip(got, expected, strict=True):
        np.testing.assert_array_equal(q_got, q_expected)
    # not asked for longer than ASKED_RECENTLY_S: the outputs wait for the next ask
    for output in _outputs(1.5, ASKED_RECENTLY_S + 0.5):
        ahead.append(*output)
    assert ahead.digest(max_outputs=10_000) is False
    assert len(ahead._tpose.outputs) == 3 * int((ASKED_RECENTLY_S + 0.5) * 100)


def test_a_fast_node_is_kept_at_most_every_min_interval() -> None:
    """240 Hz outputs are kept every other one (120 a second), 100 Hz ones all; a node's
    time that goes back (a restarted clock) is kept; each node keeps to its own last."""
    assert MIN_INTERVAL_S == 0.008
    fast, slow = CaptureFeed(SEGMENT_OF), CaptureFeed(SEGMENT_OF)
    for output in _outputs(0.0, 1.0, rate_hz=240.0):
        fast.append(*output)
    for output in _outputs(0.0, 1.0, rate_hz=100.0):
        slow.append(*output)
    assert len(fast._tpose.outputs) == 3 * 120 and len(slow._tpose.outputs) == 3 * 100
    kept = [t for name, t, _, _ in fast._tpose.outputs if name == "arm"]
    assert len(kept) == 120 and np.allclose(np.diff(kept), 2 / 240.0)
    q = quat.normalize(np.array([1.0, 0.0, 0.0, 0.0]))
    fast.append("arm", 0.5, q, None)  # back in time: kept
    fast.append("arm", 0.503, q, None)  # 3 ms later: not
    fast.append("chest", 238 / 240 + 0.005, q, None)  # 5 ms after the chest's last: not
    fast.append("chest", 1.0, q, None)  # 8.3 ms after it: kept
    assert [(n, t) for n, t, _, _ in list(fast._tpose.outputs)[-2:]] == [("arm", 0.5),
                                                                     ("chest", 1.0)]
    tpose = fast.tpose()
    assert len(tpose._history["arm"].times) > 0


def test_asking_the_lean_feeds_the_trunk_only_and_the_tpose_catches_up_when_asked() -> None:
    """The check of a capture asks for the lean every 0.2 s: that feeds the trunk nodes'
    lean capture only; the T-pose capture, asked later, holds what feeding every output
    at once would have left (its outputs are kept for CAPTURE_FEED_S)."""
    asked, at_once = CaptureFeed(SEGMENT_OF), CaptureFeed(SEGMENT_OF)
    for output in _outputs(0.0, 2.0):
        for feed in (asked, at_once):
            feed.append(*output)
        if output[0] == "shank" and round(output[1] * 100) % 20 == 0:
            asked.lean()  # every 0.2 s
            while asked.digest(max_outputs=10):
                pass
    lean = asked._lean.capture
    assert set(lean._history) == {"chest"} and len(lean._history["chest"].times) > 0
    assert len(asked._tpose.capture._history["arm"].times) == 0  # never asked: not fed
    assert len(asked._tpose.outputs) == 3 * 200
    got, expected = _histories(asked), _histories(at_once)
    assert [(n, t) for n, t, _ in got] == [(n, t) for n, t, _ in expected]
    for (_, _, q_got), (_, _, q_expected) in zip(got, expected, strict=True):
        np.testing.assert_array_equal(q_got, q_expected)
