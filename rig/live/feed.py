"""Frames on their way to the pages: `LiveFrame`, the sources' interface, and the hub.

A frame source (the camera's capture loop, a run being followed, later the runner's frame
events) hands each frame to a sink, `FrameSink = Callable[[LiveFrame], None]`; the hub's
`FrameFeed.publish` is that sink. It returns at once (the source never waits for a page): an
encoder thread analyses the frame (rig.live.analysis) and encodes it once for every page, then
offers it to each page's `Subscriber`.

Flow control. A page acknowledges each frame once it has painted it, and may have
`CREDITS` frames unacknowledged; a subscriber holds at most one camera frame waiting (a newer
one replaces it: a live view shows the latest frame) but every frame of a run, in order (a
followed run is shown frame by frame). The camera's loop captures only while some page can
take a frame and the encoder is idle (`FrameFeed.wait_for_demand`), so a frame never waits for
the encoder, a slow page slows the capture instead of filling a queue, and nothing is captured
while no page is open.

A frame message is binary: a 4-byte little-endian length, a JSON header (the frame's figures,
its point source, its histogram, where it came from, the preview's shape), the preview's gray
levels (rows × columns bytes) and its saturation bits (rig.live.analysis.Preview).
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import struct
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from zcam.rig.live.analysis import frame_stats, point_source, preview, preview_factor

log = logging.getLogger(__name__)

CREDITS = 2
"""Frames a page may have received but not yet painted."""


@dataclass(frozen=True)
class RunFrame:
    """Where a frame of a followed run belongs: its slot and its place in the plan."""

    kind: str
    index: int
    sequence: int


@dataclass(frozen=True)
class LiveFrame:
    """One frame for the pages, with what is known about how it was taken."""

    pixels: np.ndarray
    captured_s: float
    """When the frame was in hand (epoch seconds; a run frame: when its capture began)."""
    capture_s: float | None = None
    """The camera's own time for the capture (s), when this process captured it."""
    exposure_s: float | None = None
    gain: float | None = None
    stage_mm: float | None = None
    gap_mm: float | None = None
    run: RunFrame | None = None
    camera_fps: float | None = None
    """The camera's capture rate over the last second (live frames)."""


FrameSink = Callable[[LiveFrame], None]
"""Where a frame source hands its frames (`FrameFeed.publish`)."""


@dataclass
class View:
    """How the pages want frames: the largest preview (rows, columns) and the contrast
    (`auto`: the frame's own min to max; `full`: 0 to full scale)."""

    max_rows: int = 480
    max_cols: int = 640
    contrast: str = "auto"


@dataclass(frozen=True)
class Sensor:
    """What the encoder needs of the profile's sensor."""

    bit_depth: int
    pixel_pitch_mm: float


def encode(frame: LiveFrame, sequence: int, view: View, sensor: Sensor) -> bytes:
    """The binary message of a frame (see the module docstring)."""
    pixels = frame.pixels
    stats = frame_stats(pixels, sensor.bit_depth)
    source = point_source(pixels, sensor.pixel_pitch_mm)
    factor = preview_factor(pixels.shape, view.max_rows, view.max_cols)
    low, high = (0.0, float(stats.full_scale_adu))
    if view.contrast == "auto":
        low, high = stats.min_adu, max(stats.max_adu, stats.min_adu + 1.0)
    shown = preview(pixels, factor, low, high, stats.full_scale_adu, stats.saturated_px > 0)
    rows, cols = shown.gray.shape
    header = {
        "type": "frame",
        "seq": sequence,
        "shape": list(pixels.shape),
        "preview_shape": [rows, cols],
        "factor": factor,
        "contrast": [low, high],
        "captured": frame.captured_s,
        "capture_s": frame.capture_s,
        "camera_fps": frame.camera_fps,
        "encoded": time.time(),
        "exposure_s": frame.exposure_s,
        "gain": frame.gain,
        "stage_mm": frame.stage_mm,
        "gap_mm": frame.gap_mm,
        "run": None if frame.run is None else vars(frame.run),
        "stats": stats.to_json(),
        "source": None if source is None else source.to_json(),
    }
    text = json.dumps(header, separators=(",", ":")).encode("utf-8")
    return b"".join(
        [struct.pack("<I", len(text)), text, shown.gray.tobytes(), shown.saturated_bits]
    )


@dataclass
class Message:
    """An encoded frame, and whether it is a run's (never dropped) or the camera's."""

    data: bytes
    from_run: bool


@dataclass
class Subscriber:
    """One page's connection: what waits to be sent to it, and its credit."""

    loop: asyncio.AbstractEventLoop
    wake: asyncio.Event = field(default_factory=asyncio.Event)
    camera: Message | None = None
    run: deque[Message] = field(default_factory=deque)
    credits: int = CREDITS
    state_dirty: bool = True

    def poke(self) -> None:
        """Wake the page's sender (from any thread; nothing once the server's loop is closed)."""
        with contextlib.suppress(RuntimeError):
            self.loop.call_soon_threadsafe(self.wake.set)

    def can_take_camera_frame(self) -> bool:
        return self.camera is None and self.credits > len(self.run)


class FrameFeed:
    """The hub between frame sources and pages; `publish` is the sources' sink."""

    def __init__(self, sensor: Sensor) -> None:
        self.sensor = sensor
        self.view = View()
        self._lock = threading.Condition()
        self._camera: LiveFrame | None = None
        self._run: deque[LiveFrame] = deque()
        self._subscribers: list[Subscriber] = []
        self._sequence = 0
        self._encoding = False
        self._closed = False
        self._thread = threading.Thread(target=self._encode_loop, name="zcam-live-encoder")
        self._thread.daemon = True
        self._thread.start()

    def publish(self, frame: LiveFrame) -> None:
        """Queue a frame for the pages (a camera frame replaces one not yet encoded)."""
        with self._lock:
            if frame.run is None:
                self._camera = frame
            else:
                self._run.append(frame)
            self._lock.notify_all()

    def wait_for_demand(self, timeout_s: float) -> bool:
        """Wait until some page can take a camera frame that is not yet on its way; False
        after `timeout_s` without one (no page open, or every page busy)."""
        deadline = time.monotonic() + timeout_s
        with self._lock:
            while not self._demand():
                left = deadline - time.monotonic()
                if left <= 0 or self._closed:
                    return False
                self._lock.wait(left)
            return True

    def _demand(self) -> bool:
        idle = self._camera is None and not self._encoding
        return idle and any(s.can_take_camera_frame() for s in self._subscribers)

    def subscribe(self, loop: asyncio.AbstractEventLoop) -> Subscriber:
        subscriber = Subscriber(loop)
        with self._lock:
            self._subscribers.append(subscriber)
            self._lock.notify_all()
        return subscriber

    def unsubscribe(self, subscriber: Subscriber) -> None:
        with self._lock:
            if subscriber in self._subscribers:
                self._subscribers.remove(subscriber)

    def take(self, subscriber: Subscriber) -> Message | None:
        """The next message a page may be sent now (run frames first), or None."""
        with self._lock:
            if subscriber.credits <= 0:
                return None
            if subscriber.run:
                message: Message | None = subscriber.run.popleft()
            else:
                message, subscriber.camera = subscriber.camera, None
            if message is not None:
                subscriber.credits -= 1
            return message

    def take_state(self, subscriber: Subscriber) -> bool:
        """Whether the page should be sent the state again (once per change)."""
        with self._lock:
            dirty, subscriber.state_dirty = subscriber.state_dirty, False
            return dirty

    def acknowledge(self, subscriber: Subscriber) -> None:
        """A page painted a frame: it may be sent another."""
        with self._lock:
            subscriber.credits = min(CREDITS, subscriber.credits + 1)
            self._lock.notify_all()
        subscriber.poke()

    def state_changed(self) -> None:
        """Tell every page to fetch the session's state again."""
        with self._lock:
            subscribers = list(self._subscribers)
            for subscriber in subscribers:
                subscriber.state_dirty = True
        for subscriber in subscribers:
            subscriber.poke()

    def close(self) -> None:
        with self._lock:
            self._closed = True
            self._lock.notify_all()
        self._thread.join(timeout=5.0)

    def _next_frame(self) -> LiveFrame | None:
        with self._lock:
            while not self._closed and self._camera is None and not self._run:
                self._lock.wait()
            if self._closed:
                return None
            self._encoding = True
            if self._run:
                return self._run.popleft()
            frame, self._camera = self._camera, None
            return frame

    def _encode_loop(self) -> None:
        while (frame := self._next_frame()) is not None:
            self._sequence += 1
            try:
                data = encode(frame, self._sequence, self.view, self.sensor)
            except Exception:
                log.exception("could not encode a frame for the page")
                with self._lock:
                    self._encoding = False
                    self._lock.notify_all()
                continue
            message = Message(data, frame.run is not None)
            with self._lock:
                self._encoding = False
                subscribers = list(self._subscribers)
                for subscriber in subscribers:
                    if message.from_run:
                        subscriber.run.append(message)
                    else:
                        subscriber.camera = message
                self._lock.notify_all()
            for subscriber in subscribers:
                subscriber.poke()
