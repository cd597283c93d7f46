"""Micro-Manager cameras through pymmcore-plus (the `micromanager` extra): a `CameraBase` over
the camera of a Micro-Manager configuration, as `config.camera.MicroManagerCamera` describes.

The core is pymmcore-plus's `UniMMCore`, which loads the C++ device adapters of a Micro-Manager
installation (`micromanager_path`, or the one pymmcore-plus finds) and devices written in Python
(`#py pyDevice,LABEL,module,Class` lines of the `.cfg`), so the same backend drives a lab's own
configuration and, in the tests, Python cameras without any adapter installed. The camera is the
profile's `device` label, or the configuration's Core-Camera.

Exposure, region of interest, binning and bit depth are what the configuration leaves: they come
from MMCore (getExposure in ms, getROI, the Binning property, getImageBitDepth). The profile's
`camera.binning` must agree with MMCore's, since it sets the pitch of the stored frames (and the
factory checks the frames against `[sensor]`); a camera of more than one component (colour) or
more than 16 bits is refused. MMCore's pixel size
(getPixelSizeUm, at the sample plane of a microscope) is recorded in `description`, not used.

Frames: each is a one-image sequence acquisition (startSequenceAcquisition(1, 0, true)) begun
when it is asked for, so none was exposed before the request, waited for within
`frame_timeout_s` (`CameraTimeout`: the sequence is stopped); its MMCore tags (ImageNumber,
ElapsedTime-ms, the camera's own) are the frame's metadata. MMCore's errors (RuntimeError) are
`CameraError`s. Closing stops any sequence and unloads every device of the configuration.
"""

from __future__ import annotations

import contextlib
import logging
import re
import threading
import time
from collections.abc import Iterator
from typing import Any

import numpy as np
from pymmcore_plus import DeviceType
from pymmcore_plus.experimental.unicore import UniMMCore

from zcam.config.camera import MicroManagerCamera
from zcam.config.errors import InputError
from zcam.config.optics import SensorSettings
from zcam.rig.devices.camera import CameraBase, FrameFormat, Grab
from zcam.rig.errors import CameraError

log = logging.getLogger(__name__)

POLL_S = 0.001
"""How often the wait for a sequence's image looks at MMCore's buffer."""
_BINNING = re.compile(r"^\s*(\d+)")


@contextlib.contextmanager
def quiet_discovery() -> Iterator[None]:
    """Keep pymmcore-plus's "no Micro-Manager installation found" log line off stderr while a
    core starts: Python devices need none, and a configuration that needs adapters fails to
    load with its own error."""
    logger = logging.getLogger("pymmcore-plus")
    level = logger.level
    logger.setLevel(logging.CRITICAL)
    try:
        yield
    finally:
        logger.setLevel(level)


def binning_of(value: str) -> int:
    """MMCore's Binning property ("2", or "2x2" for some adapters) as an integer."""
    match = _BINNING.match(str(value))
    if match is None:
        raise ValueError(f"unreadable Binning {value!r}")
    return int(match.group(1))


class MicroManagerCameraDriver(CameraBase):
    """The camera of a Micro-Manager configuration, through pymmcore-plus."""

    device_errors = (RuntimeError, OSError, ValueError)

    def __init__(self, settings: MicroManagerCamera, sensor: SensorSettings) -> None:
        super().__init__(
            f"micromanager {settings.device or 'Core-Camera'}", settings.frame_timeout_s
        )
        self.settings = settings
        self.core: Any = None
        self.label = ""
        self._lock = threading.Lock()

    def _do_open(self) -> FrameFormat:
        settings = self.settings
        mm_path = str(settings.micromanager_path) if settings.micromanager_path else None
        with quiet_discovery():
            self.core = UniMMCore(mm_path)
        try:
            self.core.loadSystemConfiguration(str(settings.config_file))
        except (RuntimeError, OSError, ValueError, ImportError, AttributeError, TypeError) as exc:
            raise CameraError(
                self.name, "open", detail=f"{settings.config_file}: {' '.join(str(exc).split())}"
            ) from None
        core = self.core
        cameras = list(core.getLoadedDevicesOfType(DeviceType.Camera))
        label = settings.device or core.getCameraDevice()
        if label not in cameras:
            wanted = f"no camera {label!r}" if label else "no Core-Camera set"
            raise InputError(
                f"camera.device: {settings.config_file.name} has {wanted}; its cameras: "
                f"{', '.join(cameras) or 'none'}"
            )
        self.label = label
        self.name = f"micromanager {label}"
        core.setCameraDevice(label)
        binning = (
            binning_of(core.getProperty(label, "Binning"))
            if core.hasProperty(label, "Binning")
            else 1
        )
        if binning != settings.binning:
            raise InputError(
                f"camera.binning: {settings.binning}, but {settings.config_file.name} leaves "
                f"camera {label!r} binning {binning} (set camera.binning = {binning})"
            )
        if core.getNumberOfComponents() != 1:
            raise CameraError(self.name, "open", detail="a colour camera (expected monochrome)")
        bytes_per_pixel = core.getBytesPerPixel()
        if bytes_per_pixel not in (1, 2):
            raise CameraError(
                self.name, "open", detail=f"{8 * bytes_per_pixel}-bit pixels (expected 8 or 16)"
            )
        self._exposure_s = core.getExposure() / 1000.0
        if core.hasProperty(label, "Gain"):
            self._gain = float(core.getProperty(label, "Gain"))
        dtype = np.dtype(np.uint8 if bytes_per_pixel == 1 else np.uint16)
        shape = (int(core.getImageHeight()), int(core.getImageWidth()))
        return FrameFormat(shape, dtype, int(core.getImageBitDepth()))

    def _do_close(self) -> None:
        core, self.core = self.core, None
        if core is None:
            return
        try:
            if core.isSequenceRunning():
                core.stopSequenceAcquisition()
        finally:
            core.unloadAllDevices()

    def _do_set_exposure(self, exposure_s: float) -> float:
        self.core.setExposure(self.label, exposure_s * 1000.0)
        return float(self.core.getExposure(self.label)) / 1000.0

    def _do_set_gain(self, gain: float) -> float:
        if not self.core.hasProperty(self.label, "Gain"):
            raise InputError(f"gain: camera {self.label!r} has no Gain property")
        self.core.setProperty(self.label, "Gain", gain)
        return float(self.core.getProperty(self.label, "Gain"))

    def _do_grab(self, timeout_s: float) -> Grab | None:
        core = self.core
        with self._lock:
            core.clearCircularBuffer()
            core.startSequenceAcquisition(1, 0.0, True)
            deadline = time.monotonic() + timeout_s
            while core.getRemainingImageCount() < 1:
                if time.monotonic() >= deadline:
                    core.stopSequenceAcquisition()
                    return None
                time.sleep(POLL_S)
            image, tags = core.popNextImageAndMD()
            if core.isSequenceRunning():
                core.stopSequenceAcquisition()
        metadata = {str(key): str(value) for key, value in dict(tags).items()}
        return Grab(np.array(image, copy=True), None, metadata)

    @property
    def description(self) -> dict[str, Any]:
        core = self.core
        if core is None or not self.label:
            return {"config_file": str(self.settings.config_file)}
        return {
            "config_file": str(self.settings.config_file),
            "device": self.label,
            "library": str(core.getDeviceLibrary(self.label)),
            "device_name": str(core.getDeviceName(self.label)),
            "bit_depth": self.bit_depth,
            "binning": self.settings.binning,
            "roi_px": [int(v) for v in core.getROI(self.label)],
            "pixel_size_um": float(core.getPixelSizeUm()),
        }
