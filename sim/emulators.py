"""The controller emulators of the stage backends: what `port = "sim"`, `zcam sim serve` and
the simulated rig start.

Each serial stage backend with an emulator names one of the functions below in its registry
entry (`config.stage.StageBackend.emulator`), called as `function(settings, faults, **options)`:
the controller a stage block describes (its rates, resolution, homing and, for GRBL, its
`$` settings), or with `settings=None` a stock controller (`zcam sim serve KIND` without a
profile). `options` go to the emulator's settings: `time_scale`, the sim truth's mechanics
(`steps_error_rel`, `backlash_mm`) and, for GRBL, `auto_reset`. `make_emulator(kind)` is the
stock controller of a registered kind.
"""

from __future__ import annotations

import importlib
import math
from typing import Any

from zcam.config.errors import InputError
from zcam.config.stage import STAGE_BACKENDS, GrblStage, ZaberStage, stage_backend
from zcam.sim.faults import Faults
from zcam.sim.grbl import GrblEmulator, GrblEmulatorSettings
from zcam.sim.pty import PtyDevice
from zcam.sim.zaber import ZaberEmulator, ZaberEmulatorSettings

SIM_GRBL_SETTINGS: dict[int, float] = {20: 1.0, 21: 1.0, 22: 1.0}
"""The simulated bench rig's controller: soft limits, hard limits and homing enabled."""


def grbl_emulator_settings(
    settings: GrblStage,
    *,
    time_scale: float = 1.0,
    steps_error_rel: float = 0.0,
    backlash_mm: float = 0.0,
    **extra: Any,
) -> GrblEmulatorSettings:
    """The emulated GRBL controller of a stage block: the simulated bench rig's `$` settings
    (`SIM_GRBL_SETTINGS`), the block's rates, steps per mm, homing direction and pull-off, a
    travel (`$13x`) whose workspace covers the soft limits, then the block's own
    `controller_settings`. Homing leaves the motor at the home reading scaled by the steps
    error, so the carriage is at 0 at stage reading 0 (where sim.truth's D0 is the gap); a
    stage without homing (`homing = "none"`, no soft limits either) powers up with the carriage
    there. `extra` goes to `GrblEmulatorSettings` (`auto_reset`, `boot_s`, …)."""
    axis = settings.axis_index
    low, high = settings.soft_limits_mm
    far_mm = low if settings.home_sign > 0 else high
    travel_mm = max(20.0, math.ceil(abs(settings.switch_reading_mm - far_mm)) + 1.0)
    if not settings.homes:
        extra.setdefault("power_on_carriage_mm", 0.0)
    overrides = (
        (SIM_GRBL_SETTINGS if settings.homes else {21: 1.0})
        | {
            110 + axis: settings.max_speed_mm_s * 60.0,
            120 + axis: settings.accel_mm_s2,
            130 + axis: travel_mm,
        }
        | settings.derived_controller_settings()
        | settings.controller_settings_by_number()
    )
    return GrblEmulatorSettings(
        stage_axis=settings.axis,
        overrides=overrides,
        time_scale=time_scale,
        steps_error_rel=steps_error_rel,
        backlash_mm=backlash_mm,
        home_motor_mm=settings.home_reading_mm * (1.0 + steps_error_rel),
        **extra,
    )


def grbl_emulator(
    settings: GrblStage | None, faults: Faults | None = None, **options: Any
) -> GrblEmulator:
    """The GRBL controller of a stage block (`grbl_emulator_settings`), or a stock GRBL 1.1h
    (`$22=0`, 250 steps/mm, …) without one."""
    if settings is None:
        return GrblEmulator(GrblEmulatorSettings(**options), faults)
    return GrblEmulator(grbl_emulator_settings(settings, **options), faults)


def zaber_emulator(
    settings: ZaberStage | None, faults: Faults | None = None, **options: Any
) -> ZaberEmulator:
    """The Zaber device of a stage block (its address, resolution and rates, a travel that
    covers the soft limits), or one as shipped without one."""
    if settings is None:
        return ZaberEmulator(ZaberEmulatorSettings(**options), faults)
    device = ZaberEmulatorSettings(
        address=settings.address,
        microstep_mm=1.0 / settings.microsteps_per_mm,
        max_speed_mm_s=settings.max_speed_mm_s,
        accel_mm_s2=settings.accel_mm_s2,
        travel_mm=max(20.0, settings.soft_limits_mm[1] + 1.0),
        **options,
    )
    return ZaberEmulator(device, faults)


def emulator_function(kind: str) -> Any:
    """The emulator function a registered stage kind names; InputError when it has none."""
    backend = stage_backend(kind)
    if backend.emulator is None:
        with_one = [b.kind for b in STAGE_BACKENDS.values() if b.emulator is not None]
        raise InputError(
            f"stage.kind: {kind!r} has no emulator; expected one of "
            f"{', '.join(map(repr, with_one))}"
        )
    module_name, _, function_name = backend.emulator.partition(":")
    return getattr(importlib.import_module(module_name), function_name)


def make_emulator(
    kind: str, time_scale: float = 1.0, faults: Faults | None = None, auto_reset: bool = True
) -> PtyDevice:
    """A stopped stock emulator of a registered `kind` with `faults`; `auto_reset=False` makes
    a controller that resets when its port opens (GRBL on an Arduino) one that does not."""
    options: dict[str, Any] = {"time_scale": time_scale}
    if not auto_reset:
        options["auto_reset"] = False
    emulator: PtyDevice = emulator_function(kind)(None, faults, **options)
    return emulator
