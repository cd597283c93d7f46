"""The camera contract (zcam.rig.devices.contract.camera), both tiers, for every camera backend:
the OpenCV image sequence, the virtual camera, the Basler camera on pylon's emulator at Mono8
and at Mono12, the Micro-Manager camera on a pymmcore-plus Python camera, and a loopback
camera that this module registers as a third backend of its own (it edits no other file).

Each subject builds its camera from real parts: image files on disk, the renderer, pylon's
emulator (`PYLON_CAMEMU`), UniMMCore loading a `.cfg`. Faults are injected where the subject
can produce them for real: a missing or resized file, the simulator's camera faults, the
emulator's forced failed buffer and frame rate, a Python camera that hangs, changes shape or
fails. A fault a subject cannot produce is skipped with the reason. The Basler and Micro-Manager
subjects need their extras (`pip install '.[basler,micromanager]'`, as .ci/run installs) and are
skipped, saying so, where they are absent.
"""

from __future__ import annotations

import itertools
import os
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, Literal

import cv2
import numpy as np
import pytest

from zcam.config.base import PositiveSeconds
from zcam.config.camera import (
    BaslerCamera,
    CameraBackend,
    CameraBlock,
    MicroManagerCamera,
    OpenCVCamera,
    register_camera,
)
from zcam.config.optics import SensorSettings
from zcam.config.profile import Profile, load_profile, validate_profile
from zcam.rig.devices.camera import CameraBase, FrameFormat, Grab
from zcam.rig.devices.contract import NotApplicable, Tier, run_checks
from zcam.rig.devices.contract.camera import CHECKS, CameraSubject, Fault, Injection
from zcam.rig.devices.factory import open_camera
from zcam.rig.errors import InvalidFrame

os.environ.setdefault("PYLON_CAMEMU", "2")

# A Python camera that fails stops UniMMCore's sequence thread with its exception (the failed
# frame check wants exactly that); pytest would report it as an unhandled thread exception.
# pypylon's SWIG types warn as they are imported.
pytestmark = [
    pytest.mark.filterwarnings("ignore::pytest.PytestUnhandledThreadExceptionWarning"),
    pytest.mark.filterwarnings("ignore:builtin type .* has no __module__:DeprecationWarning"),
]

SHAPE = (48, 64)
TIMEOUT_S = 0.5


# -- the OpenCV image sequence ---------------------------------------------------------------


def _sequence(folder: Path, n_frames: int = 40) -> str:
    folder.mkdir(parents=True, exist_ok=True)
    rows, columns = np.indices(SHAPE)
    for k in range(n_frames):
        frame = (rows * 300 + columns * 7 + 1000 * k).astype(np.uint16)
        assert cv2.imwrite(str(folder / f"f_{k:03d}.png"), frame)
    return str(folder / "f_%03d.png")


def opencv_subject(tmp_path: Path) -> CameraSubject:
    counter = itertools.count()

    def camera(pattern: str) -> CameraBase:
        settings = OpenCVCamera(source=pattern, backend="images", frame_timeout_s=TIMEOUT_S)
        return open_camera(settings)  # type: ignore[return-value]

    def make() -> CameraBase:
        return camera(_sequence(tmp_path / f"seq{next(counter)}"))

    def inject(fault: Fault) -> Injection | None:
        folder = tmp_path / f"faulty{next(counter)}"
        pattern = _sequence(folder)
        second = folder / "f_001.png"
        if fault is Fault.DROPPED:
            kept = second.read_bytes()

            def drop() -> Callable[[], None]:
                second.unlink()  # the sequence has no next file (yet): no frame comes
                return lambda: second.write_bytes(kept)

            return camera(pattern), drop
        if fault is Fault.RESHAPED:

            def reshape() -> None:
                assert cv2.imwrite(str(second), np.zeros((SHAPE[0] - 1, SHAPE[1]), np.uint16))

            return camera(pattern), reshape
        return None

    return CameraSubject(make, exposure_s=0.01, inject=inject, frame_timeout_s=TIMEOUT_S)


# -- the virtual camera ----------------------------------------------------------------------


def sim_subject() -> CameraSubject:
    from zcam.rig.devices.simulated import SimulatedCamera, profile_truth
    from zcam.sim.camera import VirtualCamera

    base = load_profile("sim")

    def camera(faults: dict[str, Any]) -> CameraBase:
        data = base.model_dump(mode="json")
        data["camera"]["frame_timeout_s"] = TIMEOUT_S
        data["sim"]["camera_faults"] = faults
        profile = validate_profile(data)
        virtual = VirtualCamera(profile, lambda: 7.0, profile_truth(profile))
        return SimulatedCamera(virtual, profile.camera.frame_timeout_s)

    def inject(fault: Fault) -> Injection | None:
        key = {Fault.DROPPED: "drop_captures", Fault.STALE: "stale_captures"}.get(fault)
        if key is None:
            return None
        return camera({key: [1]}), lambda: None  # capture 1 is the one after the first

    return CameraSubject(lambda: camera({}), 0.005, inject, TIMEOUT_S)


# -- the Basler camera on pylon's emulator ---------------------------------------------------


def basler_subject(tmp_path: Path, pixel_format: Literal["Mono8", "Mono12"]) -> CameraSubject:
    pytest.importorskip("pypylon", reason="the basler extra (pypylon) is not installed")
    from zcam.rig.devices.basler_camera import BaslerCameraDriver, write_emulator_image

    bits = 8 if pixel_format == "Mono8" else 12
    sensor = SensorSettings(shape=SHAPE, bit_depth=bits)
    rows, columns = np.indices(SHAPE)
    picture = ((rows * 64 + columns) % 2**bits).astype(np.uint8 if bits == 8 else np.uint16)
    counter = itertools.count()

    def camera(**overrides: Any) -> BaslerCameraDriver:
        settings = BaslerCamera(
            serial_number="0815-0000",
            pixel_format=pixel_format,
            roi_px=(0, 0, SHAPE[1], SHAPE[0]),
            frame_timeout_s=TIMEOUT_S,
            **overrides,
        )
        return BaslerCameraDriver(settings, sensor)

    def inject(fault: Fault) -> Injection | None:
        if fault is Fault.DROPPED:
            # Free run at one frame per 2 s: the frames a capture waits for come after the
            # timeout (the emulator ignores a trigger source or exposure that would stall it).
            slow = camera(trigger="free_run")

            def stall() -> Callable[[], None]:
                slow.device.AcquisitionFrameRate.Value = 0.5

                def resume() -> None:
                    slow.device.AcquisitionFrameRate.Value = 100.0

                return resume

            return slow, stall
        if fault is Fault.FAILED:
            failing = camera()

            def fail() -> None:
                failing.device.ForceFailedBufferCount.Value = 1
                failing.device.ForceFailedBuffer.Execute()

            return failing, fail
        if fault is Fault.RESHAPED:
            image = tmp_path / f"frame{next(counter)}.tif"
            write_emulator_image(image, picture, bits)
            small = picture[:-2, :-3]

            def shrink() -> Callable[[], None]:
                write_emulator_image(image, small, bits)
                return lambda: write_emulator_image(image, picture, bits)

            return camera(emulator_images=image), shrink
        return None

    return CameraSubject(camera, 0.002, inject, TIMEOUT_S)


# -- the Micro-Manager camera on a pymmcore-plus Python camera -------------------------------

MM_CONFIG = """\
#py pyDevice,Camera,mm_devices,ZcamTestCamera
Property,Core,Initialize,1
#py Property,Core,Camera,Camera
"""


def micromanager_subject(tmp_path: Path) -> CameraSubject:
    pytest.importorskip("pymmcore_plus", reason="the micromanager extra is not installed")
    from mm_devices import SHAPE as MM_SHAPE
    from mm_devices import ZcamTestCamera

    from zcam.rig.devices.micromanager_camera import MicroManagerCameraDriver

    config = tmp_path / "zcam-test.cfg"
    config.write_text(MM_CONFIG, encoding="utf-8")

    def camera() -> MicroManagerCameraDriver:
        settings = MicroManagerCamera(config_file=config, frame_timeout_s=TIMEOUT_S)
        return MicroManagerCameraDriver(settings, SensorSettings(shape=MM_SHAPE, bit_depth=16))

    def device() -> ZcamTestCamera:
        assert ZcamTestCamera.latest is not None
        return ZcamTestCamera.latest

    def inject(fault: Fault) -> Injection | None:
        if fault is Fault.DROPPED:

            def hang() -> Callable[[], None]:
                device().running.clear()
                return device().running.set

            return camera(), hang
        if fault is Fault.RESHAPED:

            def narrow() -> Callable[[], None]:
                device().reshape((MM_SHAPE[0], MM_SHAPE[1] - 8))
                return lambda: device().reshape(MM_SHAPE)

            return camera(), narrow
        if fault is Fault.FAILED:

            def fail() -> None:
                device().fail_next = True

            return camera(), fail
        return None

    return CameraSubject(camera, 0.02, inject, TIMEOUT_S)


# -- a third backend, registered here --------------------------------------------------------


class LoopbackCamera(CameraBlock):
    """A loopback camera: frames computed from their number, faults on request."""

    kind: Literal["loopback"] = "loopback"
    frame_timeout_s: PositiveSeconds = TIMEOUT_S
    discard_frames: int = 0


class LoopbackDriver(CameraBase):
    """Its driver: only the `_do_*` methods; every rule comes from the base class."""

    def __init__(self, settings: LoopbackCamera, sensor: SensorSettings) -> None:
        super().__init__("loopback", settings.frame_timeout_s)
        self.sensor = sensor
        self.frame_id = 0
        self.fault: Fault | None = None

    def _do_open(self) -> FrameFormat:
        self.frame_id = 0
        return FrameFormat(tuple(self.sensor.shape), np.dtype(np.uint16), self.sensor.bit_depth)

    def _do_close(self) -> None:
        self.fault = None

    def _do_grab(self, timeout_s: float) -> Grab | None:
        fault, self.fault = self.fault, None
        if fault is Fault.DROPPED:
            return None
        if fault is Fault.FAILED:
            raise InvalidFrame(self.name, "capture", detail="the loopback's buffer failed")
        if fault is not Fault.STALE:
            self.frame_id += 1
        shape = (
            (self.sensor.shape[0] - 1, self.sensor.shape[1])
            if fault is Fault.RESHAPED
            else self.sensor.shape
        )
        value = (
            2**self.sensor.bit_depth
            if fault is Fault.OVERFLOW
            else self.frame_id % 2**self.sensor.bit_depth
        )
        return Grab(np.full(shape, value, np.uint16), self.frame_id, {"frame": self.frame_id})

    def _do_set_exposure(self, exposure_s: float) -> float:
        return round(exposure_s, 4)

    def _do_set_gain(self, gain: float) -> float:
        return gain


def loopback_subject() -> CameraSubject:
    register_camera(CameraBackend("loopback", LoopbackCamera, f"{__name__}:LoopbackDriver"))
    profile = validate_profile(
        {"sensor": {"shape": list(SHAPE), "bit_depth": 10}, "camera": {"kind": "loopback"}}
    )

    def make() -> LoopbackDriver:
        camera = open_camera(profile)
        assert isinstance(camera, LoopbackDriver)
        return camera

    def inject(fault: Fault) -> Injection:
        camera = make()

        def arm() -> None:
            camera.fault = fault

        return camera, arm

    return CameraSubject(make, 0.01, inject, TIMEOUT_S)


SUBJECTS: dict[str, Callable[[Path], CameraSubject]] = {
    "opencv-sequence": opencv_subject,
    "sim": lambda tmp_path: sim_subject(),
    "basler-mono8": lambda tmp_path: basler_subject(tmp_path, "Mono8"),
    "basler-mono12": lambda tmp_path: basler_subject(tmp_path, "Mono12"),
    "micromanager-python": micromanager_subject,
    "loopback": lambda tmp_path: loopback_subject(),
}


@pytest.fixture(params=sorted(SUBJECTS))
def subject(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[CameraSubject]:
    yield SUBJECTS[request.param](tmp_path)


@pytest.mark.parametrize("check", CHECKS, ids=lambda check: f"{check.tier.value}-{check.name}")
def test_camera_contract(subject: CameraSubject, check: Any) -> None:
    try:
        check.run(subject)
    except NotApplicable as reason:
        pytest.skip(str(reason))


def test_every_fault_is_exercised_by_some_subject(tmp_path: Path) -> None:
    # The loopback injects every fault, so each fault check runs against the base class rules.
    outcomes = run_checks(CHECKS, loopback_subject(), tiers=(Tier.BASIC, Tier.FAULTS))
    assert [o for o in outcomes if not o.passed] == []
    assert {o.check for o in outcomes} == {check.name for check in CHECKS}


def test_a_backend_that_breaks_a_rule_fails_the_contract_naming_it() -> None:
    # A driver that never advances its frame counter on a discard breaks the counter rule.
    class ForgetfulDriver(LoopbackDriver):
        def _do_discard(self, n_frames: int, timeout_s: float) -> None:
            pass

    broken = CameraSubject(
        lambda: ForgetfulDriver(LoopbackCamera(), SensorSettings(shape=SHAPE)), 0.01
    )
    outcomes = {o.check: o for o in run_checks(CHECKS, broken)}
    assert outcomes["frame_counter"].passed is False
    assert "advanced by 0, expected 3" in outcomes["frame_counter"].detail
    assert all(o.passed for name, o in outcomes.items() if name != "frame_counter")


def test_an_unknown_camera_kind_is_refused_listing_the_registered_ones() -> None:
    loopback_subject()
    with pytest.raises(Exception, match=r"camera.kind: expected one of .*'basler'.*'loopback'"):
        validate_profile({"camera": {"kind": "nikon"}})
    assert isinstance(Profile().camera, CameraBlock)
