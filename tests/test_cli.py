"""The zcam command line: exit codes, one-line errors, no tracebacks."""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys

import pytest

from zcam.config.errors import InputError
from zcam.rig.cli import COMMANDS, main
from zcam.rig.errors import StageTimeout


def run_zcam(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "zcam", *args], capture_output=True, text=True, timeout=120
    )


def test_python_dash_m_rig_and_help():
    result = run_zcam("--help")
    assert result.returncode == 0
    assert "config" in result.stdout


def test_config_show_prints_a_profile_that_checks(tmp_path):
    result = run_zcam("config", "show", "sim")
    assert result.returncode == 0
    shown = tmp_path / "shown.toml"
    shown.write_text(result.stdout)
    assert main(["config", "check", str(shown)]) == 0


def test_config_check_reports_problems_with_exit_2_and_no_traceback(tmp_path):
    bad = tmp_path / "rig.toml"
    bad.write_text('[stage]\nkind = "grbl"\nsoft_limits_mm = [5, 2]\n[sensr]\n')
    result = run_zcam("config", "check", str(bad))
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert lines == [
        "zcam: rig.toml: stage.soft_limits_mm: expected [min, max] with min < max, got [5, 2]",
        "zcam: rig.toml: sensr: unknown key (check its spelling)",
    ]
    assert "Traceback" not in result.stderr


@pytest.mark.parametrize(
    "args", [["config", "check", "/no/such/file.toml"], ["nonsense"], ["config"]]
)
def test_bad_invocations_exit_2(args):
    result = run_zcam(*args)
    assert result.returncode == 2
    assert "Traceback" not in result.stderr
    assert result.stderr.strip()


def test_config_copy_writes_the_bundled_template_and_refuses_to_overwrite(tmp_path):
    from zcam.config.profile import PROFILE_DIR

    target = tmp_path / "rig.toml"
    assert main(["config", "copy", "bench-grbl", str(target)]) == 0
    assert target.read_text() == (PROFILE_DIR / "bench-grbl.toml").read_text()
    assert main(["config", "check", str(target)]) == 2  # a template until filled in
    assert main(["config", "copy", "bench-grbl", str(target)]) == 2
    assert main(["config", "copy", "no-such", str(tmp_path / "x.toml")]) == 2
    assert not (tmp_path / "x.toml").exists()


@pytest.mark.parametrize(
    ("error", "code", "line"),
    [
        (ValueError("operands could not be broadcast"), 1, "internal error: ValueError:"),
        (InputError("run1: no run.json"), 2, "run1: no run.json"),
        (StageTimeout("grbl:/dev/ttyUSB0", "?"), 1, "StageTimeout: grbl:/dev/ttyUSB0"),
        (OSError(28, "No space left on device"), 1, "No space left on device"),
        (KeyboardInterrupt(), 130, "interrupted"),
    ],
)
def test_the_exit_code_follows_the_type_of_the_failure(mocker, capsys, error, code, line):
    # An internal error cannot be produced on purpose, so the plan command is made to raise.
    mocker.patch("zcam.rig.plan.checked_plan", side_effect=error)
    assert main(["plan", "sim"]) == code
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("zcam: ") and line in err[0], err


def test_zcam_debug_shows_the_traceback_of_an_internal_error(tmp_path):
    code = (
        "import zcam.rig.plan as plan\n"
        "from zcam.rig.cli import main\n"
        "def broken(profile):\n"
        "    raise ValueError('operands could not be broadcast')\n"
        "plan.checked_plan = broken\n"
        "raise SystemExit(main(['plan', 'sim']))\n"
    )
    quiet = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    loud = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        env={**os.environ, "ZCAM_DEBUG": "1"},
    )
    assert quiet.returncode == 1 and "Traceback" not in quiet.stderr
    assert "internal error" in quiet.stderr and "ZCAM_DEBUG=1" in quiet.stderr
    assert loud.returncode == 1 and "Traceback" in loud.stderr and "in broken" in loud.stderr


def test_version_and_quiet_after_the_command(capsys):
    from importlib.metadata import version

    result = run_zcam("--version")
    assert result.returncode == 0 and result.stdout.strip() == f"zcam {version('zcam')}"
    assert main(["plan", "sim", "-q", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["limits"] == "ok"


def test_json_before_the_command_works_where_the_command_has_it(capsys):
    assert main(["--json", "-q", "plan", "sim"]) == 0
    assert json.loads(capsys.readouterr().out)["limits"] == "ok"
    assert main(["--json", "cache", "info"]) == 0
    assert "max_mb" in json.loads(capsys.readouterr().out)
    with pytest.raises(SystemExit) as refused:
        main(["--json", "cache", "clear"])
    assert refused.value.code == 2
    assert "--json: `zcam cache clear` has no machine-readable output" in capsys.readouterr().err


def test_a_reader_that_stops_early_gets_no_broken_pipe_message(tmp_path):
    from zcam.config.profile import PROFILE_DIR

    # 400 positions: about 100 kB of JSON, more than a pipe buffers, so the writer meets the closed pipe.
    text = (PROFILE_DIR / "sim.toml").read_text().replace("n_positions = 64", "n_positions = 400")
    (tmp_path / "long.toml").write_text(text)
    command = [sys.executable, "-m", "zcam", "plan", str(tmp_path / "long.toml"), "--json"]
    with subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE) as child:
        assert child.stdout is not None and child.stdout.read(10)
        child.stdout.close()  # like `| head -c 10`
        stderr = child.stderr.read().decode() if child.stderr else ""
        child.wait(timeout=60)
    assert "Broken pipe" not in stderr and "Traceback" not in stderr


@pytest.mark.parametrize("name", ["bench-grbl", "bench-zaber"])
def test_config_show_of_a_template_shows_it_with_its_fill_in_values(name):
    from zcam.config.profile import PROFILE_DIR

    shown = run_zcam("config", "show", name)
    assert shown.returncode == 0
    assert shown.stdout == (PROFILE_DIR / f"{name}.toml").read_text()
    assert "a template" in shown.stderr and "FILL IN" in shown.stderr
    as_json = json.loads(run_zcam("config", "show", name, "--json").stdout)
    assert as_json["stage"]["port"].startswith("FILL IN")
    placeholders = (PROFILE_DIR / f"{name}.toml").read_text().count('= "FILL IN')
    checked = run_zcam("config", "check", name)
    lines = checked.stderr.strip().splitlines()
    assert checked.returncode == 2 and len(lines) == placeholders > 0
    assert all("fill in this bench value" in line for line in lines), lines


def _refusal(capsys, argv: list[str]) -> str:
    """The one stderr line of a command line that argparse refuses (exit 2)."""
    with pytest.raises(SystemExit) as refused:
        main(argv)
    assert refused.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    return err[0]


def test_json_after_a_command_without_it_is_refused_like_before_it(tmp_path, capsys):
    target = tmp_path / "rig.toml"
    line = _refusal(capsys, ["config", "copy", "sim", str(target), "--json"])
    assert line.startswith("zcam config copy: --json: this command has no machine-readable")
    assert not target.exists()


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (
            ["reconstruct", "r", "--calibraton", "c.json"],
            "option --calibraton; did you mean --calibration?",
        ),
        (
            ["reconstruct", "r", "--calib", "c.json", "--out", "v"],
            "option --calib; did you mean --calibration?",
        ),
        (["acquire", "sim", "--out", "r", "--hom"], "option --hom; did you mean --home?"),
        (["-v"], "zcam: unrecognized option -v; did you mean --version?"),
        (["config", "show", "sim", "--jsn"], "option --jsn; did you mean --json?"),
    ],
)
def test_an_unknown_or_abbreviated_option_is_named_with_its_close_match(
    capsys, tmp_path, monkeypatch, argv, message
):
    monkeypatch.chdir(tmp_path)  # where an abbreviation taken for its option would write
    assert message in _refusal(capsys, argv)
    assert list(tmp_path.iterdir()) == []


def test_no_parser_accepts_abbreviations():
    from zcam.rig.cli import build_parser

    parsers = [build_parser()]
    for parser in parsers:
        assert parser.allow_abbrev is False, parser.prog
        for action in parser._actions:
            if isinstance(action, argparse._SubParsersAction):
                parsers.extend(action.choices.values())
    assert len(parsers) > len(COMMANDS)


def test_option_values_and_negative_numbers_are_not_taken_for_options(tmp_path, capsys):
    from zcam.rig.cli import build_parser

    args = build_parser().parse_args(
        [
            "reconstruct",
            "r",
            "--calibration=c.json",
            "--depth-range-mm",
            "-1",
            "5",
            "--lambda",
            "-2",
        ]
    )
    assert (args.calibration.name, args.depth_range_mm, args.lambda_rel) == (
        "c.json",
        [-1.0, 5.0],
        "-2",
    )


def test_analyze_refuses_an_existing_out_unless_overwrite(tmp_path, capsys):
    out = tmp_path / "analysis"
    out.mkdir()
    (out / "notes.txt").write_text("kept")
    assert main(["analyze", "--mask", "pinhole", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [
        f"zcam: --out {out}: already exists; choose another folder or add --overwrite to replace it"
    ]
    assert [p.name for p in out.iterdir()] == ["notes.txt"]


@pytest.mark.slow
def test_analyze_overwrite_replaces_the_folder_once_the_new_one_is_complete(tmp_path, monkeypatch):
    monkeypatch.setenv("ZCAM_CACHE_DIR", str(tmp_path / "cache"))
    profile = tmp_path / "small.toml"
    profile.write_text(
        "[sensor]\npixel_pitch_mm = 0.0768\nshape = [24, 32]\n"
        "[plan]\ngap_near_mm = 5.0\ngap_far_mm = 10.0\nn_positions = 12\n",
        encoding="utf-8",
    )
    out = tmp_path / "analysis"
    out.mkdir()
    (out / "old.txt").write_text("from an earlier analysis")
    argv = ["-q", "analyze", "--profile", str(profile), "--mask", "pinhole", "--out", str(out)]
    assert main([*argv, "--overwrite"]) == 0
    assert sorted(p.name for p in out.iterdir()) == [
        "analysis.json",
        "pinhole_fig3.png",
        "pinhole_fig4.png",
    ]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["analysis", "cache", "small.toml"]


@pytest.mark.parametrize("name", ["bench-grbl", "bench-zaber"])
def test_bench_templates_take_darks_and_mark_only_values_without_defaults(name):
    import tomllib

    from zcam.config.profile import PROFILE_DIR

    text = (PROFILE_DIR / f"{name}.toml").read_text(encoding="utf-8")
    assert tomllib.loads(text)["plan"]["n_dark"] > 0
    sensor = text[text.index("[sensor]") : text.index("[geometry]")]
    marked = [line for line in sensor.splitlines() if "FILL IN" in line]
    assert marked and all("pixel pitch" in line for line in marked), marked
    assert "checks both against the camera" in sensor
