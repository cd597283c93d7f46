"""Time mask design at the paper's Fig. 5 geometry (target: the separable design ≤ 10 min).

Prints, with the machine's load:
- one kernel spectrum of mseq-2-8 (recon.kernel.cell_averages and analysis.kernel_spectrum,
  64×114×171, kernel 127×227×341) as the unit, and the design's cost evaluations per second
  (band values and cost, and with the gradient) in separable mode, timed in the same run;
- general 2D mode's evaluation and gradient at 63², 127² and 255² cells (how it scales);
- the whole default separable design (`zcam.design_mask`, seed 0): wall time, the cost against
  mseq-2-8's and every library mask's, worst-case |K|;
- with --reconstruct, the Fig. 5 five-ball scene at 71.95 dB rendered by the simulator with the
  design and with mseq-2-8, FISTA (50 iterations) over the λ grid of tests/test_paper_fig5.py:
  each ball's axial FWHM and offset, and the relative volume error against the truth.

Run: python benchmarks/design_mask.py [--reconstruct] [--iterations N] [--moves N]
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

import numpy as np
from timing import best_time_s

from zcam.recon import kernel, mask_design
from zcam.recon.analysis import design_cost, kernel_spectrum
from zcam.recon.masks import Mask, mask_from_name
from zcam.rig.workflows.design_mask import design_mask, design_settings, grids, search_task

CENTRES_MM = np.linspace([-2.0, 2.0, 5.0], [4.0, -4.0, 10.0], 5)
LAMBDA_GRID = (0.0003, 0.003, 0.009)
"""λ_rel × {0.1, 1, 3} of the default 0.003: the grid tests/test_paper_fig5.py runs."""


def load() -> str:
    one, five, _ = os.getloadavg()
    return f"load {one:.2f} (1 min), {five:.2f} (5 min) on {os.cpu_count()} cores"


def evaluation_rates() -> None:
    settings = design_settings(None)
    _, _, grid = grids(settings.rig)
    mseq = mask_from_name("mseq-2-8")
    unit = best_time_s(
        lambda: kernel_spectrum(kernel.cell_averages(mseq, grid, falloff=False), grid), 2
    )
    task, _ = search_task(settings)
    design = task.design
    x = design.binarize(design.initial(np.random.default_rng(0), "random"))

    def value() -> None:
        design._cache = None
        task.cost(design.band_values(x))

    def with_gradient() -> None:
        design._cache = None
        design.gradient(x, task.cost(design.band_values(x))[1])

    evaluation = best_time_s(value, 3)
    gradient = best_time_s(with_gradient, 3)
    print(f"kernel spectrum of mseq-2-8 (kernel {grid.shape}): {unit:.3f} s  [{load()}]")
    print(
        f"separable cost evaluation: {evaluation:.3f} s ({1 / evaluation:.2f}/s, "
        f"{unit / evaluation:.2f} in the time of one kernel spectrum); with its gradient "
        f"{gradient:.3f} s ({unit / gradient:.2f} in that time)"
    )
    for side in (63, 127, 255):
        model = design_cost.SpectrumModel(
            grid, (side, side), 0.03 * 255 / side, nodes=mask_design.SEARCH_NODES
        )
        general = mask_design.GeneralDesign(model, task.cost.band)
        cells = design.binarize(np.random.default_rng(1).standard_normal(side * side)) > 0
        y = cells.astype(np.float64)
        seconds = best_time_s(lambda y=y, g=general: task.cost(g.band_values(y)), 1)
        both = best_time_s(lambda y=y, g=general: g.gradient(y, task.cost(g.band_values(y))[1]), 1)
        print(
            f"general {side}² cells: evaluation {seconds:.2f} s, with its gradient {both:.2f} s "
            f"({unit / both:.2f} in the time of one kernel spectrum)  [{load()}]"
        )


def whole_design(folder: Path, iterations: int | None, moves: int | None) -> Mask:
    start = time.perf_counter()
    result = design_mask(folder / "design", iterations=iterations, moves=moves)
    seconds = time.perf_counter() - start
    report = result.report
    search = report["search"]
    print(
        f"whole separable design: {seconds:.1f} s (target ≤ 600 s): {search['starts']} starts, "
        f"{search['iterations']} gradient iterations, {search['moves']} moves, "
        f"{search['evaluations']} evaluations "
        f"({search['evaluations_per_s']:.2f}/s)  [{load()}]"
    )
    print(f"design: {report['design']['summary']}")
    for name, entry in report["comparison"].items():
        print(
            f"  {name:16s} cost {entry['relative_to_mseq_2_8']:9.4f} × mseq-2-8's, "
            f"worst-case |K| {entry['worst_case_abs_k']:.4g}"
        )
    return result.mask


def reconstruct(masks: dict[str, Mask]) -> None:
    from zcam.config.sim import RenderSettings
    from zcam.recon.evaluate import locate_points
    from zcam.recon.grids import inverse_gaps_mm
    from zcam.recon.reconstruct import StackGeometry, build_problem, solve_problem
    from zcam.sim.render import Renderer, SensorGeometry
    from zcam.sim.scenes import spheres

    gaps = inverse_gaps_mm(5.0, 10.0, 64)
    scene = spheres(CENTRES_MM, 0.2, lattice_mm=0.04)
    for name, mask in masks.items():
        renderer = Renderer(mask, SensorGeometry((114, 171), 0.0768), RenderSettings())
        frames = np.stack([renderer.render(scene, gap) for gap in gaps])
        sigma = frames.max() / 10 ** (71.95 / 20)
        noisy = frames + np.random.default_rng(0).normal(0.0, sigma, frames.shape)
        problem = build_problem(
            noisy.astype(np.float32),
            StackGeometry.ideal(gaps, 0.0768),
            mask,
            depth_near_mm=5.0,
            depth_far_mm=10.0,
            scene_margin=0,
        )
        truth = truth_volume(problem.scene, scene)
        for lam in LAMBDA_GRID:
            volume = solve_problem(problem, solver="fista", lambda_rel=lam, iterations=50).volume
            reports = locate_points(volume, problem.scene, CENTRES_MM)
            fwhm = [r.axial_fwhm_voxels for r in reports]
            error = np.linalg.norm(volume - truth) / np.linalg.norm(truth)
            within = all(r.within(lateral_voxels=1, axial_voxels=2) for r in reports)
            print(
                f"{name:9s} λ {lam:<7g} axial FWHM {fwhm} mean {np.mean(fwhm):.2f}, all within "
                f"1/2 voxels {within}, relative volume error {error:.4f}"
            )


def truth_volume(grid, scene) -> np.ndarray:
    """t″ of the scene's points on the scene grid: weight·z̃² in the nearest voxel (DESIGN §3),
    points beyond the grid in its edge voxels."""
    points = scene.positions_mm
    z_tilde = 1 / points[:, 2]
    index = [
        (z_tilde - grid.z_tilde.start) / grid.z_tilde.step,
        (points[:, 1] * z_tilde - grid.x_tilde_y.start) / grid.x_tilde_y.step,
        (points[:, 0] * z_tilde - grid.x_tilde_x.start) / grid.x_tilde_x.step,
    ]
    index = [
        np.clip(np.rint(i).astype(int), 0, n - 1) for i, n in zip(index, grid.shape, strict=True)
    ]
    volume = np.zeros(grid.shape)
    np.add.at(volume, tuple(index), scene.weights * z_tilde**2)
    return volume


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--reconstruct", action="store_true")
    parser.add_argument("--iterations", type=int)
    parser.add_argument("--moves", type=int)
    args = parser.parse_args()
    evaluation_rates()
    with tempfile.TemporaryDirectory() as folder:
        mask = whole_design(Path(folder), args.iterations, args.moves)
    if args.reconstruct:
        reconstruct({"design": mask, "mseq-2-8": mask_from_name("mseq-2-8")})


if __name__ == "__main__":
    main()
