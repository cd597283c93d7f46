"""Zaber's own client, `zaber-motion`, against the Zaber emulator over a real pty.

Bench users script Zaber stages with zaber-motion, so the emulator must serve it as a device
would. The library runs without device identification (which needs Zaber's online device
database): `detect_devices(identify_devices=False)`, then generic commands and the axis API in
native units (microsteps; speed data as the device reports it). Every check compares what the
library reports with the emulator's own state (its position, warnings and received bytes).
The library sends message ids and checksums on every command, so these tests also exercise
both on the emulator's side.
"""

from __future__ import annotations

import re
import threading
import time

import pytest
from zaber_motion import Units
from zaber_motion.ascii import Connection, Device
from zaber_motion.exceptions import CommandFailedException, MovementFailedException

from zcam.sim.faults import Faults
from zcam.sim.zaber import ZaberEmulator, ZaberEmulatorSettings

SCALE = 0.02
STEP_MM = 0.000047625
COMMAND = re.compile(r"/\d \d \d\d( [^:]*)?:[0-9A-F]{2}")


@pytest.fixture
def faults():
    return Faults()


@pytest.fixture
def emulator(faults):
    with ZaberEmulator(ZaberEmulatorSettings(time_scale=SCALE), faults) as emu:
        yield emu


@pytest.fixture
def connection(emulator):
    connection = Connection.open_serial_port(emulator.port, direct=True)
    yield connection
    connection.close()


def _detect(connection: Connection) -> list[Device]:
    """Detect without identification: a broadcast whose replies are collected for the whole
    request timeout, shortened for it (the emulator answers at once)."""
    connection.default_request_timeout = 300
    devices = connection.detect_devices(identify_devices=False)
    connection.default_request_timeout = 3000
    return devices


def _lines(emulator: ZaberEmulator) -> list[str]:
    return emulator.received.decode("ascii").splitlines()


def test_detect_without_identification_and_generic_commands(emulator, connection):
    devices = _detect(connection)
    assert [device.device_address for device in devices] == [1]
    assert _lines(emulator)[0].startswith("/0 0 ")  # detection is a broadcast
    reply = connection.generic_command("get deviceid", device=1)
    assert (reply.device_address, reply.reply_flag, reply.data) == (1, "OK", "50081")
    assert connection.generic_command("get version", device=1).data == "7.38"
    assert connection.generic_command("get resolution", device=1, axis=1).data == "64"
    with pytest.raises(CommandFailedException, match="BADCOMMAND"):
        connection.generic_command("get no.such.setting", device=1, axis=1)
    replies = connection.generic_command_multi_response("help", device=1)
    assert [r.message_type.name for r in replies[:2]] == ["REPLY", "INFO"]
    assert "home" in [r.data for r in replies[1:]]
    assert all(COMMAND.fullmatch(line) for line in _lines(emulator)[1:]), _lines(emulator)


def test_home_move_position_settings_stop_and_warnings(emulator, connection):
    axis = _detect(connection)[0].get_axis(1)
    assert axis.warnings.get_flags() == {"WR"} == emulator.warnings()
    assert axis.warnings.clear_flags() == {"WR"} == emulator.warnings()  # only homing clears WR
    axis.home()
    assert emulator.warnings() == set() and emulator.carriage_mm() == pytest.approx(0.0, abs=1e-9)
    axis.move_absolute(150_000, Units.NATIVE)
    assert emulator.position_mm() == pytest.approx(150_000 * STEP_MM)
    assert axis.get_position(Units.NATIVE) == 150_000
    maxspeed = axis.settings.get("maxspeed")
    assert maxspeed == round(5.0 / STEP_MM * 1.6384)
    assert f"/1 1 {_lines(emulator)[-1].split()[2]} get maxspeed" in _lines(emulator)[-1]

    axis.move_velocity(maxspeed // 50, Units.NATIVE)  # 13 mm to the end: 2.6 s of wall time
    deadline = time.monotonic() + 2.0
    while emulator.position_mm() < 150_000 * STEP_MM + 0.05 and time.monotonic() < deadline:
        time.sleep(0.002)
    axis.stop()
    stopped_mm = emulator.position_mm()
    assert not axis.is_busy()
    assert 150_000 * STEP_MM < stopped_mm < 20.0
    assert axis.get_position(Units.NATIVE) == round(stopped_mm / STEP_MM)
    time.sleep(0.05)
    assert emulator.position_mm() == stopped_mm  # at rest


@pytest.mark.parametrize("faults", [Faults(stall_on_move=2)])
def test_a_stall_is_reported_as_a_failed_movement_with_its_warning(emulator, connection):
    axis = _detect(connection)[0].get_axis(1)
    axis.home()
    axis.move_absolute(10_000, Units.NATIVE)
    with pytest.raises(MovementFailedException, match="FS"):
        axis.move_absolute(110_000, Units.NATIVE)  # the second move stalls halfway
    assert emulator.position_mm() == pytest.approx(60_000 * STEP_MM)
    assert emulator.carriage_mm() == pytest.approx(60_000 * STEP_MM)
    assert axis.get_position(Units.NATIVE) == 60_000
    assert axis.warnings.get_flags() == set() == emulator.warnings()  # the library cleared FS


def test_alerts_reach_the_library_when_enabled(emulator, connection):
    alerts = []
    arrived = threading.Event()
    connection.alert.subscribe(lambda alert: (alerts.append(alert), arrived.set()))
    axis = _detect(connection)[0].get_axis(1)
    axis.home()
    assert alerts == []  # comm.alert is off at power-up
    connection.enable_alerts()
    assert connection.generic_command("get comm.alert", device=1).data == "1"
    axis.move_relative(5_000, Units.NATIVE)
    assert arrived.wait(2.0)
    assert (alerts[-1].device_address, alerts[-1].axis_number, alerts[-1].status) == (1, 1, "IDLE")
    assert emulator.position_mm() == pytest.approx(5_000 * STEP_MM)


def test_move_max_and_move_min_reach_the_limits(emulator, connection):
    axis = _detect(connection)[0].get_axis(1)
    axis.home()
    axis.settings.set("limit.max", 100_000)
    axis.move_max()
    assert emulator.position_mm() == pytest.approx(100_000 * STEP_MM)
    assert axis.get_position(Units.NATIVE) == 100_000
    axis.settings.set("limit.min", 10_000)
    axis.move_min()
    assert emulator.position_mm() == pytest.approx(10_000 * STEP_MM)
    assert any(line.split(":")[0].endswith("move max") for line in _lines(emulator))
    assert any(line.split(":")[0].endswith("move min") for line in _lines(emulator))
