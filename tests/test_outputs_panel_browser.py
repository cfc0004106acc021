"""The panel's Outputs folder in headless Chromium: set the VMC receiver and tick "VMC over
OSC", and bundles reach a real python-osc UDP server on loopback; a receiver typed while
VMC is on takes the bundles; tick "LSL pose outlet" and a real pylsl inlet resolves it; a
change made through ``PUT /api/outputs`` shows in the panel. LSL stays on this machine
(tests/conftest.py, LSLAPICFG)."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import httpx
import pytest
from browser_support import (
    SCENE_PAGE,
    chromium_page,
    require_chromium,
    save_screenshot,
    serve_in_thread,
    wait_for_webgl,
    wait_until,
)
from outputs_support import osc_receiver
from wizards_support import fold_folder

from ahrs_mocap.server.api.app import create_app
from ahrs_mocap.server.runtime import Runtime
from ahrs_mocap.server.scene.app_hook import attach_scene
from ahrs_mocap.server.settings import ServeSettings

pylsl = pytest.importorskip("pylsl")

pytestmark = pytest.mark.browser


def _checkbox(page: Any, label: str) -> Any:
    return page.get_by_role("checkbox", name=label, exact=True)


def test_outputs_switched_from_the_panel(tmp_path: Path) -> None:
    require_chromium()
    name = f"mocap-panel-{os.getpid()}"  # not another suite's outlet on this machine
    runtime = Runtime(ServeSettings(simulate=2, data_dir=tmp_path, lsl_name=name))
    app = create_app(runtime, attach=[attach_scene])
    with osc_receiver() as (osc_port, recorder), serve_in_thread(app) as base_url, \
            chromium_page() as page:
        page.goto(base_url + SCENE_PAGE)
        wait_for_webgl(page)
        page.get_by_text("Outputs", exact=True).first.wait_for(timeout=120_000)
        fold_folder(page, "Outputs")  # folded at first: unfold
        vmc = _checkbox(page, "VMC over OSC")
        vmc.wait_for(timeout=30_000)
        assert not vmc.is_checked() and not runtime.outputs.status_of("vmc").enabled
        # viser's label does not name its input: the input in the label's row
        target = page.locator('xpath=//label[text()="VMC receiver"]/ancestor::div'
                              '[contains(@class, "mantine-Flex-root")][1]//input')
        target.fill(f"127.0.0.1:{osc_port}")
        target.press("Enter")
        vmc.click()
        wait_until(lambda: len(recorder.snapshot()) >= 20, timeout_s=30,
                   what="VMC bundles at the receiver")
        status = runtime.outputs.status_of("vmc")
        assert status.state == "running" and status.target == f"127.0.0.1:{osc_port}"
        page.get_by_text(f"sending to 127.0.0.1:{osc_port}").first.wait_for(timeout=30_000)
        # a new receiver typed while VMC is on: the bundles go there from then on
        with osc_receiver() as (other_port, other):
            target.fill(f"127.0.0.1:{other_port}")
            target.press("Enter")
            wait_until(lambda: len(other.snapshot()) >= 5, timeout_s=30,
                       what="VMC bundles at the second receiver")
            assert runtime.outputs.status_of("vmc").target == f"127.0.0.1:{other_port}"
            target.fill(f"127.0.0.1:{osc_port}")
            target.press("Enter")
            wait_until(lambda: runtime.outputs.status_of("vmc").target
                       == f"127.0.0.1:{osc_port}", timeout_s=30, what="back to the first")

        _checkbox(page, "LSL pose outlet").click()
        [info] = pylsl.resolve_byprop("name", name, timeout=20)
        inlet = pylsl.StreamInlet(info)
        try:
            sample, _ = inlet.pull_sample(timeout=20)
            assert sample is not None and len(sample) == info.channel_count() > 8
        finally:
            del inlet  # inlets go before the outlet
        save_screenshot(page, "outputs_panel")

        # switched off elsewhere: the panel follows
        r = httpx.put(f"{base_url}/api/outputs/vmc", json={"enabled": False})
        assert r.status_code == 200 and r.json()["state"] == "off"
        wait_until(lambda: not vmc.is_checked(), timeout_s=30,
                   what="the VMC checkbox cleared by the refresh")
        count = len(recorder.snapshot())
        httpx.put(f"{base_url}/api/outputs/lsl", json={"enabled": False})
        assert len(recorder.snapshot()) <= count + 2  # nothing after the switch-off
