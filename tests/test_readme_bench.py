"""The README's "On the bench" block runs as written, line by line, as separate processes.

The block is parsed from README.md (the first ```sh block after "## On the bench") and each line
runs as its own `python -m zcam …` process in a fresh folder; a line ending in `&` runs in the
background (here `serve`, which must still be running when the last line releases it, and then
exit 0). Every other line must exit 0.

The bench is `zcam sim serve grbl`, started as its own process: an emulated GRBL that resets
whenever its port opens, as an Arduino does, so the sequence passes only if homing survives
between commands (it fails on a zcam without `serve`: `move` finds the stage unhomed). What the
test does that a user would do by hand:
- sets up the controller once, before the sequence, through the pty as with a serial terminal:
  homing, soft and hard limits on (`$22=1`, `$20=1`, `$21=1`) and `$102=800` steps per mm;
- after `config copy`, fills in the template's FILL IN values (sensor pitch 0.0768 mm and a
  114 × 171 frame, gap 0 mm at stage 0, the pty as the port, 800 steps per mm, soft limits
  [4, 11] mm, homing toward positive to a home reading of 12 mm) and, having no camera, puts the
  virtual camera in `[camera]` with a point source 100 mm out in `[sim.scene]` (the sim-point
  rig's noise and imperfections in `[sim]`);
- before the second `acquire`, swaps the point source for the scene (the sim rig's five balls),
  as the user swaps the object in front of the mask.
What it shrinks: 16 positions instead of the template's 64, the emulator 50× faster than real
time (`--time-scale 0.02`), and the reconstruction's iterations (`[recon] iterations = 30`).
"""

from __future__ import annotations

import re
import shlex
import subprocess
import sys
import time
from pathlib import Path

import pytest
import serial

pytestmark = [pytest.mark.slow, pytest.mark.e2e]

README = Path(__file__).resolve().parent.parent / "README.md"
BOARD_SETUP = ("$22=1", "$20=1", "$21=1", "$102=800")
FILLED = {
    "pixel_pitch_mm": "0.0768",
    "gap_at_stage_zero_mm": "0.0",
    "steps_per_mm": "800.0",
    "soft_limits_mm": "[4.0, 11.0]",
    "home_direction": '"positive"',
    "home_position_mm": "12.0",
}
POINT_SOURCE = """
[sim.scene]
kind = "points"
positions_mm = [[0.0, 0.0, 100.0]]
weights = [100.0]
"""
BALLS = """
[sim.scene]
kind = "spheres"
centres_mm = [[-2.0, 2.0, 5.0], [-0.5, 0.5, 6.25], [1.0, -1.0, 7.5], [2.5, -2.5, 8.75]]
diameter_mm = 0.2
lattice_mm = 0.02
"""
SIM = """
[sim]
seed = 0

[sim.noise]
full_well_e = 20000.0
read_noise_e = 5.0528

[sim.truth]
gap_error_mm = 0.2
drift_px = 3.0
"""


def bench_lines() -> list[str]:
    """The command lines of the README's bench block, comments and blank lines dropped."""
    text = README.read_text(encoding="utf-8")
    section = text[text.index("## On the bench") :]
    block = re.search(r"```sh\n(.*?)```", section, re.S)
    assert block is not None, "README.md: no sh block under 'On the bench'"
    lines = [line.split("  #")[0].strip() for line in block.group(1).splitlines()]
    return [line for line in lines if line and not line.startswith("#")]


def _serve_emulator() -> tuple[subprocess.Popen[str], str]:
    process = subprocess.Popen(
        [sys.executable, "-m", "zcam", "sim", "serve", "grbl", "--time-scale", "0.02"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    assert process.stdout is not None
    return process, process.stdout.readline().strip()


def _set_up_board(port: str) -> None:
    """The user's one-time controller setup, over a serial terminal."""
    with serial.Serial(port, 115200, timeout=5.0) as link:
        time.sleep(0.2)  # the power-up after the port opened
        link.reset_input_buffer()
        for line in BOARD_SETUP:
            link.write(line.encode() + b"\r\n")
            assert link.read_until(b"ok\r\n").endswith(b"ok\r\n"), line


def _fill_in(profile: Path, port: str) -> None:
    text = profile.read_text(encoding="utf-8")
    values = FILLED | {"port": f'"{port}"'}
    for key, value in values.items():
        text, n = re.subn(rf'^{key} = "FILL IN[^"]*"', f"{key} = {value}", text, flags=re.M)
        assert n == 1, key
    assert not re.search(r'= "FILL IN', text)
    text = text.replace("shape = [1080, 1440]", "shape = [114, 171]")
    text = text.replace("n_positions = 64", "n_positions = 16")
    camera = text.index("[camera]")
    recon = text.index("[recon]")
    text = text[:camera] + '[camera]\nkind = "sim"\n\n' + text[recon:]
    text += "iterations = 30\n" + SIM + POINT_SOURCE
    profile.write_text(text, encoding="utf-8")


def _swap_object(profile: Path) -> None:
    text = profile.read_text(encoding="utf-8")
    profile.write_text(text.replace(POINT_SOURCE, BALLS), encoding="utf-8")


def test_the_readme_bench_sequence_runs_as_written(tmp_path: Path) -> None:
    lines = bench_lines()
    assert any(line.endswith("&") for line in lines)
    emulator, port = _serve_emulator()
    background: list[tuple[str, subprocess.Popen[str]]] = []
    acquired = 0
    try:
        assert port.startswith("/dev/"), port
        _set_up_board(port)
        for line in lines:
            words = shlex.split(line.rstrip("&"))
            assert words[0] == "zcam", line
            if words[1] == "acquire":
                if acquired == 1:
                    _swap_object(tmp_path / "rig.toml")
                acquired += 1
            command = [sys.executable, "-m", "zcam", *words[1:]]
            if line.endswith("&"):
                process = subprocess.Popen(
                    command, cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
                )
                assert process.stdout is not None
                assert " serving " in process.stdout.readline(), line  # ready, as the user sees
                background.append((line, process))
                continue
            done = subprocess.run(
                command, cwd=tmp_path, capture_output=True, text=True, timeout=600
            )
            assert done.returncode == 0, f"{line}: exit {done.returncode}: {done.stderr}"
            if words[1:3] == ["config", "copy"]:
                _fill_in(tmp_path / words[-1], port)
        for line, process in background:
            process.wait(timeout=30)
            assert process.returncode == 0, f"{line}: exit {process.returncode}"
    finally:
        for _, process in background:
            if process.poll() is None:
                process.kill()
        emulator.terminate()
        emulator.communicate(timeout=30)
    assert acquired == 2
    assert (tmp_path / "volume1" / "summary.json").is_file()
    assert (tmp_path / "calibration.json").is_file()
