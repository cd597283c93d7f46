"""ADMM with DiffuserCam's splitting (Antipa et al. 2018) for the valid 3D convolution.

The problem is the one the other solvers minimise (`recon.solvers`: its λ convention too),

    ½‖A t − i‖² + λ_abs·R(t),   A t = C H P t,

with P the scene placed at offset 0 on the operator's FFT grid L (`recon.operator`:
L = next_fast_len(N_k) per axis), H the circular convolution with k̄ at L (its spectrum K̂,
complex64, is the operator's own array: nothing is copied) and C the crop to the valid window
(and, for a `PlaneSubset`, to its planes). R is non-negative L1 (‖t‖₁ + ι(t ≥ 0)),
non-negative 3D TV (isotropic, forward differences, Neumann boundary, `recon.solvers`; + ι(t ≥ 0))
or Tikhonov (½‖t‖², no constraint). x lives on the whole grid L, and three splits make every
sub-problem exact:

- v = H x (on L): its update (CᵀC + μ₁I)⁻¹(Cᵀi + μ₁(H x + y₁)) is pointwise, C being a 0/1
  diagonal;
- w = x (on L), with R on w and w = 0 outside the scene (which restores t = P w): the prox of
  λR + ι(support) is pointwise, max(x + y₃ − λ/μ₃, 0) on the scene for L1;
- for TV, u = D x with D the periodic forward differences on L (so DᵀD is diagonal in Fourier,
  |D̂|² = Σ_a 2 − 2cos(2π f_a/L_a)); the penalty is the group norm over the differences whose
  both ends lie in the scene and nothing on the others (those leaving the scene or wrapping
  around), so that with x = P w it is exactly the Neumann TV of the volume; its prox is the
  pointwise group shrinkage;
- then the x-update is Fourier-diagonal:
  x̂ = (μ₁ conj(K̂) FFT(v − y₁) + μ₂ FFT(Dᵀ(u − y₂)) + μ₃ FFT(w − y₃)) / (μ₁|K̂|² + μ₂|D̂|² + μ₃).

Scaled duals y₁, y₂, y₃. Outside the data window v = H x + y₁, so y₁ stays 0 there and is kept
on the window only; likewise y₂ on the penalized differences only (on the scene), and w on the
scene; v − y₁ is H x outside the window and (v − y₁) on it, and Dᵀ(u − y₂) is DᵀD x plus Dᵀ of
a correction on the scene, so an iteration transforms two real arrays at L forward and two back
(x and H x), plus the operator's own pruned forward for the objective.

Penalty parameters. μ₁ weighs the data split against the data term's unit curvature and starts
at 1; μ₃ (and μ₂ for TV) start at ρ·μ₁·m̄ with m̄ = mean|K̂|² = ‖k̄‖² (Parseval) the mean power
of the kernel: in the x-update's filter μ₁|K̂|²/(μ₁|K̂|² + μ₃), frequencies above the mean
power come from the data, those below from w, and everything then scales with the data and the
operator (the iterates are the same for any scaling of either). ρ = 3 for L1 and Tikhonov, 1
for TV (`INITIAL_RELATIVE_PENALTY`), the best of 0.3, 1, 3 and 10 on a small M-sequence problem
(tests/test_admm.py's): a start that far below or above the mean power, 1e-3 or 1e3, took 10 to
100 times as many iterations. They are then adapted by residual balancing (Boyd et al. 2011,
§3.4.1), split by split: every `BALANCE_EVERY` iterations up to `BALANCE_UNTIL` (finitely many
changes keep ADMM's convergence), a parameter doubles when its primal residual exceeds its dual
`BALANCE_RATIO` = 100 times and halves in the opposite case (its scaled dual divided or
multiplied to match). The residuals are in the units of H/√m̄: r₁ = ‖H x − v‖,
s₁ = μ₁‖Hᵀ(v − v_prev)‖/√m̄ (by Parseval, one extra transform on balancing iterations only),
r₃ = √m̄‖x − w‖, s₃ = μ₃‖w − w_prev‖/√m̄, r₂ = √m̄‖D x − u‖, s₂ = μ₂‖u − u_prev‖/√m̄. Boyd's
ratio of 10 halved the parameters every few checks from the mean-power start and slowed
convergence ten-fold there; at 100 it leaves a good start alone (one change at most) and brings
a start 1e3 too large back to the mean power in nine changes (tests/test_admm.py).

Each iteration reports the objective above at t = w restricted to the scene (feasible: t ≥ 0 and
supported on the scene), so its history compares with the other solvers' iteration by
iteration. Every buffer is allocated in `setup` (memory: `SPECS`).
"""

from __future__ import annotations

import math
from enum import StrEnum

import numpy as np
import scipy.fft
import scipy.linalg.blas

from zcam.config.errors import InputError
from zcam.recon.operator import DTYPE, ConvolutionOperator, LinearOperator, PlaneSubset
from zcam.recon.solvers import (
    Callback,
    Method,
    SolverMemory,
    SolverResult,
    SolverSpec,
    StepReport,
    _check_problem,
    _norm,
    _relative,
    constant_pieces,
    nonzeros,
    run,
)

INITIAL_DATA_PENALTY = 1.0
BALANCE_EVERY = 10
BALANCE_UNTIL = 100
BALANCE_RATIO = 100.0
BALANCE_FACTOR = 2.0


class AdmmPenalty(StrEnum):
    """R(t) of the problem ADMM solves."""

    L1 = "l1"
    TV = "tv"
    TIKHONOV = "tikhonov"


def solver_name(penalty: AdmmPenalty) -> str:
    """The registry name: `admm` for L1, `admm-tv`, `admm-tikhonov`."""
    return "admm" if penalty == AdmmPenalty.L1 else f"admm-{penalty.value}"


INITIAL_RELATIVE_PENALTY = {AdmmPenalty.L1: 3.0, AdmmPenalty.TV: 1.0, AdmmPenalty.TIKHONOV: 3.0}
"""μ₃/(μ₁·mean|K̂|²) (and μ₂'s) at the start, per penalty (module docstring)."""


def _rfftn(values: np.ndarray, out: np.ndarray, workers: int) -> None:
    """out = rfftn(values) at values' shape, plane by plane along x, then y and z in place."""
    lx = values.shape[2]
    for z in range(values.shape[0]):
        out[z] = scipy.fft.rfft(values[z], n=lx, axis=1, workers=workers)
    for axis in (1, 0):
        result = scipy.fft.fft(out, axis=axis, overwrite_x=True, workers=workers)
        if not np.shares_memory(result, out):
            out[...] = result


def _irfftn(values: np.ndarray, out: np.ndarray, workers: int) -> None:
    """out = irfftn(values) at out's shape; `values` is overwritten."""
    for axis in (0, 1):
        result = scipy.fft.ifft(values, axis=axis, overwrite_x=True, workers=workers)
        if not np.shares_memory(result, values):
            values[...] = result
    lx = out.shape[2]
    for z in range(out.shape[0]):
        out[z] = scipy.fft.irfft(values[z], n=lx, axis=1, workers=workers, overwrite_x=True)


def _convolution(op: LinearOperator) -> tuple[ConvolutionOperator, list[int]]:
    """The convolution K under `op` and the window planes the data hold (ADMM's C)."""
    if isinstance(op, ConvolutionOperator):
        return op, list(range(op.output_shape[0]))
    if isinstance(op, PlaneSubset) and isinstance(op.operator, ConvolutionOperator):
        return op.operator, [int(p) for p in op.planes]
    raise InputError(
        f"admm: needs the resampled model's convolution (its crop is a diagonal), got "
        f"{type(op).__name__}; use model resampled"
    )


def _difference_spectrum(fft_shape: tuple[int, ...]) -> list[np.ndarray]:
    """|D̂_a|² = 2 − 2cos(2π f/L_a) per axis, shaped to broadcast over the rfft spectrum."""
    lz, ly, lx = fft_shape
    axes = []
    for axis, (length, count) in enumerate(((lz, lz), (ly, ly), (lx, lx // 2 + 1))):
        values = (2.0 - 2.0 * np.cos(2.0 * np.pi * np.arange(count) / length)).astype(DTYPE)
        shape = [1, 1, 1]
        shape[axis] = count
        axes.append(values.reshape(shape))
    return axes


class Admm(Method):
    """ADMM on ½‖A t − i‖² + λ·R(t) with the splitting of the module docstring."""

    def __init__(
        self, op: LinearOperator, data: np.ndarray, lambda_rel: float, penalty: AdmmPenalty
    ) -> None:
        self.convolution, self.planes = _convolution(op)
        self.op, self.data, self.lambda_rel, self.penalty = op, data, lambda_rel, penalty
        self.name = solver_name(penalty)
        self.data_norm = _norm(data)
        self.workers = self.convolution.workers
        self.iteration = 0
        self.balances = 0

    def setup(self) -> None:
        conv, op = self.convolution, self.op
        spectrum = conv._spectrum
        if self.penalty == AdmmPenalty.TIKHONOV:
            self.lambda_abs = self.lambda_rel * op.lipschitz()
        else:
            self.lambda_abs = self.lambda_rel * float(np.abs(op.adjoint(self.data)).max())
        grid, scene = conv.fft_shape, op.input_shape
        self.scene = tuple(slice(0, n) for n in scene)
        self.window = tuple(
            slice(n - 1, n - 1 + o) for n, o in zip(scene, conv.output_shape, strict=True)
        )
        self.q = np.zeros(grid, dtype=DTYPE)
        self.p = np.zeros(grid, dtype=DTYPE)
        self.x = np.zeros(grid, dtype=DTYPE)
        self.y3 = np.zeros(grid, dtype=DTYPE)
        self.a_hat = np.empty(spectrum.shape, dtype=np.complex64)
        self.b_hat = np.empty(spectrum.shape, dtype=np.complex64)
        self.inverse = np.empty(spectrum.shape, dtype=DTYPE)
        self.y1 = np.zeros(op.output_shape, dtype=DTYPE)
        self.data_work = np.empty(op.output_shape, dtype=DTYPE)
        self.ax = np.zeros(op.output_shape, dtype=DTYPE)
        self.w = np.zeros(scene, dtype=DTYPE)
        self.w_step = np.zeros(scene, dtype=DTYPE)
        self.w_change = 0.0
        self.plane_work = np.empty(spectrum.shape[1:], dtype=np.complex64)
        self.inverse_work = np.empty(spectrum.shape[1:], dtype=DTYPE)
        mean_power = self._mean_power()
        self.rms_gain = math.sqrt(mean_power)
        scale = INITIAL_DATA_PENALTY * INITIAL_RELATIVE_PENALTY[self.penalty] * mean_power
        self.mu = {
            "data": INITIAL_DATA_PENALTY,
            "tv": scale if self.penalty == AdmmPenalty.TV else 0.0,
            "support": scale,
        }
        if self.penalty == AdmmPenalty.TV:
            self.differences = _difference_spectrum(grid)
            self.y2 = np.zeros((3, *scene), dtype=DTYPE)
            self.z = np.zeros((3, *scene), dtype=DTYPE)
            self.u = [np.zeros(scene, dtype=DTYPE) for _ in range(3)]
            self.scene_work = np.empty(scene, dtype=DTYPE)
            self.magnitude = np.empty(scene, dtype=DTYPE)
            self.planes_work = np.empty((4, *scene[1:]), dtype=DTYPE)
        self._update_inverse()

    @property
    def volume(self) -> np.ndarray:
        return self.w

    def _mean_power(self) -> float:
        """m̄ = mean|K̂|² over the whole spectrum (= ‖k̄‖², Parseval)."""
        return self._energy(self.convolution._spectrum)

    def _energy(self, spectrum: np.ndarray) -> float:
        """Σ_f |F_f|²/N over the whole spectrum F of a real array on the grid (N points), from
        its rfft half: the array's energy ‖f‖², by Parseval."""
        lx = self.convolution.fft_shape[2]
        weights = np.full(spectrum.shape[2], 2.0)
        weights[0] = 1.0
        if lx % 2 == 0:
            weights[-1] = 1.0
        plane = self.inverse_work
        total = 0.0
        for z in range(spectrum.shape[0]):
            np.abs(spectrum[z], out=plane)
            np.square(plane, out=plane)
            total += float(plane.sum(axis=0, dtype=np.float64) @ weights)
        return total / math.prod(self.convolution.fft_shape)

    def _update_inverse(self) -> None:
        """inverse = 1/(μ₁|K̂|² + μ₂|D̂|² + μ₃), plane by plane."""
        mu = self.mu
        spectrum = self.convolution._spectrum
        for z in range(spectrum.shape[0]):
            plane = self.inverse[z]
            np.abs(spectrum[z], out=plane)
            np.square(plane, out=plane)
            plane *= mu["data"]
            plane += mu["support"]
            if mu["tv"]:
                dz, dy, dx = self.differences
                plane += mu["tv"] * (dz[z] + dy[0] + dx[0])
            np.reciprocal(plane, out=plane)

    def _data_planes(self) -> list[tuple[int, int]]:
        """(data plane, grid plane) pairs: the window's planes that the data hold."""
        first = self.window[0].start
        return [(j, first + plane) for j, plane in enumerate(self.planes)]

    def _window(self, values: np.ndarray, grid_plane: int) -> np.ndarray:
        """The data window of one plane of a grid array (a view)."""
        return values[grid_plane, self.window[1], self.window[2]]

    def _x_update(self, keep_v: bool) -> None:
        """x and H x (into q) from q = v − y₁ and p; with `keep_v`, p ← v before H x replaces
        q (for the dual residual)."""
        spectrum, workers, mu = self.convolution._spectrum, self.workers, self.mu
        _rfftn(self.q, self.a_hat, workers)
        _rfftn(self.p, self.b_hat, workers)
        if keep_v:
            np.copyto(self.p, self.q)
            for j, plane in self._data_planes():
                self._window(self.p, plane)[...] += self.y1[j]
        conjugate = self.plane_work
        weight = mu["tv"] if self.penalty == AdmmPenalty.TV else mu["support"]
        for z in range(spectrum.shape[0]):
            a, b = self.a_hat[z], self.b_hat[z]
            np.conjugate(spectrum[z], out=conjugate)
            a *= conjugate
            a *= mu["data"]
            b *= weight
            a += b
            a *= self.inverse[z]
        np.copyto(self.b_hat, self.a_hat)
        _irfftn(self.b_hat, self.x, workers)
        self.a_hat *= spectrum
        _irfftn(self.a_hat, self.q, workers)

    def _data_update(self, keep_v: bool) -> float:
        """y₁ and v on the window (v into data_work; q = H x outside it, where v = H x);
        with `keep_v`, p ← v − v_prev. Returns r₁."""
        if keep_v:
            np.subtract(self.q, self.p, out=self.p)
        shrink = 1.0 / (1.0 + self.mu["data"])
        total = 0.0
        for j, plane in self._data_planes():
            hx, y1, new = self._window(self.q, plane), self.y1[j], self.ax[j]
            v = self.data_work[j]
            np.add(hx, y1, out=v)
            np.subtract(v, self.data[j], out=new)
            new *= shrink
            np.subtract(y1, new, out=y1)
            total += float(np.vdot(y1, y1))
            if keep_v:
                self._window(self.p, plane)[...] += y1
            np.copyto(y1, new)
            v -= new
        return math.sqrt(total)

    def _support_update(self) -> tuple[float, float]:
        """w (the prox of λR + ι(scene)) and y₃; returns (r₃, s₃) in normalized units."""
        x_scene, y3_scene = self.x[self.scene], self.y3[self.scene]
        centre = self.w_step
        np.add(x_scene, y3_scene, out=centre)
        self.y3 += self.x
        mu = self.mu["support"]
        if self.penalty == AdmmPenalty.L1:
            centre -= np.float32(self.lambda_abs / mu)
            np.maximum(centre, 0.0, out=centre)
        elif self.penalty == AdmmPenalty.TV:
            np.maximum(centre, 0.0, out=centre)
        else:
            centre *= np.float32(mu / (self.lambda_abs + mu))
        y3_scene -= centre
        np.subtract(centre, self.w, out=self.w)
        self.w_change = _norm(self.w)
        dual = mu * self.w_change / self.rms_gain
        self.w, self.w_step = centre, self.w
        np.subtract(x_scene, self.w, out=self.w_step)
        outside = _norm(self.x) ** 2 - _norm(x_scene) ** 2
        primal = self.rms_gain * math.sqrt(max(outside, 0.0) + _norm(self.w_step) ** 2)
        return primal, dual

    def _tv_update(self) -> tuple[float, float]:
        """u (group shrinkage of D x + y₂ on the penalized differences) and y₂; keeps the
        previous y₂ for the correction of Dᵀ(u − y₂). Returns (r₂, s₂), normalized."""
        x, z, y2, u = self.x[self.scene], self.z, self.y2, self.u
        for axis in range(3):
            ahead, behind, last = _shifts(axis)
            np.subtract(x[ahead], x[behind], out=z[axis][behind])
            z[axis][last] = 0.0
            z[axis] += y2[axis]
        magnitude = self.magnitude
        np.einsum("a...,a...->...", z, z, out=magnitude)
        np.sqrt(magnitude, out=magnitude)
        threshold = np.float32(self.lambda_abs / self.mu["tv"])
        if threshold > 0:
            np.maximum(magnitude, threshold, out=magnitude)
            np.divide(threshold, magnitude, out=magnitude)
            np.subtract(1.0, magnitude, out=magnitude)
        else:
            magnitude.fill(1.0)
        dual = primal = 0.0
        work = self.scene_work
        for axis in range(3):
            np.multiply(z[axis], magnitude, out=work)
            np.subtract(work, u[axis], out=u[axis])
            dual += _norm(u[axis]) ** 2
            u[axis], work = work, u[axis]
            z[axis] -= u[axis]
            np.subtract(y2[axis], z[axis], out=work)
            primal += _norm(work) ** 2
        self.scene_work = work
        return self.rms_gain * math.sqrt(primal), self.mu["tv"] * math.sqrt(dual) / self.rms_gain

    def _data_dual_residual(self) -> float:
        """s₁ = μ₁‖Hᵀ(v − v_prev)‖/√m̄, v − v_prev in p, by Parseval."""
        _rfftn(self.p, self.b_hat, self.workers)
        self.b_hat *= self.convolution._spectrum
        return self.mu["data"] * math.sqrt(self._energy(self.b_hat)) / self.rms_gain

    def _balance(self, residuals: dict[str, tuple[float, float]]) -> dict[str, float]:
        """Residual balancing, split by split: the factor each penalty parameter was
        multiplied by (2 where its primal residual exceeds `BALANCE_RATIO` times its dual, ½
        in the opposite case)."""
        factors = {}
        for key, (primal, dual) in residuals.items():
            if primal > BALANCE_RATIO * dual:
                factors[key] = BALANCE_FACTOR
            elif dual > BALANCE_RATIO * primal:
                factors[key] = 1.0 / BALANCE_FACTOR
        for key, factor in factors.items():
            self.mu[key] *= factor
        if factors:
            self.balances += 1
            self._update_inverse()
        return factors

    def _finish(self, factors: dict[str, float]) -> None:
        """Rescale the scaled duals by the balancing factors; q on the window ← v − y₁; p ← the
        next x-update's right-hand side."""
        data_factor = factors.get("data", 1.0)
        if data_factor != 1.0:
            self.y1 /= np.float32(data_factor)
        for j, plane in self._data_planes():
            np.subtract(self.data_work[j], self.y1[j], out=self._window(self.q, plane))
        support_factor = factors.get("support", 1.0)
        if support_factor != 1.0:
            self.y3 /= np.float32(support_factor)
        p = self.p
        if self.penalty != AdmmPenalty.TV:
            np.negative(self.y3, out=p)
            p[self.scene] += self.w
            return
        ratio = np.float32(self.mu["support"] / self.mu["tv"])
        np.multiply(self.y3, -ratio, out=p)
        np.multiply(self.w, ratio, out=self.w_step)
        p[self.scene] += self.w_step
        self._add_laplacian(p)
        self._add_correction(p[self.scene], factors.get("tv", 1.0))

    def _add_laplacian(self, p: np.ndarray) -> None:
        """p += DᵀD x (periodic differences on the grid)."""
        x = self.x
        scipy.linalg.blas.saxpy(x.reshape(-1), p.reshape(-1), a=6.0)
        for axis in range(3):
            ahead, behind, last = _shifts(axis)
            first = [slice(None)] * 3
            first[axis] = slice(0, 1)
            np.subtract(p[behind], x[ahead], out=p[behind])
            np.subtract(p[last], x[tuple(first)], out=p[last])
            np.subtract(p[ahead], x[behind], out=p[ahead])
            np.subtract(p[tuple(first)], x[last], out=p[tuple(first)])

    def _add_correction(self, p_scene: np.ndarray, factor: float) -> None:
        """p += Dᵀδ on the scene, δ = u − y₂ − D x = y₂_prev − (1 + f)·y₂ with y₂ already
        divided by the balancing factor f; then y₂ ← the new y₂."""
        y2, z = self.y2, self.z
        if factor != 1.0:
            self.z /= np.float32(factor)
        for axis in range(3):
            scipy.linalg.blas.saxpy(z[axis].reshape(-1), y2[axis].reshape(-1), a=-(1.0 + factor))
            ahead, behind, _ = _shifts(axis)
            p_scene -= y2[axis]
            np.add(p_scene[ahead], y2[axis][behind], out=p_scene[ahead])
        self.y2, self.z = self.z, self.y2

    def _penalty(self) -> float:
        if self.penalty == AdmmPenalty.L1:
            return float(self.w.sum(dtype=np.float64))
        if self.penalty == AdmmPenalty.TIKHONOV:
            return 0.5 * _norm(self.w) ** 2
        return self._total_variation()

    def _total_variation(self) -> float:
        """TV(w) = Σ |∇w| (forward differences, Neumann), plane by plane."""
        w = self.w
        along_z, along_y, along_x, magnitude = self.planes_work
        total = 0.0
        for z in range(w.shape[0]):
            plane = w[z]
            if z + 1 < w.shape[0]:
                np.subtract(w[z + 1], plane, out=along_z)
            else:
                along_z.fill(0.0)
            np.subtract(plane[1:], plane[:-1], out=along_y[:-1])
            along_y[-1] = 0.0
            np.subtract(plane[:, 1:], plane[:, :-1], out=along_x[:, :-1])
            along_x[:, -1] = 0.0
            np.multiply(along_z, along_z, out=magnitude)
            for component in (along_y, along_x):
                np.multiply(component, component, out=component)
                magnitude += component
            np.sqrt(magnitude, out=magnitude)
            total += float(magnitude.sum(dtype=np.float64))
        return total

    def step(self) -> StepReport:
        self.iteration += 1
        balance = self.iteration % BALANCE_EVERY == 0 and self.iteration <= BALANCE_UNTIL
        self._x_update(keep_v=balance)
        residuals = {"data": (self._data_update(keep_v=balance), 0.0)}
        residuals["support"] = self._support_update()
        if self.penalty == AdmmPenalty.TV:
            residuals["tv"] = self._tv_update()
        factors: dict[str, float] = {}
        if balance:
            residuals["data"] = (residuals["data"][0], self._data_dual_residual())
            factors = self._balance(residuals)
        self._finish(factors)
        self.op.forward(self.w, out=self.ax)
        self.ax -= self.data
        data_term = 0.5 * _norm(self.ax) ** 2
        objective = data_term + self.lambda_abs * self._penalty()
        change = _relative(self.w_change, _norm(self.w))
        return StepReport(objective, _relative(math.sqrt(2.0 * data_term), self.data_norm), change)


def _shifts(axis: int) -> tuple[tuple[slice, ...], tuple[slice, ...], tuple[slice, ...]]:
    """(ahead, behind, last) slices of a 3D array along `axis`: [1:], [:-1] and [-1:]."""
    ahead, behind, last = [slice(None)] * 3, [slice(None)] * 3, [slice(None)] * 3
    ahead[axis], behind[axis], last[axis] = slice(1, None), slice(None, -1), slice(-1, None)
    return tuple(ahead), tuple(behind), tuple(last)


def admm(
    op: LinearOperator,
    data: np.ndarray,
    *,
    lambda_rel: float = 3e-3,
    max_iterations: int = 50,
    tol: float = 1e-6,
    penalty: AdmmPenalty | str = AdmmPenalty.L1,
    callback: Callback | None = None,
    progress: bool | None = None,
) -> SolverResult:
    """ADMM (see the module docstring) for `penalty` l1, tv or tikhonov, with λ_abs as the
    other solvers take it (lambda_rel·‖Aᵀ i‖∞; ·‖A‖² for Tikhonov). `op` is the resampled
    model: a `ConvolutionOperator`, or a `PlaneSubset` of one."""
    data = _check_problem("admm", op, data, lambda_rel)
    if penalty not in {p.value for p in AdmmPenalty}:
        raise InputError(
            f"penalty: expected one of {', '.join(p.value for p in AdmmPenalty)}, got {penalty!r}"
        )
    method = Admm(op, data, lambda_rel, AdmmPenalty(penalty))
    return run(method, max_iterations=max_iterations, tol=tol, callback=callback, progress=progress)


def _admm_with(penalty: AdmmPenalty):
    def solve(op: LinearOperator, data: np.ndarray, **options) -> SolverResult:
        return admm(op, data, penalty=penalty, **options)

    solve.__doc__ = f"`admm` with penalty {penalty.value}."
    return solve


# Memory at the FFT size L: q (v − y₁, then H x), p (the right-hand side, then v − v_prev), x and
# y₃ (float32), the two spectra of the x-update (complex64) and 1/(μ₁|K̂|² + μ₂|D̂|² + μ₃)
# (float32, half a spectrum). Scene: w, its step, the result's copy (TV adds y₂, D x + y₂ and u,
# three components each, a magnitude and a work volume); data: y₁, v on the window, A w and the
# data itself. Time: two forward and two inverse transforms at L and the operator's pruned
# forward (about 2.5 pairs at the paper's size, benchmarks/time_to_solution.py).
SPECS = tuple(
    SolverSpec(
        name=solver_name(penalty),
        solve=_admm_with(penalty),
        summary=f"{description} by ADMM with DiffuserCam's splitting (resampled model)",
        default_lambda_rel=default,
        memory=SolverMemory(scene=scene, data=4, fft_real=4, spectrum=2.5),
        setup_pairs=1 if penalty != AdmmPenalty.TIKHONOV else 6,
        iteration_pairs=2.5,
        models=("resampled",),
        degrees_of_freedom=freedom,
    )
    for penalty, description, default, scene, freedom in (
        (AdmmPenalty.L1, "non-negative L1", 0.003, 3, nonzeros),
        (AdmmPenalty.TV, "non-negative 3D total variation", 0.0003, 14, constant_pieces),
        (AdmmPenalty.TIKHONOV, "Tikhonov (½‖t‖²)", 0.003, 3, None),
    )
)
