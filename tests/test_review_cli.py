"""Careless input at the bench: each command refuses it with one line naming the option or file,
exit 2, and leaves nothing half-written (a review of every `zcam` command)."""

from __future__ import annotations

import numpy as np
import pytest

from zcam.recon.grids import inverse_gaps_mm
from zcam.rig.cli import main
from zcam.rig.errors import AcquisitionStopped

GAPS_MM = inverse_gaps_mm(5.0, 10.0, 4)


def refused(capsys, argv: list[object], fragment: str) -> None:
    """`zcam ARGV` exits 2 with exactly one stderr line that contains `fragment`."""
    code = main([str(a) for a in argv])
    lines = capsys.readouterr().err.strip().splitlines()
    assert code == 2, lines
    assert len(lines) == 1 and fragment in lines[0], lines


@pytest.fixture(scope="module")
def run_and_calibration(tmp_path_factory):
    """A small imported run and its ideal calibration."""
    root = tmp_path_factory.mktemp("review")
    frames = np.random.default_rng(0).integers(0, 4096, (len(GAPS_MM), 12, 16)).astype(np.uint16)
    np.savez(root / "stack.npz", frames=frames, gaps_mm=GAPS_MM, pixel_pitch_mm=0.05)
    assert (
        main(["import", str(root / "stack.npz"), "--out", str(root / "run"), "--profile", "sim"])
        == 0
    )
    assert main(["calibrate", str(root / "run"), "--ideal", "--out", str(root / "cal.json")]) == 0
    return root / "run", root / "cal.json"


def test_calibration_that_is_a_png_or_not_an_object_names_the_file(
    tmp_path, capsys, run_and_calibration
):
    run, _ = run_and_calibration
    png = tmp_path / "psf.png"
    png.write_bytes(b"\x89PNG\r\n\x1a\n\xab\xff")
    listed = tmp_path / "list.json"
    listed.write_text("[1]\n")
    for calibration in (png, listed):
        argv = ["reconstruct", run, "--calibration", calibration, "--out", tmp_path / "vol"]
        refused(capsys, argv, str(calibration))
    assert not (tmp_path / "vol").exists()


def test_run_folder_given_as_calibration_is_named_a_folder(tmp_path, capsys, run_and_calibration):
    run, _ = run_and_calibration
    argv = ["reconstruct", run, "--calibration", run, "--out", tmp_path / "vol"]
    refused(capsys, argv, "got a folder")


def test_calibration_file_or_bad_record_given_as_run(tmp_path, capsys, run_and_calibration):
    _, calibration = run_and_calibration
    refused(capsys, ["inspect", calibration], "expected a run folder")
    fake = tmp_path / "fake"
    fake.mkdir()
    (fake / "run.json").write_text("[]\n")
    refused(capsys, ["inspect", fake], "run.json: expected a run record")


def test_calibrate_out_in_missing_folder_or_a_folder_is_refused_and_leaves_nothing(
    tmp_path, capsys, run_and_calibration
):
    run, _ = run_and_calibration
    refused(capsys, ["calibrate", run, "--ideal", "--out", tmp_path / "no" / "c.json"], "--out")
    target = tmp_path / "adir"
    target.mkdir()
    refused(capsys, ["calibrate", run, "--ideal", "--out", target], "got a folder")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["adir"]


def test_write_json_atomic_leaves_no_temporary_file_on_failure(tmp_path):
    from zcam.config.files import write_json_atomic

    (tmp_path / "adir").mkdir()
    with pytest.raises(IsADirectoryError):
        write_json_atomic(tmp_path / "adir", {"a": 1})
    assert sorted(p.name for p in tmp_path.iterdir()) == ["adir"]


def test_export_refuses_an_existing_file_and_a_missing_folder(
    tmp_path, capsys, run_and_calibration
):
    run, _ = run_and_calibration
    existing = tmp_path / "notes.png"
    existing.write_bytes(b"precious")
    refused(capsys, ["export", run, "--ome-tiff", existing], "already exists")
    assert existing.read_bytes() == b"precious"
    refused(capsys, ["export", run, "--ome-tiff", tmp_path / "no" / "s.ome.tif"], "does not exist")
    assert main(["export", str(run), "--ome-tiff", str(tmp_path / "s.ome.tif")]) == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["notes.png", "s.ome.tif"]


def test_config_copy_into_a_missing_folder_is_invalid_input(tmp_path, capsys):
    refused(capsys, ["config", "copy", "sim", tmp_path / "no" / "rig.toml"], "does not exist")


def test_simulated_camera_with_a_real_stage_port_is_refused_before_any_output(tmp_path, capsys):
    profile = tmp_path / "rig.toml"
    profile.write_text(
        '[stage]\nkind = "grbl"\nport = "/dev/ttyNOPE"\nsteps_per_mm = 800\n'
        'soft_limits_mm = [4.0, 11.0]\nhome_direction = "positive"\nhome_position_mm = 12.0\n'
        '[camera]\nkind = "sim"\n'
    )
    refused(capsys, ["acquire", profile, "--out", tmp_path / "run"], "camera.kind")
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize(("interrupted", "expected"), [(True, 130), (False, 1)])
def test_a_demo_step_interrupted_makes_the_demo_exit_130_not_1(
    tmp_path, capsys, mocker, interrupted, expected
):
    # The acquisition engine turns Ctrl-C into a stopped run; raised here without a real signal.
    stopped = AcquisitionStopped("run", "interrupted", 3, 16, "Ctrl-C", interrupted=interrupted)
    mocker.patch("zcam.rig.workflows.demo.acquire", side_effect=stopped)
    code = main(["-q", "demo", "--quick", "--out", str(tmp_path / "demo")])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == expected and err == ["zcam: run: interrupted after 3/16 frames (Ctrl-C)"]


def test_analyze_out_that_is_a_file_is_refused(tmp_path, capsys):
    existing = tmp_path / "notes.png"
    existing.write_bytes(b"precious")
    refused(capsys, ["analyze", "--mask", "pinhole", "--out", existing], "got a file")
    assert existing.read_bytes() == b"precious"


@pytest.mark.slow
def test_analyze_interrupted_leaves_no_half_written_folder(tmp_path, capsys, mocker):
    # Ctrl-C mid-analysis, raised where the first figure would be written (no real signal).
    mocker.patch("zcam.recon.analysis.figures.figure_4", side_effect=KeyboardInterrupt)
    code = main(["analyze", "--mask", "pinhole", "--out", str(tmp_path / "an")])
    assert code == 130 and capsys.readouterr().err.strip().splitlines()[-1] == "zcam: interrupted"
    assert not (tmp_path / "an").exists()


@pytest.mark.parametrize(
    ("option", "value"),
    [
        ("--source-depth-mm", "-100"),
        ("--wavelength-nm", "-500"),
        ("--lead-mm", "nan"),
        ("--drift-degree", "-1"),
    ],
)
def test_calibrate_names_the_option_of_a_non_physical_value(tmp_path, capsys, option, value):
    code = main(
        [
            "-q",
            "calibrate",
            str(tmp_path / "no-run"),
            "--out",
            str(tmp_path / "c.json"),
            option,
            value,
        ]
    )
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and err[0].startswith(f"zcam: {option}: expected"), err
    assert not (tmp_path / "c.json").exists()
