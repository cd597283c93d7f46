"""The README's "On the bench" block runs as written, line by line, as separate processes.

The block is parsed from README.md (the first ```sh block after "## On the bench"), and so is
the bench that stands in for the hardware: the ```sh block after "Without a bench", which serves
`zcam sim serve grbl --profile rig.toml` (the controller the filled-in template describes,
resetting whenever its port opens, as an Arduino does). Each line runs as its own
`python -m zcam …` process in a fresh folder; a line ending in `&` runs in the background (the
emulator, and `serve`, which must still be running when the last line releases it, and then
exit 0). Every other line must exit 0. The sequence passes only if homing survives between
commands (it fails on a zcam without `serve`: `move` finds the stage unhomed), and only if the
emulator comes up as the profile says (a stock one, `$22=0`, is refused naming `$22`).

What the test does that a user would do by hand, as the README says: after `config copy`, fills
in the template's FILL IN values but the port (sensor pitch 0.0768 mm and a 114 × 171 frame, gap
0 mm at stage 0, 800 steps per mm, soft limits [4, 11] mm, homing toward positive to a home
reading of 12 mm) and, having no camera, puts the virtual camera in `[camera]` with a point
source 100 mm out in `[sim.scene]` (the sim-point rig's noise and imperfections in `[sim]`);
starts the emulator and puts the pty it prints in `stage.port`; before the second `acquire`,
swaps the point source for the scene (the sim rig's five balls), as the user swaps the object in
front of the mask. Nothing is sent to the controller by hand.
What it shrinks: 16 positions instead of the template's 64, the emulator 50× faster than real
time (`--time-scale 0.02` added to its line), and the reconstruction's iterations
(`[recon] iterations = 30`).
"""

from __future__ import annotations

import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = [pytest.mark.slow, pytest.mark.e2e]

README = Path(__file__).resolve().parent.parent / "README.md"
SHRINK_EMULATOR = ["--time-scale", "0.02"]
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


def readme_lines(heading: str) -> list[str]:
    """The command lines of the first sh block after `heading` in README.md, comments and blank
    lines dropped."""
    text = README.read_text(encoding="utf-8")
    assert heading in text, f"README.md: no {heading!r}"
    section = text[text.index(heading) :]
    block = re.search(r"```sh\n(.*?)```", section, re.S)
    assert block is not None, f"README.md: no sh block after {heading!r}"
    lines = [line.split("  #")[0].strip() for line in block.group(1).splitlines()]
    return [line for line in lines if line and not line.startswith("#")]


def bench_lines() -> list[str]:
    """The command lines of the README's bench block."""
    return readme_lines("## On the bench")


def _start(line: str, cwd: Path, extra: list[str] | None = None) -> subprocess.Popen[str]:
    """A README line run in the background (its `&` dropped)."""
    assert line.endswith("&"), line
    words = shlex.split(line.rstrip("&"))
    assert words[0] == "zcam", line
    return subprocess.Popen(
        [sys.executable, "-m", "zcam", *words[1:], *(extra or [])],
        cwd=cwd,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def _fill_in(profile: Path) -> None:
    """Every FILL IN value of the template but the port, which the emulator gives."""
    text = profile.read_text(encoding="utf-8")
    for key, value in FILLED.items():
        text, n = re.subn(rf'^{key} = "FILL IN[^"]*"', f"{key} = {value}", text, flags=re.M)
        assert n == 1, key
    assert re.findall(r'^(\w+) = "FILL IN', text, flags=re.M) == ["port"]
    text = text.replace("shape = [1080, 1440]", "shape = [114, 171]")
    text = text.replace("n_positions = 64", "n_positions = 16")
    camera = text.index("[camera]")
    recon = text.index("[recon]")
    text = text[:camera] + '[camera]\nkind = "sim"\n\n' + text[recon:]
    text += "iterations = 30\n" + SIM + POINT_SOURCE
    profile.write_text(text, encoding="utf-8")


def _set_port(profile: Path, port: str) -> None:
    text = profile.read_text(encoding="utf-8")
    text, n = re.subn(r'^port = "FILL IN[^"]*"', f'port = "{port}"', text, flags=re.M)
    assert n == 1
    profile.write_text(text, encoding="utf-8")


def _swap_object(profile: Path) -> None:
    text = profile.read_text(encoding="utf-8")
    profile.write_text(text.replace(POINT_SOURCE, BALLS), encoding="utf-8")


def test_the_readme_bench_sequence_runs_as_written(tmp_path: Path) -> None:
    lines = bench_lines()
    (emulator_line,) = readme_lines("Without a bench")
    assert any(line.endswith("&") for line in lines)
    assert lines[0].startswith("zcam config copy ")
    background: list[tuple[str, subprocess.Popen[str]]] = []
    emulator: subprocess.Popen[str] | None = None
    acquired = 0
    try:
        for index, line in enumerate(lines):
            words = shlex.split(line.rstrip("&"))
            assert words[0] == "zcam", line
            if words[1] == "acquire":
                if acquired == 1:
                    _swap_object(tmp_path / "rig.toml")
                acquired += 1
            if line.endswith("&"):
                process = _start(line, tmp_path)
                assert process.stdout is not None
                assert " serving " in process.stdout.readline(), line  # ready, as the user sees
                background.append((line, process))
                continue
            command = [sys.executable, "-m", "zcam", *words[1:]]
            done = subprocess.run(
                command, cwd=tmp_path, capture_output=True, text=True, timeout=600
            )
            assert done.returncode == 0, f"{line}: exit {done.returncode}: {done.stderr}"
            if index == 0:  # the template: filled in, then the bench that stands in for one
                _fill_in(tmp_path / words[-1])
                emulator = _start(emulator_line, tmp_path, SHRINK_EMULATOR)
                assert emulator.stdout is not None
                port = emulator.stdout.readline().strip()
                assert port.startswith("/dev/"), (port, emulator_line)
                _set_port(tmp_path / words[-1], port)
        for line, process in background:
            process.wait(timeout=30)
            assert process.returncode == 0, f"{line}: exit {process.returncode}"
    finally:
        for _, process in background:
            if process.poll() is None:
                process.kill()
        if emulator is not None:
            emulator.terminate()
            emulator.communicate(timeout=30)
    assert acquired == 2
    assert (tmp_path / "volume1" / "summary.json").is_file()
    assert (tmp_path / "calibration.json").is_file()
