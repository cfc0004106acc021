"""The playhead of one replay and the thread that shows the take while it plays.

:class:`Playhead` is the clock: the take time ``t`` (s) at an anchor on the host's
monotonic clock, the speed, playing or paused, and the in / out marks (``start``, ``end``
in seconds of the take; they bound playback and feed the export and re-process ranges
of later work). While playing, ``t(now) = t_anchor + (now - anchor) * speed``, stopped
at the end of the play range (the out mark, else the end of the take).

:class:`Player` owns a :class:`~.take_reader.TakeReader` and shows its frames through a
``publish`` callback: up to ``rate_hz`` times a second while playing, and at once after
a seek, a step or a mark. Its methods may be called from any thread (one lock).
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

from ahrs_mocap.server.pose_publisher import PoseSnapshot
from ahrs_mocap.server.replay.errors import InvalidReplayRequest
from ahrs_mocap.server.replay.take_pose import TakePose
from ahrs_mocap.server.replay.take_reader import TakeReader

#: Playback speeds accepted, times real time.
MIN_SPEED = 0.25
MAX_SPEED = 4.0
#: Most frames shown per second while playing (the scene draws 30, /ws/pose sends 60).
PUBLISH_RATE_HZ = 60.0
#: Joint-angle samples per second of :meth:`Player.joint_history`.
HISTORY_RATE_HZ = 20.0


@dataclass(frozen=True, slots=True)
class ReplayState:
    """What ``GET /api/replay`` answers (times in seconds of the take)."""

    recording_id: str
    duration_s: float
    t: float
    playing: bool
    speed: float
    start: float | None  # in mark
    end: float | None  # out mark
    frame_s: float  # one step: the busiest node's sample period
    rows: int  # rows replayed (the full rows of the CSV)
    row: int  # the last row shown at t (0-based, header excluded)
    status: str  # complete, interrupted, failed (docs/recordings.md)
    interrupted: bool  # the take ended before it was stopped: replayed to its last full row
    note: str | None  # what the user should know (an interrupted take)


@dataclass(frozen=True, slots=True)
class JointSample:
    """One instant of the joint plot's history: angles in degrees."""

    t: float
    joints: dict[str, float]
    truth: dict[str, float] | None


def check_speed(speed: float) -> float:
    if not isinstance(speed, (int, float)) or not math.isfinite(speed) or not (
            MIN_SPEED <= speed <= MAX_SPEED):
        raise InvalidReplayRequest(
            f"speed must be between {MIN_SPEED:g} and {MAX_SPEED:g} (times real time), "
            f"got {speed!r}")
    return float(speed)


class Playhead:
    """The replay's clock (see the module docstring); not thread-safe."""

    def __init__(self, duration_s: float, *, clock: Callable[[], float] = time.monotonic
                 ) -> None:
        self.duration_s = float(duration_s)
        self._clock = clock
        self._t = 0.0
        self._anchor = clock()
        self.speed = 1.0
        self.playing = False
        self.start: float | None = None
        self.end: float | None = None

    def check_time(self, t: float, *, what: str = "t") -> float:
        if not isinstance(t, (int, float)) or not math.isfinite(t) or not (
                0.0 <= t <= self.duration_s):
            raise InvalidReplayRequest(
                f"{what} must be between 0 and {self.duration_s:.3f} s (the take's "
                f"length), got {t!r}")
        return float(t)

    @property
    def range(self) -> tuple[float, float]:
        """The play range: in mark (else 0) to out mark (else the end), s."""
        start = self.start if self.start is not None else 0.0
        end = self.end if self.end is not None else self.duration_s
        return start, end

    def now(self) -> float:
        """The take time now; a playhead that reaches the end of the play range pauses
        there."""
        if not self.playing:
            return self._t
        t = self._t + (self._clock() - self._anchor) * self.speed
        end = self.range[1]
        if t >= end:
            self._set(end)
            self.playing = False
            return end
        return t

    def _set(self, t: float) -> None:
        self._t = t
        self._anchor = self._clock()

    def seek(self, t: float) -> None:
        self._set(self.check_time(t))

    def play(self) -> None:
        """Play from here; from the in mark when outside the play range or at its end."""
        start, end = self.range
        t = self.now()
        if t < start or t >= end:
            t = start
        self._set(t)
        self.playing = True

    def pause(self) -> None:
        self._set(self.now())
        self.playing = False

    def set_speed(self, speed: float) -> None:
        speed = check_speed(speed)
        self._set(self.now())
        self.speed = speed

    def set_marks(self, start: float | None, end: float | None) -> None:
        if start is not None:
            start = self.check_time(start, what="start")
        if end is not None:
            end = self.check_time(end, what="end")
        first = 0.0 if start is None else start
        last = self.duration_s if end is None else end
        if first >= last:
            raise InvalidReplayRequest(
                f"the in mark ({first:.3f} s) must come before the out mark ({last:.3f} s)")
        t = self.now()
        self._set(t)
        self.start, self.end = start, end
        if self.playing and not self.range[0] <= t < self.range[1]:
            self.playing = False  # beyond the new range: pause where it is


class Player:
    """One replay: a take's reader, its playhead and the thread that shows it."""

    def __init__(
        self,
        recording_id: str,
        reader: TakeReader,
        take_pose: TakePose,
        *,
        publish: Callable[[PoseSnapshot], None],
        status: str,
        note: str | None,
        rate_hz: float = PUBLISH_RATE_HZ,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if not 0.0 < rate_hz <= 1000.0:
            raise ValueError(f"rate_hz must be in (0, 1000], got {rate_hz}")
        self.recording_id = recording_id
        self.reader = reader
        self.take_pose = take_pose
        self.status = status
        self.note = note
        self.index = reader.index
        self.playhead = Playhead(self.index.duration_s, clock=clock)
        self._publish = publish
        self._period_s = 1.0 / rate_hz
        self._cond = threading.Condition()
        self._closed = False
        self._seq = 0
        self._thread = threading.Thread(target=self._run, name=f"replay-{recording_id}",
                                        daemon=True)

    def start(self) -> Player:
        """Show the first frame and start the thread (paused)."""
        with self._cond:
            self._show(self.playhead.now())
        self._thread.start()
        return self

    @property
    def running(self) -> bool:
        """Whether the player's thread runs (until :meth:`close`)."""
        return self._thread.is_alive()

    # ---- thread --------------------------------------------------------------------

    def _run(self) -> None:
        with self._cond:
            while not self._closed:
                if self.playhead.playing:
                    self._show(self.playhead.now())
                    self._cond.wait(self._period_s)
                else:
                    self._cond.wait()

    def _show(self, t: float) -> None:
        """Publish the frame at take time ``t`` (lock held)."""
        self.reader.move_to(t)
        frame = self.reader.frame()
        if frame is None:
            return
        self._seq += 1
        self._publish(self.take_pose.snapshot(frame, seq=self._seq, t=t,
                                              recording_id=self.recording_id))

    # ---- commands ------------------------------------------------------------------

    def _now(self) -> float:
        """The playhead's time (lock held); when this is where it reaches the end of the
        play range (a state asked before the thread's next frame), the frame of the end is
        shown, so the pose shown is the playhead's."""
        head = self.playhead
        was_playing = head.playing
        t = head.now()
        if was_playing and not head.playing:
            self._show(t)
        return t

    def state(self) -> ReplayState:
        with self._cond:
            head = self.playhead
            t = self._now()
            frame = self.reader.frame()
            return ReplayState(
                recording_id=self.recording_id, duration_s=round(head.duration_s, 6),
                t=round(t, 6), playing=head.playing, speed=head.speed, start=head.start,
                end=head.end, frame_s=round(self.index.frame_s, 6), rows=self.index.rows,
                row=-1 if frame is None else frame.row, status=self.status,
                interrupted=self.status in ("interrupted", "failed")
                or self.index.incomplete is not None,
                note=self.note,
            )

    def _command(self, apply: Callable[[Playhead], None]) -> ReplayState:
        with self._cond:
            apply(self.playhead)
            self._show(self.playhead.now())
            self._cond.notify_all()
        return self.state()

    def play(self) -> ReplayState:
        return self._command(Playhead.play)

    def pause(self) -> ReplayState:
        return self._command(Playhead.pause)

    def seek(self, t: float) -> ReplayState:
        return self._command(lambda head: head.seek(t))

    def set_speed(self, speed: float) -> ReplayState:
        return self._command(lambda head: head.set_speed(speed))

    def set_marks(self, start: float | None, end: float | None) -> ReplayState:
        return self._command(lambda head: head.set_marks(start, end))

    def step(self, frames: int) -> ReplayState:
        """Pause and move ``frames`` frames (negative: back), within the take."""
        if not isinstance(frames, int) or frames == 0 or abs(frames) > 100_000:
            raise InvalidReplayRequest(
                f"frames must be a non-zero whole number of frames, got {frames!r}")

        def step(head: Playhead) -> None:
            head.pause()
            head.seek(min(max(head.now() + frames * self.index.frame_s, 0.0), head.duration_s))

        return self._command(step)

    def joint_history(self, window_s: float, *, rate_hz: float = HISTORY_RATE_HZ
                      ) -> list[JointSample]:
        """The joint angles of the ``window_s`` seconds up to the playhead, ``rate_hz``
        samples a second (the plot's history after a seek)."""
        with self._cond:
            t = self._now()
            frames = self.reader.frames_between(t - window_s, t, step_s=1.0 / rate_hz)
            take_pose = self.take_pose
            return [JointSample(t=at, joints=take_pose.joints(frame),
                                truth=take_pose.truth_joints(frame))
                    for at, frame in frames]

    def close(self) -> None:
        with self._cond:
            self._closed = True
            self._cond.notify_all()
        if self._thread.is_alive() and self._thread is not threading.current_thread():
            self._thread.join(timeout=2.0)
        self.reader.close()
