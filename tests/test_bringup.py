"""Bring-up across separate commands: port ownership, stop through the owner, the port-owning
service (`zcam stage PROFILE serve`), not-homed parity (issue 15 §2).

Each test serves one GRBL emulator in the test process with `auto_reset` on, as an Arduino
resets GRBL whenever its port opens, and points a bench profile at its pty; every `zcam` command
is a real subprocess (`python -m zcam`), the owners' control sockets are real AF_UNIX sockets in
the test run's private runtime folder (conftest), and the checks read the emulator's true state
(its state, position and received bytes), the lock file and the run folder on disk.
"""

from __future__ import annotations

import itertools
import json
import os
import queue
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import serial

from zcam.config.profile import load_profile
from zcam.rig.devices import ownership
from zcam.rig.devices.service import ServiceStage
from zcam.rig.errors import StageLimit
from zcam.sim.emulators import grbl_emulator_settings
from zcam.sim.grbl import GrblEmulator, GrblEmulatorSettings
from zcam.sim.zaber import ZaberEmulator, ZaberEmulatorSettings

pytestmark = [pytest.mark.slow, pytest.mark.e2e]

SPEED_MM_S, ACCEL_MM_S2 = 1.0, 10.0
BENCH = f"""
[geometry]
gap_at_stage_zero_mm = 2.0

[plan]
gap_near_mm = 4.0
gap_far_mm = 6.0
n_positions = 6
overshoot_mm = 0.05
settle_s = 0.0

[stage]
kind = "grbl"
port = "{{port}}"
steps_per_mm = 800.0
soft_limits_mm = [0.0, 15.0]
home_direction = "positive"
home_position_mm = 16.0
max_speed_mm_s = {{speed}}
accel_mm_s2 = {ACCEL_MM_S2}

[stage.controller_settings]
"$20" = 1
"$21" = 1
"$22" = 1
"$24" = 600.0
"$25" = 1200.0

[camera]
kind = "sim"

[sim]
seed = 0

[sim.scene]
kind = "points"
positions_mm = [[0.0, 0.0, 100.0]]
weights = [100.0]
"""


class Bench:
    """A GRBL emulator in this process (auto-resetting unless told otherwise, as the one its
    `text` describes, or `emulator` settings) and a bench profile on its pty."""

    def __init__(
        self,
        tmp_path: Path,
        speed_mm_s: float = SPEED_MM_S,
        text: str = BENCH,
        emulator: GrblEmulatorSettings | None = None,
        auto_reset: bool = True,
    ) -> None:
        template = tmp_path / "template.toml"
        template.write_text(text.format(port="/dev/null", speed=speed_mm_s), encoding="utf-8")
        settings = load_profile(template).stage
        config = emulator or grbl_emulator_settings(settings, auto_reset=auto_reset)
        self.emulator = GrblEmulator(config)
        self.emulator.start()
        self.profile = tmp_path / "rig.toml"
        self.profile.write_text(text.format(port=self.emulator.port, speed=speed_mm_s))
        self.processes: list[subprocess.Popen[str]] = []

    def zcam(self, *argv: str) -> subprocess.Popen[str]:
        process = subprocess.Popen(
            [sys.executable, "-m", "zcam", *argv],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        self.processes.append(process)
        return process

    def stage(self, *argv: str, timeout_s: float = 60.0) -> subprocess.CompletedProcess[str]:
        process = self.zcam("stage", str(self.profile), *argv)
        out, err = process.communicate(timeout=timeout_s)
        return subprocess.CompletedProcess(process.args, process.returncode, out, err)

    def serve(self) -> tuple[subprocess.Popen[str], queue.Queue[str]]:
        """`zcam stage P serve`, once it says it is serving; its stdout lines in a queue."""
        process = self.zcam("stage", str(self.profile), "serve")
        lines: queue.Queue[str] = queue.Queue()

        def pump() -> None:
            assert process.stdout is not None
            for line in process.stdout:
                lines.put(line)

        threading.Thread(target=pump, daemon=True).start()
        first = lines.get(timeout=30)
        assert " serving " in first, first
        return process, lines

    def wait_state(self, *states: str, timeout_s: float = 30.0) -> str:
        deadline = time.monotonic() + timeout_s
        while (state := self.emulator.state()) not in states and time.monotonic() < deadline:
            time.sleep(0.002)
        return state

    def close(self) -> None:
        for process in self.processes:
            if process.poll() is None:
                process.kill()
                process.communicate()
        self.emulator.stop()


@pytest.fixture
def bench(tmp_path: Path) -> Iterator[Bench]:
    rig = Bench(tmp_path)
    yield rig
    rig.close()


def _one_line(err: str) -> str:
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1, err
    return lines[0]


def test_a_second_opener_is_refused_naming_the_holder_while_a_move_runs(bench: Bench) -> None:
    mover = bench.zcam("stage", str(bench.profile), "move", "2.0", "--home")
    assert bench.wait_state("Run") == "Run"  # homed, then the long move began
    second = bench.stage("status")
    assert second.returncode == 1
    line = _one_line(second.stderr)
    assert line.startswith(f"zcam: stage.port {bench.emulator.port}: held by ")
    assert f'"zcam stage {bench.profile} move 2.0 --home" (pid {mover.pid}) since ' in line
    assert line.endswith(f"zcam stage {bench.profile} stop stops it from here")
    with pytest.raises(serial.SerialException):  # other software cannot open it either
        serial.Serial(bench.emulator.port, 115200, exclusive=True)
    assert bench.emulator.state() == "Run"  # the refused command sent nothing
    bench.stage("stop")
    mover.communicate(timeout=30)


def test_a_second_serve_is_refused_naming_the_first(bench: Bench) -> None:
    service, _ = bench.serve()
    second = bench.stage("serve", timeout_s=30)
    assert second.returncode == 1
    assert f'"zcam stage {bench.profile} serve" (pid {service.pid})' in _one_line(second.stderr)
    holder = ownership.holder(bench.emulator.port)
    assert holder is not None and holder.pid == service.pid and holder.service


def test_a_stale_lock_is_taken_over_after_its_holder_is_killed(bench: Bench) -> None:
    service, _ = bench.serve()
    lock = ownership.lock_path(bench.emulator.port)
    assert json.loads(lock.read_text())["pid"] == service.pid
    service.send_signal(signal.SIGKILL)
    service.communicate()
    assert json.loads(lock.read_text())["pid"] == service.pid  # the file stays, unlocked
    assert ownership.holder(bench.emulator.port) is None
    status = bench.stage("status", "--json")
    assert status.returncode == 0, status.stderr
    again, _ = bench.serve()
    assert json.loads(lock.read_text())["pid"] == again.pid


class Watch:
    """The emulator's true position sampled every millisecond, and when '!' reached it."""

    def __init__(self, bench: Bench) -> None:
        self.bench = bench
        self.start = len(bench.emulator.received)
        self.samples: list[tuple[float, float]] = []
        self.t_hold: float | None = None
        self._done = threading.Event()
        self._thread = threading.Thread(target=self._watch, daemon=True)
        self._thread.start()

    def _watch(self) -> None:
        emulator = self.bench.emulator
        while not self._done.is_set():
            self.samples.append((time.monotonic(), emulator.position_mm()))
            if self.t_hold is None and b"!" in emulator.received[self.start :]:
                self.t_hold = time.monotonic()
            time.sleep(0.001)

    def stop(self) -> None:
        self._done.set()
        self._thread.join()


def _check_deceleration(watch: Watch) -> None:
    """From '!' on, the true position decelerates over about v²/2a, with no jump."""
    assert watch.t_hold is not None
    after = [(t, p) for t, p in watch.samples if t >= watch.t_hold]
    assert len(after) > 10
    travelled_mm = abs(after[-1][1] - after[0][1])
    expected_mm = SPEED_MM_S**2 / (2 * ACCEL_MM_S2)
    assert 0.4 * expected_mm < travelled_mm < 2.0 * expected_mm, (travelled_mm, expected_mm)
    step_mm = 1 / 800
    for (t0, p0), (t1, p1) in itertools.pairwise(after):
        assert abs(p1 - p0) <= SPEED_MM_S * (t1 - t0) * 1.5 + 2 * step_mm
    assert watch.bench.emulator.state() == "Idle"
    assert b"ALARM" not in watch.bench.emulator.sent


def test_stop_from_another_process_ends_a_long_move_decelerating(bench: Bench) -> None:
    mover = bench.zcam("stage", str(bench.profile), "move", "2.0", "--home")
    assert bench.wait_state("Run") == "Run"
    time.sleep(0.5)  # at speed
    watch = Watch(bench)
    stopper = bench.stage("stop", "--json")
    _out, err = mover.communicate(timeout=30)
    watch.stop()
    assert stopper.returncode == 0, stopper.stderr
    report = json.loads(stopper.stdout)
    assert report["stopped_through"].startswith(f'"zcam stage {bench.profile} move 2.0 --home"')
    assert mover.returncode == 130, err
    line = _one_line(err)
    assert "StageStopped" in line and f'stopped by "zcam stage {bench.profile} stop --json"' in line
    _check_deceleration(watch)
    final_mm = bench.emulator.position_mm() + 17.0  # reading = MPos + home + pull-off
    assert report["position_mm"] == pytest.approx(final_mm, abs=2e-3)
    assert 2.0 < report["position_mm"] < 16.0  # stopped on the way, not at the target


def test_homing_survives_between_commands_only_through_serve(bench: Bench) -> None:
    assert bench.stage("home").returncode == 0
    unserved = bench.stage("move", "3.0")
    assert unserved.returncode == 1  # the port reopened: the Arduino reset, homing lost
    line = _one_line(unserved.stderr)
    assert "add --home" in line and f"zcam stage {bench.profile} serve" in line
    service, lines = bench.serve()
    assert bench.stage("home").returncode == 0
    moved = bench.stage("move", "3.0", "--json")
    assert moved.returncode == 0, moved.stderr
    assert json.loads(moved.stdout)["position_mm"] == pytest.approx(3.0, abs=2e-3)
    assert bench.emulator.position_mm() + 17.0 == pytest.approx(3.0, abs=2e-3)
    status = bench.stage("status", "--json")
    assert json.loads(status.stdout)["needs_homing"] is False
    assert bench.stage("release").returncode == 0
    assert service.wait(timeout=30) == 0
    shown = [lines.get(timeout=5) for _ in range(lines.qsize())]
    assert any(" home (from " in line for line in shown)
    assert any(" move_to 3.0 " in line for line in shown)
    assert ownership.holder(bench.emulator.port) is None


@pytest.mark.parametrize("state", ["idle", "moving", "homing"])
def test_stop_through_the_service_from_any_state(bench: Bench, state: str) -> None:
    bench.serve()
    client = None
    if state != "homing":
        assert bench.stage("home").returncode == 0
    if state == "moving":
        client = bench.zcam("stage", str(bench.profile), "move", "2.0")
        assert bench.wait_state("Run") == "Run"
    elif state == "homing":
        client = bench.zcam("stage", str(bench.profile), "home")
        assert bench.wait_state("Home") == "Home"
    stopped = bench.stage("stop", "--json")
    assert stopped.returncode == 0, stopped.stderr
    assert bench.emulator.state() == ("Alarm" if state == "homing" else "Idle")
    if client is not None:
        _, err = client.communicate(timeout=30)
        assert client.returncode == 130, err
        assert "StageStopped" in err
    after = bench.stage("status", "--json")
    assert after.returncode == 0, after.stderr


def test_soft_limits_are_refused_in_the_client_and_in_the_service(bench: Bench) -> None:
    _service, lines = bench.serve()
    assert bench.stage("home").returncode == 0
    owner = ownership.holder(bench.emulator.port)
    assert owner is not None
    start = len(bench.emulator.received)
    proxy = ServiceStage(load_profile(bench.profile).stage, owner)
    proxy.connect()
    try:
        with pytest.raises(StageLimit, match="outside the soft limits"):
            proxy.move_to(15.5)
        with pytest.raises(StageLimit, match="outside the soft limits"):
            proxy._call("move_to", 15.5, 0.0)  # past the client's check: the service's own
        said = [lines.get(timeout=30)]
        while " move_to 15.5 " not in said[-1]:  # the service's line for the second one
            said.append(lines.get(timeout=30))
        while not lines.empty():
            said.append(lines.get_nowait())
        assert sum(" move_to " in line for line in said) == 1  # the first never reached it
    finally:
        proxy.close()
    assert b"G1" not in bench.emulator.received[start:]


def test_the_service_dying_mid_request_gives_one_clear_line(bench: Bench) -> None:
    service, _ = bench.serve()
    assert bench.stage("home").returncode == 0
    client = bench.zcam("stage", str(bench.profile), "move", "2.0")
    assert bench.wait_state("Run") == "Run"
    service.send_signal(signal.SIGKILL)
    _, err = client.communicate(timeout=30)
    assert client.returncode == 1
    line = _one_line(err)
    assert "ServiceLost" in line and "went away during 'move_to'" in line
    assert f"zcam stage {bench.profile} status" in line
    assert bench.stage("stop").returncode == 0  # the port is free: stop opens it itself
    assert bench.emulator.state() == "Alarm"  # opening it reset the Arduino mid-move (ALARM:3)


def test_not_homed_gives_the_same_exit_from_stage_and_acquire_and_no_run_folder(
    bench: Bench, tmp_path: Path
) -> None:
    moved = bench.stage("move", "3.0")
    acquire = bench.zcam("acquire", str(bench.profile), "--out", str(tmp_path / "run1"))
    _, acquire_err = acquire.communicate(timeout=60)
    assert moved.returncode == acquire.returncode == 1
    for err in (moved.stderr, acquire_err):
        line = _one_line(err)
        assert "add --home" in line and "home()" not in line
    assert sorted(p.name for p in tmp_path.iterdir()) == ["rig.toml", "template.toml"]


def test_stop_ends_a_running_acquisition_resumably_through_its_owner(
    tmp_path: Path,
) -> None:
    bench = Bench(tmp_path, speed_mm_s=2.0)
    run = tmp_path / "run1"
    try:
        acquire = bench.zcam("acquire", str(bench.profile), "--out", str(run), "--home")
        journal = run / "journal.jsonl"
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            if journal.exists() and len(journal.read_text().splitlines()) >= 2:
                break
            time.sleep(0.02)
        stopped = bench.stage("stop")
        assert stopped.returncode == 0, stopped.stderr
        _, err = acquire.communicate(timeout=60)
        assert acquire.returncode == 130, err
        assert "interrupted" in err and "--resume" in err
        n_before = len(journal.read_text().splitlines())
        assert 2 <= n_before < 6
        resumed = bench.zcam("acquire", str(bench.profile), "--out", str(run), "--resume", "--home")
        _, err = resumed.communicate(timeout=120)
        assert resumed.returncode == 0, err
        inspect = bench.zcam("inspect", str(run), "--json")
        out, err = inspect.communicate(timeout=60)
        assert inspect.returncode == 0, err  # every frame there, each matching its sha256
        summary = json.loads(out)
        assert summary["status"] == "completed" and summary["problems"] == []
        lines = [json.loads(line) for line in journal.read_text().splitlines()]
        assert sorted(line["index"] for line in lines) == list(range(6))
    finally:
        bench.close()
    assert os.path.exists(run / "run.json")


ZABER = """
[geometry]
gap_at_stage_zero_mm = 12.0
gap_per_stage_mm = -1.0

[stage]
kind = "zaber"
port = "{port}"
soft_limits_mm = [0.5, 9.0]
home_direction = "negative"
home_position_mm = 0.0
microsteps_per_mm = 20997.375
max_speed_mm_s = 1.0
accel_mm_s2 = 10.0
"""


def test_a_zaber_stage_is_served_and_stopped_through_the_service(tmp_path: Path) -> None:
    """The same service over the Zaber driver (a Zaber device keeps its homing across
    connections anyway): home and move through it, a move stopped from a third process (the
    device decelerates to rest on the way; the client exits 130), then Ctrl-C ends it (130)."""
    template = tmp_path / "zaber-template.toml"
    template.write_text(ZABER.format(port="/dev/null"), encoding="utf-8")
    settings = load_profile(template).stage
    emulator = ZaberEmulator(
        ZaberEmulatorSettings(
            microstep_mm=1 / 20997.375,
            max_speed_mm_s=settings.max_speed_mm_s,
            accel_mm_s2=settings.accel_mm_s2,
            power_on_carriage_mm=4.0,
        )
    )
    emulator.start()
    profile = tmp_path / "zaber.toml"
    profile.write_text(ZABER.format(port=emulator.port), encoding="utf-8")

    def zcam(*argv: str) -> subprocess.Popen[str]:
        return subprocess.Popen(
            [sys.executable, "-m", "zcam", "stage", str(profile), *argv],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )

    service = zcam("serve")
    try:
        assert service.stdout is not None and " serving " in service.stdout.readline()
        home = zcam("home")
        assert home.wait(timeout=60) == 0, home.communicate()[1]
        mover = zcam("move", "8.0")
        deadline = time.monotonic() + 30
        while emulator.position_mm() < 0.5 and time.monotonic() < deadline:
            time.sleep(0.01)
        at_stop_mm = emulator.position_mm()
        stopper = zcam("stop", "--json")
        out, err = stopper.communicate(timeout=30)
        assert stopper.returncode == 0, err
        _, err = mover.communicate(timeout=30)
        assert mover.returncode == 130, err
        rest_mm = emulator.position_mm()
        assert at_stop_mm < rest_mm < 8.0  # decelerated to rest on the way, not at the target
        assert json.loads(out)["position_mm"] == pytest.approx(rest_mm, abs=1e-3)
        again = zcam("move", "3.0", "--json")  # no --home: the service kept the homing
        out, err = again.communicate(timeout=60)
        assert again.returncode == 0, err
        assert emulator.position_mm() == pytest.approx(3.0, abs=1e-3)
    finally:
        service.send_signal(signal.SIGINT)
        assert service.wait(timeout=30) == 130
        emulator.stop()


# --- a reset controller is never driven blind (issue 22) -----------------------------------


def _reading_mm(bench: Bench) -> float:
    """The emulator's true MPos as the profile's reading (home 16.0 at MPos -1.0)."""
    return bench.emulator.position_mm() + 17.0


def test_three_moves_on_a_stock_controller_are_refused_naming_22(tmp_path: Path) -> None:
    """Stock GRBL ($22=0) on an Arduino: every port opening resets it and MPos restarts at 0
    wherever the carriage is. A profile that homes used to print 5.0000 three times while the
    carriage went 9 mm further each time; now it is refused before anything moves."""
    stock = GrblEmulatorSettings(auto_reset=True, overrides={102: 800.0})
    settings_block = BENCH[BENCH.index("[stage.controller_settings]") : BENCH.index("[camera]")]
    bench = Bench(tmp_path, text=BENCH.replace(settings_block, ""), emulator=stock)
    try:
        for _ in range(3):
            moved = bench.stage("move", "5.0")
            assert moved.returncode == 1, moved.stdout
            line = _one_line(moved.stderr)
            assert "$22=0" in line and 'stage.homing = "cycle"' in line
        assert bench.emulator.carriage_span_mm() == (0.0, 0.0)  # never moved
        assert b"G1" not in bench.emulator.received
    finally:
        bench.close()


def test_a_homing_by_an_earlier_command_is_not_trusted_on_a_board_that_keeps_its_state(
    tmp_path: Path,
) -> None:
    """A CNC shield on a USB-serial adapter does not reset when its port opens: MPos survives,
    but no command can tell that nothing reset it between two connections; `move` asks for
    --home or serve, and --home gives the same carriage position every time."""
    bench = Bench(tmp_path, auto_reset=False)
    try:
        assert bench.stage("home").returncode == 0
        status = bench.stage("status", "--json")
        report = json.loads(status.stdout)
        assert report["needs_homing"] is True and report["reference"].startswith("none (")
        moved = bench.stage("move", "5.0")
        assert moved.returncode == 1
        line = _one_line(moved.stderr)
        assert "add --home" in line and f"zcam stage {bench.profile} serve" in line
        assert "unlock" in line  # GRBL has $X (through the service)
        for _ in range(3):
            homed = bench.stage("move", "5.0", "--home", "--json")
            assert homed.returncode == 0, homed.stderr
            assert json.loads(homed.stdout)["reference"].startswith("homed (")
            assert _reading_mm(bench) == pytest.approx(5.0, abs=2e-3)
    finally:
        bench.close()


NO_HOMING = (
    BENCH.replace('"$20" = 1\n', "")
    .replace('"$22" = 1\n', "")
    .replace('home_direction = "positive"\nhome_position_mm = 16.0\n', 'homing = "none"\n')
)


def test_a_stage_without_homing_says_what_its_readings_are_relative_to(tmp_path: Path) -> None:
    """No homing switch ($22=0, homing = "none"): readings count from the carriage at the
    controller's last reset. Every report says so; an Arduino resets as each command opens the
    port, so a one-off `move` is refused (it would land relative to wherever the carriage is);
    through `serve` the reference holds; `acquire` needs the profile's confirmation."""
    bench = Bench(tmp_path, text=NO_HOMING)
    try:
        status = bench.stage("status", "--json")
        report = json.loads(status.stdout)
        assert status.returncode == 0, status.stderr
        assert report["needs_homing"] is False and report["position_mm"] == 0.0
        assert report["reference"].startswith("power-up (no homing: readings are relative to")
        text = bench.stage("status").stdout
        assert "reference: power-up (no homing" in text
        for _ in range(2):
            moved = bench.stage("move", "5.0")
            assert moved.returncode == 1
            line = _one_line(moved.stderr)
            assert "reset as this command opened its port" in line and " serve" in line
        assert bench.emulator.carriage_span_mm() == (0.0, 0.0)
        acquire = bench.zcam("acquire", str(bench.profile), "--out", str(tmp_path / "run1"))
        _, err = acquire.communicate(timeout=60)
        assert acquire.returncode == 2
        assert "stage.acquire_without_homing = true" in _one_line(err)
        assert not (tmp_path / "run1").exists()
        service, _ = bench.serve()
        for _ in range(2):  # the same reading twice: one move, the reference held
            moved = bench.stage("move", "5.0", "--json")
            assert moved.returncode == 0, moved.stderr
            assert json.loads(moved.stdout)["reference"].startswith("power-up (")
        assert bench.emulator.carriage_mm() == pytest.approx(5.0, abs=2e-3)
        assert bench.stage("release").returncode == 0
        assert service.wait(timeout=30) == 0
        confirmed = bench.profile.read_text().replace(
            'homing = "none"\n', 'homing = "none"\nacquire_without_homing = true\n'
        )
        bench.profile.write_text(confirmed)
        acquire = bench.zcam("acquire", str(bench.profile), "--out", str(tmp_path / "run2"))
        _, err = acquire.communicate(timeout=300)
        assert acquire.returncode == 0, err
        assert (tmp_path / "run2" / "run.json").is_file()
    finally:
        bench.close()


def test_a_brown_out_under_serve_marks_the_stage_unhomed_at_once(bench: Bench) -> None:
    _service, lines = bench.serve()
    assert bench.stage("home").returncode == 0
    assert bench.stage("move", "3.0").returncode == 0
    bench.emulator.power_cycle()  # a brown-out, or a DTR toggle on an Arduino
    said = lines.get(timeout=30)
    while "reset by itself" not in said:
        said = lines.get(timeout=30)
    assert "unhomed" in said
    status = bench.stage("status", "--json")
    assert status.returncode == 0, status.stderr
    report = json.loads(status.stdout)
    assert report["needs_homing"] is True and report["reference"].startswith("none (")
    start = len(bench.emulator.received)
    moved = bench.stage("move", "4.0")
    assert moved.returncode == 1
    assert "not homed" in _one_line(moved.stderr)
    assert b"G1" not in bench.emulator.received[start:]
    assert bench.stage("home").returncode == 0
    assert bench.stage("move", "4.0").returncode == 0
    assert _reading_mm(bench) == pytest.approx(4.0, abs=2e-3)


def test_a_reset_under_serve_stops_the_move_that_was_running(bench: Bench) -> None:
    bench.serve()
    assert bench.stage("home").returncode == 0
    mover = bench.zcam("stage", str(bench.profile), "move", "2.0")
    assert bench.wait_state("Run") == "Run"
    bench.emulator.power_cycle()
    _, err = mover.communicate(timeout=60)
    assert mover.returncode == 1
    line = _one_line(err)
    assert "StageDisconnected" in line and "reset mid-session" in line
    carriage_mm = bench.emulator.carriage_mm()
    status = bench.stage("status", "--json")
    assert json.loads(status.stdout)["needs_homing"] is True
    assert bench.emulator.carriage_mm() == carriage_mm  # at rest, short of the target
    assert bench.emulator.home_switch_mm - 15.0 < carriage_mm < bench.emulator.home_switch_mm


def test_a_zaber_that_is_not_homed_is_told_to_home_never_to_unlock(tmp_path: Path) -> None:
    """A Zaber has no `unlock`; it keeps its reference between connections, so a `home` in one
    command holds for the next one, without `serve`."""
    template = tmp_path / "zaber-template.toml"
    template.write_text(ZABER.format(port="/dev/null"), encoding="utf-8")
    settings = load_profile(template).stage
    emulator = ZaberEmulator(
        ZaberEmulatorSettings(
            microstep_mm=1 / 20997.375,
            max_speed_mm_s=settings.max_speed_mm_s,
            accel_mm_s2=settings.accel_mm_s2,
            power_on_carriage_mm=4.0,
            time_scale=0.1,
        )
    )
    emulator.start()
    profile = tmp_path / "zaber.toml"
    profile.write_text(ZABER.format(port=emulator.port), encoding="utf-8")

    def stage(*argv: str) -> subprocess.CompletedProcess[str]:
        command = [sys.executable, "-m", "zcam", "stage", str(profile), *argv]
        return subprocess.run(command, capture_output=True, text=True, timeout=60)

    try:
        moved = stage("move", "3.0")
        assert moved.returncode == 1
        line = _one_line(moved.stderr)
        assert "WR" in line and "add --home" in line and "keeps its reference" in line
        assert "unlock" not in line
        assert stage("home").returncode == 0
        moved = stage("move", "3.0", "--json")
        assert moved.returncode == 0, moved.stderr
        assert json.loads(moved.stdout)["reference"].startswith("homed (")
        assert emulator.position_mm() == pytest.approx(3.0, abs=1e-3)
    finally:
        emulator.stop()
