"""The stage interface every axial-stage driver implements.

Positions are stage readings in mm (what the controller reports); the profile's geometry maps
them to gaps (DESIGN.md §4). `move_to` returns only after completion (DESIGN.md §6): the
controller reports that motion has finished, the read-back position is within tolerance, and
the settle time has passed. A serial "ok" only means "queued".

Homing is a move too, and is limit-checked before it starts (`check_homing_move`): the cycle
travels in the profile's `home_direction` to the switch one pull-off beyond `home_position_mm`,
and both lie at or beyond the soft limits on that side. Started from anywhere in the soft range it
therefore only moves away from the range's other end (the mask's side, which the profile checks
through its geometry, config.stage.check_homing_geometry).

A reading is only as good as its reference (`REFERENCES`; DESIGN.md §6): a homing cycle since the
controller's last reset (`homed`), none for a stage without homing (`power-up`: relative to the
carriage when the controller last powered up or reset), the user's `$X` (`unverified`), or
nothing (`none`: moves refused). Every status line names it; `zcam acquire` takes a stage without
homing only when its profile confirms it (`check_acquire_reference`).
"""

from __future__ import annotations

import os
import re
from typing import TYPE_CHECKING, Protocol, runtime_checkable

from zcam.config.camera import camera_backend
from zcam.config.errors import InputError
from zcam.rig.errors import StageLimit, StageNotHomed

if TYPE_CHECKING:
    from zcam.config.stage import StageSettings


def check_soft_limits(
    device: str, command: str, position_mm: float, soft_limits_mm: tuple[float, float]
) -> None:
    """Refuse (StageLimit) a target outside the soft limits, NaN included; never clip it."""
    low, high = soft_limits_mm
    if not low <= position_mm <= high:
        raise StageLimit(
            device,
            command,
            detail=f"target {position_mm} mm outside the soft limits [{low}, {high}] mm",
        )


def check_homing_move(
    device: str, command: str, settings: StageSettings, direction: int | None = None
) -> None:
    """Refuse (StageLimit) a homing cycle that could cross the soft range toward its far side.

    `direction` is the way the controller will actually home (+1 toward larger readings, −1
    toward smaller), when it differs from what the profile says or is read from the controller;
    by default the profile's `home_direction`.
    """
    sign = settings.home_sign if direction is None else direction
    low, high = settings.soft_limits_mm
    far_mm = high if sign > 0 else low
    home_mm = settings.home_reading_mm
    switch_mm = home_mm + sign * settings.homing_pulloff_mm
    way = "positive" if sign > 0 else "negative"
    if sign != settings.home_sign:
        raise StageLimit(
            device,
            command,
            detail=f"homing runs toward {way} readings, but the profile's home_direction is "
            f"{settings.home_direction!r}: the cycle would cross the soft limits [{low}, {high}] mm",
        )
    if not (sign * (home_mm - far_mm) >= 0 and sign * (switch_mm - home_mm) > 0):
        raise StageLimit(
            device,
            command,
            detail=f"homing toward {way} readings ends at {home_mm} mm (switch at {switch_mm} mm), "
            f"not beyond the soft limits [{low}, {high}] mm on that side",
        )


REFERENCES: dict[str, str] = {
    "homed": "homed since the controller's last reset",
    "unverified": "unlocked without homing ($X): the position is not verified",
    "power-up": "no homing: readings are relative to where the carriage was when the "
    "controller last powered up or reset",
    "none": "not homed since the controller's last reset: moves are refused",
}
"""What a stage reading is relative to, by the drivers' `reference` word."""


def describe_reference(reference: str) -> str:
    """The status line's `reference` value: the word and what it means."""
    meaning = REFERENCES.get(reference)
    return f"{reference} ({meaning})" if meaning else reference


def not_homed(stage: object, settings: StageSettings) -> StageNotHomed:
    """The refusal of a move or an acquisition on a stage that must be homed first, naming
    the command-line flag (the same from `zcam stage … move` and `zcam acquire`), and what
    keeps a homing for the next command on this kind of rig: `serve` for a GRBL board (which
    resets when its port opens, and forgets between connections a homing it did not lose), a
    fresh emulator per command for `port = "sim"`, and the device's own reference on a Zaber
    (which has no `unlock`)."""
    served = bool(getattr(stage, "served", False))
    if settings.is_sim:
        why = 'port = "sim" starts a fresh emulator for every command, which powers up unhomed'
        keep = (
            f"to keep one homed controller between commands, run zcam sim serve {settings.kind} "
            "--profile PROFILE and put the pty it prints in stage.port"
        )
        last_resort = ""
    elif settings.kind == "zaber":
        why = "the device reports WR: no reference position since it powered up"
        keep = "zcam stage PROFILE home once: a Zaber keeps its reference between commands"
        last_resort = ""
    elif served:
        why = "its controller reset or alarmed since the service homed it, or it was never homed"
        keep = "zcam stage PROFILE home through the service"
        last_resort = "; zcam stage PROFILE unlock if it cannot home: its position is unverified"
    else:
        why = (
            "this command's connection has seen no homing cycle since the controller's last "
            "reset (an Arduino's GRBL resets whenever its port opens, and a homing done through "
            "an earlier command is not carried over)"
        )
        keep = (
            "start zcam stage PROFILE serve (in a terminal of its own) and home through it, so "
            "that the homing survives between commands"
        )
        last_resort = (
            " (through it, zcam stage PROFILE unlock if the stage cannot home: its position is "
            "then unverified)"
        )
    name = str(getattr(stage, "name", stage))
    return StageNotHomed(
        name, "move", detail=f"the stage is not homed ({why}); add --home, or {keep}{last_resort}"
    )


def reset_on_open(stage: object, settings: StageSettings) -> StageNotHomed:
    """The refusal of a `zcam stage … move` on a stage without homing whose controller reset
    as this command opened its port (an Arduino's GRBL does): its readings now count from
    wherever the carriage is, not from where an earlier command left it, so a move given as a
    reading would land relative to an unknown point."""
    where = (
        'port = "sim" starts a fresh emulator for every command'
        if settings.is_sim
        else "an Arduino's GRBL resets whenever its port opens"
    )
    return StageNotHomed(
        str(getattr(stage, "name", stage)),
        "move",
        detail=f'stage.homing = "none" and the controller reset as this command opened its port '
        f"({where}): its readings now count from wherever the carriage is, not from where an "
        "earlier command left it; move through zcam stage PROFILE serve, which keeps one "
        "reference (the carriage when it connected) while it runs",
    )


def check_acquire_reference(settings: StageSettings) -> None:
    """Refuse (InputError) an acquisition on a stage without homing unless its profile
    confirms it (`acquire_without_homing`): its readings count from wherever the carriage was
    when the controller last powered up or reset."""
    if settings.homes or getattr(settings, "acquire_without_homing", False):
        return
    raise InputError(
        'stage.homing: "none": its readings are relative to where the carriage was when the '
        "controller last powered up or reset (an Arduino resets whenever its port opens), not "
        "to a homing switch; set stage.acquire_without_homing = true to acquire on them anyway"
    )


_PTY = re.compile(r"^/dev/(pts/\d+|ttys\d+)$")


def is_pty(port: str) -> bool:
    """Whether a port is a pseudo-terminal (an emulator's, `zcam sim serve`), links resolved."""
    return bool(_PTY.match(os.path.realpath(port)))


def check_sim_camera(camera_kind: str, port: str) -> None:
    """Refuse a camera that renders at an emulator's position (the virtual camera) with a real
    stage: it needs `port = "sim"` or the pty of an emulator served by `zcam sim serve`."""
    renders = camera_backend(camera_kind).renders_at_stage
    if renders and port != "sim" and not is_pty(port):
        raise InputError(
            f"camera.kind: {camera_kind!r} renders at an emulated stage's position and needs "
            f"stage.port = 'sim' or the pty of zcam sim serve, got {port!r}"
        )


@runtime_checkable
class Stage(Protocol):
    """An axial stage. Errors are the `rig.errors.StageError` family."""

    name: str
    soft_limits_mm: tuple[float, float]

    @property
    def firmware(self) -> str:
        """Firmware identification read during `connect` (banner, build info, device id)."""
        ...

    def connect(self) -> None:
        """Open the port, handshake, identify and check the firmware version."""
        ...

    def home(self) -> None:
        """Run the homing cycle and wait for it to finish."""
        ...

    def move_to(self, position_mm: float, settle_s: float = 0.0) -> float:
        """Move to an absolute reading inside the soft limits; return the read-back position."""
        ...

    def position(self) -> float:
        """The controller's current reading in mm."""
        ...

    def stop(self) -> None:
        """Stop motion now (decelerating), keeping the position."""
        ...

    def emergency_stop(self) -> None:
        """Stop at once, whatever it costs the position."""
        ...

    def close(self) -> None:
        """Release the port. Safe to call twice."""
        ...
