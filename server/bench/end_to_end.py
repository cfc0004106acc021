"""One end-to-end case of ``mocap bench speed``: N pty nodes at R Hz into ``mocap serve``.

Three processes on this machine:

1. the simulator (:mod:`server.bench.pty_writer`: ``mocap simulate``'s pty nodes, raw
   mode, plus a log of when each sample frame was written);
2. ``mocap serve --node NAME=PATH ...`` on a free port of 127.0.0.1, default filter,
   ``--data-dir`` in a temporary directory, body ``five_node`` up to 5 nodes and
   ``full_body`` beyond (nodes beyond the body's segments are spare nodes);
3. this process: a ``/ws/pose?rate=0`` client (:mod:`server.bench.latency_client`) and
   the CPU / memory sampling (:mod:`server.bench.process_stats`).

Sequence: start the simulator, start the server, wait until every node is connected,
capture the T-pose during the simulated person's still T-pose (so the pose solver runs
as in use; heading "north"), connect the client, warm up, then measure for
``duration_s``: latencies of the frames written in that window, frames lost (the server's
``frames_lost`` of ``/api/nodes``, the change over the window; and frames never included
in a received pose), CPU and RSS of the server and of the simulator.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import tempfile
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ahrs_mocap.server.bench.case_processes import (
    STAGE_TRACE,
    CaseSettings,
    capture_tpose,
    get_json,
    post_json,
    start_server,
    start_simulator,
    stop_process,
    wait_connected,
)
from ahrs_mocap.server.bench.latency_client import PoseLog, PoseStreamClient, match_latencies
from ahrs_mocap.server.bench.process_stats import ProcessSampler, ProcessStats
from ahrs_mocap.server.bench.pty_writer import read_log
from ahrs_mocap.server.bench.thread_cpu import ThreadCpu

Progress = Callable[[str], None]

#: Seconds to wait for the server to connect every node.
CONNECT_TIMEOUT_S = 30.0
#: After the window, the client keeps receiving this long (frames written at its end).
GRACE_S = 3.0


@dataclass(slots=True)
class CaseResult:
    """Figures of one case (latencies ms; CPU % of one core; RSS MiB)."""

    nodes: int
    rate_hz: int
    duration_s: float
    record: bool
    body: str
    filter: str
    frames_expected: int  # nodes * rate * window
    frames_written: int  # sample frames the simulator wrote in the window
    frames_matched: int  # of those, included in a received pose
    frames_unmatched: int  # never included in a received pose (seq matching)
    frames_lost_server: int  # /api/nodes frames_lost, change over the window
    frames_corrupt_server: int
    reconnects_server: int  # /api/nodes reconnects, change over the window
    unmatched_at_s: list[str]  # up to 10 unmatched frames: "node@seconds into the window"
    samples_processed: int  # by the server's pipelines in the window (/api/nodes samples)
    server_cpu_us_per_sample: float  # server CPU time / samples processed
    simulator_cpu_us_per_frame: float  # simulator CPU time / sample frames written
    latency_ms: dict[str, float]  # p50, p95, p99, max, mean
    simulator_lag_ms: dict[str, float]  # write time - sample instant: p50, p99, max
    poses_per_s: float
    pose_message_bytes: float  # mean size of one /ws/pose message
    server: dict[str, float]
    simulator: dict[str, float]
    client: dict[str, float]
    tpose: str  # "captured", or why not
    seq_alignment_ok: bool
    load_average: list[float]
    #: The default ``/ws/pose`` stream (display rate, 60 Hz) read beside the rate-0 one:
    #: latency of each frame to the first display message holding it.
    display_latency_ms: dict[str, float] = field(default_factory=dict)
    display_poses_per_s: float = 0.0
    profiles: dict[str, str] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)
    outputs: dict[str, Any] | None = None  # output_receivers.OutputFigures, when on
    stages: dict[str, Any] | None = None  # stage_profile.StageProfile, with stage_trace
    #: CPU of the server's threads in the window, by name, busiest first
    #: (thread_cpu.ThreadShare as dicts; the helper processes are not in it)
    server_threads: list[dict[str, Any]] = field(default_factory=list)
    tree: str = ""  # the server's work tree ("" = this one)
    #: Raw latencies (ns) of the matched frames, rate-0 and display, for pooling runs
    #: (not in to_dict).
    matched_ns: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64),
                                   repr=False)
    display_ns: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64),
                                   repr=False)

    @property
    def label(self) -> str:
        return f"{self.nodes}x{self.rate_hz}"

    @property
    def zero_loss(self) -> bool:
        return (self.frames_lost_server == 0 and self.frames_unmatched == 0
                and self.frames_written > 0)

    def passes(self, *, p99_ms: float) -> bool:
        """Zero loss and p99 latency within ``p99_ms``."""
        return self.zero_loss and self.latency_ms.get("p99", float("inf")) <= p99_ms

    def to_dict(self) -> dict[str, Any]:
        d = {k: v for k, v in asdict(self).items() if k not in ("matched_ns", "display_ns")}
        d["label"] = self.label
        d["zero_loss"] = self.zero_loss
        return d


def _stats_dict(stats: ProcessStats) -> dict[str, float]:
    return {"cpu_percent": round(stats.cpu_percent, 1),
            "cpu_percent_peak": round(stats.cpu_percent_peak, 1),
            "rss_mib": round(stats.rss_mib, 1), "rss_mib_peak": round(stats.rss_mib_peak, 1),
            "threads": stats.threads}


def _cpu_s(stats: ProcessStats) -> float:
    """CPU seconds a process used over its sampled interval."""
    return stats.cpu_percent / 100.0 * stats.wall_s


def percentiles_ms(values_ns: np.ndarray) -> dict[str, float]:
    """p50 / p95 / p99 / max / mean in ms of latencies in ns (empty: no figures)."""
    if len(values_ns) == 0:
        return {}
    ms = values_ns / 1e6
    p50, p95, p99 = np.percentile(ms, [50, 95, 99])
    return {"p50": round(float(p50), 2), "p95": round(float(p95), 2),
            "p99": round(float(p99), 2), "max": round(float(ms.max()), 2),
            "mean": round(float(ms.mean()), 2)}


def _node_totals(nodes: list[dict[str, Any]], key: str) -> int:
    return sum(int(n.get(key) or 0) for n in nodes)


# ---------------------------------------------------------------------------- the case


def run_case(settings: CaseSettings, *, progress: Progress | None = None,
             keep_dir: Path | None = None) -> CaseResult:
    """Run one case and return its figures (see the module doc). Every process it starts
    is stopped before it returns."""
    say = progress or (lambda _text: None)
    temp = None
    if keep_dir is None:
        temp = tempfile.TemporaryDirectory(prefix=f"mocap-bench-{settings.label}-")
        work = Path(temp.name)
    else:
        work = keep_dir
        work.mkdir(parents=True, exist_ok=True)
    simulator = server = None
    client: PoseStreamClient | None = None
    display: PoseStreamClient | None = None
    spies: list[tuple[str, subprocess.Popen[bytes], Path]] = []
    notes: list[str] = []
    receivers = outputs = None
    try:
        if settings.outputs:
            from ahrs_mocap.server.bench.output_receivers import (
                OutputReceivers,
                loopback_lsl_config,
            )

            notes.append(f"outputs: LSL (LSLAPICFG={loopback_lsl_config()}) and VMC on")
            receivers = OutputReceivers()
        say(f"{settings.label}: starting the simulator ({settings.nodes} pty nodes)")
        simulator, paths = start_simulator(settings, work)
        names = list(paths)
        say(f"{settings.label}: starting mocap serve")
        server, base = start_server(settings, work, paths,
                                    receivers.server_flags() if receivers else None)
        behind = wait_connected(base, settings.nodes, timeout_s=CONNECT_TIMEOUT_S)
        if behind:
            notes.append(behind)
        tpose = capture_tpose(base) if settings.tpose else "not attempted"
        say(f"{settings.label}: connected; T-pose {tpose}")
        ws_url = "ws://" + base.removeprefix("http://") + "/ws/pose?rate=0"
        client = PoseStreamClient(ws_url).start()
        display = PoseStreamClient(ws_url.removesuffix("?rate=0")).start()
        if receivers is not None:
            receivers.start()
        time.sleep(settings.warmup_s)
        status = get_json(base, "/api/status")
        recording_id = None
        if settings.record:
            code, answer = post_json(base, "/api/recordings")
            if code in (200, 201) and isinstance(answer, dict):
                recording_id = answer.get("id")
            else:
                notes.append(f"recording did not start (HTTP {code})")

        nodes_before = get_json(base, "/api/nodes")
        samplers = {
            "server": ProcessSampler(server.pid, with_children=True).start(),
            "simulator": ProcessSampler(simulator.pid).start(),
            "client": ProcessSampler(os.getpid()).start(),
        }
        server_threads = ThreadCpu(server.pid).start()
        if settings.profile_dir is not None:
            settings.profile_dir.mkdir(parents=True, exist_ok=True)
            for what, pid in (("server", server.pid), ("simulator", simulator.pid)):
                out = settings.profile_dir / f"{settings.label}-{what}.pyspy.txt"
                spies.append((what, record_profile(pid, settings.duration_s, out), out))
        poses_before = len(client.log.recv_ns)
        display_before = len(display.log.recv_ns)
        bytes_before = client.log.bytes_received
        if receivers is not None:
            receivers.begin_window()
        t0_ns = time.monotonic_ns()
        t_end = time.monotonic() + settings.duration_s
        next_note = time.monotonic() + 10.0
        while (now := time.monotonic()) < t_end:
            if now >= next_note:
                next_note += 10.0
                say(f"{settings.label}: {settings.duration_s - (t_end - now):.0f} of "
                    f"{settings.duration_s:g} s, {len(client.log.recv_ns)} poses received")
            time.sleep(min(0.5, max(0.0, t_end - now)))
        t1_ns = time.monotonic_ns()
        stats = {k: s.stop() for k, s in samplers.items()}
        thread_shares = [asdict(share) for share in server_threads.stop()]
        nodes_after = get_json(base, "/api/nodes")
        if receivers is not None:
            outputs = asdict(receivers.end_window(get_json(base, "/api/outputs")))
            receivers.stop()
            receivers = None
        poses = len(client.log.recv_ns) - poses_before
        display_poses = len(display.log.recv_ns) - display_before
        pose_bytes = client.log.bytes_received - bytes_before
        time.sleep(GRACE_S)
        if recording_id is not None:
            code, answer = post_json(base, f"/api/recordings/{recording_id}/stop")
            if isinstance(answer, dict):
                notes.append(f"recording {recording_id}: {answer.get('rows')} rows")
        for what, spy, out in spies:
            spy.wait(settings.duration_s + 60.0)
            notes.append(f"{what} profile: {out}")
        log = client.stop()
        client = None
        display_log = display.stop()
        display = None
        stop_process(simulator, signal.SIGTERM)
        totals_line = simulator.stdout.read().strip().splitlines()  # type: ignore[union-attr]
        if totals_line:
            totals = json.loads(totals_line[-1])
            dropped = totals.get("frames_dropped", {})
            at_source = totals.get("frames_lost_at_source", {})
            notes.append(f"simulator frames dropped over the whole run (including before "
                         f"the server opened the ports): {sum(dropped.values())}, of which "
                         f"never sent because the simulator fell behind (no sequence "
                         f"number, so not in the server's frames lost): "
                         f"{sum(at_source.values())}")
        simulator = None
        stop_process(server, signal.SIGINT)
        server = None
        result = _analyse(settings, names, work, log, (t0_ns, t1_ns), nodes_before,
                          nodes_after, stats, tpose, poses, pose_bytes, status, notes)
        result.outputs = outputs
        result.server_threads = thread_shares
        result.tree = "" if settings.server_tree is None else str(settings.server_tree)
        _add_display(result, records_names=(work, names), log=display_log,
                     window=(t0_ns, t1_ns), poses=display_poses)
        if settings.stage_trace:
            result.stages = _stage_profile(work, names, log, (t0_ns, t1_ns), notes)
        if result.frames_written == 0:  # say why before the folder goes
            for what in ("simulator", "server"):
                tail = (work / f"{what}.err").read_text(errors="replace").strip()
                if tail:
                    notes.append(f"{what} stderr: {tail.splitlines()[-3:]}")
        return result
    finally:
        if receivers is not None:
            receivers.stop()
        if client is not None:
            client.stop()
        if display is not None:
            display.stop()
        for _, spy, _ in spies:
            stop_process(spy, signal.SIGINT)
        if simulator is not None:
            stop_process(simulator, signal.SIGTERM)
        if server is not None:
            stop_process(server, signal.SIGINT)
        if temp is not None:
            temp.cleanup()


def record_profile(pid: int, duration_s: float, out: Path) -> subprocess.Popen[bytes]:
    from ahrs_mocap.server.bench.profile_summary import record_process

    return record_process(pid, duration_s=duration_s, out=out)


def _analyse(settings: CaseSettings, names: list[str], work: Path, log: PoseLog,
             window: tuple[int, int], nodes_before: list[dict[str, Any]],
             nodes_after: list[dict[str, Any]], stats: dict[str, ProcessStats], tpose: str,
             poses: int, pose_bytes: int, status: dict[str, Any], notes: list[str]
             ) -> CaseResult:
    records = read_log(work / "frames.log")
    matches = match_latencies(records, names, log, window_ns=window)
    latencies = np.concatenate([m.latency_ns for m in matches]) if matches else np.array([])
    included = (np.concatenate([m.included for m in matches]) if matches
                else np.zeros(0, dtype=bool))
    unmatched_at = [f"{m.name}@{(w - window[0]) / 1e9:.3f}" for m in matches
                    for w in m.write_ns[~m.included][:10].tolist()][:10]
    matched = latencies[included]
    in_window = (records["write_ns"] >= window[0]) & (records["write_ns"] <= window[1])
    lag = (records["write_ns"][in_window] - records["due_ns"][in_window]).astype(np.int64)
    window_s = (window[1] - window[0]) / 1e9
    lag_ms = percentiles_ms(lag)
    processed = _node_totals(nodes_after, "samples") - _node_totals(nodes_before, "samples")
    written = int(in_window.sum())
    result = CaseResult(
        nodes=settings.nodes, rate_hz=settings.rate_hz, duration_s=round(window_s, 2),
        record=settings.record, body=str(status.get("body")),
        filter=str(status.get("filter")),
        frames_expected=int(round(settings.nodes * settings.rate_hz * window_s)),
        frames_written=int(len(latencies)), frames_matched=int(len(matched)),
        frames_unmatched=int(len(latencies) - len(matched)),
        frames_lost_server=_node_totals(nodes_after, "frames_lost")
        - _node_totals(nodes_before, "frames_lost"),
        frames_corrupt_server=_node_totals(nodes_after, "frames_corrupt")
        - _node_totals(nodes_before, "frames_corrupt"),
        reconnects_server=_node_totals(nodes_after, "reconnects")
        - _node_totals(nodes_before, "reconnects"),
        unmatched_at_s=unmatched_at,
        samples_processed=processed,
        server_cpu_us_per_sample=round(_cpu_s(stats["server"]) * 1e6 / max(processed, 1), 1),
        simulator_cpu_us_per_frame=round(_cpu_s(stats["simulator"]) * 1e6 / max(written, 1),
                                         1),
        latency_ms=percentiles_ms(matched),
        simulator_lag_ms={k: lag_ms[k] for k in ("p50", "p99", "max") if k in lag_ms},
        poses_per_s=round(poses / window_s, 1),
        pose_message_bytes=round(pose_bytes / poses, 0) if poses else 0.0,
        server=_stats_dict(stats["server"]), simulator=_stats_dict(stats["simulator"]),
        client=_stats_dict(stats["client"]), tpose=tpose,
        seq_alignment_ok=all(m.exact_time_ok for m in matches),
        load_average=[round(x, 2) for x in os.getloadavg()], notes=notes,
    )
    result.matched_ns = matched.astype(np.int64)
    return result


def _add_display(result: CaseResult, *, records_names: tuple[Path, list[str]], log: PoseLog,
                 window: tuple[int, int], poses: int) -> None:
    """The display-rate stream's latencies, as the rate-0 stream's (first message holding
    each frame)."""
    work, names = records_names
    matches = match_latencies(read_log(work / "frames.log"), names, log, window_ns=window)
    if not matches:
        return
    latency = np.concatenate([m.latency_ns[m.included] for m in matches])
    result.display_ns = latency.astype(np.int64)
    result.display_latency_ms = percentiles_ms(latency)
    result.display_poses_per_s = round(poses / ((window[1] - window[0]) / 1e9), 1)


def _stage_profile(work: Path, names: list[str], log: PoseLog, window: tuple[int, int],
                   notes: list[str]) -> dict[str, Any] | None:
    from ahrs_mocap.server.bench.stage_profile import analyse

    path = work / STAGE_TRACE
    if not path.is_file():
        notes.append("no stage trace: the server did not write one (an older tree?)")
        return None
    return analyse(path, read_log(work / "frames.log"), names, log,
                   window_ns=window).to_dict()
