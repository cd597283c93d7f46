"""The stage contract: what every `rig.devices.stage.Stage` must do, whatever its wire protocol.

The subject is a `StageSubject`: `make()` builds a `StageRig`, a new stage not yet connected
(each check connects its own and closes it, however it ends), with what its harness can see
of the device beside the stage's own word: the true carriage position (`carriage_mm`, an
emulator's, in stage-reading mm) and the bytes the device has received (`received`). `settings`
is the stage block; `home` says whether the checks may run the homing cycle (a bench stage
homes only when its user asks). For the second tier, `inject(fault)` builds a rig whose first
move after connecting and homing meets the `StageFault` (None: the harness cannot).

Nothing in the first tier injects a fault or commands a target outside the soft limits (the
refused targets are refused before anything is sent), so it runs against any backend, a new
emulator, or the real stage on the bench (`zcam selftest`). Targets lie a quarter of the soft
range inside each limit.

Tier BASIC (`BASIC_CHECKS`):
- identity: a connected stage states its firmware, its soft limits and how far its reading is
  trusted (`reference`; `needs_homing` exactly when it is "none");
- capabilities: the driver offers every optional operation its backend declares;
- unhomed: a stage that needs homing refuses a move, nothing sent and nothing moved;
- soft_limits: a target past either soft limit, NaN or infinite is refused (`StageLimit`)
  before anything is sent, homed or not;
- homing: the homing cycle ends at the home reading, and the reading is then trusted;
- moves: each move returns at rest at its target, read back within the tolerance, and
  `position()` then agrees (and the carriage is there, where the harness sees it: an emulator
  with ideal mechanics);
- stop_at_rest: a stop at rest returns, keeps the position, and the stage moves again;
- stop_moving: a stop from another thread ends a move at rest between its start and target
  (or, caught too late, at the target), the reading kept, and the stage moves again; a move
  too quick to be caught is not applicable unless the subject says its moves can be caught
  (`catchable`);
- closed: closing twice is safe, and a closed stage gives its device back (a new one opens).

Tier FAULTS (`FAULT_CHECKS`), one per `StageFault`: a reply that never comes is a
`StageTimeout`, a garbled one a `StageRejected`, and after either the next move completes; a
pulled cable is a `StageDisconnected`, and so is every later command; a stalled move is a
`StageAlarm` with the carriage where it stopped; a controller that resets during a move
loses its position: that move fails, later ones are refused with nothing moving, and homing
recovers it.
"""

from __future__ import annotations

import enum
import math
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from zcam.config.stage import StageBlock, stage_backend
from zcam.rig.devices.contract import Check, ContractFailure, NotApplicable, Tier, require
from zcam.rig.devices.stage import REFERENCES, Stage
from zcam.rig.errors import (
    StageAlarm,
    StageDisconnected,
    StageError,
    StageLimit,
    StageRejected,
    StageTimeout,
)

if TYPE_CHECKING:
    from zcam.config.profile import Profile

MOVE_WAIT_S = 120.0
"""The longest a check waits for a stopped move to return."""
MOTION_SEEN_MM = 0.05
"""How far the carriage must have gone before a check takes a move as under way."""


class StageFault(enum.Enum):
    DROPPED = "dropped"
    CORRUPTED = "corrupted"
    DISCONNECTED = "disconnected"
    STALLED = "stalled"
    RESET = "reset"


@dataclass
class StageRig:
    """One stage, not connected, and what the harness sees of its device (see above).
    `release()` runs after the stage has closed (an emulator stops there)."""

    stage: Stage
    carriage_mm: Callable[[], float] | None = None
    received: Callable[[], bytes] | None = None
    release: Callable[[], None] = lambda: None


@dataclass(frozen=True)
class StageSubject:
    """A stage backend under test (see the module docstring). `stall_fraction` is how far a
    stalled move gets (sim.faults.Faults.stall_fraction)."""

    make: Callable[[], StageRig]
    settings: StageBlock
    home: bool = True
    catchable: bool = False
    inject: Callable[[StageFault], StageRig | None] | None = None
    stall_fraction: float = 0.5


@contextmanager
def connected(rig: StageRig) -> Iterator[StageRig]:
    """The rig's stage connected, closed (then released) on exit."""
    try:
        rig.stage.connect()
        yield rig
    finally:
        try:
            rig.stage.close()
        finally:
            rig.release()


def _targets_mm(settings: StageBlock) -> tuple[float, float, float]:
    """Three targets well inside the soft limits: a quarter in from each end, and the middle,
    rounded to 0.001 mm (stage readings a bench user would type)."""
    low, high = settings.soft_limits_mm
    quarter = (high - low) / 4
    return round(low + quarter, 3), round(high - quarter, 3), round((low + high) / 2, 3)


def _resolution_mm(settings: StageBlock) -> float:
    return settings.step_grid.readback_resolution_mm / 2


def _homed(subject: StageSubject, rig: StageRig) -> None:
    """Home the rig's stage when it needs it and the subject may; else not applicable."""
    if not rig.stage.needs_homing:
        return
    if not subject.home:
        raise NotApplicable("the stage needs homing and the check may not home it (--home)")
    rig.stage.home()


def _sent_nothing(rig: StageRig, before: bytes | None, rule: str) -> None:
    if rig.received is not None and before is not None:
        sent = rig.received()[len(before) :]
        require(sent == b"", rule, f"the device received {sent[:60]!r}")


def _at_rest(rig: StageRig, rule: str) -> None:
    """The carriage does not move across a position query (where the harness sees it)."""
    if rig.carriage_mm is None:
        return
    first = rig.carriage_mm()
    rig.stage.position()
    second = rig.carriage_mm()
    require(first == second, rule, f"the carriage moved from {first} to {second} mm")


def check_identity(subject: StageSubject) -> None:
    """A connected stage states its firmware, soft limits and the trust of its reading."""
    with connected(subject.make()) as rig:
        stage = rig.stage
        rule = "a connected stage states its firmware and how far its reading is trusted"
        require(isinstance(stage.firmware, str) and bool(stage.firmware), rule, "no firmware")
        limits = tuple(stage.soft_limits_mm)
        require(limits == tuple(subject.settings.soft_limits_mm), rule, f"soft limits {limits}")
        reference = str(getattr(stage, "reference", ""))
        require(reference in REFERENCES, rule, f"reference {reference!r}")
        needs_homing = stage.needs_homing
        require(
            needs_homing == (reference == "none"),
            rule,
            f"needs_homing {needs_homing} with reference {reference!r}",
        )


def check_capabilities(subject: StageSubject) -> None:
    """The driver offers every optional operation its backend declares."""
    backend = stage_backend(subject.settings.kind)
    if not backend.capabilities:
        raise NotApplicable(f"the {backend.kind} backend declares no optional operation")
    rig = subject.make()
    try:
        driver = getattr(rig.stage, "driver", rig.stage)
        missing = [c.value for c in backend.capabilities if not callable(getattr(driver, c, None))]
        require(not missing, "the driver offers what its backend declares", f"lacks {missing}")
    finally:
        rig.stage.close()
        rig.release()


def check_unhomed(subject: StageSubject) -> None:
    """A stage that needs homing refuses a move, nothing sent and nothing moved."""
    with connected(subject.make()) as rig:
        if not rig.stage.needs_homing:
            raise NotApplicable("the stage does not need homing here")
        rule = "a stage that needs homing refuses a move before anything moves"
        before = rig.received() if rig.received is not None else None
        carriage = rig.carriage_mm() if rig.carriage_mm is not None else None
        try:
            rig.stage.move_to(_targets_mm(subject.settings)[2])
        except StageLimit as error:
            raise ContractFailure(f"{rule}: refused as a soft limit ({error})") from error
        except StageError:
            pass
        else:
            raise ContractFailure(f"{rule}: the move was made")
        _sent_nothing(rig, before, rule)
        if carriage is not None and rig.carriage_mm is not None:
            require(rig.carriage_mm() == carriage, rule, "the carriage moved")


def check_soft_limits(subject: StageSubject) -> None:
    """A target past a soft limit, NaN or infinite is refused before anything is sent."""
    low, high = subject.settings.soft_limits_mm
    with connected(subject.make()) as rig:
        rule = "a target outside the soft limits is refused (StageLimit) before anything is sent"
        for target_mm in (low - 0.001, high + 0.001, math.nan, math.inf, -math.inf):
            before = rig.received() if rig.received is not None else None
            try:
                rig.stage.move_to(target_mm)
            except StageLimit:
                pass
            except Exception as error:
                raise ContractFailure(
                    f"{rule}: {target_mm} mm raised {type(error).__name__}: {error}"
                ) from error
            else:
                raise ContractFailure(f"{rule}: {target_mm} mm was accepted")
            _sent_nothing(rig, before, rule)


def check_homing(subject: StageSubject) -> None:
    """Homing ends at the home reading, and the reading is then trusted."""
    settings = subject.settings
    if not settings.homes:
        raise NotApplicable("the stage has no homing cycle")
    if not subject.home:
        raise NotApplicable("the check may not home the stage (--home)")
    with connected(subject.make()) as rig:
        rig.stage.home()
        rule = "homing ends at the home reading, trusted"
        reference = str(getattr(rig.stage, "reference", ""))
        require(not rig.stage.needs_homing and reference == "homed", rule, f"{reference!r}")
        reading_mm = rig.stage.position()
        slack_mm = settings.position_tolerance_mm + _resolution_mm(settings)
        require(
            abs(reading_mm - settings.home_reading_mm) <= slack_mm,
            rule,
            f"reads {reading_mm} mm, home is {settings.home_reading_mm} mm",
        )
        _at_rest(rig, rule)


def check_moves(subject: StageSubject) -> None:
    """Each move returns at rest at its target, read back within the tolerance."""
    settings = subject.settings
    slack_mm = settings.position_tolerance_mm + _resolution_mm(settings)
    with connected(subject.make()) as rig:
        _homed(subject, rig)
        rule = "a move returns at rest at its target, read back within the tolerance"
        for target_mm in _targets_mm(settings):
            readback_mm = rig.stage.move_to(target_mm)
            wanted_mm = settings.quantize_mm(target_mm)
            require(
                abs(readback_mm - wanted_mm) <= slack_mm,
                rule,
                f"read back {readback_mm} mm for {target_mm} mm",
            )
            _at_rest(rig, rule)
            reading_mm = rig.stage.position()
            require(
                abs(reading_mm - readback_mm) <= 2 * _resolution_mm(settings) + 1e-9,
                "position() agrees with the move's read-back",
                f"{reading_mm} vs {readback_mm} mm",
            )
            if rig.carriage_mm is not None:
                carriage = rig.carriage_mm()
                require(
                    abs(carriage - readback_mm) <= slack_mm,
                    "the read-back is where the carriage is",
                    f"carriage at {carriage} mm, read back {readback_mm} mm",
                )


def check_stop_at_rest(subject: StageSubject) -> None:
    """A stop at rest returns, keeps the position, and the stage moves again."""
    settings = subject.settings
    slack_mm = settings.position_tolerance_mm + _resolution_mm(settings)
    near_mm, far_mm, _ = _targets_mm(settings)
    with connected(subject.make()) as rig:
        _homed(subject, rig)
        rig.stage.move_to(near_mm)
        rig.stage.stop()
        rule = "a stop at rest keeps the position"
        reading_mm = rig.stage.position()
        require(abs(reading_mm - near_mm) <= slack_mm, rule, f"reads {reading_mm} mm")
        readback_mm = rig.stage.move_to(far_mm)
        require(abs(readback_mm - far_mm) <= slack_mm, "the stage moves after a stop", "")


def check_stop_moving(subject: StageSubject) -> None:
    """A stop from another thread ends a move at rest, its reading kept, and it moves again."""
    settings = subject.settings
    slack_mm = settings.position_tolerance_mm + _resolution_mm(settings)
    start_mm, target_mm, _ = _targets_mm(settings)
    with connected(subject.make()) as rig:
        _homed(subject, rig)
        stage = rig.stage
        stage.move_to(start_mm)
        errors: list[BaseException] = []

        def move() -> None:
            try:
                stage.move_to(target_mm)
            except BaseException as error:
                errors.append(error)

        mover = threading.Thread(target=move, daemon=True)
        mover.start()
        _wait_for_motion(rig, mover, start_mm, target_mm, settings)
        if not mover.is_alive() and not subject.catchable:
            raise NotApplicable("the move ended before a stop could catch it (too quick here)")
        stage.stop()
        mover.join(MOVE_WAIT_S)
        rule = "a stop ends a move at rest, between its start and target, its reading kept"
        require(not mover.is_alive(), rule, f"the move still runs {MOVE_WAIT_S} s after the stop")
        _at_rest(rig, rule)
        reading_mm = stage.position()
        if errors:
            error = errors[0]
            require(isinstance(error, StageError), rule, f"the move raised {error!r}")
            require(
                min(start_mm, target_mm) - slack_mm
                <= reading_mm
                <= max(start_mm, target_mm) + slack_mm,
                rule,
                f"reads {reading_mm} mm after a move from {start_mm} to {target_mm} mm",
            )
        else:
            require(not subject.catchable, rule, "the move ran to its target")
            require(abs(reading_mm - target_mm) <= slack_mm, rule, f"reads {reading_mm} mm")
        resume_mm = round(reading_mm + math.copysign(0.02, start_mm - reading_mm), 3)
        readback_mm = stage.move_to(resume_mm)
        require(abs(readback_mm - resume_mm) <= slack_mm, "the stage moves after a stop", "")


def _wait_for_motion(
    rig: StageRig, mover: threading.Thread, start_mm: float, target_mm: float, settings: StageBlock
) -> None:
    """Until the carriage is under way (or the move has ended): seen through the harness, or,
    without one (a bench stage), a third of the move's time at the profile's speed."""
    if rig.carriage_mm is None:
        from zcam.rig.devices.timing import move_duration_s

        duration_s = move_duration_s(
            target_mm - start_mm, settings.max_speed_mm_s, settings.accel_mm_s2
        )
        mover.join(duration_s / 3)
        return
    origin = rig.carriage_mm()
    deadline = time.monotonic() + MOVE_WAIT_S
    while mover.is_alive() and abs(rig.carriage_mm() - origin) < MOTION_SEEN_MM:
        require(time.monotonic() < deadline, "a move gets under way", "the carriage never moved")
        mover.join(0.002)


def check_closed(subject: StageSubject) -> None:
    """Closing twice is safe, and a closed stage gives its device back: it opens again."""
    rig = subject.make()
    try:
        rig.stage.connect()
        rig.stage.close()
        rig.stage.close()
    finally:
        rig.release()
    with connected(subject.make()) as again:
        reading_mm = again.stage.position()
        require(math.isfinite(reading_mm), "a closed stage's device opens again", f"{reading_mm}")


EXPECTED: dict[StageFault, type[StageError]] = {
    StageFault.DROPPED: StageTimeout,
    StageFault.CORRUPTED: StageRejected,
    StageFault.DISCONNECTED: StageDisconnected,
    StageFault.STALLED: StageAlarm,
    StageFault.RESET: StageError,
}


@contextmanager
def _faulty(subject: StageSubject, fault: StageFault) -> Iterator[StageRig]:
    rig = subject.inject(fault) if subject.inject is not None else None
    if rig is None:
        raise NotApplicable(f"the harness cannot inject a {fault.value} fault")
    with connected(rig):
        rig.stage.home()
        yield rig


def _move_failing(rig: StageRig, target_mm: float, fault: StageFault) -> StageError:
    expected = EXPECTED[fault]
    rule = f"a {fault.value} fault raises {expected.__name__}"
    try:
        rig.stage.move_to(target_mm)
    except StageError as error:
        require(isinstance(error, expected), rule, f"raised {type(error).__name__}: {error}")
        return error
    raise ContractFailure(f"{rule}: the move completed")


def fault_check(fault: StageFault) -> Callable[[StageSubject], None]:
    """The check of one fault (see the module docstring)."""

    def run(subject: StageSubject) -> None:
        settings = subject.settings
        slack_mm = settings.position_tolerance_mm + _resolution_mm(settings)
        near_mm, far_mm, middle_mm = _targets_mm(settings)
        with _faulty(subject, fault) as rig:
            stage = rig.stage
            start_mm = settings.home_reading_mm  # no query: the fault counts the commands
            _move_failing(rig, far_mm, fault)
            if fault in (StageFault.DROPPED, StageFault.CORRUPTED):
                readback_mm = stage.move_to(far_mm)
                rule = f"the stage recovers after a {fault.value} reply"
                require(abs(readback_mm - far_mm) <= slack_mm, rule, f"read back {readback_mm}")
            elif fault is StageFault.DISCONNECTED:
                for again in (lambda: stage.move_to(near_mm), stage.position):
                    try:
                        again()
                    except StageDisconnected:
                        continue
                    raise ContractFailure("a disconnected stage stays disconnected: it answered")
            elif fault is StageFault.STALLED:
                if rig.carriage_mm is not None:
                    stalled_mm = start_mm + subject.stall_fraction * (far_mm - start_mm)
                    carriage = rig.carriage_mm()
                    require(
                        abs(carriage - stalled_mm) <= max(slack_mm, 1e-3),
                        "a stall is reported where the carriage stopped",
                        f"carriage at {carriage} mm, stalled at {stalled_mm} mm",
                    )
            else:
                _refused_until_homed(rig, middle_mm, slack_mm)

    expected = EXPECTED[fault].__name__
    run.__doc__ = f"A {fault.value} fault raises {expected}, reported as the contract says."
    return run


def _refused_until_homed(rig: StageRig, target_mm: float, slack_mm: float) -> None:
    """After a reset, moves are refused (nothing moving) until the stage homes again."""
    stage = rig.stage
    rule = "a controller reset loses the position: moves are refused until homed"
    for _ in range(2):  # the first may be what shows the reset to the driver
        carriage = rig.carriage_mm() if rig.carriage_mm is not None else None
        try:
            stage.move_to(target_mm)
        except StageError:
            pass
        else:
            raise ContractFailure(f"{rule}: a move was made")
        if carriage is not None and rig.carriage_mm is not None:
            require(rig.carriage_mm() == carriage, rule, "the carriage moved")
    require(stage.needs_homing, rule, "needs_homing is false")
    stage.home()
    readback_mm = stage.move_to(target_mm)
    require(abs(readback_mm - target_mm) <= slack_mm, "homing recovers a reset stage", "")


def _check(name: str, tier: Tier, run: Callable[[StageSubject], None]) -> Check[StageSubject]:
    return Check(name, tier, (run.__doc__ or name).strip().splitlines()[0].rstrip("."), run)


BASIC_CHECKS: list[Check[StageSubject]] = [
    _check("identity", Tier.BASIC, check_identity),
    _check("capabilities", Tier.BASIC, check_capabilities),
    _check("unhomed", Tier.BASIC, check_unhomed),
    _check("soft_limits", Tier.BASIC, check_soft_limits),
    _check("homing", Tier.BASIC, check_homing),
    _check("moves", Tier.BASIC, check_moves),
    _check("stop_at_rest", Tier.BASIC, check_stop_at_rest),
    _check("stop_moving", Tier.BASIC, check_stop_moving),
    _check("closed", Tier.BASIC, check_closed),
]
FAULT_CHECKS: list[Check[StageSubject]] = [
    _check(f"{fault.value}_fault", Tier.FAULTS, fault_check(fault)) for fault in StageFault
]
CHECKS: list[Check[StageSubject]] = BASIC_CHECKS + FAULT_CHECKS
"""The whole stage contract, first tier first."""


def profile_subject(profile: Profile, *, home: bool = False) -> StageSubject:
    """The stage of a profile as the contract's subject, opened afresh for every check as the
    factory opens it (an emulator for `port = "sim"`, whose carriage and received bytes the
    checks then see; an owned port; a service's). It may home when `home` says so, and always
    on an emulator (`port = "sim"` starts one, unhomed, for every check)."""
    from zcam.rig.devices.factory import open_stage

    def make() -> StageRig:
        stage = open_stage(profile)
        emulator: Any = getattr(stage, "emulator", None)

        def received() -> bytes:
            return bytes(emulator.received)

        return StageRig(
            stage,
            carriage_mm=getattr(stage, "carriage_mm", None),
            received=received if hasattr(emulator, "received") else None,
        )

    return StageSubject(make, profile.stage, home=home or profile.stage.is_sim)
