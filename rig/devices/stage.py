"""The stage interface every axial-stage driver implements, and the base class that owns its rules.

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

`StageBase` is the template every driver fills in (as python-microscope's `abc.py` does): its
public methods check the rules once for every stage, and a driver implements only its wire
protocol, the protected `_do_*` methods, in its device's units:

- `_do_connect()`, `_do_close()` (idempotent), `_do_position() -> mm`;
- `_do_move_to(target_mm) -> Reached`: move and wait for the end of motion; where the device
  says it is, where it was told to go (the target on its step grid) and the read-back's
  resolution;
- `_prepare_homing() -> direction` (the way the controller will home, ±1, as it reports it),
  `_do_home() -> Reached` (the cycle, and the reading it ends at);
- `_do_stop()`, `_do_emergency_stop()`;
- optionally `_motion_lock()` (held around a motion command's checks and the command, for a
  protocol that keeps its port for a whole move), `_ready_for_motion(command)` (read what the
  device sent unasked first: a reset's banner loses the position), `_locked()` (an alarm lock: moves
  refused until homed or unlocked), `_requires_reference()` (moves refused until homed, when
  true) and `_unhomed_error(command)` (the refusal in the protocol's words).

What the base checks, for every stage: a target inside the soft limits (NaN refused, never
clipped) and, when the stage knows the rig's geometry, one that keeps the sensor
`geometry.min_safe_gap_mm` behind the mask, both before any byte is sent (`StageLimit`); no
move from a position that no reference backs (`needs_homing`), before anything moves; a
homing cycle that cannot cross the soft limits, that ends at the home reading within the
tolerance, and after which the position is trusted (`reference`); a read-back within the
tolerance of the target (`StageAlarm`); the settle time; and the stop flag: `stop()` and
`emergency_stop()` hold it while they run, and a move or homing that starts then, or a driver
wait loop that checks it (`_check_stop`), ends at once ("interrupted by stop()"). The trust
state (`_homed`, `_unverified`, `_position_lost`) is the base's; a driver changes it through
`_lose_position` and `_unlock_unverified`.
"""

from __future__ import annotations

import abc
import contextlib
import os
import re
import threading
import time
from collections.abc import Iterator
from contextlib import AbstractContextManager
from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol, runtime_checkable

from zcam.config.camera import camera_backend
from zcam.config.errors import InputError
from zcam.config.stage import Capability, StageBlock, stage_backend
from zcam.rig.errors import StageAlarm, StageError, StageLimit, StageNotHomed, StageRejected

if TYPE_CHECKING:
    from zcam.config.optics import GeometrySettings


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


def check_safe_gap(
    device: str, command: str, position_mm: float, geometry: GeometrySettings
) -> None:
    """Refuse (StageLimit) a target whose gap, through the rig's geometry, is below
    `geometry.min_safe_gap_mm` (the profile's soft limits keep every target out of there)."""
    gap_mm = geometry.gap_mm(position_mm)
    if not gap_mm >= geometry.min_safe_gap_mm:
        raise StageLimit(
            device,
            command,
            detail=f"target {position_mm} mm gives a gap of {gap_mm:.4g} mm, below "
            f"geometry.min_safe_gap_mm ({geometry.min_safe_gap_mm} mm)",
        )


def check_homing_move(
    device: str, command: str, settings: StageBlock, direction: int | None = None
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


def not_homed(stage: object, settings: StageBlock) -> StageNotHomed:
    """The refusal of a move or an acquisition on a stage that must be homed first, naming
    the command-line flag (the same from `zcam stage … move` and `zcam acquire`), and what
    keeps a homing for the next command on this kind of rig: `serve` for a GRBL board (which
    resets when its port opens, and forgets between connections a homing it did not lose), a
    fresh emulator per command for `port = "sim"`, and the device's own reference on a backend
    that keeps it between connections (`StageBackend.keeps_reference`, a Zaber's); `unlock` is
    offered only where the backend has it."""
    served = bool(getattr(stage, "served", False))
    backend = stage_backend(settings.kind)
    unlock = backend.offers(Capability.UNLOCK)
    if settings.is_sim:
        why = 'port = "sim" starts a fresh emulator for every command, which powers up unhomed'
        keep = (
            f"to keep one homed controller between commands, run zcam sim serve {settings.kind} "
            "--profile PROFILE and put the pty it prints in stage.port"
        )
        last_resort = ""
    elif backend.keeps_reference:
        why = backend.unhomed_reason or "the device has no reference position since it powered up"
        keep = "zcam stage PROFILE home once: the device keeps its reference between commands"
        last_resort = ""
    elif served:
        why = "its controller reset or alarmed since the service homed it, or it was never homed"
        keep = "zcam stage PROFILE home through the service"
        last_resort = (
            "; zcam stage PROFILE unlock if it cannot home: its position is unverified"
            if unlock
            else ""
        )
    elif not backend.serial:
        why = backend.unhomed_reason or "no homing cycle has referenced its position"
        keep = "home it in the same command"
        last_resort = ""
    else:
        why = backend.unhomed_reason or (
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
            if unlock
            else ""
        )
    name = str(getattr(stage, "name", stage))
    return StageNotHomed(
        name, "move", detail=f"the stage is not homed ({why}); add --home, or {keep}{last_resort}"
    )


def reset_on_open(stage: object, settings: StageBlock) -> StageNotHomed:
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


def check_acquire_reference(settings: StageBlock) -> None:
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


def is_emulated(settings: StageBlock) -> bool:
    """Whether a stage block names no real device: `port = "sim"`, the pty of an emulator
    (`zcam sim serve`), or a backend that is software only (`StageBackend.simulated`)."""
    if settings.is_sim or stage_backend(settings.kind).simulated:
        return True
    port = getattr(settings, "port", None)
    return isinstance(port, str) and is_pty(port)


def check_sim_camera(camera_kind: str, settings: StageBlock) -> None:
    """Refuse a camera that renders at an emulator's position (the virtual camera) with a real
    stage: it needs `port = "sim"`, the pty of an emulator served by `zcam sim serve`, or a
    software-only stage."""
    if camera_backend(camera_kind).renders_at_stage and not is_emulated(settings):
        where = getattr(settings, "port", None)
        got = repr(where) if where is not None else f"kind {settings.kind!r}"
        raise InputError(
            f"camera.kind: {camera_kind!r} renders at an emulated stage's position and needs "
            f"stage.port = 'sim' or the pty of zcam sim serve, got {got}"
        )


class EmulatedController(Protocol):
    """A controller emulator behind a pseudo-terminal (sim.grbl, sim.zaber), as the factory
    starts it for `port = "sim"`: the driver talks to `port`; `carriage_mm()` is the true
    carriage travel from stage zero and `carriage_span_mm()` the range it has covered."""

    @property
    def port(self) -> str: ...

    def start(self) -> None: ...

    def stop(self) -> None: ...

    def carriage_mm(self) -> float: ...

    def carriage_span_mm(self) -> tuple[float, float]: ...


@runtime_checkable
class Stage(Protocol):
    """An axial stage. Errors are the `rig.errors.StageError` family."""

    name: str
    soft_limits_mm: tuple[float, float]

    @property
    def firmware(self) -> str:
        """Firmware identification read during `connect` (banner, build info, device id)."""
        ...

    @property
    def needs_homing(self) -> bool:
        """Whether moves are refused until the stage is homed."""
        ...

    @property
    def reference(self) -> str:
        """What a reading is relative to (`REFERENCES`)."""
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


@dataclass(frozen=True)
class Reached:
    """Where a motion ended, as a driver's `_do_move_to` or `_do_home` reports it: the reading
    (mm), the target the device was told (on its step grid; None for a homing cycle), the
    read-back's resolution (half its last digit, mm), the command that moved it and the
    device's own words for the position (`MPos -4.0000`, `pos 104987`)."""

    readback_mm: float
    target_mm: float | None = None
    resolution_mm: float = 0.0
    command: str = "move"
    device_position: str = ""


STOPPED = "interrupted by stop()"


class StageBase(abc.ABC):
    """The template of every stage driver (see the module docstring): public methods that
    check the rules, protected `_do_*` methods that speak the protocol.

    `settings` is the stage block; `geometry`, when given, makes every move also keep the
    sensor `geometry.min_safe_gap_mm` behind the mask. `HOME_COMMAND` names the homing
    command in errors, `HOMING_HINT` what to check when homing ends elsewhere than home.
    """

    HOME_COMMAND = "home"
    HOMING_HINT = "check the device's homing settings"

    def __init__(
        self, settings: StageBlock, name: str, geometry: GeometrySettings | None = None
    ) -> None:
        self.settings = settings
        self.name = name
        self.geometry = geometry
        self.soft_limits_mm: tuple[float, float] = settings.soft_limits_mm
        self.found_state = ""
        self.state_note = ""
        self.reset_on_connect = False
        self._homed = False
        self._unverified = False
        self._position_lost = False
        self._stop_requested = threading.Event()

    # what the device is and how far its position is trusted

    @property
    def firmware(self) -> str:
        """Firmware identification read during `connect` (banner, build info, device id)."""
        return ""

    @property
    def identified(self) -> bool:
        """Whether the device has been identified (a controller busy on connect is not yet)."""
        return True

    @property
    def needs_homing(self) -> bool:
        """True while moves are refused for want of a reference: the position was lost (a
        reset), the controller is locked (an alarm), or the stage must be homed and no homing
        (nor the user's unlock) has referenced it since it connected."""
        if self._position_lost or self._locked():
            return True
        return self._requires_reference() and not (self._homed or self._unverified)

    @property
    def reference(self) -> str:
        """What a reading is relative to (`REFERENCES`): `homed`, `unverified` (unlocked
        without homing), `power-up` (a stage that moves without homing) or `none`."""
        if self.needs_homing:
            return "none"
        if self._homed:
            return "homed"
        return "power-up" if not self._requires_reference() else "unverified"

    def __enter__(self) -> StageBase:
        self.connect()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # the public methods: the rules, then the protocol

    def connect(self) -> None:
        """Open the port, handshake, identify and check the firmware; nothing is trusted yet."""
        self._homed = self._unverified = self._position_lost = False
        self._do_connect()

    def close(self) -> None:
        """Release the device. Safe to call twice."""
        self._do_close()

    def position(self) -> float:
        """The controller's current reading in mm."""
        return float(self._do_position())

    def move_to(self, position_mm: float, settle_s: float = 0.0) -> float:
        """Move to an absolute reading inside the soft limits; return the read-back (mm)."""
        self.check_target("move", position_mm)
        self._check_stop("move")
        with self._motion_lock():
            self._ready_for_motion("move")
            self._refuse_unhomed("move")
            reached = self._do_move_to(position_mm)
            self._check_reached(reached, position_mm)
        if settle_s > 0:
            time.sleep(settle_s)
        return reached.readback_mm

    def home(self) -> None:
        """Run the homing cycle and wait for it (checked first: it must not cross the soft
        limits); the position is trusted once it ends at the home reading. Refused for a stage
        without homing."""
        command = self.HOME_COMMAND
        if not self.settings.homes:
            raise StageRejected(
                self.name,
                command,
                detail='stage.homing = "none": this stage has no homing cycle (its readings are '
                "relative to the carriage at the controller's last power-up or reset)",
            )
        self._check_stop(command)
        with self._motion_lock():
            direction = self._prepare_homing()
            check_homing_move(self.name, command, self.settings, direction=direction)
            self._homed = False
            reached = self._do_home()
            home_mm = self.settings.home_reading_mm
            if abs(reached.readback_mm - home_mm) > self.settings.position_tolerance_mm:
                raise StageAlarm(
                    self.name,
                    command,
                    reached.device_position,
                    f"homing ended at reading {reached.readback_mm:.4f} mm, not at the home "
                    f"reading {home_mm} mm: {self.HOMING_HINT}",
                )
            self._homed, self._unverified, self._position_lost = True, False, False

    def stop(self) -> None:
        """Stop motion now (decelerating), keeping the position, from any state."""
        with self._stopping():
            self._do_stop()

    def emergency_stop(self) -> None:
        """Stop at once, whatever it costs the position."""
        with self._stopping():
            self._do_emergency_stop()

    # the rules, for the public methods and a driver's own loops

    def check_target(self, command: str, position_mm: float) -> None:
        """Refuse (StageLimit) a target outside the soft limits, or too near the mask."""
        check_soft_limits(self.name, command, position_mm, self.soft_limits_mm)
        if self.geometry is not None:
            check_safe_gap(self.name, command, position_mm, self.geometry)

    def _check_stop(self, command: str) -> None:
        """End a motion command (or a driver's wait) at once while a stop is under way: the
        stop clears its flag only once it is done, never the move."""
        if self._stop_requested.is_set():
            self._interrupted()
            raise StageError(self.name, command, detail=STOPPED)

    @contextlib.contextmanager
    def _stopping(self) -> Iterator[None]:
        """Hold the stop flag while a stop sequence runs."""
        self._stop_requested.set()
        try:
            yield
        finally:
            self._stop_requested.clear()

    def _refuse_unhomed(self, command: str) -> None:
        if self.needs_homing:
            raise self._unhomed_error(command)

    def _check_reached(self, reached: Reached, position_mm: float) -> None:
        target_mm = position_mm if reached.target_mm is None else reached.target_mm
        tolerance_mm = self.settings.position_tolerance_mm
        if abs(reached.readback_mm - target_mm) > tolerance_mm + reached.resolution_mm:
            raise StageAlarm(
                self.name,
                reached.command,
                reached.device_position,
                f"read back {reached.readback_mm:.4f} mm, commanded {target_mm:.4f} mm "
                f"(tolerance {tolerance_mm} mm)",
            )

    def _lose_position(self) -> None:
        """The controller reset or alarmed: nothing is trusted until it homes again."""
        self._position_lost, self._homed, self._unverified = True, False, False

    def _unlock_unverified(self) -> None:
        """The user unlocked the controller without homing: moves are allowed, the position
        unverified (unless a homing still backs it)."""
        self._position_lost = False
        self._unverified = not self._homed

    # what a driver may refine

    def _motion_lock(self) -> AbstractContextManager[object]:
        return contextlib.nullcontext()

    def _ready_for_motion(self, command: str) -> None:
        """Before a move's checks: read what the device sent unasked (a reset's banner loses
        the position) and refuse a state that allows no motion command (nothing by default)."""
        return None

    def _locked(self) -> bool:
        return False

    def _requires_reference(self) -> bool:
        return self.settings.homes

    def _unhomed_error(self, command: str) -> StageError:
        if self._position_lost:
            detail = "the controller reset and lost its position; home() first"
        else:
            detail = "not homed: no homing cycle has referenced its position; home() first"
        return StageNotHomed(self.name, command, detail=detail)

    def _interrupted(self) -> None:
        """A command ended by the stop flag (a protocol may have to resynchronise after it)."""
        return None

    # the protocol

    @abc.abstractmethod
    def _do_connect(self) -> None: ...

    @abc.abstractmethod
    def _do_close(self) -> None: ...

    @abc.abstractmethod
    def _do_position(self) -> float: ...

    @abc.abstractmethod
    def _do_move_to(self, target_mm: float) -> Reached: ...

    def _prepare_homing(self) -> int:
        """Ready the device for its homing cycle; the way it will home (+1, −1)."""
        return self.settings.home_sign

    @abc.abstractmethod
    def _do_home(self) -> Reached: ...

    @abc.abstractmethod
    def _do_stop(self) -> None: ...

    def _do_emergency_stop(self) -> None:
        self._do_stop()
