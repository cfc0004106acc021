"""When the pose service solves a pose (server/services/pose.py), on a simulated clock:
once per complete instant of the nodes, a sample waiting at most ``1 / pose_rate_hz`` for
the others, nodes gone quiet no longer waited for, samples first while a backlog lasts."""

from __future__ import annotations

from pathlib import Path

import pytest
from fake_clock import FakeClock

from ahrs_mocap.server.runtime import Runtime
from ahrs_mocap.server.services.pose import ACTIVE_S, MAX_POSE_AGE_S, PoseService
from ahrs_mocap.server.settings import ServeSettings
from ahrs_mocap.server.subject import RealSubject


@pytest.fixture
def setup(tmp_path: Path) -> tuple[PoseService, FakeClock, list[str]]:
    runtime = Runtime(ServeSettings(data_dir=tmp_path))  # not started: nothing runs
    clock = FakeClock()
    poses = PoseService(runtime.publisher, body=runtime.body, nodes=runtime.nodes,
                        body_calibration=runtime.body_calibration, subject=RealSubject(),
                        now=clock, started_at=0.0, clock=clock)
    return poses, clock, runtime.nodes.names()


def instant(poses: PoseService, clock: FakeClock, names: list[str]) -> int:
    """Samples of ``names`` 10 ms after the last instant; the seq after publish_if_due."""
    clock.now += 0.01
    for name in names:
        poses.changed(node=name)
    poses.publish_if_due(backlog=False)
    return poses.snapshot().seq


def test_one_pose_per_complete_instant(setup: tuple[PoseService, FakeClock, list[str]]) -> None:
    poses, clock, names = setup
    assert len(names) == 5 and poses.due_in() is None
    assert instant(poses, clock, names) == 1  # every node at once: one pose
    assert instant(poses, clock, names) == 2
    # four of five: the instant is not complete, the pose waits for the fifth
    assert instant(poses, clock, names[:4]) == 2
    assert poses.due_in() == pytest.approx(1.0 / poses.pose_rate_hz)
    clock.now += 0.0003
    poses.publish_if_due(backlog=False)
    assert poses.snapshot().seq == 2
    poses.changed(node=names[4])
    assert poses.due_in() == 0.0
    poses.publish_if_due(backlog=False)
    assert poses.snapshot().seq == 3


def test_a_sample_waits_at_most_one_pose_period(
        setup: tuple[PoseService, FakeClock, list[str]]) -> None:
    poses, clock, names = setup
    instant(poses, clock, names)
    seq = instant(poses, clock, names[:4])  # the fifth has gone quiet
    clock.now += 1.0 / poses.pose_rate_hz - 1e-6
    poses.publish_if_due(backlog=False)
    assert poses.snapshot().seq == seq
    clock.now += 2e-6
    assert poses.due_in() == 0.0
    poses.publish_if_due(backlog=False)
    assert poses.snapshot().seq == seq + 1
    # once it has been quiet for ACTIVE_S, the four complete an instant on their own
    for _ in range(int(ACTIVE_S / 0.01) + 2):
        clock.now += 0.01
        for name in names[:4]:
            poses.changed(node=name)
        clock.now += 0.01
        poses.publish_if_due(backlog=False)
    before = poses.snapshot().seq
    assert instant(poses, clock, names[:4]) == before + 1


def test_at_once_and_backlog(setup: tuple[PoseService, FakeClock, list[str]]) -> None:
    poses, clock, names = setup
    instant(poses, clock, names)
    seq = instant(poses, clock, names[:1])
    poses.changed(at_once=True)  # a calibration changed: no waiting for the instant
    poses.publish_if_due(backlog=False)
    assert poses.snapshot().seq == seq + 1
    # samples still queued: they come first while the last pose is recent
    clock.now += 0.01
    for name in names:
        poses.changed(node=name)
    poses.publish_if_due(backlog=True)
    assert poses.snapshot().seq == seq + 1
    clock.now += MAX_POSE_AGE_S
    poses.publish_if_due(backlog=True)
    assert poses.snapshot().seq == seq + 2
