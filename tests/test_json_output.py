"""`--json` is pure: every `zcam` command that takes it prints one JSON document on stdout.

The commands are read from the argparse tree (`zcam.rig.cli.build_parser`), so a new command
with `--json` fails `test_every_json_command_is_run_here` until it gets an invocation below.
Each runs as a subprocess, progress bars on, `--json` and `-q` written after the subcommand where
the test says so. stdout must parse whole with `json.loads`; stderr may hold only zcam's own
lines (`zcam: …`: progress, notes and warnings) and tqdm progress bars: nothing from logging's
default handler, matplotlib, OpenCV or a bare print.

The commands that need runs, a calibration and a volume take them from one `zcam demo --quick
--json` (itself one of the cases), made once for the module; they are the slow ones.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from zcam.rig.cli import build_parser

Command = tuple[str, ...]
SMALL_PROFILE = (
    "[sensor]\npixel_pitch_mm = 0.0768\nshape = [24, 32]\n"
    "[plan]\ngap_near_mm = 5.0\ngap_far_mm = 10.0\nn_positions = 12\n"
    "[recon]\ndepth_near_mm = 5.0\ndepth_far_mm = 10.0\n"
)
BAR = re.compile(r"\d+%\|")


def json_commands(parser: argparse.ArgumentParser | None = None, path: Command = ()) -> set:
    """Every (sub)command path whose parser has a --json option (the top level's `--json`,
    which a command without one refuses, is not a command)."""
    parser = parser or build_parser()
    found = set()
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                found |= json_commands(sub, (*path, name))
        elif "--json" in action.option_strings and path:
            found.add(path)
    return found


class Outputs:
    """Inputs the commands read, made on first use: the demo's folder, a small .npz stack and
    a small analysis profile."""

    def __init__(self, folder: Path) -> None:
        self.folder = folder
        self._demo: subprocess.CompletedProcess[str] | None = None

    def demo_result(self) -> subprocess.CompletedProcess[str]:
        """`zcam demo --quick --json`, run the first time it is asked for."""
        if self._demo is None:
            self._demo = zcam("demo", "--quick", "--out", str(self.folder / "demo"), "--json")
        return self._demo

    @property
    def demo_dir(self) -> Path:
        assert self.demo_result().returncode == 0, self.demo_result().stderr
        return self.folder / "demo"

    def stack_npz(self) -> Path:
        path = self.folder / "stack.npz"
        if not path.exists():
            frames = np.random.default_rng(0).random((4, 16, 16), dtype=np.float32)
            np.savez(path, frames=frames, gaps_mm=np.linspace(5.0, 10.0, 4), pixel_pitch_mm=0.05)
        return path

    def small_profile(self) -> Path:
        path = self.folder / "small.toml"
        path.write_text(SMALL_PROFILE, encoding="utf-8")
        return path

    def new(self, name: str) -> str:
        return str(self.folder / "made" / name)


def zcam(*argv: str) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "COLUMNS": "80"}
    return subprocess.run(
        [sys.executable, "-m", "zcam", *argv],
        capture_output=True,
        text=True,
        env=env,
        timeout=300,
    )


# How each command runs; argv without --json. The stage commands start the emulator
# (`port = "sim"`) in each process.
INVOCATIONS: dict[Command, Callable[[Outputs], list[str]]] = {
    ("config", "show"): lambda o: ["config", "show", "sim"],
    ("config", "check"): lambda o: ["config", "check", "sim"],
    ("plan",): lambda o: ["plan", "sim"],
    ("cache", "info"): lambda o: ["cache", "info"],
    ("resolution",): lambda o: ["resolution", "--profile", "sim"],
    ("stage", "status"): lambda o: ["stage", "sim", "status"],
    ("stage", "home"): lambda o: ["stage", "sim", "home"],
    ("stage", "move"): lambda o: ["stage", "sim", "move", "6", "--home"],
    ("stage", "stop"): lambda o: ["stage", "sim", "stop"],
    ("stage", "unlock"): lambda o: ["stage", "sim", "unlock"],
    ("stage", "resume"): lambda o: ["stage", "sim", "resume"],
    ("selftest",): lambda o: ["selftest", "sim", "--stage"],
    ("analyze",): lambda o: [
        "analyze",
        *("--profile", str(o.small_profile()), "--mask", "stereo", "--planes", "3"),
        *("--out", o.new("analysis")),
    ],
    ("import",): lambda o: [
        "import",
        str(o.stack_npz()),
        *("--out", o.new("imported"), "--mask", "mseq-2-5", "--mask-pitch-mm", "0.08"),
    ],
    ("design-mask",): lambda o: [
        "design-mask",
        *("--pixel-pitch-mm", "0.3", "--sensor", "12,16", "--positions", "8"),
        *("--pitch-mm", "0.12", "--cells", "15,17", "--iterations", "10", "--moves", "2"),
        *("--out", o.new("design")),
    ],
    ("demo",): lambda o: ["demo"],  # the module's demo itself, see test_json_is_pure
    ("inspect",): lambda o: ["inspect", str(o.demo_dir / "scene-run")],
    ("calibrate",): lambda o: [
        "calibrate",
        str(o.demo_dir / "calibration-run"),
        *("--out", o.new("calibration.json"), "--report", o.new("report")),
    ],
    ("reconstruct",): lambda o: [
        "reconstruct",
        str(o.demo_dir / "scene-run"),
        *("--calibration", str(o.demo_dir / "calibration.json"), "--out", o.new("volume")),
        *("--iters", "3", "--scene-margin", "0"),
    ],
}
FAST = {("config", "show"), ("config", "check"), ("plan",), ("cache", "info"), ("stage", "status")}
"""The cases cheap enough for the quick suite (well under a second each)."""


@pytest.fixture(scope="module")
def outputs(tmp_path_factory: pytest.TempPathFactory) -> Outputs:
    folder = tmp_path_factory.mktemp("json-output")
    (folder / "made").mkdir()
    return Outputs(folder)


def assert_only_progress_and_notes(stderr: str) -> None:
    """Every piece of stderr (split at line ends and carriage returns) is a `zcam: ` line or a
    tqdm bar."""
    for piece in re.split(r"[\r\n]+", stderr):
        if piece.strip():
            assert piece.startswith("zcam: ") or BAR.search(piece), repr(piece)


def test_every_json_command_is_run_here():
    assert json_commands() == set(INVOCATIONS)


@pytest.mark.parametrize("command", sorted(INVOCATIONS))
def test_json_and_quiet_are_accepted_after_the_subcommand(command, tmp_path):
    parser = build_parser()
    argv = INVOCATIONS[command](_Unread(tmp_path))
    for order in ([*argv, "--json", "-q"], ["-q", *argv, "--json"]):
        args = parser.parse_args(order)
        assert args.json is True and args.quiet is True, order


class _Unread(Outputs):
    """Paths only, for parsing: nothing is made."""

    @property
    def demo_dir(self) -> Path:
        return self.folder / "demo"

    def stack_npz(self) -> Path:
        return self.folder / "stack.npz"

    def small_profile(self) -> Path:
        return self.folder / "small.toml"


def _case(command: Command):
    marks = [] if command in FAST else [pytest.mark.slow, pytest.mark.e2e]
    return pytest.param(command, marks=marks, id=" ".join(command))


@pytest.mark.parametrize("command", [_case(c) for c in sorted(INVOCATIONS)])
def test_json_is_pure(command, outputs):
    if command == ("demo",):
        result = outputs.demo_result()
    else:
        result = zcam(*INVOCATIONS[command](outputs), "--json")
    assert result.returncode == 0, result.stderr
    document = json.loads(result.stdout)
    assert isinstance(document, dict | list) and document, result.stdout
    assert_only_progress_and_notes(result.stderr)


@pytest.mark.slow
@pytest.mark.e2e
def test_demo_json_is_its_summary_and_progress_stays_on_stderr(outputs):
    """The demo's --json is demo.json (the calibration's lines are not on stdout), and its
    progress bars went to stderr."""
    result = outputs.demo_result()
    printed = json.loads(result.stdout)
    assert printed == json.loads((outputs.demo_dir / "demo.json").read_text())
    assert BAR.search(result.stderr) and "zcam: [2/5] calibrate" in result.stderr
