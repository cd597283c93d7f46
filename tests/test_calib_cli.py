"""`zcam calibrate` on run folders written through rig.storage (no devices: frames are rendered
by the simulator's renderer at known true gaps and drifts, then stored as a run would be), and
`zcam calibrate --acquire` through `rig.cli.main` on the bundled simulated rig (GRBL emulator on
a pty, virtual camera), checked against the rig's truth.json."""

from __future__ import annotations

import argparse
import json

import numpy as np
import pytest

from zcam.calib.record import Calibration, mask_sha256
from zcam.config.errors import InputError
from zcam.config.profile import validate_profile
from zcam.config.sim import RenderSettings
from zcam.recon.masks import mask_from_settings
from zcam.rig import cli
from zcam.rig.cli import calibrate as calibrate_cli
from zcam.rig.plan import checked_plan
from zcam.rig.storage.runs import RunWriter
from zcam.sim.render import Renderer, SensorGeometry
from zcam.sim.scenes import point_source
from zcam.sim.truth import Truth

DEPTH_MM = 100.0
D0_MM, GAIN = 0.2, 1.001  # truth: gap = D0 + g·stage, while the profile says gap = stage


def profile_for(n_positions: int, pixel_pitch_mm: float = 0.06, n_dark: int = 2):
    return validate_profile(
        {
            "mask": {"kind": "mseq", "order": 6, "pitch_mm": 0.12},
            "sensor": {"pixel_pitch_mm": pixel_pitch_mm, "shape": [160, 160], "bit_depth": 12},
            "plan": {
                "gap_near_mm": 5.0,
                "gap_far_mm": 9.0,
                "n_positions": n_positions,
                "n_dark": n_dark,
            },
            "stage": {"kind": "grbl", "port": "sim", "soft_limits_mm": [4.0, 11.0]},
            "sim": {"scene": {"kind": "points", "positions_mm": [[0.0, 0.0, DEPTH_MM]]}},
        }
    )


def true_drift(gap_mm: float) -> tuple[float, float]:
    return (3.0 * (gap_mm - 7.0), 1.5 - 0.5 * (gap_mm - 7.0) ** 2)


def write_run(path, profile, point_source_on: bool = True, seed: int = 0):
    """A completed run: darks, then frames of the on-axis source at the true gaps, 12-bit."""
    rng = np.random.default_rng(seed)
    plan = checked_plan(profile)
    renderer = Renderer(
        mask_from_settings(profile.mask),
        SensorGeometry(tuple(profile.sensor.shape), profile.sensor.pixel_pitch_mm),
        RenderSettings(),
    )
    writer = RunWriter.create(path, profile, plan, tuple(profile.sensor.shape), np.uint16)
    level = None
    for event in plan.events:
        gap = D0_MM + GAIN * event.target_mm
        if event.kind == "frame" and point_source_on:
            clean = renderer.render(point_source(DEPTH_MM), gap, true_drift(gap)).astype(float)
            level = level or float(np.percentile(clean, 99.9))
            signal = rng.poisson(np.clip(clean / level * 3000, 0, None))
        else:
            signal = np.zeros(profile.sensor.shape)
        adu = 60 + signal + rng.normal(0, 2, signal.shape)
        frame = np.clip(np.round(adu), 0, 4095).astype(np.uint16)
        writer.write_frame(event, frame, {"readback_mm": event.target_mm})
    writer.save_record(status="completed")
    writer.close()
    return path


def parse(argv):
    parser = argparse.ArgumentParser()
    calibrate_cli.register(parser.add_subparsers())
    return parser.parse_args(["calibrate", *argv])


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    return write_run(tmp_path_factory.mktemp("runs") / "point", profile_for(6))


@pytest.mark.slow
def test_calibrate_writes_the_record_and_the_report(run_dir, tmp_path, capsys):
    out, report = tmp_path / "calibration.json", tmp_path / "report"
    args = parse([str(run_dir), "--out", str(out), "--report", str(report), "--json"])
    assert args.func(args) == 0
    printed = json.loads(capsys.readouterr().out)
    cal = Calibration.read(out)
    true_gaps = D0_MM + GAIN * cal.stage_mm
    assert cal.usable.all() and printed["used"] == 6
    np.testing.assert_allclose(cal.gaps_mm, true_gaps, rtol=1e-3)
    assert printed["gap_at_stage_zero_mm"] == pytest.approx(D0_MM, abs=0.02)
    expected = np.array([true_drift(g) for g in true_gaps])
    np.testing.assert_allclose(cal.drift_px, expected, atol=0.05)
    np.testing.assert_allclose(cal.drift_px_at(true_gaps), expected, atol=0.1)
    assert cal.inputs["n_darks"] == 2 and cal.inputs["source_depth_mm"] == DEPTH_MM
    mask = mask_from_settings(profile_for(6).mask)
    assert (cal.inputs["mask"], cal.inputs["mask_pitch_mm"]) == ("mseq-2-6", 0.12)
    assert cal.inputs["mask_sha256"] == mask_sha256(mask)
    written = {p.name for p in report.iterdir()}
    assert {"scale.png", "drift.png", "summary.json"} <= written
    assert sum(name.startswith("residual_") for name in written) == 3


def test_ideal_calibration_takes_the_run_gaps(run_dir, tmp_path):
    out = tmp_path / "ideal.json"
    args = parse([str(run_dir), "--ideal", "--out", str(out)])
    assert args.func(args) == 0
    cal = Calibration.read(out)
    planned = np.array(sorted(1 / np.linspace(1 / 5.0, 1 / 9.0, 6)))
    run_gaps = np.array(sorted(e.gap_mm for e in checked_plan(profile_for(6)).frames))
    np.testing.assert_allclose(cal.gaps_mm, run_gaps, rtol=1e-12)  # on the stage's step grid
    np.testing.assert_allclose(run_gaps, planned, atol=0.5 / 800)
    assert cal.kind == "ideal" and np.all(cal.drift_px == 0)
    np.testing.assert_allclose(cal.drift_px_at(planned), 0.0)
    np.testing.assert_allclose(cal.gap_mm_at(cal.stage_mm), run_gaps, rtol=1e-9)


def test_clear_errors_for_bad_runs(run_dir, tmp_path):
    short = write_run(tmp_path / "short", profile_for(2, n_dark=0))
    with pytest.raises(InputError, match="at least 3 axial positions, got 2"):
        calibrate_cli._command(parse([str(short), "--out", str(tmp_path / "a.json")]))
    dark = write_run(tmp_path / "dark", profile_for(4, n_dark=0), point_source_on=False)
    with pytest.raises(InputError, match="not a point-source stack"):
        calibrate_cli._command(parse([str(dark), "--out", str(tmp_path / "b.json")]))
    other = write_run(tmp_path / "other", profile_for(4, pixel_pitch_mm=0.05, n_dark=0))
    argv = [str(run_dir), "--second", str(other), "--second-depth-mm", "150"]
    with pytest.raises(InputError, match="inconsistent pixel pitch") as error:
        calibrate_cli._command(parse([*argv, "--out", str(tmp_path / "c.json")]))
    assert "\n" not in str(error.value)


ACQUIRE_PROFILE = """
description = "calibration test rig: one on-axis point source at 100 mm"
[mask]
kind = "mseq"
order = 6
pitch_mm = 0.12
[sensor]
pixel_pitch_mm = 0.06
shape = [160, 160]
bit_depth = 12
[plan]
gap_near_mm = 5.0
gap_far_mm = 9.0
n_positions = 6
settle_s = 0.0
[stage]
kind = "grbl"
port = "sim"
soft_limits_mm = [4.0, 11.0]
[camera]
kind = "sim"
[sim]
seed = 1
time_scale = 0.02
[sim.truth]
gap_error_mm = 0.2
steps_error_rel = 0.001
drift_px = 3.0
"""
# An open mask cell collects ~14 000 e⁻ of the 20 000 e⁻ full well at the default exposure.
POINT_SCENE = (
    '[sim.scene]\nkind = "points"\npositions_mm = [[0.0, 0.0, 100.0]]\nweights = [300.0]\n'
)


def test_calibrate_acquires_on_the_simulated_rig_and_recovers_its_truth(tmp_path, capsys):
    profile = tmp_path / "point.toml"
    profile.write_text(ACQUIRE_PROFILE + POINT_SCENE, encoding="utf-8")
    out = tmp_path / "calibration.json"
    argv = ["-q", "calibrate", "--acquire", str(profile), "--out", str(out), "--json"]
    assert cli.main(argv) == 0
    printed = json.loads(capsys.readouterr().out)
    truth = Truth.from_json(tmp_path / "calibration_run" / "truth.json")
    cal = Calibration.read(out)
    # The stage reads s (commanded steps); the true gap is D0 + g·s on the emulated mechanics.
    true_gaps = truth.gap_at_stage_zero_mm + truth.gain * cal.stage_mm
    assert printed["used"] == 6 and cal.usable.all()
    assert abs(truth.gap_at_stage_zero_mm - truth.nominal_gap_at_stage_zero_mm) > 0.05
    np.testing.assert_allclose(cal.gaps_mm, true_gaps, rtol=1e-3)
    assert cal.scale_model.gap_at_stage_zero_mm == pytest.approx(
        truth.gap_at_stage_zero_mm, abs=0.01
    )
    assert cal.scale_model.gap_per_stage_mm == pytest.approx(truth.gain, rel=1e-3)
    expected = np.array([truth.drift_px(g) for g in true_gaps])
    assert np.max(np.abs(expected)) > 2
    np.testing.assert_allclose(cal.drift_px, expected, atol=0.02)
    assert cal.inputs["source_depth_mm"] == 100.0 and cal.inputs["n_darks"] == 0


def test_acquire_refuses_a_profile_without_a_point_source_before_moving(tmp_path, capsys):
    profile = tmp_path / "balls.toml"
    balls = '[sim.scene]\nkind = "spheres"\ncentres_mm = [[0.0, 0.0, 100.0]]\n'
    profile.write_text(ACQUIRE_PROFILE + balls, encoding="utf-8")
    out = tmp_path / "calibration.json"
    assert cli.main(["-q", "calibrate", "--acquire", str(profile), "--out", str(out)]) == 2
    assert "[sim.scene]: expected one point source on the axis" in capsys.readouterr().err
    assert not (tmp_path / "calibration_run").exists() and not out.exists()
    point = tmp_path / "point.toml"
    point.write_text(ACQUIRE_PROFILE + POINT_SCENE, encoding="utf-8")
    (tmp_path / "taken").mkdir()
    argv = ["calibrate", str(tmp_path / "taken"), "--acquire", str(point), "--out", str(out)]
    assert cli.main(argv) == 2
    assert "taken: already exists" in capsys.readouterr().err


def test_report_figures_explain_the_fit_with_uncertainties_and_gap_axes(
    run_dir, tmp_path, keep_figure
):
    """The figures as a reader sees them: D0 and g explained with value ± σ, the gap on the x
    axis, labelled residual axes, and the worst frames' frame and model beside their residual
    (checked against a template rendered here at the calibrated scale and drift)."""
    import matplotlib.pyplot as plt

    from zcam.calib import report
    from zcam.calib.record import residual_images
    from zcam.calib.template import Template
    from zcam.rig.storage.runs import open_run
    from zcam.rig.workflows.calibrate import calibrate, run_mask, stack_from_run

    cal = calibrate(run_dir)
    model = cal.scale_model
    assert model.gap_at_stage_zero_sigma_mm > 0 and model.gap_per_stage_sigma > 0
    # The truth lies within a few standard uncertainties of the fit.
    assert abs(model.gap_at_stage_zero_mm - D0_MM) < 5 * model.gap_at_stage_zero_sigma_mm + 1e-3
    title = report.scale_title(model)
    assert "D0 (gap at stage reading 0)" in title and "g (gap per mm of stage)" in title
    assert f"{model.gap_at_stage_zero_mm:.4f} ± {model.gap_at_stage_zero_sigma_mm:.4f} mm" in title
    for fig in (report.scale_figure(cal), report.drift_figure(cal)):
        axes = fig.axes
        assert axes[-1].get_xlabel().startswith("gap D")
        assert "residual" in axes[-1].get_ylabel() and "(p" in axes[-1].get_ylabel()
        stage_axes = [child.get_xlabel() for ax in axes for child in ax.child_axes]
        assert stage_axes == ["stage reading s (mm)"]
        plt.close(fig)
    run = open_run(run_dir)
    images = residual_images(stack_from_run(run, DEPTH_MM), run_mask(run), cal, 2)
    usable = np.flatnonzero(cal.usable)
    assert sorted(images) == sorted(usable[np.argsort(cal.residual[usable])[-2:]].tolist())
    for k, image in images.items():
        expected = Template.from_mask(run_mask(run), (160, 160), 0.06).render(
            float(cal.scale[k]), tuple(cal.drift_px[k])
        )
        np.testing.assert_allclose(image.model, expected, atol=1e-6)
        np.testing.assert_allclose(image.residual, image.frame - image.model, atol=1e-6)
        # The frame, gain and offset removed, matches the model up to the photon noise.
        assert np.corrcoef(image.frame.ravel(), image.model.ravel())[0, 1] > 0.9
        fig = report.residual_figure(image, k, cal)
        titles = [ax.get_title() for ax in fig.axes]
        assert titles[:3] == [
            "frame (gain, offset removed)",
            "model: mask at fitted scale and drift",
            "frame − model",
        ]
        assert [ax.get_xlabel() for ax in fig.axes[:3]] == ["column (px)"] * 3
        plt.close(fig)
    written = report.write_report(cal, tmp_path / "report", images)
    for name in ("scale.png", "drift.png", *(f"residual_{k}.png" for k in images)):
        keep_figure(tmp_path / "report" / name, f"calibration-{name}")  # drawn, not blank
    summary = json.loads((tmp_path / "report" / "summary.json").read_text())
    assert summary["models"]["scale"]["gap_per_stage_sigma"] == model.gap_per_stage_sigma
    assert {p.name for p in written} >= {f"residual_{k}.png" for k in images}


@pytest.mark.slow
def test_calibration_run_paths_are_relative_so_psf_kernel_works_from_anywhere(
    run_dir, tmp_path, monkeypatch, capsys
):
    """Calibrate in one working folder with relative paths, move nowhere, and reconstruct with
    `--kernel psf` from another folder: the file names its run relative to its own folder."""
    import os
    import shutil

    bench = tmp_path / "bench"
    (bench / "cal").mkdir(parents=True)
    shutil.copytree(run_dir, bench / "point")
    monkeypatch.chdir(bench)
    assert cli.main(["-q", "calibrate", "point", "--out", "cal/calibration.json"]) == 0
    stored = json.loads((bench / "cal" / "calibration.json").read_text())["inputs"]["run"]
    assert stored == os.path.join("..", "point")
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)
    assert Calibration.read(bench / "cal" / "calibration.json").inputs["run"] == str(
        bench / "point"
    )

    def psf_reconstruct(calibration, out):
        argv = ["-q", "reconstruct", str(bench / "point"), "--calibration", str(calibration)]
        argv += ["--out", out, "--kernel", "psf", "--depth-range-mm", "60", "150", "--iters", "3"]
        return cli.main(argv)

    assert psf_reconstruct(bench / "cal" / "calibration.json", "vol") == 0, capsys.readouterr()
    assert (elsewhere / "vol" / "volume.zarr").is_dir()
    # An absolute path, and an old file whose relative path was from the working folder, work.
    data = json.loads((bench / "cal" / "calibration.json").read_text())
    for name, run in (("abs.json", str(bench / "point")), ("old.json", "point")):
        inputs = {**data["inputs"], "run": run}
        (bench / "cal" / name).write_text(json.dumps({**data, "inputs": inputs}))
    assert Calibration.read(bench / "cal" / "abs.json").inputs["run"] == str(bench / "point")
    monkeypatch.chdir(bench)
    assert Calibration.read(bench / "cal" / "old.json").inputs["run"] == "point"
    for name in ("abs.json", "old.json"):
        assert psf_reconstruct(bench / "cal" / name, f"vol-{name}") == 0, capsys.readouterr()


def test_report_folder_is_checked_before_the_work(run_dir, tmp_path, capsys, monkeypatch):
    """A missing parent or an existing folder is refused (exit 2, one line) before any fitting
    and nothing is written; --overwrite replaces an existing report whole."""
    from zcam.rig.workflows import calibrate as workflow

    def no_fit(*args, **kwargs):
        raise AssertionError("the calibration ran before the report folder was checked")

    existing = tmp_path / "report"
    existing.mkdir()
    (existing / "stale.png").write_bytes(b"old")
    (tmp_path / "a-file").write_text("notes\n")
    with monkeypatch.context() as patch:
        patch.setattr(workflow, "calibrate", no_fit)
        for report, fragment in (
            (tmp_path / "missing" / "report", f"the folder {tmp_path / 'missing'} does not exist"),
            (tmp_path / "a-file", "expected a folder, got a file"),
            (existing, "already exists; choose another folder or add --overwrite"),
        ):
            out = tmp_path / "cal.json"
            code = cli.main(["calibrate", str(run_dir), "--out", str(out), "--report", str(report)])
            lines = capsys.readouterr().err.strip().splitlines()
            assert code == 2 and len(lines) == 1 and fragment in lines[0], lines
            assert lines[0].startswith(f"zcam: --report {report}: "), lines
            assert not out.exists()
    assert not (tmp_path / "missing").exists()
    assert (tmp_path / "a-file").read_text() == "notes\n"
    argv = ["-q", "calibrate", str(run_dir), "--out", str(tmp_path / "cal.json")]
    assert cli.main([*argv, "--report", str(existing), "--overwrite"]) == 0
    written = {p.name for p in existing.iterdir()}
    assert "stale.png" not in written and {"scale.png", "drift.png", "summary.json"} <= written
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []
    assert (tmp_path / "a-file").is_file()
