"""λ chosen from the data (`lambda_rel = "auto"`): the discrepancy principle, or GCV.

Both rules read one curve, the misfit ρ(λ) = ‖A t_λ − i‖² along a path of λ_rel from
`PATH_TOP` × the solver's default down by halves (at most `PATH_POINTS` values), each solve
started from the previous one where the solver takes a start (`SolverSpec.warm_start`) and given
a quarter of the iteration budget; the path stops where ρ has levelled off (it fell by less
than `PLATEAU` over the last halving): that last value is the floor ρ₀, the misfit the model
leaves however weakly it is regularized. Then the chosen λ is solved afresh with the whole
budget, so the rule costs at most `PATH_POINTS`/4 + 1 = 3 reconstructions' worth of
iterations (`iterations_budget`).

- Discrepancy principle (Morozov), where the run knows its noise: ρ(λ) = τ²δ² with τ = 1.5 and
  δ² the energy the model cannot be asked to explain: the noise's, E‖n‖² in the data's units
  (`noise_energy`: the frames' noise pushed through the same steps as the frames, windowing,
  resampling or the sensor model's masking), or the floor ρ₀ where it is larger (the model's
  own misfit then dominates: on the independent Fig. 5 fixture ρ₀ is 122 against a noise energy
  of 0.11 at 72 dB and 1.8 at 60 dB, and the noise alone would ask for λ → 0, whose volume is
  50 % farther from the truth than the best λ's). λ is interpolated linearly in log λ against
  log ρ between the path's two values that bracket the target; a target above the path's top
  takes the top.
- Generalized cross-validation, where the noise is unknown: the λ of the path that minimises
  GCV(λ) = m·ρ(λ)/(m − df(λ))², m the data's size and df the solution's degrees of freedom as
  its solver counts them (`SolverSpec.degrees_of_freedom`: the non-zeros for L1, Zou, Hastie
  and Tibshirani 2007; the constant pieces for TV). A solver without a count needs the noise.

`LambdaChoice` records the rule, the chosen λ_rel, δ², the target and the curve (the
reconstruction's summary.json holds it, and lambda.png draws it).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from zcam.config.errors import InputError
from zcam.recon.operator import LinearOperator
from zcam.recon.solvers import SolverResult, SolverSpec

PATH_TOP = 4.0
PATH_POINTS = 8
PLATEAU = 0.05
DISCREPANCY_TAU = 1.5
PATH_SHARE = 4


@dataclass(frozen=True)
class LambdaChoice:
    """What the rule chose, and the curve it chose from."""

    rule: str
    lambda_rel: float
    lambda_rel_path: list[float]
    residual_sq: list[float]
    floor_sq: float
    noise_energy: float | None = None
    target_sq: float | None = None
    gcv: list[float] | None = None
    degrees_of_freedom: list[float] | None = None
    path_iterations: int = 0
    data_size: int = 0
    notes: list[str] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        record: dict[str, Any] = {
            "rule": self.rule,
            "lambda_rel": self.lambda_rel,
            "floor_sq": self.floor_sq,
            "noise_energy": self.noise_energy,
            "target_sq": self.target_sq,
            "tau": DISCREPANCY_TAU if self.rule == "discrepancy" else None,
            "path_iterations": self.path_iterations,
            "curve": {"lambda_rel": self.lambda_rel_path, "residual_sq": self.residual_sq},
            "notes": list(self.notes),
        }
        if self.gcv is not None:
            record["curve"]["gcv"] = self.gcv
            record["curve"]["degrees_of_freedom"] = self.degrees_of_freedom
        return record


def iterations_budget(iterations: int) -> int:
    """The most iterations the rule and the final solve take for a budget of `iterations`."""
    return PATH_POINTS * path_iterations(iterations) + iterations


def path_iterations(iterations: int) -> int:
    return max(iterations // PATH_SHARE, 1)


def noise_energy(
    variance: np.ndarray,
    to_data: Callable[[np.ndarray], np.ndarray],
    *,
    seed: int = 0,
) -> float:
    """E‖T n‖² for frame noise n of per-pixel `variance` (independent, zero mean) and the
    linear map T = `to_data` from frames to the solver's data, by one seeded draw pushed
    through T (its relative error is about √(2/m) for m data values)."""
    rng = np.random.default_rng(seed)
    draw = rng.standard_normal(variance.shape, dtype=np.float32)
    draw *= np.sqrt(np.maximum(variance, 0.0, dtype=np.float32))
    data = to_data(draw)
    return float(np.vdot(data, data))


def _solve(
    spec: SolverSpec,
    op: LinearOperator,
    data: np.ndarray,
    lambda_rel: float,
    iterations: int,
    tol: float,
    start: np.ndarray | None,
    options: dict[str, Any],
) -> SolverResult:
    extra = dict(options)
    if spec.warm_start and start is not None:
        extra["initial"] = start
    return spec.solve(
        op, data, lambda_rel=lambda_rel, max_iterations=iterations, tol=tol, progress=False, **extra
    )


def _misfit_sq(op: LinearOperator, volume: np.ndarray, data: np.ndarray) -> float:
    misfit = op.forward(volume)
    misfit -= data
    return float(np.vdot(misfit, misfit))


def choose_lambda(
    spec: SolverSpec,
    op: LinearOperator,
    data: np.ndarray,
    *,
    iterations: int,
    noise: float | None,
    tol: float = 0.0,
    progress: bool | None = None,
    options: dict[str, Any] | None = None,
) -> tuple[LambdaChoice, SolverResult]:
    """Choose λ_rel for `spec` on (op, data) and solve at it (the module docstring): the
    discrepancy principle with `noise` (E‖n‖² in the data's units), or GCV when it is None.
    Returns the choice and the final solve's result."""
    options = dict(options or {})
    if noise is None and spec.degrees_of_freedom is None:
        raise InputError(
            f"lambda_rel auto: solver {spec.name} has no degrees-of-freedom count for GCV, so it "
            "needs the run's noise (a camera model, or two or more dark frames)"
        )
    per_point = path_iterations(iterations)
    path: list[float] = []
    residuals: list[float] = []
    freedoms: list[float] = []
    start = None
    for k in range(PATH_POINTS):
        lambda_rel = spec.default_lambda_rel * PATH_TOP / 2.0**k
        result = _solve(spec, op, data, lambda_rel, per_point, tol, start, options)
        start = result.volume
        path.append(lambda_rel)
        residuals.append(_misfit_sq(op, result.volume, data))
        if spec.degrees_of_freedom is not None:
            freedoms.append(float(spec.degrees_of_freedom(result.volume)))
        if k and residuals[-1] > (1.0 - PLATEAU) * residuals[-2]:
            break
    del start, result
    floor = residuals[-1]
    common = {
        "lambda_rel_path": path,
        "residual_sq": residuals,
        "floor_sq": floor,
        "path_iterations": per_point * len(path),
        "data_size": int(data.size),
    }
    if noise is not None:
        choice = _discrepancy(path, residuals, floor, noise, common)
    else:
        choice = _gcv(path, residuals, freedoms, int(data.size), common)
    final = _solve(spec, op, data, choice.lambda_rel, iterations, tol, None, options)
    return choice, final


def _discrepancy(
    path: list[float],
    residuals: list[float],
    floor: float,
    noise: float,
    common: dict[str, Any],
) -> LambdaChoice:
    """ρ(λ) = τ²·max(noise, floor), interpolated in log-log between the bracketing values."""
    scale = max(noise, floor)
    target = DISCREPANCY_TAU**2 * scale
    notes = [
        "the model's misfit floor exceeds the noise energy, so δ² is the floor"
        if floor > noise
        else "δ² is the noise energy"
    ]
    above = [k for k, value in enumerate(residuals) if value >= target]
    if not above:
        notes.append("the target lies above the path's top; λ is the path's largest")
        chosen = path[0]
    elif above[-1] == len(path) - 1:
        chosen = path[-1]
    else:
        k = above[-1]
        high, low = math.log(residuals[k]), math.log(residuals[k + 1])
        weight = (math.log(target) - low) / (high - low) if high > low else 1.0
        chosen = math.exp(math.log(path[k + 1]) + weight * math.log(path[k] / path[k + 1]))
    return LambdaChoice(
        rule="discrepancy",
        lambda_rel=chosen,
        noise_energy=noise,
        target_sq=target,
        notes=notes,
        **common,
    )


def _gcv(
    path: list[float],
    residuals: list[float],
    freedoms: list[float],
    size: int,
    common: dict[str, Any],
) -> LambdaChoice:
    """The path's λ of least m·ρ/(m − df)²."""
    scores = [
        size * r / max(size - df, 1.0) ** 2 for r, df in zip(residuals, freedoms, strict=True)
    ]
    best = int(np.argmin(scores))
    return LambdaChoice(
        rule="gcv",
        lambda_rel=path[best],
        gcv=scores,
        degrees_of_freedom=freedoms,
        notes=["the run's noise is unknown (no camera model, fewer than two dark frames)"],
        **common,
    )
