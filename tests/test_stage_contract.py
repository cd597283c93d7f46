"""The stage contract (zcam.rig.devices.contract.stage), both tiers, for GRBL and Zaber, each on
its emulator over a real pty, plus what the contract cannot say of a protocol.

Each `Bench` holds what the tests must know of one protocol: how to build its emulator and
driver, how the emulator numbers the commands of connect, home and a move (fault injection
counts lines from 1, see sim.faults; the contract's fault checks connect, home and then move),
the exact wire text the faults hit, and the resolution of its readings. `subject(bench)` is the
contract's subject on a fresh emulator per check; its stop check runs on a slow one
(`catchable`), so that the stop must catch the move. Beyond the contract: the firmware string
and the refusal of an unhomed move, the wire text a lost or garbled reply hits, a move or
homing started while a stop is under way, and the port's owner (a second owner refused, a stop
through its control socket). The protocol-specific behaviour (GRBL's alarm lock and `$X`,
Zaber's warning flags, command formats, reply parsing) is tested in test_rig_grbl.py and
test_rig_zaber.py.
"""

from __future__ import annotations

import contextlib
import math
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import pytest

from zcam.config.stage import GrblStage, ZaberStage
from zcam.rig.devices import ownership
from zcam.rig.devices.contract import NotApplicable, Tier, run_checks
from zcam.rig.devices.contract.stage import (
    CHECKS,
    StageFault,
    StageRig,
    StageSubject,
)
from zcam.rig.devices.grbl import GrblStageDriver
from zcam.rig.devices.service import OwnedStage, request_stop
from zcam.rig.devices.stage import Stage
from zcam.rig.devices.zaber import ZaberStageDriver
from zcam.rig.errors import (
    PortBusy,
    StageAlarm,
    StageError,
    StageRejected,
    StageStopped,
    StageTimeout,
)
from zcam.sim import grbl as grbl_sim
from zcam.sim.emulators import grbl_emulator_settings
from zcam.sim.faults import Faults
from zcam.sim.grbl import GrblEmulator
from zcam.sim.pty import PtyDevice
from zcam.sim.zaber import ZaberEmulator, ZaberEmulatorSettings

MOVING = 0.05  # time scale at which moves take long enough to be polled
STOPPABLE = 0.2  # time scale of the long move that a test stops


@dataclass(frozen=True)
class Bench:
    """One driver on its emulator, and what the contract needs to know of its protocol."""

    name: str
    settings: Any  # the driver's profile settings (soft limits 0-15 mm)
    emulator: Callable[[Faults | None, float], PtyDevice]  # (faults, time scale), not started
    driver: Callable[[Any, str], Stage]  # (settings, port), not connected
    command_lines: Callable[[PtyDevice], list[str]]  # received commands, numbered from 1
    machine_mm: Callable[[float], float]  # a stage reading as the emulator's position_mm()
    firmware: str  # `firmware` after connect, from the emulator's identity
    unhomed: tuple[type[StageError], str]  # a move before homing raises this, matching
    first_move: int  # command number of the first move's motion line after connect + home
    dropped: tuple[int, str, str, str]  # (command no., error match, .command, received line)
    corrupted: str  # `.reply` of the first move's motion reply with its first byte XOR 0x01
    stall: str  # StageAlarm match of a stalled move
    time_scale: float  # default: fixed command numbering
    reading_mm: float  # a reading is within this of the controller's true position
    placement_mm: float  # a finished move leaves the controller within this of the target
    stoppable: dict[str, float] = field(default_factory=dict)  # settings for a long move
    faults: dict[StageFault, Faults] = field(default_factory=dict)  # each at the first move


def grbl_command_lines(emulator: PtyDevice) -> list[str]:
    """Received lines in the emulator's numbering (real-time bytes left out)."""
    text = bytes(b for b in emulator.received if b < 0x80 and b not in b"?!~\x18").decode("ascii")
    return text.split("\n")[:-1]


def zaber_command_lines(emulator: PtyDevice) -> list[str]:
    return emulator.received.decode("ascii").split("\n")[:-1]


GRBL_SETTINGS = GrblStage(
    soft_limits_mm=(0.0, 15.0),
    timeout_margin_s=0.2,
    reply_timeout_s=0.25,
    connect_timeout_s=1.0,
    max_speed_mm_s=30.0,  # brisk: a timeout test waits out the move's physical duration
    accel_mm_s2=300.0,
)
ZABER_SETTINGS = ZaberStage(
    soft_limits_mm=(0.0, 15.0),
    timeout_margin_s=0.2,
    reply_timeout_s=1.0,  # a reply is late only when lost: a loaded machine answers in time
    poll_interval_s=0.002,
    home_direction="negative",
    home_position_mm=0.0,
)
GRBL_OFFSET_MM = 17.0  # home reads 16.0 where GRBL's MPos is -$27 = -1.0
MICROSTEP_MM = 1.0 / ZABER_SETTINGS.microsteps_per_mm
ZABER_DEVICE = ZaberEmulatorSettings(microstep_mm=MICROSTEP_MM)
FIVE_MM_STEPS = round(5.0 / MICROSTEP_MM)

BENCHES = {
    # connect asks `?` (not a line), resynchronises (1-3: an empty line, T1, $G) and identifies
    # (4-7: $I, $$, $G, $N); home resynchronises (8-10) and homes (11: $H); each move is two
    # lines (G21 G90 G53 G1 …, G4 P0).
    "grbl": Bench(
        name="grbl",
        settings=GRBL_SETTINGS,
        emulator=lambda faults, scale: GrblEmulator(
            grbl_emulator_settings(GRBL_SETTINGS, time_scale=scale), faults
        ),
        driver=lambda settings, port: GrblStageDriver(settings, port=port),
        command_lines=grbl_command_lines,
        machine_mm=lambda reading_mm: reading_mm - GRBL_OFFSET_MM,
        firmware="; ".join(
            [grbl_sim.BANNER.decode().strip(), *(b.strip("[]") for b in grbl_sim.BUILD_INFO)]
        ),
        unhomed=(StageAlarm, r"home\(\) or unlock\(\) first"),
        first_move=12,
        dropped=(13, "no 'ok'", "G4 P0", "G4 P0"),
        corrupted="nk",
        stall="ALARM:1: hard limit triggered",
        time_scale=MOVING,
        reading_mm=1e-3,
        placement_mm=1e-9,
        stoppable={"max_speed_mm_s": 1.0},
        faults={
            StageFault.DROPPED: Faults(drop_reply_to=13),
            StageFault.CORRUPTED: Faults(corrupt_reply_to=12),
            StageFault.DISCONNECTED: Faults(disconnect_after=12),
            StageFault.STALLED: Faults(stall_on_move=1),
            StageFault.RESET: Faults(reset_at=12),
        },
    ),
    # connect sends 1-5 (deviceid, version, warnings, maxspeed, accel), home 6-9 (home, one
    # poll, warnings, get pos), each instant move three (get pos, move abs, one poll).
    "zaber": Bench(
        name="zaber",
        settings=ZABER_SETTINGS,
        emulator=lambda faults, scale: ZaberEmulator(
            ZaberEmulatorSettings(time_scale=scale, microstep_mm=MICROSTEP_MM), faults
        ),
        driver=lambda settings, port: ZaberStageDriver(settings, port=port),
        command_lines=zaber_command_lines,
        machine_mm=lambda reading_mm: reading_mm,
        firmware=f"Zaber device {ZABER_DEVICE.device_id} firmware {ZABER_DEVICE.firmware_version}",
        unhomed=(StageRejected, "not homed"),
        first_move=11,
        dropped=(11, "no reply", f"move abs {FIVE_MM_STEPS}", f"/1 1 move abs {FIVE_MM_STEPS}"),
        corrupted="A01 1 OK BUSY -- 0",  # `@01 1 OK BUSY -- 0`: accepted, moving, no warning
        stall="fault FS: stalled and stopped",
        time_scale=1e-6,
        reading_mm=MICROSTEP_MM / 2 + 1e-12,  # `get pos` rounds to the microstep
        placement_mm=MICROSTEP_MM / 2 + 1e-12,  # `move abs` rounds the target likewise
        faults={
            StageFault.DROPPED: Faults(drop_reply_to=11),
            StageFault.CORRUPTED: Faults(corrupt_reply_to=11),
            StageFault.DISCONNECTED: Faults(disconnect_after=11),
            StageFault.STALLED: Faults(stall_on_move=1),
            StageFault.RESET: Faults(reset_at=11),
        },
    ),
}


def controller_idle(emulator: PtyDevice) -> bool:
    """The controller's own word that motion has ended."""
    if isinstance(emulator, GrblEmulator):
        return emulator.state() == "Idle"
    return "BUSY" not in emulator.sent.decode().splitlines()[-1]  # the last reply sent


def subject(
    bench: Bench,
    *,
    catchable: bool = False,
    time_scale: float | None = None,
    faults: Faults | None = None,
    emulators: list[PtyDevice] | None = None,
    **settings: Any,
) -> StageSubject:
    """The contract's subject: the bench's driver on a fresh emulator for every check (with
    `faults` for every one, and each emulator kept in `emulators` when given)."""
    profile = bench.settings.model_copy(update=settings)
    scale = bench.time_scale if time_scale is None else time_scale

    def rig(injected: Faults | None = None) -> StageRig:
        emulator = bench.emulator(injected or faults, scale)
        if emulators is not None:
            emulators.append(emulator)
        emulator.start()
        return StageRig(
            bench.driver(profile, emulator.port),
            carriage_mm=emulator.carriage_mm,  # type: ignore[attr-defined]
            received=lambda: emulator.received,
            release=emulator.stop,
        )

    return StageSubject(
        rig, profile, catchable=catchable, inject=lambda fault: rig(bench.faults[fault])
    )


@pytest.mark.parametrize("check", CHECKS, ids=lambda check: f"{check.tier.value}-{check.name}")
def test_stage_contract(stage_bench: Bench, check: Any) -> None:
    if check.name == "stop_moving":
        tested = subject(stage_bench, catchable=True, time_scale=STOPPABLE, **stage_bench.stoppable)
    else:
        tested = subject(stage_bench)
    try:
        check.run(tested)
    except NotApplicable as reason:
        pytest.skip(str(reason))


def test_a_stage_that_breaks_a_rule_fails_the_contract_naming_it(stage_bench: Bench) -> None:
    """An emulator whose second move stalls breaks the move rule: the contract says which, the
    rules it keeps pass, and no carriage left the soft limits but for the homing travel beyond
    them (the emulators' recorded extent)."""
    emulators: list[PtyDevice] = []
    broken = subject(stage_bench, faults=Faults(stall_on_move=2), emulators=emulators)
    outcomes = {o.check: o for o in run_checks(CHECKS, broken, tiers=(Tier.BASIC,))}
    moves = outcomes["moves"]
    assert moves.passed is False
    assert moves.detail.startswith("Each move returns at rest at its target"), moves.detail
    assert "raised StageAlarm" in moves.detail
    for name in ("identity", "unhomed", "soft_limits", "homing", "closed"):
        assert outcomes[name].passed, outcomes[name]
    settings = broken.settings
    low, high = settings.soft_limits_mm
    switch_mm = settings.switch_reading_mm
    assert emulators
    for emulator in emulators:
        span_low, span_high = emulator.carriage_span_mm()  # type: ignore[attr-defined]
        assert min(low, switch_mm) - 1e-6 <= span_low <= span_high <= max(high, switch_mm) + 1e-6


class Rig(NamedTuple):
    bench: Bench
    emulator: Any  # GrblEmulator or ZaberEmulator, started
    stage: Any  # the driver, connected


@pytest.fixture(params=["grbl", "zaber"])
def stage_bench(request: pytest.FixtureRequest) -> Bench:
    return BENCHES[request.param]


@pytest.fixture
def open_rig(stage_bench: Bench) -> Iterator[Callable[..., Rig]]:
    """`open_rig(faults, time_scale=…, home=True, **settings)`: a connected driver on a fresh
    emulator over a real pty, closed (driver first) at teardown."""
    with contextlib.ExitStack() as stack:

        def open_(
            faults: Faults | None = None,
            *,
            time_scale: float | None = None,
            home: bool = True,
            **settings: float,
        ) -> Rig:
            scale = stage_bench.time_scale if time_scale is None else time_scale
            emulator = stack.enter_context(stage_bench.emulator(faults, scale))
            profile = stage_bench.settings.model_copy(update=settings)
            stage = stage_bench.driver(profile, emulator.port)
            stack.callback(stage.close)
            stage.connect()
            if home:
                stage.home()
            return Rig(stage_bench, emulator, stage)

        yield open_


@pytest.fixture
def connected(open_rig: Callable[..., Rig]) -> Rig:
    """A driver connected to a freshly powered controller, not homed."""
    return open_rig(home=False)


@pytest.fixture
def homed(open_rig: Callable[..., Rig]) -> Rig:
    """A driver connected and homed."""
    return open_rig()


def test_connect_identifies_the_firmware_and_refuses_an_unhomed_move_in_its_words(
    connected: Rig,
) -> None:
    bench, emulator, stage = connected
    assert isinstance(stage, Stage)
    assert stage.firmware == bench.firmware
    assert stage.needs_homing
    sent = emulator.received
    error, match = bench.unhomed
    with pytest.raises(error, match=match):
        stage.move_to(5.0)
    assert emulator.received == sent


def test_dropped_reply_times_out_and_a_retry_completes(
    stage_bench: Bench, open_rig: Callable[..., Rig]
) -> None:
    number, match, command, line = stage_bench.dropped
    bench, emulator, stage = open_rig(Faults(drop_reply_to=number))
    with pytest.raises(StageTimeout, match=match) as caught:
        stage.move_to(5.0)
    assert caught.value.command == command
    assert bench.command_lines(emulator)[number - 1] == line
    assert stage.move_to(5.0) == pytest.approx(5.0, abs=bench.reading_mm)
    assert stage.move_to(6.0) == pytest.approx(6.0, abs=bench.reading_mm)


def test_corrupt_reply_is_a_rejection_and_a_retry_completes(
    stage_bench: Bench, open_rig: Callable[..., Rig]
) -> None:
    bench, _, stage = open_rig(Faults(corrupt_reply_to=stage_bench.first_move))
    with pytest.raises(StageRejected, match="malformed reply") as caught:
        stage.move_to(5.0)
    assert caught.value.reply == bench.corrupted
    assert stage.move_to(5.0) == pytest.approx(5.0, abs=bench.reading_mm)


def test_a_move_or_homing_started_while_a_stop_is_under_way_ends_at_once(
    stage_bench: Bench, open_rig: Callable[..., Rig]
) -> None:
    """A stop from another thread that has begun (its flag set, waiting for the port) makes a
    move or a homing that starts meanwhile end at once, with nothing moving; once the stop is
    done, moves work again. (Before, the move cleared the stop's flag: on Zaber it then ran to
    its target, the stop lost; on GRBL it met the feed hold and was refused as held.)"""
    bench, emulator, stage = open_rig(time_scale=STOPPABLE, **stage_bench.stoppable)
    low, high = bench.settings.soft_limits_mm
    start_mm = min(max(bench.settings.home_reading_mm, low), high)
    stage.move_to(start_mm)
    placed_mm = emulator.position_mm()
    with stage.transport.lock:  # the stop sets its flag, then waits here for the port
        stopper = threading.Thread(target=stage.stop)
        stopper.start()
        deadline = time.monotonic() + 5.0
        while not stage._stop_requested.is_set():
            assert time.monotonic() < deadline, "the stop never began"
            threading.Event().wait(0.001)
        began = time.monotonic()
        for action in (lambda: stage.move_to(10.0), stage.home):
            with pytest.raises(StageError, match=r"interrupted by stop\(\)"):
                action()
        assert time.monotonic() - began < 0.5
    stopper.join(timeout=10.0)
    assert not stopper.is_alive()
    assert emulator.position_mm() == placed_mm and controller_idle(emulator)
    target_mm = round(start_mm + math.copysign(0.5, 10.0 - start_mm), 3)
    assert stage.move_to(target_mm) == pytest.approx(target_mm, abs=bench.reading_mm)


def test_stop_through_the_owners_socket_ends_its_move_and_a_second_owner_is_refused(
    stage_bench: Bench, open_rig: Callable[..., Rig]
) -> None:
    """The port's owner (rig.devices.service.OwnedStage) over a real AF_UNIX socket: a second
    owner of the port is refused naming the first; a stop sent through the socket (as
    `zcam stage P stop` sends it from another process) ends the owner's move with StageStopped,
    the controller at rest on the way, its position kept, and the owner's later moves refused."""
    bench, emulator, driver = open_rig(time_scale=STOPPABLE, **stage_bench.stoppable)
    driver.close()
    owned = OwnedStage(driver)
    owned.connect()
    try:
        with pytest.raises(PortBusy, match=r"held by .* \(pid \d+\) since \d\d:\d\d"):
            OwnedStage(bench.driver(driver.settings, emulator.port)).connect()
        owned.home()
        low, high = bench.settings.soft_limits_mm
        near_home_mm = min(max(bench.settings.home_reading_mm, low), high)
        owned.move_to(near_home_mm)
        start_mm, target_mm = bench.machine_mm(near_home_mm), bench.machine_mm(10.0)
        errors: list[BaseException] = []

        def move() -> None:
            try:
                owned.move_to(10.0)
            except StageError as exc:
                errors.append(exc)

        mover = threading.Thread(target=move)
        mover.start()
        deadline = time.monotonic() + 5.0
        while abs(emulator.position_mm() - start_mm) < 0.05:
            assert time.monotonic() < deadline, "the move never started"
            threading.Event().wait(0.005)
        holder = ownership.holder(emulator.port)
        assert holder is not None and not holder.service
        reply = request_stop(emulator.port, holder)
        mover.join(timeout=5.0)
        assert not mover.is_alive()
        assert len(errors) == 1 and isinstance(errors[0], StageStopped), errors
        assert controller_idle(emulator)
        stopped_mm = emulator.position_mm()
        assert min(start_mm, target_mm) < stopped_mm < max(start_mm, target_mm)
        reading_mm = reply["result"]["position_mm"]
        assert bench.machine_mm(reading_mm) == pytest.approx(stopped_mm, abs=bench.reading_mm)
        with pytest.raises(StageStopped):
            owned.move_to(near_home_mm)  # the stop ended this owner's work
        assert emulator.position_mm() == stopped_mm
    finally:
        owned.close()
    assert ownership.holder(emulator.port) is None
