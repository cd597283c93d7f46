"""Zaber ASCII emulator fidelity: raw bytes through pyserial, formats from Zaber's ASCII manual.

Checksums are checked against an independent reference: `lrc` below is written from the
manual's definition, and one value is the checksum Zaber's own client (zaber-motion 10.3)
put on `/1 1 00 get pos` on the wire. Timing checks give a lower bound (the emulator must not
finish early) and a generous upper one.
"""

from __future__ import annotations

import os
import re
import time

import pytest
import serial

from zcam.sim.faults import Faults
from zcam.sim.motion import move_duration_s
from zcam.sim.zaber import ZaberEmulator, ZaberEmulatorSettings

SCALE = 0.02
STEP_MM = 0.000047625
REPLY = re.compile(rb"@(\d\d) (\d) (OK|RJ) (IDLE|BUSY) (--|FS|WL|WR|NI) (\S+(?: \S+)*)\r\n")
ZABER_MOTION_GET_POS = b"/1 1 00 get pos:2C\n"  # as zaber-motion 10.3 sent it


def lrc(text: bytes) -> int:
    """The manual's checksum: the byte sum of the text between the marker and the colon,
    negated mod 256."""
    return (256 - sum(text) % 256) % 256


def checked(line: bytes) -> bytes:
    """A received line with its checksum verified and removed (and its CR LF)."""
    text, colon, check = line.rstrip(b"\r\n").rpartition(b":")
    assert colon, f"no checksum in {line!r}"
    assert int(check, 16) == lrc(text[1:]), f"bad checksum in {line!r}"
    assert check == check.upper() and len(check) == 2
    return text


class Link:
    def __init__(self, emulator: ZaberEmulator) -> None:
        self.emulator = emulator
        self.port = serial.Serial(emulator.port, 115200, timeout=1.0)

    def ask(self, text: str) -> tuple[bytes, ...]:
        """Send one command; return the reply's fields (address, axis, flag, status, warning, data)."""
        self.port.write(text.encode() + b"\n")
        line = self.port.readline()
        match = REPLY.fullmatch(line)
        assert match, f"malformed reply {line!r} to {text!r}"
        return match.groups()

    def wait_idle(self) -> None:
        while self.ask("/1")[3] == b"BUSY":
            time.sleep(0.005)


def _emulator(**settings) -> ZaberEmulator:
    faults = settings.pop("faults", None)
    return ZaberEmulator(ZaberEmulatorSettings(time_scale=SCALE, **settings), faults)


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


@pytest.fixture
def zaber():
    with _emulator() as emulator:
        link = Link(emulator)
        yield link
        link.port.close()


@pytest.fixture
def homed(zaber):
    zaber.ask("/1 home")
    zaber.wait_idle()
    return zaber


def test_reply_format_and_no_reference_before_homing(zaber):
    zaber.port.write(b"/\r\n")
    assert zaber.port.readline() == b"@01 0 OK IDLE WR 0\r\n"
    assert zaber.ask("/1 get pos") == (b"01", b"0", b"OK", b"IDLE", b"WR", b"0")
    assert zaber.ask("/1 home")[3:5] == (b"BUSY", b"WR")
    zaber.wait_idle()
    zaber.port.write(b"/1 1 get pos\r")
    assert zaber.port.readline() == b"@01 1 OK IDLE -- 0\r\n"


def test_rejections(homed):
    assert homed.ask("/1 frobnicate")[2:] == (b"RJ", b"IDLE", b"--", b"BADCOMMAND")
    assert homed.ask("/1 move abs ten")[2:] == (b"RJ", b"IDLE", b"--", b"BADDATA")
    assert homed.ask("/1 move abs 999999999")[5] == b"BADDATA"
    assert homed.ask("/1 move rel -1")[5] == b"BADDATA"
    assert homed.ask("/1 2 get pos")[1:] == (b"2", b"RJ", b"IDLE", b"--", b"BADAXIS")
    assert homed.ask("/1 set deviceid 3")[5] == b"BADCOMMAND"
    assert homed.ask("/1 set maxspeed 0")[5] == b"BADDATA"


def test_other_addresses_are_silent(homed):
    homed.port.write(b"/2 get pos\n")
    homed.port.timeout = 0.1
    assert homed.port.readline() == b""


def test_broadcast_is_answered_with_the_device_own_address():
    with _emulator(address=3) as emulator:
        link = Link(emulator)
        for command in (b"/\n", b"/0\n", b"/0 get pos\n", b"/0 0 07\n", b"/get deviceid\n"):
            link.port.write(command)
        assert [link.port.readline() for _ in range(5)] == [
            b"@03 0 OK IDLE WR 0\r\n",
            b"@03 0 OK IDLE WR 0\r\n",
            b"@03 0 OK IDLE WR 0\r\n",
            b"@03 0 07 OK IDLE WR 0\r\n",
            b"@03 0 OK IDLE WR 50081\r\n",
        ]
        link.port.timeout = 0.1
        link.port.write(b"/1 get pos\n")
        assert link.port.readline() == b""


def test_message_ids_are_echoed_in_two_digits(zaber):
    zaber.port.write(b"/1 1 02 get pos\n/1 1 7 get resolution\n/1 0 99\n/1 1 5 get nothing\n")
    assert zaber.port.readline() == b"@01 1 02 OK IDLE WR 0\r\n"
    assert zaber.port.readline() == b"@01 1 07 OK IDLE WR 64\r\n"
    assert zaber.port.readline() == b"@01 0 99 OK IDLE WR 0\r\n"
    assert zaber.port.readline() == b"@01 1 05 RJ IDLE WR BADCOMMAND\r\n"
    zaber.port.write(b"/1 1 100 get pos\n")
    assert zaber.port.readline() == b"@01 1 RJ IDLE WR BADMESSAGEID\r\n"


def test_checksums_are_checked_and_answered_with_a_checksum(zaber):
    assert lrc(ZABER_MOTION_GET_POS[1:-4]) == 0x2C  # the reference agrees with Zaber's client
    zaber.port.write(ZABER_MOTION_GET_POS)
    assert checked(zaber.port.readline()) == b"@01 1 00 OK IDLE WR 0"
    body = b"1 1 move abs 1000"
    zaber.port.write(b"/%s:%02X\r\n" % (body, lrc(body)))
    assert checked(zaber.port.readline()) == b"@01 1 OK BUSY WR 0"
    zaber.wait_idle()
    assert zaber.emulator.position_mm() == pytest.approx(1000 * STEP_MM)
    zaber.port.timeout = 0.2
    for wrong in (b"/1 1 move abs 2000:%02X\n" % (lrc(body) ^ 0x10), b"/1 1 move abs 2000:ZZ\n"):
        zaber.port.write(wrong)  # discarded unanswered and not executed
        assert zaber.port.readline() == b""
    assert zaber.emulator.position_mm() == pytest.approx(1000 * STEP_MM)
    zaber.port.write(b"/1 1 get pos\n")
    assert zaber.port.readline() == b"@01 1 OK IDLE WR 1000\r\n"  # no checksum asked, none sent


def test_garbled_lines_are_ignored_and_the_device_keeps_answering(zaber):
    zaber.port.timeout = 0.2
    cases = [
        (b"/1 get pos\xff:00\n", b""),  # checksum mismatch: discarded
        (b"/1 get pos:G0\n", b""),  # not a checksum: discarded
        (b"\xff\xfe\n", b""),  # not a command
        (b"/\xb2 get pos\n", b"@01 0 RJ IDLE WR BADCOMMAND\r\n"),  # a broadcast, garbled word
    ]
    for garbled, expected in cases:
        zaber.port.write(garbled)
        assert zaber.port.readline() == expected, garbled
    zaber.port.timeout = 1.0
    assert zaber.ask("/1 get deviceid")[5] == b"50081"


def test_comm_checksum_puts_a_checksum_on_every_message(zaber):
    assert zaber.ask("/1 1 set comm.checksum 1")[5] == b"DEVICEONLY"
    assert zaber.ask("/1 set comm.checksum 2")[5] == b"BADDATA"
    zaber.port.write(b"/1 set comm.checksum 1\n")
    assert checked(zaber.port.readline()) == b"@01 0 OK IDLE WR 0"
    zaber.port.write(b"/1 set comm.alert 1\n/1 1 move rel 500\n/1 help\n")
    assert checked(zaber.port.readline()) == b"@01 0 OK IDLE WR 0"
    assert checked(zaber.port.readline()) == b"@01 1 OK BUSY WR 0"
    lines = [checked(zaber.port.readline()) for _ in range(11)]
    assert b"!01 1 IDLE WR" in lines  # the alert of the move's end, wherever it fell
    assert sum(line.startswith(b"@01 0 OK ") for line in lines) == 1  # help's reply
    assert sum(line.startswith(b"#01 0 ") for line in lines) == 9  # one line per command


def test_identity_and_settings_in_native_units(homed):
    assert homed.ask("/1 get deviceid")[5] == b"50081"
    assert homed.ask("/1 get system.serial")[5] == b"12345"
    assert homed.ask("/1 get version")[5] == b"7.38"
    assert homed.ask("/1 get version.build")[5] == b"17645"
    assert homed.ask("/1 get system.axiscount")[5] == b"1"
    assert homed.ask("/1 1 get resolution")[5] == b"64"
    assert homed.ask("/1 1 get peripheralid")[5] == b"0"
    assert homed.ask("/1 get comm.alert")[5] == b"0"
    assert homed.ask("/1 get comm.checksum")[5] == b"0"
    assert homed.ask("/1 1 get deviceid")[2:] == (b"RJ", b"IDLE", b"--", b"DEVICEONLY")
    assert homed.ask("/1 set system.serial 3")[5] == b"BADCOMMAND"
    assert homed.ask("/1 get limit.max")[5] == str(round(20.0 / STEP_MM)).encode()
    assert homed.ask("/1 get maxspeed")[5] == str(round(5.0 / STEP_MM * 1.6384)).encode()
    assert homed.ask("/1 set maxspeed 100000")[2] == b"OK"
    assert homed.ask("/1 get maxspeed")[5] == b"100000"


def test_info_lines_follow_the_reply_with_its_id(homed):
    homed.port.write(b"/1 0 42 help\n/1 0 43\n")
    lines = [homed.port.readline() for _ in range(11)]
    assert lines[0] == b"@01 0 42 OK IDLE -- 0\r\n"
    info = lines[1:10]
    assert all(re.fullmatch(rb"#01 0 42 \S.*\r\n", line) for line in info), info
    assert b"#01 0 42 home\r\n" in info and b"#01 0 42 move min|max\r\n" in info
    assert lines[10] == b"@01 0 43 OK IDLE -- 0\r\n"  # the empty command: all info has come


def test_alerts_are_off_until_comm_alert_then_sent_when_the_axis_rests():
    with _emulator(faults=Faults(stall_on_move=2, stall_fraction=0.5)) as emulator:
        link = Link(emulator)
        link.ask("/1 home")
        link.wait_idle()
        link.port.timeout = 0.1
        assert link.port.readline() == b""  # no alert while comm.alert is 0
        assert link.ask("/1 set comm.alert 1")[2] == b"OK"
        link.port.timeout = 1.0
        link.port.write(b"/1 1 move abs 20000\n")
        assert link.port.readline() == b"@01 1 OK BUSY -- 0\r\n"
        assert link.port.readline() == b"!01 1 IDLE --\r\n"
        assert emulator.position_mm() == pytest.approx(20000 * STEP_MM)
        link.port.write(b"/1 1 move abs 60000\n")  # the stalling move: the alert shows FS
        assert link.port.readline() == b"@01 1 OK BUSY -- 0\r\n"
        assert link.port.readline() == b"!01 1 IDLE FS\r\n"
        assert emulator.position_mm() == pytest.approx(40000 * STEP_MM)
        link.port.write(b"/1 1 move vel 20000\n")
        assert link.port.readline() == b"@01 1 OK BUSY -- 0\r\n"
        link.port.write(b"/1 1 estop\n")
        assert link.port.readline() == b"@01 1 OK IDLE NI 0\r\n"
        assert link.port.readline() == b"!01 1 IDLE NI\r\n"


def test_move_abs_takes_its_trapezoid_time(homed):
    target = 150_000
    speed_mm_s = round(5.0 / STEP_MM * 1.6384) / 1.6384 * STEP_MM
    accel_mm_s2 = round(50.0 / STEP_MM * 1.6384 / 1e4) / 1.6384 * 1e4 * STEP_MM
    expected_s = move_duration_s(target * STEP_MM, speed_mm_s, accel_mm_s2) * SCALE
    start = time.monotonic()
    assert homed.ask(f"/1 move abs {target}")[3] == b"BUSY"
    homed.wait_idle()
    elapsed = time.monotonic() - start
    assert expected_s <= elapsed < expected_s + 0.5
    assert homed.ask("/1 get pos")[5] == str(target).encode()


def test_stop_interrupts_with_ni_and_move_clears_it(homed):
    homed.ask("/1 set maxspeed 20000")
    homed.ask("/1 move vel 20000")
    time.sleep(0.05)
    assert homed.ask("/1 stop")[3:5] == (b"BUSY", b"NI")
    homed.wait_idle()
    assert homed.ask("/1 warnings")[4:] == (b"NI", b"01 NI")
    position = int(homed.ask("/1 get pos")[5])
    assert 0 < position < round(20.0 / STEP_MM)
    assert homed.ask("/1 move rel 100")[4] == b"--"


def test_estop_stops_at_once(homed):
    homed.ask("/1 move abs 400000")
    time.sleep(0.02)
    assert homed.ask("/1 estop")[3:5] == (b"IDLE", b"NI")
    position = homed.ask("/1 get pos")[5]
    time.sleep(0.05)
    assert homed.ask("/1 get pos")[5] == position


def test_mechanics_truth_under_steps_error_and_backlash():
    with _emulator(steps_error_rel=-0.01, backlash_mm=0.02, power_on_carriage_mm=4.0) as emulator:
        link = Link(emulator)
        link.ask("/1 home")
        link.wait_idle()
        assert emulator.carriage_mm() == pytest.approx(0.0, abs=1e-9)
        link.ask("/1 move abs 100000")
        link.wait_idle()
        assert emulator.position_mm() == pytest.approx(100000 * STEP_MM)
        assert emulator.carriage_mm() == pytest.approx(100000 * STEP_MM * 0.99)
        link.ask("/1 move rel -50000")
        link.wait_idle()
        assert emulator.carriage_mm() == pytest.approx(50000 * STEP_MM * 0.99 + 0.02)


def test_unexpected_limit_when_the_position_is_lost():
    with _emulator(power_on_carriage_mm=15.0) as emulator:
        link = Link(emulator)
        link.ask("/1 move abs 200000")  # believes 0, is at 15 mm: runs into the far end
        link.wait_idle()
        assert link.ask("/1")[4] == b"WL"
        assert emulator.carriage_mm() == pytest.approx(20.1)


def test_fault_drop_corrupt_and_delay():
    with _emulator(faults=Faults(drop_reply_to=1, corrupt_reply_to=2, reply_delay_s=0.2)) as emu:
        link = Link(emu)
        start = time.monotonic()
        link.port.write(b"/1 get pos\n/1 get pos\n/1 get deviceid\n")
        assert link.port.readline() == b"A01 0 OK IDLE WR 0\r\n"
        assert time.monotonic() - start >= 0.2
        assert link.port.readline() == b"@01 0 OK IDLE WR 50081\r\n"
        assert emu.received == b"/1 get pos\n/1 get pos\n/1 get deviceid\n"


def test_fault_corrupt_byte_alters_the_byte_it_names():
    with _emulator(faults=Faults(corrupt_reply_to=1, corrupt_byte=-1)) as emulator:
        link = Link(emulator)
        link.port.write(b"/1 get deviceid\n/1 get deviceid\n")
        assert link.port.readline() == b"@01 0 OK IDLE WR 50080\r\n"  # '1' ^ 0x01 is '0'
        assert link.port.readline() == b"@01 0 OK IDLE WR 50081\r\n"


def test_fault_stall_sets_fs_and_stops():
    with _emulator(faults=Faults(stall_on_move=1, stall_fraction=0.25)) as emulator:
        link = Link(emulator)
        link.ask("/1 home")
        link.wait_idle()
        link.ask("/1 move abs 200000")
        link.wait_idle()
        assert link.ask("/1 get pos")[4:] == (b"FS", b"50000")
        assert emulator.carriage_mm() == pytest.approx(50000 * STEP_MM)
        assert link.ask("/1 move abs 0")[4] == b"--"


def test_fault_reset_loses_position_and_sets_wr():
    """The device resets mid-move: decided by events (the move is one that would run for an
    hour, and has begun), not by how long the commands took to arrive."""
    with _emulator(faults=Faults(reset_at=3)) as emulator:
        link = Link(emulator)
        assert link.ask("/1 set pos 100000")[4] == b"--"
        assert link.ask("/1 move vel 200")[3] == b"BUSY"  # 6 µm/s toward the far end (20 mm)
        while not emulator.carriage_mm() > 0.0:  # it has begun to move
            time.sleep(0.001)
        link.port.timeout = 0.2
        link.port.write(b"/1\n")  # command 3: the device resets on it and never answers
        assert link.port.readline() == b""
        link.port.timeout = 1.0
        assert link.ask("/1 get pos")[3:] == (b"IDLE", b"WR", b"0")
        carriage = emulator.carriage_mm()
        assert 0.0 < carriage < 20.0 and not emulator.moving()
        assert link.ask("/1")[3] == b"IDLE"  # a round trip later, still where it stopped
        assert emulator.carriage_mm() == carriage


def test_fault_disconnect_closes_the_pty():
    with _emulator(faults=Faults(disconnect_after=1)) as emulator:
        link = Link(emulator)
        created_ns = os.stat(emulator.port).st_ctime_ns
        assert link.ask("/1 get pos")[2] == b"OK"
        assert _unplugged(emulator, created_ns)
        with pytest.raises(serial.SerialException):
            link.port.write(b"/1 get pos\n")
            link.port.read(1)


def test_move_min_and_max_go_to_the_limits_with_or_without_a_reference(zaber):
    """As the protocol manual gives them (and zaber-motion's `move_max`/`move_min` send them):
    to limit.max and limit.min, at maxspeed or the speed given; a device without its
    reference (WR) runs them too."""
    assert zaber.ask("/1 set limit.max 100000")[2] == b"OK"
    assert zaber.ask("/1 move max")[2:5] == (b"OK", b"BUSY", b"WR")
    zaber.wait_idle()
    assert zaber.ask("/1 get pos")[5] == b"100000"
    assert zaber.ask("/1 set limit.min 20000")[2] == b"OK"
    assert zaber.ask("/1 move min 5000")[3] == b"BUSY"
    zaber.wait_idle()
    assert zaber.ask("/1 get pos")[5] == b"20000"
    maxspeed = int(zaber.ask("/1 get maxspeed")[5])
    assert zaber.ask(f"/1 move max {maxspeed + 1}")[2::3] == (b"RJ", b"BADDATA")
    assert zaber.ask("/1 move max 0")[2::3] == (b"RJ", b"BADDATA")


def test_a_power_cycle_halts_the_axis_and_loses_the_reference(homed):
    assert homed.ask("/1 move vel 2000")[3] == b"BUSY"
    while not homed.emulator.carriage_mm() > 0.0:
        time.sleep(0.001)
    homed.emulator.power_cycle()
    assert homed.ask("/1 get pos")[3:] == (b"IDLE", b"WR", b"0")
    carriage = homed.emulator.carriage_mm()
    assert homed.ask("/1")[3] == b"IDLE"
    assert homed.emulator.carriage_mm() == carriage > 0.0
