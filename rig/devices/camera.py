"""The camera interface every camera backend implements, and the base class that owns its rules.

Frames are (rows, columns) arrays. `capture(n_average)` returns the float32 mean of
`n_average` consecutive frames, or, with `raw=True` and `n_average == 1`, the frame in the
device's own integer dtype. Exposure is in seconds; setters return the value read back from the
device, which may differ from the request (the backend logs it when it does).

A camera is `live` when frames arrive whether or not they are asked for (a device, a stream):
frames taken while the stage moved wait in its buffer and must be dropped, and a frame can be
stale (delivered twice). A recorded source (an image sequence, a video file) is not: each read
is the next recorded frame, none is taken during motion, so none is dropped and none is stale
(the engine's stale-frame rule applies to live cameras only).

A camera that can take dark frames by itself (a shutter, or a source it controls) also
implements `Shutter`; the engine closes it for the plan's dark events and opens it for the
frames. Without one, dark frames see whatever light reaches the sensor: the operator covers it.
A camera that reports what its device says (`Reporting`) gives the engine the device's own
values for each frame (a timestamp, a temperature, MMCore's tags: `frame_metadata`) and for the
run (model, serial number, pixel format, bit depth, region of interest: `description`).

`CameraBase` is the template every SDK backend fills in (as python-microscope's `abc.py` does):
its public methods check the rules once for every camera, and a backend implements only its SDK
calls, the protected `_do_*` methods:

- `_do_open() -> FrameFormat`: connect and configure; the shape, dtype and bit depth of the
  frames it will deliver. The dtype must be an unsigned integer that holds the bit depth, so a
  10-16 bit format is never delivered (nor stored) as 8 bits.
- `_do_grab(timeout_s) -> Grab | None`: one frame, None when none came within the timeout (the
  base raises `CameraTimeout`). A `Grab` carries the device's frame number when it has one.
- `_do_set_exposure(s) -> s read back`, `_do_set_gain(gain) -> read back`, `_do_close()` (also
  called after an `_do_open` that failed half-way, so it releases whatever was acquired).
- optionally `_do_discard(n, timeout_s)` (drop frames without grabbing them one by one), and
  `_do_average(n, timeout_s)` with `averages_itself` (a device that averages by itself).

What the base checks, for every backend: arguments (exposure in (0, MAX_SECONDS], gain ≥ 0,
`n_average` ≥ 1, `raw` only with one frame: `InputError`); that the camera is open; that every
frame has the shape and dtype of the format given at open and no pixel above 2^bit_depth − 1
(`InvalidFrame`); that the device's frame number advances with every frame (`StaleFrame`: the
device delivered a frame it had delivered before); the frame timeout (`CameraTimeout`); and
that SDK exceptions (`device_errors`) become `CameraError`s naming the camera and the command.
`close` is idempotent and always marks the camera closed. `frame_counter` counts the fresh
frames delivered since `open`, discarded ones included.
"""

from __future__ import annotations

import abc
import logging
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Protocol, TypeVar, runtime_checkable

import numpy as np

from zcam.config.base import MAX_SECONDS
from zcam.config.errors import InputError
from zcam.rig.errors import CameraError, CameraTimeout, InvalidFrame, RigError, StaleFrame

if TYPE_CHECKING:
    from zcam.config.optics import SensorSettings

log = logging.getLogger(__name__)

_T = TypeVar("_T")
READBACK_RTOL = 1e-3
"""A read-back this far from the request is logged as the device's own choice."""


@runtime_checkable
class Camera(Protocol):
    """A camera. Errors are the `rig.errors.CameraError` family."""

    name: str

    @property
    def shape(self) -> tuple[int, int]:
        """Frame shape (rows, columns)."""
        ...

    @property
    def dtype(self) -> np.dtype:
        """The raw frame dtype (uint8, uint16)."""
        ...

    @property
    def live(self) -> bool:
        """Whether frames arrive by themselves, so that some can be stale (see above)."""
        ...

    @property
    def frame_counter(self) -> int:
        """Number of frames delivered since `open` (a repeated value betrays a stale frame)."""
        ...

    def open(self) -> None: ...

    def close(self) -> None: ...

    def set_exposure(self, exposure_s: float) -> float: ...

    def exposure(self) -> float: ...

    def set_gain(self, gain: float) -> float: ...

    def gain(self) -> float: ...

    def capture(self, n_average: int = 1, raw: bool = False) -> np.ndarray: ...

    def discard(self, n_frames: int) -> None:
        """Read and drop `n_frames` buffered frames (after motion)."""
        ...


@runtime_checkable
class Shutter(Protocol):
    """A camera that can block the light for dark frames."""

    def set_shutter(self, closed: bool) -> None: ...


@runtime_checkable
class Reporting(Protocol):
    """A camera that reports its device's own values (JSON-ready dicts)."""

    @property
    def frame_metadata(self) -> list[dict[str, Any]]:
        """The device's values for each frame of the last capture (empty dicts left out)."""
        ...

    @property
    def description(self) -> dict[str, Any]:
        """The device and its settings as opened: model, serial number, format, ROI, …"""
        ...


@dataclass(frozen=True)
class FrameFormat:
    """What a camera delivers: (rows, columns), an unsigned integer dtype and its bit depth."""

    shape: tuple[int, int]
    dtype: np.dtype
    bit_depth: int


@dataclass(frozen=True)
class Grab:
    """One frame as the SDK delivered it: the pixels (an array the caller may keep), the
    device's frame number when it counts frames, and the device's values for the frame."""

    pixels: np.ndarray
    frame_id: int | None = None
    metadata: Mapping[str, Any] = field(default_factory=dict)


class CameraBase(abc.ABC):
    """A camera whose rules are checked here; a backend fills in the `_do_*` methods."""

    device_errors: tuple[type[BaseException], ...] = (OSError,)
    """The SDK's exceptions, reported as `CameraError`s."""

    def __init__(self, name: str, frame_timeout_s: float) -> None:
        self.name = name
        self.frame_timeout_s = frame_timeout_s
        self._format: FrameFormat | None = None
        self._frame_counter = 0
        self._last_frame_id: int | None = None
        self._frame_metadata: list[dict[str, Any]] = []
        self._exposure_s = math.nan
        self._gain = math.nan

    # -- what a backend implements -------------------------------------------------------

    @abc.abstractmethod
    def _do_open(self) -> FrameFormat:
        """Connect and configure the device; the format of the frames it will deliver."""

    @abc.abstractmethod
    def _do_close(self) -> None:
        """Release the device (called once per `open`, also after a failed `open`)."""

    @abc.abstractmethod
    def _do_grab(self, timeout_s: float) -> Grab | None:
        """One frame within `timeout_s`, or None."""

    @abc.abstractmethod
    def _do_set_exposure(self, exposure_s: float) -> float:
        """Set the exposure; the value (s) the device reads back."""

    @abc.abstractmethod
    def _do_set_gain(self, gain: float) -> float:
        """Set the gain; the value the device reads back."""

    def _do_discard(self, n_frames: int, timeout_s: float) -> None:
        """Grab and drop `n_frames` frames, each checked like a captured one. A backend that
        drops frames its own way overrides this and counts them (`_count_frames`)."""
        for _ in range(n_frames):
            self._checked(self._do_grab(timeout_s), "discard")

    averages_itself = False
    """True for a backend whose device averages (`_do_average`); others average here."""

    def _do_average(self, n_average: int, timeout_s: float) -> Grab | None:
        """The float32 mean of `n_average` frames, its frame number the device's count after
        them (only where `averages_itself`)."""
        raise NotImplementedError

    # -- the public interface ------------------------------------------------------------

    @property
    def is_open(self) -> bool:
        return self._format is not None

    @property
    def live(self) -> bool:
        """Frames arrive by themselves (a device); a backend of a recorded source says False."""
        return True

    @property
    def shape(self) -> tuple[int, int]:
        """Frame shape (rows, columns), known after `open`."""
        return self._format.shape if self._format is not None else (0, 0)

    @property
    def dtype(self) -> np.dtype:
        """The raw frame dtype, known after `open`."""
        return self._format.dtype if self._format is not None else np.dtype(np.uint8)

    @property
    def bit_depth(self) -> int:
        """Bits per pixel of the device's format, known after `open`."""
        return self._format.bit_depth if self._format is not None else 0

    @property
    def frame_counter(self) -> int:
        """Fresh frames delivered since `open` (discarded ones included)."""
        return self._frame_counter

    @property
    def frame_metadata(self) -> list[dict[str, Any]]:
        return list(self._frame_metadata)

    @property
    def description(self) -> dict[str, Any]:
        """The device as opened; a backend adds its own keys."""
        return {}

    def __enter__(self) -> CameraBase:
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def open(self) -> None:
        """Open the device and learn its frame format; opening an open camera does nothing."""
        if self._format is not None:
            return
        try:
            frame_format = self._call("open", self._do_open)
            self._check_format(frame_format)
        except BaseException:
            self._release("open")
            raise
        self._format = frame_format
        self._frame_counter = 0
        self._last_frame_id = None
        self._frame_metadata = []

    def close(self) -> None:
        """Release the device; safe to call twice."""
        if self._format is None:
            return
        self._format = None
        self._call("close", self._do_close)

    def set_exposure(self, exposure_s: float) -> float:
        """Request an exposure (s); return the device's read-back."""
        if not (math.isfinite(exposure_s) and 0 < exposure_s <= MAX_SECONDS):
            raise InputError(
                f"exposure_s: expected > 0 and at most {MAX_SECONDS:g} s, got {exposure_s}"
            )
        self._require_open("exposure")
        readback = self._call("exposure", self._do_set_exposure, float(exposure_s))
        self._log_readback("exposure (s)", exposure_s, readback)
        self._exposure_s = readback
        return readback

    def exposure(self) -> float:
        """The exposure (s) last read back (NaN before the first `set_exposure`, unless the
        backend read it on open)."""
        return self._exposure_s

    def set_gain(self, gain: float) -> float:
        """Request a gain (the device's unit); return its read-back."""
        if not (math.isfinite(gain) and gain >= 0):
            raise InputError(f"gain: expected >= 0, got {gain}")
        self._require_open("gain")
        readback = self._call("gain", self._do_set_gain, float(gain))
        self._log_readback("gain", gain, readback)
        self._gain = readback
        return readback

    def gain(self) -> float:
        """The gain last read back."""
        return self._gain

    def capture(self, n_average: int = 1, raw: bool = False) -> np.ndarray:
        """The float32 mean of `n_average` frames, or with `raw` one frame in its own dtype."""
        if isinstance(n_average, bool) or not isinstance(n_average, int) or n_average < 1:
            raise InputError(f"n_average: expected an integer >= 1, got {n_average!r}")
        if raw and n_average != 1:
            raise InputError(f"raw: only with n_average = 1, got n_average = {n_average}")
        self._require_open("capture")
        if raw:
            grab = self._checked(
                self._call("capture", self._do_grab, self.frame_timeout_s), "capture"
            )
            self._frame_metadata = [dict(grab.metadata)] if grab.metadata else []
            return grab.pixels
        if self.averages_itself:
            mean = self._call("capture", self._do_average, n_average, self.frame_timeout_s)
            checked = self._checked(mean, "capture", n_average, float_mean=True)
            self._frame_metadata = [dict(checked.metadata)] if checked.metadata else []
            return checked.pixels
        total = np.zeros(self.shape, dtype=np.float64)
        metadata: list[dict[str, Any]] = []
        for _ in range(n_average):
            grab = self._checked(
                self._call("capture", self._do_grab, self.frame_timeout_s), "capture"
            )
            total += grab.pixels
            if grab.metadata:
                metadata.append(dict(grab.metadata))
        self._frame_metadata = metadata
        return (total / n_average).astype(np.float32)

    def discard(self, n_frames: int) -> None:
        """Read and drop `n_frames` frames (those buffered during motion)."""
        if isinstance(n_frames, bool) or not isinstance(n_frames, int) or n_frames < 0:
            raise InputError(f"n_frames: expected an integer >= 0, got {n_frames!r}")
        self._require_open("discard")
        if n_frames:
            self._call("discard", self._do_discard, n_frames, self.frame_timeout_s)

    # -- the rules -----------------------------------------------------------------------

    def _check_format(self, frame_format: FrameFormat) -> None:
        rows, columns = frame_format.shape
        dtype = np.dtype(frame_format.dtype)
        if not (rows > 0 and columns > 0):
            raise CameraError(self.name, "open", detail=f"frame shape {frame_format.shape}")
        if dtype.kind != "u" or not 1 <= frame_format.bit_depth <= 8 * dtype.itemsize:
            raise CameraError(
                self.name,
                "open",
                detail=f"{frame_format.bit_depth}-bit frames delivered as {dtype}: expected an "
                "unsigned integer dtype that holds every bit",
            )

    def _checked(
        self, grab: Grab | None, command: str, n_frames: int = 1, float_mean: bool = False
    ) -> Grab:
        """The grab, once it has passed the timeout, format, value and freshness rules."""
        frame_format = self._format
        assert frame_format is not None
        if grab is None:
            raise CameraTimeout(
                self.name, command, detail=f"no frame within {self.frame_timeout_s} s"
            )
        pixels = grab.pixels
        dtype = np.dtype(np.float32) if float_mean else frame_format.dtype
        if pixels.shape != frame_format.shape or pixels.dtype != dtype:
            raise InvalidFrame(
                self.name,
                command,
                detail=f"frame {pixels.shape} {pixels.dtype} differs from the camera's format "
                f"{frame_format.shape} {dtype}",
            )
        full_scale = 2**frame_format.bit_depth - 1
        if pixels.size and (peak := pixels.max()) > full_scale:
            raise InvalidFrame(
                self.name,
                command,
                detail=f"pixel value {peak} beyond the {frame_format.bit_depth}-bit format "
                f"(at most {full_scale})",
            )
        if grab.frame_id is not None:
            last = self._last_frame_id
            if last is not None and grab.frame_id <= last:
                raise StaleFrame(
                    self.name,
                    command,
                    detail=f"stale frame: the device's frame number {grab.frame_id} did not "
                    f"advance past {last}",
                )
            self._last_frame_id = grab.frame_id
        self._frame_counter += n_frames
        return grab

    def _count_frames(self, n_frames: int) -> None:
        """Count frames a backend delivered or dropped without `_checked`."""
        self._frame_counter += n_frames

    def _require_open(self, command: str) -> None:
        if self._format is None:
            raise CameraError(self.name, command, detail="camera is not open")

    def _call(self, command: str, action: Callable[..., _T], *args: Any) -> _T:
        """`action(*args)`, its SDK exceptions reported as `CameraError`."""
        try:
            return action(*args)
        except (RigError, InputError):
            raise
        except self.device_errors as exc:
            raise CameraError(
                self.name, command, detail=f"{exc.__class__.__name__}: {_one_line(exc)}"
            ) from exc

    def _release(self, command: str) -> None:
        """Release after a failed open, keeping the error that made it fail."""
        try:
            self._do_close()
        except Exception as exc:
            log.warning("%s: releasing after a failed %s: %s", self.name, command, exc)

    def _log_readback(self, what: str, requested: float, readback: float) -> None:
        if not math.isclose(readback, requested, rel_tol=READBACK_RTOL, abs_tol=1e-12):
            log.warning(
                "%s: requested %s = %g, device uses %g", self.name, what, requested, readback
            )


def _one_line(error: BaseException) -> str:
    """An SDK's message on one line (pylon's span several)."""
    return " ".join(str(error).split()) or error.__class__.__name__


def check_camera_frames(camera: Camera, sensor: SensorSettings) -> None:
    """Refuse an open camera whose frames are not the profile's `sensor.shape` and
    `sensor.bit_depth`: another shape, or integer frames narrower than the depth (it would be
    lost) or wider than it needs (uint16 frames for an 8-bit sensor)."""
    rows, columns = camera.shape
    if (rows, columns) != tuple(sensor.shape):
        raise InputError(
            f"camera {camera.name}: delivers {rows}×{columns} frames but sensor.shape = "
            f"[{sensor.shape[0]}, {sensor.shape[1]}]; set sensor.shape = [{rows}, {columns}]"
        )
    dtype = np.dtype(camera.dtype)
    if dtype.kind not in "ui":
        return
    bits, depth = 8 * dtype.itemsize, sensor.bit_depth
    if bits < depth:
        raise InputError(
            f"camera {camera.name}: delivers {dtype} frames ({bits} bits) but sensor.bit_depth = "
            f"{depth}: the depth would be lost; use a source that keeps it (camera.raw = true; "
            f"an image sequence is read unchanged), or set sensor.bit_depth = {bits}"
        )
    if depth <= 8 < bits:
        raise InputError(
            f"camera {camera.name}: delivers {dtype} frames ({bits} bits) but sensor.bit_depth = "
            f"{depth}; set sensor.bit_depth to the camera's (10, 12, 14 or 16)"
        )
