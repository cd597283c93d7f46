"""Basler cameras through pylon (pypylon, the `basler` extra): a `CameraBase` over pylon's
`InstantCamera`, as `config.camera.BaslerCamera` describes.

Open: the device is found among those pylon enumerates by serial number or user-defined name
(DeviceUserID), or is the only one attached; otherwise the camera is refused in one line listing
what is attached. The device is then configured before any frame: binning, the region of
interest (GenICam's Width/Height/OffsetX/OffsetY are in binned pixels, so the profile's
`roi_px`, in sensor pixels, is divided by the binning), the pixel format, gain, black level
(automatic exposure and gain switched off), the trigger, and for pylon's camera emulator its
image files. A pixel format the device does not offer is refused (`InputError`) naming the
formats it offers, before the stage moves (the factory opens the camera, and checks its frames
against `[sensor]`, before homing). A
Mono8 frame is uint8; Mono10 to Mono16 are uint16 holding the format's bits, never reduced.

Exposure is in seconds, set as ExposureTime (µs; ExposureTimeAbs on older GigE models) and
read back; gain in dB (Gain, or GainAbs); a value outside the device's range is refused naming
it.

Frames, and why none is stale:
- `trigger = "software"`: each frame is triggered when it is asked for. Anything already in the
  output queue is dropped first, and after a grab that timed out the stream is restarted, so a
  late frame of an earlier trigger can never be taken for the next one.
- `trigger = "free_run"`: the camera runs with pylon's LatestImageOnly strategy. A capture drops
  whatever is queued, then the next `FREE_RUN_DROPPED` frames: the first may have been exposed
  before the request, the second may have begun its exposure before it (overlapped readout),
  so the third began after the request. It costs up to three frame periods per capture.
A grab that does not complete within `frame_timeout_s` is a `CameraTimeout` and a failed buffer
(pylon's GrabSucceeded false) an `InvalidFrame`, both of which the engine retries; other pylon
errors are `CameraError`s. The frame number the base class checks for staleness is the stream's
block ID (counted on across stream restarts). Each frame's metadata holds the device's
timestamp (ticks), block ID, skipped images and, where the device has DeviceTemperature, its
temperature (°C).

pylon's camera emulator (`PYLON_CAMEMU=n` before the first use of pylon) enumerates n "Basler
Emulation" devices (serial numbers 0815-0000, 0815-0001, …). With `emulator_images`, its test
image is switched off and it delivers the file (or, in turn and over again, the files of a
folder, in name order) named. It reads a 16-bit file as full scale and shifts it to the
format's depth (Mono12 = file >> 4), an 8-bit file the other way (Mono12 = file << 4); a file
smaller than the region of interest gives a frame of the file's size (which the base class
refuses). It reads its files when grabbing starts and keeps them while it grabs (ImageFilename
is then read-only), so with a file the driver restarts grabbing for every frame: each frame
shows the file as it is when the frame is asked for (the simulator renders it there at the
stage's read-back). `write_emulator_image` writes a frame so that the emulator delivers exactly
its values. The emulator accepts binning without binning (its frames are cropped to Width ×
Height, not summed) and gives every frame the timestamp 0; the driver does not rely on either.
"""

from __future__ import annotations

import logging
import os
import tempfile
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import tifffile
from pypylon import genicam, pylon

from zcam.config.camera import MONO_FORMATS, BaslerCamera
from zcam.config.errors import InputError
from zcam.config.optics import SensorSettings
from zcam.rig.devices.camera import CameraBase, FrameFormat, Grab
from zcam.rig.errors import CameraError, InvalidFrame

log = logging.getLogger(__name__)

EMULATOR_CLASS = "BaslerCamEmu"
"""pylon's device class of its camera emulator."""
FREE_RUN_DROPPED = 2
"""Frames dropped after a free-run request (see the module docstring)."""
_US_PER_S = 1e6
_BLOCK_IDS_PER_STREAM = 2**48
"""Block IDs of one stream fit below this; a restarted stream counts on above the last."""


def write_emulator_image(path: Path, frame: np.ndarray, bit_depth: int) -> None:
    """Write `frame` (bit_depth-bit values) so that pylon's emulator, at the monochrome format of
    `bit_depth`, delivers exactly those values: a 16-bit TIFF of the values shifted to full scale
    (an 8-bit TIFF for 8 bits), replaced atomically, since the emulator reads it at every frame.
    """
    values = np.asarray(frame)
    if values.ndim != 2 or values.dtype.kind != "u":
        raise InputError(f"frame: expected 2D unsigned pixels, got {values.shape} {values.dtype}")
    if values.size and int(values.max()) >= 2**bit_depth:
        raise InputError(f"frame: values up to {int(values.max())} exceed {bit_depth} bits")
    if bit_depth == 8:
        pixels = values.astype(np.uint8)
    else:
        pixels = values.astype(np.uint16) << np.uint16(16 - bit_depth)
    path = Path(path)
    handle, staging = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tif")
    os.close(handle)
    try:
        tifffile.imwrite(staging, pixels)
        os.replace(staging, path)
    except BaseException:
        Path(staging).unlink(missing_ok=True)
        raise


def attached_cameras() -> list[pylon.DeviceInfo]:
    """The devices pylon enumerates now (cameras, and emulated ones with `PYLON_CAMEMU`)."""
    return list(pylon.TlFactory.GetInstance().EnumerateDevices())


def describe_device(info: pylon.DeviceInfo) -> str:
    """`SERIAL (MODEL, "USER NAME")`, as a refusal lists the attached cameras."""
    name = info.GetUserDefinedName()
    return f"{info.GetSerialNumber()} ({info.GetModelName()}" + (f', "{name}")' if name else ")")


def select_device(settings: BaslerCamera, devices: Sequence[pylon.DeviceInfo]) -> pylon.DeviceInfo:
    """The one device the settings name; `CameraError` listing the attached ones otherwise."""
    attached = "; ".join(describe_device(d) for d in devices) or "none"
    if settings.serial_number is not None:
        wanted = f"serial number {settings.serial_number}"
        matches = [d for d in devices if d.GetSerialNumber() == settings.serial_number]
    elif settings.user_name is not None:
        wanted = f'user name "{settings.user_name}"'
        matches = [d for d in devices if d.GetUserDefinedName() == settings.user_name]
    else:
        wanted = "the only camera attached"
        matches = list(devices)
    if len(matches) == 1:
        return matches[0]
    if not devices:
        detail = (
            "no Basler camera attached (check its cable, power and link; close pylon Viewer or "
            "any other program that holds it)"
        )
    elif not matches:
        detail = f"no camera with {wanted}; attached: {attached}"
    else:
        chosen = settings.serial_number is not None or settings.user_name is not None
        how = wanted if chosen else "camera.serial_number or camera.user_name"
        detail = f"{len(matches)} cameras match ({how} picks one); attached: {attached}"
    raise CameraError("basler", "open", detail=detail)


class BaslerCameraDriver(CameraBase):
    """A Basler camera (or pylon's emulator) through pypylon."""

    device_errors = (genicam.GenericException, RuntimeError)

    def __init__(self, settings: BaslerCamera, sensor: SensorSettings) -> None:
        chosen = settings.serial_number or settings.user_name or "the only one attached"
        super().__init__(f"basler {chosen}", settings.frame_timeout_s)
        self.settings = settings
        self.pixel_format = settings.format_for(sensor)
        self._camera: Any = None
        self._info: Any = None
        self._stream = 0
        self._restart = False
        self._reload_file = False
        self._temperature: Any = None

    # -- open and configure --------------------------------------------------------------

    def _do_open(self) -> FrameFormat:
        self._info = select_device(self.settings, attached_cameras())
        self.name = f"basler {self._info.GetModelName()} {self._info.GetSerialNumber()}"
        camera = pylon.InstantCamera(pylon.TlFactory.GetInstance().CreateDevice(self._info))
        self._camera = camera
        camera.Open()
        self._configure(camera)
        self._temperature = self._node("DeviceTemperature")
        self._exposure_s = self._exposure_node().Value / _US_PER_S
        gain = self._node("Gain", "GainAbs")
        self._gain = float(gain.Value) if gain is not None else float("nan")
        self._start()
        rows, columns = int(camera.Height.Value), int(camera.Width.Value)
        bit_depth = MONO_FORMATS[self.pixel_format]
        dtype = np.dtype(np.uint8 if bit_depth == 8 else np.uint16)
        return FrameFormat((rows, columns), dtype, bit_depth)

    def _configure(self, camera: Any) -> None:
        settings = self.settings
        if camera.IsGrabbing():
            camera.StopGrabbing()
        self._set_enum("PixelFormat", self.pixel_format, "camera.pixel_format")
        for name in ("BinningHorizontal", "BinningVertical"):
            if settings.binning != 1 or self._node(name) is not None:
                self._set_int(name, settings.binning, "camera.binning")
        self._set_roi(camera)
        for auto in ("ExposureAuto", "GainAuto"):
            if self._node(auto) is not None:
                self._set_enum(auto, "Off", f"camera ({auto})")
        if settings.gain_db is not None:
            self._set_float(("Gain", "GainAbs"), settings.gain_db, "camera.gain_db")
        if settings.black_level is not None:
            self._set_float(
                ("BlackLevel", "BlackLevelAbs"), settings.black_level, "camera.black_level"
            )
        if self._node("AcquisitionMode") is not None:
            self._set_enum("AcquisitionMode", "Continuous", "camera (AcquisitionMode)")
        self._set_enum("TriggerSelector", "FrameStart", "camera.trigger")
        if settings.trigger == "software":
            self._set_enum("TriggerMode", "On", "camera.trigger")
            self._set_enum("TriggerSource", "Software", "camera.trigger")
        else:
            self._set_enum("TriggerMode", "Off", "camera.trigger")
        if settings.emulator_images is not None:
            self._use_image_files(settings.emulator_images)

    def _set_roi(self, camera: Any) -> None:
        """Width/Height/OffsetX/OffsetY in binned pixels; the whole sensor without `roi_px`."""
        binning = self.settings.binning
        camera.OffsetX.Value = 0
        camera.OffsetY.Value = 0
        if self.settings.roi_px is None:
            camera.Width.Value = camera.Width.Max
            camera.Height.Value = camera.Height.Max
            return
        offset_x, offset_y, width, height = (v // binning for v in self.settings.roi_px)
        if (
            offset_x * binning != self.settings.roi_px[0]
            or offset_y * binning != self.settings.roi_px[1]
        ):
            raise InputError(
                f"camera.roi_px: offsets {self.settings.roi_px[:2]} must be multiples of "
                f"camera.binning = {binning}"
            )
        self._set_int("Width", width, "camera.roi_px (width)")
        self._set_int("Height", height, "camera.roi_px (height)")
        self._set_int("OffsetX", offset_x, "camera.roi_px (offset_x)")
        self._set_int("OffsetY", offset_y, "camera.roi_px (offset_y)")

    def _use_image_files(self, path: Path) -> None:
        if self._info.GetDeviceClass() != EMULATOR_CLASS:
            raise InputError(
                f"camera.emulator_images: only pylon's camera emulator reads image files; "
                f"{self.name} is a {self._info.GetDeviceClass()} device"
            )
        if self._node("TestImageSelector") is not None:
            self._set_enum("TestImageSelector", "Off", "camera.emulator_images")
        self._set_enum("ImageFileMode", "On", "camera.emulator_images")
        self._camera.ImageFilename.Value = str(path)
        self._reload_file = not path.is_dir()

    # -- parameters ----------------------------------------------------------------------

    def _node(self, *names: str) -> Any:
        """The first of the named parameters the device has (readable), or None."""
        for name in names:
            node = self._camera.GetNodeMap().GetNode(name)
            if node is not None and genicam.IsReadable(node):
                return getattr(self._camera, name)
        return None

    def _require(self, names: tuple[str, ...], key: str) -> Any:
        node = self._node(*names)
        if node is None or not node.IsWritable():
            raise InputError(f"{key}: {self.name} has no writable {' or '.join(names)}")
        return node

    def _set_enum(self, name: str, value: str, key: str) -> None:
        node = self._require((name,), key)
        offered = [s for s in node.Symbolics if genicam.IsAvailable(node.GetEntryByName(s))]
        if value not in offered:
            listed = (
                [s for s in offered if s.startswith("Mono")] if name == "PixelFormat" else offered
            )
            raise InputError(
                f"{key}: {self.name} does not offer {name} {value}; it offers {', '.join(listed)}"
            )
        node.Value = value

    def _set_int(self, name: str, value: int, key: str) -> None:
        node = self._require((name,), key)
        low, high, step = int(node.Min), int(node.Max), int(node.Inc)
        if not (low <= value <= high and (value - low) % step == 0):
            raise InputError(
                f"{key}: {name} {value} is not allowed by {self.name}; expected {low}..{high} "
                f"in steps of {step}"
            )
        node.Value = value

    def _set_float(self, names: tuple[str, ...], value: float, key: str) -> float:
        node = self._require(names, key)
        low, high = float(node.Min), float(node.Max)
        if not low <= value <= high:
            raise InputError(
                f"{key}: {value:g} is outside {self.name}'s range {low:g}..{high:g} "
                f"({node.Node.GetName()}, {node.Unit or 'device units'})"
            )
        node.Value = value
        return float(node.Value)

    def _exposure_node(self) -> Any:
        return self._require(("ExposureTime", "ExposureTimeAbs"), "plan.exposure_s")

    def _do_set_exposure(self, exposure_s: float) -> float:
        node = self._exposure_node()
        low_s, high_s = float(node.Min) / _US_PER_S, float(node.Max) / _US_PER_S
        if not low_s <= exposure_s <= high_s:
            raise InputError(
                f"plan.exposure_s: {exposure_s:g} s is outside {self.name}'s range "
                f"{low_s:g}..{high_s:g} s"
            )
        node.Value = exposure_s * _US_PER_S
        return float(node.Value) / _US_PER_S

    def _do_set_gain(self, gain: float) -> float:
        return self._set_float(("Gain", "GainAbs"), gain, "gain (dB)")

    # -- frames --------------------------------------------------------------------------

    def _start(self) -> None:
        self._stream += 1
        self._restart = False
        self._camera.StartGrabbing(pylon.GrabStrategy_LatestImageOnly)

    def _drain(self) -> None:
        """Drop every result already queued (taken before this request)."""
        while True:
            result = self._camera.RetrieveResult(0, pylon.TimeoutHandling_Return)
            if not result.IsValid():
                return
            result.Release()

    def _retrieve(self, timeout_s: float) -> Grab | None:
        result = self._camera.RetrieveResult(
            max(1, round(timeout_s * 1000)), pylon.TimeoutHandling_Return
        )
        if not result.IsValid():
            self._restart = True
            return None
        try:
            if not result.GrabSucceeded():
                raise InvalidFrame(
                    self.name,
                    "capture",
                    detail=f"grab failed: {result.GetErrorDescription()} "
                    f"(error 0x{result.GetErrorCode():x})",
                )
            return self._grab_of(result)
        finally:
            result.Release()

    def _grab_of(self, result: Any) -> Grab:
        block_id = int(result.GetBlockID())
        metadata: dict[str, Any] = {
            "device_timestamp_ticks": int(result.GetTimeStamp()),
            "block_id": block_id,
            "skipped_images": int(result.GetNumberOfSkippedImages()),
        }
        if self._temperature is not None:
            metadata["temperature_c"] = float(self._temperature.Value)
        frame_id = (
            None
            if block_id >= _BLOCK_IDS_PER_STREAM
            else self._stream * _BLOCK_IDS_PER_STREAM + block_id
        )
        return Grab(result.GetArray(), frame_id, metadata)  # GetArray copies the buffer

    def _do_grab(self, timeout_s: float) -> Grab | None:
        if self._restart or self._reload_file:
            self._camera.StopGrabbing()
            self._start()
        self._drain()
        if self.settings.trigger == "software":
            if not self._camera.WaitForFrameTriggerReady(
                max(1, round(timeout_s * 1000)), pylon.TimeoutHandling_Return
            ):
                self._restart = True
                return None
            self._camera.ExecuteSoftwareTrigger()
            return self._retrieve(timeout_s)
        for _ in range(FREE_RUN_DROPPED):
            if self._retrieve(timeout_s) is None:
                return None
        return self._retrieve(timeout_s)

    def _do_close(self) -> None:
        camera, self._camera = self._camera, None
        if camera is None:
            return
        steps: list[tuple[str, Callable[[], object]]] = [
            ("stop grabbing", camera.StopGrabbing),
            ("close", camera.Close),
            ("release", camera.DestroyDevice),
        ]
        failed: list[str] = []
        for what, step in steps:
            try:
                step()
            except Exception as exc:
                failed.append(f"{what}: {exc.__class__.__name__}: {' '.join(str(exc).split())}")
        if failed:
            raise CameraError(self.name, "close", detail="; ".join(failed))

    @property
    def device(self) -> Any:
        """The pylon `InstantCamera` while open (for a harness that injects faults through the
        emulator's own parameters); None when closed."""
        return self._camera

    @property
    def description(self) -> dict[str, Any]:
        info = self._info
        described: dict[str, Any] = {
            "pixel_format": self.pixel_format,
            "bit_depth": MONO_FORMATS[self.pixel_format],
            "roi_px": list(self.settings.roi_px) if self.settings.roi_px else None,
            "binning": self.settings.binning,
            "trigger": self.settings.trigger,
        }
        if info is not None:
            described = {
                "model": info.GetModelName(),
                "serial_number": info.GetSerialNumber(),
                "device_class": info.GetDeviceClass(),
                **described,
            }
        return described
