"""The paper's Fig. 5 experiment, end to end on the simulated renderer (issue: pipeline).

Five 0.2 mm balls evenly spaced from (−2, 2, 5) to (4, −4, 10) mm; a 13.13 × 8.75 mm sensor
(171 × 114 pixels of 0.0768 mm) from 5 to 10 mm behind the mask in 64 steps uniform in 1/gap;
measurement and volume 64 × 114 × 171; Gaussian noise at 71.95 dB dynamic range (σ = peak /
10^(71.95/20)). Masks: pinhole, stereo, mseq-2-4 at 0.1 mm, mseq-2-8 at 0.03 mm. The balls are
rendered as lattices of points 0.04 mm apart (the fixture's 0.02 mm lattice gives the same
frames to within the noise but costs 8× the rendering time).

Each stack is resampled and reconstructed once per solver (module-scoped), and the assertions
read those results. The table printed with `-s` gives every offset and axial FWHM.
"""

from __future__ import annotations

import numpy as np
import pytest

from zcam.config.sim import RenderSettings
from zcam.recon.evaluate import locate_points
from zcam.recon.grids import inverse_gaps_mm
from zcam.recon.masks import mask_from_name
from zcam.recon.reconstruct import ModelPath, StackGeometry, build_problem, solve_problem
from zcam.recon.registry import solver_spec
from zcam.sim.render import Renderer, SensorGeometry
from zcam.sim.scenes import spheres

# The paper-size experiment: four masks and two solvers at 64×114×171.
pytestmark = pytest.mark.slow

CENTRES_MM = np.linspace([-2.0, 2.0, 5.0], [4.0, -4.0, 10.0], 5)
GAPS_MM = inverse_gaps_mm(5.0, 10.0, 64)
PIXEL_PITCH_MM = 0.0768
SENSOR = SensorGeometry((114, 171), PIXEL_PITCH_MM)
DYNAMIC_RANGE_DB = 71.95
LAMBDA_REL = solver_spec("fista").default_lambda_rel  # the registry default (also Tikhonov's)
MASKS = {"pinhole": 0.1, "stereo": 0.1, "mseq-2-4": 0.1, "mseq-2-8": 0.03}
INTERIOR = [1, 2, 3]


def render_stack(mask_name: str, pitch_mm: float, seed: int) -> np.ndarray:
    renderer = Renderer(mask_from_name(mask_name, pitch_mm), SENSOR, RenderSettings())
    scene = spheres(CENTRES_MM, 0.2, lattice_mm=0.04)
    frames = np.stack([renderer.render(scene, gap) for gap in GAPS_MM])
    sigma = frames.max() / 10 ** (DYNAMIC_RANGE_DB / 20)
    return (frames + np.random.default_rng(seed).normal(0.0, sigma, frames.shape)).astype(
        np.float32
    )


def reports_for(reconstruction):
    return locate_points(reconstruction.volume, reconstruction.problem.scene, CENTRES_MM)


@pytest.fixture(scope="module")
def experiment():
    geometry = StackGeometry.ideal(GAPS_MM, PIXEL_PITCH_MM)
    results = {}
    for seed, (name, pitch) in enumerate(MASKS.items()):
        frames = render_stack(name, pitch, seed)
        problem = build_problem(
            frames, geometry, mask_from_name(name, pitch), depth_near_mm=5.0, depth_far_mm=10.0
        )
        results[name, "fista"] = reports_for(
            solve_problem(problem, solver="fista", lambda_rel=LAMBDA_REL, iterations=50)
        )
        results[name, "tikhonov"] = reports_for(
            solve_problem(problem, solver="tikhonov", lambda_rel=LAMBDA_REL, iterations=20)
        )
        if name == "mseq-2-8":
            for factor in (0.1, 3.0):
                recon = solve_problem(
                    problem, solver="fista", lambda_rel=LAMBDA_REL * factor, iterations=50
                )
                results[name, f"fista λ×{factor:g}"] = reports_for(recon)
            sensor = build_problem(
                frames,
                geometry,
                mask_from_name(name, pitch),
                depth_near_mm=5.0,
                depth_far_mm=10.0,
                model=ModelPath.SENSOR,
            )
            results[name, "fista sensor-exact"] = reports_for(
                solve_problem(sensor, solver="fista", lambda_rel=LAMBDA_REL, iterations=50)
            )
    print("\nmask      solver               point  Δz̃     Δỹ     Δx̃    FWHM_z̃")
    for (name, solver), reports in results.items():
        for k, report in enumerate(reports):
            dz, dy, dx = report.offset_voxels
            print(
                f"{name:9s} {solver:20s} {k:5d} {dz:+6.2f} {dy:+6.2f} {dx:+6.2f} {report.axial_fwhm_voxels:6d}"
            )
    return results


@pytest.mark.parametrize("solver", ["fista", "fista λ×0.1", "fista λ×3", "fista sensor-exact"])
def test_mseq_2_8_localizes_every_point(experiment, solver):
    for k, report in enumerate(experiment["mseq-2-8", solver]):
        assert report.within(lateral_voxels=1, axial_voxels=2), (solver, k, report)


def test_pinhole_is_measurably_worse_on_the_interior_points(experiment):
    pinhole = [experiment["pinhole", "fista"][k] for k in INTERIOR]
    mseq = [experiment["mseq-2-8", "fista"][k] for k in INTERIOR]
    median_axial = np.median([abs(r.offset_voxels[0]) if r.found else np.inf for r in pinhole])
    fwhm_ratio = np.mean([r.axial_fwhm_voxels for r in pinhole]) / np.mean(
        [r.axial_fwhm_voxels for r in mseq]
    )
    assert median_axial >= 4 or fwhm_ratio >= 3, (median_axial, fwhm_ratio)


def test_sensor_exact_path_is_no_worse_than_resampled(experiment):
    def axial_error(reports):
        return np.mean([abs(r.offset_voxels[0]) for r in reports])

    resampled, sensor = (
        experiment["mseq-2-8", "fista"],
        experiment["mseq-2-8", "fista sensor-exact"],
    )
    assert all(r.found for r in sensor)
    assert axial_error(sensor) <= axial_error(resampled) + 0.5


def test_tikhonov_also_localizes_with_mseq_2_8_but_not_with_the_pinhole(experiment):
    for k, report in enumerate(experiment["mseq-2-8", "tikhonov"]):
        assert report.within(lateral_voxels=1, axial_voxels=2), (k, report)
    interior = [experiment["pinhole", "tikhonov"][k] for k in INTERIOR]
    assert not any(report.within(lateral_voxels=1, axial_voxels=2) for report in interior)
