"""The app on a real server (uvicorn on a free port) with the in-process simulated person:
five nodes at about 100 Hz, the T-pose and the forward-lean heading through the API, a
ten-second take with every sample, joint angles against the simulator's truth, and
``/ws/pose`` with a slow reader."""

from __future__ import annotations

import asyncio
import base64
import csv
import io
import json
import os
import socket
from collections.abc import Iterator
from pathlib import Path

import httpx
import numpy as np
import pytest
import websockets
from serve_support import running_server, wait_for

from ahrs_mocap.fusion.quaternion import yaw_of
from ahrs_mocap.server.api.app import create_app
from ahrs_mocap.server.runtime import Runtime, load_body
from ahrs_mocap.server.settings import ServeSettings
from ahrs_mocap.server.simulation.sensor_models import SensorErrorSettings
from ahrs_mocap.server.simulation.simulated_person import InProcessSimulation

pytestmark = pytest.mark.slow

#: Simulation times (s) of the scripted person (server.simulation.simulated_person): T-pose until
#: 10 s, then the forward lean held 11.5-13.5 s, arm raises from 15 s.
TPOSE_END_S = 10.0


@pytest.fixture(scope="module")
def live(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[str, Runtime]]:
    data_dir = tmp_path_factory.mktemp("data")
    settings = ServeSettings(data_dir=data_dir)
    # magnetometers free of iron, as after the calibration wizard (test_serve_api covers
    # the wizard's endpoints; the fit itself is fusion.magcal's)
    simulation = InProcessSimulation(
        body=load_body(settings.body, height_m=settings.height_m),
        sensor=SensorErrorSettings(hard_iron_ut=0.0, soft_iron=0.0),
    )
    runtime = Runtime(settings, simulation=simulation)
    with running_server(create_app(runtime)) as url:
        yield url, runtime


def simulation_of(runtime: Runtime) -> InProcessSimulation:
    """The simulated subject the live runtime reads."""
    assert isinstance(runtime.subject, InProcessSimulation)
    return runtime.subject


def sim_time(runtime: Runtime) -> float:
    """Simulation time of the newest processed sample."""
    return simulation_of(runtime).sim_time_of_host(runtime.pipeline.now())


def test_five_nodes_connected_near_100_hz(live: tuple[str, Runtime]) -> None:
    url, runtime = live

    def all_streaming() -> list[dict] | None:
        nodes = httpx.get(f"{url}/api/nodes").json()
        ok = len(nodes) == 5 and all(n["connected"] and 80 <= n["rate_hz"] <= 120 for n in nodes)
        return nodes if ok else None

    nodes = wait_for(all_streaming, timeout_s=30, what="five nodes streaming at ~100 Hz")
    assert {n["name"] for n in nodes} == {"right_upper_arm", "right_forearm", "lower_chest",
                                          "right_thigh", "right_shank"}
    assert all(n["frames_corrupt"] == 0 and n["identity"].startswith("sim-") for n in nodes)
    status = httpx.get(f"{url}/api/status").json()
    assert status["simulated"] and status["nodes_connected"] == 5
    body = httpx.get(f"{url}/api/body").json()
    assert body["root"] == "lower_chest" and "right_elbow_flexion" in body["joints"]


def test_tpose_take_and_joint_angles_against_truth(live: tuple[str, Runtime]) -> None:
    url, runtime = live
    client = httpx.Client(base_url=url, timeout=30)
    # filters settle during the first seconds of the T-pose hold; capture when still
    wait_for(lambda: sim_time(runtime) > 5.0, timeout_s=30, what="simulation time 5 s")

    def capture() -> dict | None:
        r = client.post("/api/calibration/tpose")
        if r.status_code == 409 and sim_time(runtime) < TPOSE_END_S - 1.5:
            assert r.json()["reason"] in ("moving", "missing")
            return None
        assert r.status_code == 200, r.text
        return r.json()

    # the heading first: the subject's known heading (method "yaw"); the paper's
    # aligned-node method and the forward lean are the other ways
    truth_yaw = simulation_of(runtime).simulation.settings.heading_deg
    heading = client.post("/api/calibration/heading", json={"method": "yaw",
                                                            "yaw_deg": truth_yaw})
    assert heading.status_code == 200 and not heading.json()["applied_to_calibration"]
    assert abs(heading.json()["yaw_deg"] - truth_yaw) < 1e-9

    calibration = wait_for(capture, timeout_s=20, interval_s=0.5, what="a T-pose capture")
    assert calibration["method"] == "tpose+yaw" and not calibration["heading_pending"]
    assert set(calibration["nodes"]) == set(runtime.nodes.names())
    assert abs(calibration["yaw_deg"] - truth_yaw) < 1e-6
    stored = runtime.data_dir / "calibrations" / "body.json"
    assert json.loads(stored.read_text())["method"] == "tpose+yaw"
    assert client.get("/api/calibration").json()["pending_heading"] is None

    lost_before = {n["name"]: n["frames_lost"] for n in client.get("/api/nodes").json()}
    take = client.post("/api/recordings").json()
    assert take["status"] == "running"
    assert client.post("/api/recordings").status_code == 409  # one at a time
    assert client.delete(f"/api/recordings/{take['id']}").status_code == 409
    wait_for(lambda: (client.get("/api/status").json()["recording"] or {}).get(
        "elapsed_s", 0) >= 10.0, timeout_s=60, interval_s=0.25, what="a 10 s take")
    stopped = client.post(f"/api/recordings/{take['id']}/stop").json()
    lost_after = {n["name"]: n["frames_lost"] for n in client.get("/api/nodes").json()}
    assert stopped["status"] == "complete" and stopped["duration_s"] >= 10.0

    text = client.get(take["csv_url"]).text
    rows = list(csv.DictReader(io.StringIO(text)))
    header = text.splitlines()[0].split(",")
    assert header[:5] == ["t", "node", "segment", "seq", "node_time_us"]
    assert all(h for h in header) and "truth_right_elbow_flexion" in header
    meta = client.get(take["json_url"]).json()
    assert meta["rows"] == len(rows) and meta["software"]["version"]
    assert {c["name"] for c in meta["columns"]} == set(header)

    # every sample: the node numbers every frame it sends (samples, and a status frame
    # about once a second); per node the rows' numbers increase (mod 2^16), and the
    # numbers missing are the frames the link counted lost on the way (none on a
    # machine with CPU to spare) plus the status frames: nothing received is dropped
    duration = stopped["duration_s"]
    for name in runtime.nodes.names():
        seqs = [int(r["seq"]) for r in rows if r["node"] == name]
        steps = np.diff(seqs) % 65536
        assert len(seqs) >= 50 * duration, (name, len(seqs))
        assert np.all(steps >= 1), name
        missing = int(np.sum(steps - 1)) - (lost_after[name] - lost_before[name])
        assert missing <= 1.5 * duration + 3, (name, missing)
        assert meta["rows_per_node"][name] == len(seqs)

    # joint angles against the truth: right after the capture (subject still in the
    # T-pose) every angle agrees; over the take, the knee (still legs) agrees too. The
    # error of moving segments is the orientation filter's (printed, see README).
    first = [r for r in rows if r["pw"] and float(r["t"]) < 1.0]
    errors = {}
    for joint in runtime.joint_names:
        est = np.array([float(r[joint]) for r in rows if r["pw"]])
        true = np.array([float(r[f"truth_{joint}"]) for r in rows if r["pw"]])
        errors[joint] = float(np.sqrt(np.mean((est - true) ** 2)))
        early = [abs(float(r[joint]) - float(r[f"truth_{joint}"])) for r in first]
        assert max(early) < 3.0, (joint, max(early))
    print("joint angle RMS error over the take, deg:",
          {k: round(v, 1) for k, v in errors.items()})
    assert errors["right_knee_flexion"] < 3.0, errors
    # node orientation against truth, and sign continuity per node
    for name in runtime.nodes.names():
        q = np.array([[float(r[c]) for c in ("qw", "qx", "qy", "qz")]
                      for r in rows if r["node"] == name])
        assert np.all(np.sum(q[1:] * q[:-1], axis=1) > 0)


class RawWebSocket:
    """A WebSocket client on a bare socket that reads only when told to: a browser tab
    that stalls (client libraries read ahead into their own memory, which would hide
    what the server does). Receive buffer small and fixed (no autotuning)."""

    def __init__(self, url: str, path: str) -> None:
        host, port = url.split("//", 1)[1].split("/", 1)[0].rsplit(":", 1)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        self.sock.connect((host, int(port)))
        key = base64.b64encode(os.urandom(16)).decode()
        self.sock.sendall(
            f"GET {path} HTTP/1.1\r\nHost: {host}:{port}\r\nUpgrade: websocket\r\n"
            f"Connection: Upgrade\r\nSec-WebSocket-Key: {key}\r\n"
            "Sec-WebSocket-Version: 13\r\n\r\n".encode())
        self.buf = bytearray()
        while b"\r\n\r\n" not in self.buf:
            self.buf += self.sock.recv(4096)
        head, _, rest = bytes(self.buf).partition(b"\r\n\r\n")
        assert head.startswith(b"HTTP/1.1 101"), head
        self.buf = bytearray(rest)
        self.bytes_received = len(rest)

    def recv_text(self, timeout_s: float = 10.0) -> str:
        """The next text message (server frames are unmasked; no fragmentation here)."""
        self.sock.settimeout(timeout_s)
        while True:
            frame = self._frame()
            if frame is not None:
                return frame
            chunk = self.sock.recv(65536)
            assert chunk, "server closed the connection"
            self.bytes_received += len(chunk)
            self.buf += chunk

    def _frame(self) -> str | None:
        b = self.buf
        if len(b) < 2:
            return None
        length, offset = b[1] & 0x7F, 2
        if length == 126:
            if len(b) < 4:
                return None
            length, offset = int.from_bytes(b[2:4], "big"), 4
        elif length == 127:
            if len(b) < 10:
                return None
            length, offset = int.from_bytes(b[2:10], "big"), 10
        if len(b) < offset + length:
            return None
        assert b[0] == 0x81, f"expected one text frame, got 0x{b[0]:02x}"
        text = bytes(b[offset:offset + length]).decode()
        del b[:offset + length]
        return text

    def close(self) -> None:
        self.sock.close()


def test_ws_pose_stalled_reader_gets_newest_and_does_not_slow_others(
        live: tuple[str, Runtime]) -> None:
    url, runtime = live
    ws_url = url.replace("http", "ws") + "/ws/pose"
    backlog_bytes = 2_000_000  # what a per-client queue would hold after the stall

    async def scenario() -> tuple[list[int], int, int, int, int]:
        fast_seqs: list[int] = []
        fast_bytes = 0
        # rate=0: a per-client queue would replay every pose published during the stall
        stalled = RawWebSocket(url, "/ws/pose?rate=0")
        try:
            async with websockets.connect(ws_url + "?rate=0") as fast:
                first = json.loads(stalled.recv_text())
                assert set(first) >= {"seq", "t", "segments", "joints", "nodes", "truth"}
                received_before = stalled.bytes_received

                async def read_fast() -> None:
                    nonlocal fast_bytes
                    while True:
                        text = await fast.recv()
                        fast_bytes += len(text)
                        fast_seqs.append(json.loads(text)["seq"])

                reader = asyncio.create_task(read_fast())
                published_before = runtime.publisher.snapshot.seq
                # the stalled client reads nothing until the other has been sent 2 MB
                for _ in range(600):
                    await asyncio.sleep(0.1)
                    if fast_bytes >= backlog_bytes:
                        break
                count_during_pause = len(fast_seqs)
                bytes_during_pause = fast_bytes
                newest_then = runtime.publisher.snapshot.seq
                # after the stall: what sat in the bounded socket buffers arrives first,
                # then the newest pose; never the backlog of the stall
                stalled_seqs: list[int] = []
                while not stalled_seqs or stalled_seqs[-1] < newest_then:
                    stalled_seqs.append(json.loads(
                        await asyncio.to_thread(stalled.recv_text))["seq"])
                stale_bytes = stalled.bytes_received - received_before
                reader.cancel()
        finally:
            stalled.close()
        # the fast client kept up with what was published while the other stalled
        published = newest_then - published_before
        assert published >= 50 and count_during_pause >= 0.5 * published - 1, (
            count_during_pause, published)
        assert fast_seqs == sorted(set(fast_seqs))
        return stalled_seqs, stale_bytes, published, bytes_during_pause, newest_then

    stalled_seqs, stale_bytes, published, bytes_during_pause, newest = asyncio.run(scenario())
    assert bytes_during_pause >= backlog_bytes, "the stall was too short to tell a queue apart"
    assert stalled_seqs == sorted(set(stalled_seqs)) and stalled_seqs[-1] >= newest
    # coalescing: the stalled client skipped poses (a queue would replay all of them);
    # what it receives stale is what the bounded buffers held: the server's 16 KiB write
    # limit and socket buffer, and this client's small receive buffer (measured: ~30 KB)
    assert len(stalled_seqs) < 0.2 * published, (len(stalled_seqs), published)
    assert stale_bytes < 150_000, stale_bytes


def test_ws_display_rate_sends_the_newest_pose_at_each_tick(
        live: tuple[str, Runtime]) -> None:
    """A display-rate stream (5 Hz here: poses come at about 100 Hz) sends, at each tick,
    the pose newest then: never older than a pose published before the last message
    arrived, never one held back from before. (``newest`` is read when the client gets a
    message; on a busy machine the client reads late and the next tick's message may
    already carry that same newest pose, hence ``<=``.)"""
    url, runtime = live

    async def receive() -> list[tuple[int, int]]:
        out: list[tuple[int, int]] = []  # (message seq, newest seq once it arrived)
        async with websockets.connect(url.replace("http", "ws") + "/ws/pose?rate=5") as ws:
            for _ in range(4):
                seq = json.loads(await ws.recv())["seq"]
                out.append((seq, runtime.publisher.snapshot.seq))
        return out

    got = asyncio.run(receive())
    for (seq, newest), (next_seq, _) in zip(got, got[1:], strict=False):
        assert seq <= newest <= next_seq and seq < next_seq, got


def test_ws_rejects_bad_rate(live: tuple[str, Runtime]) -> None:
    url, _ = live

    async def connect() -> tuple[int, str]:
        async with websockets.connect(url.replace("http", "ws") + "/ws/pose?rate=fast") as ws:
            with pytest.raises(websockets.ConnectionClosed) as info:
                await ws.recv()
            return info.value.rcvd.code, info.value.rcvd.reason

    code, reason = asyncio.run(connect())
    assert code == 1008 and "rate" in reason


def test_pose_endpoint_matches_contract(live: tuple[str, Runtime]) -> None:
    url, runtime = live
    pose = httpx.get(f"{url}/api/pose").json()
    assert pose["seq"] > 0 and set(pose["nodes"]) == set(runtime.nodes.names())
    seg = pose["segments"]["right_forearm"]
    assert len(seg["q_person"]) == 4 and len(seg["position"]) == 3
    assert set(pose["truth"]["joints"]) == set(pose["joints"])
    assert Path(runtime.data_dir).is_dir()


#: Phases of the simulated routine with no second of whole-body stillness in them (the
#: T-pose, the held lean and the middle of the squat have some).
CONTINUOUS_MOTION = ("arm_raise", "elbow_flexion", "forearm_rotation", "trunk_rotation",
                     "walk_in_place")


def test_heading_reset_waits_for_stillness_and_refuses_while_moving(
        live: tuple[str, Runtime]) -> None:
    url, runtime = live
    client = httpx.Client(base_url=url, timeout=30)
    simulation = simulation_of(runtime)
    person = simulation.simulation.person
    before = client.get("/api/calibration").json()["body"]
    assert before is not None and not before["heading_pending"]
    try:
        # moving (seen by the capture, and in a phase that never holds still): 409
        simulation.keep_moving()
        wait_for(lambda: runtime.body_calibration.tpose_status().moving_nodes
                 and person.phase(sim_time(runtime)) in CONTINUOUS_MOTION,
                 timeout_s=90, interval_s=0.05, what="the subject moving")
        r = client.post("/api/calibration/heading", json={"method": "reset"})
        assert r.status_code == 409, r.text
        assert r.json()["reason"] == "moving" and r.json()["moving_nodes"], r.json()
        assert client.get("/api/calibration").json()["body"]["created"] == before["created"]

        # held still: accepted once the stillness window is full; the new forward is the
        # way the trunk faces in the held posture
        simulation.hold_still()

        def reset() -> dict | None:
            r = client.post("/api/calibration/heading", json={"method": "reset"})
            if r.status_code == 409:
                assert r.json()["reason"] == "moving", r.json()
                return None
            assert r.status_code == 200, r.text
            return r.json()

        result = wait_for(reset, timeout_s=30, interval_s=0.25, what="a heading reset")
        assert result["applied_to_calibration"]
        q_trunk = person.segment_orientations(sim_time(runtime))["lower_chest"]
        expected = person.heading_deg + float(np.degrees(yaw_of(q_trunk)))
        error = (result["yaw_deg"] - expected + 180.0) % 360.0 - 180.0
        assert abs(error) < 3.0, (result["yaw_deg"], expected)
        after = client.get("/api/calibration").json()["body"]
        assert after["method"].endswith("+heading_reset") and after["nodes"] == before["nodes"]
    finally:
        simulation.keep_moving()
