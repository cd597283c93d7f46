"""The camera interface every camera backend implements (OpenCV, the virtual camera).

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
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Protocol, runtime_checkable

import numpy as np

from zcam.config.errors import InputError

if TYPE_CHECKING:
    from zcam.config.optics import SensorSettings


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
