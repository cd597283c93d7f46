"""The simulated rig: the real stage driver talking to a controller emulator over a pty, and the
virtual camera rendering at the emulated carriage's true position (DESIGN.md §6).

The truth (sim.truth) is drawn from the profile's `[sim]` block and seed; the emulator applies
its steps-per-mm error and backlash, and the camera reads the emulator's `carriage_mm()`, so the
frames show every imperfection while the driver sees only what a bench controller would say.
The emulator comes from `rig.factory.open_stage`, which sets its rates and accelerations from
the profile, so plan estimates and driver timeouts describe the same machine. `time_scale`
(profile `[sim]`) speeds the emulated physics and the camera's exposure. This module and the
factory are the only places where `rig` reaches `sim`.

The sensor must never reach the mask, and the simulator can tell: when a simulated stage closes,
`record_true_gap` (rig.devices.factory, beside the emulated stage) takes the range its true
carriage covered and the smallest true gap over it, and appends that as one JSON line to the
file named by `$ZCAM_SIM_TRUE_GAP_LOG` (if set); the test suite sets it for every test and fails
any test whose true gap went ≤ 0.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from zcam.config.errors import InputError
from zcam.config.profile import Profile
from zcam.config.sim import SimSettings
from zcam.rig.devices.camera import CameraBase, FrameFormat, Grab
from zcam.rig.devices.factory import (
    EmulatedStage,
    OpenedStage,
    open_stage,
    record_true_gap,
    stage_driver,
)
from zcam.rig.devices.stage import EmulatedController
from zcam.rig.errors import CameraTimeout
from zcam.sim.faults import Faults
from zcam.sim.truth import Truth, truth_from_settings

if TYPE_CHECKING:
    from zcam.sim.camera import VirtualCamera


def _frame_timeout() -> type[Exception]:
    """The virtual camera's timeout; the renderer behind it (SciPy) loads only with a camera."""
    from zcam.sim.camera import FrameTimeout

    return FrameTimeout


class SimulatedCamera(CameraBase):
    """The virtual camera as a rig camera (a `CameraBase`): its frame timeouts become
    `CameraTimeout`, its frame counter is the device's frame number (a stale frame repeats it),
    and it averages by itself (its faults count captures, not frames)."""

    averages_itself = True

    def __init__(self, camera: VirtualCamera, frame_timeout_s: float) -> None:
        super().__init__(camera.name, frame_timeout_s)
        self.virtual = camera

    @property
    def live(self) -> bool:
        return self.virtual.live

    def _do_open(self) -> FrameFormat:
        self.virtual.open()
        self._exposure_s = self.virtual.exposure()
        self._gain = self.virtual.gain()
        bit_depth = self.virtual.sensor_model.bit_depth
        return FrameFormat(self.virtual.shape, self.virtual.dtype, bit_depth)

    def _do_close(self) -> None:
        self.virtual.close()

    def _do_set_exposure(self, exposure_s: float) -> float:
        return self.virtual.set_exposure(exposure_s)

    def _do_set_gain(self, gain: float) -> float:
        return self.virtual.set_gain(gain)

    def _capture(self, n_average: int, raw: bool) -> Grab:
        try:
            frame = self.virtual.capture(n_average, raw)
        except _frame_timeout() as exc:
            raise CameraTimeout(self.name, "capture", detail=str(exc)) from exc
        return Grab(frame, self.virtual.frame_counter)

    def _do_grab(self, timeout_s: float) -> Grab:
        return self._capture(1, raw=True)

    def _do_average(self, n_average: int, timeout_s: float) -> Grab:
        return self._capture(n_average, raw=False)

    def _do_discard(self, n_frames: int, timeout_s: float) -> None:
        self.virtual.discard(n_frames)
        self._count_frames(n_frames)

    def set_shutter(self, closed: bool) -> None:
        self.virtual.set_shutter(closed)


@dataclass
class SimRig:
    """A running simulated rig; `start` connects the stage and opens the camera."""

    stage: OpenedStage
    camera: SimulatedCamera
    truth: Truth

    def start(self, home: bool = False) -> None:
        """Connect, home (when asked, or when the controller lost its position) and open.

        The emulated controller resets whenever its port opens, as an Arduino does, so a fresh
        connection always needs homing.
        """
        self.stage.connect()
        if home or self.stage.needs_homing:
            self.stage.home()
        self.camera.open()

    def write_truth(self, run_dir: Path) -> Path:
        """Write truth.json into a run folder (kept if one is there: the truth is seeded)."""
        return write_truth(self.truth, run_dir)


def profile_truth(profile: Profile) -> Truth:
    """The imperfections of the profile's simulated rig, drawn from its seed."""
    sim = profile.sim or SimSettings()
    return truth_from_settings(sim.truth, profile.geometry, profile.plan, sim.seed)


def write_truth(truth: Truth, run_dir: Path) -> Path:
    """Write truth.json into a run folder (kept if one is there: the truth is seeded)."""
    path = Path(run_dir) / "truth.json"
    return path if path.exists() else truth.to_json(path)


def camera_at_reading(
    profile: Profile, reading_mm: Callable[[], float]
) -> tuple[SimulatedCamera, Callable[[Path], object]]:
    """The virtual camera for an emulator in another process (`zcam sim serve`), rendering at
    the stage's read-back `reading_mm()`: that emulator has ideal mechanics (no steps error, no
    backlash), so its carriage is the reading; the truth's other imperfections (gap, drift)
    apply. Also the function that writes that truth into a run folder."""
    truth = dataclasses.replace(profile_truth(profile), steps_error_rel=0.0, backlash_mm=0.0)
    from zcam.sim.camera import VirtualCamera

    camera = SimulatedCamera(
        VirtualCamera(profile, reading_mm, truth), profile.camera.frame_timeout_s
    )
    return camera, functools.partial(write_truth, truth)


@contextlib.contextmanager
def open_sim_rig(
    profile: Profile,
    faults: Faults | None = None,
    emulator: EmulatedController | None = None,
) -> Iterator[SimRig]:
    """The profile's simulated rig, stage not yet connected; closed (and stopped) on exit.

    Without `emulator`, `rig.factory.open_stage` starts the profile's controller emulator with
    the truth's mechanics and `faults`, and stops it on exit. With one (already started, with
    its own faults), the driver connects to it and it is left running, so a test can reconnect.
    """
    truth = profile_truth(profile)
    stage: OpenedStage
    if emulator is None:
        emulated = open_stage(profile, faults=faults, truth=truth)
        if not isinstance(emulated, EmulatedStage):
            raise InputError(
                f"stage.port: the simulated rig needs port = 'sim', got the stage of "
                f"{profile.stage.device_label}"
            )
        stage, carriage_mm = emulated, emulated.carriage_mm
    else:
        stage = stage_driver(profile.stage, port=emulator.port, geometry=profile.geometry)
        carriage_mm = emulator.carriage_mm
    from zcam.sim.camera import VirtualCamera

    camera = SimulatedCamera(
        VirtualCamera(profile, carriage_mm, truth), profile.camera.frame_timeout_s
    )
    try:
        yield SimRig(stage, camera, truth)
    finally:
        with contextlib.suppress(Exception):
            camera.close()
        stage.close()
        if emulator is not None:
            record_true_gap(stage.name, emulator.carriage_span_mm(), truth.true_gap_mm)
