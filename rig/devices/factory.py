"""Build the profile's devices: the one place where `rig` reaches `sim` (DESIGN.md §1, §6).

`open_stage(profile)` returns the stage driver for the profile's `[stage]` block, not yet
connected: the `StageBase` its registered backend names (`config.stage.STAGE_BACKENDS`),
imported then, keeping the sensor `geometry.min_safe_gap_mm` behind the mask. It is a context
manager that connects on entry and closes on exit:

    with open_stage(profile) as stage:
        stage.home()
        stage.move_to(7.5)

With `port = "sim"` the emulator the backend names (sim.emulators) is started on a
pseudo-terminal first and the real driver is pointed at its pty, so pyserial and the parsing
code run exactly as on the bench. The result is then an `EmulatedStage`: the driver plus the
emulator it owns (`stage.emulator`, whose `carriage_mm()` is the true carriage travel the
virtual camera renders at), stopped when the stage is closed, which records the smallest true
gap its carriage reached (`record_true_gap`). The emulated controller takes
its rates, accelerations and steps per mm from the profile, its mechanics (steps error,
backlash) from the sim truth and its faults from the profile's `[sim.stage_faults]` (unless
the caller passes its own); `sim` is imported only inside these functions.

A serial device (a serial backend's port, not `"sim"`, not a pyserial URL) is owned by this
process while it is open
(rig.devices.ownership, rig.devices.service): `open_stage` returns an `OwnedStage`, which takes
the port's lock on connect (PortBusy naming the holder when another process has it) and serves
a control socket through which `zcam stage PROFILE stop` reaches it. When the port is owned by
the port-owning service (`zcam stage PROFILE serve`), it returns a `ServiceStage` instead, a
Stage that sends each request to the service. A backend without a serial port gets its
driver as it is.

`open_camera(profile)` returns the camera for the profile's `[camera]` block, not yet open: the
driver that the block's registered backend names (`config.camera.CAMERA_BACKENDS`, which maps
each camera `kind` to its settings model and the module and class of its driver), imported when
the camera is opened, so that a stage command never loads OpenCV, numpy or a camera SDK. Both
devices together, as the acquisition needs them, are `rig.devices.opener.open_devices`.
"""

from __future__ import annotations

import importlib
import json
import os
import warnings
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

from zcam.config.camera import CameraBlock, camera_backend
from zcam.config.errors import InputError
from zcam.config.optics import GeometrySettings, SensorSettings
from zcam.config.profile import Profile
from zcam.config.stage import SerialStageBlock, StageBackend, StageBlock, stage_backend
from zcam.rig.devices.ownership import is_owned_port
from zcam.rig.devices.service import OwnedStage, ServiceStage, service_stage
from zcam.rig.devices.stage import EmulatedController, StageBase
from zcam.rig.errors import CameraError, StageError

if TYPE_CHECKING:
    from zcam.rig.devices.camera import Camera
    from zcam.sim.faults import Faults
    from zcam.sim.truth import Truth


def _imported(kind: str, path: str, backend: StageBackend) -> Any:
    """The object a registry entry names (`module:name`), imported now. A library that is not
    installed is a `StageError` naming the extra to install."""
    module_name, _, name = path.partition(":")
    try:
        module = importlib.import_module(module_name)
    except ModuleNotFoundError as exc:
        missing = (exc.name or "").split(".")[0]
        if backend.sdk is None or missing != backend.sdk.split(".")[0]:
            raise
        raise StageError(
            f"stage.kind {kind!r}",
            "open",
            detail=f"needs {backend.sdk}, which is not installed here: "
            f"pip install 'zcam[{backend.extra}]'",
        ) from None
    return getattr(module, name)


def stage_driver(
    settings: StageBlock, port: str | None = None, geometry: GeometrySettings | None = None
) -> StageBase:
    """The driver its registered backend names for a stage block, unconnected: talking to
    `port` (a serial backend; default: the block's), keeping the sensor
    `geometry.min_safe_gap_mm` behind the mask when `geometry` is given."""
    backend = stage_backend(settings.kind)
    driver_class = _imported(settings.kind, backend.driver, backend)
    options: dict[str, Any] = {"geometry": geometry}
    if port is not None:
        options["port"] = port
    driver: StageBase = driver_class(settings, **options)
    return driver


def open_stage(
    source: Profile | StageBlock,
    *,
    faults: Faults | None = None,
    truth: Truth | None = None,
    time_scale: float | None = None,
) -> OpenedStage:
    """The stage of a profile (or of a stage block), unconnected; see the module docstring.

    `faults`, `truth` and `time_scale` apply to the emulator only (`port = "sim"`); without
    them it uses the profile's `[sim]` block (its `stage_faults`, ideal mechanics, its time
    scale). A stage of a profile keeps its sensor `geometry.min_safe_gap_mm` behind the mask.
    """
    settings = source.stage if isinstance(source, Profile) else source
    geometry = source.geometry if isinstance(source, Profile) else None
    if not settings.is_sim:
        if not isinstance(settings, SerialStageBlock) or not is_owned_port(settings.port):
            return stage_driver(settings, geometry=geometry)
        return service_stage(settings) or OwnedStage(stage_driver(settings, geometry=geometry))
    sim = source.sim if isinstance(source, Profile) else None
    if time_scale is None:
        time_scale = sim.time_scale if sim is not None else 1.0
    if faults is None and sim is not None:
        from zcam.sim.faults import faults_from_settings

        faults = faults_from_settings(sim.stage_faults)
    emulator = _start_emulator(settings, faults, truth, time_scale)
    true_gap_mm: Callable[[float], float] | None = None
    if truth is not None:
        true_gap_mm = truth.true_gap_mm
    elif isinstance(source, Profile):
        true_gap_mm = source.geometry.gap_mm  # ideal mechanics: the carriage is the reading
    driver = stage_driver(settings, port=emulator.port, geometry=geometry)
    return EmulatedStage(driver, emulator, true_gap_mm)


def _start_emulator(
    settings: StageBlock, faults: Faults | None, truth: Truth | None, time_scale: float
) -> EmulatedController:
    emulator = stage_emulator(
        settings,
        faults,
        time_scale=time_scale,
        steps_error_rel=truth.steps_error_rel if truth is not None else 0.0,
        backlash_mm=truth.backlash_mm if truth is not None else 0.0,
    )
    emulator.start()
    return emulator


def stage_emulator(
    settings: StageBlock, faults: Faults | None = None, **options: Any
) -> EmulatedController:
    """The controller a stage block describes, as the emulator its registered backend names
    (not started; `sim.emulators`); `options` go to the emulator's settings (time scale,
    mechanics, `auto_reset`). What `port = "sim"` and `zcam sim serve --profile` start. A
    backend without an emulator is refused (InputError) listing those with one."""
    from zcam.sim.emulators import emulator_function

    emulator: EmulatedController = emulator_function(settings.kind)(settings, faults, **options)
    return emulator


TRUE_GAP_LOG_ENV = "ZCAM_SIM_TRUE_GAP_LOG"


def record_true_gap(
    stage: str, span_mm: tuple[float, float], true_gap_mm: Callable[[float], float]
) -> float:
    """The smallest true gap (mm) over the carriage span of a simulated stage (the gap is linear
    in the carriage, so it is at one end), logged to `$ZCAM_SIM_TRUE_GAP_LOG` when set; a gap
    ≤ 0 (the sensor at or past the mask) also warns."""
    min_gap_mm = min(true_gap_mm(span_mm[0]), true_gap_mm(span_mm[1]))
    if path := os.environ.get(TRUE_GAP_LOG_ENV):
        record = {"stage": stage, "carriage_span_mm": list(span_mm), "min_true_gap_mm": min_gap_mm}
        with open(path, "a", encoding="utf-8") as log_file:
            log_file.write(json.dumps(record) + "\n")
    if not min_gap_mm > 0:
        warnings.warn(
            f"{stage}: the simulated sensor reached a true gap of {min_gap_mm:.4f} mm (at or "
            "past the mask)",
            stacklevel=2,
        )
    return min_gap_mm


class EmulatedStage:
    """A real stage driver connected to a controller emulator that it owns."""

    def __init__(
        self,
        driver: StageBase,
        emulator: EmulatedController,
        true_gap_mm: Callable[[float], float] | None = None,
    ) -> None:
        self.driver = driver
        self.emulator = emulator
        self.true_gap_mm = true_gap_mm
        self.name = f"{driver.name} (emulated)"
        self.soft_limits_mm = driver.soft_limits_mm

    @property
    def firmware(self) -> str:
        """The emulated controller's identification, as the driver read it."""
        return self.driver.firmware

    @property
    def needs_homing(self) -> bool:
        """Whether the driver refuses moves until homed."""
        return self.driver.needs_homing

    @property
    def reference(self) -> str:
        """What the driver's reading is relative to (rig.devices.stage.REFERENCES)."""
        return self.driver.reference

    def carriage_mm(self) -> float:
        """The true carriage travel from stage zero (what the virtual camera renders at)."""
        return float(self.emulator.carriage_mm())

    def __enter__(self) -> EmulatedStage:
        self.connect()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def connect(self) -> None:
        self.driver.connect()

    def home(self) -> None:
        self.driver.home()

    def move_to(self, position_mm: float, settle_s: float = 0.0) -> float:
        return self.driver.move_to(position_mm, settle_s)

    def position(self) -> float:
        return self.driver.position()

    def stop(self) -> None:
        self.driver.stop()

    def emergency_stop(self) -> None:
        self.driver.emergency_stop()

    def close(self) -> None:
        """Close the driver, then stop the emulator and record the smallest true gap it saw
        (`record_true_gap`). Safe to call twice."""
        try:
            self.driver.close()
        finally:
            self.emulator.stop()
            if self.true_gap_mm is not None:
                gap_mm = self.true_gap_mm
                self.true_gap_mm = None
                record_true_gap(self.name, self.emulator.carriage_span_mm(), gap_mm)


OpenedStage = StageBase | EmulatedStage | OwnedStage | ServiceStage
"""What `open_stage` returns: a driver (a URL port), an owned port's driver, a port-owning
service's client, or a driver with its emulator; a context manager."""


def open_camera(source: Profile | CameraBlock, sensor: SensorSettings | None = None) -> Camera:
    """The camera of a profile (or of a camera block, with `sensor` or the default sensor
    block), not yet open: the driver its registered backend names (`config.camera`), imported
    now. A backend whose SDK is not installed is a `CameraError` naming the extra to install."""
    if isinstance(source, Profile):
        settings, sensor = source.camera, source.sensor
    else:
        settings = source
    backend = camera_backend(settings.kind)
    if backend.driver is None:
        raise InputError(
            f"camera.kind: {settings.kind!r} renders at an emulated stage's position; the "
            "simulated rig opens it (stage.port = 'sim', or the pty of zcam sim serve)"
        )
    module_name, _, class_name = backend.driver.partition(":")
    try:
        module = importlib.import_module(module_name)
    except ModuleNotFoundError as exc:
        missing = (exc.name or "").split(".")[0]
        if backend.sdk is None or missing != backend.sdk.split(".")[0]:
            raise
        raise CameraError(
            f"camera.kind {settings.kind!r}",
            "open",
            detail=f"needs {backend.sdk}, which is not installed here: "
            f"pip install 'zcam[{backend.extra}]'",
        ) from None
    driver: Callable[[Any, SensorSettings], Camera] = getattr(module, class_name)
    return driver(settings, sensor if sensor is not None else SensorSettings())
