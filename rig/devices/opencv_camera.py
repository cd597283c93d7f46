"""OpenCV camera backend: a `CameraBase` (rig.devices.camera) over `cv2.VideoCapture`.

The source is a device index, a device path, a URL or a file pattern (`frame_%03d.png`, read
by OpenCV's image-sequence backend), as `config.camera.OpenCVCamera` describes. Frames are 2D
(rows, columns): with `raw` the capture is asked for unconverted frames
(`CAP_PROP_CONVERT_RGB` off), which keeps 10-16 bit depth where the backend allows; a colour
frame is converted to gray (BGR → Y). The first frame is read on `open` to learn the shape and
dtype; it stays buffered and is the first one delivered or discarded.

Exposure is in seconds and converted to the driver's unit (`exposure_unit`). Every setter reads
the property back; when the device reports another value, that value is logged and returned;
when it does not support the property at all, the request is logged as ignored and kept as the
nominal value. `discard(n)` drops frames buffered during motion. A frame that does not arrive
within `frame_timeout_s` raises `CameraTimeout`, even when the backend's `read()` never returns:
reads run on a watchdog thread of their own, and a read that comes back after its caller timed
out is dropped (its frame was taken at an unknown moment). A camera whose read is still blocked
when it is closed is left unreleased rather than released under the blocked call. Errors of the
backend (`cv2.error`, OSError) are `CameraError`s (the base class's rules: shape, dtype and
bit depth of every frame, argument checks; the bit depth is the dtype's, which is all a capture
says).

A file pattern (`frame_%03d.png`, with backend `images`, or `any`, which would otherwise pick
FFmpeg and reduce 16-bit PNGs to 8 bits) is read by zcam itself with `cv2.imread(...,
IMREAD_UNCHANGED)`, so every frame keeps its own bit depth; numbering starts at the first
existing file from 0 up to 1000, as OpenCV's image-sequence backend does. Such a recorded
source (and a video file) is not `live` (rig.devices.camera): its frames never arrive by
themselves, so none is stale and the engine drops none after a move; file k is the k-th frame
taken. OpenCV's own log lines (`[ WARN:0@…] …`) are silenced (`quiet_opencv`): zcam reports
what matters itself.
"""

from __future__ import annotations

import logging
import math
import os
import queue
import stat
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from zcam.config.camera import OpenCVCamera as OpenCVSettings
from zcam.config.errors import InputError
from zcam.config.optics import SensorSettings
from zcam.rig.devices.camera import CameraBase, FrameFormat, Grab
from zcam.rig.errors import CameraError, CameraTimeout

log = logging.getLogger(__name__)

BACKENDS: dict[str, int] = {
    "any": cv2.CAP_ANY,
    "v4l2": cv2.CAP_V4L2,
    "dshow": cv2.CAP_DSHOW,
    "msmf": cv2.CAP_MSMF,
    "avfoundation": cv2.CAP_AVFOUNDATION,
    "gstreamer": cv2.CAP_GSTREAMER,
    "ffmpeg": cv2.CAP_FFMPEG,
    "images": cv2.CAP_IMAGES,
}
IMAGE_SUFFIXES = (".png", ".tif", ".tiff", ".pgm", ".ppm", ".bmp", ".jpg", ".jpeg")
SEQUENCE_START_LIMIT = 1000
"""The first file of a pattern is looked for from number 0 up to this (as OpenCV does)."""
_NO_FRAME_PAUSE_S = 0.001
_AUTO_EXPOSURE = {"v4l2": (1.0, 3.0)}
_AUTO_EXPOSURE_DEFAULT = (0.25, 0.75)
_UNSUPPORTED = -1.0


def quiet_opencv() -> None:
    """Keep OpenCV's own WARN and INFO lines off stderr (its errors still show)."""
    cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_ERROR)


quiet_opencv()


def is_file_pattern(source: int | str, backend: str) -> bool:
    """Whether the source is a numbered image-file pattern that zcam reads itself."""
    if not isinstance(source, str) or backend not in ("images", "any"):
        return False
    return "%" in source and Path(source).suffix.lower() in IMAGE_SUFFIXES


def is_recorded(source: int | str, backend: str) -> bool:
    """Whether the source is recorded (a file pattern, or a regular file such as a video), so
    that each read is the next recorded frame and none arrives by itself (`Camera.live`)."""
    return is_file_pattern(source, backend) or (isinstance(source, str) and Path(source).is_file())


def refuse_blocking_source(source: int | str, name: str) -> None:
    """Refuse a source path that is a FIFO or a socket: OpenCV's open of one blocks in C, where
    neither a timeout nor Ctrl-C reaches it. Devices (/dev/video0), files and URLs pass."""
    if not isinstance(source, str) or "://" in source:
        return
    try:
        mode = os.stat(source).st_mode
    except (OSError, ValueError):
        return
    if stat.S_ISFIFO(mode) or stat.S_ISSOCK(mode):
        raise CameraError(
            name, "open", detail=f"source {source!r} is a FIFO or socket, not a camera or file"
        )


class FileSequence:
    """Numbered image files behind the `cv2.VideoCapture` calls the driver makes.

    Each `read` returns the next file as `cv2.imread(..., IMREAD_UNCHANGED)` reads it, in its
    own dtype; after the last file it returns (False, None), as a capture does at the end.
    Files are raw by nature, so `CAP_PROP_CONVERT_RGB` reads 0; the other properties are
    unsupported (-1), so exposure and gain are logged as ignored and kept as nominal.
    """

    def __init__(self, pattern: str) -> None:
        self.pattern = pattern
        self._next = -1
        try:
            names = [pattern % k for k in range(SEQUENCE_START_LIMIT + 1)]
        except (TypeError, ValueError):
            return
        self._next = next((k for k, name in enumerate(names) if Path(name).is_file()), -1)

    def isOpened(self) -> bool:
        return self._next >= 0

    def read(self) -> tuple[bool, np.ndarray | None]:
        path = Path(self.pattern % self._next)
        if not path.is_file():
            return False, None
        image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if image is None:
            raise OSError(f"cannot read {path} as an image")
        self._next += 1
        return True, image

    def set(self, prop: int, value: float) -> bool:
        return prop == cv2.CAP_PROP_CONVERT_RGB and value == 0

    def get(self, prop: int) -> float:
        return 0.0 if prop == cv2.CAP_PROP_CONVERT_RGB else _UNSUPPORTED

    def release(self) -> None:
        self._next = -1


class ReadWatchdog:
    """Runs a backend's blocking `read()` on a thread of its own, so a wait for it can end.

    `read(timeout_s)` returns the read's result, or None when it has not returned in time; the
    read then goes on in the background, and its late result is dropped by the next call.
    """

    def __init__(self, read: Callable[[], Any], name: str) -> None:
        self._read = read
        self._requests: queue.Queue[bool] = queue.Queue()
        self._results: queue.Queue[tuple[bool, Any]] = queue.Queue()
        self.outstanding = False
        self._thread = threading.Thread(target=self._serve, name=f"zcam-read {name}", daemon=True)
        self._thread.start()

    def _serve(self) -> None:
        while self._requests.get():
            try:
                self._results.put((True, self._read()))
            except BaseException as exc:
                self._results.put((False, exc))

    def _wait(self, deadline: float) -> tuple[bool, Any] | None:
        try:
            result = self._results.get(timeout=max(0.0, deadline - time.monotonic()))
        except queue.Empty:
            return None
        self.outstanding = False
        return result

    def read(self, timeout_s: float) -> Any | None:
        """The result of one `read()` within `timeout_s`, or None (it is still blocked)."""
        deadline = time.monotonic() + timeout_s
        if self.outstanding and self._wait(deadline) is None:
            return None
        self._requests.put(True)
        self.outstanding = True
        result = self._wait(deadline)
        if result is None:
            return None
        ok, value = result
        if not ok:
            raise value
        return value

    def close(self, timeout_s: float) -> bool:
        """Stop the thread; False when a read is still blocked after `timeout_s`."""
        if self.outstanding and self._wait(time.monotonic() + timeout_s) is None:
            return False
        self._requests.put(False)
        self._thread.join(timeout_s)
        return not self._thread.is_alive()


def exposure_to_device(exposure_s: float, unit: str) -> float:
    """The `CAP_PROP_EXPOSURE` value for an exposure in seconds."""
    if unit == "seconds":
        return exposure_s
    if unit == "v4l2_100us":
        return exposure_s / 1e-4
    return math.log2(exposure_s)


def exposure_from_device(value: float, unit: str) -> float:
    """The exposure in seconds for a `CAP_PROP_EXPOSURE` value."""
    if unit == "seconds":
        return value
    if unit == "v4l2_100us":
        return value * 1e-4
    return 2.0**value


def to_gray(frame: np.ndarray) -> np.ndarray:
    """A 2D frame: gray frames unchanged, BGR(A) frames converted to luma in their own dtype."""
    if frame.ndim == 2:
        return frame
    if frame.ndim == 3 and frame.shape[2] == 1:
        return frame[:, :, 0]
    if frame.ndim == 3 and frame.shape[2] in (3, 4):
        code = cv2.COLOR_BGR2GRAY if frame.shape[2] == 3 else cv2.COLOR_BGRA2GRAY
        return cv2.cvtColor(frame, code)
    raise InputError(f"frame: expected (rows, columns[, 1|3|4]) pixels, got shape {frame.shape}")


class OpenCVCameraDriver(CameraBase):
    """A Camera backed by `cv2.VideoCapture` (`sensor` is not used: a capture says its shape)."""

    device_errors = (cv2.error, OSError)

    def __init__(
        self, settings: OpenCVSettings, sensor: SensorSettings | None = None, *, name: str = ""
    ) -> None:
        super().__init__(name or f"opencv:{settings.source}", settings.frame_timeout_s)
        self.settings = settings
        self._capture: Any = None
        self._watchdog: ReadWatchdog | None = None
        self._pending: np.ndarray | None = None
        self._live = not is_recorded(settings.source, settings.backend)

    @property
    def live(self) -> bool:
        """False for a recorded source (an image sequence, a video file), whose frames are
        never stale."""
        return self._live

    def _do_open(self) -> FrameFormat:
        """Open the source, apply raw mode, exposure mode and gain, read the first frame."""
        settings = self.settings
        refuse_blocking_source(settings.source, self.name)
        capture: Any = (
            FileSequence(str(settings.source))
            if is_file_pattern(settings.source, settings.backend)
            else cv2.VideoCapture(settings.source, BACKENDS[settings.backend])
        )
        if not capture.isOpened():
            capture.release()
            raise CameraError(
                self.name,
                "open",
                detail=f"cannot open source {settings.source!r} ({settings.backend})",
            )
        self._capture = capture
        self._watchdog = ReadWatchdog(capture.read, self.name)
        if settings.raw:
            self._set_property("raw mode", cv2.CAP_PROP_CONVERT_RGB, 0.0)
        if settings.frame_shape is not None:
            rows, columns = settings.frame_shape
            self._set_property("frame width", cv2.CAP_PROP_FRAME_WIDTH, float(columns))
            self._set_property("frame height", cv2.CAP_PROP_FRAME_HEIGHT, float(rows))
        manual, auto = _AUTO_EXPOSURE.get(settings.backend, _AUTO_EXPOSURE_DEFAULT)
        self._set_property(
            "auto exposure", cv2.CAP_PROP_AUTO_EXPOSURE, auto if settings.auto_exposure else manual
        )
        self._exposure_s = self._read_exposure()
        self._gain = capture.get(cv2.CAP_PROP_GAIN)
        if settings.gain is not None:
            self._gain = self._do_set_gain(settings.gain)
        first = self._read("open", settings.frame_timeout_s)
        self._pending = first
        shape = (int(first.shape[0]), int(first.shape[1]))
        return FrameFormat(shape, first.dtype, 8 * first.dtype.itemsize)

    def _do_close(self) -> None:
        """Release the device."""
        capture, self._capture = self._capture, None
        watchdog, self._watchdog = self._watchdog, None
        self._pending = None
        if capture is None:
            return
        if watchdog is not None and not watchdog.close(self.settings.frame_timeout_s):
            log.warning(
                "%s: the driver's read() is still blocked; leaving the device unreleased",
                self.name,
            )
            return
        capture.release()

    def _device(self, command: str) -> Any:
        if self._capture is None:
            raise CameraError(self.name, command, detail="camera is not open")
        return self._capture

    def _set_property(self, what: str, prop: int, value: float) -> float:
        """Set a property and return its read-back; log when the device differs or ignores it."""
        capture = self._device(what)
        accepted = capture.set(prop, value)
        readback = capture.get(prop)
        if not accepted or readback == _UNSUPPORTED:
            log.warning("%s: device ignored %s = %g (reads %g)", self.name, what, value, readback)
        elif not math.isclose(readback, value, rel_tol=1e-3, abs_tol=1e-9):
            log.warning("%s: requested %s = %g, device uses %g", self.name, what, value, readback)
        return readback

    def _read_exposure(self) -> float:
        value = self._device("exposure").get(cv2.CAP_PROP_EXPOSURE)
        if value == _UNSUPPORTED:
            return math.nan
        return exposure_from_device(value, self.settings.exposure_unit)

    def _do_set_exposure(self, exposure_s: float) -> float:
        """Request an exposure (s); return the read-back, or the request if unsupported."""
        unit = self.settings.exposure_unit
        readback = self._set_property(
            "exposure", cv2.CAP_PROP_EXPOSURE, exposure_to_device(exposure_s, unit)
        )
        if readback == _UNSUPPORTED:
            return exposure_s
        return exposure_from_device(readback, unit)

    def _do_set_gain(self, gain: float) -> float:
        """Request a gain; return the read-back, or the request if unsupported."""
        readback = self._set_property("gain", cv2.CAP_PROP_GAIN, gain)
        return readback if readback != _UNSUPPORTED else gain

    def _read(self, command: str, timeout_s: float) -> np.ndarray:
        """One frame from the device, gray, within `timeout_s`."""
        self._device(command)
        watchdog = self._watchdog
        assert watchdog is not None  # set with the capture in `open`
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                result = watchdog.read(max(0.0, deadline - time.monotonic()))
            except (cv2.error, OSError) as exc:
                raise CameraError(self.name, command, detail=f"read failed: {exc}") from exc
            if result is not None:
                ok, frame = result
                if ok and frame is not None:
                    return to_gray(frame)
            if time.monotonic() >= deadline:
                blocked = " (the driver's read() did not return)" if watchdog.outstanding else ""
                raise CameraTimeout(
                    self.name, command, detail=f"no frame within {timeout_s} s{blocked}"
                )
            time.sleep(_NO_FRAME_PAUSE_S)

    def _do_grab(self, timeout_s: float) -> Grab:
        """The frame read on open, then the next one from the device."""
        if self._pending is not None:
            frame, self._pending = self._pending, None
            return Grab(frame)
        return Grab(self._read("capture", timeout_s))
