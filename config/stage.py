"""Settings for the axial stage, told apart by `kind`, and the registry of stage backends.

Every stage block is a `StageBlock` (soft limits, tolerances, timeouts, speeds, homing); a block
whose controller sits on a serial port is a `SerialStageBlock` (`port`, `port_url`, `baudrate`).
The registry (`STAGE_BACKENDS`, config.registry) is the one place that knows the stage kinds:
each `StageBackend` declares its settings model (whose `step_grid` is its step grid), its
driver and emulator (`module:name` paths, imported only when used), whether its port is serial,
its optional capabilities and what it keeps between connections. `register_stage` adds one
(`STAGE_BACKENDS.unregister` removes it); the profile's `[stage]` block accepts every registered
kind and refuses another in one line listing them. What differs between backends is a method of
the block (`check_homing_side`, `stated_motion`, `step_grid`), never a test of its kind. The
bundled backends are `grbl`, `zaber` and `micromanager` (the Z stage of a Micro-Manager
configuration).

`port` is a serial device, as an absolute path (`/dev/ttyUSB0`) or a Windows port (`COM3`), or
`"sim"`, which starts the matching emulator behind a pseudo-terminal. A pyserial URL
(`socket://`, `rfc2217://`, `spy://`, …) is refused unless `port_url = true` says so: such URLs
reach the network and files (`spy://…?file=PATH` truncates PATH).

Soft limits are stage readings in mm; a move outside them is refused, never clipped
(DESIGN.md §6). Speeds are in mm/s, accelerations in mm/s², times in s.

A bench profile marks the values its user must supply with a string starting `FILL IN`; any such
value is reported by `zcam config check`. With a real port the soft limits, the steps per mm and
(for GRBL) the home switch (`home_direction`, `home_position_mm`) must be written in the profile,
never taken from a default: a wrong default could drive the sensor into the mask. A Zaber axis
homes one way only, to its home sensor at the low end of its travel, and then reads 0: its
`home_direction` is "negative" and its home reading 0, and a Zaber whose readings grow away from
the mask (it homes toward it) is refused unless the gap at its home sensor (one pull-off below 0)
is at least `geometry.min_safe_gap_mm`: no carriage position is closer.

Homing (DESIGN.md §6). The homing cycle travels in `home_direction` (of the stage reading) until
its switch, then pulls off by `homing_pulloff_mm`; the stage then reads `home_position_mm`, so the
switch is at `home_position_mm + direction · homing_pulloff_mm`. The home position lies at or
beyond the soft limits on the home side, so every position the sensor visits lies between the
mask and home. Without `home_position_mm`, home is one pull-off beyond that soft limit.
`check_homing_geometry` (run by the profile, which knows the geometry) refuses a homing cycle that
travels toward the mask and any geometry that brings the gap below `geometry.min_safe_gap_mm`.

A GRBL controller positions in whole steps: `GrblStage.quantize_mm` rounds a stage reading to the
step grid through home (as GRBL rounds a target, half away from zero), and the read-back
tolerance must be at least one step.

Homing or none (GRBL, DESIGN.md §6). `homing = "cycle"` (the default) says the rig has a homing
switch and the controller runs `$H` (`$22=1`); its positions are trusted only once a homing cycle
has run since the controller's last reset. `homing = "none"` says it has none: the controller
must have `$22=0`, nothing is homed, and every reading is MPos, relative to where the carriage
was when the controller last powered up or reset (reading 0 there); the home keys are then not
used. `zcam acquire` refuses such a stage unless `acquire_without_homing = true` confirms it.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from enum import StrEnum
from typing import TYPE_CHECKING, Annotated, Any, ClassVar, Literal

from pydantic import Field, field_validator, model_validator

from zcam.config.base import (
    Bool,
    Finite,
    Int,
    Length,
    NonNegativeFloat,
    PositiveFloat,
    PositiveInt,
    PositiveSeconds,
    ProfilePath,
    Settings,
    Text,
    ordered_range,
)
from zcam.config.errors import InputError
from zcam.config.registry import Registry

if TYPE_CHECKING:
    from zcam.config.optics import GeometrySettings
    from zcam.config.plan import PlanSettings

SIM_PORT = "sim"
PLACEHOLDER = "FILL IN"
GRBL_READBACK_MM = 0.001
"""GRBL reports MPos in mm to 3 decimals."""
NO_HOMING = "none"
_HOMING_KEYS = ("home_direction", "home_position_mm")


def round_half_away(value: float) -> int:
    """Round to the nearest integer, halves away from zero (C's `lround`, as GRBL rounds)."""
    return int(math.copysign(math.floor(abs(value) + 0.5), value))


def reject_placeholder(value: Any) -> Any:
    """Refuse a `FILL IN …` placeholder left in a bench profile."""
    if isinstance(value, str) and value.strip().upper().startswith(PLACEHOLDER):
        raise ValueError("fill in this bench value (see the comment above it in the profile)")
    return value


_WINDOWS_PORT = re.compile(r"^(\\\\\.\\)?COM[1-9][0-9]*$", re.IGNORECASE)


def check_port(port: str, port_url: bool) -> str:
    """Refuse a port that is not `sim`, a serial device path or (with `port_url`) a pyserial URL."""
    if port != port.strip():
        raise ValueError(f"expected no spaces around the port, got {port!r}")
    if any(not ch.isprintable() for ch in port):
        raise ValueError(f"expected a device path without control characters, got {port!r}")
    if not port:
        raise ValueError("expected a serial device (/dev/ttyUSB0, COM3) or 'sim'")
    if "://" in port:
        if port_url:
            return port
        raise ValueError(
            f"expected a serial device (/dev/ttyUSB0, COM3) or 'sim', got the URL {port!r}; "
            "pyserial URLs reach files and the network, so set stage.port_url = true to use one"
        )
    if port.lower() == SIM_PORT and port != SIM_PORT:
        raise ValueError(f"expected 'sim' (lower case) for the emulated stage, got {port!r}")
    if port == SIM_PORT or _WINDOWS_PORT.match(port) or port.startswith("/"):
        return port
    raise ValueError(
        f"expected a serial device as an absolute path (/dev/{port}?), a Windows COM port or "
        f"'sim', got {port!r}"
    )


@dataclass(frozen=True)
class StepGrid:
    """How finely a stage moves and reports: its (micro)steps per mm (None when the profile
    does not say) and the resolution of its read-back (mm)."""

    steps_per_mm: float | None = None
    readback_resolution_mm: float = 0.0


class StageBlock(Settings):
    """What every stage block holds, whatever its backend: soft limits, tolerances, timeouts,
    speeds and the homing cycle (see the module docstring). Each block declares its own
    `kind` (a Literal); a block whose backend talks over a serial port is a `SerialStageBlock`.
    `fixed_home_direction` is true for an axis that homes one way only (its `home_direction`
    default is that way)."""

    if TYPE_CHECKING:
        kind: str

    fixed_home_direction: ClassVar[bool] = False

    soft_limits_mm: tuple[Length, Length] = (1.0, 12.0)
    position_tolerance_mm: PositiveFloat = 0.002
    timeout_margin_s: PositiveSeconds = 1.0
    reply_timeout_s: PositiveSeconds = 0.5
    connect_timeout_s: PositiveSeconds = 3.0
    max_speed_mm_s: Annotated[Finite, Field(ge=1e-3, le=1e4)] = 10.0
    accel_mm_s2: Annotated[Finite, Field(ge=1e-3, le=1e7)] = 100.0
    homing_speed_mm_s: PositiveFloat = 5.0
    homing_travel_mm: PositiveFloat = 20.0
    home_direction: Literal["positive", "negative"] = "positive"
    home_position_mm: Finite | None = None
    homing_pulloff_mm: PositiveFloat = 1.0
    backlash_mm: NonNegativeFloat = 0.0

    @field_validator(
        "soft_limits_mm",
        "position_tolerance_mm",
        "max_speed_mm_s",
        "accel_mm_s2",
        "homing_speed_mm_s",
        "homing_travel_mm",
        "home_direction",
        "home_position_mm",
        "homing_pulloff_mm",
        "backlash_mm",
        mode="before",
    )
    @classmethod
    def _no_placeholder(cls, value: Any) -> Any:
        return reject_placeholder(value)

    @field_validator("soft_limits_mm")
    @classmethod
    def _ordered(cls, value: tuple[float, float]) -> tuple[float, float]:
        return ordered_range(value)

    @field_validator("home_position_mm")
    @classmethod
    def _finite_home(cls, value: float | None) -> float | None:
        if value is not None and not math.isfinite(value):
            raise ValueError("expected a finite stage reading in mm")
        return value

    @model_validator(mode="after")
    def _home_beyond_the_soft_limits(self) -> StageBlock:
        if not self.homes:
            return self
        low, high = self.soft_limits_mm
        far = high if self.home_sign > 0 else low
        if self.home_sign * (self.home_reading_mm - far) < 0:
            raise ValueError(self._home_inside_the_soft_limits(far))
        return self

    def _home_inside_the_soft_limits(self, far_mm: float) -> str:
        side = "at or above" if self.home_sign > 0 else "at or below"
        return (
            f"home_position_mm: expected a home position {side} the soft limit {far_mm} mm "
            f"(home_direction {self.home_direction!r}: the sensor visits only positions "
            f"between the mask and home), got {self.home_position_mm}"
        )

    @property
    def homes(self) -> bool:
        """Whether the stage has a homing cycle (a GRBL stage with `homing = "none"` has not)."""
        return True

    @property
    def home_sign(self) -> int:
        """+1 when the homing cycle travels toward larger stage readings, −1 otherwise."""
        return 1 if self.home_direction == "positive" else -1

    @property
    def home_reading_mm(self) -> float:
        """The stage reading once homed (after the pull-off)."""
        if self.home_position_mm is not None:
            return self.home_position_mm
        low, high = self.soft_limits_mm
        far = high if self.home_sign > 0 else low
        return far + self.home_sign * self.homing_pulloff_mm

    @property
    def switch_reading_mm(self) -> float:
        """The stage reading of the home switch: one pull-off beyond home."""
        return self.home_reading_mm + self.home_sign * self.homing_pulloff_mm

    @property
    def step_mm(self) -> float | None:
        """The controller's position resolution in mm, when the stage has one."""
        return None

    def quantize_mm(self, reading_mm: float) -> float:
        """The stage reading the controller actually reaches for a target (here: the target)."""
        return reading_mm

    @property
    def step_grid(self) -> StepGrid:
        """The stage's step grid (DESIGN.md §4); without one, frames keep their read-back."""
        return StepGrid()

    @property
    def is_sim(self) -> bool:
        """True when the profile asks for the emulated controller."""
        return False

    @property
    def device_label(self) -> str:
        """How a message names the device: its port, else its kind."""
        return f"kind {self.kind!r}"

    def check_homing_side(self, geometry: GeometrySettings) -> None:
        """Refuse (ValueError naming the key) a homing cycle that travels toward the mask:
        from an unknown position it could reach it before any switch."""
        if self.homes and self.home_sign * geometry.gap_per_stage_mm < 0:
            away = "positive" if geometry.gap_per_stage_mm > 0 else "negative"
            raise ValueError(
                f"stage.home_direction: {self.home_direction!r} homes toward the mask "
                f"(geometry.gap_per_stage_mm = {geometry.gap_per_stage_mm:g}), so a homing cycle "
                f"from an unknown position could reach it; expected {away!r}, away from the mask"
            )

    def stated_motion(self) -> tuple[tuple[float, str] | None, tuple[float, str] | None]:
        """The top speed (mm/s) and acceleration (mm/s²) the controller is stated to have in
        the profile, each with the key that states it; None where the profile states none."""
        return None, None

    def _require_for_bench(self, *names: str) -> None:
        missing = [name for name in names if name not in self.model_fields_set]
        if self.is_sim or not missing:
            return
        also = f" (also required: {', '.join(missing[1:])})" if missing[1:] else ""
        raise ValueError(
            f"{missing[0]}: required for a real stage ({self.device_label}); write it in the "
            f"profile, it has no safe default{also}"
        )


class _SerialPort(Settings):
    """The keys of a controller on a serial port (first in a serial stage block)."""

    port: Text = SIM_PORT
    port_url: Bool = False
    baudrate: Annotated[PositiveInt, Field(le=100_000_000)] = 115200

    @field_validator("port", "baudrate", mode="before")
    @classmethod
    def _no_placeholder_port(cls, value: Any) -> Any:
        return reject_placeholder(value)

    @model_validator(mode="after")
    def _port_is_a_device(self) -> _SerialPort:
        try:
            check_port(self.port, self.port_url)
        except ValueError as exc:
            raise ValueError(f"port: {exc}") from None
        return self


class SerialStageBlock(StageBlock, _SerialPort):
    """A stage block whose controller is on a serial port: `port`, `port_url` and `baudrate`
    (see the module docstring)."""

    @property
    def is_sim(self) -> bool:
        """True when the profile asks for the emulated controller."""
        return self.port == SIM_PORT

    @property
    def device_label(self) -> str:
        """How a message names the device: its port."""
        return f"port {self.port!r}"


class GrblStage(SerialStageBlock):
    """A GRBL 1.1 controller driving one axis.

    `steps_per_mm` is checked against the controller's `$100`-`$102` on connect (the default is
    the simulated rig's; a real stage must state it). `controller_settings` lists further `$`
    settings the rig's controller holds, as `"$22" = 1`: the driver refuses a controller that
    differs, and the emulator (`port = "sim"`) starts with them. Stage readings map to GRBL's
    machine position by an offset fixed by the homing settings (DESIGN.md §6).

    `homing` is "cycle" (a homing switch, `$22=1`) or "none" (no switch, `$22=0`: readings are
    MPos, relative to the carriage at the controller's last power-up or reset); with "none",
    `acquire_without_homing = true` lets `zcam acquire` run on such readings.
    """

    kind: Literal["grbl"] = "grbl"
    axis: Literal["X", "Y", "Z"] = "Z"
    steps_per_mm: PositiveFloat = 800.0
    controller_settings: dict[str, Finite] = Field(default_factory=dict)
    homing: Literal["cycle", "none"] = "cycle"
    acquire_without_homing: Bool = False

    @field_validator("axis", "steps_per_mm", mode="before")
    @classmethod
    def _no_placeholder_grbl(cls, value: Any) -> Any:
        return reject_placeholder(value)

    @field_validator("controller_settings")
    @classmethod
    def _setting_numbers(cls, settings: dict[str, float]) -> dict[str, float]:
        for key, value in settings.items():
            if not (key.startswith("$") and key[1:].isdigit()):
                raise ValueError(f'expected keys like "$22" (a GRBL setting number), got {key!r}')
            if not math.isfinite(value) or value < 0:
                raise ValueError(f"{key}: expected a finite value >= 0, got {value}")
        return settings

    @model_validator(mode="after")
    def _bench_fields(self) -> GrblStage:
        homing_keys = _HOMING_KEYS if self.homes else ()
        self._require_for_bench("soft_limits_mm", "steps_per_mm", *homing_keys)
        return self

    @model_validator(mode="after")
    def _homing_consistent(self) -> GrblStage:
        if self.acquire_without_homing and self.homes:
            raise ValueError(
                'acquire_without_homing: only with homing = "none" (a stage with a homing '
                "cycle is homed before it acquires: zcam acquire --home)"
            )
        numbered = self.controller_settings_by_number()
        homing_setting = numbered.get(22)
        if homing_setting is not None and bool(homing_setting) != self.homes:
            raise ValueError(
                f'controller_settings: $22={homing_setting:g} contradicts homing = "{self.homing}" '
                f"(a homing cycle needs $22=1; none needs $22=0)"
            )
        if not self.homes and numbered.get(20):
            raise ValueError(
                "controller_settings: $20=1 (soft limits) needs homing ($22=1), which homing = "
                '"none" rules out; GRBL refuses it (error:10)'
            )
        return self

    @property
    def homes(self) -> bool:
        """Whether the stage has a homing cycle (`homing = "cycle"`)."""
        return self.homing != NO_HOMING

    @property
    def reference_reading_mm(self) -> float:
        """The reading of the step grid's origin: home with a homing cycle, else the carriage
        at the controller's last power-up or reset (reading 0, MPos 0)."""
        return self.home_reading_mm if self.homes else 0.0

    @model_validator(mode="after")
    def _consistent_with_the_controller(self) -> GrblStage:
        step_mm = 1.0 / self.steps_per_mm
        if self.position_tolerance_mm < step_mm * (1 - 1e-9):
            raise ValueError(
                f"position_tolerance_mm: expected at least one step (1 / steps_per_mm = "
                f"{step_mm:.6g} mm): GRBL positions in whole steps, got {self.position_tolerance_mm}"
            )
        derived = self.derived_controller_settings()
        for number, value in self.controller_settings_by_number().items():
            if number == 22:
                continue  # _homing_consistent names the homing key
            if number == 23 and 23 in derived:
                bit = 1 << self.axis_index
                if (int(value) & bit) != (int(derived[23]) & bit):
                    raise ValueError(
                        f"controller_settings: $23={value:g} homes the {self.axis} axis the other "
                        f"way from home_direction {self.home_direction!r}"
                    )
            elif number in derived and abs(value - derived[number]) > 1e-9 * max(1.0, value):
                raise ValueError(
                    f"controller_settings: ${number}={value:g} contradicts the profile, which "
                    f"gives ${number}={derived[number]:g}"
                )
        return self

    @property
    def axis_index(self) -> int:
        """0, 1, 2 for X, Y, Z."""
        return "XYZ".index(self.axis)

    def controller_settings_by_number(self) -> dict[int, float]:
        """`controller_settings` keyed by setting number."""
        return {int(key[1:]): value for key, value in self.controller_settings.items()}

    def derived_controller_settings(self) -> dict[int, float]:
        """The `$` settings the profile's own keys fix: steps per mm, and with a homing cycle
        homing enabled ($22=1), the pull-off and the homing direction bit of the axis ($23
        holds one bit per axis, set for homing toward negative); without one, homing disabled."""
        i = self.axis_index
        if not self.homes:
            return {100 + i: self.steps_per_mm, 22: 0.0}
        return {
            100 + i: self.steps_per_mm,
            22: 1.0,
            27: self.homing_pulloff_mm,
            23: (1 << i) if self.home_sign < 0 else 0,
        }

    @property
    def step_mm(self) -> float:
        """One motor step, in mm."""
        return 1.0 / self.steps_per_mm

    @property
    def step_grid(self) -> StepGrid:
        """`steps_per_mm`, with MPos reported to 3 decimals."""
        return StepGrid(self.steps_per_mm, GRBL_READBACK_MM)

    def stated_motion(self) -> tuple[tuple[float, str] | None, tuple[float, str] | None]:
        """The axis's `$11x` (mm/min, as mm/s) and `$12x` (mm/s²) where
        `[stage.controller_settings]` states them: GRBL caps every feed at its `$11x` and
        accelerates at its `$12x` whatever the profile says."""
        stated = self.controller_settings_by_number()
        rate, accel = 110 + self.axis_index, 120 + self.axis_index
        return (
            (stated[rate] / 60.0, f'stage.controller_settings "${rate}"')
            if rate in stated
            else None,
            (stated[accel], f'stage.controller_settings "${accel}"') if accel in stated else None,
        )

    def quantize_mm(self, reading_mm: float) -> float:
        """The reading GRBL reaches for a target: whole steps from home (or from the power-up
        position without homing), half away from zero."""
        origin = self.reference_reading_mm
        steps = round_half_away((reading_mm - origin) * self.steps_per_mm)
        return origin + steps / self.steps_per_mm


class ZaberStage(SerialStageBlock):
    """A Zaber stage speaking the ASCII protocol.

    `microsteps_per_mm` converts positions (Zaber devices count microsteps; a 0.047625 µm
    microstep gives 20997.375 per mm). `allow_unhomed` permits absolute moves while the device
    reports `WR` (no reference position); leave it off unless the stage cannot home.
    `message_ids` numbers every command (0-99) and takes only the reply that echoes its number,
    so a late reply is never read as the answer to the next command; `checksums` ends every
    command in an LRC checksum and refuses a reply without a matching one (the device answers
    a checksummed command with one; if yours does not, `set comm.checksum 1` on it). Both are
    off by default, as the bench has run.
    """

    fixed_home_direction: ClassVar[bool] = True

    kind: Literal["zaber"] = "zaber"
    home_direction: Literal["positive", "negative"] = "negative"
    address: Annotated[Int, Field(ge=1, le=99)] = 1
    axis_number: Annotated[Int, Field(ge=1, le=9)] = 1
    microsteps_per_mm: PositiveFloat = 20997.375
    poll_interval_s: PositiveSeconds = 0.005
    allow_unhomed: Bool = False
    message_ids: Bool = False
    checksums: Bool = False

    @field_validator("address", "axis_number", "microsteps_per_mm", mode="before")
    @classmethod
    def _no_placeholder_zaber(cls, value: Any) -> Any:
        return reject_placeholder(value)

    @field_validator("home_direction")
    @classmethod
    def _homes_to_the_low_end(cls, value: str) -> str:
        if value != "negative":
            raise ValueError(
                f"expected 'negative': a Zaber axis homes to its home sensor at the low end of "
                f"its travel and then reads 0, got {value!r}"
            )
        return value

    @field_validator("home_position_mm")
    @classmethod
    def _reads_zero_once_homed(cls, value: float | None) -> float | None:
        if value is not None and value != 0.0:
            raise ValueError(
                f"expected 0.0 (or leave it out): a Zaber axis reads 0 once homed, got {value}"
            )
        return value

    @model_validator(mode="after")
    def _bench_fields(self) -> ZaberStage:
        self._require_for_bench("soft_limits_mm", "microsteps_per_mm")
        return self

    @property
    def home_reading_mm(self) -> float:
        """0: the device's home sensor, the low end of its travel."""
        return 0.0

    @property
    def step_grid(self) -> StepGrid:
        """`microsteps_per_mm`; `get pos` reports whole microsteps."""
        return StepGrid(self.microsteps_per_mm, 1.0 / self.microsteps_per_mm)

    def check_homing_side(self, geometry: GeometrySettings) -> None:
        """A Zaber axis whose readings grow away from the mask homes toward it, to its home
        sensor at the low end of its travel: no carriage position comes closer than the
        sensor's, which must keep the gap."""
        if geometry.gap_per_stage_mm < 0:
            super().check_homing_side(geometry)
            return
        switch_mm = self.switch_reading_mm
        gap_mm = geometry.gap_mm(switch_mm)
        if not gap_mm >= geometry.min_safe_gap_mm:
            raise ValueError(
                f"geometry.gap_at_stage_zero_mm: a Zaber axis homes toward the mask here "
                f"(geometry.gap_per_stage_mm = {geometry.gap_per_stage_mm:g}), to its home sensor "
                f"at stage reading {switch_mm:g} mm, where the gap is {gap_mm:.4g} mm, below "
                f"geometry.min_safe_gap_mm ({geometry.min_safe_gap_mm} mm); mount the stage so "
                f"that home is away from the mask (gap_per_stage_mm = -1)"
            )

    def _home_inside_the_soft_limits(self, far_mm: float) -> str:
        return (
            f"soft_limits_mm: expected soft limits at or above 0 mm (a Zaber axis homes to "
            f"reading 0, the low end of its travel), got [{far_mm}, {self.soft_limits_mm[1]}]"
        )


class MicroManagerStage(StageBlock):
    """The Z stage (focus drive) of a Micro-Manager configuration through pymmcore-plus
    (`pip install 'zcam[micromanager]'`), with zcam's soft limits and safe gap enforced above
    MMCore's (rig.devices.stage.StageBase).

    `config_file` is the Micro-Manager `.cfg` (a lab's own, or one with Python devices for
    pymmcore-plus's UniMMCore), `micromanager_path` the folder of its device adapters (None:
    the one pymmcore-plus finds), `device` the stage's label (None: the configuration's
    Core-Focus). MMCore positions are µm; a stage reading is that position in mm. `homing =
    "device"` runs the device's own homing (MMCore's `home`), which must end at
    `home_position_mm` (stated for the device, as for any stage: it has no safe default);
    `"none"`: readings are relative to the device's own origin, and `zcam acquire` needs
    `acquire_without_homing = true`.
    """

    kind: Literal["micromanager"] = "micromanager"
    config_file: ProfilePath
    micromanager_path: ProfilePath | None = None
    device: Text | None = None
    homing: Literal["device", "none"] = "device"
    acquire_without_homing: Bool = False

    @field_validator("config_file", "micromanager_path", "device", mode="before")
    @classmethod
    def _filled_in(cls, value: Any) -> Any:
        return reject_placeholder(value)

    @model_validator(mode="after")
    def _bench_fields(self) -> MicroManagerStage:
        self._require_for_bench("soft_limits_mm", *(_HOMING_KEYS if self.homes else ()))
        return self

    @property
    def homes(self) -> bool:
        """Whether the device homes (`homing = "device"`)."""
        return self.homing != NO_HOMING

    @property
    def step_grid(self) -> StepGrid:
        """MMCore reads positions as µm floats: no step grid, a read-back of 1 nm."""
        return StepGrid(None, 1e-6)


def check_homing_geometry(
    stage: StageBlock, geometry: GeometrySettings, plan: PlanSettings
) -> None:
    """Refuse (ValueError naming the keys) a rig whose sensor could come within
    `geometry.min_safe_gap_mm` of the mask: soft limits too close, a homing cycle that travels
    toward the mask (`StageBlock.check_homing_side`: from an unknown position it could reach it
    before any switch), or a plan whose approach overshoots too close. The home position and
    the switch lie beyond the soft limits on the home side, so with homing away from the mask
    they are farther still."""
    safe_mm = geometry.min_safe_gap_mm
    for limit_mm in stage.soft_limits_mm:
        gap_mm = geometry.gap_mm(limit_mm)
        if not gap_mm >= safe_mm:
            raise ValueError(
                f"stage.soft_limits_mm: expected soft limits that keep the sensor at least "
                f"geometry.min_safe_gap_mm ({safe_mm} mm) behind the mask, but {limit_mm} mm gives "
                f"a gap of {gap_mm:.4g} mm through geometry"
            )
    stage.check_homing_side(geometry)
    nearest_mm = min(plan.gaps_mm) if plan.spacing == "explicit" else plan.gap_near_mm
    approach_mm = nearest_mm
    if plan.approach == "from_near":
        approach_mm -= abs(geometry.gap_per_stage_mm) * plan.overshoot_mm
    if not approach_mm >= safe_mm:
        raise ValueError(
            f"plan.overshoot_mm: the approach to the nearest gap ({nearest_mm} mm) comes to "
            f"{approach_mm:.4g} mm from the mask, below geometry.min_safe_gap_mm ({safe_mm} mm)"
        )


def default_sim_home_direction(profile: Any) -> Any:
    """A raw profile (dict) whose simulated GRBL stage states no `home_direction`, given the one
    away from the mask (the sign of `geometry.gap_per_stage_mm`); anything else unchanged. A real
    stage must state it (it has no safe default); a Zaber axis homes one way only."""
    if not isinstance(profile, dict):
        return profile
    stage, geometry = profile.get("stage"), profile.get("geometry", {})
    if not isinstance(stage, dict) or "home_direction" in stage:
        return profile
    backend = STAGE_BACKENDS.get(stage.get("kind", ""))
    if backend is None or backend.settings.fixed_home_direction or backend.emulator is None:
        return profile
    if stage.get("port", SIM_PORT) != SIM_PORT or not isinstance(geometry, dict):
        return profile
    gain = geometry.get("gap_per_stage_mm", 1.0)
    if not isinstance(gain, int | float) or isinstance(gain, bool) or gain == 0:
        return profile
    direction = "positive" if gain > 0 else "negative"
    return {**profile, "stage": {**stage, "home_direction": direction}}


class Capability(StrEnum):
    """An optional operation a stage backend's driver offers (a method of that name), which a
    command asks for by capability, never by kind."""

    UNLOCK = "unlock"
    """Clear an alarm lock without homing (GRBL `$X`); the position is then unverified."""
    RESUME = "resume"
    """End a feed hold (GRBL `~`), resuming any interrupted move; returns the state after."""
    NOTICE_UNASKED = "notice_unasked"
    """Read what the controller sent while no command ran (a service calls it between
    requests): True when a reset seen there lost the position."""


@dataclass(frozen=True)
class StageBackend:
    """One stage backend: everything zcam needs to know about it.

    `settings` is its block's model (its `step_grid` is the backend's step grid). `driver` is
    `module:Class`, a `rig.devices.stage.StageBase` called as `Class(settings, port=…,
    geometry=…)` (`port` only for a serial backend, and only to point it at an emulator's pty),
    imported only when a stage opens. `emulator` is `module:function`, called as
    `function(settings, faults, **options)` for the controller a block describes, or with
    `settings=None` for a stock controller (`zcam sim serve KIND`), returning an unstarted
    emulator on a pty; None when the backend has none. `serial`: its port is a serial device
    (a lock and a control socket while it is open, `zcam stage P serve`). `capabilities`: the
    optional operations its driver offers. `keeps_reference`: the device keeps its homing
    between connections (a Zaber's reference; a GRBL board forgets it when it resets).
    `unhomed_reason`: why such a device is not homed, said when a move is refused (a Zaber
    reports WR). `resets_on_open`: the controller may reset when its port opens (an Arduino's GRBL), so its
    emulator takes `auto_reset`. `simulated`: the stage is software only (no device moves), so
    the virtual camera may render at its read-back. `extra` and `sdk`: the optional dependency
    group that installs its library (`pip install 'zcam[EXTRA]'`) and the module it provides.
    """

    kind: str
    settings: type[StageBlock]
    driver: str
    emulator: str | None = None
    serial: bool = True
    capabilities: frozenset[Capability] = frozenset()
    keeps_reference: bool = False
    unhomed_reason: str = ""
    resets_on_open: bool = False
    simulated: bool = False
    extra: str | None = None
    sdk: str | None = None

    def offers(self, capability: Capability) -> bool:
        """Whether the backend's driver offers `capability`."""
        return capability in self.capabilities


STAGE_BACKENDS: Registry[StageBackend] = Registry("stage", StageBlock)
"""Every registered stage backend, by kind."""


def register_stage(backend: StageBackend) -> StageBackend:
    """Add (or replace) a stage backend; profiles accept its kind from then on."""
    if backend.serial != issubclass(backend.settings, SerialStageBlock):
        want = "a SerialStageBlock" if backend.serial else "a StageBlock without a port"
        raise InputError(
            f"stage backend {backend.kind!r}: serial = {backend.serial}, so its settings model "
            f"must be {want}"
        )
    if backend.emulator is not None and not backend.serial:
        raise InputError(
            f"stage backend {backend.kind!r}: an emulator serves a pty, so the backend is serial"
        )
    return STAGE_BACKENDS.register(backend)


def lacks(kind: str, capability: Capability) -> InputError:
    """The refusal of an operation the stage's backend does not offer, naming those that do."""
    offering = [b.kind for b in STAGE_BACKENDS.values() if b.offers(capability)]
    return InputError(
        f"stage.kind: {kind!r} has no {capability.value}; the stages that have it: "
        f"{', '.join(map(repr, offering)) or 'none'}"
    )


def stage_backend(kind: str) -> StageBackend:
    """The backend of a stage kind; InputError listing the registered kinds when unknown."""
    return STAGE_BACKENDS[kind]


for _backend in (
    StageBackend(
        "grbl",
        GrblStage,
        "zcam.rig.devices.grbl:GrblStageDriver",
        emulator="zcam.sim.emulators:grbl_emulator",
        capabilities=frozenset(Capability),
        resets_on_open=True,
    ),
    StageBackend(
        "zaber",
        ZaberStage,
        "zcam.rig.devices.zaber:ZaberStageDriver",
        emulator="zcam.sim.emulators:zaber_emulator",
        keeps_reference=True,
        unhomed_reason="the device reports WR: no reference position since it powered up",
    ),
    StageBackend(
        "micromanager",
        MicroManagerStage,
        "zcam.rig.devices.micromanager_stage:MicroManagerStageDriver",
        serial=False,
        unhomed_reason="this command's core has not homed the device",
        extra="micromanager",
        sdk="pymmcore_plus",
    ),
):
    register_stage(_backend)
