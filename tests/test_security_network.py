"""A server bound to every interface (``0.0.0.0``, for these checks only, reached through
127.0.0.1: nothing is sent to any other address) needs its token: 401 everywhere without
it, 200 with it (the link's ``?token=`` then the cookie after the 303, or a bearer header),
401 for a wrong one; the same over TLS, where the cookie is Secure."""

from __future__ import annotations

import shutil
import ssl
import subprocess
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
from security_support import raw_upgrade, refused_status
from serve_support import running_server

from ahrs_mocap.server.api.app import create_app
from ahrs_mocap.server.settings import ServeSettings

pytestmark = pytest.mark.slow
viser = pytest.importorskip("viser")
SUBPROTOCOL = f"viser-v{viser.__version__}"
TOKEN = "network-test-token-5Qm2xZ0aVd"
PAGES = ("/", "/viser/", "/recordings", "/docs", "/openapi.json", "/web/recordings.html",
         "/api/status", "/api/recordings", "/api/pose")


@pytest.fixture(scope="module")
def network_url(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    from ahrs_mocap.server.scene.app_hook import attach_scene

    settings = ServeSettings(simulate=1, host="0.0.0.0", token=TOKEN,
                             data_dir=tmp_path_factory.mktemp("network"))
    with running_server(create_app(settings, attach=[attach_scene]), host="0.0.0.0",
                        ws="auto") as url:
        yield url


def test_without_a_token_everything_is_401(network_url: str) -> None:
    port = int(network_url.rsplit(":", 1)[1])
    with httpx.Client(base_url=network_url, timeout=30) as http:
        for path in PAGES:
            r = http.get(path)
            assert r.status_code == 401, path
            assert "access token" in r.json()["detail"]
            assert r.headers["www-authenticate"].startswith("Bearer")
        assert http.post("/api/recordings").status_code == 401
        assert http.get("/api/recordings").status_code == 401
    ws = network_url.replace("http://", "ws://")
    for path in ("/ws/pose", "/", "/viser"):
        assert refused_status(f"{ws}{path}", subprotocols=[SUBPROTOCOL]) == 401, path
        answer = raw_upgrade(port, path, {"Host": f"127.0.0.1:{port}"})
        assert answer.status == 401 and b"access token" in answer.body


def test_wrong_tokens_are_401(network_url: str) -> None:
    ws = network_url.replace("http://", "ws://")
    port = network_url.rsplit(":", 1)[1]
    with httpx.Client(base_url=network_url, timeout=30) as http:
        for path in ("/", "/api/status"):
            r = http.get(path, params={"token": TOKEN + "x"})
            assert r.status_code == 401 and r.json()["detail"] == "wrong access token"
            assert "set-cookie" not in r.headers
            r = http.get(path, headers={"authorization": f"Bearer {TOKEN[:-1]}"})
            assert r.status_code == 401
            r = http.get(path, headers={"cookie": f"mocap-token-{port}=forged"})
            assert r.status_code == 401
    assert refused_status(f"{ws}/ws/pose?token=nope") == 401
    assert refused_status(f"{ws}/ws/pose",
                          additional_headers={"Authorization": "Bearer nope"}) == 401


def test_the_link_signs_in_with_a_cookie_after_a_303(network_url: str) -> None:
    ws = network_url.replace("http://", "ws://")
    with httpx.Client(base_url=network_url, timeout=30) as http:
        r = http.get("/", params={"token": TOKEN})
        assert r.status_code == 303 and r.headers["location"] == "/"
        cookie = r.headers["set-cookie"]
        assert "HttpOnly" in cookie and "SameSite=Lax" in cookie and "Path=/" in cookie
        assert TOKEN not in cookie and "Secure" not in cookie  # plain HTTP
        r = http.get("/recordings", params={"token": TOKEN, "x": "1"})
        assert r.status_code == 303 and r.headers["location"] == "/recordings?x=1"
        # httpx kept the cookie, as a browser does: every page and the API are 200
        for path in PAGES:
            assert http.get(path).status_code == 200, path
        take = http.post("/api/recordings", headers={"origin": network_url})
        assert take.status_code == 201
        assert http.post(f"/api/recordings/{take.json()['id']}/stop").status_code == 200
        cookie_header = "; ".join(f"{k}={v}" for k, v in http.cookies.items())
    for path in ("/ws/pose", "/", "/viser"):
        assert refused_status(f"{ws}{path}", origin=network_url, subprotocols=[SUBPROTOCOL],
                              additional_headers={"Cookie": cookie_header}) is None, path


def test_bearer_and_query_tokens_for_scripts(network_url: str) -> None:
    ws = network_url.replace("http://", "ws://")
    bearer = {"authorization": f"Bearer {TOKEN}"}
    with httpx.Client(base_url=network_url, timeout=30, headers=bearer) as http:
        for path in PAGES:
            assert http.get(path).status_code == 200, path
        take = http.post("/api/recordings")
        assert take.status_code == 201
        assert http.post(f"/api/recordings/{take.json()['id']}/stop").status_code == 200
    r = httpx.post(f"{network_url}/api/recordings", params={"token": TOKEN})  # no redirect
    assert r.status_code == 201
    httpx.post(f"{network_url}/api/recordings/{r.json()['id']}/stop", params={"token": TOKEN})
    assert refused_status(f"{ws}/ws/pose", additional_headers={"Authorization":
                                                               f"Bearer {TOKEN}"}) is None
    assert refused_status(f"{ws}/ws/pose?token={TOKEN}") is None
    # a token does not lift the other checks
    r = httpx.post(f"{network_url}/api/recordings", headers={**bearer, "origin":
                                                             "http://evil.example"})
    assert r.status_code == 403


@pytest.fixture(scope="module")
def tls_files(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    if shutil.which("openssl") is None:
        pytest.skip("the TLS test makes its certificate with the openssl command")
    folder = tmp_path_factory.mktemp("tls")
    cert, key = folder / "cert.pem", folder / "key.pem"
    subprocess.run(
        ["openssl", "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-days", "1",
         "-keyout", str(key), "-out", str(cert), "-subj", "/CN=127.0.0.1",
         "-addext", "subjectAltName=IP:127.0.0.1"],
        check=True, capture_output=True, timeout=60)
    return cert, key


def test_tls_serves_https_with_a_secure_cookie(tls_files: tuple[Path, Path],
                                               tmp_path: Path) -> None:
    cert, key = tls_files
    settings = ServeSettings(simulate=1, token=TOKEN, data_dir=tmp_path,
                             tls_cert=cert, tls_key=key)
    context = ssl.create_default_context(cafile=str(cert))
    with running_server(create_app(settings), tls=(str(cert), str(key)), ws="auto") as url:
        assert url.startswith("https://127.0.0.1:")
        with httpx.Client(base_url=url, verify=context, timeout=30) as http:
            assert http.get("/api/status").status_code == 401
            r = http.get("/", params={"token": TOKEN})
            assert r.status_code == 303 and "Secure" in r.headers["set-cookie"]
            assert http.get("/api/status").status_code == 200
        with pytest.raises(httpx.HTTPError):
            httpx.get(f"{url}/api/status", verify=True, timeout=10)  # self-signed: untrusted
        port = int(url.rsplit(":", 1)[1])
        upgrade = {"Host": f"127.0.0.1:{port}", "Authorization": f"Bearer {TOKEN}"}
        accepted = raw_upgrade(port, "/ws/pose", {**upgrade, "Origin": url}, tls=context)
        assert accepted.status == 101
        # the page origin of a wss socket is https://..., not http://...
        plain = url.replace("https://", "http://")
        refused = raw_upgrade(port, "/ws/pose", {**upgrade, "Origin": plain}, tls=context)
        assert refused.status == 403 and b"origin" in refused.body
