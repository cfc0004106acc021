"""``mocap serve``: the app. Node links, the live pipeline, recordings, the REST and
WebSocket API and the scene, on one origin (default http://127.0.0.1:8000/).

With no node configured it runs a simulated person wearing the paper's five nodes
in-process (``--simulate N`` for N nodes), ground truth included, and says so.
Ctrl-C stops everything cleanly and closes a running recording.

Nodes: ``--node NAME=URL[,protocol=P][,baud=B]``, repeated. NAME is the segment the node
is worn on (right_upper_arm, right_forearm, lower_chest, right_thigh, right_shank, ...)
or any other name for a spare node; URL is anything pyserial opens (/dev/rfcomm0,
/dev/ttyUSB0, COM3, socket://host:port, the paths ``mocap simulate`` prints).

On the network (docs/security.md): ``--host 0.0.0.0`` (or any address other machines
reach) requires a token: ``--token``, $MOCAP_TOKEN, ``token`` in the config, else one
kept in DATA_DIR/access-token. The printed link carries it (``/?token=...``; the browser
then keeps a cookie); scripts send ``Authorization: Bearer <token>``. ``--tls-cert`` and
``--tls-key`` serve HTTPS. Every request's Host and Origin are checked, loopback too.

Config file (``--config FILE``, TOML or JSON; flags override it): the same settings
as the flags, e.g.::

    port = 8000
    data_dir = "mocap-data"
    filter = "paper"
    body = "five_node"
    height_m = 1.75
    [[nodes]]
    name = "right_forearm"
    url = "/dev/rfcomm1"
    protocol = "native"
"""

from __future__ import annotations

import argparse
import asyncio
import gc
import logging
import os
import signal
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

PROTOCOL_HELP = (
    "wire protocols: native (this project's binary frames), witmotion (WitMotion "
    "standard protocol), witmotion_ble (WitMotion BLE 5.0 boards, over ble:// or their "
    "USB cable), ximu3 (x-IMU3 ASCII/binary), rawlines (MotionCal 'Raw:' lines). "
    "Bluetooth LE nodes: URL ble://AA:BB:CC:DD:EE:FF or ble://name=NAME (mocap scan "
    "lists them; docs/ble-nodes.md)"
)


def add_parser(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    from ahrs_mocap.fusion.filters import DEFAULT_PRESET, live_preset_names

    parser = subparsers.add_parser(
        "serve",
        help="run the app: node links, live pipeline, recordings, API and scene",
        description=__doc__,
        epilog=PROTOCOL_HELP,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument(
        "--node", action="append", default=[], metavar="NAME=URL[,protocol=P][,baud=B]",
        help="a node link (repeat for each node); protocol: native, witmotion, "
             "witmotion_ble, ximu3, rawlines (default native); URL: a serial port or "
             "ble://ADDRESS",
    )
    parser.add_argument(
        "--simulate", nargs="?", type=int, const=5, default=None, metavar="N",
        help="run N simulated nodes in-process (default 5; also the default with no --node)",
    )
    simulation = parser.add_argument_group("simulation faults and figures (tests, soaks)")
    simulation.add_argument(
        "--sim-leave", action="append", default=[], metavar="NAME:AT:FOR",
        help="simulated node NAME is unplugged AT seconds after start and comes back FOR "
             "seconds later (0: stays away); repeatable")
    simulation.add_argument(
        "--simulation-report", type=Path, default=None, metavar="FILE",
        help="at exit, write what each simulated node sent to FILE (JSON: sample frames "
             "as runs on the rate grid, frames lost at the source and on the link)")
    parser.add_argument("--config", type=Path, default=None, metavar="FILE",
                        help="settings file, TOML (.toml) or JSON; flags override it")
    parser.add_argument("--host", default=None,
                        help="address to bind (default 127.0.0.1: this machine only)")
    parser.add_argument("--port", type=int, default=None, help="port (default 8000)")
    parser.add_argument(
        "--data-dir", type=Path, default=None, metavar="DIR",
        help="calibrations and recordings (default $MOCAP_DATA_DIR or ./mocap-data)",
    )
    parser.add_argument("--filter", default=None, metavar="NAME",
                        help="orientation filter preset of the host pipeline: "
                             f"{', '.join(live_preset_names())} (default {DEFAULT_PRESET}; "
                             "'offline' looks ahead and is for recorded takes only)")
    parser.add_argument("--body", default=None, choices=["five_node", "full_body"],
                        help="body preset (default five_node)")
    parser.add_argument("--heading-aids", default=None,
                        choices=["auto", "magnetometer", "constraints"],
                        help="heading aids without a magnetometer wizard: background "
                             "magnetometer fits, hinge-joint constraints, or both weighted "
                             "by their trust (default auto; docs/heading-aids.md)")
    parser.add_argument("--height", type=float, default=None, metavar="M",
                        help="subject height in metres (default 1.75)")
    parser.add_argument("--lsl", action="store_true", default=None,
                        help="publish the pose as a Lab Streaming Layer outlet (type MoCap)")
    parser.add_argument("--lsl-raw", action="store_true", default=None,
                        help="publish one raw LSL stream per node too (type IMU)")
    parser.add_argument("--lsl-name", default=None, metavar="NAME",
                        help="name of the LSL outlet (default mocap)")
    parser.add_argument("--vmc", default=None, metavar="HOST[:PORT]",
                        help="send VMC over OSC (UDP) to this receiver, e.g. VSeeFace "
                             "(default port 39539)")
    access = parser.add_argument_group("network access (docs/security.md)")
    access.add_argument("--token", default=None,
                        help="access token (default $MOCAP_TOKEN, the config, else for a "
                             "non-loopback --host one kept in DATA_DIR/access-token)")
    access.add_argument("--no-auth", action="store_true", default=None,
                        help="serve without a token (warned at every start)")
    access.add_argument("--allow-open-network", action="store_true", default=None,
                        help="allow --no-auth together with a non-loopback --host")
    access.add_argument("--tls-cert", type=Path, default=None, metavar="FILE",
                        help="serve HTTPS with this certificate (PEM; with --tls-key)")
    access.add_argument("--tls-key", type=Path, default=None, metavar="FILE",
                        help="the private key of --tls-cert (PEM)")
    access.add_argument("--allow-host", action="append", default=[], metavar="NAME",
                        help="another name the Host header may carry (repeat)")
    access.add_argument("--allow-origin", action="append", default=[], metavar="ORIGIN",
                        help="another origin (scheme://host[:port]) whose pages may use "
                             "the app (repeat)")
    parser.add_argument("--stage-trace", type=Path, default=None, metavar="FILE",
                        help="write when each sample and pose passed each stage to FILE "
                             "(.npz) at exit, for `mocap bench speed --profile`")
    parser.add_argument("--log-level", default="warning",
                        choices=["debug", "info", "warning", "error"])
    parser.set_defaults(run=run)


def settings_from_args(args: argparse.Namespace) -> Any:
    """ServeSettings from the config file and the flags (flags win)."""
    from ahrs_mocap.server.settings import TOKEN_ENV, load_settings, parse_node_spec

    overrides: dict[str, Any] = {
        "nodes": [parse_node_spec(text) for text in args.node],
        "host": args.host,
        "port": args.port,
        "data_dir": args.data_dir,
        "filter": args.filter,
        "body": args.body,
        "height_m": args.height,
        "heading_aids": args.heading_aids,
        "lsl": args.lsl,
        "lsl_raw": args.lsl_raw,
        "lsl_name": args.lsl_name,
        "vmc": args.vmc,
        "token": args.token or os.environ.get(TOKEN_ENV) or None,
        "no_auth": args.no_auth,
        "allow_open_network": args.allow_open_network,
        "tls_cert": args.tls_cert,
        "tls_key": args.tls_key,
        "allowed_hosts": args.allow_host or None,
        "allowed_origins": args.allow_origin or None,
    }
    if args.simulate is not None:
        overrides["simulate"] = args.simulate
    if args.sim_leave:
        overrides["simulate_leave"] = [_parse_leave(text) for text in args.sim_leave]
    if args.simulation_report is not None:
        overrides["simulation_report"] = args.simulation_report
    settings = load_settings(config_file=args.config, overrides=overrides)
    if args.simulate is not None and args.node:
        raise_settings("--simulate and --node exclude each other")
    if (settings.simulate_leave or settings.simulation_report) and not settings.simulated:
        raise_settings("--sim-leave and --simulation-report need the simulated nodes "
                       "(no --node)")
    _check_leave_names(settings)
    return settings


def _parse_leave(text: str) -> tuple[str, float, float]:
    from ahrs_mocap.server.settings import SettingsError
    from ahrs_mocap.server.simulation.settings import parse_fault

    try:
        return parse_fault(text)
    except ValueError as exc:
        raise SettingsError(f"--sim-leave {exc}") from None


def _check_leave_names(settings: Any) -> None:
    if not settings.simulate_leave:
        return
    from ahrs_mocap.server.simulation.settings import simulated_names

    names = simulated_names(settings.simulate or 5)
    for name, _, _ in settings.simulate_leave:
        if name not in names:
            raise_settings(f"--sim-leave: no simulated node {name!r}; the nodes are "
                           f"{', '.join(names)}")


def check_outputs(settings: Any) -> None:
    """The VMC receiver's name resolves (SettingsError otherwise), before anything starts."""
    if settings.vmc is None:
        return
    from ahrs_mocap.server.outputs.address import AddressError, parse_host_port, resolve

    try:
        resolve(parse_host_port(settings.vmc))
    except AddressError as exc:
        raise_settings(f"--vmc {exc}")


def raise_settings(message: str) -> None:
    from ahrs_mocap.server.settings import SettingsError

    raise SettingsError(message)


#: The GIL's switch interval in the server, s (Python's default: 0.005). A thread that
#: computes (the processing thread on a batch, the recorder formatting rows, the scene)
#: keeps the GIL up to this long while another waits for it: the event loop with a pose
#: to send, the reader with bytes to queue. 0.5 ms puts that wait below a millisecond;
#: the forced switches it adds happen only while two threads want the GIL at once.
SWITCH_INTERVAL_S = 0.0005


#: numpy's BLAS in one thread in the server (set before numpy is imported; a value in the
#: environment wins). Its matrices are small (the fits' banks: 3,000 x 10 at most) and
#: OpenBLAS's second thread sped nothing up, yet it kept spinning after each fit: a fit
#: bench took 31.8 s of CPU with it against 16.0 s without, in the same 9.7 s, and the
#: spinning thread took the core the nodes' simulator, the take's writer and the
#: server's own threads needed (18.7 % of a core at 64 x 100; docs/benchmarks.md).
BLAS_THREAD_VARIABLES = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")


def single_threaded_blas() -> None:
    """Ask numpy's BLAS for one thread (takes effect when numpy is not imported yet:
    ``mocap serve`` calls it before its parser imports the commands)."""
    for name in BLAS_THREAD_VARIABLES:
        os.environ.setdefault(name, "1")


def run(args: argparse.Namespace) -> int:
    sys.setswitchinterval(SWITCH_INTERVAL_S)
    logging.basicConfig(level=args.log_level.upper(),
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    from ahrs_mocap.server.commands.serve_access import plan_access
    from ahrs_mocap.server.settings import SettingsError

    try:
        settings = settings_from_args(args)
        check_outputs(settings)
        access = plan_access(settings)
    except SettingsError as exc:
        print(f"mocap serve: error: {exc}", file=sys.stderr)
        return 2
    for warning in access.warnings:
        print(f"mocap serve: warning: {warning}", file=sys.stderr, flush=True)

    import uvicorn

    from ahrs_mocap.server.api.app import create_app
    from ahrs_mocap.server.api.security import SecurityPolicy
    from ahrs_mocap.server.api.shutdown import shutdown_notice
    from ahrs_mocap.server.runtime import Runtime

    try:
        from ahrs_mocap.fusion.filters import (
            DEFAULT_PRESET,
            check_live_preset,
            live_preset_names,
            warm_up,
        )

        preset = settings.filter or DEFAULT_PRESET
        # an unknown preset, or one that looks ahead (offline), cannot run live
        check_live_preset(preset)
        # the first run on a machine compiles the filter (numba, cached afterwards):
        # do it before the nodes connect, so no sample waits for the compiler
        print(f"preparing the {preset!r} filter (compiled once per machine, cached)...",
              file=sys.stderr, flush=True)
        warm_up([preset])
        trace = None
        if args.stage_trace is not None:
            from ahrs_mocap.server.stage_trace import StageTrace

            trace = StageTrace(args.stage_trace)
        runtime = Runtime(settings, stage_trace=trace)
    except (ValueError, KeyError, OSError) as exc:
        print(f"mocap serve: error: {exc} (live filters: {', '.join(live_preset_names())})",
              file=sys.stderr)
        return 2
    if not _prepare_data_dir(settings.data_dir):
        return 2
    policy = SecurityPolicy.from_settings(settings, token=access.token)
    app = create_app(runtime, attach=scene_hooks(), security=policy)
    tls: dict[str, Any] = {}
    if settings.tls_cert is not None and settings.tls_key is not None:
        tls = {"ssl_certfile": str(settings.tls_cert), "ssl_keyfile": str(settings.tls_key)}
    config = uvicorn.Config(app, host=settings.host, port=settings.port,
                            log_level=args.log_level, lifespan="on",
                            timeout_graceful_shutdown=SHUTDOWN_GRACE_S, **tls)
    server = _shutdown_aware_server(config, shutdown_notice(app))
    if settings.simulated:
        count = len(runtime.nodes.names())
        print(f"no node configured: running a simulated person with {count} nodes "
              "(ground truth included)", file=sys.stderr, flush=True)
    _when_started(server, lambda: _print_links(server, settings, access),
                  _freeze_startup_objects)
    # uvicorn handles SIGINT/SIGTERM (Ctrl-C): the app's shutdown stops the runtime,
    # closing a running recording. After its shutdown uvicorn raises the signal again
    # with the handler it found: SIGTERM's default would kill the process (exit -15)
    # after a clean shutdown, so it finds one that ends run() like Ctrl-C does.
    previous = signal.signal(signal.SIGTERM, _terminated)
    try:
        server.run()
    except KeyboardInterrupt:
        pass
    finally:
        signal.signal(signal.SIGTERM, previous)
        if runtime.running:  # uvicorn did not reach its shutdown
            runtime.stop()
        if trace is not None:
            trace.save()
    return 0


#: Longest wait for open connections after SIGTERM/SIGINT before uvicorn cancels them, s.
SHUTDOWN_GRACE_S = 3.0
#: Time the app's websockets get to close with 1001 before uvicorn starts its shutdown, s.
GOING_AWAY_HEAD_START_S = 0.2


def _prepare_data_dir(data_dir: Path) -> bool:
    """Create the data directory; False (after one line on stderr) when it cannot be.
    One that exists but cannot be written still serves: recordings and calibrations are
    refused or kept in memory, and the status line says so."""
    from ahrs_mocap.server.storage_space import (
        writable,
    )

    try:
        data_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        print(f"mocap serve: error: cannot create the data directory {data_dir}: "
              f"{exc.strerror or exc}", file=sys.stderr)
        return False
    if not writable(data_dir):
        print(f"mocap serve: warning: the data directory {data_dir} is read-only: takes "
              "cannot be recorded and calibrations are kept in memory only (lost at exit)",
              file=sys.stderr, flush=True)
    return True


def _terminated(signum: int, frame: Any) -> None:
    raise KeyboardInterrupt  # SIGTERM after uvicorn's shutdown: leave run() as Ctrl-C does


def _shutdown_aware_server(config: Any, notice: Any) -> Any:
    """uvicorn's server that also tells the app's websockets it is shutting down (they
    close with 1001 at once instead of holding the shutdown up; api/shutdown.py).
    uvicorn is imported here, not at module level, to keep ``mocap --help`` fast."""
    import uvicorn

    class ShutdownAwareServer(uvicorn.Server):
        def handle_exit(self, sig: int, frame: Any) -> None:
            if notice.is_set():  # a second Ctrl-C: uvicorn's own (forced) exit
                super().handle_exit(sig, frame)
                return
            notice.set()
            # give the app's websockets a head start to close with 1001 before uvicorn's
            # own shutdown closes what is left (with 1012)
            try:
                loop = asyncio.get_running_loop()
            except RuntimeError:
                super().handle_exit(sig, frame)
                return
            parent = super().handle_exit
            loop.call_soon_threadsafe(loop.call_later, GOING_AWAY_HEAD_START_S, parent, sig,
                                      frame)

    return ShutdownAwareServer(config)


def _when_started(server: Any, *actions: Callable[[], None]) -> None:
    """Run ``actions`` in order, on a thread of their own, once uvicorn listens (none
    when it exits before)."""

    def wait() -> None:
        while not server.started:
            if server.should_exit:
                return
            time.sleep(0.02)
        for action in actions:
            action()

    threading.Thread(target=wait, name="after-start", daemon=True).start()


def _print_links(server: Any, settings: Any, access: Any) -> None:
    """Print the URLs to open on stdout, one a line (the real port when --port 0); what
    they are for on stderr."""
    from ahrs_mocap.server.commands.serve_access import links

    port = server.servers[0].sockets[0].getsockname()[1]
    urls = links(settings, port=port, token=access.token)
    if settings.network_bind:
        print(f"listening on {settings.host}:{port}, reachable from other machines: "
              "open one of these links there", file=sys.stderr, flush=True)
    if access.token is not None:
        if access.token_file is not None:
            kept = f"kept in {access.token_file} (mode 0600)"
        else:
            kept = "kept in memory for this run" if access.generated else "given by you"
        print(f"access token {kept}; the link signs a browser in (a cookie), scripts "
              "send 'Authorization: Bearer <token>'", file=sys.stderr, flush=True)
    print("\n".join(urls), flush=True)


def _freeze_startup_objects() -> None:
    """Move every object alive once uvicorn listens (the app, its runtime and scene
    started) into the collector's permanent generation (:func:`gc.freeze`): the modules,
    the app and the scene live as long as the process, and Python's full (generation 2)
    collections no longer walk them. They did every few seconds, holding the GIL ~100 ms
    each at 64 nodes x 100 Hz (the p99 of that case; docs/benchmarks.md)."""
    gc.collect()  # garbage is collected, not frozen
    gc.freeze()


def scene_hooks() -> list[Any]:
    """The scene's hook ``server.scene.app_hook.attach_scene(app, runtime)`` when present
    (it mounts the viser bridge at ``/`` and returns its shutdown function)."""
    try:
        from ahrs_mocap.server.scene import app_hook  # type: ignore[attr-defined]
    except ImportError:
        return []
    hook = getattr(app_hook, "attach_scene", None)
    return [hook] if hook is not None else []
