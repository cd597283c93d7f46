"""ADMM and the choice of λ on the paper's Fig. 5 stack (issue 28), from the independent fixture.

The stack is ../shared/fixtures/fig5/mseq-2-8.npz (the five 0.2 mm balls rendered outside zcam,
64 frames of 114 × 171 pixels), its noise drawn with a seeded RNG at the dynamic range named,
binned and thinned to keep the suite quick: every 4th frame and 4 × 4 bins for ADMM (17 × 28 × 42
voxels), every 2nd frame and 2 × 2 bins for λ (33 × 57 × 85); the default solver's balls at the
paper's size. benchmarks/time_to_solution.py measures the paper's size.

References: the minimum FISTA (L1: SpaRSA, the default, as well) reaches on the same problem;
the simulator's truth (each ball a lattice of points 0.02 mm apart, voxelized, and scaled to
the noiseless data by least squares, the fixture holding no radiometric weight); every ball
within 1 voxel laterally and 2 axially (`recon.evaluate.locate_points`).
"""

from __future__ import annotations

import numpy as np
import pytest

from zcam.recon.evaluate import locate_points
from zcam.recon.masks import Mask
from zcam.recon.reconstruct import StackGeometry, build_problem
from zcam.recon.registry import solver_spec
from zcam.recon.regularization_choice import choose_lambda, noise_energy
from zcam.recon.resample import SensorWindow
from zcam.recon.scene import ball_points, voxelize_points
from zcam.recon.solvers import fista, total_variation
from zcam.recon.sparsa import sparsa

pytestmark = pytest.mark.slow

FIXTURE_DB = 71.95


def stack(fixture, *, every: int, binning: int, dynamic_range_db: float | None, seed: int = 0):
    """(problem, truth, σ) for the fixture's frames thinned, noised and binned."""
    clean = fixture["frames"][::every].astype(np.float64)
    sigma = 0.0
    if dynamic_range_db is not None:
        sigma = float(fixture["frames"].max()) / 10 ** (dynamic_range_db / 20)
    noisy = clean + np.random.default_rng(seed).normal(0.0, sigma, clean.shape)
    window = SensorWindow(binning, None)
    mask = Mask(fixture["mask_cells"].astype(float), float(fixture["mask_pitch_mm"]), "mseq-2-8")
    geometry = StackGeometry.ideal(
        fixture["gaps_mm"][::every], float(fixture["pixel_pitch_mm"]) * binning
    )
    frames = window.apply(noisy.astype(np.float32))
    problem = build_problem(frames, geometry, mask, depth_near_mm=5.0, depth_far_mm=10.0)
    balls = [
        ball_points(centre, float(fixture["sphere_diameter_mm"]), 0.02)
        for centre in fixture["sphere_centres_mm"]
    ]
    points = np.concatenate([p for p, _ in balls])
    weights = np.concatenate([w for _, w in balls])
    shape = voxelize_points(points, weights, problem.scene)
    image = problem.operator.forward(shape)
    clean_data = problem.data_of(window.apply(clean.astype(np.float32)), geometry)
    scale = float(np.vdot(image, clean_data) / np.vdot(image, image))
    return problem, scale * shape, sigma, window, geometry


def all_found(volume, problem, centres) -> bool:
    reports = locate_points(volume, problem.scene, centres)
    return all(report.within(lateral_voxels=1, axial_voxels=2) for report in reports)


@pytest.fixture(scope="module")
def coarse(load_fixture):
    fixture = load_fixture("mseq-2-8")
    problem, *_ = stack(fixture, every=4, binning=4, dynamic_range_db=FIXTURE_DB)
    return problem, fixture["sphere_centres_mm"]


@pytest.fixture(scope="module")
def admm_runs(coarse):
    """Each penalty: ADMM's and FISTA's runs, long enough for both to settle."""
    problem, _ = coarse
    runs = {}
    for penalty, reference, lam, iterations in (
        ("l1", fista, 3e-3, 1000),
        ("tv", total_variation, 3e-4, 4000),
    ):
        options = dict(lambda_rel=lam, tol=0, progress=False)
        name = "admm" if penalty == "l1" else "admm-tv"
        admm = solver_spec(name).solve(
            problem.operator, problem.data, max_iterations=3000, **options
        )
        best = reference(problem.operator, problem.data, max_iterations=iterations, **options)
        runs[penalty] = admm, best
    return runs


@pytest.mark.parametrize("penalty", ["l1", "tv"])
def test_admm_reaches_fistas_minimum(admm_runs, penalty):
    admm, best = admm_runs[penalty]
    reference = min(best.history["objective"])
    final = admm.history["objective"][-1]
    assert abs(final - reference) <= 1e-3 * reference, (final, reference)
    assert admm.volume.min() >= 0.0 and admm.volume.max() > 0.0
    assert admm.history["objective"][-1] < 0.1 * admm.history["objective"][0]


@pytest.mark.parametrize("penalty", ["l1", "tv"])
def test_admm_localizes_every_ball(coarse, admm_runs, penalty):
    problem, centres = coarse
    admm, best = admm_runs[penalty]
    assert all_found(best.volume, problem, centres)
    assert all_found(admm.volume, problem, centres)


def test_the_default_solver_localizes_every_ball_at_the_papers_size(load_fixture):
    """SpaRSA, 50 iterations at the default λ, on the whole stack (as tests/test_paper_fig5.py
    runs FISTA)."""
    fixture = load_fixture("mseq-2-8")
    problem, *_ = stack(fixture, every=1, binning=1, dynamic_range_db=FIXTURE_DB)
    spec = solver_spec("sparsa")
    result = spec.solve(
        problem.operator,
        problem.data,
        lambda_rel=spec.default_lambda_rel,
        max_iterations=50,
        tol=0,
        progress=False,
    )
    assert all_found(result.volume, problem, fixture["sphere_centres_mm"])


@pytest.fixture(scope="module")
def fine(load_fixture):
    return load_fixture("mseq-2-8")


ITERATIONS = 60
GRID = 0.015 * 2.0 ** (-np.arange(9) / 2)
"""λ_rel from 0.015 to 9.4e-4 in steps of √2; the best at both noise levels lies near 0.006."""


@pytest.mark.parametrize("dynamic_range_db", [72.0, 60.0])
def test_auto_lambda_is_within_20_percent_of_the_best_on_a_fine_grid(fine, dynamic_range_db):
    """The discrepancy principle with the noise the run knows (σ pushed through the resampling)
    against a grid of λ ratios of √2 (each solve started from the previous λ's)."""
    problem, truth, sigma, window, geometry = stack(
        fine, every=2, binning=2, dynamic_range_db=dynamic_range_db
    )
    op, data = problem.operator, problem.data

    def error(volume):
        return float(np.linalg.norm(volume - truth) / np.linalg.norm(truth))

    errors, start = [], None
    for lam in GRID:
        result = sparsa(
            op,
            data,
            lambda_rel=float(lam),
            max_iterations=ITERATIONS,
            tol=0,
            initial=start,
            progress=False,
        )
        start = result.volume
        errors.append(error(result.volume))
    frames_shape = (len(fine["frames"][::2]), *fine["frames"].shape[1:])
    variance = np.full(frames_shape, sigma**2, dtype=np.float32)
    energy = noise_energy(variance, lambda noise: problem.data_of(window.apply(noise), geometry))
    choice, chosen = choose_lambda(
        solver_spec("sparsa"), op, data, iterations=ITERATIONS, noise=energy
    )
    assert choice.rule == "discrepancy"
    assert error(chosen.volume) <= 1.2 * min(errors), (choice.lambda_rel, errors)
    assert all_found(chosen.volume, problem, fine["sphere_centres_mm"])
    assert choice.path_iterations + chosen.iterations <= 3 * ITERATIONS
