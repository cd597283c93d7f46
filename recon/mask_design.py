"""Mask design: the binary (or grey) cells of lowest design cost under the fabrication's limits.

The cost is `zcam.recon.analysis.design_cost`'s Wiener error over the achievable band
(DESIGN.md §3). Two structures:

- separable: two ±1 sequences s (rows, y) and t (columns, x), cells = (1 + s tᵀ)/2, the form
  of the M-sequence masks (mseq-2-N is s = t = 2b − 1); relaxed to s, t ∈ [−1, 1]. Its spectrum
  is K = ½(K[1, 1] + K[s, t]) through `SpectrumModel.pairs`: a few FFTs and one batched product
  per evaluation, the gradient the same again (`SeparableDesign`).
- general: the cells themselves, relaxed to [0, 1]; the spectrum goes through the windowed
  kernel planes (sparse products, growing with the cells per side) and a 3D FFT (fixed by the
  grid) (`GeneralDesign`); benchmarks/design_mask.py times it against the separable form.

The search (`search`), seeded and deterministic:

1. gradient, from each of `starts` grey starting points (`SearchTask.start_point`, seeded):
   rounds of `ROUND_ITERATIONS` L-BFGS iterations on θ, x = c + r·tanh(β·θ) (c, r the
   bounds' centre and half width) with β = 1, 2, 4, … per round, which draws the relaxation
   to the bounds' ends; the objective is C/C_ref + `OPEN_AREA_PENALTY`·(distance of the open
   area outside its bounds)², for `iterations` per start or until a round stops improving;
2. binarize (sign, or threshold ½) and repair: runs (separable) or regions (general) narrower
   than the smallest feature are merged, and features are flipped until the open area is in
   its bounds; the best start is kept (the starts' local optima differ by a few per cent);
3. moves from the best: flips of one feature (k consecutive entries of s or t, or a k × k
   block of cells), ranked by the gradient's first-order change, the `CANDIDATES` best
   feasible ones (the smallest feature and the open-area bounds kept) costed exactly by the
   incremental update K + ΔK (ΔK of the flipped entries alone), the best improving one taken,
   until none improves or `moves` are done.

The state is saved after every round, start and move. Resuming from it continues exactly as
the uninterrupted run: a round restarts L-BFGS from its first iterate, so the sequence of
rounds does not depend on where a run was cut. Grey designs skip the binarization and the
moves. The search runs on a `SpectrumModel` with `SEARCH_NODES` Gauss nodes per σ voxel (costs
within 0.1 % of the kernel's 16-node quadrature at the Fig. 5 size); the report's figures use
the kernel's own quadrature.

A single flip rarely improves a binarized start: the relaxation's optimum sits at a corner of
the box where every flip's first-order change is uphill (its KKT conditions), so the moves
mostly polish; the starts carry the search.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import scipy.optimize

from zcam.config.errors import InputError
from zcam.recon.analysis.design_cost import Band, SpectrumModel
from zcam.recon.masks import max_length_sequence

logger = logging.getLogger(__name__)

SEARCH_NODES = 2
START_AMPLITUDE = 0.3
"""A "random" start is grey: the relaxation's centre plus this much seeded noise (a binary
start is a corner the gradient phase only leaves towards grey, which binarizing undoes)."""
TANH_EDGE = 1e-9
"""How close to a bound x is taken when it is mapped back to θ = artanh(·)/β."""
ROUND_ITERATIONS = 15
OPEN_AREA_PENALTY = 1e3
CANDIDATES = 4
MAX_RANKED = 4096
"""General designs rank this many block flips (of up to one per cell) per move."""
STALL_RTOL = 1e-5
"""A gradient round that lowers the objective by less than this (relative) ends the phase."""


@dataclass(frozen=True)
class Move:
    """Flip `size` entries from `start`: of s (axis 0) or t (axis 1), or a block of cells."""

    axis: int
    start: tuple[int, ...]
    size: int


def _runs(values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(starts, lengths) of the runs of equal values of a 1D array."""
    edges = np.flatnonzero(np.diff(values) != 0) + 1
    starts = np.concatenate([[0], edges])
    return starts, np.diff(np.concatenate([starts, [values.size]]))


def merge_short_runs(values: np.ndarray, feature: int) -> np.ndarray:
    """±1 values whose every run is at least `feature` long: each shorter run, shortest first,
    takes the value of its neighbours (or of its one neighbour at an end)."""
    out = values.copy()
    while True:
        starts, lengths = _runs(out)
        if lengths.size == 1 or lengths.min() >= feature:
            return out
        k = int(np.argmin(lengths))
        out[starts[k] : starts[k] + lengths[k]] *= -1


class SeparableDesign:
    """cells = (1 + s tᵀ)/2 with x = [s, t], s (n_rows,) and t (n_cols,) in [−1, 1]."""

    bounds = (-1.0, 1.0)

    def __init__(self, model: SpectrumModel, band: Band) -> None:
        self.model, self.band = model, band
        self.n_rows, self.n_cols = model.shape
        self.size = self.n_rows + self.n_cols
        ones_rows = model.row_transform(np.ones(self.n_rows))
        ones_cols = model.col_transform(np.ones(self.n_cols))
        self._support = model.planes(ones_rows, ones_cols)
        self._cache: tuple[bytes, np.ndarray, np.ndarray] | None = None

    def split(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return x[: self.n_rows], x[self.n_rows :]

    def cells(self, x: np.ndarray) -> np.ndarray:
        s, t = self.split(x)
        return (1 + np.outer(s, t)) / 2

    def open_area(self, x: np.ndarray) -> tuple[float, np.ndarray]:
        s, t = self.split(x)
        gradient = np.concatenate(
            [
                np.full(self.n_rows, t.mean() / (2 * self.n_rows)),
                np.full(self.n_cols, s.mean() / (2 * self.n_cols)),
            ]
        )
        return float((1 + s.mean() * t.mean()) / 2), gradient

    def _transforms(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        key = x.tobytes()
        if self._cache is None or self._cache[0] != key:
            s, t = self.split(x)
            self._cache = (key, self.model.row_transform(s), self.model.col_transform(t))
        return self._cache[1], self._cache[2]

    def band_values(self, x: np.ndarray) -> np.ndarray:
        rows, cols = self._transforms(x)
        planes = self.model.planes(rows, cols)
        planes += self._support
        planes *= 0.5
        return self.band.values(self.model.spectrum_of_planes(planes))

    def gradient(self, x: np.ndarray, weights: np.ndarray) -> np.ndarray:
        rows, cols = self._transforms(x)
        adjoint = self.model.adjoint_planes(weights, self.band)
        return 0.5 * np.concatenate(
            [self.model.row_gradient(adjoint, cols), self.model.col_gradient(adjoint, rows)]
        )

    def binarize(self, x: np.ndarray) -> np.ndarray:
        return np.where(x >= 0, 1.0, -1.0)

    def ranked_moves(self, x: np.ndarray, gradient: np.ndarray, feature: int) -> list[Move]:
        """Every flip of `feature` consecutive entries of s or t, by first-order change."""
        change = -2 * gradient * x
        window = np.ones(feature)
        moves, predicted = [], []
        for axis, part in ((0, slice(0, self.n_rows)), (1, slice(self.n_rows, self.size))):
            sums = np.convolve(change[part], window, mode="valid")
            moves += [Move(axis, (start,), feature) for start in range(sums.size)]
            predicted.append(sums)
        order = np.argsort(np.concatenate(predicted), kind="stable")
        return [moves[i] for i in order]

    def _slice(self, move: Move) -> slice:
        offset = 0 if move.axis == 0 else self.n_rows
        return slice(offset + move.start[0], offset + move.start[0] + move.size)

    def flipped(self, x: np.ndarray, move: Move) -> np.ndarray:
        out = x.copy()
        out[self._slice(move)] *= -1
        return out

    def delta(self, x: np.ndarray, move: Move) -> np.ndarray:
        """ΔK at the band's points of flipping `move` (x binary)."""
        rows, cols = self._transforms(x)
        change = np.zeros(self.size)
        part = self._slice(move)
        change[part] = -x[part]  # ½·(−2x): the ½ of cells = (1 + s tᵀ)/2
        s, t = self.split(change)
        if move.axis == 0:
            planes = self.model.planes(self.model.row_transform(s), cols)
        else:
            planes = self.model.planes(rows, self.model.col_transform(t))
        return self.band.values(self.model.spectrum_of_planes(planes))

    def feasible(self, x: np.ndarray, feature: int) -> bool:
        s, t = self.split(x)
        return bool(_runs(s)[1].min() >= feature and _runs(t)[1].min() >= feature)

    def repair(self, x: np.ndarray, feature: int) -> np.ndarray:
        s, t = self.split(x)
        return np.concatenate([merge_short_runs(s, feature), merge_short_runs(t, feature)])

    def initial(self, rng: np.random.Generator, start: str) -> np.ndarray:
        """ "mseq": s = t = the M-sequence's signs; "random": START_AMPLITUDE·N(0, 1) (grey)."""
        if start == "mseq":
            return np.concatenate([_mseq_signs(self.n_rows), _mseq_signs(self.n_cols)])
        return START_AMPLITUDE * rng.standard_normal(self.size)


def _mseq_signs(length: int) -> np.ndarray:
    order = round(math.log2(length + 1))
    if 2**order - 1 != length or not 2 <= order <= 16:
        raise InputError(f"start mseq: expected 2^N − 1 cells per side (2 ≤ N ≤ 16), got {length}")
    return 2.0 * max_length_sequence(order) - 1.0


class GeneralDesign:
    """x = the cells (row-major), each in [0, 1]."""

    bounds = (0.0, 1.0)

    def __init__(self, model: SpectrumModel, band: Band) -> None:
        self.model, self.band = model, band
        self.shape = model.shape
        self.size = self.shape[0] * self.shape[1]

    def cells(self, x: np.ndarray) -> np.ndarray:
        return x.reshape(self.shape)

    def open_area(self, x: np.ndarray) -> tuple[float, np.ndarray]:
        return float(x.mean()), np.full(self.size, 1 / self.size)

    def band_values(self, x: np.ndarray) -> np.ndarray:
        return self.band.values(self.model.cells(self.cells(x)))

    def gradient(self, x: np.ndarray, weights: np.ndarray) -> np.ndarray:
        return self.model.cells_gradient(weights, self.band).ravel()

    def binarize(self, x: np.ndarray) -> np.ndarray:
        return np.where(x >= 0.5, 1.0, 0.0)

    def ranked_moves(self, x: np.ndarray, gradient: np.ndarray, feature: int) -> list[Move]:
        """The `MAX_RANKED` flips of a `feature` × `feature` block of lowest first-order change."""
        change = (gradient * (1 - 2 * x)).reshape(self.shape)
        summed = np.zeros((self.shape[0] + 1, self.shape[1] + 1))
        summed[1:, 1:] = change.cumsum(0).cumsum(1)
        k = feature
        blocks = summed[k:, k:] - summed[:-k, k:] - summed[k:, :-k] + summed[:-k, :-k]
        flat = blocks.ravel()
        best = np.argsort(flat, kind="stable")[:MAX_RANKED]
        return [Move(2, divmod(int(i), blocks.shape[1]), k) for i in best]

    def _block(self, move: Move) -> tuple[slice, slice]:
        a, b = move.start
        return slice(a, a + move.size), slice(b, b + move.size)

    def flipped(self, x: np.ndarray, move: Move) -> np.ndarray:
        out = x.copy().reshape(self.shape)
        block = self._block(move)
        out[block] = 1 - out[block]
        return out.ravel()

    def delta(self, x: np.ndarray, move: Move) -> np.ndarray:
        """ΔK at the band's points of flipping the block: one (row, column) pair per block row."""
        rows_slice, cols_slice = self._block(move)
        change = 1 - 2 * self.cells(x)[rows_slice, cols_slice]
        row_hats, col_hats = [], []
        for offset, values in enumerate(change):
            unit = np.zeros(self.shape[0])
            unit[rows_slice.start + offset] = 1.0
            line = np.zeros(self.shape[1])
            line[cols_slice] = values
            row_hats.append(self.model.row_transform(unit))
            col_hats.append(self.model.col_transform(line))
        planes = self.model.planes(
            np.concatenate(row_hats, axis=1), np.concatenate(col_hats, axis=1)
        )
        return self.band.values(self.model.spectrum_of_planes(planes))

    def feasible(self, x: np.ndarray, feature: int) -> bool:
        return feature == 1 or bool(
            np.array_equal(_regularized(self.cells(x), feature), self.cells(x))
        )

    def repair(self, x: np.ndarray, feature: int) -> np.ndarray:
        return x if feature == 1 else _regularized(self.cells(x), feature).ravel()

    def initial(self, rng: np.random.Generator, start: str) -> np.ndarray:
        """ "mseq": the mseq-2-N cells; "random": ½ + START_AMPLITUDE·N(0, 1)/2 (grey)."""
        if start == "mseq":
            s, t = _mseq_signs(self.shape[0]), _mseq_signs(self.shape[1])
            return ((1 + np.outer(s, t)) / 2).ravel()
        return 0.5 + START_AMPLITUDE / 2 * rng.standard_normal(self.size)


def _box_sums(values: np.ndarray, size: int) -> np.ndarray:
    """Sums over every `size` × `size` window inside `values`, shape (rows − size + 1, …)."""
    summed = np.zeros((values.shape[0] + 1, values.shape[1] + 1))
    summed[1:, 1:] = values.cumsum(0).cumsum(1)
    k = size
    return summed[k:, k:] - summed[:-k, k:] - summed[k:, :-k] + summed[:-k, :-k]


def _covered(kind: np.ndarray, size: int) -> np.ndarray:
    """The cells of `kind` (bool) that lie in some `size` × `size` square all of `kind`."""
    squares = (_box_sums(kind.astype(np.float64), size) >= size * size - 0.5).astype(np.float64)
    padded = np.pad(squares, size - 1)
    return _box_sums(padded, size) > 0.5


def _regular(cells: np.ndarray, feature: int) -> bool:
    """Every open and every closed cell lies in a `feature` × `feature` square of its kind."""
    open_cells = cells > 0.5
    return bool(
        _covered(open_cells, feature)[open_cells].all()
        and _covered(~open_cells, feature)[~open_cells].all()
    )


REGULARIZE_ROUNDS = 8


def _regularized(cells: np.ndarray, feature: int) -> np.ndarray:
    """The cells opened, then closed, by a `feature` × `feature` square, repeated (a closing
    can leave a thin open cell) up to `REGULARIZE_ROUNDS` times until `_regular`; failing
    that, each aligned `feature`-block takes its majority value (the last partial block of a
    row or column that of its neighbour), which is regular by construction."""
    current = cells > 0.5
    for _ in range(REGULARIZE_ROUNDS):
        if _regular(current, feature):
            return current.astype(np.float64)
        current = ~_covered(~_covered(current, feature), feature)
    if _regular(current, feature):
        return current.astype(np.float64)
    rows, cols = cells.shape
    block_rows = np.minimum(np.arange(rows) // feature, rows // feature - 1)
    block_cols = np.minimum(np.arange(cols) // feature, cols // feature - 1)
    share = np.zeros((rows // feature, cols // feature))
    np.add.at(share, (block_rows[:, None], block_cols[None, :]), cells - 0.5)
    return (share > 0)[block_rows[:, None], block_cols[None, :]].astype(np.float64)


CostFunction = Callable[[np.ndarray], tuple[float, np.ndarray]]
"""Band values ↦ (cost, ∂C/∂K̄ at the band's points)."""


@dataclass
class SearchState:
    """Where a search stands; enough to resume it exactly.

    phase: "gradient", "moves" or "done". start: the start the gradient phase is at (of
    `SearchTask.starts`); x: its variables and iterations its gradient iterations so far.
    best_x, best_cost: the best start finished so far (binarized for a binary design).
    reference_cost: the first start's cost (the gradient objective is C/C_ref). cost: at x.
    moves: moves done. history: one record per gradient iteration and per move (phase, start,
    step, cost, open_area, evaluations, seconds). evaluations: cost evaluations so far;
    elapsed_s: time spent searching (over every session).
    """

    phase: str
    x: np.ndarray
    reference_cost: float
    cost: float
    start: int = 0
    iterations: int = 0
    best_x: np.ndarray | None = None
    best_cost: float = math.inf
    moves: int = 0
    evaluations: int = 0
    elapsed_s: float = 0.0
    history: list[dict[str, Any]] = field(default_factory=list)

    def record(self, step: int, open_area: float, seconds: float) -> None:
        self.history.append(
            {
                "phase": self.phase,
                "start": self.start,
                "step": step,
                "cost": self.cost,
                "open_area": open_area,
                "evaluations": self.evaluations,
                "seconds": seconds,
            }
        )


@dataclass(frozen=True)
class SearchTask:
    """What `search` optimizes: a parametrization, its cost, the limits and the budget.

    start_point(k): the variables the k-th of `starts` starts from. iterations: gradient
    iterations per start; moves: at most. baseline: a mask's name and cost that progress
    lines compare the cost with.
    """

    design: SeparableDesign | GeneralDesign
    cost: CostFunction
    open_area: tuple[float, float]
    feature: int
    binary: bool
    iterations: int
    moves: int
    start_point: Callable[[int], np.ndarray]
    starts: int = 1
    baseline: tuple[str, float] | None = None

    def describe(self, cost: float, start: float) -> str:
        """`cost` as progress prints it: against the baseline, else against the first start."""
        if self.baseline is not None:
            return f"cost {cost:.6g} ({cost / self.baseline[1]:.4f} × {self.baseline[0]}'s)"
        return f"cost {cost:.6g} ({cost / start:.4f} × the start's)"


def _at(task: SearchTask, x0: np.ndarray) -> tuple[np.ndarray, float]:
    x = np.clip(np.asarray(x0, np.float64), *task.design.bounds)
    return x, task.cost(task.design.band_values(x))[0]


def start_state(task: SearchTask) -> SearchState:
    """The state before the first iteration, at the first start point."""
    x, cost = _at(task, task.start_point(0))
    state = SearchState("gradient", x, reference_cost=cost, cost=cost, evaluations=1)
    state.record(0, task.design.open_area(x)[0], 0.0)
    return state


def _outside(area: float, bounds: tuple[float, float]) -> float:
    """Signed distance of `area` outside [lo, hi] (0 inside)."""
    lo, hi = bounds
    return area - hi if area > hi else (area - lo if area < lo else 0.0)


def search(
    task: SearchTask,
    state: SearchState,
    *,
    on_state: Callable[[SearchState], None] | None = None,
    progress: Callable[[str], None] | None = None,
) -> SearchState:
    """Continue `state` to the end: per start, gradient rounds and binarization; then moves
    from the best start (module docstring).

    `on_state` is called with the state after every round, start and move (to save it);
    `progress` with one line of text at the same points (also logged at INFO).
    """
    started, base_s = time.perf_counter(), state.elapsed_s

    def clock() -> float:
        return base_s + time.perf_counter() - started

    def report(message: str) -> None:
        logger.info(message)
        if progress is not None:
            progress(message)

    def checkpoint() -> None:
        state.elapsed_s = clock()
        if on_state is not None:
            on_state(state)

    while state.phase == "gradient":
        _gradient_phase(task, state, checkpoint, report, clock)
        if task.binary:
            _binarize(task, state)
        report(
            f"start {state.start + 1}/{task.starts}"
            f"{' binarized' if task.binary else ''}: {task.describe(state.cost, state.reference_cost)}"
        )
        if state.cost < state.best_cost:
            state.best_x, state.best_cost = state.x.copy(), state.cost
        if state.start + 1 < task.starts:
            state.start += 1
            state.iterations = 0
            state.x, state.cost = _at(task, task.start_point(state.start))
            state.evaluations += 1
        else:
            assert state.best_x is not None  # every start ends with a cost below inf
            state.x, state.cost = state.best_x, state.best_cost
            state.phase = "moves" if task.binary else "done"
            state.record(state.moves, task.design.open_area(state.x)[0], clock())
        checkpoint()
    if state.phase == "moves":
        _move_phase(task, state, checkpoint, report, clock)
        state.phase = "done"
        checkpoint()
    return state


def _gradient_phase(task: SearchTask, state: SearchState, checkpoint, report, clock) -> None:
    """Rounds of L-BFGS on θ with x = c + r·tanh(β·θ) (c, r: the bounds' centre and half
    width), β = 2^round: the relaxation, drawn towards the bounds' ends round by round."""
    design, reference = task.design, state.reference_cost
    lo, hi = design.bounds
    centre, half = (lo + hi) / 2, (hi - lo) / 2
    last: dict[str, float] = {}

    while state.iterations < task.iterations:
        beta = 2.0 ** (state.iterations // ROUND_ITERATIONS)

        def variables(theta: np.ndarray, beta: float = beta) -> np.ndarray:
            return centre + half * np.tanh(beta * theta)

        def objective(theta: np.ndarray, beta: float = beta) -> tuple[float, np.ndarray]:
            x = variables(theta)
            cost, weights = task.cost(design.band_values(x))
            state.evaluations += 1
            area, area_gradient = design.open_area(x)
            excess = _outside(area, task.open_area)
            last.update(cost=cost, area=area)
            value = cost / reference + OPEN_AREA_PENALTY * excess**2
            gradient = design.gradient(x, weights) / reference
            gradient += 2 * OPEN_AREA_PENALTY * excess * area_gradient
            slope = half * beta * (1 - ((x - centre) / half) ** 2)
            return value, gradient * slope

        def on_iteration(intermediate_result: scipy.optimize.OptimizeResult) -> None:
            state.iterations += 1
            state.cost = last["cost"]
            state.record(state.iterations, last["area"], clock())

        inside = np.clip((state.x - centre) / half, -1 + TANH_EDGE, 1 - TANH_EDGE)
        theta = np.arctanh(inside) / beta
        before = objective(theta)[0]
        budget = min(ROUND_ITERATIONS, task.iterations - state.iterations)
        result = scipy.optimize.minimize(
            objective,
            theta,
            jac=True,
            method="L-BFGS-B",
            callback=on_iteration,
            options={"maxiter": budget, "ftol": 1e-15, "gtol": 1e-15},
        )
        state.x = variables(np.asarray(result.x, np.float64))
        state.cost, _ = task.cost(design.band_values(state.x))
        state.evaluations += 1
        report(
            f"gradient iteration {state.iterations}/{task.iterations} (β {beta:g}): "
            f"{task.describe(state.cost, reference)}, open area {design.open_area(state.x)[0]:.3f}"
        )
        checkpoint()
        if result.nit < budget or before - float(result.fun) < STALL_RTOL * abs(before):
            break


def _feasible(task: SearchTask, x: np.ndarray) -> bool:
    area = task.design.open_area(x)[0]
    return _outside(area, task.open_area) == 0.0 and task.design.feasible(x, task.feature)


def _binarize(task: SearchTask, state: SearchState) -> None:
    """Binarize, repair to the smallest feature, then flip features until the open area fits."""
    design = task.design
    x = design.repair(design.binarize(state.x), task.feature)
    values = design.band_values(x)
    cost, weights = task.cost(values)
    state.evaluations += 1
    while _outside(design.open_area(x)[0], task.open_area) != 0.0:
        excess = _outside(design.open_area(x)[0], task.open_area)
        gradient = design.gradient(x, weights)
        for move in design.ranked_moves(x, gradient, task.feature):
            candidate = design.flipped(x, move)
            towards = abs(_outside(design.open_area(candidate)[0], task.open_area)) < abs(excess)
            if towards and design.feasible(candidate, task.feature):
                values = values + design.delta(x, move)
                x = candidate
                break
        else:
            raise InputError(
                f"open_area: no flip of a {task.feature}-cell feature brings the open area "
                f"{design.open_area(x)[0]:.3f} into [{task.open_area[0]}, {task.open_area[1]}]"
            )
        cost, weights = task.cost(values)
        state.evaluations += 1
    state.x, state.cost = x, cost


def _move_phase(task: SearchTask, state: SearchState, checkpoint, report, clock) -> None:
    design = task.design
    x = state.x
    values = design.band_values(x)
    cost, weights = task.cost(values)
    state.evaluations += 1
    while state.moves < task.moves:
        gradient = design.gradient(x, weights)
        best: tuple[float, Move, np.ndarray] | None = None
        tried = 0
        for move in design.ranked_moves(x, gradient, task.feature):
            if tried == CANDIDATES:
                break
            candidate = design.flipped(x, move)
            if not _feasible(task, candidate):
                continue
            tried += 1
            change = design.delta(x, move)
            trial, _ = task.cost(values + change)
            state.evaluations += 1
            if trial < cost and (best is None or trial < best[0]):
                best = (trial, move, change)
        if best is None:
            report(f"moves: no improving flip among the {tried} best candidates; done")
            break
        trial, move, change = best
        x = design.flipped(x, move)
        values = values + change
        cost, weights = task.cost(values)
        state.evaluations += 1
        state.x, state.cost = x, cost
        state.moves += 1
        state.record(state.moves, design.open_area(x)[0], clock())
        report(
            f"move {state.moves}/{task.moves}: flip {move.size} at {move.start} "
            f"({'rows' if move.axis == 0 else 'columns' if move.axis == 1 else 'cells'}), "
            f"{task.describe(cost, state.reference_cost)}"
        )
        checkpoint()
