"""Limits against accidents and abuse, each tried against a real uvicorn on loopback:

- a 10 MB JSON body (with and without Content-Length) is refused with 413 before it is
  parsed, with a short answer, while a ``/ws/pose`` client keeps its rate; a body within
  the limit that fails validation is not echoed back;
- 1,000 spellings of the scene page's path (``./`` repeated, ``.//``, ``%2e/``,
  ``index.html?x=``) leave the bridge's cache at one entry and the server's memory
  (this process's RSS) within 10 %;
- at most ``max_websockets`` websockets at a time, the next refused with 503 and why.

The figures are printed (``pytest -s``); the assertions allow an order of magnitude
over what was measured, so they catch a regression to the old behaviour (19.6 s for the
body, +240 MB for the paths), not a slow machine.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass

import httpx
import pytest
from security_support import PoseCounter, refused_status
from serve_support import running_server, wait_for

from ahrs_mocap.server.api.app import create_app
from ahrs_mocap.server.api.security import SecurityPolicy
from ahrs_mocap.server.settings import ServeSettings

pytestmark = pytest.mark.slow
POSE_RATE_HZ = 30


@dataclass(frozen=True)
class Live:
    url: str
    app: object


@pytest.fixture(scope="module")
def live(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Live]:
    from ahrs_mocap.server.scene.app_hook import attach_scene

    settings = ServeSettings(simulate=1, data_dir=tmp_path_factory.mktemp("limits"))
    app = create_app(settings, attach=[attach_scene])
    with running_server(app, ws="auto") as url:
        yield Live(url, app)


#: The client of the large bodies, run in its own process (its own interpreter lock, like
#: a real client): ten 10 MB JSON bodies, one every 0.2 s (a window of 2 s to measure the
#: pose stream's rate in), every other one chunked (no Content-Length), each followed by
#: a GET /api/status; prints one JSON object: the answers and the monotonic clock
#: (system-wide on Linux) at start and end.
UPLOADER = r"""
import json, sys, time, httpx
url = sys.argv[1]
body = b"[" + b"1," * (5 * 1024 * 1024 - 1) + b"1]"
chunks = [body[k:k + 65536] for k in range(0, len(body), 65536)]
out = []
with httpx.Client(base_url=url, timeout=60) as http:
    http.get("/api/status")
    start = time.monotonic()
    for i in range(10):
        time.sleep(max(0.0, start + 0.2 * i - time.monotonic()))  # the pace, not a wait
        content = body if i % 2 == 0 else iter(chunks)
        started = time.perf_counter()
        r = http.post("/api/calibration/heading", content=content,
                      headers={"content-type": "application/json"})
        elapsed = time.perf_counter() - started
        status = http.get("/api/status").status_code
        out.append({"status": r.status_code, "s": elapsed, "size": len(r.content),
                    "echo": b"1,1,1" in r.content, "detail": r.json()["detail"],
                    "status_after": status})
    time.sleep(max(0.0, start + 2.0 - time.monotonic()))
    end = time.monotonic()
print(json.dumps({"answers": out, "start": start, "end": end}))
"""


def test_a_10_mb_body_is_refused_at_once_while_the_pose_stream_keeps_its_rate(
        live: Live) -> None:
    ws_url = live.url.replace("http://", "ws://") + f"/ws/pose?rate={POSE_RATE_HZ}"
    counter = PoseCounter(ws_url).start()
    try:
        wait_for(lambda: len(counter.times) >= 80, timeout_s=60, what="80 pose messages")
        # the undisturbed rate: over messages 20..80 (the first ones may come in a burst)
        base_rate = 60 / (counter.times[80 - 1] - counter.times[20 - 1])
        done = subprocess.run([sys.executable, "-c", UPLOADER, live.url], capture_output=True,
                              text=True, timeout=300, check=True)
    finally:
        counter.stop()
    run = json.loads(done.stdout)
    answers, start, end = run["answers"], run["start"], run["end"]
    load_rate = counter.rate_between(start, end)
    during = [t for t in counter.times if start <= t <= end]
    gap = max((b - a for a, b in zip([start, *during], [*during, end], strict=True)),
              default=end - start)
    latencies = [a["s"] for a in answers]
    print(f"\n10 MB body -> 413 in {1000 * min(latencies):.1f}-"
          f"{1000 * max(latencies):.1f} ms ({len(answers)} requests in {end - start:.1f} s, "
          f"half chunked); /ws/pose {base_rate:.1f} msg/s before, {load_rate:.1f} msg/s "
          f"during (longest gap {1000 * gap:.0f} ms)")
    for answer in answers:
        assert answer["status"] == 413 and "too large" in answer["detail"], answer
        assert answer["size"] < 300 and not answer["echo"]
        assert answer["status_after"] == 200
    assert counter.error is None, counter.error
    assert max(latencies) < 2.0  # was 19.6 s, with the event loop blocked
    # was 0.6 msg/s (3 % of the rate before); the uploader's own process shares the
    # machine meanwhile: a suite run on three workers read 11.0 msg/s against 22.0 before
    assert load_rate > 0.25 * base_rate


def test_a_body_within_the_limit_is_not_echoed_in_its_422(live: Live) -> None:
    body = b"[" + b'"xxxxxxxxxxxxxxxxxxxxxxxxxxxxxx",' * 1500 + b'"x"]'  # ~50 KB
    assert len(body) < 64 * 1024
    r = httpx.post(f"{live.url}/api/calibration/heading", content=body,
                   headers={"content-type": "application/json"}, timeout=30)
    assert r.status_code == 422
    assert len(r.content) < 2000 and b"xxxxxxxxxx" not in r.content
    assert r.json()["detail"][0]["loc"] == ["body"]


def _rss_bytes() -> int:
    import psutil

    return int(psutil.Process().memory_info().rss)


def test_proxy_cache_stays_bounded_under_path_variants(live: Live) -> None:
    pytest.importorskip("psutil")
    bridge = live.app.state.viser_bridge
    variants = []
    for k in range(1, 1001):
        kind = k % 4
        if kind == 0:
            variants.append("/viser/" + "./" * (k % 300 + 1))
        elif kind == 1:
            variants.append("/viser/" + ".//" * (k % 200 + 1) + "index.html")
        elif kind == 2:
            variants.append("/viser/" + "%2e/" * (k % 250 + 1))
        else:
            variants.append(f"/viser/index.html?x={k}")
    with httpx.Client(base_url=live.url, timeout=60) as http:
        page = http.get("/viser/", headers={"accept-encoding": "identity"})
        assert page.status_code == 200
        for path in variants[:600]:  # warm up: worker threads and their malloc arenas
            http.get(path, headers={"accept-encoding": "identity"})
        before = _rss_bytes()
        started = time.perf_counter()
        for path in variants:
            r = http.get(path, headers={"accept-encoding": "identity"})
            assert r.status_code == 200 and len(r.content) == len(page.content), path[:60]
        elapsed = time.perf_counter() - started
        after = _rss_bytes()
    growth = (after - before) / before
    print(f"\n1000 path variants in {elapsed:.1f} s: RSS {before / 2**20:.0f} -> "
          f"{after / 2**20:.0f} MB ({100 * growth:+.1f} %), cache {len(bridge.cache)} "
          f"entries, {bridge.cache.size_bytes / 2**20:.2f} MB")
    assert len(bridge.cache) <= 2  # the page, perhaps also its gzip form
    assert growth < 0.10


def test_websockets_beyond_the_maximum_are_refused(tmp_path) -> None:  # noqa: ANN001
    import websockets.sync.client as client

    settings = ServeSettings(simulate=1, data_dir=tmp_path)
    app = create_app(settings, security=SecurityPolicy(max_websockets=3))
    with running_server(app, ws="auto") as url:
        ws_url = url.replace("http://", "ws://") + "/ws/pose"
        open_ones = [client.connect(ws_url) for _ in range(3)]
        try:
            for ws in open_ones:
                ws.recv(timeout=10)
            try:
                client.connect(ws_url, open_timeout=10)
            except Exception as refused:  # noqa: BLE001 - inspected below
                response = refused.response  # type: ignore[attr-defined]
                assert response.status_code == 503
                assert b"too many websocket connections: at most 3" in response.body
            else:
                raise AssertionError("a fourth websocket was accepted")
            open_ones.pop().close()
            wait_for(lambda: refused_status(ws_url) is None, timeout_s=10,
                     what="a free websocket slot after one closed")
        finally:
            for ws in open_ones:
                ws.close()
