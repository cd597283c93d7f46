"""λ chosen from the data (`lambda_rel = "auto"`) through the workflow: the noise a run knows,
the rule it picks, and what the summary, the figure and a sweep keep of it.

Runs are written through `rig.storage` (no devices). Independent references: the simulator's
sensor model (`sim.sensor.SensorModel`, which exposes the frames) for the noise, the empirical
variance of the frames and darks it produced, and the three rendered points for the volume.
(tests/test_fig5_solvers.py checks the chosen λ against the best on a fine grid.)
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from zcam.config.profile import validate_profile
from zcam.recon.evaluate import locate_points
from zcam.recon.masks import mask_from_settings
from zcam.recon.reconstruct import problem_from_plan
from zcam.rig.cli import main as zcam
from zcam.rig.plan import checked_plan
from zcam.rig.storage.runs import RunWriter, open_run
from zcam.rig.storage.volumes import open_volume
from zcam.rig.workflows.reconstruct import (
    frame_noise,
    load_frames,
    prepare,
    reconstruct,
    run_frames,
)
from zcam.rig.workflows.sweep import reconstruct_many
from zcam.sim.render import Renderer, SensorGeometry
from zcam.sim.scenes import Scene
from zcam.sim.sensor import SensorModel

SHAPE = (48, 64)
PITCH_MM = 0.05
POINTS_MM = np.array([[0.2, -0.1, 12.0], [-0.3, 0.2, 16.0], [0.1, 0.3, 20.0]])
N_DARK = 6


def profile_for(camera: str, n_positions: int = 12):
    return validate_profile(
        {
            "mask": {"kind": "mseq", "order": 5, "pitch_mm": 0.08},
            "sensor": {"pixel_pitch_mm": PITCH_MM, "shape": list(SHAPE), "bit_depth": 12},
            "plan": {
                "gap_near_mm": 5.0,
                "gap_far_mm": 10.0,
                "n_positions": n_positions,
                "n_dark": N_DARK,
            },
            "stage": {"kind": "grbl", "port": "sim", "soft_limits_mm": [4.0, 11.0]},
            "camera": {"kind": camera},
            "sim": {
                "scene": {"kind": "points", "positions_mm": POINTS_MM.tolist()},
                "noise": {"full_well_e": 4000.0, "read_noise_e": 6.0},
            },
            "recon": {
                "depth_near_mm": 10.0,
                "depth_far_mm": 25.0,
                "scene_margin": 0,
                "iterations": 30,
                "solver": "sparsa",
            },
        }
    )


def write_run(path, profile, *, flat: bool = False, seed: int = 0):
    """Frames of the three points (or a flat field) exposed by the simulator's sensor model."""
    rng = np.random.default_rng(seed)
    plan = checked_plan(profile)
    sensor = SensorModel(profile.sim.noise, profile.sensor.bit_depth)
    renderer = Renderer(mask_from_settings(profile.mask), SensorGeometry(SHAPE, PITCH_MM))
    exposure_s = profile.plan.exposure_s
    scale = None
    writer = RunWriter.create(path, profile, plan, SHAPE, sensor.dtype)
    for event in plan.events:
        if event.kind == "dark":
            irradiance = np.zeros(SHAPE)
        elif flat:
            irradiance = np.full(SHAPE, 0.3)
        else:
            irradiance = renderer.render(Scene(POINTS_MM, np.ones(3)), event.target_mm)
        if not flat and event.kind != "dark":
            scale = scale or 0.6 / float(irradiance.max())
            irradiance = irradiance * scale
        electrons_per_irradiance = profile.sim.noise.full_well_e / (
            exposure_s * profile.sim.noise.electrons_per_unit_s
        )
        frame = sensor.expose(irradiance * electrons_per_irradiance, exposure_s, 1.0, rng)
        writer.write_frame(event, frame, {"readback_mm": event.target_mm})
    writer.save_record(status="completed")
    writer.close()
    return path


@pytest.fixture(scope="module")
def flat_runs(tmp_path_factory):
    folder = tmp_path_factory.mktemp("flat")
    return {
        camera: open_run(write_run(folder / camera, profile_for(camera, 16), flat=True))
        for camera in ("sim", "opencv")
    }


def empirical_variance(run) -> tuple[float, float]:
    """(the frames' variance about their own mean, the darks'), over repeats, mean per pixel."""
    frames = run.completed().astype(np.float64)
    darks = run.completed("dark").astype(np.float64)
    return float(frames.var(axis=0, ddof=1).mean()), float(darks.var(axis=0, ddof=1).mean())


def test_the_camera_model_predicts_the_noise_of_its_frames(flat_runs):
    """Read, quantization and shot noise, and the mean dark's own, against the repeats."""
    run = flat_runs["sim"]
    frames = run_frames(run)
    variance, source = frame_noise(run, frames)
    frame_var, dark_var = empirical_variance(run)
    assert "camera model" in source
    assert float(variance.mean()) == pytest.approx(frame_var + dark_var / N_DARK, rel=0.05)


def test_dark_frames_give_the_read_noise_where_there_is_no_camera_model(flat_runs):
    run = flat_runs["opencv"]
    variance, source = frame_noise(run, run_frames(run))
    _, dark_var = empirical_variance(run)
    assert "dark frames" in source and "shot noise unknown" in source
    assert float(variance.mean()) == pytest.approx(dark_var * (1 + 1 / N_DARK), rel=0.05)


@pytest.fixture(scope="module")
def points_run(tmp_path_factory):
    folder = tmp_path_factory.mktemp("points")
    run = write_run(folder / "run", profile_for("opencv"))
    calibration = folder / "calibration.json"
    assert zcam(["-q", "calibrate", str(run), "--ideal", "--out", str(calibration)]) == 0
    return run, calibration


def found(volume_dir) -> bool:
    volume = open_volume(volume_dir)
    reports = locate_points(volume.model_volume, volume.scene_grid, POINTS_MM)
    return all(report.within(lateral_voxels=1, axial_voxels=2) for report in reports)


def test_auto_uses_the_discrepancy_principle_with_the_dark_frames_noise(points_run, tmp_path):
    run, calibration = points_run
    result = reconstruct(run, calibration, lambda_rel="auto", progress=False)
    choice = result.summary["lambda_choice"]
    assert choice["rule"] == "discrepancy" and "dark frames" in choice["noise_source"]
    assert result.summary["lambda_rel"] == choice["lambda_rel"] > 0
    _, dark_var = empirical_variance(open_run(run))
    setup = prepare(run, calibration)
    problem = problem_from_plan(load_frames(setup), setup.geometry, setup.mask, setup.plan)
    seen = int(np.count_nonzero(problem.footprint.valid_pixels))
    expected = dark_var * (1 + 1 / N_DARK) * seen
    assert choice["noise_energy"] == pytest.approx(expected, rel=0.05)
    curve = choice["curve"]
    assert len(curve["lambda_rel"]) == len(curve["residual_sq"]) >= 2
    assert choice["target_sq"] == pytest.approx(
        choice["tau"] ** 2 * max(choice["noise_energy"], choice["floor_sq"])
    )
    assert choice["path_iterations"] + result.summary["iterations"] <= 3 * 30
    result.write(tmp_path / "volume")
    assert (tmp_path / "volume" / "lambda.png").stat().st_size > 0
    assert found(tmp_path / "volume")


def test_auto_uses_gcv_where_the_noise_is_unknown_and_a_sweep_takes_it(
    points_run, tmp_path, capsys
):
    """A run with no darks and no camera model: GCV. The estimate counts the rule's
    iterations; a sweep names the setting `lambdaauto`."""
    run, calibration = points_run
    common = ["reconstruct", str(run), "--calibration", str(calibration), "--lambda-rel", "auto"]
    assert zcam(["-q", *common, "--dry-run", "--json"]) == 0
    estimate = json.loads(capsys.readouterr().out)["estimate"]
    assert estimate["iterations"] == 30 + 8 * (30 // 4)
    profile = profile_for("opencv").model_dump(mode="json")
    profile["plan"]["n_dark"] = 0
    unknown = write_run(tmp_path / "unknown", validate_profile(profile))
    with pytest.warns(UserWarning, match="has no dark frames"):
        outcome = reconstruct_many(
            [unknown],
            calibration,
            tmp_path / "sweep",
            settings=[{"lambda_rel": "auto"}, {"lambda_rel": 0.003}],
            use_dask=False,
            progress=False,
        )
    auto = outcome.results[0]
    assert auto.setting == "sparsa-lambdaauto-sensor"
    choice = auto.summary["lambda_choice"]
    assert choice["rule"] == "gcv" and "unknown" in choice["noise_source"]
    assert np.argmin(choice["curve"]["gcv"]) == choice["curve"]["lambda_rel"].index(
        choice["lambda_rel"]
    )
    assert found(auto.out)
