"""Profiles mean what they say (issue 12 §5, §6), through `zcam config check` and the commands.

Each careless or hostile profile is refused with one line per problem on stderr, exit 2, naming
the file and the key; the plan checks of `zcam plan` are all part of `zcam config check`; a
profile's relative paths are relative to its folder; a port is a serial device, not a URL.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from zcam.config.profile import load_profile
from zcam.recon.masks import mask_from_settings
from zcam.rig.cli import main

GRBL = '[stage]\nkind = "grbl"\nport = "sim"\nsoft_limits_mm = [4.0, 11.0]\n'
BENCH = (
    '[stage]\nkind = "grbl"\nport = "{port}"\nsteps_per_mm = 800.0\nsoft_limits_mm = [4.0, 11.0]\n'
    'home_direction = "positive"\nhome_position_mm = 12.0\n'
    '[camera]\nkind = "opencv"\n'
)


def check(capsys, tmp_path: Path, text: str | bytes, *command: str) -> tuple[int, list[str]]:
    """`zcam config check rig.toml` (or `zcam COMMAND`, with rig.toml for PROFILE) of a profile
    file: the exit code and the stderr lines."""
    path = tmp_path / "rig.toml"
    path.write_bytes(text if isinstance(text, bytes) else text.encode("utf-8"))
    argv = [
        str(path) if arg == "PROFILE" else arg for arg in command or ("config", "check", "PROFILE")
    ]
    code = main(argv)
    return code, capsys.readouterr().err.strip().splitlines()


def refused(capsys, tmp_path: Path, text: str | bytes, key: str, *command: str) -> str:
    """The profile is refused with exactly one line, naming the file and `key`."""
    code, lines = check(capsys, tmp_path, text, *command)
    assert code == 2, lines
    assert len(lines) == 1, lines
    assert lines[0].startswith("zcam: ") and f"rig.toml: {key}" in lines[0], lines[0]
    return lines[0]


# --- finite values ---------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("text", "key"),
    [
        (GRBL + "reply_timeout_s = inf\n", "stage.reply_timeout_s: expected a finite number"),
        (GRBL + "reply_timeout_s = nan\n", "stage.reply_timeout_s: expected a finite number"),
        (GRBL + "position_tolerance_mm = inf\n", "stage.position_tolerance_mm: expected a finite"),
        (GRBL.replace("11.0]", "inf]"), "stage.soft_limits_mm[1]: expected a finite number"),
        (GRBL + "connect_timeout_s = 1e12\n", "stage.connect_timeout_s: expected at most 3600"),
        ("[plan]\nsettle_s = inf\n", "plan.settle_s: expected a finite number"),
        ("[plan]\nexposure_s = 1e300\n", "plan.exposure_s: expected at most 3600"),
        ("[sensor]\npixel_pitch_mm = inf\n", "sensor.pixel_pitch_mm: expected a finite number"),
        ('[mask]\nkind = "mseq"\npitch_mm = nan\n', "mask.pitch_mm: expected a finite number"),
        ("[geometry]\ngap_at_stage_zero_mm = -inf\n", "geometry.gap_at_stage_zero_mm: expected"),
        ('[camera]\nkind = "sim"\nframe_timeout_s = inf\n', "camera.frame_timeout_s: expected"),
        ("[recon]\ndepth_far_mm = inf\n", "recon.depth_far_mm: expected a finite number"),
        ("[sim.truth]\ngap_error_mm = inf\n", "sim.truth.gap_error_mm: expected a finite"),
    ],
)
def test_inf_and_nan_are_refused_where_a_finite_value_is_meant(capsys, tmp_path, text, key):
    refused(capsys, tmp_path, text, key)


def test_an_infinite_soft_limit_no_longer_lets_a_huge_move_through(capsys, tmp_path):
    # Today [4, inf] let `zcam stage P move 10000` through; now the profile is refused first.
    text = GRBL.replace("11.0]", "inf]")
    refused(capsys, tmp_path, text, "stage.soft_limits_mm[1]", "stage", "PROFILE", "move", "10000")


# --- strict types ----------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("line", "key"),
    [
        ("reply_timeout_s = true", "stage.reply_timeout_s: expected a number, got true"),
        ('reply_timeout_s = "0.5"', "stage.reply_timeout_s: expected a number, got '0.5'"),
        ("baudrate = 115200.0", "stage.baudrate: expected an integer, got 115200.0"),
        ("backlash_mm = false", "stage.backlash_mm: expected a number, got false"),
        ("port = 0", "stage.port: expected a string"),
    ],
)
def test_a_value_of_the_wrong_type_is_refused_not_converted(capsys, tmp_path, line, key):
    text = GRBL.replace('port = "sim"\n', "") + f"{line}\n"
    refused(capsys, tmp_path, text, key)


@pytest.mark.parametrize(
    ("text", "key"),
    [
        ("[plan]\nn_positions = 64.0\n", "plan.n_positions: expected an integer"),
        ("[plan]\nn_average = true\n", "plan.n_average: expected an integer, got true"),
        ("[sensor]\nbit_depth = 12.0\n", "sensor.bit_depth: expected an integer bit depth"),
        ('[sim.noise]\nshot_noise = "yes"\n', "sim.noise.shot_noise: expected true or false"),
        ("[sim.noise]\nshot_noise = 1\n", "sim.noise.shot_noise: expected true or false"),
        ('[camera]\nkind = "opencv"\nsource = true\n', "camera.source: expected a camera index"),
        ("[sim]\nseed = -1\n", "sim.seed: expected at least 0"),
    ],
)
def test_counts_switches_and_sources_are_strict_too(capsys, tmp_path, text, key):
    refused(capsys, tmp_path, text, key)


def test_an_integer_where_seconds_are_meant_reads_as_seconds(capsys, tmp_path):
    code, lines = check(capsys, tmp_path, GRBL + "reply_timeout_s = 1\n")
    assert code == 0, lines
    assert load_profile(tmp_path / "rig.toml").stage.reply_timeout_s == 1.0


# --- explicit gaps ---------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("gaps", "message"),
    [
        ("[5, 6, 6, 7]", "expected distinct gaps, but gaps_mm[2] = 6.0 repeats gaps_mm[1]"),
        ("[5, 7, 6]", "expected strictly increasing or strictly decreasing gaps"),
        ("[5.0, 5.0]", "expected distinct gaps"),
        ("[9, 8, 8.5]", "gaps_mm[2] = 8.5 turns back"),
    ],
)
def test_explicit_gaps_are_strictly_monotonic(capsys, tmp_path, gaps, message):
    text = f'[plan]\nspacing = "explicit"\ngaps_mm = {gaps}\n{GRBL}'
    line = refused(capsys, tmp_path, text, "plan.gaps_mm")
    assert message in line


def test_decreasing_explicit_gaps_are_a_plan(capsys, tmp_path):
    code, lines = check(
        capsys, tmp_path, f'[plan]\nspacing = "explicit"\ngaps_mm = [9, 7, 5]\n{GRBL}'
    )
    assert code == 0, lines


# --- empty and unreadable profiles -----------------------------------------------------------


@pytest.mark.parametrize("text", ["", "\n\n  \n", "# a profile, one day\n# [stage]\n"])
def test_an_empty_profile_is_an_error(capsys, tmp_path, text):
    line = refused(capsys, tmp_path, text, "empty profile")
    assert "start from `zcam config copy`" in line


@pytest.mark.parametrize(
    ("text", "message"),
    [
        (b"\xff\xfe[\x00s\x00", "expected UTF-8 text, got byte 0xff at offset 0"),
        ("x = " + "[" * 3000 + "]" * 3000 + "\n", "not valid TOML: nested too deeply"),
        ("[stage\n", "not valid TOML"),
        ("[plan]\nn_dark = 1\nn_dark = 2\n", "not valid TOML"),
    ],
)
def test_a_file_that_is_no_toml_text_names_the_file(capsys, tmp_path, text, message):
    assert message in refused(capsys, tmp_path, text, "")


def test_a_folder_or_a_huge_file_is_not_read_as_a_profile(capsys, tmp_path):
    (tmp_path / "folder.toml").mkdir()
    assert main(["config", "check", str(tmp_path / "folder.toml")]) == 2
    assert "is a folder" in capsys.readouterr().err
    huge = tmp_path / "frames.toml"
    with open(huge, "wb") as handle:
        handle.truncate(64 * 2**20)  # sparse: 64 MiB of zeros, never read whole
    assert main(["config", "check", str(huge)]) == 2
    assert "expected a profile of at most 8 MiB" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("text", "key"),
    [
        ("stage = 5\n", "stage: expected a table of keys"),
        ("mask = []\n", "mask: expected a table of keys"),
        (
            '[stage]\nport = "/dev/ttyUSB0"\n',
            "stage.kind: missing; expected one of 'grbl', 'micromanager', 'zaber'",
        ),
        ("[mask]\npitch_mm = 0.03\n", "mask.kind: missing; expected one of 'pinhole'"),
        (GRBL.replace("[4.0, 11.0]", "[4.0]"), "stage.soft_limits_mm: expected at least 2 items"),
        (GRBL.replace("[4.0, 11.0]", '"4, 11"'), "stage.soft_limits_mm: expected a list"),
        (GRBL + "reply_timeout = 1\n", "stage.reply_timeout: unknown key"),
    ],
)
def test_structure_errors_name_the_file_and_key(capsys, tmp_path, text, key):
    refused(capsys, tmp_path, text, key)


# --- config check runs the plan's checks ------------------------------------------------------

PLAN_REFUSES = {
    "a gap outside the soft limits": "[plan]\ngap_near_mm = 3.0\n" + GRBL,
    "an approach outside the soft limits": "[plan]\ngap_near_mm = 4.0\n" + GRBL,
    "an explicit gap outside": '[plan]\nspacing = "explicit"\ngaps_mm = [5, 12]\n' + GRBL,
    "overshoot below backlash": "[plan]\novershoot_mm = 0.01\n" + GRBL + "backlash_mm = 0.02\n",
    "tolerance of a step": GRBL + "position_tolerance_mm = 0.05\n",
    "a move no timeout covers": GRBL + "max_speed_mm_s = 1e-5\n",
    "sim camera on a real stage": BENCH.format(port="/dev/ttyUSB0").replace("opencv", "sim"),
    "a camera frame shape that is not the sensor's": BENCH.format(port="/dev/ttyUSB0")
    + "frame_shape = [480, 640]\n[sensor]\nshape = [1080, 1440]\n",
}


@pytest.mark.parametrize("text", PLAN_REFUSES.values(), ids=PLAN_REFUSES.keys())
def test_config_check_refuses_what_plan_refuses_with_the_same_lines(capsys, tmp_path, text):
    plan_code, plan_lines = check(capsys, tmp_path, text, "plan", "PROFILE")
    check_code, check_lines = check(capsys, tmp_path, text)
    assert plan_code == check_code == 2
    assert plan_lines == check_lines and len(check_lines) == 1
    assert check_lines[0].startswith("zcam: rig.toml: plan.") or check_lines[0].startswith(
        ("zcam: rig.toml: stage.", "zcam: rig.toml: camera.")
    )


def test_config_check_names_the_keys_of_a_plan_outside_the_limits(capsys, tmp_path):
    text = PLAN_REFUSES["a gap outside the soft limits"]
    line = refused(capsys, tmp_path, text, "plan.gap_near_mm: frame 0 (gap 3.0000 mm)")
    assert "stage.soft_limits_mm" in line
    line = refused(capsys, tmp_path, PLAN_REFUSES["an approach outside the soft limits"], "")
    assert line.startswith("zcam: rig.toml: plan.overshoot_mm: frame 0 (gap 4.0000 mm)")
    line = refused(capsys, tmp_path, PLAN_REFUSES["an explicit gap outside"], "plan.gaps_mm[1]")


def test_every_plan_problem_is_its_own_line(capsys, tmp_path):
    text = "[plan]\ngap_near_mm = 3.0\novershoot_mm = 0.01\n" + GRBL + "backlash_mm = 0.02\n"
    code, lines = check(capsys, tmp_path, text)
    assert code == 2
    keys = [line.split(": ")[2] for line in lines]
    assert keys == ["plan.overshoot_mm", "plan.gap_near_mm"], lines


def test_config_check_and_plan_agree_on_the_bundled_sim_profiles(capsys):
    for name in ("sim", "sim-point", "sim-72db"):
        assert main(["config", "check", name]) == 0
        assert main(["plan", name, "--json"]) == 0
    assert "ok" in capsys.readouterr().err


# --- relative paths --------------------------------------------------------------------------


def _mask_png(path: Path, cells: np.ndarray) -> None:
    import cv2

    assert cv2.imwrite(str(path), (cells * 255).astype(np.uint8))


def test_relative_paths_resolve_against_the_profile_folder_not_the_current_one(
    tmp_path, monkeypatch
):
    rig, elsewhere = tmp_path / "rig", tmp_path / "elsewhere"
    rig.mkdir()
    elsewhere.mkdir()
    ours = np.eye(5)
    _mask_png(rig / "mask.png", ours)
    _mask_png(elsewhere / "mask.png", 1 - np.eye(5))  # a decoy of the same name
    (rig / "rig.toml").write_text('[mask]\nkind = "file"\npitch_mm = 0.03\npath = "mask.png"\n')
    for cwd in (rig, elsewhere):
        monkeypatch.chdir(cwd)
        for given in (rig / "rig.toml", os.path.relpath(rig / "rig.toml", cwd)):
            profile = load_profile(given)
            assert profile.mask.path == rig.absolute() / "mask.png"
            np.testing.assert_array_equal(mask_from_settings(profile.mask).cells, ours)


def test_config_check_from_another_folder_finds_the_profile_s_files(tmp_path):
    rig = tmp_path / "rig"
    rig.mkdir()
    (rig / "scene.toml").write_text('[[objects]]\nkind = "points"\n')
    (rig / "rig.toml").write_text(f'{GRBL}[sim.scene]\nkind = "file"\npath = "scene.toml"\n')
    found = subprocess.run(
        [sys.executable, "-m", "zcam", "config", "check", "rig/rig.toml"],
        cwd=tmp_path,
        capture_output=True,
        text=True,
    )
    assert found.returncode == 0, found.stderr
    (rig / "scene.toml").unlink()
    missing = subprocess.run(
        [sys.executable, "-m", "zcam", "config", "check", "rig/rig.toml"],
        cwd=tmp_path,
        capture_output=True,
        text=True,
    )
    assert missing.returncode == 2
    assert missing.stderr.strip() == (
        f"zcam: rig.toml: sim.scene.path: {rig.absolute() / 'scene.toml'}: no such file"
    )


def test_config_show_writes_the_resolved_paths(capsys, tmp_path, monkeypatch):
    (tmp_path / "rig.toml").write_text('[mask]\nkind = "file"\npitch_mm = 0.03\npath = "m.png"\n')
    monkeypatch.chdir("/")
    assert main(["config", "show", str(tmp_path / "rig.toml"), "--json"]) == 0
    shown = json.loads(capsys.readouterr().out)
    assert shown["mask"]["path"] == str(tmp_path.absolute() / "m.png")


# --- ports are serial devices -----------------------------------------------------------------


def test_a_spy_url_port_never_touches_the_file_it_names(capsys, tmp_path):
    precious = tmp_path / "notes.txt"
    precious.write_text("a week of measurements\n")
    text = BENCH.format(port=f"spy:///dev/null?file={precious}")
    for command in (("stage", "PROFILE", "status"), ("config", "check", "PROFILE")):
        line = refused(capsys, tmp_path, text, "stage.port: expected a serial device", *command)
        assert "port_url = true" in line
    assert precious.read_text() == "a week of measurements\n"


@pytest.mark.parametrize(
    ("port", "message"),
    [
        ("loop://", "got the URL 'loop://'"),
        ("socket://localhost:7777", "got the URL"),
        ("rfc2217://10.0.0.2:2217", "got the URL"),
        ("hwgrep://FTDI", "got the URL"),
        ("ttyUSB0", "absolute path (/dev/ttyUSB0?)"),
        ("Sim", "expected 'sim' (lower case)"),
        (" /dev/ttyUSB0", "expected no spaces around the port"),
        ("/dev/ttyUSB0\\n", "expected no spaces around the port"),
        ("", "expected a serial device"),
    ],
)
def test_a_port_is_sim_or_a_serial_device(capsys, tmp_path, port, message):
    line = refused(capsys, tmp_path, BENCH.format(port=port), "stage.port: ")
    assert message in line


@pytest.mark.parametrize(
    "port", ["/dev/ttyUSB0", "/dev/serial/by-id/usb-FTDI-if00", "COM3", "com12"]
)
def test_device_paths_and_com_ports_are_ports(capsys, tmp_path, port):
    code, lines = check(capsys, tmp_path, BENCH.format(port=port))
    assert code == 0, lines


def test_a_url_port_is_allowed_when_the_profile_says_so(capsys, tmp_path):
    text = BENCH.format(port="socket://localhost:7777").replace(
        "[camera]", "port_url = true\n[camera]"
    )
    code, lines = check(capsys, tmp_path, text)
    assert code == 0, lines
    assert load_profile(tmp_path / "rig.toml").stage.port == "socket://localhost:7777"


@pytest.mark.parametrize(
    ("keys", "message"),
    [
        (
            'source = "frame_%03d.png"\n',
            'camera.source: a key of the OpenCV camera (kind = "opencv")',
        ),
        (
            'source = 0\nbackend = "v4l2"\nexposure_unit = "seconds"\n',
            "camera: source, backend, exposure_unit: keys of the OpenCV camera",
        ),
    ],
)
def test_the_sim_camera_with_opencv_keys_left_in_says_whose_keys_they_are(
    capsys, tmp_path, keys, message
):
    line = refused(capsys, tmp_path, f'[camera]\nkind = "sim"\n{keys}', message)
    assert "spelling" not in line and 'set kind = "opencv"' in line
