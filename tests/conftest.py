"""Shared fixtures: where the shared data lives (docs/tests.md: ../shared or MOCAP_SHARED_DIR),
a viser server for the scene tests, and the check that every test opening Chromium is
marked ``browser``.

At import it asks numpy's BLAS for one thread (before any test imports numpy), and
(before any test imports pylsl) it points liblsl at ``tests/lsl_api.cfg``
through ``LSLAPICFG``, inherited by every process and subprocess of the suite: discovery
on this machine only, no IPv6, known peer and listen address 127.0.0.1, so no LSL packet
of the tests leaves loopback (liblsl reads its configuration once per process).
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

REPO_ROOT = Path(__file__).resolve().parent.parent
LSL_CONFIG = Path(__file__).resolve().parent / "lsl_api.cfg"
os.environ["LSLAPICFG"] = str(LSL_CONFIG)
# numpy's BLAS in one thread, as `mocap serve` runs it (docs/design.md): on a 2-core
# machine running two workers, OpenBLAS's caller spins while its second thread waits for
# a core (one background fit measured 0.41 s of CPU that way, against 2 ms)
for _name in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_name, "1")


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """Files with browser tests first, each file's tests in their order.

    ``make test`` runs the suite on two pytest-xdist workers, one file per worker at a
    time (``--dist loadfile``), handed out in this order: the long files first, so that
    no worker is left with a minute of browser tests while the other one idles (the
    longest-first rule of scheduling). Files stay whole, so module fixtures are built once.
    """
    browser_files = {item.path for item in items if item.get_closest_marker("browser")}
    items.sort(key=lambda item: item.path not in browser_files)


@pytest.hookimpl(tryfirst=True)
def pytest_runtest_setup(item: pytest.Item) -> None:
    """Tell browser_support whether this test is marked ``browser`` (before its fixtures,
    module-scoped ones included, are set up); before any other test, close the shared
    Chromium (Playwright's event loop would break ``asyncio.run``)."""
    import browser_support

    marked = item.get_closest_marker("browser") is not None
    browser_support.current_test_marked_browser = marked
    if not marked:
        browser_support.close_shared_browser()


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item: pytest.Item, call: pytest.CallInfo[None]) -> Iterator[None]:
    """A failing test with a browser page (a ``page`` fixture of browser_support's
    ``chromium_page``) reports the page's console errors and websocket events: whether
    the scene's websocket closed, reopened or stayed open while the panel stopped changing
    tells a dropped connection from a server that stopped sending."""
    outcome = yield
    report = outcome.get_result()
    if not report.failed:
        return
    page = getattr(item, "funcargs", {}).get("page")
    for attribute, title in (("websocket_events", "browser websockets"),
                             ("console_errors", "browser console errors")):
        lines = getattr(page, attribute, None)
        if lines is not None:
            report.sections.append((title, "\n".join(lines[-40:]) or "(none)"))


def pytest_sessionfinish(session: pytest.Session) -> None:
    import browser_support

    browser_support.close_shared_browser()


def shared_dir() -> Path | None:
    """The shared folder: $MOCAP_SHARED_DIR, else ../shared beside the checkout."""
    env = os.environ.get("MOCAP_SHARED_DIR")
    candidates = [Path(env)] if env else []
    candidates.append(REPO_ROOT.parent / "shared")
    for c in candidates:
        if c.is_dir():
            return c
    return None


@pytest.fixture(scope="session")
def broad_dir() -> Path:
    """Folder of the BROAD trials; skips the test when it is absent."""
    base = shared_dir()
    d = base / "data" / "broad" if base else None
    if d is None or not any(d.glob("*.npz")):
        pytest.skip(
            "BROAD data not found: set MOCAP_SHARED_DIR or put ../shared/data/broad"
            " beside the checkout"
        )
    return d


@pytest.fixture
def viser_server() -> Iterator[Any]:
    """A viser server on a free loopback port (``server.scene.viser_bridge``), stopped after
    the test; skips when viser is not installed."""
    pytest.importorskip("viser")
    from ahrs_mocap.server.scene.viser_bridge import start_viser_server

    server = start_viser_server()
    try:
        yield server
    finally:
        server.stop()
