"""The outputs service: owns the LSL outlet, the raw LSL streams and the VMC sender, their
state and counts, and the one thread that feeds them (docs/outputs.md).

Data flow: the processing thread hands every published pose and, while the raw streams
are on, every processed node sample to :meth:`OutputsService._on_pose` /
:meth:`_on_frame` (the public seams ``PosePublisher.tap`` and the runtime's
``sample_tap``); they append to a bounded deque (the oldest item is dropped and counted
when it is full) and wake the outputs thread, which pushes to liblsl and to the UDP
socket. Enabling, disabling and retargeting run on that thread too (:meth:`set_enabled`
waits for them), so the outputs are only ever touched by it. A receiver that is absent,
a library that fails, a port that cannot be used: the output's ``state`` is ``error``
or its ``message`` says so, it is logged once, and the app keeps running.
"""

from __future__ import annotations

import concurrent.futures
import logging
import queue
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Literal

from ahrs_mocap.server.domain_errors import InvalidRequestError, NotFoundError
from ahrs_mocap.server.os_thread_name import name_os_thread
from ahrs_mocap.server.outputs.address import AddressError, parse_host_port
from ahrs_mocap.server.outputs.lsl_clock import source_id
from ahrs_mocap.server.outputs.lsl_pose import STREAM_TYPE as POSE_TYPE
from ahrs_mocap.server.outputs.lsl_pose import LslPoseOutlet
from ahrs_mocap.server.outputs.lsl_raw import LslRawStreams
from ahrs_mocap.server.outputs.rig import OutputSettings, Rig
from ahrs_mocap.server.outputs.unity_frames import VmcSkeleton
from ahrs_mocap.server.outputs.vmc import VmcSender
from ahrs_mocap.server.pose_publisher import PoseSnapshot
from ahrs_mocap.server.stream_tap import NodeFrame, StreamTap

log = logging.getLogger(__name__)

OutputName = Literal["lsl", "lsl_raw", "vmc"]
OUTPUT_NAMES: tuple[OutputName, ...] = ("lsl", "lsl_raw", "vmc")
LABELS: dict[str, str] = {"lsl": "LSL pose outlet", "lsl_raw": "LSL raw IMU streams",
                          "vmc": "VMC over OSC"}
#: Poses / node samples waiting for the outputs thread at most (then the oldest go).
POSE_QUEUE = 64
FRAME_QUEUE = 4096
#: How often the thread refreshes consumer counts and messages, s.
REFRESH_S = 0.5
#: Longest wait for the outputs thread to carry out an enable / disable, s.
COMMAND_TIMEOUT_S = 10.0


@dataclass(frozen=True, slots=True)
class OutputStatus:
    """One output as ``GET /api/outputs`` and the panel show it."""

    name: OutputName
    label: str
    enabled: bool
    state: Literal["off", "running", "error"]
    message: str
    target: str | None  # VMC: HOST:PORT; LSL: the stream name
    sent: int  # samples (LSL) or bundles (VMC) sent since enabled
    dropped: int  # poses / node samples dropped from the full queue since enabled
    errors: int  # failed sends since enabled
    consumers: int | None  # LSL: connected inlets (streams with one); VMC: None
    streams: tuple[str, ...]  # LSL stream names published
    lsl_time_at_t0_s: float | None  # LSL: LSL clock of pose t = 0 (t_lsl = t + this)


@dataclass(slots=True)
class _Slot:
    name: OutputName
    enabled: bool = False
    failure: str | None = None  # why it could not start or stopped working
    sent: int = 0
    errors: int = 0
    drops_at_enable: int = 0
    impl: Any = None
    message: str = "off"
    consumers: int | None = None
    last_logged: str | None = field(default=None, repr=False)


class OutputsService:
    """The live outputs of one runtime (module docstring). ``start()`` / ``stop()``."""

    def __init__(self, settings: OutputSettings, *, rig: Rig,
                 poses: StreamTap[PoseSnapshot], samples: StreamTap[NodeFrame]) -> None:
        self.settings = settings
        self.rig = rig
        self._poses_tap = poses
        self._samples_tap = samples
        self._vmc_target = settings.vmc
        self._skeleton: VmcSkeleton | None = None
        self._slots: dict[str, _Slot] = {n: _Slot(name=n) for n in OUTPUT_NAMES}
        self._poses: deque[PoseSnapshot] = deque(maxlen=POSE_QUEUE)
        self._frames: deque[NodeFrame] = deque(maxlen=FRAME_QUEUE)
        self.poses_dropped = 0
        self.frames_dropped = 0
        self._wake = threading.Event()
        self._commands: queue.SimpleQueue[tuple[Callable[[], Any], Any]] = queue.SimpleQueue()
        self._thread: threading.Thread | None = None
        self._stopping = False
        self._pose_listening = False
        self._frame_listening = False

    # ------------------------------------------------------------------ lifecycle

    def start(self) -> OutputsService:
        """Start the outputs thread and the outputs the settings ask for."""
        if self._thread is not None:
            return self
        self._stopping = False
        self._thread = threading.Thread(target=self._run, name="mocap-outputs", daemon=True)
        self._thread.start()
        wanted = {"lsl": self.settings.lsl, "lsl_raw": self.settings.lsl_raw,
                  "vmc": self.settings.vmc is not None}
        for name, on in wanted.items():
            if on:
                self.set_enabled(name, True)
        return self

    def stop(self) -> None:
        """Close every output and stop the thread."""
        if self._thread is None:
            return
        try:
            self._call(self._close_all)
        finally:
            self._stopping = True
            self._wake.set()
            self._thread.join(5.0)
            self._thread = None

    # ------------------------------------------------------------------ queries / commands

    def status(self) -> list[OutputStatus]:
        """Every output, on or off, in a fixed order."""
        return [self._status_of(self._slots[n]) for n in OUTPUT_NAMES]

    def status_of(self, name: str) -> OutputStatus:
        return self._status_of(self._slot(name))

    def set_enabled(self, name: str, enabled: bool, *, target: str | None = None
                    ) -> OutputStatus:
        """Turn output ``name`` on or off (``target``: a new ``HOST:PORT`` for ``vmc``).
        NotFoundError for an unknown name, InvalidRequestError for a bad target or VMC
        without one. A failure to start is not raised: it is the output's state."""
        slot = self._slot(name)
        new_target = None
        if target is not None:
            if name != "vmc":
                raise InvalidRequestError(f"output {name!r} takes no target")
            try:
                new_target = parse_host_port(target)
            except AddressError as exc:
                raise InvalidRequestError(str(exc)) from None
        if name == "vmc" and enabled and new_target is None and self._vmc_target is None:
            raise InvalidRequestError("VMC needs a receiver: give target HOST:PORT")

        def apply() -> None:
            if new_target is not None and new_target != self._vmc_target:
                self._vmc_target = new_target
                if slot.enabled:
                    self._disable(slot)
            if enabled and not slot.enabled:
                self._enable(slot)
            elif not enabled and slot.enabled:
                self._disable(slot)

        self._call(apply)
        return self._status_of(slot)

    def _slot(self, name: str) -> _Slot:
        slot = self._slots.get(name)
        if slot is None:
            raise NotFoundError(f"no output {name!r}; outputs: {', '.join(OUTPUT_NAMES)}")
        return slot

    def _call(self, fn: Callable[[], Any]) -> Any:
        """Run ``fn`` on the outputs thread (directly when it does not run)."""
        thread = self._thread
        if thread is None or not thread.is_alive() or threading.current_thread() is thread:
            return fn()
        future: concurrent.futures.Future[Any] = concurrent.futures.Future()
        self._commands.put((fn, future))
        self._wake.set()
        return future.result(timeout=COMMAND_TIMEOUT_S)

    # ------------------------------------------------------------------ the seams

    def _on_pose(self, snapshot: PoseSnapshot) -> None:
        """Processing thread: queue the pose, never block."""
        q = self._poses
        if len(q) == POSE_QUEUE:
            self.poses_dropped += 1
        q.append(snapshot)
        # always wake: "only when the queue was empty" loses the wake-up when the outputs
        # thread empties the queue between our length check and the append; the pose then
        # waited for the next REFRESH_S tick (VMC fell to ~2 bundles/s on a loaded machine)
        self._wake.set()

    def _on_frame(self, frame: NodeFrame) -> None:
        """Processing thread: queue the node sample, never block."""
        q = self._frames
        if len(q) == FRAME_QUEUE:
            self.frames_dropped += 1
        q.append(frame)
        self._wake.set()  # always: see _on_pose

    def _listen(self) -> None:
        """Subscribe to what the enabled outputs need, unsubscribe from the rest."""
        want_poses = self._slots["lsl"].enabled or self._slots["vmc"].enabled
        want_frames = self._slots["lsl_raw"].enabled
        if want_poses != self._pose_listening:
            (self._poses_tap.add if want_poses else self._poses_tap.remove)(self._on_pose)
            self._pose_listening = want_poses
            self._poses.clear()
        if want_frames != self._frame_listening:
            (self._samples_tap.add if want_frames else self._samples_tap.remove)(self._on_frame)
            self._frame_listening = want_frames
            self._frames.clear()

    # ------------------------------------------------------------------ outputs thread

    def _run(self) -> None:
        name_os_thread()
        refreshed = 0.0
        while True:
            self._wake.wait(REFRESH_S)
            self._wake.clear()
            while True:
                try:
                    fn, future = self._commands.get_nowait()
                except queue.Empty:
                    break
                if future.set_running_or_notify_cancel():
                    try:
                        future.set_result(fn())
                    except BaseException as exc:
                        future.set_exception(exc)
            if self._stopping:
                return
            self._drain()
            now = time.monotonic()
            if now - refreshed >= REFRESH_S:
                refreshed = now
                for slot in self._slots.values():
                    self._refresh(slot)

    def _drain(self) -> None:
        frames, poses = self._frames, self._poses
        raw = self._slots["lsl_raw"]
        while frames:
            frame = frames.popleft()
            if raw.enabled and raw.impl is not None:
                self._guarded(raw, lambda f=frame: raw.impl.push(f))
        lsl, vmc = self._slots["lsl"], self._slots["vmc"]
        origin = self.rig.time_origin
        while poses:
            snapshot = poses.popleft()
            if lsl.enabled and lsl.impl is not None:
                self._guarded(lsl, lambda s=snapshot: lsl.impl.push(s, host_time=origin + s.t))
            if vmc.enabled and vmc.impl is not None:
                self._guarded(vmc, lambda s=snapshot: vmc.impl.push(s))

    def _guarded(self, slot: _Slot, push: Callable[[], Any]) -> None:
        try:
            sent = push()
        except Exception as exc:  # a library or socket failure: counted, shown, logged
            slot.errors += 1
            slot.failure = f"send failed: {type(exc).__name__}: {exc}"
            return
        if sent is True:
            slot.sent += 1
        elif isinstance(sent, int) and not isinstance(sent, bool):
            slot.sent += sent
        if slot.name == "vmc":
            slot.errors = slot.impl.refused

    def _enable(self, slot: _Slot) -> None:
        slot.enabled = True
        slot.sent = slot.errors = 0
        slot.failure = None
        slot.drops_at_enable = (self.frames_dropped if slot.name == "lsl_raw"
                                else self.poses_dropped)
        try:
            impl = self._make(slot.name)
            impl.open()
        except Exception as exc:
            slot.impl = None
            slot.failure = f"cannot start: {_reason(exc)}"
        else:
            slot.impl = impl
        self._listen()
        self._refresh(slot)

    def _disable(self, slot: _Slot) -> None:
        slot.enabled = False
        impl, slot.impl = slot.impl, None
        self._listen()
        if impl is not None:
            try:
                impl.close()
            except Exception:
                log.exception("closing output %s failed", slot.name)
        slot.failure = None
        slot.consumers = None
        self._refresh(slot)

    def _close_all(self) -> None:
        for slot in self._slots.values():
            if slot.enabled:
                self._disable(slot)

    def _make(self, name: str) -> Any:
        rig = self.rig
        parts = [rig.body_preset, *rig.parts]
        if name == "lsl":
            return LslPoseOutlet(
                name=self.settings.lsl_name, body=rig.body, body_preset=rig.body_preset,
                segments=rig.segments, joints=rig.joints, joint_segment=rig.joint_segment,
                rate_hz=rig.pose_rate_hz,
                source_id=source_id(kind="pose", data_dir=rig.data_dir, parts=parts))
        if name == "lsl_raw":
            return LslRawStreams(
                name=self.settings.lsl_name, nodes=list(rig.nodes), rate_hz=rig.node_rate_hz,
                source_id_of=lambda node: source_id(kind=f"raw-{node}", data_dir=rig.data_dir,
                                                    parts=parts))
        assert self._vmc_target is not None
        if self._skeleton is None:
            self._skeleton = VmcSkeleton(rig.body)
        return VmcSender(target=self._vmc_target, skeleton=self._skeleton,
                         measured=rig.measured, rate_hz=self.settings.vmc_rate_hz)

    # ------------------------------------------------------------------ state

    def _refresh(self, slot: _Slot) -> None:
        """Recompute the message (and consumers) of ``slot``; log when it changes."""
        impl = slot.impl
        if not slot.enabled:
            slot.message = "off"
        elif slot.failure is not None or impl is None:
            slot.message = slot.failure or "not running"
        elif slot.name == "lsl":
            slot.consumers = int(impl.consumers())
            who = ("a recorder is connected" if slot.consumers
                   else "no consumer yet (LabRecorder: Update, then tick it)")
            slot.message = (f"publishing {impl.name!r} ({POSE_TYPE}, {len(impl.channels)} "
                            f"channels, {impl.rate_hz:g} Hz); {who}")
        elif slot.name == "lsl_raw":
            slot.consumers = impl.consumers()
            waiting = [n for n in impl.nodes if n not in impl.rates]
            slot.message = (f"{len(impl.rates)} of {len(impl.nodes)} IMU streams published"
                            + (f" (measuring the rate of {', '.join(waiting)})" if waiting
                               else "") + f"; {slot.consumers} with a consumer")
        else:
            slot.message = impl.problem or f"sending to {impl.target}"
        level = logging.WARNING if (slot.failure or (
            slot.name == "vmc" and impl is not None and impl.problem)) else logging.INFO
        if slot.message != slot.last_logged:
            slot.last_logged = slot.message
            log.log(level, "output %s: %s", slot.name, slot.message)

    def _status_of(self, slot: _Slot) -> OutputStatus:
        impl = slot.impl
        if not slot.enabled:
            state = "off"
        elif slot.failure is not None or impl is None:
            state = "error"
        else:
            state = "running"
        drops = self.frames_dropped if slot.name == "lsl_raw" else self.poses_dropped
        streams: tuple[str, ...] = ()
        lsl_t0 = None
        if slot.name == "lsl":
            target = self.settings.lsl_name
            if impl is not None:
                streams = (impl.name,)
                lsl_t0 = impl.clock.offset_s + self.rig.time_origin
        elif slot.name == "lsl_raw":
            target = self.settings.lsl_name
            if impl is not None:
                streams = tuple(impl.stream_name(n) for n in list(impl.rates))
                lsl_t0 = impl.clock.offset_s + self.rig.time_origin
        else:
            target = None if self._vmc_target is None else str(self._vmc_target)
        return OutputStatus(
            name=slot.name, label=LABELS[slot.name], enabled=slot.enabled, state=state,
            message=slot.message, target=target, sent=slot.sent,
            dropped=drops - slot.drops_at_enable if slot.enabled else 0,
            errors=slot.errors, consumers=slot.consumers if slot.enabled else None,
            streams=streams, lsl_time_at_t0_s=lsl_t0)


def _reason(exc: BaseException) -> str:
    if isinstance(exc, ImportError):
        return f"{exc} (pip install pylsl python-osc)"
    if isinstance(exc, OSError) and exc.strerror:
        return exc.strerror
    return str(exc) or type(exc).__name__

