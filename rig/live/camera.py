"""The camera as a frame source: a capture loop, and exposure and gain set from the page.

The loop captures a raw frame whenever a page can take one (`FrameFeed.wait_for_demand`), at
most `max_fps` a second, and hands it to the sink with the camera's own capture time, the
exposure and gain it was taken with, and the stage reading at the capture (from `reading_mm`,
which never waits on the stage: the last reading the stage link has; None while unknown). After a pause (no page
open) it drops the camera's buffered frames first (`camera.discard_frames` of the profile).

Exposure and gain are checked as the profile checks them (`plan.exposure_s`, `camera.gain`:
the whole profile validated with the new value, so the page gets the profile's own one-line
reason), then set between two captures; the value shown is what the camera reads back.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from typing import Any

from zcam.config.profile import Profile, validate_profile
from zcam.rig.devices.camera import Camera
from zcam.rig.errors import CameraError
from zcam.rig.live.feed import FrameFeed, LiveFrame

log = logging.getLogger(__name__)

IDLE_S = 0.5
"""A pause this long (no page took a frame) is followed by dropping the buffered frames."""


def checked_setting(profile: Profile, block: str, key: str, value: Any) -> float:
    """`value` for `block.key` if the profile would accept it, else the profile's one-line
    refusal (InputError)."""
    data = profile.model_dump(mode="json")
    data[block][key] = value
    validated = validate_profile(data, source="live")
    return float(getattr(getattr(validated, block), key))


class CameraSource:
    """The profile's camera, opened, captured in a thread of its own while running."""

    def __init__(
        self,
        camera: Camera,
        profile: Profile,
        sink: FrameFeed,
        reading_mm: Callable[[], float | None],
        max_fps: float,
        on_change: Callable[[], None],
    ) -> None:
        self.camera = camera
        self.profile = profile
        self.feed = sink
        self.reading_mm = reading_mm
        self.min_interval_s = 1.0 / max_fps
        self.on_change = on_change
        self.error = ""
        self.fps = 0.0
        self.exposure_s: float | None = None
        self.gain: float | None = None
        self._lock = threading.Lock()
        self._running = threading.Event()
        self._thread: threading.Thread | None = None
        self._captures: list[float] = []

    def start(self) -> None:
        """Open the camera and start capturing."""
        with self._lock:
            self.camera.open()
            if self.exposure_s is None:
                self.exposure_s = self.camera.set_exposure(self.profile.plan.exposure_s)
            else:
                self.exposure_s = self.camera.set_exposure(self.exposure_s)
            self.gain = self.camera.gain()
        self._running.set()
        self._thread = threading.Thread(target=self._loop, name="zcam-live-camera", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """Stop capturing and close the camera (another process may then open it)."""
        self._running.clear()
        if self._thread is not None:
            self._thread.join(timeout=30.0)
            self._thread = None
        with self._lock:
            self.camera.close()
        self.fps = 0.0

    @property
    def running(self) -> bool:
        return self._running.is_set()

    def settings(self) -> dict[str, Any]:
        """Exposure and gain as the camera last read them back, and the last camera error."""
        return {
            "name": self.camera.name,
            "exposure_s": self.exposure_s,
            "gain": self.gain,
            "error": self.error,
        }

    def set_exposure(self, exposure_s: Any) -> float:
        """Set the exposure (s), checked as the profile's `plan.exposure_s`; the read-back."""
        value = checked_setting(self.profile, "plan", "exposure_s", exposure_s)
        with self._lock:
            self.exposure_s = self.camera.set_exposure(value)
        self.on_change()
        return self.exposure_s

    def set_gain(self, gain: Any) -> float:
        """Set the gain, checked as the profile's `camera.gain`; the read-back."""
        value = checked_setting(self.profile, "camera", "gain", gain)
        with self._lock:
            self.gain = self.camera.set_gain(value)
        self.on_change()
        return self.gain

    def _loop(self) -> None:
        idle = True
        last_s = 0.0
        while self._running.is_set():
            if not self.feed.wait_for_demand(IDLE_S):
                idle = True
                continue
            wait_s = last_s + self.min_interval_s - time.monotonic()
            if wait_s > 0:
                time.sleep(wait_s)
            last_s = time.monotonic()
            try:
                frame = self._capture(idle)
            except (CameraError, OSError) as exc:
                self.error = str(exc)
                log.warning("camera: %s", exc)
                self.on_change()
                time.sleep(IDLE_S)
                continue
            idle = False
            if self.error:
                self.error = ""
                self.on_change()
            self.feed.publish(frame)

    def _capture(self, idle: bool) -> LiveFrame:
        reading_mm = self.reading_mm()
        with self._lock:
            if idle:
                self.camera.discard(self.profile.camera.discard_frames)
            exposure_s, gain = self.camera.exposure(), self.camera.gain()
            start = time.monotonic()
            pixels = self.camera.capture(1, raw=True)
            capture_s = time.monotonic() - start
        captured = time.time()
        self._count(captured)
        gap_mm = None if reading_mm is None else self.profile.geometry.gap_mm(reading_mm)
        return LiveFrame(
            pixels, captured, capture_s, exposure_s, gain, reading_mm, gap_mm, camera_fps=self.fps
        )

    def _count(self, captured: float) -> None:
        """The capture rate over the last second."""
        self._captures = [t for t in self._captures if t > captured - 1.0] + [captured]
        if len(self._captures) > 1:
            span = self._captures[-1] - self._captures[0]
            self.fps = (len(self._captures) - 1) / span if span > 0 else 0.0
