"""The camera contract: what every `rig.devices.camera.Camera` must do, whatever its SDK.

The subject is a `CameraSubject`: `make()` builds a new, unopened camera (each check opens its
own and closes it, however it ends), `exposure_s` is an exposure the device accepts, and for
the second tier `inject(fault)` builds a camera and says how to give its next frame a `Fault`
(None: the harness cannot). Nothing in the first tier needs light, a scene or fault injection,
so it runs on a real camera on the bench as well as on an emulator.

Tier BASIC (`BASIC_CHECKS`):
- format: once open, the shape is two positive integers and the dtype an unsigned integer that
  holds the camera's bit depth (`bit_depth`, where it reports one; else the dtype's);
- raw frames: `capture(raw=True)` is one frame of exactly that shape and dtype, no pixel above
  2^bit_depth − 1;
- means: `capture(n)` is the float32 mean of n frames, finite and within [0, 2^bit_depth − 1];
- frame counter: advances by 1 per raw capture, by n per `capture(n)` and by k per `discard(k)`;
- exposure: `set_exposure` returns the device's read-back, which `exposure()` then reports;
- arguments: a zero, negative or NaN exposure, a negative gain, `n_average` 0, `raw` with more
  than one frame and a negative discard are refused (`InputError`), the exposure unchanged;
- closed: after `close` (twice is fine) a capture is a `CameraError`, and the camera opens again
  and delivers frames;
- reports: a camera that reports its device's values (`Reporting`) gives JSON-ready metadata.

Tier FAULTS (`FAULT_CHECKS`), one check per `Fault`, each after one good frame: a frame that
never comes is a `CameraTimeout` (and the capture returns); a frame the device delivered before
is a `StaleFrame`; a frame of another shape, or with pixels beyond the bit depth, is an
`InvalidFrame`; a frame the device reports as failed is a `CameraError` the engine retries
(`InvalidFrame`) or a timeout. After each, once the fault is cleared, the next capture delivers a
good frame.
"""

from __future__ import annotations

import enum
import json
import math
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from zcam.config.errors import InputError
from zcam.rig.devices.camera import Camera, Reporting
from zcam.rig.devices.contract import Check, ContractFailure, NotApplicable, Tier, require
from zcam.rig.errors import CameraError, CameraTimeout, InvalidFrame, StaleFrame

if TYPE_CHECKING:
    from zcam.config.profile import Profile

RETURN_WITHIN_TIMEOUTS = 20
"""A capture that times out must return within this many frame timeouts (or 60 s)."""


class Fault(enum.Enum):
    DROPPED = "dropped"
    STALE = "stale"
    RESHAPED = "reshaped"
    OVERFLOW = "overflow"
    FAILED = "failed"


Injection = tuple[Camera, Callable[[], Callable[[], None] | None]]
"""A camera, not open, and a function that gives its next frame the fault; that function may
return another that clears the fault afterwards."""


@dataclass(frozen=True)
class CameraSubject:
    """A camera backend under test (see the module docstring)."""

    make: Callable[[], Camera]
    exposure_s: float
    inject: Callable[[Fault], Injection | None] | None = None
    frame_timeout_s: float = 2.0


def bit_depth_of(camera: Camera) -> int:
    """The camera's bit depth: what it reports, else its dtype's."""
    reported = getattr(camera, "bit_depth", None)
    return int(reported) if reported else 8 * np.dtype(camera.dtype).itemsize


@contextmanager
def opened(camera: Camera) -> Iterator[Camera]:
    camera.open()
    try:
        yield camera
    finally:
        camera.close()


def check_format(subject: CameraSubject) -> None:
    """An open camera states a shape and an unsigned dtype that holds its bit depth."""
    with opened(subject.make()) as camera:
        rows, columns = camera.shape
        dtype = np.dtype(camera.dtype)
        rule = "an open camera states its frame format"
        require(rows > 0 and columns > 0, rule, f"shape {camera.shape}")
        require(dtype.kind == "u", rule, f"dtype {dtype} is not an unsigned integer")
        bits = bit_depth_of(camera)
        require(1 <= bits <= 8 * dtype.itemsize, rule, f"{bits}-bit frames in {dtype}")


def check_raw_frames(subject: CameraSubject) -> None:
    """A raw capture is one frame of the camera's shape and dtype, within its bit depth."""
    with opened(subject.make()) as camera:
        for _ in range(2):
            frame = camera.capture(raw=True)
            rule = "a raw capture is one frame in the camera's shape and dtype"
            require(isinstance(frame, np.ndarray), rule, f"got {type(frame).__name__}")
            require(frame.shape == tuple(camera.shape), rule, f"{frame.shape} vs {camera.shape}")
            require(frame.dtype == camera.dtype, rule, f"{frame.dtype} vs {camera.dtype}")
            full_scale = 2 ** bit_depth_of(camera) - 1
            peak = int(frame.max())
            require(peak <= full_scale, "no pixel beyond the bit depth", f"{peak} > {full_scale}")


def check_means(subject: CameraSubject) -> None:
    """Capture(n) is the finite float32 mean of n frames."""
    with opened(subject.make()) as camera:
        mean = camera.capture(3)
        rule = "capture(n) is the float32 mean of n frames"
        require(mean.dtype == np.float32, rule, f"dtype {mean.dtype}")
        require(mean.shape == tuple(camera.shape), rule, f"shape {mean.shape}")
        require(bool(np.isfinite(mean).all()), rule, "non-finite pixels")
        full_scale = 2 ** bit_depth_of(camera) - 1
        low, high = float(mean.min()), float(mean.max())
        require(
            0 <= low and high <= full_scale, rule, f"values {low}..{high} outside [0, {full_scale}]"
        )


def check_frame_counter(subject: CameraSubject) -> None:
    """The frame counter advances by every frame captured or discarded."""
    with opened(subject.make()) as camera:
        rule = "the frame counter advances by every frame delivered"
        for action, expected in (
            (lambda: camera.capture(raw=True), 1),
            (lambda: camera.capture(2), 2),
            (lambda: camera.discard(3), 3),
            (lambda: camera.discard(0), 0),
        ):
            before = camera.frame_counter
            action()
            advanced = camera.frame_counter - before
            require(advanced == expected, rule, f"advanced by {advanced}, expected {expected}")


def check_exposure(subject: CameraSubject) -> None:
    """Set_exposure returns the read-back, which exposure() reports."""
    with opened(subject.make()) as camera:
        readback = camera.set_exposure(subject.exposure_s)
        rule = "set_exposure returns the read-back, which exposure() reports"
        require(math.isfinite(readback) and readback > 0, rule, f"read back {readback}")
        require(camera.exposure() == readback, rule, f"{camera.exposure()} vs {readback}")
        camera.capture(raw=True)


def check_arguments(subject: CameraSubject) -> None:
    """Bad arguments are refused as InputError, the exposure unchanged."""
    with opened(subject.make()) as camera:
        exposure_s = camera.set_exposure(subject.exposure_s)
        refused: list[tuple[str, Callable[[], object]]] = [
            ("exposure 0", lambda: camera.set_exposure(0.0)),
            ("exposure -1 s", lambda: camera.set_exposure(-1.0)),
            ("exposure NaN", lambda: camera.set_exposure(math.nan)),
            ("gain -1", lambda: camera.set_gain(-1.0)),
            ("n_average 0", lambda: camera.capture(0)),
            ("raw with 2 frames", lambda: camera.capture(2, raw=True)),
            ("discard -1", lambda: camera.discard(-1)),
        ]
        for what, call in refused:
            try:
                call()
            except InputError:
                continue
            except Exception as error:
                raise ContractFailure(
                    f"bad arguments are InputError: {what} raised {error.__class__.__name__}"
                ) from error
            raise ContractFailure(f"bad arguments are InputError: {what} was accepted")
        require(
            camera.exposure() == exposure_s,
            "a refused exposure leaves the exposure",
            f"{camera.exposure()} vs {exposure_s}",
        )


def check_closed(subject: CameraSubject) -> None:
    """A closed camera refuses captures (CameraError) and opens again."""
    camera = subject.make()
    with opened(camera):
        camera.capture(raw=True)
    camera.close()
    try:
        camera.capture(raw=True)
    except CameraError:
        pass
    except Exception as error:
        raise ContractFailure(
            f"a closed camera's capture is a CameraError: raised {error.__class__.__name__}"
        ) from error
    else:
        raise ContractFailure("a closed camera's capture is a CameraError: it delivered a frame")
    with opened(camera):
        frame = camera.capture(raw=True)
        require(frame.shape == tuple(camera.shape), "a closed camera opens again", f"{frame.shape}")


def check_reports(subject: CameraSubject) -> None:
    """A camera that reports its device's values gives JSON-ready ones."""
    camera = subject.make()
    if not isinstance(camera, Reporting):
        raise NotApplicable("the camera does not report its device's values")
    with opened(camera):
        camera.capture(raw=True)
        frames, description = camera.frame_metadata, camera.description
    rule = "a reporting camera's values are JSON-ready"
    require(isinstance(frames, list), rule, f"frame_metadata is {type(frames).__name__}")
    try:
        json.dumps({"frames": frames, "description": description})
    except (TypeError, ValueError) as error:
        raise ContractFailure(f"{rule}: {error}") from error


EXPECTED: dict[Fault, tuple[type[CameraError], ...]] = {
    Fault.DROPPED: (CameraTimeout,),
    Fault.STALE: (StaleFrame,),
    Fault.RESHAPED: (InvalidFrame,),
    Fault.OVERFLOW: (InvalidFrame,),
    Fault.FAILED: (InvalidFrame, CameraTimeout),
}


def _capture_returning(camera: Camera, subject: CameraSubject) -> BaseException | None:
    """Capture on a thread of its own; the exception it raised (None: a frame). A capture that
    does not return within `RETURN_WITHIN_TIMEOUTS` frame timeouts breaks the timeout rule."""
    outcome: list[BaseException | None] = []

    def capture() -> None:
        try:
            camera.capture(raw=True)
        except BaseException as error:
            outcome.append(error)
        else:
            outcome.append(None)

    worker = threading.Thread(target=capture, daemon=True)
    worker.start()
    worker.join(max(60.0, RETURN_WITHIN_TIMEOUTS * subject.frame_timeout_s))
    require(bool(outcome), "a capture returns within its frame timeout", "it is still waiting")
    return outcome[0]


def fault_check(fault: Fault) -> Callable[[CameraSubject], None]:
    """The check of one fault (see the module docstring)."""

    def run(subject: CameraSubject) -> None:
        made = subject.inject(fault) if subject.inject is not None else None
        if made is None:
            raise NotApplicable(f"the harness cannot inject {fault.value} frames")
        camera, inject = made
        with opened(camera):
            camera.capture(raw=True)
            clear = inject()
            error = _capture_returning(camera, subject)
            expected = EXPECTED[fault]
            names = " or ".join(kind.__name__ for kind in expected)
            rule = f"a {fault.value} frame raises {names}"
            require(error is not None, rule, "a frame was delivered")
            require(isinstance(error, expected), rule, f"raised {type(error).__name__}: {error}")
            if clear is not None:
                clear()
            frame = camera.capture(raw=True)
            require(
                frame.shape == tuple(camera.shape),
                f"the camera recovers after a {fault.value} frame",
                f"{frame.shape}",
            )

    names = " or ".join(kind.__name__ for kind in EXPECTED[fault])
    run.__doc__ = f"A {fault.value} frame raises {names}, and the next capture recovers."
    return run


def _check(name: str, tier: Tier, run: Callable[[CameraSubject], None]) -> Check[CameraSubject]:
    return Check(name, tier, (run.__doc__ or name).strip().rstrip("."), run)


BASIC_CHECKS: list[Check[CameraSubject]] = [
    _check("format", Tier.BASIC, check_format),
    _check("raw_frames", Tier.BASIC, check_raw_frames),
    _check("means", Tier.BASIC, check_means),
    _check("frame_counter", Tier.BASIC, check_frame_counter),
    _check("exposure", Tier.BASIC, check_exposure),
    _check("arguments", Tier.BASIC, check_arguments),
    _check("closed", Tier.BASIC, check_closed),
    _check("reports", Tier.BASIC, check_reports),
]
FAULT_CHECKS: list[Check[CameraSubject]] = [
    _check(f"{fault.value}_frame", Tier.FAULTS, fault_check(fault)) for fault in Fault
]
CHECKS: list[Check[CameraSubject]] = BASIC_CHECKS + FAULT_CHECKS
"""The whole camera contract, first tier first."""


def profile_subject(profile: Profile) -> CameraSubject:
    """The camera of a profile as the contract's first-tier subject, opened afresh for every
    check; a camera that renders at an emulated stage (the virtual camera) renders at the
    middle of the soft limits."""
    from zcam.config.camera import camera_backend
    from zcam.rig.devices.factory import open_camera

    def make() -> Camera:
        if camera_backend(profile.camera.kind).renders_at_stage:
            from zcam.rig.devices.simulated import camera_at_reading

            middle_mm = sum(profile.stage.soft_limits_mm) / 2
            camera, _ = camera_at_reading(profile, lambda: middle_mm)
            return camera
        return open_camera(profile)

    return CameraSubject(
        make, profile.plan.exposure_s, frame_timeout_s=profile.camera.frame_timeout_s
    )
