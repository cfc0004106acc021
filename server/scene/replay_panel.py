"""The Replay folder of the panel: a take's timeline, and **Replay take** beside the takes.

**Replay take** (in the Recording folder, under the chosen take's details) replays the
chosen take: the scene, ``/ws/pose``, ``/api/pose`` and the joint-angle plot show it
instead of the live pose (:class:`~server.replay.service.ReplayService`; the nodes keep
running). The Replay folder then holds: a state line (``Replay <id> · 0:12.34 / 1:05``
and whether it plays), a timeline bar (the take, its in-out range shaded, the playhead),
the **Time** slider to scrub, **Play / Pause / -1 frame / +1 frame**, **Speed** (0.25x
to 4x), **Set in / Set out / Clear** (the marks), links exporting the marked range
(BVH, OpenSim, C3D with ``start``/``end``, docs/exports.md) and **Stop replay** (back
to live). Times are seconds of the take.

Button callbacks run in viser's thread pool, :meth:`ReplayPanel.refresh` in the scene's
refresh thread; the service is thread-safe, and a lock orders the widget updates.
Values the server assigns to the slider or the dropdown call their callbacks without a
client, which are ignored (only a user's change seeks). A user's scrub is read on the event
loop the moment viser applies it (the seek itself then runs in a thread), and the refresh
leaves a slider the user just moved alone for :data:`SCRUB_HOLD_S`: otherwise a refresh
between the two could write the old playhead back, and the seek would read that instead
of where the user clicked.
"""

from __future__ import annotations

import asyncio
import math
import threading
import time
from collections.abc import Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from ahrs_mocap.server.domain_errors import ConflictError, InvalidRequestError, NotFoundError
from ahrs_mocap.server.replay.errors import ReplayNotRunning
from ahrs_mocap.server.replay.player import ReplayState
from ahrs_mocap.server.replay.service import ReplayService, format_clock
from ahrs_mocap.server.scene.notifications import notify
from ahrs_mocap.server.scene.recording_panel import EXPORTS

if TYPE_CHECKING:
    import viser

    from ahrs_mocap.server.pose_publisher import PoseSnapshot
    from ahrs_mocap.server.scene.recording_panel import RecordingPanel

#: The speeds of the dropdown, times real time (the API takes any in 0.25 .. 4).
SPEEDS: dict[str, float] = {"0.25x": 0.25, "0.5x": 0.5, "1x": 1.0, "2x": 2.0, "4x": 4.0}
NO_REPLAY = ("No replay. Choose a take under **Recording** and press **Replay take**: the "
             "scene shows it instead of the live nodes (which keep running).")
#: Seconds at most the refresh leaves the Time slider alone after a user moved it, until
#: the scrub's seek has landed.
SCRUB_HOLD_S = 1.0
TRANSPORT = ("Play", "Pause", "-1 frame", "+1 frame")
MARKS = ("Set in", "Set out", "Clear")
#: Colours of the timeline bar (CSS): track, in-out range, playhead.
TRACK_COLOUR, RANGE_COLOUR, PLAYHEAD_COLOUR = "#dee2e6", "#74c0fc", "#d9480f"


def precise_clock(seconds: float) -> str:
    """``m:ss.ss``: the playhead to a hundredth of a second."""
    seconds = max(0.0, seconds)
    minutes, secs = divmod(seconds, 60.0)
    return f"{int(minutes)}:{secs:05.2f}"


def on_step(t: float, step: float, duration_s: float) -> float:
    """``t`` (s) on the slider's grid of ``step`` (rounded to its decimals), within the
    take."""
    decimals = max(0, -math.floor(math.log10(step))) if step > 0 else 3
    return round(min(max(round(t / step) * step, 0.0), duration_s), decimals)


def replay_status(state: ReplayState | None) -> str | None:
    """The status line's replay part: ``<id> 0:12 / 1:05``; None without a replay."""
    if state is None:
        return None
    return f"{state.recording_id} {format_clock(state.t)} / {format_clock(state.duration_s)}"


def state_text(state: ReplayState) -> str:
    """The Replay folder's state line (markdown)."""
    mode = f"playing at {state.speed:g}x" if state.playing else "paused"
    text = (f"**Replay** `{state.recording_id}` · {precise_clock(state.t)} / "
            f"{precise_clock(state.duration_s)} · {mode}")
    if state.note:
        text += f"  \n**Note:** {state.note}"
    return text


def marks_text(state: ReplayState) -> str:
    """``In 0:05.20 · Out 0:40.00 (34.80 s)``, or how to set them."""
    if state.start is None and state.end is None:
        return "No in/out marks: **Set in** and **Set out** mark the playhead."
    start = 0.0 if state.start is None else state.start
    end = state.duration_s if state.end is None else state.end
    return (f"**In** {precise_clock(start)} · **Out** {precise_clock(end)} "
            f"({end - start:.2f} s)")


#: Style of the export links of the marked range (as the Recording folder's).
LINK_STYLE = ("display:inline-block;margin:0 0.4em 0.3em 0;padding:0.15em 0.7em;"
              "border:1px solid #888;border-radius:4px;text-decoration:none;font-size:0.85em")


def export_links(state: ReplayState) -> str:
    """HTML links exporting the marked range (``GET /api/recordings/ID.bvh|sto|c3d`` with
    ``start``/``end`` in seconds of the take, docs/exports.md); empty without marks."""
    if state.start is None and state.end is None:
        return ""
    query = "&".join(f"{name}={value:.6f}" for name, value in (("start", state.start),
                                                               ("end", state.end))
                     if value is not None)
    links = "".join(
        f'<a href="/api/recordings/{state.recording_id}.{ext}?{query}" '
        f'download="{state.recording_id}.{ext}" title="{hint}" data-format="{ext}" '
        f'style="{LINK_STYLE}">{label}</a>' for label, ext, hint in EXPORTS)
    return f'<p style="margin:0.2em 0 0.2em 0">Export the marked range: {links}</p>'


def timeline_html(state: ReplayState) -> str:
    """A bar for the whole take: the in-out range shaded (when marked), the playhead a
    line."""
    length = state.duration_s or 1.0
    start = 0.0 if state.start is None else state.start
    end = state.duration_s if state.end is None else state.end

    def percent(t: float) -> float:
        return round(100.0 * min(max(t / length, 0.0), 1.0), 1)

    a, b, p = percent(start), percent(end), percent(state.t)
    marked = state.start is not None or state.end is not None
    shaded = (f'<div style="position:absolute;left:{a}%;width:{b - a:.1f}%;top:0;bottom:0;'
              f'background:{RANGE_COLOUR};border-radius:3px"></div>') if marked else ""
    return (
        '<div style="margin:0.3em 0 0.1em 0">'
        f'<div style="position:relative;height:12px;background:{TRACK_COLOUR};'
        f'border-radius:3px">{shaded}'
        f'<div style="position:absolute;left:calc({p}% - 1px);width:3px;top:-3px;'
        f'bottom:-3px;background:{PLAYHEAD_COLOUR}"></div></div>'
        '<div style="display:flex;justify-content:space-between;font-size:0.8em;'
        f'opacity:0.8"><span>0:00</span><span>{format_clock(state.duration_s)}</span>'
        "</div></div>"
    )


@dataclass(frozen=True, slots=True)
class _SliderKey:
    """What the slider is built for (rebuilt when it changes)."""

    recording_id: str
    duration_s: float
    step_s: float
    start: float | None
    end: float | None


class DisplayedPoseSource:
    """The joint plot's source: the displayed pose (the replay's during one) and, after a
    jump in a replay, the joint angles of the window before the playhead."""

    def __init__(self, joint_names: list[str], service: ReplayService) -> None:
        self.joint_names = joint_names
        self.service = service

    def pose(self) -> PoseSnapshot:
        return self.service.display.snapshot

    def history(self, snapshot: PoseSnapshot, window_s: float
                ) -> list[tuple[float, Mapping[str, float], Mapping[str, float] | None]]:
        """``(t, joints, truth)`` of the ``window_s`` s before a replayed ``snapshot``;
        nothing for a live one (its history builds up as it goes)."""
        if snapshot.source != "replay":
            return []
        try:
            samples = self.service.joint_history(window_s)
        except ReplayNotRunning:
            return []
        return [(s.t, s.joints, s.truth) for s in samples]


class ReplayPanel:
    """The Replay folder and the Replay take button (see the module docstring)."""

    def __init__(self, viser_server: viser.ViserServer, service: ReplayService, *,
                 recording: RecordingPanel, order: float) -> None:
        self.server = viser_server
        self.service = service
        self.recording = recording
        self._lock = threading.RLock()
        self._slider_key: _SliderKey | None = None
        self._slider_stamp = 0.0  # the slider's update_timestamp after the server's last write
        gui = viser_server.gui
        with recording.folder:  # under the chosen take's details, before Download CSV
            self.replay_button = gui.add_button(
                "Replay take", icon="player-play", disabled=True,
                order=0.5 * (recording.details.order + recording.download_button.order),
                hint="Show this take in the scene instead of the live nodes",
            )
        self.folder = gui.add_folder("Replay", order=order, expand_by_default=True)
        with self.folder:
            self.state = gui.add_markdown(NO_REPLAY)
            self.timeline = gui.add_html("", visible=False)
            self.time = self._add_slider(None)
            self.transport = gui.add_button_group("Playback", TRANSPORT, visible=False)
            self.speed = gui.add_dropdown("Speed", tuple(SPEEDS), initial_value="1x",
                                          visible=False, hint="Times real time")
            self._seen_speed: str | None = "1x"  # the speed label refresh last saw
            self.marks = gui.add_button_group("Marks", MARKS, visible=False,
                                              hint="In and out marks at the playhead")
            self.marks_note = gui.add_markdown("", visible=False)
            self.exports = gui.add_html("", visible=False)
            self.stop_button = gui.add_button("Stop replay", icon="player-stop", color="gray",
                                              visible=False, hint="Back to the live nodes")
        self.replay_button.on_click(self._on_replay)
        self.transport.on_click(self._on_transport)
        self.speed.on_update(self._on_speed)
        self.marks.on_click(self._on_marks)
        self.stop_button.on_click(self._on_stop)
        self.refresh()

    # ---- widgets -------------------------------------------------------------------

    def _add_slider(self, state: ReplayState | None) -> Any:
        gui = self.server.gui
        if state is None:
            slider = gui.add_slider("Time (s)", 0.0, 1.0, 0.01, 0.0, visible=False,
                                    order=self.timeline.order + 0.5)
        else:
            marks: list[tuple[float, str]] = [(0.0, "0:00")]
            if state.start is not None:
                marks.append((state.start, "in"))
            if state.end is not None:
                marks.append((state.end, "out"))
            marks.append((state.duration_s, format_clock(state.duration_s)))
            step = max(round(state.frame_s, 3), 0.001)
            slider = gui.add_slider(
                "Time (s)", 0.0, state.duration_s, step,
                on_step(state.t, step, state.duration_s),
                marks=tuple(marks), order=self.timeline.order + 0.5,
                hint="Drag or click to show any time of the take")
        slider.on_update(self._on_scrub)
        self._slider_stamp = slider.update_timestamp
        return slider

    def _scrubbed_just_now(self) -> bool:
        """Whether a user moved the Time slider within :data:`SCRUB_HOLD_S` (viser stamps
        every change; the server's own writes are remembered in ``_slider_stamp``)."""
        stamp = self.time.update_timestamp
        return stamp != self._slider_stamp and time.time() - stamp < SCRUB_HOLD_S

    def _rebuild_slider(self, state: ReplayState) -> None:
        key = _SliderKey(state.recording_id, state.duration_s, state.frame_s, state.start,
                         state.end)
        if key == self._slider_key:
            return
        self._slider_key = key
        old = self.time
        with self.folder:
            self.time = self._add_slider(state)
        old.remove()

    # ---- periodic ------------------------------------------------------------------

    def refresh(self) -> None:
        """Follow the replay: state line, timeline, slider, speed (any thread)."""
        with self._lock:
            state = self.service.current()
            rid = self.recording.selected_id()
            active = self.recording.runtime.store.active
            self.replay_button.disabled = rid is None or (active is not None and
                                                          active.id == rid)
            shown = state is not None
            for widget in (self.timeline, self.transport, self.speed, self.marks,
                           self.marks_note, self.exports, self.stop_button):
                if widget.visible != shown:
                    widget.visible = shown
            if state is None:
                self._slider_key = None
                if self.time.visible:
                    self.time.visible = False
                if self.state.content != NO_REPLAY:
                    self.state.content = NO_REPLAY
                return
            self._rebuild_slider(state)
            for widget, content in ((self.state, state_text(state)),
                                    (self.marks_note, marks_text(state)),
                                    (self.exports, export_links(state))):
                if widget.content != content:
                    widget.content = content
            html = timeline_html(state)
            if self.timeline.content != html:
                self.timeline.content = html
            value = on_step(state.t, self.time.step, state.duration_s)
            if (abs(self.time.value - value) > 0.5 * self.time.step
                    and not self._scrubbed_just_now()):
                self.time.value = value
                self._slider_stamp = self.time.update_timestamp
            # only a change of the replay's speed moves the dropdown (as the outputs'
            # boxes: an unchanged state written back could overwrite a choice not yet seen
            # by its callback)
            label = next((k for k, v in SPEEDS.items() if v == state.speed), None)
            if label is not None and label != self._seen_speed:
                self._seen_speed = label
                if self.speed.value != label:
                    self.speed.value = label

    # ---- callbacks -------------------------------------------------------------------

    def _do(self, event: Any, title: str, action: Any) -> None:
        """Run a service call for a click; errors become a red toast."""
        try:
            action()
        except (ConflictError, NotFoundError, InvalidRequestError) as exc:
            notify(event, title, str(exc), error=True)
        self.refresh()

    def _on_replay(self, event: Any) -> None:
        rid = self.recording.selected_id()
        if rid is None:
            return
        if not self.service.indexed(rid):  # the first replay of a take reads it once
            notify(event, "Opening the take",
                   "Its first replay indexes it for seeking (a few seconds for a long take).")
        self._do(event, "Not replayed", lambda: self.service.open(rid))

    def _on_transport(self, event: Any) -> None:
        actions = {"Play": self.service.play, "Pause": self.service.pause,
                   "-1 frame": lambda: self.service.step(-1),
                   "+1 frame": lambda: self.service.step(1)}
        action = actions.get(event.target.value)
        if action is not None:
            self._do(event, "Replay", action)

    async def _on_scrub(self, event: Any) -> None:
        """A user's scrub: the value is read here on the event loop, right after viser
        applied it (a thread-pool callback could read a value the refresh wrote back in
        between); the seek runs in a thread."""
        if getattr(event, "client", None) is None:  # the server moved it: not a scrub
            return
        value, stamp = float(event.target.value), event.target.update_timestamp
        await asyncio.to_thread(self._do, event, "Replay", lambda: self.service.seek(value))
        with self._lock:  # this scrub has landed: the slider follows the playhead again
            if self.time.update_timestamp == stamp:
                self._slider_stamp = stamp

    def _on_speed(self, event: Any) -> None:
        if getattr(event, "client", None) is None:
            return
        speed = SPEEDS.get(event.target.value)
        if speed is not None:
            self._do(event, "Replay", lambda: self.service.set_speed(speed))

    def _on_marks(self, event: Any) -> None:
        choice = event.target.value

        def apply() -> None:
            state = self.service.state()
            if choice == "Set in":
                end = state.end if state.end is None or state.end > state.t else None
                self.service.set_marks(state.t, end)
            elif choice == "Set out":
                start = state.start if state.start is None or state.start < state.t else None
                self.service.set_marks(start, state.t)
            else:
                self.service.set_marks(None, None)

        self._do(event, "Marks not set", apply)

    def _on_stop(self, event: Any) -> None:
        self._do(event, "Replay", self.service.stop)

    def close(self) -> None:
        self.folder.remove()
        self.replay_button.remove()
