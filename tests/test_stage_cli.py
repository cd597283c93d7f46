"""`zcam stage` against the emulators, the device factory, and the bench profiles.

With `port = "sim"` each `zcam stage` command starts a fresh emulator (the GRBL one powers up
in its alarm lock: the simulated rig has homing enabled), so moves here pass `--home`. The
tests of a controller that outlives a command (stop from every state, Ctrl-C during a move,
stop from a separate process) serve one GRBL emulator in the test process without auto-reset,
as a board whose port opening does not reset it, and point a bench profile at its pty.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import serial

import zcam.rig.cli
from zcam.config.profile import PROFILE_DIR, load_profile, parse_profile
from zcam.rig.devices.factory import (
    EmulatedStage,
    open_camera,
    open_stage,
    stage_driver,
)
from zcam.rig.devices.grbl import GrblStageDriver
from zcam.rig.devices.opencv_camera import OpenCVCameraDriver
from zcam.rig.devices.zaber import ZaberStageDriver
from zcam.sim.emulators import grbl_emulator_settings
from zcam.sim.grbl import GrblEmulator

PROFILE = """
[geometry]
gap_at_stage_zero_mm = 2.0
gap_per_stage_mm = 1.0

[stage]
kind = "{kind}"
port = "sim"
soft_limits_mm = [0.5, 9.0]
timeout_margin_s = 0.3

[sim]
time_scale = 0.02
"""


def _profile(tmp_path: Path, kind: str) -> str:
    path = tmp_path / f"{kind}.toml"
    path.write_text(PROFILE.format(kind=kind), encoding="utf-8")
    return str(path)


def _run(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, dict, str]:
    code = zcam.rig.cli.main(list(argv))
    out, err = capsys.readouterr()
    return code, (json.loads(out) if code == 0 and "--json" in argv else {}), err


@pytest.mark.parametrize("kind", ["grbl", "zaber"])
def test_move_by_gap_lands_on_the_stage_reading_the_geometry_gives(
    kind: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    profile = _profile(tmp_path, kind)
    code, report, err = _run(capsys, "stage", profile, "move", "7.0", "--gap", "--home", "--json")
    assert code == 0, err
    assert report["commanded_mm"] == pytest.approx(5.0)
    assert report["position_mm"] == pytest.approx(5.0, abs=1e-3)
    assert report["gap_mm"] == pytest.approx(7.0, abs=1e-3)


def test_status_reports_firmware_and_the_alarm_lock(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    code, report, err = _run(capsys, "stage", _profile(tmp_path, "grbl"), "status", "--json")
    assert code == 0, err
    assert "Grbl 1.1h" in report["firmware"]
    assert report["needs_homing"] is True
    assert report["gap_mm"] == pytest.approx(2.0 + report["position_mm"])


@pytest.mark.parametrize("command", ["home", "stop"])
def test_home_and_stop_exit_zero(
    command: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    code, report, err = _run(capsys, "stage", _profile(tmp_path, "zaber"), command, "--json")
    assert code == 0, err
    assert report["position_mm"] == pytest.approx(0.0, abs=1e-3)


def test_move_outside_the_soft_limits_is_refused_before_the_port_opens(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    opened: list[object] = []
    monkeypatch.setattr(
        "zcam.rig.devices.factory.open_stage", lambda profile: opened.append(profile)
    )
    code, _, err = _run(capsys, "stage", _profile(tmp_path, "grbl"), "move", "9.5")
    assert code == 2
    assert re.search(
        r"target 9\.5000 mm: expected inside the stage soft limits \[0\.5, 9\.0\]", err
    )
    assert opened == []


def test_device_failure_exits_one(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "real.toml"
    path.write_text(
        '[stage]\nkind = "grbl"\nport = "/dev/zcam-no-such-port"\nsoft_limits_mm = [1, 5]\n'
        'steps_per_mm = 800\nhome_direction = "positive"\nhome_position_mm = 6.0\n',
        encoding="utf-8",
    )
    code, _, err = _run(capsys, "stage", str(path), "status")
    assert code == 1
    assert "StageDisconnected" in err and "/dev/zcam-no-such-port" in err


def test_factory_builds_each_driver_and_owns_the_emulator(tmp_path: Path) -> None:
    profile = load_profile(_profile(tmp_path, "grbl"))
    bench = profile.stage.model_copy(update={"port": "/dev/ttyUSB9"})
    assert isinstance(stage_driver(bench), GrblStageDriver)
    zaber = load_profile(_profile(tmp_path, "zaber")).stage
    assert isinstance(stage_driver(zaber, port="/dev/ttyUSB9"), ZaberStageDriver)
    with open_stage(profile) as stage:
        assert isinstance(stage, EmulatedStage)
        stage.home()
        stage.move_to(3.0)
        assert stage.carriage_mm() == pytest.approx(3.0, abs=1e-9)
        emulator = stage.emulator
    assert not emulator.connected
    camera_profile = parse_profile('[camera]\nkind = "opencv"\nsource = "frame_%03d.png"')
    assert isinstance(open_camera(camera_profile), OpenCVCameraDriver)


# --- bench profiles ---------------------------------------------------------------------------

FILLED = {
    "sensor pixel pitch": "0.00345",
    "gap in mm": "4.2",
    "serial port": '"/dev/ttyUSB0"',
    "steps per mm": "800.0",
    "microsteps per mm": "20997.375",
    "[min, max]": "[0.5, 12.0]",
    "positive or negative": '"positive"',
    "once homed": "12.5",
}


@pytest.mark.parametrize(
    ("name", "steps_field"), [("bench-grbl", "steps_per_mm"), ("bench-zaber", "microsteps_per_mm")]
)
def test_bench_profile_check_lists_every_value_to_fill_in(
    name: str, steps_field: str, capsys: pytest.CaptureFixture[str]
) -> None:
    code = zcam.rig.cli.main(["config", "check", name])
    err = capsys.readouterr().err
    assert code == 2
    missing = {m.group(1) for m in re.finditer(rf"{name}\.toml: ([a-z_.]+):", err)}
    homing = {"stage.home_direction", "stage.home_position_mm"} if name == "bench-grbl" else set()
    assert missing == {
        "sensor.pixel_pitch_mm",
        "geometry.gap_at_stage_zero_mm",
        "stage.port",
        "stage.soft_limits_mm",
        f"stage.{steps_field}",
        *homing,
    }


@pytest.mark.parametrize("name", ["bench-grbl", "bench-zaber"])
def test_bench_profile_once_filled_in_is_valid(name: str) -> None:
    text = (PROFILE_DIR / f"{name}.toml").read_text(encoding="utf-8")

    def fill(match: re.Match[str]) -> str:
        return next(v for k, v in FILLED.items() if k in match.group(0))

    profile = parse_profile(re.sub(r'"FILL IN:[^"]*"', fill, text), source=name)
    assert profile.stage.port == "/dev/ttyUSB0"
    assert profile.stage.soft_limits_mm == (0.5, 12.0)
    home = ("positive", 12.5) if name == "bench-grbl" else ("negative", 0.0)  # Zaber: its sensor
    assert (profile.stage.home_direction, profile.stage.home_reading_mm) == home
    assert profile.geometry.gap_mm(1.0) == pytest.approx(5.2)


def test_real_port_without_limits_or_steps_is_refused() -> None:
    with pytest.raises(
        ValueError, match=r"stage\.soft_limits_mm: required for a real stage.*steps_per_mm"
    ):
        parse_profile('[stage]\nkind = "grbl"\nport = "/dev/ttyUSB0"', source="x.toml")


def test_an_emulated_stage_that_status_calls_unhomed_refuses_to_move_without_home(
    capsys: pytest.CaptureFixture[str],
) -> None:
    """`port = "sim"` starts a fresh emulator, which powers up unhomed, for every command:
    `status` says so, and `move` agrees with it (it used to home without being asked)."""
    code, report, err = _run(capsys, "stage", "sim", "status", "--json")
    assert code == 0, err
    assert report["state"] == "Alarm" and report["needs_homing"] is True
    assert report["reference"].startswith("none (")
    code, _, err = _run(capsys, "stage", "sim", "move", "7.5", "--json")
    assert code == 1
    assert "StageNotHomed" in err and "add --home" in err and "fresh emulator" in err
    assert "unlock" not in err  # nothing to unlock on a fresh emulator: home it
    code, report, err = _run(capsys, "stage", "sim", "move", "7.5", "--home", "--json")
    assert code == 0, err
    assert report["position_mm"] == pytest.approx(7.5, abs=2e-3)
    assert report["reference"].startswith("homed (")


# --- homing never reaches the mask -------------------------------------------------------------


def test_homing_the_simulated_rig_ends_at_home_far_from_the_mask(
    capsys: pytest.CaptureFixture[str],
) -> None:
    """It used to drive to reading 0 and beyond: a true gap of -1.1 mm, printed as 0.0."""
    log_path = Path(os.environ["ZCAM_SIM_TRUE_GAP_LOG"])
    code, report, err = _run(capsys, "stage", "sim", "home", "--json")
    assert code == 0, err
    assert report["position_mm"] == pytest.approx(12.0) and report["gap_mm"] == pytest.approx(12.0)
    records = [json.loads(line) for line in log_path.read_text(encoding="utf-8").splitlines()]
    assert records and min(r["min_true_gap_mm"] for r in records) == pytest.approx(12.0, abs=1e-6)


@pytest.mark.parametrize(
    ("extra", "keys"),
    [
        (
            'home_direction = "negative"\n',
            r"stage\.home_direction: 'negative' homes toward the mask",
        ),
        ("soft_limits_mm = [0.2, 9.0]\n", r"stage\.soft_limits_mm: .*geometry\.min_safe_gap_mm"),
        (
            "home_position_mm = 8.0\n",
            r"stage\.home_position_mm: expected a home position at or above",
        ),
    ],
)
def test_config_check_refuses_homing_or_limits_that_could_reach_the_mask(
    extra: str, keys: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    text = PROFILE.format(kind="grbl").replace("soft_limits_mm = [0.5, 9.0]\n", "")
    text = text.replace('port = "sim"\n', f'port = "sim"\n{extra}')
    if "soft_limits_mm" not in extra:
        text = text.replace('port = "sim"\n', 'port = "sim"\nsoft_limits_mm = [0.5, 9.0]\n')
    path = tmp_path / "rig.toml"
    path.write_text(text.replace("gap_at_stage_zero_mm = 2.0", "gap_at_stage_zero_mm = 0.1"))
    code = zcam.rig.cli.main(["config", "check", str(path)])
    err = capsys.readouterr().err
    assert code == 2
    assert re.search(keys, err), err


@pytest.mark.parametrize(
    ("replace", "keys"),
    [
        (
            ('port = "sim"', 'port = "sim"\nhome_direction = "positive"'),
            r"stage\.home_direction: "
            r"expected 'negative': a Zaber axis homes to its home sensor at the low end",
        ),
        (
            ('port = "sim"', 'port = "sim"\nhome_position_mm = 12.0'),
            r"stage\.home_position_mm: "
            r"expected 0\.0 .*a Zaber axis reads 0 once homed, got 12\.0",
        ),
        (
            ("gap_at_stage_zero_mm = 2.0", "gap_at_stage_zero_mm = 1.2"),
            r"geometry\.gap_at_stage_zero_mm: a Zaber axis homes toward the mask here .* stage "
            r"reading -1 mm, where the gap is 0\.2 mm, below geometry\.min_safe_gap_mm \(0\.5 mm\)",
        ),
        (
            ("soft_limits_mm = [0.5, 9.0]", "soft_limits_mm = [-0.5, 9.0]"),
            r"stage\.soft_limits_mm: expected soft limits at or above 0 mm \(a Zaber axis homes",
        ),
    ],
)
def test_config_check_refuses_a_zaber_profile_that_its_homing_contradicts(
    replace: tuple[str, str], keys: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A Zaber axis homes one way only, to reading 0 at the low end of its travel: a profile
    that says otherwise, or whose gap at the home sensor is too small, is refused; the same
    profile with the gap opening the other way (homing away from the mask) is accepted."""
    text = PROFILE.format(kind="zaber")
    assert replace[0] in text
    path = tmp_path / "rig.toml"
    path.write_text(text.replace(*replace), encoding="utf-8")
    code = zcam.rig.cli.main(["config", "check", str(path)])
    err = capsys.readouterr().err
    assert code == 2
    assert re.search(keys, err), err
    away = text.replace("gap_at_stage_zero_mm = 2.0", "gap_at_stage_zero_mm = 12.0")
    path.write_text(away.replace("gap_per_stage_mm = 1.0", "gap_per_stage_mm = -1.0"))
    assert zcam.rig.cli.main(["config", "check", str(path)]) == 0, capsys.readouterr().err


def test_config_check_refuses_a_plan_whose_approach_comes_too_close(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = tmp_path / "rig.toml"
    path.write_text(
        "[geometry]\nmin_safe_gap_mm = 4.97\n[plan]\ngap_near_mm = 5.0\novershoot_mm = 0.05\n"
        '[stage]\nkind = "grbl"\nsoft_limits_mm = [4.98, 11.0]\n',
        encoding="utf-8",
    )
    assert zcam.rig.cli.main(["config", "check", str(path)]) == 2
    err = capsys.readouterr().err
    assert "plan.overshoot_mm: the approach to the nearest gap (5.0 mm) comes to 4.95 mm" in err


# --- unlock and resume ---------------------------------------------------------------------


def test_unlock_clears_the_alarm_lock_with_a_warning_and_resume_ends_a_hold(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    profile = _profile(tmp_path, "grbl")
    code, report, err = _run(capsys, "stage", profile, "unlock", "--json")
    assert code == 0, err
    assert report["state"] == "Idle" and "not verified" in report["warning"]
    code, report, err = _run(capsys, "stage", profile, "resume", "--json")
    assert code == 0, err
    code, _, err = _run(capsys, "stage", _profile(tmp_path, "zaber"), "unlock")
    assert code == 2 and "stage.kind: 'zaber' has no unlock; the stages that have it: 'grbl'" in err


# --- a controller that outlives the command ------------------------------------------------

BENCH_RIG = """
[geometry]
gap_at_stage_zero_mm = 2.0

[stage]
kind = "grbl"
port = "{port}"
steps_per_mm = 800.0
soft_limits_mm = [0.0, 15.0]
home_direction = "positive"
home_position_mm = 16.0
max_speed_mm_s = {speed}
accel_mm_s2 = 50.0
timeout_margin_s = 0.5
reply_timeout_s = 0.5
connect_timeout_s = 1.5

[stage.controller_settings]
"$20" = 1
"$21" = 1
"$22" = 1
"$24" = 300.0
"""


class Rig:
    """A GRBL emulator that outlives each `zcam stage` command, a bench profile on its port,
    and a raw serial session for whatever an earlier program left behind."""

    def __init__(self, tmp_path: Path, speed_mm_s: float = 1.0, **emulator: object) -> None:
        self.speed_mm_s = speed_mm_s
        settings = load_profile(_bench_profile(tmp_path, "/dev/null", speed_mm_s)).stage
        config = grbl_emulator_settings(settings, auto_reset=False, **emulator)
        self.emulator = GrblEmulator(config)
        self.emulator.start()
        self.profile = _bench_profile(tmp_path, self.emulator.port, speed_mm_s)

    def session(self, *lines: str, realtime: bytes = b"") -> None:
        with serial.Serial(self.emulator.port, 115200, timeout=5.0) as port:
            for line in lines:
                port.write(line.encode() + b"\n")
                reply = b""
                while not (reply.endswith(b"ok\r\n") or b"error:" in reply or b"ALARM" in reply):
                    chunk = port.readline()
                    assert chunk, f"no reply to {line!r}"
                    reply += chunk
            port.write(realtime)
            while not self.emulator.received.endswith(realtime):  # taken before the close
                time.sleep(0.002)
        while self.emulator.connected:  # the emulator saw the port closed
            time.sleep(0.002)

    def wait_state(self, *states: str, timeout_s: float = 10.0) -> str:
        deadline = time.monotonic() + timeout_s
        while (state := self.emulator.state()) not in states and time.monotonic() < deadline:
            time.sleep(0.005)
        return state

    def close(self) -> None:
        self.emulator.stop()


def _bench_profile(tmp_path: Path, port: str, speed_mm_s: float) -> str:
    path = tmp_path / f"bench-{abs(hash(port))}.toml"
    path.write_text(BENCH_RIG.format(port=port, speed=speed_mm_s), encoding="utf-8")
    return str(path)


@pytest.fixture
def rig(tmp_path: Path) -> Iterator[Rig]:
    bench = Rig(tmp_path, time_scale=1.0)
    yield bench
    bench.close()


STATES = {
    # state left by an earlier program: (its lines, a real-time byte it sent, the state, after stop)
    "idle": (("$H",), b"", "Idle", "Idle"),
    "moving": (("$H", "G53 G1 Z-12 F60"), b"", "Run", "Idle"),
    "jogging": (("$H", "$J=G53 Z-12 F60"), b"", "Jog", "Idle"),
    "held": (("$H", "G53 G1 Z-12 F60"), b"!", "Hold:0", "Idle"),
    "homing": ((), b"$H\n", "Home", "Alarm"),
    "alarm": (("$H", "G53 G1 Z-12 F60"), b"\x18", "Alarm", "Alarm"),
    "critical alarm": (("$H", "G53 G0 Z5"), b"", "Alarm", "Alarm"),
    "asleep": (("$H", "$SLP"), b"", "Sleep", "Sleep"),
    "check mode": (("$H", "$C"), b"", "Check", "Check"),
}


@pytest.mark.slow
@pytest.mark.parametrize("left", list(STATES))
def test_stop_works_from_every_state(
    left: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    lines, realtime, before, after = STATES[left]
    # Homing from 12 mm below the switch lasts long enough to be caught.
    rig = Rig(tmp_path, time_scale=1.0, power_on_carriage_mm=5.0 if left == "homing" else None)
    try:
        rig.session(*lines, realtime=realtime)
        if left in ("moving", "jogging", "homing"):
            assert rig.wait_state(before) == before
        sent = len(rig.emulator.sent)
        code, report, err = _run(capsys, "stage", rig.profile, "stop", "--json")
        assert code == 0, err
        assert rig.emulator.state() == after
        if after == "Idle":
            assert b"ALARM" not in rig.emulator.sent[sent:]
            assert report["state"] == "Idle"
    finally:
        rig.close()


def _stop_watch(rig: Rig) -> tuple[threading.Event, list[float]]:
    """Record the machine position when the feed hold `!` reaches the emulator."""
    done, at_hold = threading.Event(), []
    start = len(rig.emulator.received)

    def watch() -> None:
        while not done.is_set():
            if b"!" in rig.emulator.received[start:]:
                at_hold.append(rig.emulator.position_mm())
                return
            time.sleep(0.0005)

    threading.Thread(target=watch, daemon=True).start()
    return done, at_hold


def _zcam(*argv: str) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [sys.executable, "-m", "zcam", *argv],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def _decel_mm(rig: Rig) -> float:
    """Distance to rest from full speed at $122 (v²/2a), plus 5 ms of travel for latency."""
    speed = rig.speed_mm_s
    return speed * speed / (2 * 50.0) + speed * 0.005


@pytest.mark.slow
@pytest.mark.e2e
def test_ctrl_c_during_stage_move_holds_and_stops_the_stage(rig: Rig) -> None:
    mover = _zcam("stage", rig.profile, "move", "2.0", "--home")
    assert rig.wait_state("Run") == "Run"
    time.sleep(0.3)
    done, at_hold = _stop_watch(rig)
    mover.send_signal(signal.SIGINT)
    _, err = mover.communicate(timeout=20)
    done.set()
    assert mover.returncode == 130, err
    assert "interrupted" in err
    assert rig.emulator.state() == "Idle"
    assert b"ALARM" not in rig.emulator.sent
    stopped_mm = rig.emulator.position_mm()
    assert at_hold and abs(stopped_mm - at_hold[0]) <= _decel_mm(rig)
    assert -14.0 < stopped_mm < -1.0  # short of the target (MPos -15)


@pytest.mark.slow
@pytest.mark.e2e
def test_stop_from_a_separate_process_stops_a_moving_stage_within_its_deceleration(
    rig: Rig,
) -> None:
    """The process that started the move died (SIGKILL): the board keeps moving; another
    `zcam stage P stop` stops it, decelerating, with no alarm."""
    mover = _zcam("stage", rig.profile, "move", "2.0", "--home")
    assert rig.wait_state("Run") == "Run"
    mover.kill()
    mover.communicate(timeout=10)
    before_mm = rig.emulator.position_mm()
    time.sleep(0.3)
    assert rig.emulator.state() == "Run" and rig.emulator.position_mm() < before_mm
    sent = len(rig.emulator.sent)
    done, at_hold = _stop_watch(rig)
    stopper = _zcam("stage", rig.profile, "stop", "--json")
    out, err = stopper.communicate(timeout=30)
    done.set()
    assert stopper.returncode == 0, err
    assert json.loads(out)["state"] == "Idle"
    assert rig.emulator.state() == "Idle"
    assert b"ALARM" not in rig.emulator.sent[sent:]
    stopped_mm = rig.emulator.position_mm()
    assert at_hold and abs(stopped_mm - at_hold[0]) <= _decel_mm(rig)
    time.sleep(0.1)
    assert rig.emulator.position_mm() == stopped_mm


def test_a_simulated_stage_that_reaches_the_mask_is_recorded_and_warned(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The record the suite-wide check reads (tests/conftest.py): here a private log, and a
    mapping that puts the mask 0.5 mm below home, so homing itself crosses it."""
    private = tmp_path / "gaps.jsonl"
    monkeypatch.setenv("ZCAM_SIM_TRUE_GAP_LOG", str(private))
    profile = load_profile(_profile(tmp_path, "grbl"))
    stage = open_stage(profile)
    assert isinstance(stage, EmulatedStage)
    home_mm = profile.stage.home_reading_mm
    stage.true_gap_mm = lambda carriage_mm: carriage_mm - (home_mm - 0.5)
    with pytest.warns(UserWarning, match="at or past the mask"), stage:
        stage.home()
        stage.move_to(home_mm - 1.0)
    (record,) = [json.loads(line) for line in private.read_text().splitlines()]
    assert record["min_true_gap_mm"] == pytest.approx(-0.5, abs=1e-6)
    assert record["carriage_span_mm"][0] == pytest.approx(home_mm - 1.0, abs=1e-6)


def test_a_rig_that_cannot_home_is_told_about_unlock_and_can_move_after_it(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """$22=1 on a rig whose switches do not work: `move` says how to get out (it used to say only
    "add --home"): through `serve`, since a connection trusts only what it saw, `unlock` ($X,
    warned) lets it move, unverified."""
    rig = Rig(tmp_path, speed_mm_s=10.0, time_scale=0.05)
    service = None
    try:
        code, _, err = _run(capsys, "stage", rig.profile, "move", "14.0")
        assert code == 1  # StageNotHomed: the same exit as zcam acquire's (test_bringup.py)
        assert "add --home" in err and f"zcam stage {rig.profile} serve" in err
        assert f"through it, zcam stage {rig.profile} unlock" in err
        assert rig.emulator.state() == "Alarm"
        code, report, err = _run(capsys, "stage", rig.profile, "unlock", "--json")
        assert code == 0, err
        assert "unlocked without homing" in err and report["state"] == "Idle"
        assert "holds for this command only" in report["warning"]
        code, _, err = _run(capsys, "stage", rig.profile, "move", "14.0")
        assert code == 1 and "not homed" in err  # a new connection: nothing seen homed
        service = _zcam("stage", rig.profile, "serve")
        assert service.stdout is not None and " serving " in service.stdout.readline()
        code, report, err = _run(capsys, "stage", rig.profile, "unlock", "--json")
        assert code == 0, err
        assert "holds for this command only" not in report["warning"]
        code, report, err = _run(capsys, "stage", rig.profile, "move", "14.0", "--json")
        assert code == 0, err
        assert report["position_mm"] == pytest.approx(14.0, abs=2e-3)
        assert report["reference"].startswith("unverified (")
    finally:
        if service is not None:
            service.send_signal(signal.SIGINT)
            service.communicate(timeout=30)
        rig.close()
