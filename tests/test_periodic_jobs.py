"""The scene's periodic jobs: viewer-only jobs wait for a browser, the others never do."""

from __future__ import annotations

import threading

import pytest
from polling import wait_for

from ahrs_mocap.server.scene.periodic_jobs import PeriodicJob, PeriodicJobs


def test_viewer_only_jobs_run_only_while_somebody_watches() -> None:
    watched = threading.Event()
    runs = {"always": 0, "viewers": 0}

    def always() -> None:
        runs["always"] += 1

    def viewers() -> None:
        runs["viewers"] += 1

    jobs = PeriodicJobs([PeriodicJob(0.01, always), PeriodicJob(0.01, viewers, viewers_only=True)],
                        name="test-jobs", is_watched=watched.is_set)
    jobs.start()
    try:
        assert wait_for(lambda: runs["always"] >= 10, timeout_s=20.0)
        assert runs["viewers"] == 0
        watched.set()
        assert wait_for(lambda: runs["viewers"] >= 3, timeout_s=20.0)
        watched.clear()
        stopped_at = runs["viewers"]
        seen = runs["always"]
        assert wait_for(lambda: runs["always"] >= seen + 10, timeout_s=20.0)
        # at most the one run that was under way when the viewer left
        assert runs["viewers"] <= stopped_at + 1
    finally:
        jobs.stop()


def test_a_failing_job_or_watch_does_not_stop_the_others() -> None:
    runs: list[str] = []

    def broken() -> None:
        raise RuntimeError("boom")

    def broken_watch() -> bool:
        raise RuntimeError("no answer")

    jobs = PeriodicJobs([PeriodicJob(0.01, broken), PeriodicJob(0.01, lambda: runs.append("x"),
                                                                viewers_only=True)],
                        name="test-jobs", is_watched=broken_watch)
    jobs.start()
    try:  # a watch that fails counts as watched: the panels keep their refresh
        assert wait_for(lambda: len(runs) >= 3, timeout_s=20.0)
    finally:
        jobs.stop()


def test_periods_must_be_positive() -> None:
    with pytest.raises(ValueError, match="> 0 s"):
        PeriodicJobs([PeriodicJob(0.0, lambda: None)], name="test-jobs")
