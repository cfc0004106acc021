"""The live pipeline of ``mocap serve``: the composition root that builds the services,
owns the processing thread and routes every node message to them (docs/services.md).

Threads and data flow (docs/design.md "Threads" and "Data flow")::

    NodeLink reader threads (one per node) --(name, message)--> PipelineThread queue
        --> processing thread, per sample:
            nodes: NodePipeline (mag calibration, filter) -> q_earth_sensor
            body_calibration: T-pose / lean capture feed, q_person_segment
            recording: the take's row  --> writer thread --> <id>.csv
        --> after each batch: the forward-lean heading watch; poses: solve_pose ->
            PoseSnapshot  --> /api/pose, /ws/pose, scene

Readers only enqueue; the processing thread owns all pipeline state, and requests that
change it run *on* that thread between two batches (:meth:`Runtime.call_in_pipeline`), so
there are no locks around the fusion objects.

The person wearing the nodes is :attr:`Runtime.subject` (:mod:`server.subject`): a real
one on hardware; with no node configured, the in-process simulated person
(``sim://`` ports through the same NodeLink and wire protocol), whose ground truth travels
with every pose and recorded row. This module is the one place of the core that knows
the simulation exists.
"""

from __future__ import annotations

import json
import logging
import time
from collections.abc import Callable
from typing import Any, TypeVar

from ahrs_mocap.fusion import filters
from ahrs_mocap.fusion.background_magcal import Adoption
from ahrs_mocap.fusion.body import BodyModel, preset
from ahrs_mocap.fusion.pose import solve_pose
from ahrs_mocap.server import __version__
from ahrs_mocap.server.calibration_store import CalibrationStore
from ahrs_mocap.server.domain_errors import ConflictError, NotFoundError
from ahrs_mocap.server.links.sample import Identity, Message, Sample, Status
from ahrs_mocap.server.outputs.wiring import outputs_for
from ahrs_mocap.server.pipeline_thread import PipelineThread
from ahrs_mocap.server.pose_publisher import PosePublisher, PoseSnapshot
from ahrs_mocap.server.recording_store import RecordingStore
from ahrs_mocap.server.replay.service import ReplayService
from ahrs_mocap.server.resources import assets_dir
from ahrs_mocap.server.services.body_calibration import BodyCalibrationService
from ahrs_mocap.server.services.heading_aids import HeadingAidsService, node_trust
from ahrs_mocap.server.services.magnetometer import MagnetometerService
from ahrs_mocap.server.services.nodes import NodeService, NodeState
from ahrs_mocap.server.services.pose import PoseService
from ahrs_mocap.server.services.recording import RecordingService
from ahrs_mocap.server.services.status import (
    BodyInfo,
    BodySegmentInfo,
    CalibrationState,
    RecordingState,
    ServerStatus,
)
from ahrs_mocap.server.settings import NodeSpec, ServeSettings
from ahrs_mocap.server.stage_trace import StageTrace, now_ns
from ahrs_mocap.server.stream_tap import NodeFrame, StreamTap
from ahrs_mocap.server.subject import RealSubject, Subject

log = logging.getLogger(__name__)

#: Filter outputs fed to the T-pose captures per idle slice (about 30 us each).
IDLE_SLICE_OUTPUTS = 10

T = TypeVar("T")

#: Nominal sample rate the orientation filters are set up for when the nodes' is unknown
#: (they integrate each sample over its own measured interval), Hz.
DEFAULT_FILTER_RATE_HZ = 100.0


def load_body(name: str, *, height_m: float) -> BodyModel:
    """The body preset ``name`` scaled to ``height_m``: ``assets/bodies/<name>.json`` when
    shipped, else the built-in preset of :mod:`fusion.body` (the same numbers)."""
    try:
        path = assets_dir() / "bodies" / f"{name}.json"
    except FileNotFoundError:
        path = None
    if path is not None and path.is_file():
        return BodyModel.from_dict(json.loads(path.read_text(encoding="utf-8")),
                                   height_m=height_m)
    return preset(name, height_m=height_m)


class Runtime:
    """Owns everything that runs while ``mocap serve`` runs. ``start()`` / ``stop()``.

    Services: :attr:`nodes`, :attr:`body_calibration`, :attr:`magnetometer`,
    :attr:`recording` (the take in progress; :attr:`recordings` the takes on disk),
    :attr:`poses`; :attr:`subject` the person wearing the nodes."""

    def __init__(self, settings: ServeSettings, *, simulation: Subject | None = None,
                 stage_trace: StageTrace | None = None) -> None:
        self.settings = settings
        #: Stage timestamps of every sample and pose (``mocap serve --stage-trace``), or None.
        self.stage_trace = stage_trace
        self.data_dir = settings.data_dir
        self.simulated = settings.simulated
        self.filter_preset = settings.filter or filters.DEFAULT_PRESET
        filters.check_live_preset(self.filter_preset)  # unknown or offline -> error now
        self.calibrations = CalibrationStore(self.data_dir)
        self.recordings = RecordingStore(
            self.data_dir, min_free_bytes=int(settings.min_free_mb * 1024 * 1024))
        self.publisher = PosePublisher()
        #: The person wearing the nodes (server.subject): ``simulation`` when given, else
        #: the in-process simulated person when no node is configured, else a real one.
        self.subject: Subject = simulation or RealSubject()
        self.body = load_body(settings.body, height_m=settings.height_m)
        rest = solve_pose(self.body, {})
        self.joint_names: list[str] = list(rest.joints)
        self.segment_names: list[str] = list(rest.segments)
        self.pipeline = PipelineThread(handle=self._handle, after_batch=self._after_batch,
                                       wait_s=lambda: self.poses.due_in(), idle=self._idle)

        self.nodes = NodeService(
            list(settings.nodes) or self._simulated_specs(), segment_names=self.segment_names,
            make_filter=self._filter_factory, silence_timeout_s=settings.silence_timeout_s,
            call_in_pipeline=self.call_in_pipeline,
            recording_active=lambda: self.recordings.active is not None,
            on_moved=lambda moved, touched: self.body_calibration.nodes_moved(moved, touched),
            lost_at_source=lambda name: self.subject.frames_lost_at_source(name))
        #: background magnetometer fits and hinge constraints (--heading-aids)
        self.heading_aids = HeadingAidsService(
            aid=settings.heading_aids,
            parents={name: s.parent for name, s in self.body.segments.items()},
            adopt=lambda node, adoption: self.pipeline.post(
                lambda: self._adopt_background(node, adoption)))
        self.body_calibration = BodyCalibrationService(
            self.nodes, calibrations=self.calibrations, subject=self.subject,
            body=self.body, now=self.pipeline.now,
            call_in_pipeline=self.call_in_pipeline,
            on_change=lambda: self.poses.changed(at_once=True),
            note_change=self._note_calibration_change,
            raw_field=self.heading_aids.raw_field)
        self.magnetometer = MagnetometerService(
            self.nodes, calibrations=self.calibrations, subject=self.subject,
            data_dir=self.data_dir, call_in_pipeline=self.call_in_pipeline,
            note_change=self._note_calibration_change)
        self.recording = RecordingService(
            self.recordings, nodes=self.nodes, body_calibration=self.body_calibration,
            subject=self.subject, settings=settings, body=self.body,
            filter_preset=self.filter_preset, segment_names=self.segment_names,
            joint_names=self.joint_names, wait_processed=self.pipeline.wait_processed,
            now=self.pipeline.now)
        self._started_at = time.monotonic()
        self.poses = PoseService(
            self.publisher, body=self.body, nodes=self.nodes,
            body_calibration=self.body_calibration, subject=self.subject,
            now=self.pipeline.now, started_at=self._started_at, trace=stage_trace,
            correct=self._hinge_corrected if self.heading_aids.constraints else None)
        #: Replays of takes: what the browser is shown (replay.display) during one.
        self.replay = ReplayService(self.recordings, body=self.body, live=self.publisher)
        #: Every processed node sample, for listeners (the raw LSL streams).
        self.sample_tap: StreamTap[NodeFrame] = StreamTap("node samples")
        # magnetometer calibrations by identity (names until identities arrive), the body's
        for node in self.nodes.states():
            self.magnetometer.apply_stored(node)
        self.body_calibration.load_stored()
        self.outputs = outputs_for(self)  # LSL and VMC (server.outputs), off the pipeline

    @property
    def started_at(self) -> float:
        """Host time (s, ``time.monotonic()``) of pose ``t = 0``."""
        return self._started_at

    # ------------------------------------------------------------------ set-up

    def _simulated_specs(self) -> list[NodeSpec]:
        if not self.subject.node_urls():  # the composition's one choice of a subject
            from ahrs_mocap.server.simulation.simulated_person import InProcessSimulation

            self.subject = InProcessSimulation(
                nodes=self.settings.simulate, rate_hz=self.settings.simulate_rate_hz,
                body=self.body, filter_preset=self.settings.filter,
                leave=self.settings.simulate_leave,
                report_path=self.settings.simulation_report,
            )
        return [NodeSpec(name=name, url=url, protocol="native")
                for name, url in self.subject.node_urls().items()]

    def _note_calibration_change(self, **change: Any) -> None:
        """A calibration change took effect: the running take logs it (services/recording)."""
        self.recording.note_calibration_change(**change)

    def _adopt_background(self, node: NodeState, adoption: Adoption) -> None:
        """A background magnetometer fit of ``node`` put in force (processing thread):
        the wizard's accept path (logged in a running take), then the T-pose carried over
        to it."""
        name = node.spec.name
        self.magnetometer.adopt_background(
            name, adoption.calibration, summary=adoption.summary(), reason=adoption.reason)
        self.body_calibration.rebase_for_fit(name, adoption.calibration)

    def _hinge_corrected(self, segments: dict[str, Any], now: float) -> dict[str, Any]:
        """The pose's segment orientations with the hinge constraints applied."""
        by_segment = {n.segment: n for n in self.nodes.states() if n.segment is not None}

        def trust_of(segment: str) -> float:
            node = by_segment.get(segment)
            return 0.0 if node is None else node_trust(
                node, self.heading_aids.raw_field(node.spec.name))

        return self.heading_aids.correct(segments, now=now, trust_of=trust_of)

    def _filter_factory(self, spec: NodeSpec) -> Callable[[], Any]:
        preset_name = self.filter_preset
        # the filters' nominal rate: the subject's nodes' when it brings them, else 100 Hz
        rate = self.subject.rate_hz or DEFAULT_FILTER_RATE_HZ
        return lambda: filters.make_filter(preset_name, rate_hz=rate)

    # ------------------------------------------------------------------ lifecycle

    def start(self) -> Runtime:
        """Start the processing thread, then the subject and the links."""
        if self.pipeline.running:
            return self
        for rid in self.recordings.recover():
            log.warning("recording %s was interrupted; marked as such", rid)
        self.pipeline.start()
        self.heading_aids.start()
        self.outputs.start()
        self.subject.start()
        self.nodes.start_links(self.receive)
        return self

    def stop(self) -> None:
        """Close a replay and a running take, stop the links, the subject, the thread and
        the outputs."""
        self.replay.close()
        if self.recording.writing:
            try:
                self.recording.stop(None)
            except (NotFoundError, ConflictError):  # none running, or it stopped itself
                pass
        self.nodes.stop_links()
        self.subject.stop()
        self.pipeline.stop()
        self.heading_aids.stop()
        self.outputs.stop()
        active = self.recordings.active
        if active is not None:  # stop raced with a start
            self.recordings.stop(active.id)

    def __enter__(self) -> Runtime:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    @property
    def running(self) -> bool:
        return self.pipeline.running

    @property
    def has_truth(self) -> bool:
        """Whether poses and recorded rows carry the subject's ground truth."""
        return self.subject.has_truth

    # ------------------------------------------------------------------ the pipeline

    def receive(self, name: str, message: Message) -> None:
        """A node link's message (the links' callback; any thread): handled in order on
        the processing thread."""
        if self.stage_trace is not None:
            self.stage_trace.queued(message)
        self.pipeline.put(name, message)

    def call_in_pipeline(self, fn: Callable[[], T], *, timeout_s: float = 10.0) -> T:
        """Run ``fn`` on the processing thread before its next batch of samples; return
        its result (or raise its exception). Runs directly when the pipeline is not
        running."""
        return self.pipeline.call(fn, timeout_s=timeout_s)

    def _handle(self, name: str, message: Message) -> None:
        node = self.nodes.get(name)
        if node is None:
            return
        if isinstance(message, Sample):
            trace = self.stage_trace
            dequeued_ns = now_ns() if trace is not None else 0
            self.recording.before_sample(node)
            out = self.nodes.process(node, message)
            q_person_segment = None
            if out is not None:
                self.pipeline.observe(out.taken_at)
                self.poses.changed(node=name)
                if self.sample_tap:
                    self.sample_tap.emit(NodeFrame(
                        node=name, host_time=out.taken_at, gyr=message.gyr, acc=message.acc,
                        mag=message.mag, q_earth_sensor=out.q_earth_sensor))
                q_person_segment = self.body_calibration.take_orientation(
                    node, out.taken_at, out.q_earth_sensor, message.gyr)
            self.heading_aids.take_sample(node, message, out)
            self.recording.take_sample(node, message, out, q_person_segment)
            if trace is not None:
                trace.processed(name, message, node_time_us=message.node_time_us,
                                host_time=message.host_time, dequeued_ns=dequeued_ns)
        elif isinstance(message, Status):
            self.nodes.take_status(node, message)
        elif isinstance(message, Identity):
            if self.nodes.take_identity(node, message):
                self.magnetometer.apply_stored(node)
                self.body_calibration.check_identity(node)
        # Ack: the transport matches acknowledgements to the commands that wait for them

    def _after_batch(self, backlog: bool) -> None:
        # the pose first: the watches below wait, no sample's pose does
        self.poses.publish_if_due(backlog=backlog)
        self.heading_aids.hand_off(time.monotonic())
        self.body_calibration.heading.watch_forward_lean()
        self.body_calibration.check.watch()

    def _idle(self) -> bool:
        """One slice of deferred work while no sample is queued (processing thread)."""
        return self.body_calibration.feed.digest(max_outputs=IDLE_SLICE_OUTPUTS)

    # ------------------------------------------------------------------ reports

    def pose(self) -> PoseSnapshot:
        """The newest pose snapshot (never blocks)."""
        return self.poses.snapshot()

    def warnings(self) -> list[str]:
        """What the user should know about the data now (``GET /api/status``)."""
        return [*self.recordings.warnings, *self.calibrations.warnings,
                *self.body_calibration.heading.warnings()]

    def status(self) -> ServerStatus:
        infos = self.nodes.infos()
        rec = self.recordings.active  # a take may have stopped itself
        return ServerStatus(
            version=__version__, simulated=self.simulated, filter=self.filter_preset,
            body=self.settings.body, height_m=self.settings.height_m,
            nodes_total=len(infos), nodes_connected=sum(1 for i in infos if i.connected),
            body_calibrated=self.body_calibration.calibration is not None,
            recording=None if rec is None else RecordingState(
                id=rec.id, elapsed_s=round(rec.elapsed_s, 3), rows=rec.rows),
            pose_seq=self.publisher.snapshot.seq, warnings=self.warnings(),
            free_bytes=self.recordings.free_bytes(),
            min_free_bytes=self.recordings.min_free_bytes,
        )

    def calibration_state(self) -> CalibrationState:
        """The calibrations in force (``GET /api/calibration``)."""
        return CalibrationState(body=self.body_calibration.info(),
                                body_check=self.body_calibration.check_info(),
                                pending_heading=self.body_calibration.pending_heading,
                                magnetometer=self.magnetometer.in_force())

    def body_info(self) -> BodyInfo:
        """The body and which node drives each segment (``GET /api/body``)."""
        node_of = self.nodes.node_of_segment()
        return BodyInfo(
            preset=self.settings.body, height_m=self.settings.height_m, root=self.body.root,
            segments=[BodySegmentInfo(name=name, parent=seg.parent, node=node_of.get(name))
                      for name, seg in self.body.segments.items()],
            joints=self.joint_names, spare_nodes=self.nodes.spare_names(),
        )
