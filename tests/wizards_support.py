"""The app the wizard tests click through: the simulated person (five nodes, truth
included), optionally a hand-held node tumbling with strong iron, the live skeleton and
the wizards in viser behind the FastAPI origin, served by uvicorn on a free port.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ahrs_mocap.server.runtime import Runtime, load_body
from ahrs_mocap.server.scene.mag_wizard_flow import MagWizardSettings
from ahrs_mocap.server.scene.tpose_wizard_flow import TposeWizardSettings
from ahrs_mocap.server.scene.wizards import WizardHandles, attach_wizards
from ahrs_mocap.server.settings import NodeSpec, ServeSettings
from ahrs_mocap.server.simulation.sensor_models import SensorErrorSettings
from ahrs_mocap.server.simulation.simulated_person import InProcessSimulation
from ahrs_mocap.server.simulation.tumbling_node import TumblingNode, TumblingSettings

HANDHELD = "handheld"


@dataclass(slots=True)
class WizardApp:
    base_url: str
    runtime: Runtime
    simulation: InProcessSimulation
    tumbling: TumblingNode | None
    wizards: WizardHandles
    data_dir: Path

    def start_person(self) -> None:
        """Start the runtime and with it the simulated person's clock now (t = 0: the
        T-pose hold begins) and the links."""
        self.runtime.start()


@contextlib.contextmanager
def wizard_app(
    data_dir: Path,
    *,
    tpose_hold_s: float = 5.0,
    handheld: TumblingSettings | None = None,
    tpose_settings: TposeWizardSettings | None = None,
    mag_settings: MagWizardSettings | None = None,
    start_person: bool = True,
    sensor: SensorErrorSettings | None = None,
    heading_aids: str = "constraints",
) -> Iterator[WizardApp]:
    """Start everything (the runtime and the person later with ``start_person=False``:
    call :meth:`WizardApp.start_person`, e.g. once the page has loaded); yield the app;
    stop everything (always). ``sensor``: the body nodes' sensor errors (default: the
    simulator's, with hard and soft iron). ``heading_aids``: default ``constraints``, no
    background magnetometer fits, so the wizards' explicit calibrations are what the
    tests see (a tumbling node would otherwise get a background fit before its wizard)."""
    from browser_support import serve_in_thread
    from fastapi import FastAPI

    from ahrs_mocap.fusion.pose import BodyPose
    from ahrs_mocap.server.api.app import create_app
    from ahrs_mocap.server.scene.live_scene import LiveScene
    from ahrs_mocap.server.scene.viser_bridge import mount_viser, start_viser_server

    body = load_body("five_node", height_m=1.75)
    simulation = InProcessSimulation(body=body, tpose_hold_s=tpose_hold_s, sensor=sensor)
    tumbling = TumblingNode(HANDHELD, settings=handheld) if handheld is not None else None
    specs = [NodeSpec(name=n, url=simulation.url(n)) for n in simulation.node_names]
    if tumbling is not None:
        specs.append(NodeSpec(name=HANDHELD, url=tumbling.url))
    runtime = Runtime(ServeSettings(nodes=specs, data_dir=data_dir, heading_aids=heading_aids),
                      simulation=simulation)
    viser_server = start_viser_server()
    holder: dict[str, Any] = {}

    def hook(app: FastAPI, rt: Runtime) -> Any:
        mount_viser(app, viser_server)
        scene = LiveScene(
            viser_server,
            rt.body,
            instrumented=rt.nodes.segment_of.values(),
            spare_nodes=[HANDHELD] if tumbling is not None else [],
        )
        cache: dict[str, Any] = {"seq": None, "value": (None, None)}

        def get_pose() -> tuple[Any, Any]:
            now = time.monotonic()
            if now - cache.get("status_at", 0.0) > 1.0:  # the status line, once a second
                cache["status_at"] = now
                infos = rt.nodes.infos()
                scene.set_status(
                    nodes_connected=sum(i.connected for i in infos),
                    nodes_total=len(infos),
                    filter_name=rt.filter_preset,
                )
            snapshot = rt.pose()
            if snapshot.seq != cache["seq"]:
                truth = None if snapshot.truth is None else BodyPose.from_dict(snapshot.truth)
                cache["seq"], cache["value"] = snapshot.seq, (snapshot.pose, truth)
            return cache["value"]

        scene.start_display_loop(get_pose, rate_hz=20.0)
        wizards = attach_wizards(
            viser_server, rt, mag_settings=mag_settings, tpose_settings=tpose_settings
        )
        holder["wizards"] = wizards

        def close() -> None:
            wizards.close()
            scene.close()

        return close

    app = create_app(runtime, attach=[hook], manage_runtime=False)
    if tumbling is not None:
        tumbling.start()
    if start_person:
        runtime.start()
    try:
        with serve_in_thread(app) as base_url:
            yield WizardApp(
                base_url=base_url,
                runtime=runtime,
                simulation=simulation,
                tumbling=tumbling,
                wizards=holder["wizards"],
                data_dir=data_dir,
            )
    finally:
        runtime.stop()
        simulation.stop()
        if tumbling is not None:
            tumbling.stop()
        viser_server.stop()


def open_app(page: Any, base_url: str) -> None:
    """Load the scene page and wait for the panel to show the wizards."""
    from browser_support import SCENE_PAGE, wait_for_webgl

    page.goto(base_url + SCENE_PAGE)
    wait_for_webgl(page)
    page.get_by_text("T-pose calibration").first.wait_for(timeout=90_000)


def fold_folder(page: Any, folder: str) -> None:
    """Fold a panel folder by clicking its header (a div whose own text is the label)."""
    folded = page.evaluate(
        """(label) => {
            const headers = [...document.querySelectorAll('div')].filter(d =>
                d.style.cursor === 'pointer' && d.firstChild &&
                d.firstChild.nodeType === Node.TEXT_NODE &&
                d.firstChild.textContent.trim() === label);
            headers.forEach(h => h.click());
            return headers.length;
        }""",
        folder,
    )
    assert folded == 1, f"found {folded} folder headers named {folder!r}"


def click(page: Any, label: str, *, timeout_s: float = 20.0) -> None:
    """Click the enabled, visible button named ``label`` (exact text)."""
    from browser_support import save_screenshot

    button = page.get_by_role("button", name=label, exact=True)
    try:
        button.wait_for(state="visible", timeout=timeout_s * 1000)
        deadline = time.monotonic() + timeout_s
        while not button.is_enabled():
            if time.monotonic() > deadline:
                raise AssertionError(f"button {label!r} stayed disabled")
            time.sleep(0.1)
        button.click()
    except Exception as exc:
        path = save_screenshot(page, f"failed_click_{label.replace(' ', '_')}")
        first_line = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise AssertionError(
            f"could not click {label!r} ({first_line}); the page: {path}"
        ) from None
