"""Non-negative L1 by SpaRSA in the deflated metric: zcam's default solver.

The problem and the λ convention are `recon.solvers`': ½‖A t − i‖² + λ_abs‖t‖₁ over t ≥ 0, with
λ_abs = lambda_rel·‖Aᵀ i‖∞. SpaRSA (Wright, Nowak & Figueiredo 2009) takes proximal gradient
steps without momentum, x⁺ = prox_H(x − H⁻¹∇f(x)), in the metric of FISTA's deflated step,
H = a·I + V diag(b) Vᵀ (`recon.solvers.DeflatedMetric`: V the top k = 8 eigenvectors of AᵀA,
b_i = max(1.01·λ_i − a, 0)), with two differences that make it fast on a sparse minimum:

- the scale a is not the majorizing 1.01·λ_{k+1} but the curvature of f along the last step
  s = x_k − x_{k−1} off V, a = (‖A s‖² − Σ λ_i (v_iᵀs)²)/(‖s‖² − Σ (v_iᵀs)²) (Barzilai and
  Borwein's first rule in the deflated metric, `DeflatedMetric.curvature`), clipped to
  [1e-12, 1]·1.01·λ₁;
- a step is accepted when F(x⁺) ≤ max(F_{k−M+1}, …, F_k) − (σ/2)·a·‖x⁺ − x‖² (the
  non-monotone test, memory M = 20, σ = 1e-4); otherwise a doubles and the step is tried again.
  M = 20 against the usual 10: on the Fig. 5 stack at λ_rel 0.0015, 0.003 and 0.006 (two to
  four Lanczos bases each, whose last-digit differences move the Barzilai–Borwein path by
  ±10 %), the forwards and adjoints to within 1e-3 of each minimum were 9 % fewer in all (fewer
  rejected trials; at 0.006 alone 2 % more); M = 40 took 3 % fewer than 20 at 0.003.

Why it works here: the minimum of the Fig. 5 stack is sparse (0.15 % of the voxels) and its
iterates change on the support, where the curvature is tiny: ‖A s‖²/‖s‖² along the error of
100 deflated FISTA iterations is 3.9e-8·λ₁, against the metric's λ₉ = 5.7e-4·λ₁ (and single
voxels, 2.3e-6·λ₁), so the majorizing step is thousands of times too short along the directions
that matter and the Barzilai–Borwein step follows them. benchmarks/time_to_solution.py measures
it against FISTA's steps and ADMM. Without deflation (k = 0, or a problem too small for k + 1
eigenvalues) the scalar step is used; the mean of the kernel (λ₁) then dominates every step.

Each iteration costs one adjoint (the gradient) and, per trial, one forward and the deflated
prox; iterates are float32 and every work array is allocated once in `setup`.
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np

from zcam.recon.operator import DTYPE, LinearOperator, checked
from zcam.recon.solvers import (
    DEFLATED_RANK,
    EIGEN_RTOL,
    LIPSCHITZ_MARGIN,
    MAX_BACKTRACKS,
    Callback,
    DeflatedMetric,
    Method,
    ScalarMetric,
    SolverMemory,
    SolverResult,
    SolverSpec,
    StepReport,
    _check_problem,
    _norm,
    _relative,
    l1_norm,
    nonzeros,
    prox_nonnegative_l1,
    run,
)

MEMORY = 20
SUFFICIENT_DECREASE = 1e-4
SMALLEST_SCALE = 1e-12
GROWTH = 2.0


class Sparsa(Method):
    """SpaRSA on ½‖A t − i‖² + λ‖t‖₁ + ι(t ≥ 0) in the rank-`rank` deflated metric."""

    name = "sparsa"

    def __init__(
        self,
        op: LinearOperator,
        data: np.ndarray,
        lambda_rel: float,
        *,
        rank: int,
        initial: np.ndarray | None = None,
    ) -> None:
        self.op, self.data, self.lambda_rel, self.rank = op, data, lambda_rel, rank
        self.initial = initial
        self.data_norm = _norm(data)
        self.trials = 0

    def setup(self) -> None:
        op = self.op
        self.metric = self._metric()
        self.x = np.zeros(op.input_shape, dtype=DTYPE)
        self.trial = np.zeros(op.input_shape, dtype=DTYPE)
        self.scratch = np.empty(op.input_shape, dtype=DTYPE)
        self.gradient = op.adjoint(self.data)
        self.lambda_abs = self.lambda_rel * float(np.abs(self.gradient).max(initial=0.0))
        self.ax = np.zeros(op.output_shape, dtype=DTYPE)
        self.a_trial = np.zeros(op.output_shape, dtype=DTYPE)
        self.misfit = np.negative(self.data)
        if self.initial is not None:
            np.maximum(self.initial, 0.0, out=self.x)
            op.forward(self.x, out=self.ax)
            self.misfit += self.ax
            op.adjoint(self.misfit, out=self.gradient)
        else:
            np.negative(self.gradient, out=self.gradient)
        # Vᵀx and Vᵀtrial (the deflated metric's projections; empty for the scalar metric).
        self.x_along = self.trial_along = self.metric.project(self.x)
        start = 0.5 * _norm(self.misfit) ** 2 + self.lambda_abs * l1_norm(self.x)
        self.objectives: deque[float] = deque([start], maxlen=MEMORY)
        metric = self.metric
        self.largest_scale = (
            float(metric.top[0]) if isinstance(metric, DeflatedMetric) else metric.scale
        )

    def _metric(self) -> DeflatedMetric | ScalarMetric:
        """The deflated metric at its majorizing scale, or the scalar one for k = 0 or a problem
        too small to have k + 1 eigenvalues."""
        if self.rank >= 1 and math.prod(self.op.input_shape) > self.rank + 1:
            values, vectors = self.op.top_eigenpairs(self.rank, rtol=EIGEN_RTOL)
            return DeflatedMetric(values, vectors)
        return ScalarMetric(LIPSCHITZ_MARGIN * self.op.lipschitz(), prox_nonnegative_l1)

    @property
    def volume(self) -> np.ndarray:
        return self.x

    def _try(self) -> tuple[float, float]:
        """trial ← the prox step from x at the metric's scale, a_trial ← A·trial; returns its
        objective and ½‖A trial − i‖²."""
        self.trial_along = self.metric.proximal_step(
            self.x, self.gradient, self.lambda_abs, self.trial, self.scratch, self.x_along
        )
        self.op.forward(self.trial, out=self.a_trial)
        np.subtract(self.a_trial, self.data, out=self.misfit)
        data_term = 0.5 * _norm(self.misfit) ** 2
        self.trials += 1
        return data_term + self.lambda_abs * l1_norm(self.trial), data_term

    def step(self) -> StepReport:
        level = max(self.objectives)
        for _ in range(MAX_BACKTRACKS):
            objective, data_term = self._try()
            np.subtract(self.trial, self.x, out=self.scratch)
            size_sq = float(np.vdot(self.scratch, self.scratch))
            if objective <= level - 0.5 * SUFFICIENT_DECREASE * self.metric.scale * size_sq:
                break
            self.metric.set_scale(self.metric.scale * GROWTH)
        np.subtract(self.a_trial, self.ax, out=self.ax)
        along_step = self.trial_along - self.x_along
        curvature = self.metric.curvature(self.scratch, _norm(self.ax) ** 2, along_step)
        largest = self.largest_scale
        self.metric.set_scale(min(max(curvature, SMALLEST_SCALE * largest), largest))
        self.x, self.trial = self.trial, self.x
        self.x_along = self.trial_along
        self.ax, self.a_trial = self.a_trial, self.ax
        self.op.adjoint(self.misfit, out=self.gradient)
        self.objectives.append(objective)
        change = _relative(math.sqrt(size_sq), _norm(self.x))
        residual = _relative(math.sqrt(2.0 * data_term), self.data_norm)
        return StepReport(objective, residual, change, converged=size_sq == 0.0)


def sparsa(
    op: LinearOperator,
    data: np.ndarray,
    *,
    lambda_rel: float = 3e-3,
    max_iterations: int = 50,
    tol: float = 1e-6,
    rank: int = DEFLATED_RANK,
    initial: np.ndarray | None = None,
    callback: Callback | None = None,
    progress: bool | None = None,
) -> SolverResult:
    """Non-negative L1 by SpaRSA in the deflated metric (see the module docstring),
    λ_abs = lambda_rel·‖Aᵀ i‖∞; `rank`: the metric's k (0: the scalar step); `initial`: a
    start (clipped to t ≥ 0; default 0), e.g. the solution at a nearby λ."""
    data = _check_problem("sparsa", op, data, lambda_rel)
    if initial is not None:
        initial = checked("sparsa", "initial", initial, op.input_shape)
    method = Sparsa(op, data, lambda_rel, rank=rank, initial=initial)
    return run(method, max_iterations=max_iterations, tol=tol, callback=callback, progress=progress)


# Memory: x, the trial, the gradient, a scratch volume, |t| transiently and the result's copy;
# A x, A trial, the misfit and the data (and the adjoint's and the power iteration's buffers on
# the operator). Time, measured at the paper's size (benchmarks/time_to_solution.py, against
# the pair timed during the run): 1.2–1.4 pairs per iteration (one adjoint and about 1.05
# trials, a forward and the deflated prox each), and 25 for the setup (Lanczos's 17 normal
# evaluations, ARPACK's own work and the first adjoint).
SPARSA = SolverSpec(
    name="sparsa",
    solve=sparsa,
    summary="non-negative L1 by SpaRSA (Barzilai–Borwein steps) in the deflated metric",
    default_lambda_rel=0.003,
    memory=SolverMemory(scene=6, data=5),
    setup_pairs=25,
    iteration_pairs=1.4,
    eigenpairs=True,
    options={"rank": DEFLATED_RANK, "initial": None},
    warm_start=True,
    degrees_of_freedom=nonzeros,
)
