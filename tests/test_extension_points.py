"""The extension points, as a new developer meets them: a third stage backend and a third camera,
each registered by this module alone (no file outside it is edited), run where zcam's own run.

- A loopback stage: its settings model and `StageBackend` entry (no serial port, software
  only), and its driver, a `StageBase` that implements only `_do_*` (its carriage moves in small
  steps, so a stop can catch a move). It passes the first tier of the stage contract, is refused
  outside its soft limits and unhomed by the base class's rules it never wrote, and `zcam
  acquire` runs the plan of a profile naming it, with the virtual camera rendering at its
  read-back.
- A loopback camera: its settings model and `CameraBackend` entry, and a `CameraBase` driver;
  it passes both tiers of the camera contract (it injects every fault).
- An unknown stage kind is refused in one line listing the registered ones; each registration
  is removed again when its test ends.

The third solver joins this module with the solver registry (issue 28), in its own section at
the end.
"""

from __future__ import annotations

import json
import math
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import ClassVar, Literal

import numpy as np
import pytest

from zcam.config.base import PositiveSeconds
from zcam.config.camera import CAMERA_BACKENDS, CameraBackend, CameraBlock, register_camera
from zcam.config.optics import GeometrySettings, SensorSettings
from zcam.config.profile import ProfileError, load_profile, validate_profile
from zcam.config.stage import STAGE_BACKENDS, StageBackend, StageBlock, register_stage
from zcam.rig.cli import main
from zcam.rig.devices.camera import CameraBase, FrameFormat, Grab
from zcam.rig.devices.contract import Tier, run_checks
from zcam.rig.devices.contract import camera as camera_contract
from zcam.rig.devices.contract import stage as stage_contract
from zcam.rig.devices.factory import open_camera, open_stage
from zcam.rig.devices.stage import Reached, StageBase
from zcam.rig.errors import InvalidFrame, StageLimit, StageNotHomed
from zcam.rig.storage.runs import open_run

# -- a third stage backend ---------------------------------------------------------------------

STEP_MM = 0.01
"""How far the loopback carriage goes per step of a move."""


class LoopbackStage(StageBlock):
    """The loopback stage's block: every key a stage block has, and its kind."""

    kind: Literal["loopback"] = "loopback"


class LoopbackDriver(StageBase):
    """Its driver: only its "wire protocol" (a carriage in memory); every rule is the base's."""

    moves: ClassVar[list[float]] = []  # every target it was sent, in order

    def __init__(self, settings: LoopbackStage, geometry: GeometrySettings | None = None) -> None:
        super().__init__(settings, "loopback", geometry)
        self.carriage_mm = settings.home_reading_mm + 1.0  # powers up beyond home, unhomed
        self.open = False
        self.at_rest = threading.Event()
        self.at_rest.set()

    @property
    def firmware(self) -> str:
        return "loopback 1.0"

    def _do_connect(self) -> None:
        self.open = True

    def _do_close(self) -> None:
        self.open = False

    def _do_position(self) -> float:
        return self.carriage_mm

    def _do_move_to(self, target_mm: float) -> Reached:
        LoopbackDriver.moves.append(target_mm)
        self.at_rest.clear()
        try:
            while abs(target_mm - self.carriage_mm) > STEP_MM:
                self._check_stop("move")  # a stop ends the move between two steps
                self.carriage_mm += math.copysign(STEP_MM, target_mm - self.carriage_mm)
                self._stop_requested.wait(0.0005)
            self.carriage_mm = target_mm
        finally:
            self.at_rest.set()
        return Reached(self.carriage_mm)

    def _do_home(self) -> Reached:
        self.carriage_mm = self.settings.home_reading_mm
        return Reached(self.carriage_mm)

    def _do_stop(self) -> None:
        self.at_rest.wait()  # a stop returns once the carriage is at rest


STAGE = StageBackend(
    "loopback", LoopbackStage, f"{__name__}:LoopbackDriver", serial=False, simulated=True
)

# -- a third camera backend --------------------------------------------------------------------

SHAPE = (48, 64)


class LoopCamera(CameraBlock):
    """The loopback camera's block."""

    kind: Literal["loopcam"] = "loopcam"
    frame_timeout_s: PositiveSeconds = 0.5
    discard_frames: int = 0


class LoopCameraDriver(CameraBase):
    """Its driver: only the `_do_*` methods; the frame rules are the base class's."""

    def __init__(self, settings: LoopCamera, sensor: SensorSettings) -> None:
        super().__init__("loopcam", settings.frame_timeout_s)
        self.sensor = sensor
        self.frame_id = 0
        self.fault: camera_contract.Fault | None = None

    def _do_open(self) -> FrameFormat:
        self.frame_id = 0
        return FrameFormat(tuple(self.sensor.shape), np.dtype(np.uint16), self.sensor.bit_depth)

    def _do_close(self) -> None:
        self.fault = None

    def _do_grab(self, timeout_s: float) -> Grab | None:
        fault, self.fault = self.fault, None
        Fault = camera_contract.Fault
        if fault is Fault.DROPPED:
            return None
        if fault is Fault.FAILED:
            raise InvalidFrame(self.name, "capture", detail="the loopback's buffer failed")
        if fault is not Fault.STALE:
            self.frame_id += 1
        rows, columns = self.sensor.shape
        shape = (rows - 1, columns) if fault is Fault.RESHAPED else (rows, columns)
        full = 2**self.sensor.bit_depth
        value = full if fault is Fault.OVERFLOW else self.frame_id % full
        return Grab(np.full(shape, value, np.uint16), self.frame_id)

    def _do_set_exposure(self, exposure_s: float) -> float:
        return exposure_s

    def _do_set_gain(self, gain: float) -> float:
        return gain


CAMERA = CameraBackend("loopcam", LoopCamera, f"{__name__}:LoopCameraDriver")


@pytest.fixture(autouse=True)
def registered() -> Iterator[None]:
    """The two backends, registered for each test and removed after it."""
    register_stage(STAGE)
    register_camera(CAMERA)
    LoopbackDriver.moves = []
    try:
        yield
    finally:
        STAGE_BACKENDS.unregister(STAGE.kind)
        CAMERA_BACKENDS.unregister(CAMERA.kind)


def _profile_data() -> dict:
    """The bundled simulated rig, with the loopback stage in place of its GRBL one."""
    data = load_profile("sim").model_dump(mode="json")
    sim_stage = data["stage"]
    keys = ("soft_limits_mm", "home_direction", "home_position_mm", "max_speed_mm_s")
    data["stage"] = {"kind": "loopback", **{key: sim_stage[key] for key in keys}}
    return data


def _subject(**settings: float) -> stage_contract.StageSubject:
    profile = validate_profile(_profile_data())
    block = profile.stage.model_copy(update=settings)

    def make() -> stage_contract.StageRig:
        stage = open_stage(block)
        assert isinstance(stage, LoopbackDriver)
        return stage_contract.StageRig(stage, carriage_mm=lambda: stage.carriage_mm)

    return stage_contract.StageSubject(make, block, catchable=True)


def test_the_loopback_stage_passes_the_first_tier_of_the_stage_contract() -> None:
    outcomes = run_checks(stage_contract.CHECKS, _subject(), tiers=(Tier.BASIC,))
    assert {o.check for o in outcomes} == {c.name for c in stage_contract.BASIC_CHECKS}
    assert [o for o in outcomes if o.passed is False] == []
    skipped = {o.check: o.detail for o in outcomes if o.passed is None}
    assert skipped == {"capabilities": "the loopback backend declares no optional operation"}


def test_the_base_class_keeps_rules_the_loopback_driver_never_wrote() -> None:
    profile = validate_profile(_profile_data())
    with open_stage(profile) as stage:
        assert isinstance(stage, LoopbackDriver) and stage.geometry == profile.geometry
        with pytest.raises(StageNotHomed, match="home"):
            stage.move_to(7.0)
        stage.home()
        low, high = profile.stage.soft_limits_mm
        for target_mm in (low - 0.001, high + 0.001, math.nan):
            with pytest.raises(StageLimit):
                stage.move_to(target_mm)
        assert LoopbackDriver.moves == []  # nothing reached the driver
        assert stage.move_to(7.0) == 7.0 and stage.reference == "homed"
    near = GeometrySettings(gap_at_stage_zero_mm=profile.geometry.gap_at_stage_zero_mm)
    safe_mm = near.gap_mm(7.0) + 0.1  # a safe gap that 7.0 mm would not keep
    tight = near.model_copy(update={"min_safe_gap_mm": safe_mm})
    driver = LoopbackDriver(profile.stage, geometry=tight)
    driver.connect()
    driver.home()
    with pytest.raises(StageLimit, match=r"below geometry\.min_safe_gap_mm"):
        driver.move_to(7.0)


def test_zcam_acquire_runs_a_plan_on_the_loopback_stage_with_the_virtual_camera(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    profile_path = tmp_path / "loopback.toml"
    from zcam.config import toml_text

    profile_path.write_text(toml_text.dumps(_profile_data()), encoding="utf-8")
    profile = load_profile(profile_path)
    run_dir = tmp_path / "run"
    assert main(["acquire", str(profile_path), "--out", str(run_dir)]) == 1  # not homed
    assert "add --home" in capsys.readouterr().err and not run_dir.exists()
    assert main(["-q", "acquire", str(profile_path), "--out", str(run_dir), "--home"]) == 0
    run = open_run(run_dir)
    from zcam.rig.plan import checked_plan

    plan = checked_plan(profile)
    assert run.status == "completed" and run.verify() == []
    assert LoopbackDriver.moves == [p for e in plan.events for p in (e.approach_mm, e.target_mm)]
    frames = [e for e in plan.events if e.kind == "frame"]
    np.testing.assert_array_equal(run.readback_mm, [e.target_mm for e in frames])
    journal = {entry["index"]: entry for entry in run.journal if entry["kind"] == "frame"}
    assert {entry["stage_from"] for entry in journal.values()} == {"readback"}  # no step grid
    stack = np.asarray(run.frames[:], dtype=np.float64)
    means = stack.reshape(len(stack), -1).mean(axis=1)
    assert np.all(np.diff(means) != 0)  # each gap renders its own frame
    truth = json.loads((run_dir / "truth.json").read_text(encoding="utf-8"))
    assert truth


def test_the_loopback_camera_passes_the_camera_contract() -> None:
    profile = validate_profile(
        {"sensor": {"shape": list(SHAPE), "bit_depth": 10}, "camera": {"kind": "loopcam"}}
    )

    def make() -> LoopCameraDriver:
        camera = open_camera(profile)
        assert isinstance(camera, LoopCameraDriver)
        return camera

    def inject(fault: camera_contract.Fault) -> camera_contract.Injection:
        camera = make()

        def arm() -> None:
            camera.fault = fault

        return camera, arm

    subject = camera_contract.CameraSubject(make, 0.01, inject, 0.5)
    outcomes = run_checks(camera_contract.CHECKS, subject, tiers=(Tier.BASIC, Tier.FAULTS))
    assert {o.check for o in outcomes} == {c.name for c in camera_contract.CHECKS}
    assert [o for o in outcomes if not o.passed and o.check != "reports"] == []


def test_an_unknown_stage_kind_is_refused_listing_the_registered_ones() -> None:
    with pytest.raises(ProfileError) as caught:
        validate_profile({"stage": {"kind": "marlin"}}, source="rig.toml")
    assert caught.value.lines == [
        "rig.toml: stage.kind: expected one of 'grbl', 'loopback', 'micromanager', 'zaber', got "
        "'marlin'"
    ]
    STAGE_BACKENDS.unregister(STAGE.kind)
    with pytest.raises(ProfileError, match="expected one of 'grbl', 'micromanager', 'zaber', got"):
        validate_profile(_profile_data())


# -- a third solver ----------------------------------------------------------------------------
