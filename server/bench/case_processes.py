"""The processes of one end-to-end case (:mod:`server.bench.end_to_end`): its settings,
the simulator and ``mocap serve`` (this tree's, or another work tree's through
:func:`tree_overlay`), and the HTTP calls that drive the server."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request
from dataclasses import dataclass
from pathlib import Path
from typing import Any

#: Seconds of still T-pose the simulated person holds at the start: long enough for the
#: capture after a server start of some 25 s on a loaded machine (12 s were not). With
#: 60 s, 4 of 5 runs saw the simulator stop producing samples before the server
#: connected (not understood; see docs/benchmarks.md).
TPOSE_HOLD_S = 30.0
#: The server's stage trace, in the case's folder (``--stage-trace``).
STAGE_TRACE = "stages.npz"


@dataclass(frozen=True, slots=True)
class CaseSettings:
    """One case: ``nodes`` at ``rate_hz`` Hz for ``duration_s`` s (after ``warmup_s``)."""

    nodes: int
    rate_hz: int
    duration_s: float = 60.0
    warmup_s: float = 3.0
    record: bool = False  # a recording runs during the window
    tpose: bool = True  # capture the T-pose before measuring
    filter: str | None = None  # None = the server's default
    body: str | None = None  # None = five_node up to 5 nodes, else full_body
    profile_dir: Path | None = None  # py-spy the server and the simulator (perturbs!)
    outputs: bool = False  # --lsl and --vmc on, read by this process (output_receivers)
    stage_trace: bool = False  # the server stamps every stage (stage_profile; --profile)
    #: Another work tree whose server runs instead of this one's (``--compare-with``);
    #: the simulator and the clients stay this tree's.
    server_tree: Path | None = None
    #: More ``mocap serve`` options (``--serve-args``; this tree's server only).
    serve_args: tuple[str, ...] = ()

    @property
    def label(self) -> str:
        return f"{self.nodes}x{self.rate_hz}"


# ---------------------------------------------------------------------------- HTTP


def get_json(base: str, path: str, *, timeout: float = 30.0) -> Any:
    with urllib.request.urlopen(base + path, timeout=timeout) as response:
        return json.loads(response.read())


def post_json(base: str, path: str, body: dict[str, Any] | None = None, *,
               timeout: float = 30.0) -> tuple[int, Any]:
    data = json.dumps(body or {}).encode()
    request = urllib.request.Request(base + path, data=data, method="POST",
                                     headers={"Content-Type": "application/json"})
    try:
        with urllib.request.urlopen(request, timeout=timeout) as response:
            return response.status, json.loads(response.read() or b"null")
    except urllib.error.HTTPError as exc:
        try:
            return exc.code, json.loads(exc.read() or b"null")
        except ValueError:
            return exc.code, None


# ---------------------------------------------------------------------------- processes


def read_line(process: subprocess.Popen[str], *, timeout_s: float, what: str) -> str:
    """One stdout line of ``process`` within ``timeout_s`` (RuntimeError otherwise)."""
    box: list[str] = []
    reader = threading.Thread(target=lambda: box.append(process.stdout.readline()),  # type: ignore[union-attr]
                              daemon=True)
    reader.start()
    reader.join(timeout_s)
    if not box or not box[0]:
        raise RuntimeError(f"{what} did not answer within {timeout_s:g} s "
                           f"(exit code {process.poll()})")
    return box[0].rstrip("\n")


def stop_process(process: subprocess.Popen[Any], sig: int, *, timeout_s: float = 10.0
                  ) -> None:
    if process.poll() is None:
        process.send_signal(sig)
        try:
            process.wait(timeout_s)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait(5.0)


def python() -> list[str]:
    return [sys.executable, "-X", "faulthandler"]


def start_simulator(settings: CaseSettings, work: Path) -> tuple[subprocess.Popen[str],
                                                                 dict[str, str]]:
    """Start the pty writer; returns (process, {name: path}) in node index order."""
    cmd = python() + ["-m", "ahrs_mocap.server.bench.pty_writer", "--nodes", str(settings.nodes),
                       "--rate", str(settings.rate_hz), "--log", str(work / "frames.log"),
                       "--link-dir", str(work / "links"), "--tpose-hold", str(TPOSE_HOLD_S)]
    process = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True,
                               stderr=(work / "simulator.err").open("w"))
    paths: dict[str, str] = {}
    try:
        while True:
            line = read_line(process, timeout_s=30.0, what="the simulator")
            if line == "ready":
                return process, paths
            name, _, path = line.partition(" ")
            paths[name] = path
    except BaseException:
        stop_process(process, signal.SIGTERM)
        raise


def start_server(settings: CaseSettings, work: Path, paths: dict[str, str],
                 extra: list[str] | None = None) -> tuple[subprocess.Popen[str], str]:
    """Start ``mocap serve`` on a free port; returns (process, base URL)."""
    body = settings.body or ("five_node" if settings.nodes <= 5 else "full_body")
    cmd = python() + ["-m", "ahrs_mocap.server.cli", "serve", "--host", "127.0.0.1", "--port", "0",
                       "--data-dir", str(work / "data"), "--body", body]
    if settings.filter:
        cmd += ["--filter", settings.filter]
    for name, path in paths.items():
        cmd += ["--node", f"{name}={path}"]
    cmd += extra or []
    cmd += list(settings.serve_args)
    env = None
    if settings.server_tree is not None:
        env = {**os.environ, "PYTHONPATH": str(tree_overlay(settings.server_tree, work))}
    if settings.stage_trace:
        cmd += ["--stage-trace", str(work / STAGE_TRACE)]
    process = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True, env=env,
                               stderr=(work / "server.err").open("w"))
    try:
        while True:
            line = read_line(process, timeout_s=60.0, what="mocap serve")
            if line.startswith("http://"):
                return process, line.rstrip("/")
    except BaseException:
        stop_process(process, signal.SIGINT)
        raise


def tree_overlay(tree: Path, work: Path) -> Path:
    """A folder that, first on PYTHONPATH, makes ``ahrs_mocap.*`` import from ``tree``
    (another work tree of this repository) instead of the installed one: symlinks
    ``ahrs_mocap/{server,fusion,assets,web}`` (a namespace package: the path finder
    finds these before the editable install's finder). ValueError when ``tree`` is not
    one."""
    tree = Path(tree).resolve()
    missing = [d for d in ("server", "fusion", "assets", "web") if not (tree / d).is_dir()]
    if missing or not (tree / "server" / "cli.py").is_file():
        raise ValueError(f"{tree} is not a work tree of this repository "
                         f"(missing {', '.join(missing) or 'server/cli.py'})")
    overlay = work / "tree-overlay"
    package = overlay / "ahrs_mocap"
    package.mkdir(parents=True, exist_ok=True)
    for d in ("server", "fusion", "assets", "web"):
        link = package / d
        if not link.is_symlink():
            link.symlink_to(tree / d, target_is_directory=True)
    return overlay


def wait_connected(base: str, count: int, *, timeout_s: float) -> str:
    """Wait until every node is connected and has a processed sample. RuntimeError when
    some node is not connected by then; a note when some has no processed sample yet."""
    deadline = time.monotonic() + timeout_s
    nodes: list[dict[str, Any]] = []
    while time.monotonic() < deadline:
        try:
            nodes = get_json(base, "/api/nodes")
        except (OSError, ValueError):
            nodes = []
        if len(nodes) == count and all(n.get("connected") and n.get("samples")
                                       for n in nodes):
            return ""
        time.sleep(0.2)
    connected = sum(1 for n in nodes if n.get("connected"))
    if connected < count:
        raise RuntimeError(f"only {connected} of {count} nodes connected after "
                           f"{timeout_s:g} s")
    waiting = [n["name"] for n in nodes if not n.get("samples")]
    return (f"after {timeout_s:g} s, {len(waiting)} connected nodes had no processed "
            f"sample yet ({', '.join(waiting[:5])}...): the pipeline is behind")


def capture_tpose(base: str, *, timeout_s: float = 8.0) -> str:
    deadline = time.monotonic() + timeout_s
    detail: Any = None
    while time.monotonic() < deadline:
        status, detail = post_json(base, "/api/calibration/tpose", {"heading_method": "north"})
        if status == 200:
            return "captured"
        time.sleep(0.5)
    text = detail.get("detail") if isinstance(detail, dict) else detail
    return f"refused: {text}"


