"""How fast `zcam stage PROFILE stop`, run as a separate process, stops a moving GRBL stage.

A GRBL emulator without auto-reset (a board whose port opening does not reset it) is homed and a
`zcam stage PROFILE move` subprocess starts a long move at 1 mm/s. Three cases:
- orphan: the mover is killed (SIGKILL), the stage keeps moving, and `stop` opens the port itself;
- owner: the mover still owns the port, and `stop` goes through its control socket;
- serve: `zcam stage PROFILE serve` owns the port, the move goes through it, and so does `stop`.
Printed for each: the time from launching `stop` until its feed hold `!` reaches the
controller, the time and distance from `!` to rest, against the deceleration v/a and v²/2a,
whether any alarm was raised, and the mover's exit code (130: stopped, as by Ctrl-C).

    python benchmarks/stage_stop.py
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import serial

from zcam.config.profile import load_profile
from zcam.sim.emulators import grbl_emulator_settings
from zcam.sim.grbl import GrblEmulator

SPEED_MM_S, ACCEL_MM_S2 = 1.0, 50.0
PROFILE = f"""
[geometry]
gap_at_stage_zero_mm = 2.0

[stage]
kind = "grbl"
port = "{{port}}"
steps_per_mm = 800.0
soft_limits_mm = [0.0, 15.0]
home_direction = "positive"
home_position_mm = 16.0
max_speed_mm_s = {SPEED_MM_S}
accel_mm_s2 = {ACCEL_MM_S2}

[stage.controller_settings]
"$20" = 1
"$21" = 1
"$22" = 1
"$24" = 300.0
"""


def _zcam(*argv: str) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [sys.executable, "-m", "zcam", *argv],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def _stop_and_measure(emulator: GrblEmulator, profile: Path, label: str) -> None:
    start = len(emulator.received)
    samples: list[tuple[float, float]] = []
    hold_at: list[float] = []
    done = threading.Event()

    def watch() -> None:
        while not done.is_set():
            samples.append((time.monotonic(), emulator.position_mm()))
            if not hold_at and b"!" in emulator.received[start:]:
                hold_at.append(time.monotonic())
            time.sleep(0.0005)

    watcher = threading.Thread(target=watch)
    launched = time.monotonic()
    watcher.start()
    stopper = _zcam("stage", str(profile), "stop")
    _, stop_err = stopper.communicate()
    time.sleep(0.2)
    done.set()
    watcher.join()
    t_hold = hold_at[0]
    at_hold = next(p for t, p in samples if t >= t_hold)
    final = samples[-1][1]
    rest = next(t for t, p in samples if t >= t_hold and p == final)
    alarm = b"ALARM" in emulator.sent
    print(f"[{label}]")
    print(f"  stop process exit code           {stopper.returncode} {stop_err.strip()}")
    print(f"  launch -> '!' at the controller  {t_hold - launched:.3f} s")
    print(
        f"  '!' -> at rest                   {rest - t_hold:.4f} s  "
        f"(v/a = {SPEED_MM_S / ACCEL_MM_S2:.4f} s)"
    )
    print(
        f"  distance after '!'               {abs(final - at_hold):.4f} mm  "
        f"(v²/2a = {SPEED_MM_S**2 / (2 * ACCEL_MM_S2):.4f} mm)"
    )
    print(f"  alarm raised                     {alarm}")
    print(f"  state after                      {emulator.state()}")


def _home(emulator: GrblEmulator) -> None:
    with serial.Serial(emulator.port, 115200, timeout=10) as port:
        port.write(b"$H\n")
        port.read_until(b"ok\r\n")


def _moving(emulator: GrblEmulator, profile: Path) -> subprocess.Popen[str]:
    mover = _zcam(
        "stage", str(profile), "move", "2.0", "--home"
    )  # no connection trusts an earlier homing
    while emulator.state() != "Run":
        time.sleep(0.005)
    time.sleep(0.3)  # at speed
    return mover


def main() -> None:
    folder = Path(tempfile.mkdtemp(prefix="zcam-stop-"))
    os.environ.setdefault("ZCAM_RUNTIME_DIR", str(folder / "rt"))
    template = folder / "template.toml"
    template.write_text(PROFILE.format(port="/dev/null"), encoding="utf-8")
    settings = load_profile(template).stage
    emulator = GrblEmulator(grbl_emulator_settings(settings, auto_reset=False))
    emulator.start()
    profile = folder / "rig.toml"
    profile.write_text(PROFILE.format(port=emulator.port), encoding="utf-8")
    try:
        _home(emulator)
        mover = _moving(emulator, profile)
        mover.kill()
        mover.communicate()
        _stop_and_measure(emulator, profile, "orphan: the mover was killed; stop opens the port")

        _home(emulator)
        mover = _moving(emulator, profile)
        _stop_and_measure(emulator, profile, "owner: stop through the moving command's socket")
        mover.communicate()
        print(f"  mover exit code                  {mover.returncode}")

        _home(emulator)
        service = _zcam("stage", str(profile), "serve")
        assert service.stdout is not None
        service.stdout.readline()
        mover = _moving(emulator, profile)
        _stop_and_measure(emulator, profile, "serve: stop through the port-owning service")
        mover.communicate()
        print(f"  mover exit code                  {mover.returncode}")
        service.send_signal(signal.SIGINT)
        service.communicate()
    finally:
        emulator.stop()


if __name__ == "__main__":
    main()
