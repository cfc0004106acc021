"""The viser bridge: viser's page and websocket served through the FastAPI origin."""

from __future__ import annotations

import urllib.error
import urllib.request

import pytest
from app_client import AppClient
from browser_support import (
    SCENE_PAGE,
    chromium_page,
    non_blank_fraction,
    saturated_fraction,
    save_screenshot,
    serve_in_thread,
    wait_for_webgl,
    wait_until,
)
from fastapi import FastAPI
from websockets.exceptions import ConnectionClosed, InvalidStatus
from websockets.sync.client import connect as ws_connect

from ahrs_mocap.server.scene.viser_bridge import ViserBridge, mount_viser, start_viser_server

viser = pytest.importorskip("viser")
SUBPROTOCOL = f"viser-v{viser.__version__}"



@pytest.fixture
def app_and_bridge(viser_server: viser.ViserServer) -> tuple[FastAPI, ViserBridge]:
    app = FastAPI()

    @app.get("/api/ping")
    def ping() -> dict[str, str]:
        return {"pong": "yes"}

    return app, mount_viser(app, viser_server)


def test_viser_binds_loopback_on_a_free_port(viser_server: viser.ViserServer) -> None:
    assert viser_server.get_host() == "127.0.0.1"
    assert viser_server.get_port() > 0


def test_page_is_served_at_root_and_under_the_prefix(app_and_bridge) -> None:
    app, _ = app_and_bridge
    with AppClient(app) as client:
        root = client.get("/")
        prefixed = client.get("/viser/")
        assert root.status_code == prefixed.status_code == 200
        assert root.headers["content-type"].startswith("text/html")
        assert root.content == prefixed.content
        assert b"<html" in root.content[:2000].lower()
        assert client.get("/api/ping").json() == {"pong": "yes"}  # other routes unaffected
        assert client.get("/viser/no-such-file.js").status_code == 404
        assert client.get("/viser/..%2f..%2fpyproject.toml").status_code == 404


def test_page_keeps_gzip_when_the_browser_accepts_it(app_and_bridge) -> None:
    app, _ = app_and_bridge
    with AppClient(app) as client:
        plain = client.get("/", headers={"accept-encoding": "identity"})
        zipped = client.get("/", headers={"accept-encoding": "gzip"})
        assert "content-encoding" not in plain.headers or (
            plain.headers["content-encoding"] == "identity"
        )
        assert zipped.headers["content-encoding"] == "gzip"
        assert zipped.content == plain.content  # httpx decodes gzip


def _upstream_clients(server: viser.ViserServer) -> int:
    """Websocket connections viser holds (including ones that sent no camera yet)."""
    return len(server._websock_server._client_state_from_id)


def test_websocket_passes_subprotocol_and_binary_frames(app_and_bridge, viser_server) -> None:
    app, bridge = app_and_bridge
    with serve_in_thread(app) as base_url:
        assert urllib.request.urlopen(base_url + "/").status == 200
        for path in ("/", "/viser"):
            with ws_connect(
                base_url.replace("http://", "ws://") + path, subprotocols=[SUBPROTOCOL]
            ) as ws:
                assert ws.subprotocol == SUBPROTOCOL
                first = ws.recv(timeout=10)  # viser's initial scene state, msgpack
                assert isinstance(first, bytes) and len(first) > 0
                assert bridge.open_websockets == 1
                assert _upstream_clients(viser_server) == 1
            wait_until(lambda: bridge.open_websockets == 0, timeout_s=10, what="bridge cleanup")
            wait_until(
                lambda: _upstream_clients(viser_server) == 0,
                timeout_s=10,
                what="viser to drop the upstream connection",
            )


def test_version_mismatch_is_closed_with_viser_code(app_and_bridge) -> None:
    app, bridge = app_and_bridge
    with serve_in_thread(app) as base_url:
        with ws_connect(base_url.replace("http://", "ws://"), subprotocols=["viser-v0.0.1"]) as ws:
            with pytest.raises(ConnectionClosed) as closed:
                while True:
                    ws.recv(timeout=10)
        assert closed.value.rcvd is not None
        assert closed.value.rcvd.code == 1002
        assert "mismatch" in closed.value.rcvd.reason.lower()
        wait_until(lambda: bridge.open_websockets == 0, timeout_s=10, what="bridge cleanup")


def test_unreachable_viser_refuses_the_page_and_the_websocket() -> None:
    app = FastAPI()
    server = start_viser_server()
    mount_viser(app, server)
    server.stop()
    with serve_in_thread(app) as base_url:
        with pytest.raises(urllib.error.HTTPError) as page:
            urllib.request.urlopen(base_url + "/")
        assert page.value.code == 502
        with pytest.raises((InvalidStatus, ConnectionClosed)):
            with ws_connect(base_url.replace("http://", "ws://"), subprotocols=[SUBPROTOCOL]) as ws:
                ws.recv(timeout=10)


def test_viser_stopping_closes_the_browser_side() -> None:
    server = start_viser_server()
    app = FastAPI()
    bridge = mount_viser(app, server)
    try:
        with serve_in_thread(app) as base_url:
            with ws_connect(base_url.replace("http://", "ws://"), subprotocols=[SUBPROTOCOL]) as ws:
                ws.recv(timeout=10)
                server.stop()
                with pytest.raises(ConnectionClosed):
                    while True:
                        ws.recv(timeout=10)
            wait_until(lambda: bridge.open_websockets == 0, timeout_s=10, what="bridge cleanup")
    finally:
        server.stop()


def test_prefix_is_checked(viser_server) -> None:
    with pytest.raises(ValueError, match="prefix"):
        mount_viser(FastAPI(), viser_server, prefix="viser/")


@pytest.mark.browser
def test_scene_loads_in_chromium_through_the_app_origin_only(app_and_bridge, viser_server) -> None:
    app, bridge = app_and_bridge
    with serve_in_thread(app) as base_url, chromium_page() as page:
        requests: list[str] = []
        sockets: list[str] = []
        page.on("request", lambda r: requests.append(r.url))
        page.on("websocket", lambda ws: sockets.append(ws.url))
        page.goto(base_url + SCENE_PAGE)
        wait_for_webgl(page)
        wait_until(lambda: len(viser_server.get_clients()) == 1, what="viser client via bridge")
        viser_server.scene.add_icosphere(
            "/probe", radius=0.6, color=(220, 30, 30), position=(0.0, 0.0, 0.0)
        )
        wait_until(
            lambda: page.get_by_text("probe").count() > 0, what="the probe in the scene tree"
        )
        wait_until(
            lambda: saturated_fraction(save_screenshot(page, "scene_bridge_probe")) > 0.005,
            what="the red probe to be drawn",
        )
        png = save_screenshot(page, "scene_bridge_probe")
        assert non_blank_fraction(png) > 0.005
        origin = base_url.removeprefix("http://")
        assert sockets and all(url.startswith(f"ws://{origin}") for url in sockets), sockets
        http = [u for u in requests if u.startswith("http")]
        assert http and all(u.startswith(base_url) for u in http), http
        assert bridge.open_websockets == 1
        page.goto("about:blank")
        wait_until(lambda: bridge.open_websockets == 0, what="the bridge to close on page exit")
        wait_until(lambda: len(viser_server.get_clients()) == 0, what="viser to drop the client")
