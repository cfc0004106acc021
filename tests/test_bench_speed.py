"""``mocap bench speed`` machinery: case parsing, frame/pose matching, filter cost, the
profile summary, and a short end-to-end run (structure only; no timed assertions)."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest

from ahrs_mocap.server.bench.end_to_end import CaseSettings, run_case
from ahrs_mocap.server.bench.filter_cost import measure_all, synthetic_data
from ahrs_mocap.server.bench.latency_client import PoseLog, match_latencies, unwrap16
from ahrs_mocap.server.bench.profile_summary import stage_of, summarize
from ahrs_mocap.server.bench.pty_writer import RECORD, RECORD_DTYPE, read_log
from ahrs_mocap.server.bench.speed import goals, parse_cases
from ahrs_mocap.server.bench.stage_profile import STAGES


def test_parse_cases() -> None:
    assert parse_cases("5x100, 17X240") == [(5, 100), (17, 240)]
    for bad in ("", "5", "5x", "x100", "0x100", "5x1000", "ax100"):
        with pytest.raises(ValueError):
            parse_cases(bad)


def test_unwrap16_crosses_the_wrap() -> None:
    raw = np.array([65534, 65535, 0, 1, 3], dtype=np.uint16)
    assert unwrap16(raw).tolist() == [65534, 65535, 65536, 65537, 65539]


def _records(rows: list[tuple[int, int, int, int, int]]) -> np.ndarray:
    return np.frombuffer(b"".join(RECORD.pack(*r) for r in rows), dtype=RECORD_DTYPE)


def _pose(seq: int, nodes: dict[str, tuple[int, int]]) -> str:
    return json.dumps({"seq": seq, "nodes": {n: {"seq": s, "node_time_us": t}
                                             for n, (s, t) in nodes.items()}})


def test_match_latencies_first_pose_at_or_past_the_frame() -> None:
    # node "a" wraps its wire counter; the server unwrapped from a first seq of 65535,
    # the log from 65534 (it wrote one frame before the server read)
    rows = [(0, 65534, 1000, 100, 90), (0, 65535, 2000, 200, 190), (0, 0, 3000, 300, 290),
            (0, 1, 4000, 400, 390), (1, 7, 5000, 150, 140)]
    log = PoseLog()
    log.add(250, _pose(1, {"a": (65535, 2000), "b": (7, 5000)}))
    log.add(450, _pose(2, {"a": (65537, 4000), "b": (7, 5000)}))  # skips seq 65536
    matches = match_latencies(_records(rows), ["a", "b"], log, window_ns=(150, 400))
    a, b = matches
    assert a.name == "a" and b.name == "b"
    assert a.write_ns.tolist() == [200, 300, 400]
    # 65535 in the pose at 250; 65536 and 65537 first included by the pose at 450
    assert a.latency_ns.tolist() == [50, 150, 50] and a.included.all()
    assert a.exact_matches == 2 and a.exact_time_ok
    assert b.latency_ns.tolist() == [100]


def test_match_latencies_server_unwrapped_after_the_wrap() -> None:
    # the server read its first frame after the wrap (raw 1 -> seq 1), the log holds
    # frames from before it (unwrapped 65537): they differ by 65536
    rows = [(0, 65535, 1000, 100, 90), (0, 0, 2000, 200, 190), (0, 1, 3000, 300, 290)]
    log = PoseLog()
    log.add(350, _pose(1, {"a": (1, 3000)}))
    (a,) = match_latencies(_records(rows), ["a"], log, window_ns=(250, 400))
    assert a.latency_ns.tolist() == [50]
    assert a.exact_matches == 1 and a.exact_time_ok


def test_match_latencies_frame_never_in_a_pose() -> None:
    rows = [(0, 10, 1000, 100, 90), (0, 11, 2000, 200, 190)]
    log = PoseLog()
    log.add(150, _pose(1, {"a": (10, 1000)}))
    (a,) = match_latencies(_records(rows), ["a"], log, window_ns=(0, 1000))
    assert a.included.tolist() == [True, False]
    assert a.latency_ns[0] == 50


def test_match_latencies_pose_stamped_before_the_write_time() -> None:
    # a preempted writer may stamp a frame after the pose holding it arrived: the frame
    # is still included (latency <= 0), not lost
    rows = [(0, 10, 1000, 200, 90)]
    log = PoseLog()
    log.add(150, _pose(1, {"a": (10, 1000)}))
    (a,) = match_latencies(_records(rows), ["a"], log, window_ns=(0, 1000))
    assert a.included.tolist() == [True] and a.latency_ns.tolist() == [-50]


def test_match_latencies_detects_misaligned_times() -> None:
    rows = [(0, 10, 1000, 100, 90)]
    log = PoseLog()
    log.add(150, _pose(1, {"a": (10, 999)}))
    (a,) = match_latencies(_records(rows), ["a"], log, window_ns=(0, 1000))
    assert not a.exact_time_ok


def test_filter_cost_structure() -> None:
    data = synthetic_data(samples=150)
    assert data.gyr.shape == data.acc.shape == data.mag.shape == (150, 3)
    assert np.all(np.isfinite(data.mag))
    costs = measure_all(data, presets=["paper"], min_time_s=0.001, repeats=1)
    by_name = {c.name: c for c in costs}
    paper = by_name["paper"]
    assert paper.kind == "preset" and paper.online_us is not None and paper.online_us > 0
    assert 0 < paper.online_samples <= 150 and 0 < paper.batch_samples <= 150
    assert paper.batch_samples_per_s is not None and paper.batch_samples_per_s > 0
    # the reference filter beside ours (vqf is a test dependency, pyproject [test])
    assert by_name["vqf"].kind == "vqf" and by_name["vqf"].batch_samples == 150


def test_profile_summary_stages(tmp_path: Path) -> None:
    lines = [
        "_bootstrap (threading.py:1002);run (threading.py:982);"
        "_process_loop (/r/server/runtime.py:10);update (/r/fusion/robust_filter.py:5);"
        "dot (/v/site-packages/numpy/core.py:1) 30",
        "_bootstrap (threading.py:1002);run (threading.py:982);"
        "_process_loop (/r/server/runtime.py:10) 10",
        "main (/r/x.py:1);to_json (/r/server/pose_publisher.py:40);"
        "encode (/usr/lib/python3.11/json/encoder.py:200) 60",
    ]
    path = tmp_path / "p.txt"
    path.write_text("\n".join(lines) + "\n")
    summary = summarize(path)
    assert summary.samples == 100
    stages = dict(summary.stages)
    assert stages == {"json encoding (/ws/pose)": 60.0, "filter": 30.0,
                      "runtime (queue, dispatch)": 10.0}
    assert dict(summary.threads)["_process_loop (server/runtime.py)"] == 40.0
    assert stage_of(["f (/x/unknown.py:1)"]) == "other"


def test_goals_lines() -> None:
    def case(nodes: int, rate: int, p50: float, p99: float, **extra: object) -> dict:
        return {"nodes": nodes, "rate_hz": rate, "label": f"{nodes}x{rate}",
                "latency_ms": {"p50": p50, "p99": p99}, "frames_lost_server": 0,
                "frames_unmatched": 0, "zero_loss": True, "load_average": [2.0], **extra}

    report = {"end_to_end": [case(5, 100, 1.2, 3.5), case(17, 240, 3.0, 7.0),
                             case(64, 100, 4.0, 12.0, record=True),
                             case(5, 100, 9.0, 30.0, outputs=True),
                             case(5, 100, 9.0, 30.0, tree="other")],
              "find_max": {"max_nodes": 70, "rate_hz": 100}}
    lines = goals(report)
    assert lines[0] == ("5x100: p50 <= 1.5 ms: 1.2 met; p99 <= 4 ms: 3.5 met (load 2.0)")
    assert "p99 <= 6 ms: 7.0 NOT met" in lines[1] and "zero loss" in lines[1]
    assert lines[2].startswith("64x100 recording: p99 <= 20 ms: 12.0 met")
    assert lines[3].startswith("5x100 with LSL and VMC: p99 <= 20 ms: 30.0 NOT met")
    # the other tree's runs of a comparison are not judged
    assert len(lines) == 5
    assert lines[4].startswith(">= 64 nodes") and lines[4].endswith(" met")


@pytest.mark.timeout(120)
def test_end_to_end_smoke(tmp_path: Path) -> None:
    settings = CaseSettings(nodes=2, rate_hz=50, duration_s=2.0, warmup_s=0.5, tpose=False,
                            stage_trace=True)
    result = run_case(settings, keep_dir=tmp_path)
    d = result.to_dict()
    for key in ("latency_ms", "frames_lost_server", "frames_unmatched", "server",
                "simulator", "client", "poses_per_s", "simulator_lag_ms"):
        assert key in d
    for who in ("server", "simulator"):
        # both processes worked through the case (two nodes at 50 Hz for 2 s)
        assert d[who]["rss_mib_peak"] > 0 and d[who]["cpu_percent"] > 0, (who, d[who])
    # frames written in the window were matched to received poses, by seq
    assert result.frames_written > 0
    assert result.frames_matched + result.frames_unmatched == result.frames_written
    assert result.frames_matched > 0
    assert result.seq_alignment_ok
    assert set(result.latency_ms) == {"p50", "p95", "p99", "max", "mean"}
    assert result.latency_ms["p50"] <= result.latency_ms["p99"] <= result.latency_ms["max"]
    # the default-rate stream was read beside it
    assert result.display_poses_per_s > 0 and result.display_latency_ms["p50"] > 0
    # --profile: the server's stage trace covers the frames, stage by stage
    stages = {s["stage"]: s for s in d["stages"]["stages"]}
    assert d["stages"]["frames"] >= 0.9 * result.frames_matched
    assert list(stages) == [*STAGES, "total"]
    assert stages["total"]["p50"] == pytest.approx(result.latency_ms["p50"], abs=1.0)
    # the server's threads by their names, the pipeline and the port reader at work
    threads = {t["name"]: t for t in d["server_threads"]}
    for name in ("mocap-pipeline", "port-reader"):
        assert threads[name]["cpu_percent"] > 0.0, d["server_threads"]
    # the simulator's log holds both nodes' sample frames
    records = read_log(tmp_path / "frames.log")
    assert set(np.unique(records["node"]).tolist()) == {0, 1}
    assert np.all(records["write_ns"] >= records["due_ns"] - 5_000_000)


def test_profile_path_that_is_a_file_is_refused_before_anything_runs(tmp_path: Path,
                                                                     capsys) -> None:
    import argparse

    from ahrs_mocap.server.bench.speed import add_arguments, run

    parser = argparse.ArgumentParser()
    add_arguments(parser)
    not_a_folder = tmp_path / "profile.txt"
    not_a_folder.write_text("keep me")
    args = parser.parse_args(["--skip-e2e", "--py-spy", str(not_a_folder)])
    assert run(args) == 2
    assert "is not a folder" in capsys.readouterr().err
    assert not_a_folder.read_text() == "keep me"


@pytest.mark.timeout(180)
def test_end_to_end_with_both_outputs_read(tmp_path: Path) -> None:
    """``--outputs``: the server runs --lsl and --vmc; the bench's inlet and socket read them
    (LSL stays on this machine: LSLAPICFG from conftest, kept by loopback_lsl_config)."""
    import os

    from ahrs_mocap.server.bench.output_receivers import loopback_lsl_config
    from ahrs_mocap.server.bench.speed import outputs_line

    assert loopback_lsl_config() == os.environ["LSLAPICFG"]
    settings = CaseSettings(nodes=2, rate_hz=50, duration_s=2.0, warmup_s=0.5, tpose=False,
                            outputs=True)
    result = run_case(settings, keep_dir=tmp_path)
    o = result.outputs
    assert o is not None and o["lsl_samples"] > 0 and o["vmc_bundles"] > 0
    assert 0 <= o["lsl_age_ms"]["p50"] <= o["lsl_age_ms"]["p99"] <= o["lsl_age_ms"]["max"]
    server = {x["name"]: x for x in o["server"]}
    assert server["lsl"]["state"] == server["vmc"]["state"] == "running"
    assert server["lsl_raw"]["state"] == "off"
    assert server["vmc"]["sent"] >= o["vmc_bundles"] > 0
    line = outputs_line(o)
    assert "LSL" in line and "VMC" in line and "lsl: running" in line


def test_tree_overlay_imports_the_other_tree(tmp_path: Path) -> None:
    """--compare-with: the server imports ahrs_mocap from the other work tree."""
    import subprocess
    import sys

    from ahrs_mocap.server.bench.case_processes import tree_overlay

    tree = tmp_path / "tree"
    for d in ("fusion", "assets", "web"):
        (tree / d).mkdir(parents=True)
    (tree / "server").mkdir()
    (tree / "server" / "cli.py").write_text("WHERE = 'the other tree'\n")
    overlay = tree_overlay(tree, tmp_path / "work")
    out = subprocess.run(
        [sys.executable, "-c", "import ahrs_mocap.server.cli as c; print(c.WHERE)"],
        env={**os.environ, "PYTHONPATH": str(overlay)}, capture_output=True, text=True,
        check=True, cwd=tmp_path)
    assert out.stdout.strip() == "the other tree"
    with pytest.raises(ValueError, match="not a work tree"):
        tree_overlay(tmp_path / "work", tmp_path / "work2")
