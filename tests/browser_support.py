"""Shared harness for tests in a real browser (headless Chromium via Playwright).

Chromium is Debian's package at ``/usr/bin/chromium`` (never ``playwright install``);
tests skip with a reason when it is absent, and fail unless marked ``browser``. One
Chromium serves every browser test of a session, a fresh context per page.
Screenshots go to ``test-artifacts/`` at the repository root (gitignored; tests never
write tracked files). Also here: a uvicorn server on a free loopback port in a thread,
and pixel statistics of screenshots.

Typical use::

    with serve_in_thread(app) as base_url, chromium_page() as page:
        page.goto(base_url + SCENE_PAGE)
        wait_for_webgl(page)
        png = save_screenshot(page, "scene_loaded")
        assert non_blank_fraction(png) > 0.02
"""

from __future__ import annotations

import base64
import contextlib
import io
import socket
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import pytest
from numpy.typing import NDArray
from serve_support import running_server

if TYPE_CHECKING:
    from playwright.sync_api import Page

REPO_ROOT = Path(__file__).resolve().parent.parent
ARTIFACTS_DIR = REPO_ROOT / "test-artifacts"
CHROMIUM_PATH = Path("/usr/bin/chromium")
CHROMIUM_ARGS = (
    "--no-sandbox",
    "--disable-gpu",
    "--enable-unsafe-swiftshader",
    "--disable-dev-shm-usage",
    "--disable-background-networking",
    "--no-first-run",
    "--disable-component-update",
    "--disable-sync",
)
#: Viewport of test pages, CSS pixels (SwiftShader's cost grows with the pixel count).
VIEWPORT = {"width": 960, "height": 600}

#: The scene's page at a fixed pixel ratio. On a slow machine viser lowers the render
#: resolution by itself (its adaptive DPR: 1 -> 0.875 -> 0.75 within a minute with two
#: busy cores), which moves every edge of the scene in a screenshot: two shots of one
#: pose would differ, and a still scene would look moved. Fixed below viser's floor
#: (0.75), at 0.5: the page renders in software, and every Playwright step waits for
#: the page's main thread (the first-session tests took 200 s at 0.75, 164 s at 0.5 and
#: 142 s at 0.25 on a quiet machine); at 1 a suite run with two pages rendering on a
#: busy machine saw both pages stop changing for a minute.
SCENE_PAGE = "/?fixedDpr=0.5"


#: Whether the test running now is marked ``browser`` (set by conftest.py for every test;
#: None outside pytest). A test that opens Chromium without the mark fails: the fast loop
#: ``pytest -m "not browser"`` must never start a browser.
current_test_marked_browser: bool | None = None


def require_chromium() -> None:
    """Skip the calling test when Debian's Chromium or the playwright package is absent;
    fail it when it is not marked ``browser``."""
    if current_test_marked_browser is False:
        raise RuntimeError(
            "this test uses Chromium but is not marked browser: add "
            "pytestmark = pytest.mark.browser (the fast loop runs -m 'not browser')"
        )
    if not CHROMIUM_PATH.exists():
        pytest.skip(f"headless browser tests need Debian's chromium at {CHROMIUM_PATH}")
    pytest.importorskip("playwright.sync_api", reason="browser tests need the playwright package")


def free_port() -> int:
    """A TCP port free on 127.0.0.1 right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def serve_in_thread(app: Any, *, timeout_s: float = 15.0, port: int | None = None
                    ) -> contextlib.AbstractContextManager[str]:
    """Run an ASGI app under uvicorn on 127.0.0.1 (``port``, default a free one); yield
    its base URL (:func:`serve_support.running_server`: shut down and joined on exit),
    with uvicorn's default websocket implementation, as ``mocap serve``."""
    return running_server(app, timeout_s=timeout_s, port=0 if port is None else port,
                          ws="auto")


class _SharedBrowser:
    """One headless Chromium for the browser tests of a session (starting one costs
    seconds, more on a busy machine); each :func:`chromium_page` gets a fresh context
    (its own cookies, storage and downloads) in it. Playwright's sync API runs an event
    loop on this thread, so :func:`close_shared_browser` must run before a test calls
    ``asyncio.run`` (conftest.py closes it before every test not marked ``browser``)."""

    def __init__(self) -> None:
        self.playwright: Any = None
        self.browser: Any = None

    def get(self) -> Any:
        if self.browser is not None and self.browser.is_connected():
            return self.browser
        self.close()
        from playwright.sync_api import sync_playwright

        self.playwright = sync_playwright().start()
        self.browser = self.playwright.chromium.launch(
            executable_path=str(CHROMIUM_PATH), headless=True, args=list(CHROMIUM_ARGS)
        )
        return self.browser

    def close(self) -> None:
        browser, playwright = self.browser, self.playwright
        self.browser = self.playwright = None
        if browser is not None:
            with contextlib.suppress(Exception):
                browser.close()
        if playwright is not None:
            playwright.stop()


_shared_browser = _SharedBrowser()


def close_shared_browser() -> None:
    """Close the Chromium shared by the browser tests (nothing if none runs)."""
    _shared_browser.close()


@contextlib.contextmanager
def chromium_page(*, viewport: dict[str, int] | None = None) -> Iterator[Page]:
    """A page in a fresh browser context of the shared headless Chromium; the context
    (cookies, storage, downloads) is closed on exit.

    ``viewport``: ``{"width": W, "height": H}`` CSS pixels, default :data:`VIEWPORT`.

    Skips the test when Chromium or playwright is missing. Console errors are kept in
    ``page.console_errors`` (a list of str) for assertions and failure messages, and the
    page's websockets opening and closing in ``page.websocket_events`` (a list of str,
    each with the time since the page opened); a failing test shows both
    (tests/conftest.py).
    """
    require_chromium()
    context = _shared_browser.get().new_context(
        viewport=viewport or VIEWPORT, accept_downloads=True
    )
    try:
        page = context.new_page()
        errors: list[str] = []
        page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
        page.console_errors = errors  # type: ignore[attr-defined]
        page.websocket_events = _follow_websockets(page)  # type: ignore[attr-defined]
        yield page
    finally:
        context.close()


def _follow_websockets(page: Page) -> list[str]:
    """A list that gets a line each time one of ``page``'s websockets opens or closes."""
    opened = time.monotonic()
    events: list[str] = []

    def note(text: str) -> None:
        events.append(f"{time.monotonic() - opened:7.1f} s  {text}")

    def on_websocket(ws: Any) -> None:
        note(f"open {ws.url}")
        ws.on("close", lambda _ws: note(f"closed {ws.url}"))
        ws.on("socketerror", lambda error: note(f"error {ws.url}: {error}"))

    page.on("websocket", on_websocket)
    return events


def webgl_context_exists(page: Page) -> bool:
    """True when the page has a canvas with a live WebGL or WebGL2 context.

    three.js creates the context itself, so ``getContext`` with the same type returns
    it (and never a fresh one of another type on a canvas already bound to one).
    """
    return bool(
        page.evaluate(
            """() => Array.from(document.querySelectorAll('canvas')).some(c => {
                const gl = c.getContext('webgl2') || c.getContext('webgl');
                return gl !== null && !gl.isContextLost();
            })"""
        )
    )


def wait_for_webgl(page: Page, *, timeout_s: float = 30.0) -> None:
    """Wait until a canvas with a WebGL context exists; raise AssertionError if not."""
    page.wait_for_selector("canvas", state="attached", timeout=timeout_s * 1000)
    wait_until(lambda: webgl_context_exists(page), timeout_s=timeout_s, what="a WebGL context")


def wait_until(
    condition: Callable[[], bool], *, timeout_s: float = 30.0, what: str = "condition"
) -> None:
    """Poll ``condition`` every 50 ms until true; AssertionError after ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
        time.sleep(0.05)


def pump_until(
    page: Page, condition: Callable[[], bool], *, timeout_s: float = 30.0,
    what: str = "condition",
) -> None:
    """Like :func:`wait_until` for a condition set by a Playwright event handler
    (``page.on("dialog", ...)``): the sync API runs handlers only inside its own calls,
    so this waits with ``page.wait_for_timeout`` (which dispatches them), not a sleep."""
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
        page.wait_for_timeout(50)


def screenshot_png(page: Page) -> bytes:
    """The page's viewport as PNG bytes, taken through the DevTools protocol.

    ``page.screenshot`` first waits for web fonts, which under load sometimes never
    settles in headless Chromium (a 30 s timeout); ``Page.captureScreenshot`` does not.
    """
    session = page.context.new_cdp_session(page)
    try:
        reply = session.send("Page.captureScreenshot", {"format": "png", "optimizeForSpeed": True})
    finally:
        session.detach()
    return base64.b64decode(reply["data"])


def save_screenshot(page: Page, name: str) -> Path:
    """Screenshot the viewport into ``test-artifacts/<name>.png``; return the path."""
    ARTIFACTS_DIR.mkdir(parents=True, exist_ok=True)
    path = ARTIFACTS_DIR / f"{name}.png"
    path.write_bytes(screenshot_png(page))
    return path


def wait_for_screenshot(
    page: Page,
    name: str,
    condition: Callable[[Path], bool],
    *,
    timeout_s: float = 60.0,
    what: str = "the screenshot",
) -> Path:
    """Screenshot into ``test-artifacts/<name>.png`` until one satisfies ``condition``;
    return that one (assert on it, not on a later shot: the scene moves on). A shot takes
    as long as the page needs to draw it, so this polls as fast as the page allows.
    AssertionError after ``timeout_s`` (the last shot stays in test-artifacts/)."""
    deadline = time.monotonic() + timeout_s
    while True:
        path = save_screenshot(page, name)
        if condition(path):
            return path
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}: {path}")


def load_rgb(png: Path | bytes) -> NDArray[np.int16]:
    """Pixels of a PNG as an int16 array of shape (H, W, 3), values 0..255."""
    from PIL import Image

    source = io.BytesIO(png) if isinstance(png, bytes) else png
    with Image.open(source) as image:
        return np.asarray(image.convert("RGB"), dtype=np.int16)


def background_colour(rgb: NDArray[np.int16]) -> NDArray[np.int16]:
    """The most frequent colour of an image (its background), shape (3,)."""
    flat = rgb.reshape(-1, 3)
    colours, counts = np.unique(flat, axis=0, return_counts=True)
    return colours[int(np.argmax(counts))]


def non_blank_fraction(
    png: Path | bytes,
    *,
    region: tuple[slice, slice] | None = None,
    threshold: int = 24,
) -> float:
    """Fraction of pixels whose colour differs from the background by > ``threshold``.

    ``region`` (rows, cols) restricts the statistic, e.g. to the 3D view without the
    panel; the background is the most frequent colour inside the region. The
    difference is the largest absolute difference over R, G and B (0..255).
    """
    rgb = load_rgb(png)
    if region is not None:
        rgb = rgb[region]
    if rgb.size == 0:
        raise ValueError("region selects no pixels")
    diff = np.abs(rgb - background_colour(rgb)).max(axis=-1)
    return float(np.mean(diff > threshold))


def changed_fraction(
    png_a: Path | bytes,
    png_b: Path | bytes,
    *,
    region: tuple[slice, slice] | None = None,
    threshold: int = 24,
) -> float:
    """Fraction of pixels that changed by > ``threshold`` (max over RGB) between two shots."""
    a, b = load_rgb(png_a), load_rgb(png_b)
    if a.shape != b.shape:
        raise ValueError(f"screenshots differ in size: {a.shape} vs {b.shape}")
    if region is not None:
        a, b = a[region], b[region]
    diff = np.abs(a - b).max(axis=-1)
    return float(np.mean(diff > threshold))


def colour_fraction(
    png: Path | bytes,
    rgb_colour: tuple[int, int, int],
    *,
    tolerance: int = 60,
    region: tuple[slice, slice] | None = None,
) -> float:
    """Fraction of pixels within ``tolerance`` (max over RGB) of ``rgb_colour``."""
    rgb = load_rgb(png)
    if region is not None:
        rgb = rgb[region]
    diff = np.abs(rgb - np.asarray(rgb_colour, dtype=np.int16)).max(axis=-1)
    return float(np.mean(diff <= tolerance))


def dismiss_notifications(page: Page) -> int:
    """Close viser's toast notifications (e.g. "Software WebGL rendering detected").

    Returns how many were closed. Useful before screenshots.
    """
    return int(
        page.evaluate(
            """() => {
                const buttons = document.querySelectorAll('.mantine-Notification-closeButton');
                buttons.forEach(b => b.click());
                return buttons.length;
            }"""
        )
    )


@contextlib.contextmanager
def notifications_hidden(page: Page) -> Iterator[None]:
    """Hide viser's toast notifications while inside (a style sheet, removed on exit):
    screenshots compared for the scene's motion must not count a toast that came or went
    between them (one may appear at any time, e.g. "Software WebGL rendering detected")."""
    page.evaluate(
        """() => {
            const style = document.createElement('style');
            style.id = 'test-hide-notifications';
            style.textContent = '[class*="mantine-Notification"] { display: none !important; }';
            document.head.appendChild(style);
        }"""
    )
    try:
        yield
    finally:
        page.evaluate("() => document.getElementById('test-hide-notifications')?.remove()")


def saturated_fraction(
    png: Path | bytes, *, min_chroma: int = 60, region: tuple[slice, slice] | None = None
) -> float:
    """Fraction of clearly coloured pixels (max - min over RGB > ``min_chroma``).

    The grid, the grey segments and the panel are nearly achromatic, so this counts
    the palette-coloured (instrumented) segments.
    """
    rgb = load_rgb(png)
    if region is not None:
        rgb = rgb[region]
    chroma = rgb.max(axis=-1) - rgb.min(axis=-1)
    return float(np.mean(chroma > min_chroma))
