"""Motion profiles and mechanics against analytic values, the pty transport, `zcam sim serve`,
and stage faults set from a profile's `[sim.stage_faults]` and from `zcam sim serve --faults`
(real ptys, the real drivers, `zcam` run as a subprocess)."""

from __future__ import annotations

import dataclasses
import math
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import serial

import zcam.rig.cli
from zcam.config.errors import InputError
from zcam.config.profile import load_profile, parse_profile
from zcam.config.sim import StageFaults
from zcam.rig.devices.factory import EmulatedStage, open_stage
from zcam.rig.errors import StageDisconnected, StageTimeout
from zcam.sim.faults import Faults, faults_from_settings
from zcam.sim.motion import Mechanics, Stopping, Trapezoid, move_duration_s
from zcam.sim.pty import PtyDevice

PROJECT = Path(__file__).resolve().parents[1]


def test_duration_matches_closed_form_for_trapezoid_and_triangle():
    # Trapezoid: 10 mm at 5 mm/s, 10 mm/s²: 0.5 s ramps of 1.25 mm each, 7.5 mm cruise (1.5 s).
    assert move_duration_s(10.0, 5.0, 10.0) == pytest.approx(2.5)
    # Triangle: 1 mm at 10 mm/s², peak sqrt(10) mm/s reached after sqrt(0.1) s.
    assert move_duration_s(-1.0, 100.0, 10.0) == pytest.approx(2 * math.sqrt(0.1))
    assert move_duration_s(0.0, 5.0, 10.0) == 0.0
    with pytest.raises(ValueError, match="max_speed_mm_s"):
        move_duration_s(1.0, 0.0, 1.0)


@pytest.mark.parametrize("start, target", [(2.0, 12.0), (3.0, 2.9)])
def test_trapezoid_position_is_the_integral_of_its_velocity(start, target):
    move = Trapezoid(start, target, 5.0, 10.0, start_s=1.0)
    t = np.linspace(move.start_s - 0.1, move.end_s + 0.1, 20001)
    velocity = np.array([move.velocity_mm_s(x) for x in t])
    integral = start + np.concatenate(
        [[0.0], np.cumsum((velocity[1:] + velocity[:-1]) / 2 * np.diff(t))]
    )
    position = np.array([move.position_mm(x) for x in t])
    np.testing.assert_allclose(position, integral, atol=1e-6)
    assert position[-1] == pytest.approx(target)
    assert np.max(np.abs(velocity)) <= 5.0 + 1e-12
    for x in np.linspace(start, target, 7):
        assert move.position_mm(move.time_at_mm(x)) == pytest.approx(x, abs=1e-9)


def test_stopping_covers_v_squared_over_two_a():
    stop = Stopping(1.0, -4.0, 8.0, start_s=0.0)
    assert stop.duration_s == pytest.approx(0.5)
    assert stop.target_mm == pytest.approx(1.0 - 16.0 / 16.0)
    assert stop.position_mm(0.25) == pytest.approx(1.0 - 4.0 * 0.25 + 4.0 * 0.25**2)
    assert stop.position_mm(stop.time_at_mm(0.5)) == pytest.approx(0.5)


def test_mechanics_steps_error_and_backlash():
    mech = Mechanics(steps_error_rel=0.02, backlash_mm=0.05, carriage_mm=0.0)
    mech.begin(Trapezoid(0.0, 5.0, 5.0, 10.0))
    mech.halt(10.0)
    assert mech.carriage_mm(10.0) == pytest.approx(5.0 * 1.02)
    mech.begin(Trapezoid(5.0, 4.0, 5.0, 10.0, start_s=10.0))
    # Reversing: the first 0.05 mm of motor travel only takes up the play.
    t_play = mech.time_carriage_reaches(5.1 - 1e-6)
    assert t_play is not None and mech.motor_mm(t_play) == pytest.approx(5.1 - 0.05, abs=1e-5)
    mech.halt(20.0)
    assert mech.controller_mm(20.0) == pytest.approx(4.0)
    assert mech.carriage_mm(20.0) == pytest.approx(4.0 * 1.02 + 0.05)
    mech.lose_position()
    assert mech.controller_mm(0.0) == 0.0
    assert mech.carriage_mm(0.0) == pytest.approx(4.0 * 1.02 + 0.05)


class _Echo(PtyDevice):
    """Answers each byte with its upper-case form: exercises the transport only."""

    def _on_bytes(self, data: bytes) -> None:
        self._write(data.upper())


def test_pty_logs_both_directions_and_serves_pyserial():
    with _Echo("echo", 1.0) as device, serial.Serial(device.port, 115200, timeout=1) as port:
        port.write(b"abc\n")
        assert port.readline() == b"ABC\n"
        assert device.received == b"abc\n"
        assert device.sent == b"ABC\n"


def test_pty_reply_delay_holds_output_back():
    with _Echo("echo", 1.0, reply_delay_s=0.2) as device:
        with serial.Serial(device.port, 115200, timeout=1) as port:
            time.sleep(0.05)
            start = time.monotonic()
            port.write(b"x")
            assert port.read(1) == b"X"
            assert time.monotonic() - start >= 0.2


_MAIN = """
import argparse, sys
from zcam.rig.cli.sim import register
parser = argparse.ArgumentParser(prog="zcam")
register(parser.add_subparsers(dest="command", required=True))
args = parser.parse_args(sys.argv[1:])
sys.exit(args.func(args))
"""


def _serve(controller: str) -> tuple[subprocess.Popen, str]:
    """`zcam sim serve` as a real process, through the parser `sim.cli.register` builds."""
    process = subprocess.Popen(
        [sys.executable, "-c", _MAIN, "sim", "serve", controller, "--time-scale", "0.01"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    assert process.stdout is not None
    return process, process.stdout.readline().strip()


def _gone(port_path: str, created_ns: int) -> bool:
    """The pty is closed: its node is gone, or is a new one (another program on the machine
    may have been given the same number since)."""
    try:
        return os.stat(port_path).st_ctime_ns != created_ns
    except FileNotFoundError:
        return True


@pytest.mark.parametrize(
    "controller, request_bytes, expected",
    [("grbl", b"$I\n", b"[VER:1.1h.20190830:]\r\n"), ("zaber", b"/1 get pos\n", b"@01 0 OK")],
)
def test_sim_serve_prints_the_port_serves_it_and_exits_130_on_sigint(
    controller, request_bytes, expected
):
    process, port_path = _serve(controller)
    try:
        created_ns = os.stat(port_path).st_ctime_ns
        with serial.Serial(port_path, 115200, timeout=2) as port:
            if controller == "grbl":
                assert b"Grbl 1.1h" in port.read_until(b"help]\r\n")
            port.write(request_bytes)
            assert port.readline().startswith(expected)
        process.send_signal(signal.SIGINT)
        assert process.wait(timeout=10) == 130
        assert _gone(port_path, created_ns)
    finally:
        if process.poll() is None:
            process.kill()


# --- stage faults from a profile and from `zcam sim serve --faults` -------------------------

SIM_PROFILE = (PROJECT / "config" / "profiles" / "sim.toml").read_text(encoding="utf-8")


def _sim_profile_text(kind: str, faults: str) -> str:
    """The bundled sim profile with its stage of `kind` and a `[sim.stage_faults]` block."""
    text = SIM_PROFILE.replace('[stage]\nkind = "grbl"', f'[stage]\nkind = "{kind}"')
    assert f'kind = "{kind}"' in text
    if kind != "grbl":  # the GRBL controller's own keys, and a Zaber that homes to reading 0
        text = re.sub(r"(?m)^(steps_per_mm|home_direction|home_position_mm) = .*\n", "", text)
        text = text.replace("gap_at_stage_zero_mm = 0.0", "gap_at_stage_zero_mm = 3.0")
        text = text.replace("soft_limits_mm = [4.0, 11.0]", "soft_limits_mm = [1.0, 8.0]")
        text = re.sub(r"(?m)^\[stage\.controller_settings\]\n(?:[^\[\n].*\n|\n)*", "", text)
    return f"{text}\n[sim.stage_faults]\n{faults}\n"


def test_the_profile_block_and_the_emulator_faults_have_the_same_keys_and_defaults():
    assert [f.name for f in dataclasses.fields(Faults)] == list(StageFaults.model_fields)
    assert faults_from_settings(StageFaults()) == Faults()


@pytest.mark.parametrize(
    "block, message",
    [
        ("drop_reply_to = 0", "sim.stage_faults.drop_reply_to: expected greater than 0"),
        ("reply_delay_s = inf", "sim.stage_faults.reply_delay_s: expected a finite number"),
        ("stall_fraction = 1.0", "sim.stage_faults.stall_fraction: expected less than 1"),
        ("drop_reply = 3", "sim.stage_faults.drop_reply: unknown key"),
    ],
)
def test_the_stage_faults_block_is_validated_and_names_the_key(block, message):
    with pytest.raises(InputError, match=re.escape(message)):
        parse_profile(_sim_profile_text("zaber", block), source="faulty.toml")


def test_profile_faults_reach_the_zaber_emulator_and_the_stage_command(tmp_path, capsys):
    """`zcam stage P status` on a sim profile whose `[sim.stage_faults]` drops the reply to
    command 2 (`get version`, after `get deviceid`): the real driver times out on it."""
    path = tmp_path / "faulty.toml"
    path.write_text(_sim_profile_text("zaber", "drop_reply_to = 2"), encoding="utf-8")
    profile = load_profile(path)
    stage = open_stage(profile)
    assert isinstance(stage, EmulatedStage)
    try:
        assert stage.emulator.faults == Faults(drop_reply_to=2)
        with pytest.raises(StageTimeout, match=r"no reply within .*command 'get version'"):
            stage.connect()
        assert stage.emulator.received.decode().splitlines()[1] == "/1 0 get version"
    finally:
        stage.close()
    code = zcam.rig.cli.main(["stage", str(path), "status"])
    err = capsys.readouterr().err
    assert code == 1 and "get version" in err and "no reply" in err, err
    assert len(err.strip().splitlines()) == 1


@pytest.mark.parametrize("kind", ["grbl", "zaber"])
def test_profile_faults_reach_the_emulator_the_factory_starts_unless_the_caller_gives_its_own(
    kind,
):
    """A cable pulled after the first reply: each driver's connect sees the port go."""
    profile = parse_profile(_sim_profile_text(kind, "disconnect_after = 1"))
    stage = open_stage(profile)
    assert isinstance(stage, EmulatedStage)
    try:
        assert stage.emulator.faults == Faults(disconnect_after=1)
        with pytest.raises(StageDisconnected):
            stage.connect()
    finally:
        stage.close()
    with open_stage(profile, faults=Faults()) as healthy:
        assert healthy.emulator.faults == Faults()
        assert healthy.firmware


def _serve_with(controller: str, *extra: str) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "zcam", "sim", "serve", controller, "--time-scale", "0.01", *extra],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip


def _stop(process: subprocess.Popen) -> None:
    process.send_signal(signal.SIGINT)
    assert process.wait(timeout=10) == 130


@pytest.mark.e2e
def test_sim_serve_zaber_faults_drop_and_corrupt_the_replies_they_name():
    process = _serve_with("zaber", "--faults", "drop_reply_to=1, corrupt_reply_to=2")
    try:
        assert process.stdout is not None
        port_path = process.stdout.readline().strip()
        with serial.Serial(port_path, 115200, timeout=0.3) as port:
            port.write(b"/1 get deviceid\n")
            assert port.readline() == b""  # command 1: executed, never answered
            port.write(b"/1 get deviceid\n/1 get deviceid\n")
            assert port.readline() == b"A01 0 OK IDLE WR 50081\r\n"  # command 2: first byte
            assert port.readline() == b"@01 0 OK IDLE WR 50081\r\n"
        _stop(process)
    finally:
        if process.poll() is None:
            process.kill()


@pytest.mark.slow
@pytest.mark.e2e
def test_sim_serve_grbl_faults_corrupt_the_reply_they_name():
    process = _serve_with("grbl", "--faults", "corrupt_reply_to=1")
    try:
        assert process.stdout is not None
        port_path = process.stdout.readline().strip()
        with serial.Serial(port_path, 115200, timeout=2) as port:
            port.read_until(b"unlock]\r\n")
            port.write(b"$I\n$I\n")
            assert port.readline().startswith(b"ZVER:1.1h")  # '[' ^ 0x01
            assert port.readline().startswith(b"[OPT:")
            assert port.readline() == b"ok\r\n"
            assert port.readline().startswith(b"[VER:1.1h")
        _stop(process)
    finally:
        if process.poll() is None:
            process.kill()


@pytest.mark.e2e
def test_sim_serve_refuses_bad_faults_with_exit_2_and_one_line():
    result = subprocess.run(
        [sys.executable, "-m", "zcam", "sim", "serve", "zaber", "--faults", "drop_reply=3"],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert result.returncode == 2
    assert result.stdout == ""  # nothing served
    assert result.stderr.strip() == (
        "zcam: --faults: drop_reply: unknown key (check its spelling), got 3 (keys: "
        + ", ".join(StageFaults.model_fields)
        + ")"
    )


@pytest.mark.parametrize(
    "spec, message",
    [
        ("stall_on_move=0", "--faults: stall_on_move: expected greater than 0, got 0"),
        ("reply_delay_s=nan", "--faults: reply_delay_s: expected a finite number"),
        ("reset_at", "--faults: expected KEY=VALUE, got 'reset_at'"),
        ("reset_at=1,reset_at=2", "--faults: reset_at given twice"),
        ("reset_at=soon", "--faults: expected an integer, a number or 'none', got 'soon'"),
    ],
)
def test_sim_serve_names_the_bad_fault_before_serving(spec, message, capsys):
    assert zcam.rig.cli.main(["sim", "serve", "zaber", "--faults", spec]) == 2
    out, err = capsys.readouterr()
    assert out == "" and len(err.strip().splitlines()) == 1 and message in err, err


_PROFILE_STAGE = """
[geometry]
gap_at_stage_zero_mm = 0.0

[stage]
kind = "grbl"
port = "FILL IN: the pty zcam sim serve prints"
steps_per_mm = 500.0
soft_limits_mm = [4.0, 11.0]
home_direction = "positive"
home_position_mm = 12.0
max_speed_mm_s = 2.0

[stage.controller_settings]
"$24" = 120.0
"""


@pytest.mark.e2e
def test_sim_serve_profile_starts_the_controller_the_profile_describes(tmp_path):
    """--profile: the stage block's controller (homing on, its steps and rates), its port not
    read; --no-auto-reset: a board that keeps its state when the port is opened again."""
    profile = tmp_path / "rig.toml"
    profile.write_text(_PROFILE_STAGE, encoding="utf-8")
    process = _serve_with("grbl", "--profile", str(profile), "--no-auto-reset")
    try:
        assert process.stdout is not None
        port_path = process.stdout.readline().strip()
        with serial.Serial(port_path, 115200, timeout=2) as port:
            port.write(b"$$\n")
            settings = port.read_until(b"ok\r\n")
            for line in (b"$22=1", b"$102=500.000", b"$112=120.000", b"$24=120.000"):
                assert line + b"\r\n" in settings, line
            port.write(b"$X\n")  # homing is on: it powered up locked
            assert port.read_until(b"ok\r\n") == b"[MSG:Caution: Unlocked]\r\nok\r\n"
            port.write(b"G0 Z-2\nG4 P0\n")
            assert port.read_until(b"ok\r\nok\r\n") == b"ok\r\nok\r\n"
        with serial.Serial(port_path, 115200, timeout=2) as port:  # opened again: no reset
            port.write(b"?")
            assert port.readline().startswith(b"<Idle|MPos:0.000,0.000,-2.000|")
        _stop(process)
    finally:
        if process.poll() is None:
            process.kill()


@pytest.mark.e2e
def test_sim_serve_sigusr1_browns_the_board_out():
    process = _serve_with("grbl", "--no-auto-reset")
    try:
        assert process.stdout is not None
        port_path = process.stdout.readline().strip()
        with serial.Serial(port_path, 115200, timeout=2) as port:
            port.write(b"G0 Z-1\nG4 P0\n")
            assert port.read_until(b"ok\r\nok\r\n").endswith(b"ok\r\nok\r\n")
            process.send_signal(signal.SIGUSR1)
            assert port.read_until(b"help]\r\n").endswith(b"Grbl 1.1h ['$' for help]\r\n")
            port.write(b"?")
            assert port.readline().startswith(b"<Idle|MPos:0.000,0.000,0.000|")
        _stop(process)
    finally:
        if process.poll() is None:
            process.kill()


@pytest.mark.parametrize(
    "argv, message",
    [
        (["zaber", "--no-auto-reset"], "--no-auto-reset: a zaber controller does not reset"),
        (["zaber", "--profile", "sim"], "--profile: sim describes a grbl stage, not zaber"),
        (["grbl", "--profile", "bench-zaber"], "stage.microsteps_per_mm: fill in this bench"),
    ],
)
def test_sim_serve_refuses_options_that_do_not_fit_before_serving(argv, message, capsys):
    assert zcam.rig.cli.main(["sim", "serve", *argv]) == 2
    out, err = capsys.readouterr()
    assert out == "" and len(err.strip().splitlines()) >= 1 and message in err, err
