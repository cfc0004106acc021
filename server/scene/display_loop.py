"""The live scene's display loop: a daemon thread drawing the newest pose a fixed number of
times a second, a frame only when the pose (or its truth) is a new object."""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ahrs_mocap.server.os_thread_name import name_os_thread
from ahrs_mocap.server.scene.scene_framing import BodyPoseLike

logger = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]
#: ``() -> (pose, truth)``, either may be None.
PoseSource = Callable[[], tuple[BodyPoseLike | None, BodyPoseLike | None]]
#: ``() -> {segment or spare node: q_person_sensor (4,)}`` or None.
NodeAxesSource = Callable[[], Mapping[str, FloatArray] | None]
#: ``draw(pose, truth, node_axes)``: one frame.
Draw = Callable[[Any, Any, Any], None]
#: How often the loop asks whether anybody looks while nobody does, s: a viewer who
#: arrives sees the pose within this, and a headless capture is not woken 60 times a
#: second for nothing (every wake-up is a switch of the GIL away from the pipeline).
UNWATCHED_POLL_S = 0.2


class DisplayLoop:
    """Calls ``draw(pose, truth, node_axes)`` for every new pose, at most ``rate_hz``
    times a second; an exception in a source or in ``draw`` is logged and the loop goes
    on."""

    def __init__(self, draw: Draw) -> None:
        self._draw = draw
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def start(self, get_pose: PoseSource, *, rate_hz: float = 30.0,
              get_node_axes: NodeAxesSource | None = None,
              is_watched: Callable[[], bool] | None = None) -> None:
        """Start the thread (``get_node_axes``: optional node orientations;
        ``is_watched``: whether anybody looks at the scene, asked every frame, and every
        UNWATCHED_POLL_S while it says no: then nothing is drawn, and the first frame after
        is drawn even when the pose did not change)."""
        if not 0.0 < rate_hz <= 240.0:
            raise ValueError(f"rate_hz must be in (0, 240], got {rate_hz}")
        if self.running:
            raise RuntimeError("the display loop is already running")
        self._stop.clear()
        self._thread = threading.Thread(
            target=self._loop, args=(get_pose, get_node_axes, is_watched, 1.0 / rate_hz),
            name="live-scene-display", daemon=True,
        )
        self._thread.start()

    def stop(self, *, timeout_s: float = 2.0) -> None:
        """Stop the loop and wait for its thread (no-op when not running)."""
        self._stop.set()
        thread, self._thread = self._thread, None
        if thread is not None:
            thread.join(timeout=timeout_s)

    def _loop(self, get_pose: PoseSource, get_node_axes: NodeAxesSource | None,
              is_watched: Callable[[], bool] | None, period_s: float) -> None:
        name_os_thread()
        last: tuple[object, object] = (None, None)
        next_frame = time.monotonic()
        while not self._stop.is_set():
            try:
                if is_watched is not None and not is_watched():
                    last = (None, None)  # nobody looks: nothing drawn, all of it next time
                    self._stop.wait(UNWATCHED_POLL_S)
                    next_frame = time.monotonic()
                    continue
                pose, truth = get_pose()
                if pose is not None and (pose is not last[0] or truth is not last[1]):
                    axes = get_node_axes() if get_node_axes is not None else None
                    self._draw(pose, truth, axes)
                    last = (pose, truth)
            except Exception:
                logger.exception("live scene: drawing a frame failed")
            next_frame += period_s
            delay = next_frame - time.monotonic()
            if delay < 0.0:  # fell behind: do not try to catch up with a burst
                next_frame, delay = time.monotonic(), 0.0
            self._stop.wait(delay)
