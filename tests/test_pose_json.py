"""The ``/ws/pose`` message text (``PoseSnapshot.to_json``, msgspec's encoder): the same
message as the standard library's JSON of ``to_dict()``, valid JSON where that one is not
(NaN), numpy values written as numbers, and a shared truth spliced in unchanged."""

from __future__ import annotations

import json

import numpy as np
import pytest

from ahrs_mocap.fusion import quaternion as quat
from ahrs_mocap.fusion.body import preset
from ahrs_mocap.fusion.pose import solve_pose
from ahrs_mocap.server.pose_publisher import PoseSnapshot, SharedJson, compact_json


def _strict_loads(text: str) -> object:
    """``json.loads`` that refuses NaN and infinities, as ``JSON.parse`` in a browser."""
    def refuse(constant: str) -> object:
        raise ValueError(f"not JSON: {constant}")
    return json.loads(text, parse_constant=refuse)


def test_the_pose_message_is_the_dict_the_standard_library_would_write() -> None:
    body = preset("full_body")
    rng = np.random.default_rng(3)
    q = {segment: quat.normalize(rng.normal(size=4)) for segment in body.segments}
    snapshot = PoseSnapshot(seq=7, t=12.3456789, pose=solve_pose(body, q),
                            nodes={"a": {"seq": 3, "node_time_us": 1_000_000}})
    text = snapshot.to_json()
    assert snapshot.to_json() is text  # encoded once for every client
    assert " " not in text  # compact
    assert _strict_loads(text) == json.loads(json.dumps(snapshot.to_dict()))
    assert len(_strict_loads(text)["segments"]) == len(body.segments)


def test_nan_numpy_and_the_shared_truth() -> None:
    assert _strict_loads(compact_json({"x": float("nan"), "y": float("inf")})) == {
        "x": None, "y": None}
    assert compact_json({"f": np.float64(0.25), "i": np.int64(3), "a": np.arange(2.0)}) == (
        '{"f":0.25,"i":3,"a":[0.0,1.0]}')
    with pytest.raises(TypeError, match="cannot encode object"):
        compact_json({"o": object()})
    truth = SharedJson({"segments": {"pelvis": {"q_person": [1.0, 0.0, 0.0, 0.0]}}})
    snapshot = PoseSnapshot(seq=1, t=0.0, pose=None, nodes={}, truth=truth)
    message = _strict_loads(snapshot.to_json())
    assert isinstance(message, dict) and message["truth"] == dict(truth)
    assert snapshot.to_json().endswith(truth.json() + "}")
