"""The GRBL driver against the GRBL 1.1h emulator over a real pty, and its strict parser.

What every stage driver must do (identify, home, move within limits, refuse out-of-limit moves,
time out, reject garbled replies, report a pulled cable and a stall, stop) is checked for this
driver and the Zaber one in test_stage_contract.py; this module holds what is GRBL's own: the
firmware as it really behaves (a controller left in inch mode, in a feed hold, in a critical
alarm or moving by an earlier session; whole steps; machine coordinates with soft limits and
homing), the alarm lock and `$X`, resets, resynchronisation after a late reply, retries of
transient faults, error codes and `$$` checks, and the reply parser.

The emulator is built from the stage block (`grbl_emulator_settings`: homing, soft and hard
limits on, the profile's steps and rates). A "session before" is a raw pyserial client that
leaves the controller in some state; with `auto_reset=False` (a board whose port opening does
not reset it) that state is what the driver finds.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

import pytest
import serial

from zcam.config.errors import InputError
from zcam.config.profile import validate_profile
from zcam.config.stage import GrblStage
from zcam.rig.devices.grbl import (
    GrblReplyError,
    GrblStageDriver,
    ReplyKind,
    alarm_message,
    error_message,
    parse_reply,
)
from zcam.rig.devices.stage import check_homing_move
from zcam.rig.errors import (
    StageAlarm,
    StageDisconnected,
    StageError,
    StageLimit,
    StageNotHomed,
    StageRejected,
    StageTimeout,
)
from zcam.rig.plan import checked_plan
from zcam.sim.emulators import grbl_emulator_settings
from zcam.sim.faults import Faults
from zcam.sim.grbl import GrblEmulator, GrblEmulatorSettings

TIME_SCALE = 0.05
SETTINGS = GrblStage(
    soft_limits_mm=(0.0, 15.0),
    timeout_margin_s=0.2,
    reply_timeout_s=0.25,
    connect_timeout_s=1.0,
    controller_settings={"$24": 300.0},  # a brisk homing locate (stock: 25 mm/min)
)
OFFSET_MM = 17.0
"""Stage reading − MPos for SETTINGS: home reads 16.0 (one pull-off above the soft limits) where
GRBL's MPos after homing toward positive is −$27 = −1.0."""


def command_lines(emulator: GrblEmulator) -> list[str]:
    """Received lines in the emulator's numbering (real-time bytes left out)."""
    text = bytes(b for b in emulator.received if b < 0x80 and b not in b"?!~\x18").decode("ascii")
    return text.split("\n")[:-1]


def _emulator(
    settings: GrblStage = SETTINGS, faults: Faults | None = None, **extra: object
) -> GrblEmulator:
    extra.setdefault("time_scale", TIME_SCALE)
    return GrblEmulator(grbl_emulator_settings(settings, **extra), faults)


def _homed(emulator: GrblEmulator, settings: GrblStage = SETTINGS) -> GrblStageDriver:
    driver = GrblStageDriver(settings, port=emulator.port)
    driver.connect()
    driver.home()
    return driver


class Session:
    """An earlier program on the same port (pyserial), which leaves the controller as it is."""

    def __init__(self, emulator: GrblEmulator) -> None:
        self.emulator = emulator
        self.port = serial.Serial(emulator.port, 115200, timeout=2.0)
        if emulator.config.auto_reset:  # the board resets as the port opens: wait for it
            self.port.read_until(b"unlock]\r\n" if emulator.setting(22) else b"help]\r\n")

    def command(self, text: str) -> bytes:
        self.port.write(text.encode() + b"\n")
        lines = b""
        while not (lines.endswith(b"ok\r\n") or b"error:" in lines or b"ALARM:" in lines):
            line = self.port.readline()
            assert line, f"no reply to {text!r}"
            lines += line
        return lines

    def close(self) -> None:
        self.port.close()
        _wait_for(lambda: not self.emulator.connected)  # the emulator saw the port closed


def _wait_for(condition: Callable[[], bool], timeout_s: float = 5.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        assert time.monotonic() < deadline, "timed out waiting"
        time.sleep(0.005)


def _clean_numbering(steps: tuple[str, ...], settings: GrblStage = SETTINGS) -> list[str]:
    """The command lines a fault-free connect (and home, and moves) sends, to aim faults."""
    with _emulator(settings) as emulator:
        driver = GrblStageDriver(settings, port=emulator.port)
        driver.connect()
        if "home" in steps:
            driver.home()
        for target_mm in (5.0, 6.0) if "moves" in steps else ():
            driver.move_to(target_mm)
        driver.close()
        return command_lines(emulator)


# --- the alarm lock, the move block ---------------------------------------------------------


def test_connect_leaves_the_alarm_lock_to_the_user() -> None:
    """Homing is enabled, so the controller powers up locked in alarm; connect never sends `$X`."""
    with _emulator() as emulator, GrblStageDriver(SETTINGS, port=emulator.port) as stage:
        assert stage.needs_homing
        assert stage.found_state == "Alarm"
        with pytest.raises(StageAlarm, match=r"home\(\) or unlock\(\) first"):
            stage.move_to(5.0)
        assert b"$X" not in emulator.received
        assert emulator.state() == "Alarm"


def test_every_move_states_millimetres_absolute_and_machine_coordinates() -> None:
    """`G21 G90 G53 G1` whatever the modal state, MPos = reading − 17, 4 decimals, the feed of
    $112 (600 mm/min); `G4 P0` waits for it."""
    with _emulator() as emulator:
        stage = _homed(emulator)
        for target_mm in (5.0, 12.5, 7.25):
            stage.move_to(target_mm)
        lines = command_lines(emulator)
        moves = [line for line in lines if line.startswith("G21") or line == "G4 P0"]
        assert moves == [
            "G21 G90 G53 G1 Z-12.0000 F600.0",
            "G4 P0",
            "G21 G90 G53 G1 Z-4.5000 F600.0",
            "G4 P0",
            "G21 G90 G53 G1 Z-9.7500 F600.0",
            "G4 P0",
        ]
        assert emulator.position_mm() == pytest.approx(7.25 - OFFSET_MM)
        stage.close()


# --- the firmware as an earlier session left it ------------------------------------------


def test_inch_mode_left_by_an_earlier_session_does_not_scale_a_move() -> None:
    with _emulator(auto_reset=False) as emulator:
        before = Session(emulator)
        before.command("$H")
        before.command("G20")  # another program left the controller in inches
        before.close()
        with GrblStageDriver(SETTINGS, port=emulator.port) as stage:
            assert "G20" in stage.modal
            stage.home()  # the earlier session's homing is not this connection's
            assert stage.move_to(5.0) == pytest.approx(5.0, abs=1e-3)
            assert emulator.position_mm() == pytest.approx(5.0 - OFFSET_MM)


def test_a_startup_line_that_sets_inches_or_moves_is_refused_on_connect() -> None:
    for line in ("G20", "G0 Z-3", "G91"):
        with _emulator() as emulator:
            before = Session(emulator)
            before.command("$X")
            assert before.command(f"$N0={line}").endswith(b"ok\r\n")
            before.command("G21 G90")
            before.close()
            stage = GrblStageDriver(SETTINGS, port=emulator.port)
            with pytest.raises(StageRejected, match=r"startup line \$N0=.*clear it with `\$N0=`"):
                stage.connect()
            stage.close()


def test_positions_reported_in_inches_are_converted() -> None:
    inches = SETTINGS.model_copy(update={"controller_settings": {"$13": 1.0}})
    with _emulator(inches) as emulator:
        stage = _homed(emulator, inches)
        assert stage.position() == pytest.approx(16.0, abs=0.0013)  # -0.0394 in: 4 decimals
        assert stage.move_to(5.0) == pytest.approx(5.0, abs=0.0013)
        assert emulator.position_mm() == pytest.approx(5.0 - OFFSET_MM)
        stage.close()


@pytest.mark.parametrize("way_out", ["resume", "stop"])
def test_a_feed_hold_left_by_an_earlier_session(way_out: str) -> None:
    slow = SETTINGS.model_copy(update={"max_speed_mm_s": 1.0})
    with _emulator(slow, auto_reset=False, time_scale=0.05) as emulator:
        before = Session(emulator)
        before.command("$H")
        before.command("G53 G1 Z-10 F60")
        _wait_for(lambda: emulator.position_mm() < -1.0)  # under way from home (MPos -1)
        before.port.write(b"!?")  # the report right after `!` shows the state before it
        assert before.port.readline().startswith(b"<Run")
        before.close()
        with GrblStageDriver(slow, port=emulator.port) as stage:
            assert stage.found_state == "Hold"
            assert "feed hold" in stage.state_note
            with pytest.raises(StageRejected, match="feed hold"):
                stage.move_to(5.0)
            held_mm = emulator.position_mm()
            if way_out == "resume":
                assert stage.resume() == "Run"
                _wait_for(lambda: emulator.state() == "Idle")
                assert emulator.position_mm() == pytest.approx(-10.0)
            else:
                stage.stop()
                assert emulator.state() == "Idle"
                assert emulator.position_mm() == held_mm  # flushed, position kept
                assert b"ALARM" not in emulator.sent
            stage.home()  # homed by the earlier session, not seen by this connection
            assert stage.move_to(12.5) == pytest.approx(12.5, abs=2e-3)


def test_a_critical_alarm_left_by_an_earlier_session_is_reset_and_reported() -> None:
    impatient = SETTINGS.model_copy(update={"connect_timeout_s": 0.3})  # it waits out a silence
    with _emulator(impatient, auto_reset=False) as emulator:
        before = Session(emulator)
        before.command("$H")
        assert b"ALARM:2" in before.command("G53 G0 Z5")  # outside [-20, 0]
        before.close()
        with GrblStageDriver(impatient, port=emulator.port) as stage:
            assert "critical alarm" in stage.state_note
            assert stage.needs_homing and "ALARM:0" not in stage.state_note
            with pytest.raises(StageAlarm, match=r"locked since before this connection"):
                stage.move_to(5.0)
            stage.home()
            assert stage.move_to(5.0) == pytest.approx(5.0, abs=2e-3)


def test_a_controller_left_moving_is_found_moving_and_stops_with_deceleration() -> None:
    slow = SETTINGS.model_copy(update={"max_speed_mm_s": 1.0})
    with _emulator(slow, auto_reset=False, time_scale=0.2) as emulator:
        before = Session(emulator)
        before.command("$H")
        before.command("G53 G1 Z-15 F60")
        before.close()
        sent = len(emulator.sent)
        with GrblStageDriver(slow, port=emulator.port) as stage:
            assert stage.found_state == "Run" and not stage.identified
            assert b"$" not in emulator.received.split(b"G53 G1 Z-15 F60\n", 1)[1]
            stage.stop()
            stopped_mm = emulator.position_mm()
            assert emulator.state() == "Idle"
            assert b"ALARM" not in emulator.sent[sent:]
            time.sleep(0.05)
            assert emulator.position_mm() == stopped_mm
            assert -15.0 < stopped_mm < -1.0
            assert stage.position() == pytest.approx(stopped_mm + OFFSET_MM, abs=1e-3)


# --- stop ------------------------------------------------------------------------------------


def test_stop_waits_for_the_hold_to_complete_before_flushing() -> None:
    """The first report after `!` still says Run; a reset then would raise ALARM:3."""
    slow = SETTINGS.model_copy(update={"max_speed_mm_s": 1.0})
    with _emulator(slow, time_scale=0.05) as emulator:
        stage = _homed(emulator, slow)
        errors: list[StageError] = []

        def move() -> None:
            try:
                stage.move_to(3.0)
            except StageError as exc:
                errors.append(exc)

        mover = threading.Thread(target=move)
        mover.start()
        _wait_for(lambda: emulator.position_mm() < -1.05)  # under way, 12.95 mm to go
        stage.stop()
        mover.join(timeout=5.0)
        assert errors and "interrupted by stop()" in str(errors[0])
        assert b"ALARM" not in emulator.sent
        assert emulator.state() == "Idle"
        assert stage.needs_homing is False
        assert stage.move_to(15.0) == pytest.approx(15.0, abs=2e-3)
        stage.close()


def test_stop_on_an_idle_controller_leaves_it_idle_without_a_reset() -> None:
    with _emulator() as emulator:
        stage = _homed(emulator)
        stage.stop()
        assert emulator.state() == "Idle"  # the hold it found idle was resumed with `~`
        assert b"\x18" not in emulator.received
        assert stage.move_to(5.0) == pytest.approx(5.0, abs=2e-3)
        stage.close()


# --- whole steps -----------------------------------------------------------------------------


def test_targets_are_rounded_to_whole_steps_before_sending_and_comparing() -> None:
    """At 250 steps/mm a target of 1.95 mm is 3512.5 steps below home: GRBL goes to 3513."""
    coarse = SETTINGS.model_copy(update={"steps_per_mm": 250.0, "position_tolerance_mm": 0.004})
    with _emulator(coarse) as emulator:
        stage = _homed(emulator, coarse)
        assert stage.quantize_mm(1.95) == pytest.approx(1.948)
        assert stage.move_to(1.95) == pytest.approx(1.948, abs=1e-9)
        assert command_lines(emulator)[-2] == "G21 G90 G53 G1 Z-15.0520 F600.0"
        assert emulator.position_mm() == pytest.approx(1.948 - OFFSET_MM, abs=1e-12)
        stage.close()


def test_the_plan_reports_the_gaps_the_stage_really_reaches() -> None:
    profile = validate_profile(
        {
            "geometry": {"gap_at_stage_zero_mm": 0.3},
            "plan": {"n_positions": 16},
            "stage": {
                "kind": "grbl",
                "soft_limits_mm": [4.0, 11.0],
                "steps_per_mm": 250.0,
                "position_tolerance_mm": 0.004,
            },
        }
    )
    home_mm = profile.stage.home_reading_mm
    for event in checked_plan(profile).frames:
        for position_mm in (event.target_mm, event.approach_mm):
            steps = (position_mm - home_mm) * 250.0
            assert steps == pytest.approx(round(steps), abs=1e-6)
        assert event.gap_mm == pytest.approx(0.3 + event.target_mm, abs=1e-12)


def test_a_tolerance_below_one_step_is_refused() -> None:
    with pytest.raises(
        InputError, match=r"stage\.position_tolerance_mm: expected at least one step"
    ):
        validate_profile(
            {"stage": {"kind": "grbl", "steps_per_mm": 250.0, "position_tolerance_mm": 0.002}}
        )


# --- machine coordinates -----------------------------------------------------------------


@pytest.mark.parametrize(
    ("direction", "home_mm", "home_mpos", "target_mpos"),
    [("positive", 16.0, -1.0, -14.0), ("negative", -1.0, -19.0, -15.0)],
)
def test_machine_coordinates_with_soft_limits_and_homing(
    direction: str, home_mm: float, home_mpos: float, target_mpos: float
) -> None:
    """$20=1, $22=1: the workspace is [-$132, 0]; after $H MPos is -$27 (toward +) or
    -$132 + $27 (toward -); the reading is MPos + the offset that makes home read home_mm."""
    settings = SETTINGS.model_copy(
        update={"home_direction": direction, "home_position_mm": home_mm}
    )
    with _emulator(settings) as emulator:
        assert (emulator.setting(20), emulator.setting(22), emulator.setting(132)) == (1, 1, 20)
        stage = _homed(emulator, settings)
        assert emulator.position_mm() == home_mpos
        assert stage.position() == pytest.approx(home_mm)
        assert emulator.carriage_mm() == pytest.approx(home_mm)  # the frame of stage readings
        assert stage.move_to(3.0) == pytest.approx(3.0, abs=1e-3)
        assert emulator.position_mm() == pytest.approx(target_mpos)
        assert emulator.carriage_mm() == pytest.approx(3.0)
        stage.close()


def test_a_target_outside_the_controllers_workspace_is_refused_before_sending() -> None:
    short = SETTINGS.model_copy(update={"controller_settings": {"$132": 10.0}})
    with _emulator(short) as emulator:
        stage = _homed(emulator, short)
        sent = emulator.received
        with pytest.raises(StageLimit, match=r"outside the controller's soft-limit workspace"):
            stage.move_to(5.0)  # MPos -12 < -10
        assert emulator.received == sent
        assert stage.move_to(8.0) == pytest.approx(8.0, abs=1e-3)
        stage.close()


def test_a_controller_homing_the_other_way_is_refused_on_connect() -> None:
    with _emulator(SETTINGS.model_copy(update={"controller_settings": {"$23": 4.0}})) as emulator:
        stage = GrblStageDriver(SETTINGS, port=emulator.port)
        with pytest.raises(StageRejected, match=r"homing direction bit.*\$23=4"):
            stage.connect()
        assert b"$H" not in emulator.received
        stage.close()


def test_a_homing_cycle_that_would_cross_the_soft_limits_is_refused() -> None:
    check_homing_move("grbl", "$H", SETTINGS)
    with pytest.raises(StageLimit, match="homing runs toward negative readings"):
        check_homing_move("grbl", "$H", SETTINGS, direction=-1)
    low_home = GrblStage.model_construct(**{**dict(SETTINGS), "home_position_mm": 10.0})
    with pytest.raises(StageLimit, match=r"ends at 10.0 mm .* not beyond the soft limits"):
        check_homing_move("grbl", "$H", low_home)


# --- staying in step, transient faults ----------------------------------------------------


def test_a_late_reply_is_never_taken_as_the_answer_to_the_next_command() -> None:
    """The machine runs at a third of the speed the driver expects: the `G4 P0` ok comes late. The
    retry must resynchronise and then complete (it used to fail "motion did not end in Idle")."""
    # A quick homing cycle (short pull-off, brisk acceleration); then the machine runs three
    # times slower than the driver expects.
    short = SETTINGS.model_copy(update={"homing_pulloff_mm": 0.2, "accel_mm_s2": 400.0})
    offset_mm = short.home_reading_mm + 0.2  # home is one pull-off above the soft limits
    with _emulator(short, time_scale=3.0) as emulator:
        stage = _homed(emulator, short)
        with pytest.raises(StageTimeout, match="G4 P0"):
            stage.move_to(14.0)
        assert stage.move_to(14.0) == pytest.approx(14.0, abs=1e-3)
        assert emulator.position_mm() == pytest.approx(14.0 - offset_mm)
        assert stage.move_to(13.5) == pytest.approx(13.5, abs=1e-3)
        assert emulator.state() == "Idle"
        stage.close()


@pytest.mark.parametrize("garbled", ["$I", "$H"])
def test_connect_and_homing_retry_a_garbled_reply(garbled: str) -> None:
    number = _clean_numbering(("home",)).index(garbled) + 1
    with _emulator(faults=Faults(corrupt_reply_to=number)) as emulator:
        stage = _homed(emulator)
        assert stage.firmware.endswith("VER:1.1h.20190830:; OPT:V,15,128")
        assert command_lines(emulator).count(garbled) == 2
        assert stage.move_to(5.0) == pytest.approx(5.0, abs=2e-3)
        stage.close()


@pytest.mark.parametrize("order", ["alarm-ok", "ok-alarm"])
def test_a_reset_with_a_dwell_pending_accepts_ok_and_alarm_3_in_either_order(order: str) -> None:
    slow = SETTINGS.model_copy(update={"max_speed_mm_s": 1.0})
    with _emulator(slow, time_scale=0.05, reset_reply_order=order) as emulator:
        stage = _homed(emulator, slow)
        errors: list[StageError] = []

        def move() -> None:
            try:
                stage.move_to(3.0)
            except StageError as exc:
                errors.append(exc)

        mover = threading.Thread(target=move)
        mover.start()
        _wait_for(lambda: emulator.state() == "Run")
        stage.emergency_stop()
        mover.join(timeout=5.0)
        assert len(errors) == 1
        assert b"ALARM:3" in emulator.sent
        assert stage.needs_homing
        stage.home()
        assert stage.move_to(15.0) == pytest.approx(15.0, abs=2e-3)
        stage.close()


# --- resets, unlock, alarms, errors --------------------------------------------------------


def test_spontaneous_reset_is_detected_and_moves_are_refused_until_homed() -> None:
    lines = _clean_numbering(("home", "moves"))
    second_move = [i for i, line in enumerate(lines) if line.startswith("G21 G90")][1] + 1
    with _emulator(faults=Faults(reset_at=second_move)) as emulator:
        stage = _homed(emulator)
        stage.move_to(5.0)
        with pytest.raises(StageDisconnected, match="reset mid-session") as caught:
            stage.move_to(6.0)
        assert "Grbl 1.1h" in caught.value.reply
        sent = emulator.received
        with pytest.raises(StageDisconnected, match=r"home\(\) or unlock\(\) first"):
            stage.move_to(6.0)
        assert emulator.received == sent
        stage.home()
        assert stage.move_to(6.0) == pytest.approx(6.0, abs=2e-3)
        assert emulator.position_mm() == pytest.approx(6.0 - OFFSET_MM)
        stage.close()


def test_unlock_is_the_users_explicit_way_out_of_a_reset() -> None:
    lines = _clean_numbering(("home", "moves"))
    first_move = next(i for i, line in enumerate(lines) if line.startswith("G21 G90")) + 1
    with _emulator(faults=Faults(reset_at=first_move)) as emulator:
        stage = _homed(emulator)
        with pytest.raises(StageDisconnected):
            stage.move_to(5.0)
        stage.unlock()
        assert b"$X" in emulator.received
        assert stage.move_to(2.0) == pytest.approx(2.0, abs=2e-3)
        stage.close()


def test_stall_alarm_locks_moves_until_homing_recovers() -> None:
    with _emulator(faults=Faults(stall_on_move=1)) as emulator:
        stage = _homed(emulator)
        with pytest.raises(StageAlarm, match="ALARM:1"):
            stage.move_to(10.0)
        assert stage.needs_homing
        sent = emulator.received
        with pytest.raises(StageAlarm, match=r"in alarm \(hard limit.*home\(\) or unlock\(\)"):
            stage.move_to(10.0)
        assert emulator.received == sent
        stage.home()
        assert stage.move_to(10.0) == pytest.approx(10.0, abs=2e-3)
        stage.close()


NO_HOMING = GrblStage(
    soft_limits_mm=(0.0, 15.0),
    timeout_margin_s=0.2,
    reply_timeout_s=0.25,
    connect_timeout_s=1.0,
    homing="none",
)


def test_error_codes_are_translated() -> None:
    with (
        _emulator(NO_HOMING) as emulator,
        GrblStageDriver(NO_HOMING, port=emulator.port) as stage,
    ):
        with pytest.raises(StageRejected, match="error:5: homing cycle is not enabled"):
            stage._command("$H", 1.0)  # past the driver's own refusal: the firmware's answer


def test_settings_that_differ_from_the_profile_are_refused_on_connect() -> None:
    with _emulator() as emulator:
        wrong = SETTINGS.model_copy(update={"steps_per_mm": 400.0})
        with pytest.raises(StageRejected, match="steps per mm: profile says 400"):
            GrblStageDriver(wrong, port=emulator.port).connect()
    with _emulator() as emulator:
        wanted = SETTINGS.model_copy(update={"controller_settings": {"$21": 0.0}})
        with pytest.raises(StageRejected, match=r"\$21: profile says 0, controller has \$21=1"):
            GrblStageDriver(wanted, port=emulator.port).connect()


def test_emergency_stop_requires_homing_again() -> None:
    with _emulator() as emulator:
        stage = _homed(emulator)
        stage.emergency_stop()
        assert stage.needs_homing
        with pytest.raises(StageDisconnected):
            stage.move_to(1.0)
        stage.close()


def test_long_move_timeout_comes_from_the_motion_profile() -> None:
    slow = SETTINGS.model_copy(update={"max_speed_mm_s": 2.0, "timeout_margin_s": 0.05})
    with _emulator(slow) as emulator:
        stage = _homed(emulator, slow)
        assert stage.move_to(4.0) == pytest.approx(4.0, abs=1e-3)
        stage.close()


# --- strict reply parsing -------------------------------------------------------------------


@pytest.mark.parametrize(
    ("line", "kind", "code"),
    [
        ("ok", ReplyKind.OK, None),
        ("error:22", ReplyKind.ERROR, 22),
        ("ALARM:1", ReplyKind.ALARM, 1),
        ("[MSG:'$H'|'$X' to unlock]", ReplyKind.MESSAGE, None),
        ("[VER:1.1h.20190830:]", ReplyKind.MESSAGE, None),
        ("[GC:G0 G54 G17 G21 G90 G94 M5 M9 T0 F0 S0]", ReplyKind.MESSAGE, None),
        ("$110=500.000", ReplyKind.SETTING, 110),
        ("$N0=G20", ReplyKind.STARTUP_LINE, 0),
        ("$N1=", ReplyKind.STARTUP_LINE, 1),
        ("Grbl 1.1h ['$' for help]", ReplyKind.BANNER, None),
        (">G20G54G17:ok", ReplyKind.MESSAGE, None),
    ],
)
def test_reply_kinds(line: str, kind: ReplyKind, code: int | None) -> None:
    reply = parse_reply(line)
    assert (reply.kind, reply.code) == (kind, code)


def test_status_report_fields() -> None:
    status = parse_reply("<Hold:0|MPos:1.000,-2.500,7.250|FS:0,0|WCO:0.000,0.000,1.000>").status
    assert status is not None
    assert (status.state, status.substate, status.inches) == ("Hold", 0, False)
    assert status.mpos_mm == (1.0, -2.5, 7.25)
    assert status.wco_mm == (0.0, 0.0, 1.0)
    assert status.fields["FS"] == "0,0"


def test_a_report_in_inches_is_recognised_by_its_four_decimals() -> None:
    status = parse_reply("<Idle|MPos:0.0000,0.0000,-0.5000|FS:0.0,0>").status
    assert status is not None and status.inches
    assert status.mpos_mm == pytest.approx((0.0, 0.0, -12.7))


@pytest.mark.parametrize(
    "line",
    [
        "nk",
        "ok ok",
        "error:",
        "error:x",
        "<Walking|MPos:0,0,0>",
        "<Idle|MPos:1,a,3>",
        "<Idle|FS:0,0>",
        "Grbl 0.9j",
        "[MSG:unterminated",
        "hello",
    ],
)
def test_malformed_lines_are_refused(line: str) -> None:
    with pytest.raises(GrblReplyError):
        parse_reply(line)


def test_codes_translate_to_grbl_messages() -> None:
    assert "feed rate" in error_message(22)
    assert "hard limit" in alarm_message(1)
    assert error_message(999) == "unknown error code"


# --- trusting a position: homing since the last reset (issue 22) ----------------------------


def test_a_profile_that_homes_is_refused_against_a_controller_with_homing_disabled() -> None:
    """A stock controller ($22=0) cannot run `$H` and after every reset reads 0 wherever the
    carriage is: a profile with a homing cycle is refused on connect, naming $22."""
    with GrblEmulator(GrblEmulatorSettings(time_scale=TIME_SCALE)) as emulator:
        stock = SETTINGS.model_copy(update={"steps_per_mm": 250.0, "position_tolerance_mm": 0.004})
        with pytest.raises(StageRejected, match=r'stage\.homing = "cycle".*\$22=0') as caught:
            GrblStageDriver(stock, port=emulator.port).connect()
        assert caught.value.reply == "$22=0"
        assert b"G1" not in emulator.received and b"$H" not in emulator.received
    with _emulator() as emulator:  # homing enabled, the profile says none
        with pytest.raises(StageRejected, match=r'stage\.homing = "none".*\$22=1'):
            GrblStageDriver(NO_HOMING, port=emulator.port).connect()


def test_without_homing_readings_count_from_the_carriage_at_the_last_reset() -> None:
    with _emulator(NO_HOMING) as emulator:
        with GrblStageDriver(NO_HOMING, port=emulator.port) as stage:
            assert not stage.needs_homing and stage.reference == "power-up"
            assert stage.position() == 0.0  # MPos 0 where the carriage powered up
            with pytest.raises(StageRejected, match='homing = "none": this stage has no homing'):
                stage.home()
            assert b"$H" not in emulator.received
            assert stage.move_to(3.0) == pytest.approx(3.0, abs=2e-3)
            assert emulator.position_mm() == pytest.approx(3.0)  # reading = MPos
            assert emulator.carriage_mm() == pytest.approx(3.0)  # from where it powered up


def test_a_homing_done_before_this_connection_is_not_trusted() -> None:
    """A board that does not reset keeps its MPos between programs, but nothing tells this
    connection that no reset (a power dip while no one listened) came in between."""
    with _emulator(auto_reset=False) as emulator:
        before = Session(emulator)
        assert before.command("$H").endswith(b"ok\r\n")
        before.close()
        with GrblStageDriver(SETTINGS, port=emulator.port) as stage:
            assert stage.found_state == "Idle"
            assert stage.needs_homing and stage.reference == "none"
            sent = emulator.received
            with pytest.raises(StageNotHomed, match="no homing cycle since the controller's last"):
                stage.move_to(5.0)
            assert emulator.received == sent  # nothing sent
            stage.home()
            assert stage.reference == "homed" and not stage.needs_homing
            assert stage.move_to(5.0) == pytest.approx(5.0, abs=2e-3)


def test_a_reset_between_commands_is_noticed_before_the_next_line_is_sent() -> None:
    """A brown-out while the driver waits for nothing: its banner waits in the input, and the
    next move must not send a line to a controller whose MPos restarted at 0."""
    with _emulator(NO_HOMING) as emulator:
        stage = GrblStageDriver(NO_HOMING, port=emulator.port)
        stage.connect()
        stage.move_to(4.0)
        emulator.power_cycle()
        _wait_for(lambda: emulator.sent.endswith(b"Grbl 1.1h ['$' for help]\r\n"))
        sent = emulator.received
        with pytest.raises(StageDisconnected, match="reset mid-session"):
            stage.move_to(6.0)
        assert emulator.received == sent  # not a byte to the reset controller
        assert stage.needs_homing and stage.reference == "none"
        assert emulator.carriage_mm() == pytest.approx(4.0)
        stage.close()


def test_a_reset_the_controller_took_a_motion_line_after_is_stopped_at_once() -> None:
    """The controller browns out just before the move's line arrives, boots with $22=0 (no
    lock) and runs the line from its new zero: the banner ahead of the line's `ok` tells the
    driver, which resets the controller at once, so the carriage stops short."""
    lines = _clean_numbering(("moves",), NO_HOMING)
    second_move = [i for i, line in enumerate(lines) if line.startswith("G21 G90")][1] + 1
    slow = NO_HOMING.model_copy(update={"max_speed_mm_s": 1.0})
    with _emulator(slow, Faults(reset_before=second_move), time_scale=0.2) as emulator:
        stage = GrblStageDriver(slow, port=emulator.port)
        stage.connect()
        stage.move_to(5.0)
        with pytest.raises(StageDisconnected, match="reset again at once") as caught:
            stage.move_to(6.0)  # the controller takes it as 6 mm beyond the carriage at 5.0
        assert "Grbl 1.1h" in caught.value.reply
        assert b"ALARM:3" in emulator.sent  # reset while moving: stopped
        carriage_mm = emulator.carriage_mm()
        assert 5.0 <= carriage_mm < 11.0
        assert emulator.state() == "Alarm"
        stage.close()
        assert emulator.carriage_mm() == carriage_mm  # at rest


def test_notice_unasked_marks_a_reset_between_requests() -> None:
    with _emulator() as emulator:
        stage = _homed(emulator)
        assert stage.notice_unasked() is False
        emulator.power_cycle()
        _wait_for(lambda: emulator.sent.endswith(b"to unlock]\r\n"))
        assert stage.notice_unasked() is True
        assert stage.needs_homing and stage.reference == "none"
        stage.home()
        assert stage.move_to(5.0) == pytest.approx(5.0, abs=2e-3)
        stage.close()


# --- overrides, timeouts, WPos reports (issue 22) ------------------------------------------


def test_a_feed_override_left_at_10_percent_is_set_back_before_the_move() -> None:
    """Another program left `Ov:10`: at 10 % the move would take ten times its timeout."""
    with _emulator(auto_reset=False, time_scale=0.2) as emulator:
        before = Session(emulator)
        before.command("$H")
        before.port.write(b"\x92" * 9 + b"\x96")  # feed 10 %, rapid 50 %
        before.command("G4 P0")
        assert emulator.overrides_pct() == (10, 50, 100)
        before.close()
        with GrblStageDriver(SETTINGS, port=emulator.port) as stage:
            stage.home()
            assert stage.move_to(3.0) == pytest.approx(3.0, abs=2e-3)
            assert emulator.overrides_pct() == (100, 100, 100)
            assert b"\x90\x95" in emulator.received


def test_a_move_that_times_out_while_moving_is_stopped_and_says_so() -> None:
    """A machine four times slower than the profile's motion (time scale 4): the driver's
    deadline passes mid-move; it holds the stage and waits for rest instead of leaving it
    running, and says so."""
    brisk = SETTINGS.model_copy(update={"timeout_margin_s": 1.0, "max_speed_mm_s": 5.0})
    with _emulator(brisk, time_scale=4.0) as emulator:
        stage = GrblStageDriver(brisk, port=emulator.port)
        stage.connect()
        stage.unlock()  # at MPos 0, reading 17: unverified, enough for this test
        with pytest.raises(StageTimeout, match=r"still moving \(Run\): stopped it") as caught:
            stage.move_to(7.0)  # 10 mm: 2.1 s of motion, 8.4 s of wall time
        assert "no 'ok'" in caught.value.detail
        assert emulator.state() == "Idle"
        stopped_mm = emulator.position_mm()
        assert -10.0 < stopped_mm < 0.0  # short of the target
        assert stage.position() == pytest.approx(stopped_mm + OFFSET_MM, abs=1e-3)
        assert emulator.position_mm() == stopped_mm  # a round trip later: at rest
        assert b"ALARM" not in emulator.sent  # held to rest, then reset: no ALARM:3
        stage.close()


def test_work_position_reports_wait_for_the_work_offset() -> None:
    """`$10=0`: reports carry WPos, and WCO only now and then; MPos is WPos + WCO."""
    wpos = SETTINGS.model_copy(update={"controller_settings": {"$24": 300.0, "$10": 0.0}})
    with _emulator(wpos, auto_reset=False) as emulator:
        before = Session(emulator)
        before.command("$H")
        before.command("G92 Z7")  # a work offset left by another program
        for _ in range(3):  # reports that used up this cycle's WCO
            before.port.write(b"?")
            assert b"WPos" in before.port.readline()
        before.close()
        with GrblStageDriver(wpos, port=emulator.port) as stage:
            stage.home()
            assert stage.position() == pytest.approx(16.0, abs=1e-3)
            assert stage.move_to(5.0) == pytest.approx(5.0, abs=2e-3)
            assert emulator.position_mm() == pytest.approx(5.0 - OFFSET_MM)


def test_an_alarm_lock_message_without_its_banner_shows_a_reset() -> None:
    """The banner of a reset can be lost to line noise; the `[MSG:'$H'|'$X' to unlock]` that
    follows it still shows the reset (sent here by itself, as the emulator's output)."""
    with _emulator() as emulator:
        stage = _homed(emulator)
        assert stage.notice_unasked() is False
        with emulator._lock:  # the emulator's own output path, unasked
            emulator._push("[MSG:'$H'|'$X' to unlock]")
        _wait_for(lambda: emulator.sent.endswith(b"to unlock]\r\n"))
        assert stage.notice_unasked() is True
        assert stage.needs_homing and stage.reference == "none"
        stage.close()
