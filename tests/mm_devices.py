"""Python devices for pymmcore-plus's UniMMCore, loaded by the test .cfg files as `#py pyDevice`
lines (this folder is on sys.path under pytest; tests never import it for anything else).

`ZcamTestCamera` is a 48 × 64 uint16 camera whose frame k (from 1) has every pixel at
`frame_value(k)`; it reports its exposure (ms) and a Binning property. A test reaches the
instance a core loaded through `ZcamTestCamera.latest` and can make the next frame hang (until
released), come in another shape, or fail. `ZcamTestStage` is a Z stage in µm whose moves
finish at once, and `ZcamTestShutter` a shutter, for a pymmcore-plus MDA (whose engine opens
and closes the Core-Shutter around each image).
"""

from __future__ import annotations

import threading
from typing import ClassVar

import numpy as np
from pymmcore_plus.experimental.unicore import ShutterDevice, SimpleCameraDevice, StageDevice

SHAPE = (48, 64)


def frame_value(k: int) -> int:
    """The value of every pixel of frame k."""
    return 100 + 7 * k


class ZcamTestCamera(SimpleCameraDevice):
    latest: ClassVar[ZcamTestCamera | None] = None

    def __init__(self) -> None:
        super().__init__()
        self._exposure_ms = 10.0
        self._binning = 1
        self._shape = SHAPE
        self.frames = 0
        self.running = threading.Event()
        self.running.set()
        self.fail_next = False
        type(self).latest = self

    def get_exposure(self) -> float:
        return self._exposure_ms

    def set_exposure(self, exposure: float) -> None:
        self._exposure_ms = float(exposure)

    def get_binning(self) -> int:
        return self._binning

    def set_binning(self, value: int) -> None:
        self._binning = int(value)

    def sensor_shape(self) -> tuple[int, int]:
        return self._shape

    def dtype(self) -> type:
        return np.uint16

    def reshape(self, shape: tuple[int, int]) -> None:
        self._shape = shape

    def snap(self, buffer: np.ndarray) -> dict[str, str]:
        self.running.wait()
        if self.fail_next:
            self.fail_next = False
            raise RuntimeError("ZcamTestCamera: the sensor read-out failed")
        self.frames += 1
        buffer[:] = frame_value(self.frames)
        return {"ZcamFrame": str(self.frames)}


class ZcamTestStage(StageDevice):
    """A Z stage (µm) that is where it was last sent."""

    def __init__(self) -> None:
        super().__init__()
        self._position_um = 0.0

    def get_position_um(self) -> float:
        return self._position_um

    def set_position_um(self, value: float) -> None:
        self._position_um = float(value)

    def home(self) -> None:
        self._position_um = 0.0

    def stop(self) -> None:
        pass

    def set_origin(self) -> None:
        self._position_um = 0.0


class ZcamTestShutter(ShutterDevice):
    """A shutter that is as it was last set."""

    def __init__(self) -> None:
        super().__init__()
        self._open = False

    def get_open(self) -> bool:
        return self._open

    def set_open(self, open: bool) -> None:
        self._open = bool(open)
