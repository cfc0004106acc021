"""Before / after in one run: ``mocap bench speed --compare-with TREE``.

TREE is another work tree of this repository (``git worktree add /tmp/base COMMIT``).
Each case runs with this tree's server and with TREE's, alternating (this, TREE, TREE,
this, ... for ``--rounds``), so both sides see the same load of a shared machine; the
simulator and the clients are this tree's on both sides (only the server differs: it
imports ``ahrs_mocap`` from TREE, :func:`server.bench.end_to_end.tree_overlay`). The
figures of a side pool the frames of all its runs.
"""

from __future__ import annotations

import subprocess
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ahrs_mocap.server.bench.end_to_end import percentiles_ms

Say = Callable[[str], None]
#: ``_run_case(nodes, rate, duration, args, say, tree=..., keep=...)`` of speed.py.
RunCase = Callable[..., dict[str, Any]]


@dataclass(frozen=True, slots=True)
class PooledSide:
    """One side of a comparison: every run of one tree for one case pooled (ms, %)."""

    tree: str  # "this" or the other tree's path
    commit: str
    runs: int
    frames: int
    latency_ms: dict[str, float]
    display_latency_ms: dict[str, float]
    frames_lost: int
    frames_unmatched: int
    server_cpu_percent: float  # mean of the runs
    server_cpu_us_per_sample: float
    load_averages: list[float]  # 1-minute load at the end of each run


def commit_of(tree: Path | None) -> str:
    """Short commit of a work tree (this one when None), "+changes" when it has some."""
    where = ["-C", str(tree)] if tree is not None else []
    try:
        head = subprocess.run(["git", *where, "rev-parse", "--short", "HEAD"], check=True,
                              capture_output=True, text=True).stdout.strip()
        dirty = subprocess.run(["git", *where, "status", "--porcelain", "--untracked-files=no"],
                               check=True, capture_output=True, text=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "?"
    return head + ("+changes" if dirty else "")


def pool(results: list[Any], *, tree: str, commit: str) -> PooledSide:
    """Pool the :class:`~server.bench.end_to_end.CaseResult` runs of one side."""
    matched = [r.matched_ns for r in results]
    display = [r.display_ns for r in results]
    return PooledSide(
        tree=tree, commit=commit, runs=len(results),
        frames=int(sum(len(m) for m in matched)),
        latency_ms=percentiles_ms(np.concatenate(matched) if matched else np.zeros(0)),
        display_latency_ms=percentiles_ms(np.concatenate(display) if display else np.zeros(0)),
        frames_lost=sum(r.frames_lost_server for r in results),
        frames_unmatched=sum(r.frames_unmatched for r in results),
        server_cpu_percent=round(float(np.mean([r.server["cpu_percent"] for r in results]))
                                 if results else 0.0, 1),
        server_cpu_us_per_sample=round(float(np.mean(
            [r.server_cpu_us_per_sample for r in results])) if results else 0.0, 1),
        load_averages=[r.load_average[0] for r in results])


def run_compare(cases: list[tuple[int, int]], duration: float, args: Any, say: Say,
                run_case: RunCase) -> list[dict[str, Any]]:
    """Every case with both trees, alternating; per case its runs and both pooled sides."""
    other = Path(args.compare_with).resolve()
    commits = {"this": commit_of(None), "other": commit_of(other)}
    out: list[dict[str, Any]] = []
    for nodes, rate in cases:
        kept: dict[str, list[Any]] = {"this": [], "other": []}
        runs: list[dict[str, Any]] = []
        for k in range(max(1, args.rounds)):
            order: list[Path | None] = [None, other] if k % 2 == 0 else [other, None]
            for tree in order:
                side = "this" if tree is None else "other"
                say(f"{nodes}x{rate}: round {k + 1}, {side} tree ({commits[side]})")
                d = run_case(nodes, rate, duration, args, say, tree=tree, keep=kept[side])
                d["tree"] = side
                runs.append(d)
        out.append({
            "label": f"{nodes}x{rate}", "nodes": nodes, "rate_hz": rate, "runs": runs,
            "this": asdict(pool(kept["this"], tree="this", commit=commits["this"])),
            "other": asdict(pool(kept["other"], tree=str(other), commit=commits["other"])),
        })
    return out


def _f(value: Any, spec: str = ".1f") -> str:
    return "-" if value is None else format(value, spec)


def table(compared: list[dict[str, Any]]) -> str:
    """The side-by-side table: each case, this tree's pooled figures above the other's."""
    lines = ["Side by side (the frames of every run of a tree pooled; latency ms; display = "
             "the default /ws/pose stream, 60 Hz; load = 1-minute load average after each "
             "run)",
             f"{'case':<9}{'tree':<22}{'runs':>5}{'p50':>7}{'p95':>7}{'p99':>7}{'max':>7}"
             f"{'disp p50':>9}{'disp p95':>9}{'lost':>6}{'unm.':>6}{'srv CPU%':>9}"
             f"{'us/smp':>8}  load"]
    for case in compared:
        for key in ("this", "other"):
            side = case[key]
            lat, disp = side["latency_ms"], side["display_latency_ms"]
            name = ("this " if key == "this" else "base ") + side["commit"]
            lines.append(
                f"{case['label']:<9}{name:<22}{side['runs']:>5}{_f(lat.get('p50')):>7}"
                f"{_f(lat.get('p95')):>7}{_f(lat.get('p99')):>7}{_f(lat.get('max')):>7}"
                f"{_f(disp.get('p50')):>9}{_f(disp.get('p95')):>9}{side['frames_lost']:>6}"
                f"{side['frames_unmatched']:>6}{side['server_cpu_percent']:>9.1f}"
                f"{side['server_cpu_us_per_sample']:>8.0f}  "
                + " ".join(f"{x:.1f}" for x in side["load_averages"]))
    return "\n".join(lines)
