"""GRBL emulator fidelity: raw bytes through pyserial, as GRBL 1.1h answers them.

Each test shows one behaviour of the real firmware (gnea/grbl 1.1h: interface.md, and its
sources for what the docs leave out). Timing checks give a lower bound (the emulator must not
finish early) and a generous upper one.
"""

from __future__ import annotations

import math
import os
import re
import time

import pytest
import serial

from zcam.sim.emulators import make_emulator
from zcam.sim.faults import Faults
from zcam.sim.grbl import GrblEmulator, GrblEmulatorSettings
from zcam.sim.motion import move_duration_s

BANNER = b"\r\nGrbl 1.1h ['$' for help]\r\n"
UNLOCK = b"[MSG:'$H'|'$X' to unlock]\r\n"
STATUS = re.compile(
    rb"<(Idle|Run|Jog|Hold:[01]|Home|Alarm|Check|Sleep)\|(MPos|WPos):(-?\d+\.\d{3,4}),"
    rb"(-?\d+\.\d{3,4}),(-?\d+\.\d{3,4})(\|[^>]*)?>\r\n"
)
SCALE = 0.02
BENCH = {20: 1, 21: 1, 22: 1, 102: 800.0, 112: 600.0, 122: 50.0, 132: 20.0}
"""A homing rig (homing, soft and hard limits) on Z at 800 steps/mm, 600 mm/min, 50 mm/s²."""


class Link:
    """A pyserial port to an emulator, with helpers that read whole replies."""

    def __init__(self, emulator: GrblEmulator, timeout_s: float = 2.0, greet: bool = True) -> None:
        self.emulator = emulator
        self.port = serial.Serial(emulator.port, 115200, timeout=timeout_s)
        self.greeting = b""
        if greet:
            end = UNLOCK if emulator.setting(22) else BANNER
            self.greeting = self.port.read_until(end)

    def line(self) -> bytes:
        return self.port.readline()

    def command(self, text: str) -> list[bytes]:
        """Send one line; return every reply line up to and including its ok/error."""
        self.port.write(text.encode() + b"\n")
        return self.replies(text)

    def replies(self, text: str = "") -> list[bytes]:
        lines = []
        while True:
            line = self.port.readline()
            assert line, f"no reply to {text!r} after {lines}"
            lines.append(line)
            if line == b"ok\r\n" or line.startswith(b"error:"):
                return lines

    def report(self) -> bytes:
        self.port.write(b"?")
        return self.port.readline()

    def status(self) -> re.Match:
        line = self.report()
        match = STATUS.fullmatch(line)
        assert match, f"malformed status report {line!r}"
        return match

    def z(self) -> float:
        return float(self.status().group(5))

    def close(self) -> None:
        self.port.close()


def _emulator(**settings) -> GrblEmulator:
    faults = settings.pop("faults", None)
    settings.setdefault("time_scale", SCALE)
    return GrblEmulator(GrblEmulatorSettings(**settings), faults)


@pytest.fixture
def grbl():
    with _emulator() as emulator:
        link = Link(emulator)
        yield link
        link.close()


@pytest.fixture
def homed():
    """A homing rig, homed: MPos Z = -$27 = -1.000, workspace [-20, 0]."""
    with _emulator(overrides=BENCH) as emulator:
        link = Link(emulator)
        assert link.command("$H") == [b"ok\r\n"]
        yield link
        link.close()


def _wait_closed(emulator: GrblEmulator, timeout_s: float = 10.0) -> None:
    """Until the emulator has seen its client close the port (an event, waited for)."""
    deadline = time.monotonic() + timeout_s
    while emulator.connected:
        assert time.monotonic() < deadline, "the emulator never saw the port closed"
        time.sleep(0.002)


def _unplugged(emulator, created_ns: int, timeout_s: float = 10.0) -> bool:
    """Whether the emulator closed its pty (an event, waited for): the serving thread has let
    go of the client, and the node is gone or is a new one (another program on the machine may
    have been given the same number since)."""
    deadline = time.monotonic() + timeout_s
    while emulator.connected and time.monotonic() < deadline:
        time.sleep(0.005)
    try:
        return not emulator.connected and os.stat(emulator.port).st_ctime_ns != created_ns
    except FileNotFoundError:
        return not emulator.connected


def _wait_state(link: Link, state: bytes, timeout_s: float = 2.0) -> re.Match:
    deadline = time.monotonic() + timeout_s
    while True:
        match = link.status()
        if match.group(1) == state or time.monotonic() > deadline:
            return match
        time.sleep(0.005)


# --- start-up, identity, settings ------------------------------------------------------------


def test_stock_defaults_boot_idle_without_the_alarm_lock(grbl):
    assert grbl.greeting == BANNER
    assert grbl.status().group(1) == b"Idle"
    listing = grbl.command("$$")
    settings = dict(re.match(rb"\$(\d+)=(\S+)\r\n", line).groups() for line in listing[:-1])
    stock = {b"20": b"0", b"21": b"0", b"22": b"0", b"23": b"0", b"25": b"500.000"}
    stock |= {b"27": b"1.000", b"13": b"0", b"10": b"1"}
    for axis in (b"0", b"1", b"2"):
        stock |= {b"10" + axis: b"250.000", b"11" + axis: b"500.000"}
        stock |= {b"12" + axis: b"10.000", b"13" + axis: b"200.000"}
    assert {k: settings[k] for k in stock} == stock
    assert grbl.command("G0 Z-1") == [b"ok\r\n"]  # no alarm lock: G-code runs at once


def test_build_info_says_1_1h_20190830(grbl):
    assert grbl.command("$I") == [b"[VER:1.1h.20190830:]\r\n", b"[OPT:V,15,128]\r\n", b"ok\r\n"]
    assert grbl.command("$I=rig 7") == [b"ok\r\n"]
    assert grbl.command("$I")[0] == b"[VER:1.1h.20190830:RIG7]\r\n"


def test_homing_enabled_boots_locked_in_alarm_and_x_unlocks():
    with _emulator(overrides={22: 1}) as emulator:
        link = Link(emulator)
        assert link.greeting == BANNER + UNLOCK
        assert link.status().group(1) == b"Alarm"
        assert link.command("G0 Z-1") == [b"error:9\r\n"]
        assert link.command("$X") == [b"[MSG:Caution: Unlocked]\r\n", b"ok\r\n"]
        assert link.status().group(0) == b"<Idle|MPos:0.000,0.000,0.000|FS:0,0|Ov:100,100,100>\r\n"
        link.close()


def test_help_parser_state_and_settings_checks(grbl):
    assert grbl.command("$")[0].startswith(b"[HLP:$$ $# $G $I $N")
    assert grbl.command("$G") == [b"[GC:G0 G54 G17 G21 G90 G94 M5 M9 T0 F0 S0]\r\n", b"ok\r\n"]
    assert grbl.command("$112=1200") == [b"ok\r\n"]
    assert b"$112=1200.000\r\n" in grbl.command("$$")
    assert grbl.command("$112=abc") == [b"error:2\r\n"]
    assert grbl.command("$112=1x") == [b"error:3\r\n"]
    assert grbl.command("$112=-1") == [b"error:4\r\n"]
    assert grbl.command("$0=2") == [b"error:6\r\n"]
    assert grbl.command("$999=1") == [b"error:3\r\n"]
    assert grbl.command("$20=1") == [b"error:10\r\n"]  # soft limits need homing
    assert grbl.command("$H") == [b"error:5\r\n"]


def test_stock_firmware_takes_any_step_rate_and_the_build_option_checks_it(grbl):
    """Stock 1.1h compiles MAX_STEP_RATE_HZ out (config.h): $110=999999 is taken."""
    assert grbl.command("$110=999999") == [b"ok\r\n"]
    assert grbl.command("$102=8000") == [b"ok\r\n"]
    with _emulator(max_step_rate_hz=30_000) as emulator:
        link = Link(emulator)
        assert link.command("$112=1200") == [b"ok\r\n"]
        assert link.command("$102=8000") == [b"error:12\r\n"]  # 8000 x 1200 mm/min > 30 kHz
        assert link.command("$112=999999") == [b"error:12\r\n"]
        link.close()


# --- port and power ------------------------------------------------------------------------


def test_opening_the_port_resets_the_board_with_auto_reset():
    with _emulator() as emulator:
        link = Link(emulator)
        assert link.command("G0 Z-2") == [b"ok\r\n"]
        assert link.command("G4 P0") == [b"ok\r\n"]
        link.close()
        _wait_closed(emulator)  # the pty shows the port closed (EIO) only while none holds it
        link = Link(emulator)  # auto-reset: the banner again, the position lost
        assert link.greeting == BANNER
        assert link.z() == 0.0
        link.close()


def test_without_auto_reset_position_modes_hold_alarm_and_motion_survive_reconnection():
    overrides = {112: 60.0, 122: 50.0}
    with _emulator(auto_reset=False, overrides=overrides, time_scale=0.2) as emulator:
        link = Link(emulator, greet=False)
        assert link.command("G20") == [b"ok\r\n"]
        assert link.command("G0 Z-0.1") == [b"ok\r\n"]  # inches: -2.54 mm, 0.5 s of wall time
        link.close()
        link = Link(emulator, greet=False)
        link.port.timeout = 0.05
        assert link.port.read(64) == b""  # no banner: the board did not reset
        link.port.timeout = 2.0
        assert link.status().group(1) == b"Run"  # still moving
        assert link.command("$G")[0].split()[3] == b"G20"
        link.port.write(b"!")
        link.close()
        link = Link(emulator, greet=False)
        assert _wait_state(link, b"Hold:0").group(1) == b"Hold:0"  # the hold survives
        link.port.write(b"~")
        assert link.command("G4 P0") == [b"ok\r\n"]
        assert link.z() == -2.54
        assert link.command("$22=1") == [b"ok\r\n"]
        assert link.command("$20=1") == [b"ok\r\n"]
        link.port.write(b"G0 Z5\n")  # outside [-200, 0]: a critical alarm
        assert link.line() == b"ALARM:2\r\n"
        link.close()
        link = Link(emulator, timeout_s=0.1, greet=False)
        assert link.report() == b""  # the critical alarm survives: `?` is ignored
        link.close()


# --- positions and reports -----------------------------------------------------------------


def test_machine_position_is_in_whole_steps(grbl):
    assert grbl.command("G1 Z-1.0013 F300") == [b"ok\r\n"]  # 250.325 steps: 250
    assert grbl.command("G1 Z-1.0021") == [b"ok\r\n"]  # 250.525 steps: 251
    assert grbl.command("G1 Z-2.5 F60") == [b"ok\r\n"]
    seen = set()
    while (match := grbl.status()).group(1) == b"Run":
        seen.add(float(match.group(5)))
        time.sleep(0.002)
    steps = {round(z * 250, 6) for z in seen}
    assert seen and all(s == round(s) for s in steps)
    assert grbl.emulator.position_mm() == -2.5
    grbl.command("G1 Z-1.0021 F300")
    grbl.command("G4 P0")
    assert grbl.emulator.position_mm() == pytest.approx(-1.004, abs=1e-12)


def test_wco_on_the_first_report_then_every_tenth_and_overrides_on_the_report_after(grbl):
    reports = [grbl.report() for _ in range(22)]
    with_wco = [i for i, r in enumerate(reports) if b"|WCO:0.000,0.000,0.000" in r]
    with_ov = [i for i, r in enumerate(reports) if b"|Ov:100,100,100" in r]
    assert with_wco == [0, 10, 20]
    assert with_ov == [1, 11, 21]
    assert grbl.command("G92 Z5") == [b"ok\r\n"]  # an offset change shows at once
    assert b"|WCO:0.000,0.000,-5.000" in grbl.report()


def test_report_inches_prints_four_decimals(grbl):
    grbl.command("G0 Z-2.54")
    grbl.command("G4 P0")
    assert grbl.command("$13=1") == [b"ok\r\n"]
    assert grbl.status().group(0).startswith(b"<Idle|MPos:0.0000,0.0000,-0.1000|FS:0.0,0")
    assert grbl.command("$G")[0].endswith(b"F0.0 S0]\r\n")


def test_status_mask_reports_work_position_and_buffer(grbl):
    grbl.command("G10 L20 P1 Z2")  # the current position is Z2 in G54
    assert grbl.command("$10=2") == [b"ok\r\n"]
    assert grbl.status().group(0).startswith(b"<Idle|WPos:0.000,0.000,2.000|Bf:15,128|FS:0,0")


# --- motion --------------------------------------------------------------------------------


def test_crlf_is_two_lines_with_two_oks(grbl):
    grbl.port.write(b"G21\r\n")
    assert [grbl.line(), grbl.line()] == [b"ok\r\n", b"ok\r\n"]


def test_move_takes_its_trapezoid_time_and_dwell_syncs_the_planner(homed):
    expected_s = move_duration_s(8.0, 600.0 / 60.0, 50.0) * SCALE
    start = time.monotonic()
    homed.port.write(b"G90 G0 Z-9\nG4 P0\n")
    assert homed.line() == b"ok\r\n"  # queued at once
    assert homed.status().group(1) == b"Run"
    assert homed.line() == b"ok\r\n"  # the dwell: only after the move
    elapsed = time.monotonic() - start
    assert expected_s <= elapsed < expected_s + 0.5
    assert homed.status().group(0).startswith(b"<Idle|MPos:-1.000,-1.000,-9.000|FS:0,0")
    assert homed.emulator.position_mm() == pytest.approx(-9.0)


def test_relative_moves_feed_rate_and_inches(grbl):
    assert grbl.command("G91 G1 Z-2 F300") == [b"ok\r\n"]
    assert grbl.command("Z-1.5") == [b"ok\r\n"]
    assert grbl.command("G20 G90 G0 Z-0.1") == [b"ok\r\n"]
    assert grbl.command("G4 P0") == [b"ok\r\n"]
    assert grbl.z() == pytest.approx(-2.54)


def test_spindle_and_coolant_changes_hold_their_ok_until_motion_ends(grbl):
    for line in ("M3 S1000", "M5", "M8", "M9"):
        grbl.command("G1 Z-0.5 F30" if grbl.z() == 0.0 else "G1 Z0 F30")
        assert grbl.status().group(1) == b"Run"
        assert grbl.command(line) == [b"ok\r\n"]
        assert grbl.status().group(1) == b"Idle", line
    assert grbl.command("M9") == [b"ok\r\n"]  # no change: no wait
    assert grbl.command("G1 Z-0.5 F30 M8") == [b"ok\r\n"]  # synced before the move: queued
    assert grbl.status().group(1) == b"Run"


# --- feed hold and real-time commands -----------------------------------------------------


def test_hold_report_sequence_old_state_then_decelerating_then_held(homed):
    homed.command("$112=30")  # 0.5 mm/s: 28 s of motion, 0.56 s of wall time
    homed.command("G0 Z-15")
    while homed.z() > -2.0:  # under way, 13 mm to go
        pass
    homed.port.write(b"!?")
    assert STATUS.fullmatch(homed.line()).group(1) == b"Run"  # one report from before the hold
    assert _wait_state(homed, b"Hold:0").group(1) == b"Hold:0"
    held_at = homed.z()
    assert -15.0 < held_at < -1.0
    time.sleep(0.05)
    assert homed.z() == held_at
    homed.port.write(b"~")
    assert homed.command("G4 P0") == [b"ok\r\n"]
    assert homed.status().group(0).startswith(b"<Idle|MPos:-1.000,-1.000,-15.000|FS:0,0")


def test_no_line_is_answered_during_a_hold_until_resume(homed):
    homed.command("$112=120")
    homed.command("G0 Z-15")
    homed.port.write(b"!")
    _wait_state(homed, b"Hold:0")
    homed.port.timeout = 0.1
    homed.port.write(b"$$\n")
    assert homed.port.read(16) == b""  # not answered while held (read times out)
    homed.port.timeout = 2.0
    homed.port.write(b"~")
    assert homed.replies() == [b"error:8\r\n"]  # after `~` the move runs again: not Idle
    homed.port.write(b"!")
    _wait_state(homed, b"Hold:0")
    homed.port.write(b"\x18")
    assert homed.port.read_until(BANNER) == BANNER  # a reset at rest: no alarm


def test_feed_hold_on_an_idle_machine_holds_at_once(grbl):
    grbl.port.write(b"!?")
    assert STATUS.fullmatch(grbl.line()).group(1) == b"Idle"  # the report before the hold
    assert grbl.status().group(1) == b"Hold:0"
    grbl.port.timeout = 0.1
    grbl.port.write(b"$G\n")
    assert grbl.port.read(8) == b""
    grbl.port.timeout = 2.0
    grbl.port.write(b"~")
    assert grbl.replies()[-1] == b"ok\r\n"
    assert grbl.status().group(1) == b"Idle"


def test_soft_reset_while_moving_raises_alarm_3(homed):
    homed.command("$112=6")  # 0.1 mm/s: 140 s of motion, 2.8 s of wall time
    homed.command("G0 Z-15")
    homed.port.write(b"\x18")
    assert homed.port.read_until(UNLOCK) == b"ALARM:3\r\n" + BANNER + UNLOCK
    assert homed.status().group(1) == b"Alarm"


@pytest.mark.parametrize(
    ("order", "expected"),
    [("alarm-ok", [b"ALARM:3\r\n", b"ok\r\n"]), ("ok-alarm", [b"ok\r\n", b"ALARM:3\r\n"])],
)
def test_reset_with_a_line_pending_answers_ok_and_alarm_3_in_either_order(order, expected):
    with _emulator(overrides=BENCH, reset_reply_order=order) as emulator:
        link = Link(emulator)
        link.command("$H")
        link.command("$112=6")  # 140 s of motion, 2.8 s of wall time
        link.port.write(b"G0 Z-15\nG4 P0\n")
        assert link.line() == b"ok\r\n"  # the move is queued; the dwell waits for it
        link.port.write(b"\x18")
        assert [link.line(), link.line()] == expected
        assert link.port.read_until(UNLOCK) == BANNER + UNLOCK
        link.close()


def test_soft_reset_when_idle_prints_banner_only(grbl):
    grbl.port.write(b"\x18")
    assert grbl.port.read_until(BANNER) == BANNER
    assert grbl.status().group(1) == b"Idle"


def test_jog_and_jog_cancel(homed):
    assert homed.command("$J=G91 Z-10 F60") == [b"ok\r\n"]
    assert homed.status().group(1) == b"Jog"
    assert homed.command("G0 Z-2") == [b"error:9\r\n"]
    homed.port.write(b"\x85")
    stopped = _wait_state(homed, b"Idle")
    assert -11.0 < float(stopped.group(5)) < -1.0
    assert homed.command("$J=G21 G91 G53 Z-1 F60") == [b"ok\r\n"]  # units, distance, G53 allowed
    assert homed.command("$J=G1 Z-1 F60") == [b"error:16\r\n"]
    assert homed.command("$J Z-1") == [b"error:3\r\n"]


# --- limits and homing ---------------------------------------------------------------------


def test_soft_limit_workspace_is_minus_travel_to_zero(homed):
    assert homed.z() == -1.0
    assert homed.command("$J=G53 Z-25 F600") == [b"error:15\r\n"]
    assert homed.command("G53 G0 Z-20") == [b"ok\r\n"]
    assert homed.command("G4 P0") == [b"ok\r\n"]
    homed.port.write(b"G53 G0 Z0.5\n")
    assert homed.line() == b"ALARM:2\r\n"
    assert homed.line() == b"[MSG:Reset to continue]\r\n"
    assert homed.emulator.position_mm() == -20.0


def test_a_critical_alarm_ignores_everything_but_a_reset(homed):
    homed.port.write(b"G53 G0 Z5\n")
    assert homed.port.read_until(b"continue]\r\n").endswith(b"[MSG:Reset to continue]\r\n")
    homed.port.timeout = 0.2
    homed.port.write(b"?")
    assert homed.line() == b""  # `?` is ignored
    homed.port.write(b"G53 G0 Z-2\n$$\n")  # discarded
    assert homed.line() == b""
    homed.port.timeout = 2.0
    homed.port.write(b"\x18")
    assert homed.port.read_until(UNLOCK) == b"ok\r\n" + BANNER + UNLOCK  # the pending line unwinds
    assert homed.status().group(1) == b"Alarm"
    assert homed.emulator.position_mm() == -1.0  # position retained


@pytest.mark.parametrize(
    ("dir_mask", "home_mpos", "power_on_mm"), [(0, -1.0, 2.0), (4, -19.0, 8.0)]
)
def test_homing_runs_toward_23s_direction_and_sets_mpos_from_the_pulloff(
    dir_mask, home_mpos, power_on_mm
):
    """$23 bit 2 set: Z homes toward negative; MPos after homing is -$27 or -$13x + $27."""
    overrides = BENCH | {23: dir_mask}
    settings = {"home_motor_mm": 5.0, "power_on_carriage_mm": power_on_mm}
    with _emulator(overrides=overrides, **settings) as emulator:
        link = Link(emulator)
        switch = emulator.home_switch_mm
        assert (switch > 5.0) == (dir_mask == 0)
        assert link.command("$H") == [b"ok\r\n"]
        assert link.z() == home_mpos
        assert emulator.carriage_mm() == pytest.approx(5.0, abs=1e-9)
        link.close()


def test_homing_with_steps_error_and_backlash_leaves_the_motor_at_home():
    settings = {"home_motor_mm": 10.0, "power_on_carriage_mm": 4.0, "overrides": BENCH}
    with _emulator(steps_error_rel=0.01, backlash_mm=0.05, **settings) as emulator:
        link = Link(emulator)
        assert link.command("$H") == [b"ok\r\n"]
        # The final pull-off moved toward -: the carriage trails the motor by the backlash.
        assert emulator.carriage_mm() == pytest.approx(10.0 + 0.05)
        link.command("G53 G0 Z-7")  # 6 mm below home, the carriage still trailing
        link.command("G4 P0")
        assert emulator.position_mm() == pytest.approx(-7.0)
        assert emulator.carriage_mm() == pytest.approx(10.0 - 6.0 * 1.01 + 0.05)
        link.command("G53 G0 Z-5")  # back up: first the play, then the carriage rides
        link.command("G4 P0")
        assert emulator.carriage_mm() == pytest.approx(10.0 - 4.0 * 1.01)


def test_homing_without_a_switch_in_reach_fails_with_alarm_9_then_resets():
    # The carriage powers up more than 1.5 x $132 below the switch: the seek never finds it.
    with _emulator(overrides=BENCH, home_motor_mm=0.0, power_on_carriage_mm=-40.0) as emulator:
        link = Link(emulator)
        link.port.write(b"$H\n")
        assert link.port.read_until(UNLOCK) == b"ALARM:9\r\nok\r\n" + BANNER + UNLOCK
        assert link.status().group(1) == b"Alarm"
        link.close()


def test_hard_limit_raises_alarm_1_when_the_carriage_reaches_a_switch():
    # Unhomed, the machine believes MPos 0 while the carriage is 0.5 mm below the switch.
    overrides = BENCH | {20: 0}
    with _emulator(overrides=overrides, home_motor_mm=0.0, power_on_carriage_mm=0.5) as emulator:
        link = Link(emulator)
        link.command("$X")
        assert link.command("G0 Z2") == [b"ok\r\n"]
        assert link.line() == b"ALARM:1\r\n"
        assert link.line() == b"[MSG:Reset to continue]\r\n"
        assert emulator.carriage_mm() == pytest.approx(emulator.home_switch_mm)
        link.close()


# --- the parser --------------------------------------------------------------------------


def test_error_codes_follow_the_firmwares_checks(grbl):
    assert grbl.command("G0 Z") == [b"error:2\r\n"]
    assert grbl.command("G0 Z1.2.3") == [b"error:1\r\n"]
    assert grbl.command("G2 Z1") == [b"error:22\r\n"]  # arcs need a feed rate first
    assert grbl.command("G38.2 Z-1") == [b"error:22\r\n"]  # so does probing
    assert grbl.command("G38.1 Z-1") == [b"error:20\r\n"]
    assert grbl.command("G0 G1 Z1") == [b"error:24\r\n"]  # axis-command conflict first
    assert grbl.command("G17 G18") == [b"error:21\r\n"]
    assert grbl.command("G1 Z-1") == [b"error:22\r\n"]
    assert grbl.command("G0 Z-1 Z-2") == [b"error:25\r\n"]
    assert grbl.command("G4") == [b"error:28\r\n"]
    assert grbl.command("G80 Z1") == [b"error:31\r\n"]
    assert grbl.command("G0 Z-1 P1") == [b"error:36\r\n"]
    assert grbl.command("G53 G80") == [b"error:30\r\n"]
    assert grbl.command("G92") == [b"error:26\r\n"]
    assert grbl.command("T256") == [b"error:38\r\n"]
    assert grbl.command("N10000000 G0") == [b"ok\r\n"]
    assert grbl.command("N10000001 G0") == [b"error:27\r\n"]
    assert grbl.command("Z" + "1" * 80) == [b"error:11\r\n"]
    assert grbl.command("g0 z-0.1 (comment) ; more") == [b"ok\r\n"]
    assert grbl.command("") == [b"ok\r\n"]


def test_a_rejected_line_changes_no_modal_state(grbl):
    before = grbl.command("$G")
    assert grbl.command("G20 G91 F100 G0 G1 Z1") == [b"error:24\r\n"]
    assert grbl.command("G20 G91 M3 S500 Z1 Z2") == [b"error:25\r\n"]
    assert grbl.command("$G") == before


def test_offsets_reference_points_and_coordinate_systems(grbl):
    grbl.command("G0 Z-3")
    grbl.command("G4 P0")
    assert grbl.command("G92 Z1") == [b"ok\r\n"]  # WPos Z1 here: G92 Z = -4
    assert grbl.command("G10 L20 P2 Z0") == [b"ok\r\n"]  # G55 Z so that WPos would be 0
    assert grbl.command("G28.1") == [b"ok\r\n"]
    parameters = grbl.command("$#")
    assert b"[G55:0.000,0.000,1.000]\r\n" in parameters
    assert b"[G28:0.000,0.000,-3.000]\r\n" in parameters
    assert b"[G92:0.000,0.000,-4.000]\r\n" in parameters
    assert grbl.command("G92.1") == [b"ok\r\n"]
    assert b"[G92:0.000,0.000,0.000]\r\n" in grbl.command("$#")
    assert grbl.command("G0 Z-5") == [b"ok\r\n"]
    assert grbl.command("G28") == [b"ok\r\n"]  # back to the stored point
    assert grbl.command("G4 P0") == [b"ok\r\n"]
    assert grbl.z() == -3.0


def test_startup_lines_are_executed_stored_and_run_after_every_reset(grbl):
    assert grbl.command("$N0=G20") == [b"ok\r\n"]  # executed now, too
    assert grbl.command("$G")[0].split()[3] == b"G20"
    assert grbl.command("$N") == [b"$N0=G20\r\n", b"$N1=\r\n", b"ok\r\n"]
    assert grbl.command("$N1=G17 G18") == [b"error:21\r\n"]  # checked by running it
    grbl.command("G21")
    grbl.port.write(b"\x18")
    assert grbl.port.read_until(b">G20:ok\r\n") == BANNER + b">G20:ok\r\n"
    assert grbl.command("$G")[0].split()[3] == b"G20"


def test_check_mode_parses_without_moving_and_leaving_it_resets(grbl):
    assert grbl.command("$C") == [b"[MSG:Enabled]\r\n", b"ok\r\n"]
    assert grbl.status().group(1) == b"Check"
    assert grbl.command("G0 Z-5") == [b"ok\r\n"]
    assert grbl.command("G4 P0") == [b"ok\r\n"]
    assert grbl.z() == 0.0
    grbl.port.write(b"$C\n")
    assert grbl.port.read_until(BANNER) == b"[MSG:Disabled]\r\nok\r\n" + BANNER
    assert grbl.status().group(1) == b"Idle"


def test_sleep_answers_no_line_and_a_reset_wakes_it_into_alarm(grbl):
    assert grbl.command("$SLP") == [b"ok\r\n"]
    assert grbl.line() == b"[MSG:Sleeping]\r\n"
    assert grbl.status().group(1) == b"Sleep"
    grbl.port.timeout = 0.2
    grbl.port.write(b"$G\n")
    assert grbl.line() == b""
    grbl.port.timeout = 2.0
    grbl.port.write(b"\x18")
    assert grbl.port.read_until(UNLOCK) == BANNER + UNLOCK


# --- faults --------------------------------------------------------------------------------


def test_fault_drop_reply():
    with _emulator(faults=Faults(drop_reply_to=2)) as emulator:
        link = Link(emulator)
        link.port.write(b"$X\n$I\n$G\n")
        assert link.line() == b"ok\r\n"
        assert link.line().startswith(b"[GC:")
        assert emulator.received == b"$X\n$I\n$G\n"


def test_fault_corrupt_reply():
    with _emulator(faults=Faults(corrupt_reply_to=1)) as emulator:
        link = Link(emulator)
        assert link.command("$I") == [
            b"ZVER:1.1h.20190830:]\r\n",
            b"[OPT:V,15,128]\r\n",
            b"ok\r\n",
        ]
        assert link.command("$X") == [b"ok\r\n"]


def test_fault_reply_delay():
    with _emulator(faults=Faults(reply_delay_s=0.3)) as emulator:
        link = Link(emulator)
        start = time.monotonic()
        assert link.command("G21") == [b"ok\r\n"]
        assert time.monotonic() - start >= 0.3


def test_fault_stall_raises_alarm_and_stops_the_carriage():
    with _emulator(faults=Faults(stall_on_move=2, stall_fraction=0.5)) as emulator:
        link = Link(emulator)
        link.command("G0 Z-2")
        link.command("G0 Z-6")
        assert link.line() == b"ALARM:1\r\n"
        assert link.line() == b"[MSG:Reset to continue]\r\n"
        assert emulator.position_mm() == pytest.approx(-4.0)
        assert emulator.carriage_mm() == pytest.approx(-4.0)


def test_fault_spontaneous_reset_loses_the_position():
    with _emulator(overrides=BENCH, faults=Faults(reset_at=4)) as emulator:
        link = Link(emulator)
        link.command("$H")
        link.command("G0 Z-5")
        link.command("G4 P0")
        link.port.write(b"G0 Z-7\n")
        assert link.port.read_until(UNLOCK) == BANNER + UNLOCK
        assert link.status().group(0).startswith(b"<Alarm|MPos:0.000,0.000,0.000|FS:0,0")
        assert emulator.carriage_mm() == pytest.approx(-4.0)  # homed carriage 0 is MPos -1


def test_fault_disconnect_closes_the_pty():
    with _emulator(faults=Faults(disconnect_after=2)) as emulator:
        link = Link(emulator)
        created_ns = os.stat(emulator.port).st_ctime_ns
        assert link.command("G21") == [b"ok\r\n"]
        assert link.command("G90") == [b"ok\r\n"]
        assert _unplugged(emulator, created_ns)
        with pytest.raises(serial.SerialException):
            link.port.write(b"G21\n")
            link.port.read(1)


def test_fault_disconnect_cuts_the_board_mid_move_and_replug_powers_it_up():
    # At time_scale 1 the 10 mm move at 500 mm/min takes over a second: the cable is pulled
    # while it runs.
    settings = GrblEmulatorSettings(time_scale=1.0)
    with GrblEmulator(settings, Faults(disconnect_after=1)) as emulator:
        link = Link(emulator)
        created_ns = os.stat(emulator.port).st_ctime_ns
        assert link.command("G0 Z-10") == [b"ok\r\n"]
        link.port.write(b"G0 Z0\n?")
        assert _unplugged(emulator, created_ns)
        assert emulator.sent == BANNER + b"ok\r\n"  # no ok for G0 Z0, no status report
        with pytest.raises(serial.SerialException):
            link.port.read(1)
        stopped_mm = emulator.carriage_mm()
        time.sleep(0.1)
        # The steppers lost power with the board: the carriage stays short of the target, and
        # the line that arrived after the fault was logged but never executed.
        assert -5.0 < stopped_mm < 0.0 and emulator.carriage_mm() == stopped_mm
        assert emulator.received.endswith(b"G0 Z-10\nG0 Z0\n?")
        link.port.close()
        emulator.replug()
        link = Link(emulator)
        assert link.greeting == BANNER
        assert link.z() == 0.0
        assert link.command("G0 Z-1") == [b"ok\r\n"]
        assert link.command("G4 P0") == [b"ok\r\n"]
        assert emulator.carriage_mm() == pytest.approx(stopped_mm - 1.0)
        link.port.close()


# --- arcs and probing, as gc_execute_line and mc_arc / mc_probe_cycle do them ----------------


def test_arc_errors_come_in_the_firmwares_order(grbl):
    assert grbl.command("G2 X10 I5") == [b"error:22\r\n"]  # no feed rate: the first check
    assert grbl.command("G2 F600") == [b"error:26\r\n"]  # an explicit arc needs axis words
    assert grbl.command("G1 F600") == [b"ok\r\n"]  # sets the feed rate
    assert grbl.command("G2 Z1") == [b"error:32\r\n"]  # no axis word in the G17 plane
    assert grbl.command("G2 X10") == [b"error:35\r\n"]  # no offsets in the plane, no R
    assert grbl.command("G2 X1 Y1 R0.1") == [b"error:34\r\n"]  # radius below half the chord
    assert grbl.command("G2 X0 Y0 R1") == [b"error:33\r\n"]  # radius form: target is the start
    assert grbl.command("G2 X10 I3") == [b"error:33\r\n"]  # end 7 mm from the centre, start 3
    assert grbl.command("G2 X10 R5 I5") == [b"error:36\r\n"]  # radius form: I unused
    assert grbl.command("G53 G2 X10 I5") == [b"error:30\r\n"]
    assert grbl.command("$J=G2 X10 I5 F600") == [b"error:16\r\n"]
    assert grbl.z() == 0.0 and grbl.status().group(1) == b"Idle"  # nothing moved


def test_an_arc_runs_on_the_circle_in_chords_and_ends_at_its_target():
    """A clockwise half circle from (0, 0) to (-10, 0) about (-5, 0) passes (-5, -5)."""
    with _emulator(time_scale=0.5) as emulator:  # about a second of wall time
        grbl = Link(emulator)
        grbl.port.write(b"G2 X-10 Y0 I-5 J0 F1200\n")  # $110 caps the feed at 500 mm/min
        seen, answered, state = [], False, b"Run"
        while not answered or state != b"Idle":
            grbl.port.write(b"?")
            line = grbl.line()
            if line == b"ok\r\n":  # once the last chord is in the 15-block planner
                answered, line = True, grbl.line()
            match = STATUS.fullmatch(line)
            assert match, line
            seen.append((float(match.group(3)), float(match.group(4))))
            state = match.group(1)
        assert seen[-1] == (-10.0, 0.0)
        assert len(seen) > 10 and min(y for _, y in seen) < -4.0  # under the centre: clockwise
        for x, y in seen:  # on the circle within the chord tolerance ($12 = 0.002) and a step
            assert math.hypot(x + 5.0, y) == pytest.approx(5.0, abs=0.002 + 2 / 250)
        assert grbl.command("$G")[0].startswith(b"[GC:G2 ")
        grbl.close()


def test_probing_without_a_probe_fails_as_the_firmware_does(grbl):
    assert grbl.command("G38.2 F100") == [b"error:26\r\n"]  # no axis words
    assert grbl.command("G38.2 Z0 F100") == [b"error:33\r\n"]  # target is the current position
    assert grbl.command("G38.3 Z-1 F300") == [b"[PRB:0.000,0.000,-1.000:0]\r\n", b"ok\r\n"]
    assert grbl.status().group(1) == b"Idle"  # G38.3: no contact is no error
    assert grbl.command("G38.4 Z-2 F300") == [b"ALARM:4\r\n", b"ok\r\n"]  # not in contact
    assert grbl.z() == -1.0  # no motion
    assert grbl.command("G0 Z0") == [b"error:9\r\n"]  # ALARM:4 locks G-code
    assert grbl.command("$X") == [b"[MSG:Caution: Unlocked]\r\n", b"ok\r\n"]
    reply = grbl.command("G38.2 Z-2 F300")
    assert reply == [b"ALARM:5\r\n", b"[PRB:0.000,0.000,-1.000:0]\r\n", b"ok\r\n"]
    assert grbl.z() == -2.0  # moved the whole way: no contact
    assert grbl.status().group(1) == b"Alarm"
    assert b"[PRB:0.000,0.000,-1.000:0]\r\n" in grbl.command("$#")
    assert grbl.command("$G")[0].startswith(b"[GC:G38.2 ")


# --- overrides and a brown-out ------------------------------------------------------------


def _peak_feed_mm_min(link: Link) -> float:
    """The highest `FS:` feed while the machine runs."""
    peak = 0.0
    while (line := link.report()).startswith(b"<Run"):
        peak = max(peak, float(line.split(b"FS:")[1].split(b",")[0]))
    return peak


def _next_overrides(link: Link) -> bytes:
    """The `Ov:` of the next report, or of the one after when that one brings `WCO:` (GRBL
    puts the overrides on the report after a `WCO:` one)."""
    for _ in range(2):
        if b"|Ov:" in (report := link.report()):
            return report.split(b"|Ov:")[1].split(b"|")[0].rstrip(b">\r\n")
        assert b"|WCO:" in report, report
    raise AssertionError("no Ov: in the report after a WCO: one")


def test_overrides_scale_the_feed_and_rapid_rates_and_show_in_the_next_report():
    with _emulator(overrides=BENCH, time_scale=0.25) as emulator:  # moves of about 0.5 s
        homed = Link(emulator)
        assert homed.command("$H") == [b"ok\r\n"]
        homed.port.write(b"\x92" * 9)  # feed -10 % nine times: the 10 % floor
        assert _next_overrides(homed) == b"10,100,100"
        assert homed.command("G1 Z-3 F600") == [b"ok\r\n"]
        assert 50.0 <= _peak_feed_mm_min(homed) <= 60.0  # 10 % of 600 mm/min
        homed.port.write(b"\x90\x96")  # feed back to 100 %, rapid 50 %
        assert _next_overrides(homed) == b"100,50,100"
        assert homed.command("G0 Z-11") == [b"ok\r\n"]
        assert 250.0 <= _peak_feed_mm_min(homed) <= 300.0  # 50 % of the 600 mm/min rapid rate
        assert homed.command("G1 Z-19 F600") == [b"ok\r\n"]
        assert 550.0 <= _peak_feed_mm_min(homed) <= 600.0  # the feed override is 100 % again
        homed.port.write(b"\x92\x18")
        homed.port.read_until(BANNER)
        assert emulator.overrides_pct() == (100, 100, 100)  # a reset restores them
        homed.close()


def test_a_power_cycle_halts_the_motion_and_loses_the_position_while_connected():
    with _emulator(overrides=BENCH, time_scale=0.1) as emulator:
        link = Link(emulator)
        assert link.command("$H") == [b"ok\r\n"]
        link.command("G53 G1 Z-15 F60")  # 1.4 s of wall time
        assert _wait_state(link, b"Run").group(1) == b"Run"
        emulator.power_cycle()
        assert link.port.read_until(UNLOCK) == BANNER + UNLOCK  # no ALARM:3: a power-up
        carriage_mm = emulator.carriage_mm()
        assert link.status().group(0).startswith(b"<Alarm|MPos:0.000,0.000,0.000|")
        assert link.command("$G")[0].startswith(b"[GC:")  # a round trip later: at rest
        assert emulator.carriage_mm() == carriage_mm
        assert -14.0 < carriage_mm - emulator.home_switch_mm < 0.0
        link.close()


def test_make_emulator_without_auto_reset_keeps_the_position_across_connections():
    with make_emulator("grbl", SCALE, auto_reset=False) as emulator:
        link = Link(emulator, greet=False)
        assert link.command("G0 Z-2") == [b"ok\r\n"]
        assert link.command("G4 P0") == [b"ok\r\n"]
        link.close()
        _wait_closed(emulator)  # the pty shows the port closed (EIO) only while none holds it
        link = Link(emulator, greet=False)
        assert link.z() == -2.0
        link.close()
