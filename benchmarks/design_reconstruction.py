"""What the Fig. 5 reconstruction sees of a mask, against what the design cost predicts (issue 29).

For each mask, on the Fig. 5 five-ball scene at 71.95 dB rendered by the simulator, FISTA
(50 iterations, the deflated step) over the λ grid of tests/test_paper_fig5.py: each ball's
axial FWHM, the mean, whether every ball is within 1 voxel laterally and 2 axially, and the
relative volume error against the truth (`design_mask.truth_volume`). Beside it, two
predictions:

- the default design cost (`zcam design-mask`'s Wiener cost on the band of the Hann-windowed
  kernel spectrum, at the noise of the scene), relative to mseq-2-8's;
- the iteration-limited cost: FISTA with the deflated step moves 1/(1.01·λ₉) along every
  direction but the top 8 eigenvectors of AᵀA, so after k iterations a frequency of gain |K| is
  recovered once k²·|K|²/(1.01·λ₉) ≳ 1, as a Tikhonov estimate with λ = 1.01·λ₉/k² would be.
  The cost is the Wiener cost at σ²/P = 1.01·λ₉/k² (k = 50) over the band of the kernel as
  each ball sees it: the window of the kernel grid its voxel meets the measurements through
  (64 × 114 × 171 of 127 × 227 × 341), unwindowed, with λ₉ in the window spectrum's units
  (λ₉/λ₁ of the operator, by Lanczos, times the window's |K(0)|²); the mean over the five
  balls' windows, per band point.

The masks: mseq-2-8, the default separable design (run here, about 5 minutes, or read from
--design CELLS.npy), random masks of open area 0.5, 0.4 and 0.3, and random masks of open
area 0.4 whose open density falls off as a Gaussian of 2 mm and 4 mm from the centre. With
--fista-design N, also a general (255² cells) design of the iteration-limited cost itself, N
L-BFGS-B iterations on cells in [0, 1] from the 2 mm Gaussian mask, open area ≥ 0.4 by a
penalty, then its most open 40 % of cells (binary) and the grey cells as they are: ρ₉ = λ₉/λ₁
is the operator's, by Lanczos at every evaluation (`ConvolutionOperator` of the kernel with
fall-off, as the reconstruction's), and its gradient ∂λ/∂k̄ = 2·(A v) ⋆ v per eigenpair
(v a unit eigenvector; the correlation over the kernel grid) reaches the cells through the
adjoint of `SpectrumModel.kernel_planes`; a central-difference check of the whole gradient is
printed first. About 8 s per evaluation on 2 loaded cores. Closing lines: the Spearman rank
correlation of each prediction with the measured error and FWHM at each mask's least-error λ.

Run: python benchmarks/design_reconstruction.py [--design CELLS.npy] [--fista-design N]
"""

from __future__ import annotations

import argparse
import os
import tempfile
from pathlib import Path

import numpy as np
import scipy.optimize
import scipy.signal
from design_mask import CENTRES_MM, LAMBDA_GRID, truth_volume
from scipy.optimize import brentq
from scipy.stats import spearmanr

from zcam.config.sim import RenderSettings
from zcam.recon.analysis import design_cost
from zcam.recon.evaluate import locate_points, true_indices
from zcam.recon.grids import Axis, KernelGrid, MeasurementGrid, SceneGrid, inverse_gaps_mm
from zcam.recon.masks import Mask, mask_from_name, random_cells
from zcam.recon.operator import ConvolutionOperator
from zcam.recon.reconstruct import Problem, StackGeometry, build_problem, solve_problem
from zcam.recon.solvers import DEFLATED_RANK, EIGEN_RTOL
from zcam.rig.workflows.design_mask import (
    design_mask,
    design_settings,
    evaluate_masks,
    grids,
    search_task,
)
from zcam.sim.render import Renderer, SensorGeometry
from zcam.sim.scenes import spheres

ITERATIONS = 50
CELLS, PITCH_MM = 255, 0.03
MASK_SEED = 7


def load() -> str:
    one, five, _ = os.getloadavg()
    return f"load {one:.2f} (1 min), {five:.2f} (5 min) on {os.cpu_count()} cores"


def enveloped_cells(open_area: float, envelope_mm: float | None) -> np.ndarray:
    """Random cells of `open_area` whose open probability is p0·exp(−r²/2s²) (s the envelope,
    clipped to 1; None: uniform), p0 solved for the open area."""
    centre = (np.arange(CELLS) - (CELLS - 1) / 2) * PITCH_MM
    if envelope_mm is None:
        return random_cells(CELLS, open_area, MASK_SEED)
    r2 = centre[:, None] ** 2 + centre[None, :] ** 2
    density = np.exp(-r2 / (2 * envelope_mm**2))
    peak = brentq(lambda p: np.clip(p * density, 0, 1).mean() - open_area, 1e-3, 1e3)
    draw = np.random.default_rng(MASK_SEED).uniform(size=(CELLS, CELLS))
    return (draw < np.clip(peak * density, 0, 1)).astype(np.float64)


def point_window(measurement: MeasurementGrid, scene: SceneGrid, index: np.ndarray) -> KernelGrid:
    """The kernel grid's window a scene voxel meets the measurements through: σ = d̃ − z̃,
    α = p̃ − x̃ over the measurement grid, for the voxel's (z̃, ỹ, x̃)."""
    pairs = zip(
        (measurement.d_tilde, measurement.p_tilde_y, measurement.p_tilde_x),
        (scene.z_tilde, scene.x_tilde_y, scene.x_tilde_x),
        index,
        strict=True,
    )
    axes = [Axis(m.start - (s.start + s.step * int(i)), m.step, m.count) for m, s, i in pairs]
    return KernelGrid(*axes)


def fig5_problem(mask: Mask, gaps_mm: np.ndarray, scene) -> Problem:
    renderer = Renderer(mask, SensorGeometry((114, 171), 0.0768), RenderSettings())
    frames = np.stack([renderer.render(scene, gap) for gap in gaps_mm])
    sigma = frames.max() / 10 ** (71.95 / 20)
    noisy = frames + np.random.default_rng(0).normal(0.0, sigma, frames.shape)
    return build_problem(
        noisy.astype(np.float32),
        StackGeometry.ideal(gaps_mm, 0.0768),
        mask,
        depth_near_mm=5.0,
        depth_far_mm=10.0,
        scene_margin=0,
    )


class IterationLimitedCost:
    """The iteration-limited cost of cells over the balls' windows (module docstring), with its
    gradient: through the window spectra at a given ρ₉, and through ρ₉ of the operator."""

    def __init__(self, windows: list[KernelGrid], grid: KernelGrid) -> None:
        half = (CELLS * PITCH_MM / 2,) * 2
        shape = (CELLS, CELLS)
        self.models = [
            design_cost.SpectrumModel(w, shape, PITCH_MM, nodes=2, window=False) for w in windows
        ]
        self.bands = [design_cost.Band.for_grid(w, half) for w in windows]
        self.kernel_model = design_cost.SpectrumModel(
            grid, shape, PITCH_MM, falloff=True, window=False
        )
        self.scene_shape = tuple(
            n - w + 1 for n, w in zip(grid.shape, windows[0].shape, strict=True)
        )

    def window_terms(self, cells: np.ndarray, ratio: float, gradient: bool):
        """(cost, ∂cost/∂cells at fixed ρ₉, ∂cost/∂ρ₉); the cost per band point, mean over
        windows; σ²/P = c·ρ₉·|K(0)|², c = 1.01/k²."""
        total, cells_gradient, ratio_gradient = 0.0, np.zeros(cells.shape), 0.0
        scale = 1.01 / ITERATIONS**2
        for model, band in zip(self.models, self.bands, strict=True):
            values = band.values(model.cells(cells)).astype(np.complex128)
            dc2 = abs(values[0]) ** 2  # the band's first point is f = 0
            noise = design_cost.Noise(scale * ratio * dc2, 1.0)
            total += design_cost.wiener_cost(values, band, noise) / band.count
            if gradient:
                weights = design_cost.wiener_weights(values, band, noise) / band.count
                power = np.abs(values) ** 2
                s = noise.sigma2
                by_noise = float(band.weights @ (power / s**2 / (power / s + 1) ** 2)) / band.count
                weights[0] += by_noise * scale * ratio * values[0]
                ratio_gradient += by_noise * scale * dc2
                cells_gradient += model.cells_gradient(weights.astype(np.complex64), band)
        count = len(self.models)
        return total / count, cells_gradient / count, ratio_gradient / count

    def eigen_ratio(self, cells: np.ndarray, gradient: bool):
        """ρ₉ = λ₉/λ₁ of AᵀA for the reconstruction's kernel of `cells`, and ∂ρ₉/∂cells."""
        kernel = self.kernel_model.kernel_planes(cells)
        operator = ConvolutionOperator(kernel, self.scene_shape)
        values, vectors = operator.top_eigenpairs(DEFLATED_RANK + 1, rtol=EIGEN_RTOL, persist=False)
        ratio = float(values[DEFLATED_RANK] / values[0])
        if not gradient:
            return ratio, None

        def by_kernel(vector: np.ndarray) -> np.ndarray:
            image = operator.forward(vector)
            return 2 * scipy.signal.fftconvolve(image, vector[::-1, ::-1, ::-1], mode="full")

        image = (by_kernel(vectors[DEFLATED_RANK]) - ratio * by_kernel(vectors[0])) / values[0]
        return ratio, self.kernel_planes_adjoint(image)

    def kernel_planes_adjoint(self, image: np.ndarray) -> np.ndarray:
        """The adjoint of `SpectrumModel.kernel_planes`: a kernel-grid image to the cells."""
        model, grid = self.kernel_model, self.kernel_model.grid
        q, ny, nx = model.n_nodes, grid.alpha_y.count, grid.alpha_x.count
        out = np.zeros(model.shape)
        for j in range(grid.sigma.count):
            rows = model.rows[j * q * ny : (j + 1) * q * ny]
            cols = model.cols[j * q * nx : (j + 1) * q * nx]
            plane = np.asarray(image[j], np.float64)
            for node in range(q):
                left = cols[node * nx : (node + 1) * nx].T @ plane.T
                out += rows[node * ny : (node + 1) * ny].T @ left.T
        return out

    def __call__(self, cells: np.ndarray, gradient: bool = True):
        """(cost, ρ₉, ∂cost/∂cells or None)."""
        ratio, ratio_by_cells = self.eigen_ratio(cells, gradient)
        cost, by_cells, by_ratio = self.window_terms(cells, ratio, gradient)
        return cost, ratio, (by_cells + by_ratio * ratio_by_cells if gradient else None)


def fista_design(cost: IterationLimitedCost, start: np.ndarray, iterations: int):
    """The iteration-limited design (module docstring): (binary cells, grey cells)."""
    least, penalty = 0.4, 50.0
    rng = np.random.default_rng(0)
    probe = np.clip(0.8 * start + 0.1, 0, 1)
    direction = rng.standard_normal(start.shape)
    step = 1e-2
    finite = (
        cost(probe + step * direction, False)[0] - cost(probe - step * direction, False)[0]
    ) / (2 * step)
    analytic = float(np.sum(cost(probe)[2] * direction))
    print(f"gradient check: central difference {finite:.6g}, analytic {analytic:.6g}")

    def objective(x: np.ndarray):
        value, ratio, gradient = cost(x.reshape(start.shape))
        short = max(0.0, least - x.mean())
        print(f"    cost {value:.4f}, ρ9 {ratio:.3e}, open area {x.mean():.3f}  [{load()}]")
        return value + penalty * short**2, gradient.ravel() - 2 * penalty * short / x.size

    result = scipy.optimize.minimize(
        objective,
        start.ravel(),
        jac=True,
        method="L-BFGS-B",
        bounds=[(0.0, 1.0)] * start.size,
        options={"maxiter": iterations},
    )
    grey = result.x.reshape(start.shape)
    order = np.argsort(-result.x, kind="stable")
    binary = np.zeros(start.size)
    binary[order[: round(max(least, result.x.mean()) * start.size)]] = 1.0
    return binary.reshape(start.shape), grey


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--design", type=Path, help="cells.npy of a design (default: run one)")
    parser.add_argument(
        "--fista-design", type=int, default=0, metavar="N", help="L-BFGS-B iterations (0: none)"
    )
    args = parser.parse_args()
    settings = design_settings(None)
    if args.design is None:
        with tempfile.TemporaryDirectory() as folder:
            design = design_mask(Path(folder) / "design").mask
    else:
        design = Mask(np.load(args.design), PITCH_MM, "design")
    masks = [mask_from_name("mseq-2-8"), Mask(design.cells, PITCH_MM, "design")]
    for open_area, envelope in ((0.5, None), (0.4, None), (0.3, None), (0.4, 2.0), (0.4, 4.0)):
        name = f"random-{open_area}" + ("" if envelope is None else f"-gauss-{envelope:g}mm")
        masks.append(Mask(enveloped_cells(open_area, envelope), PITCH_MM, name))
    measurement, scene_grid, grid = grids(settings.rig)
    centres = np.clip(
        np.rint(true_indices(CENTRES_MM, scene_grid)).astype(int), 0, np.array(scene_grid.shape) - 1
    )
    windows = [point_window(measurement, scene_grid, index) for index in centres]
    predict = IterationLimitedCost(windows, grid)
    if args.fista_design:
        start = next(m for m in masks if m.name == "random-0.4-gauss-2mm")
        binary, grey = fista_design(predict, start.cells, args.fista_design)
        masks += [Mask(binary, PITCH_MM, "fista-design"), Mask(grey, PITCH_MM, "fista-design-grey")]
    task, _ = search_task(settings)
    default_costs = evaluate_masks(masks, grid, task, settings)
    gaps = inverse_gaps_mm(5.0, 10.0, 64)
    scene = spheres(CENTRES_MM, 0.2, lattice_mm=0.04)
    rows = []
    for mask in masks:
        problem = fig5_problem(mask, gaps, scene)
        predicted, ratio, _ = predict(mask.cells, gradient=False)
        numbers = default_costs[mask.name]
        print(
            f"{mask.name:22s} open {mask.cells.mean():.3f}  λ9/λ1 {ratio:.2e}  default cost "
            f"{numbers['relative_to_mseq_2_8']:.4f} × mseq-2-8's, worst-case |K| "
            f"{numbers['worst_case_abs_k']:.3g}; iteration-limited cost {predicted:.4f}  [{load()}]"
        )
        truth = truth_volume(problem.scene, scene)
        results = []
        for lam in LAMBDA_GRID:
            volume = solve_problem(
                problem, solver="fista", lambda_rel=lam, iterations=ITERATIONS
            ).volume
            reports = locate_points(volume, problem.scene, CENTRES_MM)
            fwhm = [r.axial_fwhm_voxels for r in reports]
            error = float(np.linalg.norm(volume - truth) / np.linalg.norm(truth))
            within = all(r.within(lateral_voxels=1, axial_voxels=2) for r in reports)
            results.append((error, float(np.mean(fwhm))))
            print(
                f"    λ {lam:<7g} axial FWHM {fwhm} mean {np.mean(fwhm):.2f}, all within 1/2 "
                f"voxels {within}, relative volume error {error:.4f}"
            )
        best_error, best_fwhm = min(results)
        rows.append(
            (default_costs[mask.name]["relative_to_mseq_2_8"], predicted, best_error, best_fwhm)
        )
    table = np.array(rows)
    for column, name in ((0, "default cost"), (1, "iteration-limited cost")):
        error_rank = spearmanr(table[:, column], table[:, 2]).statistic
        fwhm_rank = spearmanr(table[:, column], table[:, 3]).statistic
        print(
            f"Spearman ρ of the {name} with the least error {error_rank:+.2f}, with the mean "
            f"axial FWHM at that λ {fwhm_rank:+.2f} ({len(masks)} masks)"
        )


if __name__ == "__main__":
    main()
