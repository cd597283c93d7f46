"""Settings for the camera, discriminated by `kind` (`opencv` or `sim`).

Exposures are in seconds. OpenCV passes `CAP_PROP_EXPOSURE` to the driver in the driver's own
unit, which `exposure_unit` names: `seconds`, `v4l2_100us` (Linux V4L2's exposure_absolute, in
100 µs steps) or `log2_s` (DirectShow and Media Foundation: exposure = 2^value s).
"""

from __future__ import annotations

import json
from typing import Annotated, Any, Literal

from pydantic import Field, field_validator, model_validator

from zcam.config.base import (
    Bool,
    Int,
    NonNegativeFloat,
    NonNegativeInt,
    PositiveInt,
    PositiveSeconds,
    Settings,
    Text,
)


class OpenCVCamera(Settings):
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


class SimCamera(Settings):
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


CameraSettings = Annotated[OpenCVCamera | SimCamera, Field(discriminator="kind")]
