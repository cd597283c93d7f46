"""Settings for the camera, discriminated by `kind`, and the registry of camera backends.

Exposures are in seconds. OpenCV passes `CAP_PROP_EXPOSURE` to the driver in the driver's own
unit, which `exposure_unit` names: `seconds`, `v4l2_100us` (Linux V4L2's exposure_absolute, in
100 µs steps) or `log2_s` (DirectShow and Media Foundation: exposure = 2^value s). A Basler
camera takes microseconds and Micro-Manager milliseconds; their drivers convert.

Every camera block has `frame_timeout_s` and `discard_frames`; a block that bins has `binning`,
the sensor pixels per delivered pixel and axis (1 for a block without one), and the pitch of
the stored frames is `sensor.pixel_pitch_mm · binning` (`Profile.frame_pixel_pitch_mm`). A
block checks itself against the `[sensor]` block (`check_sensor`: a Basler pixel format that
does not hold the sensor's bit depth, a region of interest that does not give `sensor.shape`).

The registry (`CAMERA_BACKENDS`) is the one place that knows the camera kinds: each
`CameraBackend` declares its kind, its settings model, its driver (a `module:Class` path,
imported only when a camera is opened, so that a stage command never loads an SDK), the
optional extra that installs its SDK, and whether it renders at an emulated stage (the virtual
camera, which the simulated rig wires in). `register_camera` adds one (a new backend, or a
test's own; `CAMERA_BACKENDS.unregister` removes it); the profile's `[camera]` block accepts
every registered kind (config.registry), and an unknown kind is refused in one line listing
them. The registry lives here, below `rig`, because validating a profile needs the settings
models and `config` never imports `rig`.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from typing import TYPE_CHECKING, Annotated, Any, Literal

from pydantic import Field, field_validator, model_validator

from zcam.config.base import (
    Bool,
    Int,
    NonNegativeFloat,
    NonNegativeInt,
    PositiveInt,
    PositiveSeconds,
    ProfilePath,
    Settings,
    Text,
)
from zcam.config.errors import InputError
from zcam.config.optics import SensorSettings
from zcam.config.registry import Registry
from zcam.config.stage import reject_placeholder


class CameraBlock(Settings):
    """What every camera block offers beyond its fields (see the module docstring). Each
    block declares its own `kind` (a Literal), `frame_timeout_s` and `discard_frames`."""

    if TYPE_CHECKING:
        kind: str
        frame_timeout_s: float
        discard_frames: int

    def frame_binning(self) -> int:
        """Sensor pixels per delivered pixel, per axis: the block's `binning`, else 1."""
        return int(getattr(self, "binning", 1))

    def check_sensor(self, sensor: SensorSettings) -> None:
        """Raise ValueError (`camera.KEY: …`) when the block contradicts the sensor block."""


class OpenCVCamera(CameraBlock):
    """A camera opened with `cv2.VideoCapture`: an index, a device path, a URL or a file pattern.

    `backend` picks OpenCV's capture API (`any` lets OpenCV choose; `images` reads a file
    pattern such as `frame_%03d.png`). `raw` asks for unconverted frames
    (`CAP_PROP_CONVERT_RGB` off) so 10-16 bit sensors keep their depth; colour frames are
    converted to gray either way. `gain = None` keeps the device's gain. `frame_shape`
    (rows, columns) is requested from the device when given.
    """

    kind: Literal["opencv"] = "opencv"
    source: Int | Text = 0
    backend: Literal[
        "any", "v4l2", "dshow", "msmf", "avfoundation", "gstreamer", "ffmpeg", "images"
    ] = "any"
    frame_timeout_s: PositiveSeconds = 2.0
    discard_frames: Annotated[NonNegativeInt, Field(le=100)] = 2
    gain: NonNegativeFloat | None = None
    raw: Bool = True
    auto_exposure: Bool = False
    exposure_unit: Literal["seconds", "v4l2_100us", "log2_s"] = "v4l2_100us"
    frame_shape: tuple[PositiveInt, PositiveInt] | None = None

    @field_validator("source", mode="before")
    @classmethod
    def _source_kind(cls, source: Any) -> Any:
        if isinstance(source, bool) or not isinstance(source, int | str):
            raise ValueError(
                "expected a camera index (0), a device path (/dev/video0), a URL or a file "
                f"pattern (frame_%03d.png), got {json.dumps(source, default=str)}"
            )
        return source

    @field_validator("source")
    @classmethod
    def _source_given(cls, source: int | str) -> int | str:
        if isinstance(source, str) and (
            not source.strip() or source.strip().upper().startswith("FILL IN")
        ):
            raise ValueError(
                "fill in the camera: an index (0), a device path (/dev/video0), a URL or a file "
                "pattern (frame_%03d.png)"
            )
        return source


class SimCamera(CameraBlock):
    """The virtual camera: renders the simulated scene at the emulated stage's true position.

    A key that only the OpenCV camera has (`source`, `backend`, …, left in when a bench
    profile's `kind` is changed to "sim") is refused as one, not as a misspelling.
    """

    kind: Literal["sim"] = "sim"
    frame_timeout_s: PositiveSeconds = 2.0
    discard_frames: Annotated[NonNegativeInt, Field(le=100)] = 0
    gain: NonNegativeFloat = 1.0

    @model_validator(mode="before")
    @classmethod
    def _no_opencv_keys(cls, data: Any) -> Any:
        if isinstance(data, dict):
            opencv_only = set(OpenCVCamera.model_fields) - set(cls.model_fields)
            keys = [key for key in data if key in opencv_only]
            if keys:
                raise ValueError(
                    f"{', '.join(keys)}: {'keys' if len(keys) > 1 else 'a key'} of the OpenCV "
                    'camera (kind = "opencv"); the virtual camera (kind = "sim") has none: remove '
                    f'{"them" if len(keys) > 1 else "it"}, or set kind = "opencv"'
                )
        return data


MONO_FORMATS: dict[str, int] = {
    "Mono8": 8,
    "Mono10": 10,
    "Mono12": 12,
    "Mono14": 14,
    "Mono16": 16,
}
"""The unpacked monochrome pixel formats (GenICam names) and their bit depths."""


def mono_format(bit_depth: int) -> str:
    """The monochrome pixel format that holds `bit_depth` bits (`Mono12` for 12)."""
    return f"Mono{bit_depth}"


class BaslerCamera(CameraBlock):
    """A Basler camera through pylon (`pip install 'zcam[basler]'`, which installs pypylon with
    the pylon runtime).

    The device is the one attached whose serial number (`serial_number`) or user-defined name
    (`user_name`, the DeviceUserID) matches; with neither, the only one attached. The exposure
    is the plan's (s, converted to the device's µs); `gain_db` and `black_level` (DN) are set
    when given, else kept. `pixel_format` defaults to the monochrome format of
    `sensor.bit_depth` (Mono12 for 12 bits) and must hold that depth: 10-16 bit formats arrive
    as uint16, never reduced to 8 bits. `roi_px` is [offset_x, offset_y, width, height] in
    sensor pixels (None: the whole sensor) and `binning` sums or averages n × n pixels (as the
    device's BinningHorizontalMode says); the delivered frame is (height/n, width/n), which must
    be `sensor.shape`. `trigger = "software"` triggers each frame when it is asked for;
    `"free_run"` lets the camera run and keeps only frames exposed after the request (the
    newest-frame strategy). `emulator_images` (pylon's camera emulator only, `PYLON_CAMEMU=n`)
    makes the emulator deliver frames read from that image file or folder (its ImageFileMode).
    """

    kind: Literal["basler"] = "basler"
    serial_number: Text | None = None
    user_name: Text | None = None
    frame_timeout_s: PositiveSeconds = 2.0
    discard_frames: Annotated[NonNegativeInt, Field(le=100)] = 0
    pixel_format: Literal["Mono8", "Mono10", "Mono12", "Mono14", "Mono16"] | None = None
    gain_db: NonNegativeFloat | None = None
    black_level: NonNegativeFloat | None = None
    roi_px: tuple[NonNegativeInt, NonNegativeInt, PositiveInt, PositiveInt] | None = None
    binning: Annotated[PositiveInt, Field(le=4)] = 1
    trigger: Literal["software", "free_run"] = "software"
    emulator_images: ProfilePath | None = None

    @field_validator("serial_number", "user_name", mode="before")
    @classmethod
    def _filled_in(cls, value: Any) -> Any:
        return reject_placeholder(value)

    def format_for(self, sensor: SensorSettings) -> str:
        """The pixel format to request: the block's, or the one of the sensor's bit depth."""
        return self.pixel_format or mono_format(sensor.bit_depth)

    def check_sensor(self, sensor: SensorSettings) -> None:
        pixel_format = self.format_for(sensor)
        if MONO_FORMATS.get(pixel_format) != sensor.bit_depth:
            raise ValueError(
                f"camera.pixel_format: {pixel_format} holds {MONO_FORMATS[pixel_format]} bits but "
                f"sensor.bit_depth = {sensor.bit_depth}; expected "
                f"{mono_format(sensor.bit_depth)} (or leave pixel_format out)"
            )
        if self.roi_px is not None:
            _, _, width, height = self.roi_px
            delivered = (height // self.binning, width // self.binning)
            if width % self.binning or height % self.binning:
                raise ValueError(
                    f"camera.roi_px: width {width} and height {height} must be multiples of "
                    f"camera.binning = {self.binning}"
                )
            if delivered != tuple(sensor.shape):
                raise ValueError(
                    f"camera.roi_px: gives {delivered[0]}×{delivered[1]} frames (rows × columns, "
                    f"binned {self.binning}×) but sensor.shape = {list(sensor.shape)}"
                )


class MicroManagerCamera(CameraBlock):
    """A camera of a Micro-Manager configuration through pymmcore-plus
    (`pip install 'zcam[micromanager]'`).

    `config_file` is the Micro-Manager `.cfg` (a lab's own, or one with Python devices for
    pymmcore-plus's UniMMCore, `#py pyDevice,…` lines); `micromanager_path` the Micro-Manager
    folder with its device adapters (None: the one pymmcore-plus finds, `mmcore install`).
    `device` is the camera's device label (None: the configuration's Core-Camera). Exposure,
    ROI, binning and bit depth come from MMCore as the configuration leaves them; `binning`
    states the binning the profile expects, and the camera is refused at open when MMCore's
    differs. The camera's metadata (MMCore's per-image tags) goes into each frame's record.
    """

    kind: Literal["micromanager"] = "micromanager"
    config_file: ProfilePath
    micromanager_path: ProfilePath | None = None
    device: Text | None = None
    frame_timeout_s: PositiveSeconds = 2.0
    discard_frames: Annotated[NonNegativeInt, Field(le=100)] = 0
    binning: PositiveInt = 1

    @field_validator("config_file", "micromanager_path", "device", mode="before")
    @classmethod
    def _filled_in(cls, value: Any) -> Any:
        return reject_placeholder(value)


@dataclass(frozen=True)
class CameraBackend:
    """One camera backend: everything zcam needs to know about it.

    `driver` is `module:Class`, a class called as `Class(settings, sensor)` that satisfies
    `rig.devices.camera.Camera` (None: the simulated rig wires it in). `extra` is the optional
    dependency group that installs its SDK (`pip install 'zcam[EXTRA]'`) and `sdk` the module
    that group provides. `renders_at_stage`: the camera renders at an emulated stage's position
    and needs `stage.port = "sim"` or an emulator's pty.
    """

    kind: str
    settings: type[CameraBlock]
    driver: str | None
    extra: str | None = None
    sdk: str | None = None
    renders_at_stage: bool = False


CAMERA_BACKENDS: Registry[CameraBackend] = Registry("camera", CameraBlock)
"""Every registered camera backend, by kind."""


def register_camera(backend: CameraBackend) -> CameraBackend:
    """Add (or replace) a camera backend; profiles accept its kind from then on."""
    missing = [
        name
        for name in ("frame_timeout_s", "discard_frames")
        if name not in backend.settings.model_fields
    ]
    if missing:
        raise InputError(
            f"camera backend {backend.kind!r}: its settings model lacks {', '.join(missing)}"
        )
    return CAMERA_BACKENDS.register(backend)


def camera_backend(kind: str) -> CameraBackend:
    """The backend of a camera kind; InputError listing the registered kinds when unknown."""
    return CAMERA_BACKENDS[kind]


for _backend in (
    CameraBackend("opencv", OpenCVCamera, "zcam.rig.devices.opencv_camera:OpenCVCameraDriver"),
    CameraBackend("sim", SimCamera, None, renders_at_stage=True),
    CameraBackend(
        "basler",
        BaslerCamera,
        "zcam.rig.devices.basler_camera:BaslerCameraDriver",
        extra="basler",
        sdk="pypylon",
    ),
    CameraBackend(
        "micromanager",
        MicroManagerCamera,
        "zcam.rig.devices.micromanager_camera:MicroManagerCameraDriver",
        extra="micromanager",
        sdk="pymmcore_plus",
    ),
):
    register_camera(_backend)
