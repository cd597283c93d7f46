"""Stage control from Python (`zcam.open_stage`): what `zcam stage PROFILE …` does, as a library.

    import zcam

    with zcam.open_stage("rig.toml") as stage:     # connects; closes (releasing the port) on exit
        stage.home()
        stage.move_to(7.5)                         # a stage reading, mm
        stage.move_to_gap(20.0)                    # a gap, mm, through the profile's geometry
        print(stage.status().report())
        stage.stop()

`open_stage(profile)` returns a `StageControl`, not yet connected. Every target is checked
against the stage's soft limits before the port is even opened (`target_mm`: InputError, nothing
sent), and a move follows the rules of DESIGN.md §6 exactly as the command line does: a stage
that needs homing refuses it (`StageNotHomed`, naming `home=True` and what keeps a homing
between commands on that rig) unless `home=True` homes it first, a stage without homing whose
controller reset as this connection opened refuses a move given as a reading, and an interrupt
(Ctrl-C) during a move stops the stage before it is let through. The optional operations of a
stage (`unlock`, `resume`) are asked for by capability: a backend that does not offer one is
refused in one line naming the kinds that do. `status()` is a `StageStatus`, whose `report()`
is the command line's report (position, gap, the reading's reference, state, soft limits).

A serial port has one owner at a time (rig.devices.service): `stop_stage(profile)` stops the
stage through whatever command owns its port (or opens it and stops it), `serve_stage` holds the
port and serves every other command until released, and `release_stage` ends a running
service. Progress of a service goes to the `say` callback, one line per request.
"""

from __future__ import annotations

import signal
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from zcam.config.arguments import as_path
from zcam.config.errors import InputError
from zcam.config.stage import Capability, SerialStageBlock, lacks, stage_backend
from zcam.rig.errors import PortBusy, StageError, StageRejected

if TYPE_CHECKING:
    from zcam.config.profile import Profile
    from zcam.rig.devices.factory import OpenedStage

RELEASE_WAIT_S = 30.0
"""How long `release_stage` waits for the service to give the port back."""
WATCH_INTERVAL_S = 0.2
"""How often a service reads what its controller sent unasked."""


def _profile(source: Profile | str | Path) -> Profile:
    from zcam.config.profile import Profile, load_profile

    if isinstance(source, Profile):
        return source
    return load_profile(as_path("profile", source, "a bundled profile's name or a profile file"))


@dataclass(frozen=True)
class StageStatus:
    """What a stage says about itself: `position_mm` (None while the controller cannot say,
    moving or held) and its `gap_mm`, the reading's `reference` (rig.devices.stage.REFERENCES),
    the controller's state and a note about it (empty where the device has none)."""

    stage: str
    firmware: str
    position_mm: float | None
    gap_mm: float | None
    reference: str
    soft_limits_mm: tuple[float, float]
    needs_homing: bool
    state: str = ""
    note: str = ""

    def report(self, **extra: Any) -> dict[str, Any]:
        """The command line's report: JSON-ready, in the order it prints."""
        from zcam.rig.devices.stage import describe_reference

        report: dict[str, Any] = {"stage": self.stage, "firmware": self.firmware}
        if self.state:
            report["state"] = self.state
        if self.note:
            report["note"] = self.note
        if self.position_mm is not None:
            report["position_mm"] = self.position_mm
            report["gap_mm"] = self.gap_mm
        if self.reference:
            report["reference"] = describe_reference(self.reference)
        report["soft_limits_mm"] = list(self.soft_limits_mm)
        return report | extra


class StageControl:
    """The profile's stage, for a caller that moves it (see the module docstring)."""

    def __init__(self, profile: Profile) -> None:
        self.profile = profile
        self.backend = stage_backend(profile.stage.kind)
        self._stage: OpenedStage | None = None

    def __enter__(self) -> StageControl:
        self.connect()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def stage(self) -> OpenedStage:
        """The connected stage (the driver, its emulator's, an owned port's or a service's)."""
        if self._stage is None:
            raise StageError(self.profile.stage.kind, "open", detail="the stage is not connected")
        return self._stage

    def connect(self) -> None:
        """Open the stage (the emulator for `port = "sim"`; through the port-owning service
        when one runs) and connect it: PortBusy when another command holds the port."""
        from zcam.rig.devices.factory import open_stage as open_profile_stage

        stage = open_profile_stage(self.profile)
        stage.connect()
        self._stage = stage

    def close(self) -> None:
        """Disconnect (releasing the port). Safe to call twice."""
        stage, self._stage = self._stage, None
        if stage is not None:
            stage.close()

    def target_mm(self, value_mm: float, *, gap: bool = False) -> float:
        """The stage reading of a target given as a reading or (`gap=True`) a gap; InputError
        when it lies outside the soft limits (checked without the device)."""
        position_mm = self.profile.geometry.stage_mm(value_mm) if gap else value_mm
        low, high = self.profile.stage.soft_limits_mm
        if not low <= position_mm <= high:
            raise InputError(
                f"move: target {position_mm:.4f} mm: expected inside the stage soft limits "
                f"[{low}, {high}] mm"
            )
        return position_mm

    @property
    def needs_homing(self) -> bool:
        return bool(self.stage.needs_homing)

    def home(self) -> None:
        """Run the homing cycle."""
        self.stage.home()

    def move_to(self, position_mm: float, *, home: bool = False) -> float:
        """Move to a stage reading (after homing, with `home`) and return the read-back; the
        profile's settle time passes first. Ctrl-C stops the stage, then goes through."""
        from zcam.rig.devices.stage import not_homed, reset_on_open

        target_mm = self.target_mm(position_mm)
        stage = self.stage
        if home:
            stage.home()
        elif stage.needs_homing:
            raise not_homed(stage, self.profile.stage)
        elif getattr(_driver(stage), "reset_on_connect", False) and not self.profile.stage.homes:
            raise reset_on_open(stage, self.profile.stage)
        with _stopping_on_interrupt(stage):
            return float(stage.move_to(target_mm, self.profile.plan.settle_s))

    def move_to_gap(self, gap_mm: float, *, home: bool = False) -> float:
        """Move to the reading that gives `gap_mm` through the geometry; the read-back."""
        return self.move_to(self.target_mm(gap_mm, gap=True), home=home)

    def position(self) -> float | None:
        """The reading, or None while the controller cannot say (it is moving or held)."""
        try:
            return float(self.stage.position())
        except StageRejected:
            if getattr(_driver(self.stage), "identified", True):
                raise
            return None

    def status(self, position_mm: float | None = None) -> StageStatus:
        """What the stage says now (its reading, unless `position_mm` gives the one just read
        back)."""
        stage = self.stage
        driver = _driver(stage)
        if position_mm is None:
            position_mm = self.position()
        gap_mm = None if position_mm is None else self.profile.geometry.gap_mm(position_mm)
        return StageStatus(
            stage=stage.name,
            firmware=stage.firmware,
            position_mm=position_mm,
            gap_mm=gap_mm,
            reference=str(getattr(driver, "reference", "")),
            soft_limits_mm=self.profile.stage.soft_limits_mm,
            needs_homing=bool(stage.needs_homing),
            state=str(getattr(driver, "found_state", "")),
            note=str(getattr(driver, "state_note", "")),
        )

    def stop(self) -> None:
        """Stop motion, decelerating and keeping the position, from any state."""
        self.stage.stop()

    def offers(self, capability: Capability) -> bool:
        """Whether the stage's backend offers an optional operation."""
        return self.backend.offers(capability)

    def unlock(self) -> None:
        """Clear an alarm lock without homing (the position is then unverified)."""
        self._capable(Capability.UNLOCK).unlock()

    def resume(self) -> str:
        """End a feed hold, resuming any interrupted move; the state that follows."""
        return str(self._capable(Capability.RESUME).resume())

    @property
    def served(self) -> bool:
        """Whether the stage is reached through a port-owning service."""
        return bool(getattr(self.stage, "served", False))

    def _capable(self, capability: Capability) -> Any:
        if not self.offers(capability):
            raise lacks(self.profile.stage.kind, capability)
        stage = self.stage
        return stage if hasattr(stage, capability.value) else _driver(stage)


def _driver(stage: Any) -> Any:
    """The protocol driver behind an emulated stage (or the stage itself)."""
    return getattr(stage, "driver", stage)


@contextmanager
def _stopping_on_interrupt(stage: Any) -> Iterator[None]:
    """On Ctrl-C hold and stop the stage (a second Ctrl-C cannot cut the stop short, which is
    bounded by the deceleration time), then let the interrupt through."""
    try:
        yield
    except KeyboardInterrupt:
        previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
        try:
            stage.stop()
        finally:
            signal.signal(signal.SIGINT, previous)
        raise


def open_stage(profile: Profile | str | Path) -> StageControl:
    """The stage of a profile (a `Profile`, a bundled name or a file), not yet connected: a
    context manager that connects on entry and closes on exit (see the module docstring)."""
    return StageControl(_profile(profile))


def _serial_port(profile: Profile) -> str | None:
    """The stage's serial port, when its port is one that an owner holds (not "sim", not a
    URL, not a backend without a serial port)."""
    from zcam.rig.devices.ownership import is_owned_port

    settings = profile.stage
    if not isinstance(settings, SerialStageBlock) or not is_owned_port(settings.port):
        return None
    return settings.port


def stop_stage(profile: Profile | str | Path) -> dict[str, Any]:
    """Stop the profile's stage through whatever owns its port, or open it and stop it; the
    report of where it came to rest."""
    profile = _profile(profile)
    from zcam.rig.devices.ownership import holder

    port = _serial_port(profile)
    owner = holder(port) if port is not None else None
    if port is None or owner is None:
        with open_stage(profile) as control:
            control.stop()
            return control.status().report()
    from zcam.rig.devices.service import request_stop

    reply = request_stop(port, owner)
    state = reply.get("state", {})
    report: dict[str, Any] = {"stage": port, "stopped_through": owner.describe()}
    if found := state.get("found_state"):
        report["state"] = found
    if reference := state.get("reference"):
        from zcam.rig.devices.stage import describe_reference

        report["reference"] = describe_reference(reference)
    position_mm = reply.get("result", {}).get("position_mm")
    if position_mm is not None:
        report["position_mm"] = float(position_mm)
        report["gap_mm"] = profile.geometry.gap_mm(float(position_mm))
    return report


def serve_stage(
    profile: Profile | str | Path, say: Callable[[str], None], name: str = "PROFILE"
) -> bool:
    """Own the stage's serial port and serve every other command through it, saying one line
    per request, until released (`release_stage`, or SIGTERM): False; or interrupted
    (Ctrl-C): True. `name` spells the profile in the lines it says."""
    profile = _profile(profile)
    port = _serial_port(profile)
    if port is None:
        got = getattr(profile.stage, "port", f"a {profile.stage.kind} stage")
        raise InputError(
            f"stage.port: serve owns a serial device (/dev/ttyUSB0, a pty of zcam sim serve), "
            f"got {got!r}"
        )
    from zcam.rig.devices.factory import stage_driver
    from zcam.rig.devices.service import OwnedStage

    settings = profile.stage
    stage = OwnedStage(
        stage_driver(settings, geometry=profile.geometry), service=True, on_request=say
    )
    previous = signal.signal(signal.SIGTERM, lambda *_: stage.released.set())
    interrupted = False
    try:
        stage.connect()
        homing = "; not homed" if stage.needs_homing else ""
        say(
            f"serving {port} ({stage.firmware or settings.kind}; "
            f"{stage.found_state or 'state unknown'}{homing}) on {stage.lock.socket}; Ctrl-C or "
            f"zcam stage {name} release to stop"
        )
        _watch(stage, say)
    except KeyboardInterrupt:
        interrupted = True
    finally:
        signal.signal(signal.SIGTERM, previous)
        stage.close()
    say(f"released {port}")
    return interrupted


def _watch(stage: Any, say: Callable[[str], None]) -> None:
    """Serve until released, reading between requests what the controller sends unasked: a
    reset (a brown-out, a DTR toggle, another program's ctrl-x) is said at once, and the stage
    is then unhomed until homed again."""
    trouble = ""
    while not stage.released.wait(WATCH_INTERVAL_S):
        try:
            lost = stage.watch()
        except StageError as exc:
            if str(exc) != trouble:
                trouble = str(exc)
                say(trouble)
            continue
        trouble = ""
        if lost:
            say(
                f"controller reset by itself: position lost, the stage is unhomed "
                f"({stage.found_state or 'state unknown'}); home it again before moving"
            )


def release_stage(profile: Profile | str | Path) -> str:
    """End a running service on the stage's port (PortBusy when a command that is not a
    service holds it); one line saying what happened."""
    profile = _profile(profile)
    from zcam.rig.devices.ownership import holder
    from zcam.rig.devices.service import request_release

    port = _serial_port(profile)
    owner = holder(port) if port is not None else None
    shown = port or getattr(profile.stage, "port", profile.stage.kind)
    if port is None or owner is None:
        return f"{shown}: not held"
    if not owner.service:
        raise PortBusy(port, owner.describe())
    request_release(port, owner)
    deadline = time.monotonic() + RELEASE_WAIT_S
    while holder(port) is not None and time.monotonic() < deadline:
        time.sleep(0.05)
    return f"{port}: released by {owner.describe()}"
