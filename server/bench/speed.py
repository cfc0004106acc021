"""Speed and capacity: filter cost per preset beside VQF, end-to-end latency and load.

Filter cost (:mod:`server.bench.filter_cost`): microseconds per sample through the online
API (``make_filter(preset).update``) and samples per second through the batch API
(``fuse``), for every registered preset, beside VQF (C++, ``pip install 'mocap[bench]'``)
in the same run; CPU time of the running thread, best of 3 runs.

End to end (:mod:`server.bench.end_to_end`): N simulated nodes in raw mode on
pseudo-terminals (no baud limit) at R Hz, a separate process, into ``mocap serve --node
NAME=PATH ...`` (separate process, default filter, T-pose captured); a
``/ws/pose?rate=0`` client measures the latency from the simulator writing a frame to
receiving the first pose that includes it (matched by the node's ``seq`` in the pose's
``nodes``), on CLOCK_MONOTONIC shared by the processes. Reported: p50 / p95 / p99 / max
latency (ms), frames lost (the server's ``frames_lost`` over the window, and frames
never included in a received pose within 3 s: a pipeline falling behind), CPU (% of one
core; mean over the window; the server's with its helper processes: a take's writer,
the background fits' helper) and peak RSS (MiB) of the server and of the simulator.
Cases: ``--cases`` (default 5x100,17x240). ``--find-max`` searches the largest N at 100
Hz with zero loss and p99 within 20 ms (short runs of ``--search-duration``;
``--find-max-criterion loss``: zero loss only), then confirms it with a run of
``--duration``. The server's CPU time per processed sample is reported too: a capacity
figure that scheduling jitter on a shared machine hardly moves.

Progress goes to stderr; the table (or ``--json``) to stdout. Figures depend on the
machine and on what else runs on it: the load average is reported beside them.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shlex
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

DEFAULT_CASES = "5x100,17x240"
#: Goals of the issue (this machine: 2 cores).
GOAL_ONLINE_US = 10.0
GOAL_BATCH_PER_S = 1e6
GOAL_P99_MS = 20.0
GOAL_NODES_100HZ = 64
#: Latency goals of issue 29 (rate-0 stream), ms.
GOAL_5X100_P50_MS = 1.5
GOAL_5X100_P99_MS = 4.0
GOAL_17X240_P99_MS = 6.0


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--json", action="store_true", help="print JSON instead of tables")
    parser.add_argument("--duration", type=float, default=60.0, metavar="S",
                        help="measured seconds per end-to-end case (default 60)")
    parser.add_argument("--quick", action="store_true",
                        help="short runs: 10 s cases, 0.2 s filter runs, 1 repeat")
    parser.add_argument("--skip-e2e", action="store_true",
                        help="filter cost only (no processes started)")
    parser.add_argument("--skip-filters", action="store_true", help="end to end only")
    parser.add_argument("--cases", default=DEFAULT_CASES, metavar="NxR,...",
                        help=f"end-to-end cases, nodes x Hz (default {DEFAULT_CASES})")
    parser.add_argument("--find-max", action="store_true",
                        help="search the largest node count at --max-rate Hz with zero "
                             "loss and p99 within --max-p99-ms")
    parser.add_argument("--max-rate", type=int, default=100, metavar="HZ",
                        help="rate of the --find-max search (default 100)")
    parser.add_argument("--max-p99-ms", type=float, default=GOAL_P99_MS, metavar="MS",
                        help=f"p99 latency bound of --find-max (default {GOAL_P99_MS:g})")
    parser.add_argument("--search-duration", type=float, default=15.0, metavar="S",
                        help="seconds per --find-max search step (default 15; the final "
                             "confirmation runs --duration)")
    parser.add_argument("--find-max-criterion", choices=("both", "loss"), default="both",
                        help="what a --find-max step must meet: zero loss and the p99 "
                             "bound (default), or zero loss only (capacity, when "
                             "scheduling jitter of a shared machine dominates p99)")
    parser.add_argument("--max-nodes", type=int, default=256, metavar="N",
                        help="upper bound of the --find-max search (default 256)")
    parser.add_argument("--record", action="store_true",
                        help="record (POST /api/recordings) during each end-to-end window")
    parser.add_argument("--outputs", action="store_true",
                        help="run the server with both live outputs on (--lsl and --vmc), "
                             "read by an LSL inlet and a UDP socket in this process")
    parser.add_argument("--serve-args", default="", metavar="'ARGS'",
                        help="more options for this tree's mocap serve (not the "
                             "--compare-with tree's), e.g. '--heading-aids constraints': "
                             "what a feature costs, side by side")
    parser.add_argument("--presets", default=None, metavar="A,B",
                        help="filter presets to time (default: every registered one)")
    parser.add_argument("--data", type=Path, default=None, metavar="DIR",
                        help="BROAD folder (default ../shared/data/broad); synthetic data "
                             "when absent")
    parser.add_argument("--profile", action="store_true",
                        help="print where each millisecond of a frame's latency goes, per "
                             "stage (read, parse, queue, filter, wait, solve, publish, "
                             "loop, send, deliver): the server stamps each stage "
                             "(mocap serve --stage-trace)")
    parser.add_argument("--py-spy", type=Path, default=None, metavar="DIR", dest="py_spy",
                        help="write profiles there: the online filter per preset "
                             "(pyinstrument or cProfile) and py-spy of the server and the "
                             "simulator during each case (py-spy perturbs the figures)")
    parser.add_argument("--compare-with", type=Path, default=None, metavar="TREE",
                        help="also run each case with the server of TREE, another work tree "
                             "of this repository (git worktree add /tmp/base COMMIT), "
                             "alternating with this one, so both see the same load")
    parser.add_argument("--rounds", type=int, default=1, metavar="N",
                        help="with --compare-with: runs of each case per tree, alternating "
                             "(ABBA...; default 1); the figures pool every run's frames")


def parse_cases(text: str) -> list[tuple[int, int]]:
    """``"5x100,17x240"`` -> ``[(5, 100), (17, 240)]``; ValueError for anything else."""
    cases: list[tuple[int, int]] = []
    for item in (s.strip() for s in text.split(",") if s.strip()):
        nodes, sep, rate = item.lower().partition("x")
        try:
            n, r = int(nodes), int(rate)
        except ValueError:
            raise ValueError(f"case {item!r} is not NODESxHZ (e.g. 17x240)") from None
        if not sep or n < 1 or not 1 <= r <= 400:
            raise ValueError(f"case {item!r}: need nodes >= 1 and 1 <= Hz <= 400")
        cases.append((n, r))
    if not cases:
        raise ValueError("no case given")
    return cases


def machine_info() -> dict[str, Any]:
    """CPU model, core counts, Python, load average (what the figures ran on)."""
    model = platform.processor() or "unknown"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    try:
        usable = len(os.sched_getaffinity(0))
    except AttributeError:
        usable = os.cpu_count() or 0
    try:
        load = [round(x, 2) for x in os.getloadavg()]
    except OSError:
        load = []
    return {"cpu": model, "cores": os.cpu_count(), "cores_usable": usable,
            "python": platform.python_version(), "platform": platform.platform(),
            "load_average_at_start": load}


def _progress(args: argparse.Namespace) -> Callable[[str], None]:
    start = time.monotonic()

    def say(text: str) -> None:
        print(f"[{time.monotonic() - start:6.1f} s] {text}", file=sys.stderr, flush=True)

    return say


# ---------------------------------------------------------------------------- runs


def run_filters(args: argparse.Namespace, say: Callable[[str], None]) -> dict[str, Any]:
    from ahrs_mocap.server.bench.filter_cost import load_data, measure_all, profile_online

    data = load_data(broad_dir=args.data)
    presets = [p.strip() for p in args.presets.split(",")] if args.presets else None
    costs = measure_all(data, presets=presets, min_time_s=0.2 if args.quick else 1.0,
                        repeats=1 if args.quick else 3, progress=say)
    out: dict[str, Any] = {"data": data.source, "rate_hz": round(data.rate_hz, 3),
                           "samples_available": len(data),
                           "results": [c.to_dict() for c in costs], "profiles": {}}
    if args.py_spy is not None:
        args.py_spy.mkdir(parents=True, exist_ok=True)
        for cost in costs:
            if cost.kind == "preset":
                path = profile_online(cost.name, data, samples=min(len(data), 3000),
                                      out=args.py_spy / f"filter-{cost.name}.txt")
                out["profiles"][cost.name] = str(path)
    return out


def _case_settings(nodes: int, rate: int, duration: float, args: argparse.Namespace, *,
                   tree: Path | None = None) -> Any:
    from ahrs_mocap.server.bench.end_to_end import CaseSettings

    # the other tree's server may not know --stage-trace: only this one is traced
    return CaseSettings(nodes=nodes, rate_hz=rate, duration_s=duration,
                        warmup_s=1.0 if args.quick else 3.0, record=args.record,
                        profile_dir=args.py_spy, outputs=args.outputs,
                        stage_trace=bool(args.profile) and tree is None, server_tree=tree,
                        serve_args=() if tree is not None else tuple(
                            shlex.split(args.serve_args)))


def _run_case(nodes: int, rate: int, duration: float, args: argparse.Namespace,
              say: Callable[[str], None], *, tree: Path | None = None,
              keep: list[Any] | None = None) -> dict[str, Any]:
    """One case's figures as a dict; ``keep`` gets the CaseResult (raw latencies)."""
    from ahrs_mocap.server.bench.end_to_end import run_case

    try:
        result = run_case(_case_settings(nodes, rate, duration, args, tree=tree),
                          progress=say)
    except (RuntimeError, OSError, ValueError) as exc:
        say(f"{nodes}x{rate}: failed: {exc}")
        return {"label": f"{nodes}x{rate}", "nodes": nodes, "rate_hz": rate,
                "error": str(exc), "zero_loss": False}
    if keep is not None:
        keep.append(result)
    d = result.to_dict()
    d["passes"] = result.passes(p99_ms=args.max_p99_ms)
    if args.py_spy is not None:
        d["profile_summaries"] = _summaries(result.notes, args.py_spy)
    where = f" (server of {tree})" if tree else ""
    say(f"{result.label}{where}: p99 {result.latency_ms.get('p99')} ms, lost "
        f"{result.frames_lost_server} + {result.frames_unmatched} unmatched, server CPU "
        f"{result.server['cpu_percent']} %")
    return d


def _summaries(notes: list[str], directory: Path) -> dict[str, Any]:
    from ahrs_mocap.server.bench.profile_summary import summarize

    out: dict[str, Any] = {}
    for note in notes:
        what, sep, path_text = note.partition(" profile: ")
        if not sep:
            continue
        path = Path(path_text)
        try:
            summary = summarize(path)
        except (OSError, ValueError) as exc:
            out[what] = {"error": str(exc)}
            continue
        text_path = path.with_suffix(".summary.txt")
        text_path.write_text(summary.to_text(title=f"{path.stem}"))
        out[what] = {"summary": str(text_path), **summary.to_dict()}
    return out


def find_max(args: argparse.Namespace, say: Callable[[str], None]) -> dict[str, Any]:
    """Largest N at ``--max-rate`` passing (zero loss, p99 within bound): doubling from
    8, bisection, then a confirmation run of ``--duration`` (stepping down on failure)."""
    rate = args.max_rate
    short = 8.0 if args.quick else args.search_duration
    steps: list[dict[str, Any]] = []

    def trial(n: int, duration: float) -> bool:
        say(f"find-max: {n} nodes at {rate} Hz for {duration:g} s")
        d = _run_case(n, rate, duration, args, say)
        steps.append(d)
        if args.find_max_criterion == "loss":
            return bool(d.get("zero_loss"))
        return bool(d.get("passes"))

    good, bad = 0, None
    n = 8
    while n <= args.max_nodes:
        if trial(n, short):
            good, n = n, n * 2
        else:
            bad = n
            break
    if bad is None and good < args.max_nodes:
        bad = args.max_nodes + 1
        if trial(args.max_nodes, short):
            good = args.max_nodes
    while bad is not None and bad - good > max(1, good // 16):
        mid = (good + bad) // 2
        if trial(mid, short):
            good = mid
        else:
            bad = mid
    confirmed = None
    candidate = good
    for _ in range(3):
        if candidate < 1:
            break
        if trial(candidate, args.duration):
            confirmed = candidate
            break
        candidate = int(candidate * 0.9)
    def largest(key: str) -> int | None:
        ok = [d["nodes"] for d in steps if d.get(key)]
        return max(ok) if ok else None

    return {"rate_hz": rate, "p99_bound_ms": args.max_p99_ms, "search_duration_s": short,
            "confirm_duration_s": args.duration, "criterion": args.find_max_criterion,
            "max_nodes": confirmed, "search_best": good,
            "largest_step_zero_loss": largest("zero_loss"),
            "largest_step_passing_both": largest("passes"), "steps": steps}


# ---------------------------------------------------------------------------- output


def _fmt(value: Any, spec: str = ".1f") -> str:
    if value is None:
        return "-"
    try:
        return format(value, spec)
    except (TypeError, ValueError):
        return str(value)


def filter_table(block: dict[str, Any]) -> str:
    lines = [f"Filter cost ({block['data']}, {block['rate_hz']:g} Hz; CPU time, best of runs)",
             f"{'filter':<14}{'online us/sample':>18}{'(wall)':>10}"
             f"{'batch samples/s':>18}{'(wall)':>12}  batch path"]
    for r in block["results"]:
        lines.append(
            f"{r['name']:<14}{_fmt(r['online_us'], '.2f'):>18}"
            f"{_fmt(r['online_wall_us'], '.2f'):>10}"
            f"{_fmt(r['batch_samples_per_s'], ',.0f'):>18}"
            f"{_fmt(r['batch_wall_samples_per_s'], ',.0f'):>12}  {r['batch_path']}")
    return "\n".join(lines)


def e2e_table(cases: list[dict[str, Any]], title: str) -> str:
    from ahrs_mocap.server.bench.thread_cpu import shares_line

    head = (f"{'case':<9}{'p50':>8}{'p95':>8}{'p99':>8}{'max':>8}{'lost':>6}{'unm.':>6}"
            f"{'written':>9}{'poses/s':>9}{'srv CPU%':>9}{'srv MiB':>8}{'sim CPU%':>9}"
            f"{'sim MiB':>8}{'sim lag99':>10}{'srv us/smp':>11}  load")
    lines = [title + " (latency ms; lost = server frames_lost; unm. = not in a pose within "
             "3 s; srv us/smp = server CPU per processed sample)", head]
    for c in cases:
        if "error" in c:
            lines.append(f"{c['label']:<9}  failed: {c['error']}")
            continue
        lat, srv, sim = c["latency_ms"], c["server"], c["simulator"]
        label = c["label"] + {"this": "", "other": " B"}.get(c.get("tree", ""), "")
        lines.append(
            f"{label:<9}{_fmt(lat.get('p50')):>8}{_fmt(lat.get('p95')):>8}"
            f"{_fmt(lat.get('p99')):>8}{_fmt(lat.get('max'), '.0f'):>8}"
            f"{c['frames_lost_server']:>6}{c['frames_unmatched']:>6}{c['frames_written']:>9}"
            f"{_fmt(c['poses_per_s']):>9}{_fmt(srv['cpu_percent']):>9}"
            f"{_fmt(srv['rss_mib_peak'], '.0f'):>8}{_fmt(sim['cpu_percent']):>9}"
            f"{_fmt(sim['rss_mib_peak'], '.0f'):>8}"
            f"{_fmt(c['simulator_lag_ms'].get('p99')):>10}"
            f"{_fmt(c.get('server_cpu_us_per_sample'), '.0f'):>11}  "
            f"{_fmt(c['load_average'][0], '.1f')}")
        if not c["frames_written"]:
            lines += [f"          note: {note}" for note in c.get("notes", [])]
        disp = c.get("display_latency_ms") or {}
        if disp:
            lines.append(f"          default /ws/pose (display rate): p50 "
                         f"{_fmt(disp.get('p50'))} / p95 {_fmt(disp.get('p95'))} / p99 "
                         f"{_fmt(disp.get('p99'))} ms, {_fmt(c.get('display_poses_per_s'))} "
                         f"messages/s")
        if c.get("outputs"):
            lines.append("          " + outputs_line(c["outputs"]))
        if c.get("server_threads"):
            lines.append("          server threads, % of a core: "
                         + shares_line(c["server_threads"]))
    return "\n".join(lines)


def outputs_line(o: dict[str, Any]) -> str:
    """What the live outputs did in a case run with ``--outputs``."""
    server = {x["name"]: x for x in o.get("server", [])}
    age = o.get("lsl_age_ms", {})
    parts = [f"outputs on: LSL {o['lsl_samples_per_s']:g} samples/s received, age at "
             f"receipt p50 {_fmt(age.get('p50'))} / p99 {_fmt(age.get('p99'))} ms; VMC "
             f"{o['vmc_bundles_per_s']:g} bundles/s received"]
    for name in ("lsl", "vmc"):
        if name in server:
            x = server[name]
            parts.append(f"{name}: {x['state']}, {x['sent']} sent, {x['dropped']} dropped, "
                         f"{x['errors']} failed")
    return "; ".join(parts)


def goals(report: dict[str, Any]) -> list[str]:
    """One line per goal of the issue: the figure and whether it is met."""
    out: list[str] = []
    filters_block = report.get("filters")
    if filters_block:
        from ahrs_mocap.fusion.filters import DEFAULT_PRESET

        for r in filters_block["results"]:
            if r["name"] == DEFAULT_PRESET:
                online_ok = r["online_us"] <= GOAL_ONLINE_US
                batch_ok = r["batch_samples_per_s"] >= GOAL_BATCH_PER_S
                out.append(f"online filter ({r['name']}) <= {GOAL_ONLINE_US:g} us/sample: "
                           f"{_fmt(r['online_us'], '.2f')} {'met' if online_ok else 'NOT met'}")
                out.append(f"batch ({r['name']}) >= {GOAL_BATCH_PER_S:,.0f} samples/s: "
                           f"{_fmt(r['batch_samples_per_s'], ',.0f')} "
                           f"{'met' if batch_ok else 'NOT met'}")
    for c in report.get("end_to_end", []):
        if "error" in c or c.get("tree") == "other":
            continue
        out += case_goals(c)
    fm = report.get("find_max")
    if fm:
        n = fm["max_nodes"] if fm.get("criterion", "both") == "both" else fm.get(
            "largest_step_passing_both")
        ok = n is not None and n >= GOAL_NODES_100HZ
        out.append(f">= {GOAL_NODES_100HZ} nodes at {fm['rate_hz']} Hz (zero loss, p99 <= "
                   f"{GOAL_P99_MS:g} ms): {n} {'met' if ok else 'NOT met'}")
    return out


def case_goals(c: dict[str, Any]) -> list[str]:
    """The latency goals (issue 29; issue 26 with the outputs on) a case's figures meet."""
    lat = c["latency_ms"]
    p50, p99 = lat.get("p50"), lat.get("p99")
    loss = (f"lost {c['frames_lost_server']} + {c['frames_unmatched']} unmatched "
            f"{'met' if c['zero_loss'] else 'NOT met'}")
    load = f"(load {c['load_average'][0]:.1f})"
    case, what = (c["nodes"], c["rate_hz"]), c["label"]
    if c.get("record"):
        what += " recording"
    if c.get("outputs"):
        what += " with LSL and VMC"

    def met(value: float | None, bound: float) -> str:
        return f"{value} {'met' if value is not None and value <= bound else 'NOT met'}"

    if case == (5, 100) and c.get("outputs"):
        return [f"{what}: p99 <= {GOAL_P99_MS:g} ms: {met(p99, GOAL_P99_MS)} {load}"]
    if case == (5, 100) and not c.get("record"):
        return [f"{what}: p50 <= {GOAL_5X100_P50_MS:g} ms: {met(p50, GOAL_5X100_P50_MS)}; "
                f"p99 <= {GOAL_5X100_P99_MS:g} ms: {met(p99, GOAL_5X100_P99_MS)} {load}"]
    if case == (17, 240):
        return [f"{what}: p99 <= {GOAL_17X240_P99_MS:g} ms: "
                f"{met(p99, GOAL_17X240_P99_MS)}; zero loss: {loss} {load}"]
    if case == (64, 100) and c.get("record"):
        return [f"{what}: p99 <= {GOAL_P99_MS:g} ms: {met(p99, GOAL_P99_MS)}; zero loss: "
                f"{loss} {load}"]
    return []


def print_tables(report: dict[str, Any]) -> None:
    m = report["machine"]
    print(f"Machine: {m['cpu']}, {m['cores']} cores ({m['cores_usable']} usable), Python "
          f"{m['python']}; load average at start {m['load_average_at_start']}")
    if report.get("filters"):
        print()
        print(filter_table(report["filters"]))
    if report.get("end_to_end"):
        print()
        title = ("End to end (each run; B = the server of the --compare-with tree)"
                 if report.get("compare") else "End to end")
        print(e2e_table(report["end_to_end"], title))
    if report.get("compare"):
        from ahrs_mocap.server.bench.compare import table as compare_table

        print()
        print(compare_table(report["compare"]))
    traced = [c for c in report.get("end_to_end", []) if c.get("stages")]
    for k, c in enumerate(traced):
        from ahrs_mocap.server.bench.stage_profile import table as stage_table

        runs = sum(1 for d in traced if d["label"] == c["label"])
        nth = sum(1 for d in traced[:k] if d["label"] == c["label"]) + 1
        title = c["label"] + (f" (run {nth} of {runs})" if runs > 1 else "")
        print()
        print(stage_table(c["stages"], title=f"{title}, load {c['load_average'][0]:.1f}"))
    fm = report.get("find_max")
    if fm:
        print()
        print(e2e_table(fm["steps"], f"Largest N at {fm['rate_hz']} Hz (search steps)"))
        wanted = ("zero loss" if fm["criterion"] == "loss"
                  else f"zero loss and p99 <= {fm['p99_bound_ms']:g} ms")
        print(f"largest N at {fm['rate_hz']} Hz with {wanted}, confirmed over "
              f"{fm['confirm_duration_s']:g} s: {fm['max_nodes']} (search best "
              f"{fm['search_best']}; largest step with zero loss "
              f"{fm['largest_step_zero_loss']}, with both {fm['largest_step_passing_both']})")
    lines = goals(report)
    if lines:
        print()
        print("Goals:")
        for line in lines:
            print("  " + line)


def run(args: argparse.Namespace) -> int:
    # the clients' threads stamp each receipt: like the server (mocap serve), never keep
    # one waiting 5 ms for the GIL behind this process's other threads
    sys.setswitchinterval(0.0005)
    say = _progress(args)
    try:
        cases = parse_cases(args.cases)
    except ValueError as exc:
        print(f"mocap bench speed: {exc}", file=sys.stderr)
        return 2
    if args.py_spy is not None and args.py_spy.exists() and not args.py_spy.is_dir():
        print(f"mocap bench speed: --py-spy {args.py_spy} exists and is not a folder",
              file=sys.stderr)
        return 2
    if args.compare_with is not None:
        from ahrs_mocap.server.bench.case_processes import tree_overlay

        try:
            with tempfile.TemporaryDirectory() as scratch:
                tree_overlay(args.compare_with, Path(scratch))
        except (ValueError, OSError) as exc:
            print(f"mocap bench speed: --compare-with: {exc}", file=sys.stderr)
            return 2
    duration = 10.0 if args.quick and args.duration == 60.0 else args.duration
    args.duration = duration
    report: dict[str, Any] = {"machine": machine_info(), "command": " ".join(sys.argv)}
    if not args.skip_filters:
        report["filters"] = run_filters(args, say)
    if not args.skip_e2e and args.compare_with is not None:
        from ahrs_mocap.server.bench.compare import run_compare

        report["compare"] = run_compare(cases, duration, args, say, _run_case)
        report["end_to_end"] = [d for c in report["compare"] for d in c["runs"]]
    elif not args.skip_e2e:
        report["end_to_end"] = [_run_case(n, r, duration, args, say) for n, r in cases]
        if args.find_max:
            report["find_max"] = find_max(args, say)
    report["goals"] = goals(report)
    if args.json:
        print(json.dumps(report, indent=2))
    else:
        print_tables(report)
    return 0
