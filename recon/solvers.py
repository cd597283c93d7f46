"""Reconstruction solvers sharing one loop: Tikhonov (CG), FISTA with L1, and 3D total variation.

Problem: given a linear operator A (`recon.operator`) and data i (shape A.output_shape),

    minimize  ½‖A t − i‖² + λ_abs · R(t)      over volumes t (shape A.input_shape), t ≥ 0 for
                                                  L1 and TV.

Regularization convention (the pipeline relies on it). Weights are given relative to the data,
as `lambda_rel`, so one value works across exposures and operator scalings:
- for the degree-one penalties (L1: R = ‖t‖₁; TV) λ_abs = lambda_rel · ‖Aᵀ i‖∞. This is the
  problem ½‖Â s − i‖² + λ̂ R(s) with A normalized to ‖Â‖ = 1 (Â = A/‖A‖, s = ‖A‖ t) and
  λ̂ = lambda_rel · ‖Âᵀ i‖∞. Scaling i by c scales the solution by c; scaling A by c scales it
  by 1/c. For L1, lambda_rel ≥ 1 gives t = 0.
- for Tikhonov (R = ½‖t‖², degree two) λ_abs = lambda_rel · ‖A‖², i.e. λ̂ = lambda_rel with
  ‖Â‖ = 1, which gives the same two invariances.
`SolverResult.lambda_abs` is λ_abs in the problem as posed with A (unnormalized).

One loop (`run`) drives every solver: `setup()`, then `step()` per iteration, which returns
the objective, the relative data residual ‖A t − i‖/‖i‖ and the relative change of the iterate
‖t_k − t_{k−1}‖/‖t_k‖; the loop records them in `history`, calls `callback(iteration, state)`
(a truthy return stops), and stops when the objective changed by at most `tol` relative over
the last iteration, |F_{k−1} − F_k| ≤ tol·|F_k| (`should_stop`; 0 runs the budget), when a
solver reports exact convergence, or after `max_iterations`. `SolverResult.setup_s` is the
part of `elapsed_s` spent before the first iteration. A tqdm bar on stderr shows progress when
`progress` is True, or when it is None (auto) and stderr is a terminal.

A solver is a step function plus a prox:
- `tikhonov`: conjugate gradients on (AᵀA + λ_abs I) t = Aᵀ i (no constraint).
- `fista`: FISTA (Beck & Teboulle 2009) with prox max(v − λ_abs/L, 0). The step (`StepRule`):
  `deflated` (the default) takes the metric H = a·I + V diag(b) Vᵀ of the top k = 8
  eigenvectors of AᵀA (`LinearOperator.top_eigenpairs`, by Lanczos), a = 1.01·λ_{k+1},
  a + b_i = 1.01·λ_i, with its rank-k prox (`DeflatedMetric`); `lipschitz` the scalar 1/L,
  L = 1.01·λ₁ (power iteration); `backtracking` starts L at the Rayleigh quotient of Aᵀi and
  doubles it when the sufficient-decrease test fails. Every rule keeps the test in its metric
  and grows the metric when it fails. A t is carried along the iterates, so an iteration costs
  one forward and one adjoint (the deflated step adds its prox, about a fifth of a pair at the
  paper's size, and 17 normal evaluations of Lanczos setup). `restart=True` adds
  O'Donoghue & Candès's gradient restart.
  Evidence (benchmarks/time_to_solution.py, the Fig. 5 stack, resampled, λ_rel 0.003): a
  mask's kernel is non-negative, so λ₁ (its mean) stands alone and the spectrum falls steeply,
  λ₂/λ₁ = 0.022, λ₉/λ₁ = 5.7e-4. Plain FISTA needs 1991 iterations to come within 1e-3 of its
  own 2000-iteration objective; the deflated step 291 at rank 1 and 44 at rank 8 (45× fewer).
  Adaptive restart changed nothing measurable (plain 1993 iterations, rank 1 293; it fired
  once in 2000 iterations, the iterates being far from the regime where momentum overshoots),
  and a warm start from 20 CG iterations of Tikhonov (λ_rel 3e-3 or 1e-4, clipped to t ≥ 0)
  left the objective after 100 more plain iterations at 4973 or 4596 against 5004 from zero,
  for 20 iterations' cost; so restart is off by default and a start (`initial`) is taken only
  where one is given (the solution at a nearby λ: `recon.regularization_choice`'s path).
- `total_variation`: the same FISTA step (`lipschitz` or `backtracking`) with the prox of
  λ_abs·TV + ι(t ≥ 0), computed by the fast gradient projection (FGP) of Beck & Teboulle's
  constrained TV denoising, warm-started from the previous dual field. TV is isotropic over
  forward differences in voxel units (Neumann boundary):
  TV(t) = Σ √((∂_z t)² + (∂_y t)² + (∂_x t)²).
Iterates are float32 and every work array is allocated once in `setup`. `tikhonov`, `fista` and
`total_variation` take a start (`initial`, clipped to t ≥ 0 where the problem constrains it).

Each solver is described once, by a `SolverSpec` (its function, default λ_rel, memory model,
setup and iteration cost, eigenpairs, models, options, and what the choice of λ needs);
`recon.registry` lists them. SpaRSA-L1, the default, is `recon.sparsa`; ADMM is `recon.admm`.
"""

from __future__ import annotations

import math
import sys
import time
from abc import ABC, abstractmethod
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Any

import numpy as np
import scipy.sparse
import scipy.sparse.csgraph
from tqdm import tqdm

from zcam.config.errors import InputError
from zcam.recon.operator import DTYPE, LinearOperator, checked, single_threaded_blas

LIPSCHITZ_MARGIN = 1.01
BACKTRACK_FACTOR = 2.0
DEFLATED_GROWTH = 1.5
MAX_BACKTRACKS = 60
MAX_NEWTON_STEPS = 30
MAX_NEWTON_HALVINGS = 8
# The deflated prox's search for its root on the voxels that can be non-zero
# (`DeflatedMetric.proximal_step`): its radius over the last move of c, how many times a larger
# set is tried before all voxels are, and the fraction (1/4) above which it takes all of them.
CANDIDATE_MARGIN = 1.25
MAX_RESTRICTIONS = 4
GATHER_FRACTION = 4
# The deflated step's rank k and the accuracy of its eigenvalues: they need not be exact, an
# estimate from below only grows the metric (by DEFLATED_GROWTH) on the first iterations whose
# sufficient-decrease test fails.
DEFLATED_RANK = 8
EIGEN_RTOL = 1e-2
NEWTON_RTOL = 1e-6
TV_DUAL_STEP = 1.0 / 12.0


class StopReason(StrEnum):
    """Why the loop ended."""

    MAX_ITERATIONS = "max_iterations"
    TOLERANCE = "tolerance"
    CONVERGED = "converged"
    CALLBACK = "callback"


@dataclass(frozen=True)
class StepReport:
    """What one iteration reports to the loop."""

    objective: float
    residual: float
    change: float
    converged: bool = False


@dataclass(frozen=True)
class IterationState:
    """Passed to the callback: `volume` is the live iterate (copy it to keep it)."""

    iteration: int
    volume: np.ndarray
    report: StepReport


@dataclass
class SolverResult:
    """A reconstruction: the volume (float32, A.input_shape) and how it was reached."""

    volume: np.ndarray
    history: dict[str, list[float]]
    iterations: int
    stop_reason: StopReason
    lambda_abs: float
    elapsed_s: float
    solver: str
    setup_s: float = 0.0
    """Of `elapsed_s`, the time before the first iteration (work arrays, eigenvalues)."""


Callback = Callable[[int, IterationState], Any]


SolverFunction = Callable[..., SolverResult]
"""A solver's entry point, as `fista`: (op, data, *, lambda_rel, max_iterations, tol, callback,
progress, and the keyword options its spec lists) → SolverResult."""


@dataclass(frozen=True)
class SolverMemory:
    """What a solver holds while it iterates, as a count of arrays of each shape, beyond the
    operator (its spectrum and work array at L, its buffers) and the data; the estimate's
    model (`recon.reconstruct.estimate_resources`)."""

    scene: int
    """Float32 arrays of the scene's shape."""
    data: int
    """Float32 arrays of the data's shape."""
    fft_real: int = 0
    """Float32 arrays of the FFT size L (a variable on the circular grid)."""
    spectrum: float = 0.0
    """Complex64 arrays of the kernel spectrum's shape, L_z × L_y × (L_x/2 + 1) (a float32 one
    of that shape counts one half)."""


@dataclass(frozen=True)
class SolverSpec:
    """Everything zcam needs to know about one solver (`recon.registry` holds them).

    `solve` is called with the operator, the data, `lambda_rel`, `max_iterations`, `tol`,
    `callback`, `progress` and any of `options` (their defaults); `default_lambda_rel` is the λ
    a profile that names none gets; `memory`, `setup_pairs` (forward+adjoint pairs before the
    first iteration) and `iteration_pairs` (pairs' worth of time per iteration) make the
    estimate; `eigenpairs` says the solver takes `rank` and holds that many eigenvectors of
    AᵀA (`recon.reconstruct.deflation_rank` picks it); `models` the model paths it can solve
    (`recon.reconstruct.ModelPath` values); `warm_start` and `degrees_of_freedom` serve the
    choice of λ (`recon.regularization_choice`).
    """

    name: str
    solve: SolverFunction
    summary: str
    default_lambda_rel: float
    memory: SolverMemory
    setup_pairs: int
    iteration_pairs: float = 1.0
    eigenpairs: bool = False
    models: tuple[str, ...] = ("resampled", "sensor")
    options: Mapping[str, object] = field(default_factory=dict)
    warm_start: bool = False
    """Takes `initial`, a start (the λ path of `recon.regularization_choice` passes one)."""
    degrees_of_freedom: Callable[[np.ndarray], float] | None = None
    """The degrees of freedom of a solution, for GCV (None: the solver has no count)."""

    def check_options(self, options: Mapping[str, object]) -> None:
        """Refuse an option this solver does not take, in one line listing those it does."""
        unknown = sorted(set(options) - set(self.options))
        if unknown:
            known = ", ".join(self.options) or "none"
            raise InputError(
                f"solver {self.name}: unknown option {', '.join(unknown)}; it takes {known}"
            )


class Method(ABC):
    """One solver: state allocated in `setup`, advanced by `step`."""

    name: str
    lambda_abs: float

    @abstractmethod
    def setup(self) -> None:
        """Allocate the work arrays and set the initial iterate."""

    @abstractmethod
    def step(self) -> StepReport:
        """Advance one iteration."""

    @property
    @abstractmethod
    def volume(self) -> np.ndarray:
        """The current iterate."""


def objective_change(objectives: list[float]) -> float:
    """|F_{k−1} − F_k| / |F_k| over the last iteration (inf before the second)."""
    if len(objectives) < 2:
        return math.inf
    return _relative(abs(objectives[-2] - objectives[-1]), abs(objectives[-1]))


def should_stop(history: dict[str, list[float]], tol: float) -> bool:
    """True when the objective changed by at most `tol` relative over the last iteration."""
    return objective_change(history["objective"]) <= tol


def _show_progress(progress: bool | None) -> bool:
    if progress is None:
        return sys.stderr.isatty()
    return progress


def run(
    method: Method,
    *,
    max_iterations: int,
    tol: float,
    callback: Callback | None = None,
    progress: bool | None = None,
) -> SolverResult:
    """The shared loop: setup, step until `should_stop`, a callback stop or `max_iterations`."""
    if max_iterations < 1:
        raise InputError(f"max_iterations: expected ≥ 1, got {max_iterations}")
    if not (math.isfinite(tol) and tol >= 0):
        raise InputError(f"tol: expected a finite value ≥ 0, got {tol}")
    start = time.perf_counter()
    with single_threaded_blas():
        method.setup()
        setup_s = time.perf_counter() - start
        history, iteration, reason = _iterate(method, max_iterations, tol, callback, progress)
    return SolverResult(
        volume=method.volume.copy(),
        history=history,
        iterations=iteration,
        stop_reason=reason,
        lambda_abs=method.lambda_abs,
        elapsed_s=time.perf_counter() - start,
        solver=method.name,
        setup_s=setup_s,
    )


def _iterate(
    method: Method,
    max_iterations: int,
    tol: float,
    callback: Callback | None,
    progress: bool | None,
) -> tuple[dict[str, list[float]], int, StopReason]:
    """`run`'s steps after setup: the history, the last iteration and why it stopped."""
    history: dict[str, list[float]] = {"objective": [], "residual": [], "change": []}
    reason, iteration = StopReason.MAX_ITERATIONS, 0
    with tqdm(
        total=max_iterations,
        desc=method.name,
        file=sys.stderr,
        leave=False,
        disable=not _show_progress(progress),
    ) as bar:
        for iteration in range(1, max_iterations + 1):
            report = method.step()
            history["objective"].append(report.objective)
            history["residual"].append(report.residual)
            history["change"].append(report.change)
            bar.update(1)
            bar.set_postfix(objective=f"{report.objective:.4g}", residual=f"{report.residual:.3g}")
            if callback is not None and callback(
                iteration, IterationState(iteration, method.volume, report)
            ):
                reason = StopReason.CALLBACK
                break
            if report.converged:
                reason = StopReason.CONVERGED
                break
            if should_stop(history, tol):
                reason = StopReason.TOLERANCE
                break
    return history, iteration, reason


def _check_problem(
    where: str, op: LinearOperator, data: np.ndarray, lambda_rel: float
) -> np.ndarray:
    if not (math.isfinite(lambda_rel) and lambda_rel >= 0):
        raise InputError(f"{where}: lambda_rel: expected a finite value ≥ 0, got {lambda_rel}")
    return checked(where, "data", data, op.output_shape)


def _norm(array: np.ndarray) -> float:
    return float(np.linalg.norm(array.ravel()))


def _relative(numerator: float, denominator: float) -> float:
    return numerator / denominator if denominator > 0 else numerator


class ConjugateGradient(Method):
    """CG on (AᵀA + λ I) t = Aᵀ i, carrying A t for the objective."""

    name = "tikhonov"

    def __init__(
        self,
        op: LinearOperator,
        data: np.ndarray,
        lambda_rel: float,
        initial: np.ndarray | None = None,
    ) -> None:
        self.op, self.data, self.initial = op, data, initial
        self.lambda_abs = lambda_rel * op.lipschitz()
        self.data_norm = _norm(data)

    def setup(self) -> None:
        op = self.op
        self.x = np.zeros(op.input_shape, dtype=DTYPE)
        self.ax = np.zeros(op.output_shape, dtype=DTYPE)
        self.r = op.adjoint(self.data)
        self.q = np.empty(op.input_shape, dtype=DTYPE)
        self.ap = np.empty(op.output_shape, dtype=DTYPE)
        self.scratch = np.empty(op.input_shape, dtype=DTYPE)
        self.misfit = np.empty(op.output_shape, dtype=DTYPE)
        if self.initial is not None:
            self.x[...] = self.initial
            op.forward(self.x, out=self.ax)
            op.adjoint(self.ax, out=self.q)
            np.multiply(self.x, self.lambda_abs, out=self.scratch)
            self.q += self.scratch
            self.r -= self.q
        self.p = self.r.copy()
        self.rr = float(np.vdot(self.r, self.r))

    @property
    def volume(self) -> np.ndarray:
        return self.x

    def _report(self, change: float, converged: bool) -> StepReport:
        np.subtract(self.ax, self.data, out=self.misfit)
        misfit = _norm(self.misfit)
        objective = 0.5 * misfit**2 + 0.5 * self.lambda_abs * _norm(self.x) ** 2
        return StepReport(objective, _relative(misfit, self.data_norm), change, converged)

    def step(self) -> StepReport:
        if self.rr == 0.0:
            return self._report(0.0, converged=True)
        self.op.forward(self.p, out=self.ap)
        self.op.adjoint(self.ap, out=self.q)
        np.multiply(self.p, self.lambda_abs, out=self.scratch)
        self.q += self.scratch
        alpha = self.rr / float(np.vdot(self.p, self.q))
        np.multiply(self.p, alpha, out=self.scratch)
        self.x += self.scratch
        step_norm = _norm(self.scratch)
        self.ap *= alpha
        self.ax += self.ap
        np.multiply(self.q, alpha, out=self.scratch)
        self.r -= self.scratch
        rr_next = float(np.vdot(self.r, self.r))
        self.p *= rr_next / self.rr
        self.p += self.r
        self.rr = rr_next
        return self._report(_relative(step_norm, _norm(self.x)), converged=rr_next == 0.0)


Prox = Callable[[np.ndarray, float], None]
Penalty = Callable[[np.ndarray], float]


def prox_nonnegative_l1(values: np.ndarray, threshold: float) -> None:
    """In place: argmin_t ½‖t − v‖² + threshold·‖t‖₁ + ι(t ≥ 0) = max(v − threshold, 0)."""
    values -= threshold
    np.maximum(values, 0.0, out=values)


def l1_norm(values: np.ndarray) -> float:
    return float(np.abs(values).sum(dtype=np.float64))


class StepRule(StrEnum):
    """How FISTA sizes its step (the metric of its proximal step)."""

    LIPSCHITZ = "lipschitz"
    """1/L with L = 1.01·λ₁(AᵀA) by power iteration."""
    BACKTRACKING = "backtracking"
    """1/L from the Rayleigh quotient of Aᵀi, doubled while the sufficient decrease fails."""
    DEFLATED = "deflated"
    """The metric H = a·I + V diag(b) Vᵀ of the top k eigenvectors (a = 1.01·λ_{k+1},
    a + b_i = 1.01·λ_i; `DeflatedMetric`): step 1/λ_{k+1} off them, 1/λ_i along v_i;
    non-negative L1 only."""


NO_PROJECTION = np.zeros(0)


class ScalarMetric:
    """H = L·I: the plain proximal step x⁺ = prox_{λ/L}(y − ∇f(y)/L). It has no subspace, so
    its projections (`project`, the `along_*` arguments) are empty."""

    def __init__(self, lipschitz: float, prox: Prox) -> None:
        self.lipschitz, self.prox = lipschitz, prox

    def grow(self) -> None:
        self.lipschitz *= BACKTRACK_FACTOR

    @property
    def scale(self) -> float:
        """The multiple of the identity in H (here all of it)."""
        return self.lipschitz

    def set_scale(self, scale: float) -> None:
        self.lipschitz = scale

    def project(self, values: np.ndarray) -> np.ndarray:
        return NO_PROJECTION

    def curvature(
        self, step: np.ndarray, step_image_sq: float, along_step: np.ndarray | None = None
    ) -> float:
        """‖A s‖²/‖s‖² for a step s with ‖A s‖² = `step_image_sq` (Barzilai–Borwein)."""
        size = float(np.vdot(step, step))
        return step_image_sq / size if size > 0 else self.lipschitz

    def proximal_step(
        self,
        y: np.ndarray,
        gradient: np.ndarray,
        weight: float,
        out: np.ndarray,
        scratch: np.ndarray,
        along_y: np.ndarray | None = None,
    ) -> np.ndarray:
        np.multiply(gradient, -1.0 / self.lipschitz, out=out)
        out += y
        self.prox(out, weight / self.lipschitz)
        return NO_PROJECTION

    def inner(
        self,
        first: np.ndarray,
        second: np.ndarray,
        along_first: np.ndarray | None = None,
        along_second: np.ndarray | None = None,
    ) -> float:
        return self.lipschitz * float(np.vdot(first, second))


@dataclass
class _Restriction:
    """The voxels the deflated prox may make non-zero (`DeflatedMetric._restrict`): their
    indices, their columns of the (k, N) basis (a view when they are all the voxels) and their
    u = z₀ + V c₀."""

    indices: np.ndarray | slice
    vectors: np.ndarray
    centre: np.ndarray

    @property
    def complete(self) -> bool:
        return isinstance(self.indices, slice)


class DeflatedMetric:
    """H = a·I + V diag(b) Vᵀ with V the top k unit eigenvectors of AᵀA, for λ·‖t‖₁ + ι(t ≥ 0).

    With λ₁ ≥ … ≥ λ_{k+1} the top eigenvalues, a = 1.01·λ_{k+1} and b_i = 1.01·λ_i − a make
    H ≽ AᵀA, so the proximal step in H is a valid FISTA step: it moves 1/λ_i along v_i and
    1/λ_{k+1} along everything orthogonal to V, λ₁/λ_{k+1} times farther than 1/λ₁. A mask's
    kernel is non-negative, so λ₁ (its mean) stands far above the rest and the spectrum falls
    steeply after it: λ₂/λ₁ = 0.022, λ₉/λ₁ = 6e-4 at the paper's size.
    H⁻¹ = (I − V diag(b/(a + b)) Vᵀ)/a. The prox in H (Becker & Fadili's rank-r reduction) is
    x(β) = max(z₀ + V c(β), 0), z₀ = y − (∇f + λ)/a, c(β) = w − β/a, w = b/(a(a + b))∘Vᵀ∇f,
    at the root β ∈ Rᵏ of F(β) = β − b∘(Vᵀx(β) − Vᵀz), z = y − H⁻¹∇f, piecewise linear with
    Jacobian I + diag(b/a)·VᵀDV (D: the support of x): semismooth Newton from the last root,
    damped while it does not reduce ‖F‖, reaches it in a few steps.
    The root is sought on the voxels that can be non-zero. With c₀ = c(β) at the last root and
    u = z₀ + V c₀ (one pass over all voxels), |(V(c − c₀))_j| ≤ ‖V_j‖·‖c − c₀‖ (V_j the j-th
    row of V), so while ‖c − c₀‖ ≤ r only {j : u_j + ‖V_j‖·r > 0} can be non-zero: a few per
    cent of the voxels near a sparse minimum, all of them when that is over a quarter. r starts
    at 1.25 times the last step's move ‖c − c₀‖; when the root found on the set moves c farther
    than r, the search is redone from it on the set for 1.25 times that move, so the result is
    the exact prox. Per step: one projection over all voxels (Vᵀ∇f; Vᵀy is the caller's, the
    projection the step that made y returned) and one product V c₀, against two per Newton
    evaluation over all voxels before (benchmarks/time_to_solution.py: the prox's share of a
    SpaRSA iteration fell from 30 % to about 10 %).
    """

    def __init__(self, values: np.ndarray, vectors: np.ndarray) -> None:
        count = vectors.shape[0]
        self.vectors = vectors.reshape(count, -1)
        self.gram = (self.vectors @ self.vectors.T).astype(np.float64)
        self.column_norms = np.sqrt(np.einsum("ij,ij->j", self.vectors, self.vectors))
        self.top = LIPSCHITZ_MARGIN * np.asarray(values[:count], dtype=np.float64)
        self.a = LIPSCHITZ_MARGIN * float(values[count])
        self.b = np.maximum(self.top - self.a, 0.0)
        self.root = np.zeros(count)
        self.move = 0.0

    def grow(self) -> None:
        self.set_scale(self.a * DEFLATED_GROWTH)

    @property
    def scale(self) -> float:
        """a, the multiple of the identity in H."""
        return self.a

    def set_scale(self, scale: float) -> None:
        """H = scale·I + V diag(max(1.01·λ_i − scale, 0)) Vᵀ."""
        self.a = scale
        self.b = np.maximum(self.top - scale, 0.0)

    def project(self, values: np.ndarray) -> np.ndarray:
        """Vᵀ·values (float64, k)."""
        return (self.vectors @ values.reshape(-1)).astype(np.float64)

    def curvature(
        self, step: np.ndarray, step_image_sq: float, along_step: np.ndarray | None = None
    ) -> float:
        """The curvature of ½‖A t − i‖² along a step s off V, (‖A s‖² − Σ λ_i (v_iᵀs)²) /
        (‖s‖² − Σ (v_iᵀs)²), with ‖A s‖² = `step_image_sq` and Vᵀs = `along_step` (computed when
        None) (Barzilai–Borwein in this metric); ‖A s‖²/‖s‖² when s lies (numerically) in the
        span of V."""
        along = self.project(step) if along_step is None else along_step
        size = float(np.vdot(step, step))
        off_size = size - float(np.sum(along**2))
        off_image = step_image_sq - float(np.sum(self.top / LIPSCHITZ_MARGIN * along**2))
        if off_size > 1e-6 * size and off_image > 0:
            return off_image / off_size
        return step_image_sq / size if size > 0 else self.a

    def proximal_step(
        self,
        y: np.ndarray,
        gradient: np.ndarray,
        weight: float,
        out: np.ndarray,
        scratch: np.ndarray,
        along_y: np.ndarray | None = None,
    ) -> np.ndarray:
        """out ← the prox step from y with step H⁻¹·gradient; returns Vᵀout. `along_y`: Vᵀy
        (computed when None)."""
        a, b = self.a, self.b
        along_gradient = self.project(gradient)
        if along_y is None:
            along_y = self.project(y)
        shift = b / (a * (a + b)) * along_gradient
        along_z = along_y - along_gradient / a + self.gram @ shift
        root = self.root
        start = shift - root / a
        np.multiply(gradient, -1.0 / a, out=scratch)
        scratch += y
        scratch -= np.float32(weight / a)
        np.matmul(start.astype(DTYPE), self.vectors, out=out.reshape(-1))
        scratch += out
        radius = self.move
        for _ in range(MAX_RESTRICTIONS):
            restriction = self._restrict(scratch, radius, out)
            root, values, along_out = self._newton(restriction, root, shift, start, along_z, out)
            move = float(np.linalg.norm(shift - root / a - start))
            if move <= radius or restriction.complete:
                break
            radius = CANDIDATE_MARGIN * move
        else:
            restriction = self._restrict(scratch, math.inf, out)
            root, values, along_out = self._newton(restriction, root, shift, start, along_z, out)
            move = float(np.linalg.norm(shift - root / a - start))
        if not restriction.complete:
            out.fill(0.0)
            out.reshape(-1)[restriction.indices] = values
        self.root = root
        self.move = CANDIDATE_MARGIN * move
        return along_out

    def _restrict(self, centre: np.ndarray, radius: float, work: np.ndarray) -> _Restriction:
        """The voxels j with u_j + ‖V_j‖·radius > 0 (all of them when that is most)."""
        flat = centre.reshape(-1)
        if math.isfinite(radius):
            bound = work.reshape(-1)
            np.multiply(self.column_norms, np.float32(radius), out=bound)
            bound += flat
            indices = np.flatnonzero(bound > 0.0)
            if GATHER_FRACTION * indices.size <= flat.size:
                return _Restriction(indices, self.vectors[:, indices], flat[indices])
        return _Restriction(slice(None), self.vectors, flat)

    def _newton(
        self,
        restriction: _Restriction,
        root: np.ndarray,
        shift: np.ndarray,
        start: np.ndarray,
        along_z: np.ndarray,
        out: np.ndarray,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The root of F on `restriction`'s voxels from `root`: (β, x there, Vᵀx). x is
        written into `out` when the restriction is all the voxels."""
        a, b = self.a, self.b
        values = out.reshape(-1) if restriction.complete else np.empty_like(restriction.centre)

        def evaluate(beta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            direction = (shift - beta / a - start).astype(DTYPE)
            np.matmul(direction, restriction.vectors, out=values)
            np.add(values, restriction.centre, out=values)
            np.maximum(values, 0.0, out=values)
            along = (restriction.vectors @ values).astype(np.float64)
            return along, beta - b * (along - along_z)

        along, residual = evaluate(root)
        scale = float(np.linalg.norm(b * along_z))
        for _ in range(MAX_NEWTON_STEPS):
            size = float(np.linalg.norm(residual))
            if size <= NEWTON_RTOL * (float(np.linalg.norm(root)) + scale):
                break
            jacobian = np.eye(root.size) + (b / a)[:, None] * self._support_gram(
                restriction, values > 0.0
            )
            step = np.linalg.solve(jacobian, residual)
            for _ in range(MAX_NEWTON_HALVINGS):
                trial = root - step
                along, trial_residual = evaluate(trial)
                if np.linalg.norm(trial_residual) < size:
                    break
                step = step / 2
            root, residual = trial, trial_residual
        return root, values, along

    def _support_gram(self, restriction: _Restriction, positive: np.ndarray) -> np.ndarray:
        """VᵀDV over the restriction's positive voxels, from the complement when that is
        smaller (all the voxels: VᵀV = the Gram matrix), so it holds at most k/2 volumes."""
        if restriction.complete and 2 * np.count_nonzero(positive) > positive.size:
            outside = restriction.vectors[:, ~positive]
            return self.gram - (outside @ outside.T).astype(np.float64)
        chosen = restriction.vectors[:, positive]
        return (chosen @ chosen.T).astype(np.float64)

    def inner(
        self,
        first: np.ndarray,
        second: np.ndarray,
        along_first: np.ndarray | None = None,
        along_second: np.ndarray | None = None,
    ) -> float:
        """⟨first, H second⟩; `along_*`: their projections Vᵀ· (computed when None)."""
        if along_first is None:
            along_first = self.project(first)
        if along_second is None:
            along_second = along_first if second is first else self.project(second)
        return self.a * float(np.vdot(first, second)) + float(
            np.sum(self.b * along_first * along_second)
        )


class Fista(Method):
    """FISTA on ½‖A t − i‖² + λ·R(t) with a given in-place `prox(v, λ/L)` and penalty R.

    The step follows `step` (`StepRule`); every rule keeps Beck–Teboulle's sufficient-decrease
    test, in the metric's norm, and grows the metric while it fails (for `lipschitz` it never
    does). `restart` resets the momentum when (y − x⁺)ᵀH(x⁺ − x) > 0 (O'Donoghue & Candès's
    gradient scheme).
    """

    def __init__(
        self,
        op: LinearOperator,
        data: np.ndarray,
        lambda_rel: float,
        *,
        name: str,
        prox: Prox,
        penalty: Penalty,
        step: StepRule,
        restart: bool,
        rank: int = DEFLATED_RANK,
        initial: np.ndarray | None = None,
    ) -> None:
        self.op, self.data, self.name, self.initial = op, data, name, initial
        self.prox, self.penalty, self.step_rule, self.restart = prox, penalty, step, restart
        self.rank = rank
        self.lambda_rel = lambda_rel
        self.data_norm = _norm(data)
        self.restarts = 0
        self.backtracks = 0

    def setup(self) -> None:
        op = self.op
        # The eigenvectors first: their Lanczos work arrays are gone before the iterates exist.
        deflated = self._deflated() if self.step_rule == StepRule.DEFLATED else None
        self.x = np.zeros(op.input_shape, dtype=DTYPE)
        self.x_prev = np.zeros(op.input_shape, dtype=DTYPE)
        self.y = np.zeros(op.input_shape, dtype=DTYPE)
        self.scratch = np.empty(op.input_shape, dtype=DTYPE)
        self.gradient = op.adjoint(self.data)
        self.lambda_abs = self.lambda_rel * float(np.abs(self.gradient).max(initial=0.0))
        self.ax = np.zeros(op.output_shape, dtype=DTYPE)
        self.ax_prev = np.zeros(op.output_shape, dtype=DTYPE)
        self.ay = np.zeros(op.output_shape, dtype=DTYPE)
        self.misfit = np.empty(op.output_shape, dtype=DTYPE)
        if self.initial is not None:
            np.maximum(self.initial, 0.0, out=self.x)
            self.x_prev[...] = self.x
            op.forward(self.x, out=self.ax)
            self.ax_prev[...] = self.ax
        self.momentum = 1.0
        self.metric = deflated or self._scalar_metric()
        # Vᵀ of x, x_prev, y and the trial (the deflated metric's; empty for the scalar one).
        self.x_along = self.metric.project(self.x)
        self.x_prev_along = self.y_along = self.trial_along = self.x_along

    def _deflated(self) -> DeflatedMetric | None:
        """The rank-k metric, or None (then the `lipschitz` step) for k = 0 or a problem too
        small to have k + 1 eigenvalues."""
        if self.rank < 1 or math.prod(self.op.input_shape) <= self.rank + 1:
            return None
        values, vectors = self.op.top_eigenpairs(self.rank, rtol=EIGEN_RTOL)
        return DeflatedMetric(values, vectors)

    def _scalar_metric(self) -> ScalarMetric:
        if self.step_rule != StepRule.BACKTRACKING:
            return ScalarMetric(LIPSCHITZ_MARGIN * self.op.lipschitz(), self.prox)
        self.op.forward(self.gradient, out=self.misfit)
        gradient_norm = _norm(self.gradient)
        if gradient_norm == 0.0:
            return ScalarMetric(1.0, self.prox)
        rayleigh = (_norm(self.misfit) / gradient_norm) ** 2
        return ScalarMetric(max(rayleigh, float(np.finfo(np.float32).tiny)), self.prox)

    @property
    def volume(self) -> np.ndarray:
        return self.x

    def _extrapolate(self) -> None:
        momentum_next = (1.0 + math.sqrt(1.0 + 4.0 * self.momentum**2)) / 2.0
        beta = (self.momentum - 1.0) / momentum_next
        self.momentum = momentum_next
        self.y_along = self.x_along + beta * (self.x_along - self.x_prev_along)
        for point, current, previous in (
            (self.y, self.x, self.x_prev),
            (self.ay, self.ax, self.ax_prev),
        ):
            np.subtract(current, previous, out=point)
            point *= beta
            point += current

    def _trial(self) -> float:
        """x_prev ← prox step from y, ax_prev ← A x_prev; returns ½‖A x_prev − i‖²."""
        self.trial_along = self.metric.proximal_step(
            self.y, self.gradient, self.lambda_abs, self.x_prev, self.scratch, self.y_along
        )
        self.op.forward(self.x_prev, out=self.ax_prev)
        np.subtract(self.ax_prev, self.data, out=self.misfit)
        return 0.5 * _norm(self.misfit) ** 2

    def _sufficient_decrease(self, trial_data_term: float, data_term_at_y: float) -> bool:
        """Beck–Teboulle's test f(x⁺) ≤ f(y) + ⟨x⁺ − y, ∇f(y)⟩ + ½‖x⁺ − y‖²_H.

        Up to float32 rounding of f = ½‖A t − i‖² (about ε·‖i‖·‖A t − i‖), which the test cannot
        resolve; without that slack noiseless data would grow the metric without bound.
        """
        np.subtract(self.x_prev, self.y, out=self.scratch)
        bound = (
            data_term_at_y
            + float(np.vdot(self.scratch, self.gradient))
            + 0.5 * self.metric.inner(self.scratch, self.scratch, self.trial_along - self.y_along)
        )
        eps = float(np.finfo(DTYPE).eps)
        misfit_at_y = math.sqrt(2.0 * data_term_at_y)
        slack = 4.0 * eps * self.data_norm * (misfit_at_y + eps * self.data_norm)
        return trial_data_term <= bound + slack + 1e-6 * abs(bound)

    def step(self) -> StepReport:
        self._extrapolate()
        np.subtract(self.ay, self.data, out=self.ay)
        data_term_at_y = 0.5 * _norm(self.ay) ** 2
        self.op.adjoint(self.ay, out=self.gradient)
        data_term = self._trial()
        checks = 0 if self.step_rule == StepRule.LIPSCHITZ else MAX_BACKTRACKS
        for _ in range(checks):
            if self._sufficient_decrease(data_term, data_term_at_y):
                break
            self.metric.grow()
            self.backtracks += 1
            data_term = self._trial()
        self.x, self.x_prev = self.x_prev, self.x
        self.ax, self.ax_prev = self.ax_prev, self.ax
        self.x_along, self.x_prev_along = self.trial_along, self.x_along
        if self.restart:
            np.subtract(self.y, self.x, out=self.y)
            np.subtract(self.x, self.x_prev, out=self.scratch)
            back = self.y_along - self.x_along
            if self.metric.inner(self.y, self.scratch, back, self.x_along - self.x_prev_along) > 0:
                self.momentum = 1.0
                self.restarts += 1
        step = np.subtract(self.x, self.x_prev, out=self.scratch)
        change = _relative(_norm(step), _norm(self.x))
        objective = data_term + self.lambda_abs * self.penalty(self.x)
        return StepReport(objective, _relative(math.sqrt(2.0 * data_term), self.data_norm), change)


def _gradient(volume: np.ndarray, out: np.ndarray) -> None:
    """Forward differences along each axis into out[axis] (zero at the last index)."""
    for axis in range(volume.ndim):
        component = out[axis]
        ahead = [slice(None)] * volume.ndim
        behind = [slice(None)] * volume.ndim
        ahead[axis], behind[axis] = slice(1, None), slice(None, -1)
        np.subtract(volume[tuple(ahead)], volume[tuple(behind)], out=component[tuple(behind)])
        last = [slice(None)] * volume.ndim
        last[axis] = slice(-1, None)
        component[tuple(last)] = 0.0


def _gradient_adjoint(field_: np.ndarray, out: np.ndarray) -> None:
    """The adjoint of `_gradient` (minus the divergence) into out."""
    out.fill(0.0)
    for axis in range(out.ndim):
        component = field_[axis]
        ahead = [slice(None)] * out.ndim
        behind = [slice(None)] * out.ndim
        ahead[axis], behind[axis] = slice(1, None), slice(None, -1)
        out[tuple(behind)] -= component[tuple(behind)]
        out[tuple(ahead)] += component[tuple(behind)]


@dataclass
class TotalVariationProx:
    """prox of μ·TV + ι(t ≥ 0) by FGP, `iterations` dual steps per call, warm-started."""

    shape: tuple[int, ...]
    iterations: int = 10
    dual: np.ndarray = field(init=False)
    _work: dict[str, np.ndarray] = field(init=False)

    def __post_init__(self) -> None:
        if self.iterations < 1:
            raise InputError(f"inner_iterations: expected ≥ 1, got {self.iterations}")
        vector = (len(self.shape), *self.shape)
        self.dual = np.zeros(vector, dtype=DTYPE)
        self._work = {
            "extrapolated": np.zeros(vector, dtype=DTYPE),
            "next": np.zeros(vector, dtype=DTYPE),
            "magnitude": np.empty(self.shape, dtype=DTYPE),
            "primal": np.empty(self.shape, dtype=DTYPE),
            "centre": np.empty(self.shape, dtype=DTYPE),
        }

    def _primal(self, dual: np.ndarray, weight: float, out: np.ndarray) -> None:
        """out = max(b − μ·Dᵀ dual, 0) with b in work['centre']."""
        _gradient_adjoint(dual, out)
        out *= -weight
        out += self._work["centre"]
        np.maximum(out, 0.0, out=out)

    def _project(self, dual: np.ndarray) -> None:
        magnitude = self._work["magnitude"]
        np.einsum("a...,a...->...", dual, dual, out=magnitude)
        np.sqrt(magnitude, out=magnitude)
        np.maximum(magnitude, 1.0, out=magnitude)
        dual /= magnitude

    def __call__(self, values: np.ndarray, weight: float) -> None:
        if weight <= 0.0:
            np.maximum(values, 0.0, out=values)
            return
        work = self._work
        work["centre"][...] = values
        extrapolated, following, primal = work["extrapolated"], work["next"], work["primal"]
        extrapolated[...] = self.dual
        momentum = 1.0
        for _ in range(self.iterations):
            self._primal(extrapolated, weight, primal)
            _gradient(primal, following)
            following *= TV_DUAL_STEP / weight
            following += extrapolated
            self._project(following)
            momentum_next = (1.0 + math.sqrt(1.0 + 4.0 * momentum**2)) / 2.0
            np.subtract(following, self.dual, out=extrapolated)
            extrapolated *= (momentum - 1.0) / momentum_next
            extrapolated += following
            self.dual, work["next"] = following, self.dual
            following = work["next"]
            momentum = momentum_next
        self._primal(self.dual, weight, values)

    def penalty(self, values: np.ndarray) -> float:
        """TV(values) = Σ |∇ values| (isotropic, voxel units)."""
        gradient = self._work["next"]
        _gradient(values, gradient)
        magnitude = self._work["magnitude"]
        np.einsum("a...,a...->...", gradient, gradient, out=magnitude)
        np.sqrt(magnitude, out=magnitude)
        return float(magnitude.sum(dtype=np.float64))


def tikhonov(
    op: LinearOperator,
    data: np.ndarray,
    *,
    lambda_rel: float = 1e-2,
    max_iterations: int = 100,
    tol: float = 1e-6,
    initial: np.ndarray | None = None,
    callback: Callback | None = None,
    progress: bool | None = None,
) -> SolverResult:
    """Tikhonov: CG on (AᵀA + λ_abs I) t = Aᵀ i, λ_abs = lambda_rel·‖A‖², from `initial`
    (default 0)."""
    data = _check_problem("tikhonov", op, data, lambda_rel)
    method = ConjugateGradient(op, data, lambda_rel, _initial("tikhonov", op, initial))
    return run(method, max_iterations=max_iterations, tol=tol, callback=callback, progress=progress)


def fista(
    op: LinearOperator,
    data: np.ndarray,
    *,
    lambda_rel: float = 1e-2,
    max_iterations: int = 50,
    tol: float = 1e-6,
    step: StepRule | str = StepRule.DEFLATED,
    rank: int = DEFLATED_RANK,
    restart: bool = False,
    initial: np.ndarray | None = None,
    callback: Callback | None = None,
    progress: bool | None = None,
) -> SolverResult:
    """Non-negative L1 by FISTA, λ_abs = lambda_rel·‖Aᵀ i‖∞ (see the module docstring);
    `rank`: the deflated step's k (0 makes it the `lipschitz` step); `initial`: a start
    (clipped to t ≥ 0; default 0)."""
    data = _check_problem("fista", op, data, lambda_rel)
    method = Fista(
        op,
        data,
        lambda_rel,
        name="fista",
        prox=prox_nonnegative_l1,
        penalty=l1_norm,
        step=_step_rule(step, allowed=tuple(StepRule)),
        restart=restart,
        rank=rank,
        initial=_initial("fista", op, initial),
    )
    return run(method, max_iterations=max_iterations, tol=tol, callback=callback, progress=progress)


def _initial(where: str, op: LinearOperator, initial: np.ndarray | None) -> np.ndarray | None:
    return None if initial is None else checked(where, "initial", initial, op.input_shape)


def _step_rule(step: StepRule | str, allowed: tuple[StepRule, ...]) -> StepRule:
    if step not in {rule.value for rule in allowed}:
        raise InputError(f"step: expected one of {', '.join(allowed)}, got {step!r}")
    return StepRule(step)


def total_variation(
    op: LinearOperator,
    data: np.ndarray,
    *,
    lambda_rel: float = 1e-2,
    max_iterations: int = 50,
    tol: float = 1e-6,
    inner_iterations: int = 10,
    step: StepRule | str = StepRule.LIPSCHITZ,
    restart: bool = False,
    initial: np.ndarray | None = None,
    callback: Callback | None = None,
    progress: bool | None = None,
) -> SolverResult:
    """Non-negative 3D TV by FISTA with an FGP prox, λ_abs = lambda_rel·‖Aᵀ i‖∞, from
    `initial` (clipped to t ≥ 0; default 0)."""
    data = _check_problem("total_variation", op, data, lambda_rel)
    rule = _step_rule(step, allowed=(StepRule.LIPSCHITZ, StepRule.BACKTRACKING))
    prox = TotalVariationProx(op.input_shape, inner_iterations)
    method = Fista(
        op,
        data,
        lambda_rel,
        name="tv",
        prox=prox,
        penalty=prox.penalty,
        step=rule,
        restart=restart,
        initial=_initial("total_variation", op, initial),
    )
    return run(method, max_iterations=max_iterations, tol=tol, callback=callback, progress=progress)


def nonzeros(volume: np.ndarray) -> float:
    """The degrees of freedom of a non-negative L1 solution: its non-zeros (Zou, Hastie and
    Tibshirani 2007)."""
    return float(np.count_nonzero(volume))


PIECE_RTOL = 1e-4


def constant_pieces(volume: np.ndarray) -> float:
    """The degrees of freedom of a non-negative TV solution: its constant pieces off zero
    (Tibshirani and Taylor 2011), face neighbours within `PIECE_RTOL`·max joined."""
    positive = volume > 0
    count = int(np.count_nonzero(positive))
    if count == 0:
        return 0.0
    index = np.full(volume.shape, -1, dtype=np.int64)
    index[positive] = np.arange(count)
    tolerance = PIECE_RTOL * float(volume.max())
    rows, cols = [], []
    for axis in range(volume.ndim):
        ahead = [slice(None)] * volume.ndim
        behind = [slice(None)] * volume.ndim
        ahead[axis], behind[axis] = slice(1, None), slice(None, -1)
        first, second = index[tuple(behind)], index[tuple(ahead)]
        joined = (
            (first >= 0)
            & (second >= 0)
            & (np.abs(volume[tuple(ahead)] - volume[tuple(behind)]) <= tolerance)
        )
        rows.append(first[joined])
        cols.append(second[joined])
    edges = np.concatenate(rows), np.concatenate(cols)
    graph = scipy.sparse.coo_matrix(
        (np.ones(edges[0].size, dtype=np.int8), edges), shape=(count, count)
    )
    pieces, _ = scipy.sparse.csgraph.connected_components(graph, directed=False)
    return float(pieces)


# The registry's entries (`recon.registry`). Memory: the float32 volumes each solver holds while
# it iterates, beyond the operator and the data: its iterates and work arrays, the top
# eigenvector cached on the operator (TV, Tikhonov), one transient (|t| for the L1 penalty) and
# the copy of the result; the deflated metric adds its k eigenvectors, their column norms and,
# transiently, up to k/2 more (`DeflatedMetric._support_gram`, `_restrict`), which the estimate
# adds for `eigenpairs`. Setup: the power iteration for λ₁ (5 or 6 normal evaluations at the
# paper's size, to 1e-4), or Lanczos with its start for the deflated step (17 at rank 8 at the
# paper's size, 23–27 pairs with ARPACK's work and the first adjoint). FISTA's deflated
# iteration measured 1.2 pairs there (benchmarks/time_to_solution.py).

TIKHONOV = SolverSpec(
    name="tikhonov",
    solve=tikhonov,
    summary="Tikhonov (½‖t‖²) by conjugate gradients, no constraint",
    default_lambda_rel=0.003,
    memory=SolverMemory(scene=8, data=4),
    setup_pairs=6,
    options={"initial": None},
    warm_start=True,
)
FISTA = SolverSpec(
    name="fista",
    solve=fista,
    summary="non-negative L1 by FISTA, deflated step",
    default_lambda_rel=0.003,
    memory=SolverMemory(scene=7, data=5),
    setup_pairs=25,
    iteration_pairs=1.2,
    eigenpairs=True,
    options={
        "step": StepRule.DEFLATED.value,
        "rank": DEFLATED_RANK,
        "restart": False,
        "initial": None,
    },
    warm_start=True,
    degrees_of_freedom=nonzeros,
)
TOTAL_VARIATION = SolverSpec(
    name="tv",
    solve=total_variation,
    summary="non-negative 3D total variation by FISTA with an FGP prox",
    default_lambda_rel=0.0003,
    memory=SolverMemory(scene=20, data=5),
    setup_pairs=6,
    options={
        "step": StepRule.LIPSCHITZ.value,
        "inner_iterations": 10,
        "restart": False,
        "initial": None,
    },
    warm_start=True,
    degrees_of_freedom=constant_pieces,
)
