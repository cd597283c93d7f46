"""From calibrated frames to a scene volume: the model path, the kernel, the solver.

Inputs are arrays: raw frames (N, H, W) taken at calibrated true gaps D_k (mm) with drift
(dx_k, dy_k) pixels (conventions of `recon.resample`), and the mask — the ideal one, or one
derived from a measured point-source frame (`psf_mask`).

Two model paths (`ModelPath`, DESIGN.md §3):
- `resampled`: the frames are resampled into i_t(p̃, d̃) (`recon.resample`) and the operator is
  the 3D convolution K;
- `sensor`: the raw frames are the data and the operator is P ∘ K (`recon.sensor_model`), so
  nothing is interpolated.

`planes` selects a subset of the frames (the static-sensor case, A_static = S_z ∘ A): indices
into the stack, or "all", or "farthest".

The scene grid spans [depth_near, depth_far] with the measurement's pitches (`recon.grids`).
Laterally it is the measurement's extent widened by `scene_margin` voxels on each side, or by the
margin of a named field (`SceneField`, DESIGN.md §3 "Scene extent"). A point at x̃ casts the
mask's open cells, half-width R, over p̃ ∈ x̃ ± S with S = R·(1/D + 1/z), centred on x̃:

- "auto" (the default): every point whose shadow covers the measurement's centre at every gap
  and every depth of the scene, so that each frame sees at least half of the measurement lit
  by it along each axis: x̃ within ±S_min of the centre, S_min = R·(1/D_max + 1/z_max), or the
  measurement's own extent where that is wider; the margin is
  max(0, ⌊S_min/δ − (N − 1)/2⌋) per axis (`auto_scene_margin`). A point beyond it lights less
  than half of the measurement at the far gaps, and only a sliver of it near the field's edge.
- "full": every point whose shadow reaches the measurement at some gap, ⌈S_max/δ⌉ a side with
  S_max = R·(1/D_min + 1/z_min) (`full_scene_margin`). Its outer points are seen through a
  sliver of their shadow on the nearest frames only, and it costs: at the README's example
  (mseq-2-8 at 0.03 mm, 114×171 pixels, gaps and depths 5–10 mm) the full field is 200 voxels
  a side (a 508×569 scene against 108×169, FFT size 125×625×750 against 125×216×360: about
  6.5× the time per iteration of 0, 5.7× the whole reconstruction), "auto" 45 and 15 (198×199,
  FFT size 125×320×375: about 1.35× per iteration, 1.3× in all; benchmarks/scene_margin.py on
  a loaded 2-core machine, DESIGN.md §3).

The solver's λ is relative (`recon.solvers`).

Planning (`plan_problem`) computes the grids, the kernel shape and the FFT size L from the
geometry alone; `estimate_resources` turns a plan into the peak memory and the time it will take
(`ResourceEstimate`) before anything large is allocated.
"""

from __future__ import annotations

import hashlib
import math
import time
from collections import OrderedDict
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Literal

import numpy as np
import scipy.fft
import scipy.ndimage as ndi
import scipy.sparse

from zcam.config.errors import InputError
from zcam.config.recon import AUTO, DEFAULT_SOLVER
from zcam.recon.grids import KernelGrid, MeasurementGrid, SceneGrid
from zcam.recon.masks import Mask
from zcam.recon.operator import (
    ConvolutionOperator,
    LinearOperator,
    PlaneSubset,
    fft_shape,
    lanczos_basis_size,
)
from zcam.recon.registry import solver_spec
from zcam.recon.regularization_choice import LambdaChoice, choose_lambda
from zcam.recon.resample import SensorWindow, largest_inside_grid, resample_stack
from zcam.recon.sensor_model import PixelFootprint, sensor_exact_operator
from zcam.recon.solvers import DEFLATED_RANK, SolverResult


class ModelPath(StrEnum):
    """Which forward model the data is compared with."""

    RESAMPLED = "resampled"
    SENSOR = "sensor"


@dataclass(frozen=True)
class StackGeometry:
    """Calibrated geometry of a stack: true gap and drift per frame, and the pixel pitch."""

    gaps_mm: np.ndarray
    drift_px: np.ndarray
    pixel_pitch_mm: float

    @classmethod
    def ideal(cls, gaps_mm: np.ndarray, pixel_pitch_mm: float) -> StackGeometry:
        """Exact gaps, no drift."""
        gaps_mm = np.asarray(gaps_mm, dtype=np.float64)
        return cls(gaps_mm, np.zeros((gaps_mm.size, 2)), pixel_pitch_mm)


@dataclass
class Problem:
    """An assembled inverse problem: operator, data, and the grids they live on."""

    operator: LinearOperator
    data: np.ndarray
    measurement: MeasurementGrid
    scene: SceneGrid
    model: ModelPath
    planes: list[int]
    timings_s: dict[str, float] = field(default_factory=dict)
    plan: ProblemPlan | None = None
    footprint: PixelFootprint | None = None

    def data_of(self, frames: np.ndarray, geometry: StackGeometry) -> np.ndarray:
        """What this problem makes of `frames` (the sensor model's masked frames, or the
        resampled planes): the same linear map as its data, for frames of noise, say."""
        if self.plan is None:
            raise InputError("Problem.data_of: the problem was not built from a plan")
        return problem_data(frames, geometry, self.plan, self.footprint)


@dataclass
class Solution:
    """A solved problem: the volume on `problem.scene` and the solver's record."""

    problem: Problem
    result: SolverResult
    lambda_choice: LambdaChoice | None = None
    """How λ was chosen, for `lambda_rel="auto"`."""

    @property
    def volume(self) -> np.ndarray:
        return self.result.volume


def select_planes(planes: str | list[int], gaps_mm: np.ndarray) -> list[int]:
    """Frame indices from "all", "farthest", or a list (or "i,j,k") of indices."""
    n = len(gaps_mm)
    if isinstance(planes, str):
        text = planes.strip().lower()
        if text == "all":
            return list(range(n))
        if text == "farthest":
            return [int(np.argmax(gaps_mm))]
        try:
            planes = [int(p) for p in text.split(",") if p.strip()]
        except ValueError:
            raise InputError(
                f"planes: expected all, farthest or indices like 0,31,63, got {planes!r}"
            ) from None
    chosen = sorted(set(int(p) for p in planes))
    if not chosen or chosen[0] < 0 or chosen[-1] >= n:
        raise InputError(f"planes: expected indices in 0…{n - 1}, got {planes}")
    return chosen


def _check_frames(frames: np.ndarray, geometry: StackGeometry) -> np.ndarray:
    frames = np.asarray(frames)
    if frames.ndim != 3:
        raise InputError(f"frames: expected a stack (N, H, W), got shape {frames.shape}")
    if len(geometry.gaps_mm) != frames.shape[0]:
        raise InputError(
            f"gaps_mm: expected {frames.shape[0]} gaps (one per frame), got {len(geometry.gaps_mm)}"
        )
    if not np.all(np.isfinite(frames)):
        raise InputError("frames: the data contain NaN or infinite values")
    return frames.astype(np.float32, copy=False)


SceneField = Literal["auto", "full"]
"""The named scene fields: "auto" (well constrained, the default) and "full" (see the module
docstring)."""
SceneMargin = SceneField | int
SCENE_FIELDS: tuple[SceneField, ...] = ("auto", "full")


def open_half_extent_mm(mask: Mask) -> tuple[float, float]:
    """(R_y, R_x): the farthest edge of an open cell from the axis, per axis, in mm."""
    extents = []
    for axis, n in ((1, mask.shape[0]), (0, mask.shape[1])):
        open_index = np.nonzero(np.any(mask.cells != 0, axis=axis))[0]
        if open_index.size == 0:
            extents.append(0.0)
            continue
        extents.append(float((np.max(np.abs(open_index - (n - 1) / 2)) + 0.5) * mask.pitch_mm))
    return extents[0], extents[1]


def shadow_half_width_voxels(
    mask: Mask, measurement: MeasurementGrid, gap_mm: float, depth_mm: float
) -> tuple[float, float]:
    """(S_y, S_x) in voxels: the half-width R·(1/D + 1/z) of a point's shadow in p̃ at gap D
    and depth z, per axis, over the grid pitch δ."""
    reach = 1.0 / gap_mm + 1.0 / depth_mm
    pitch = measurement.p_tilde_x.step
    radius_y, radius_x = open_half_extent_mm(mask)
    return radius_y * reach / pitch, radius_x * reach / pitch


def full_scene_margin(
    mask: Mask, measurement: MeasurementGrid, depth_near_mm: float
) -> tuple[int, int]:
    """Voxels per side (y, x) that hold every point whose shadow reaches the measurement grid
    at some gap: ⌈R·(1/D_min + 1/z_min)/δ⌉ (see the module docstring)."""
    widths = shadow_half_width_voxels(
        mask, measurement, float(measurement.gaps_mm.min()), depth_near_mm
    )
    return math.ceil(widths[0] - 1e-9), math.ceil(widths[1] - 1e-9)


def auto_scene_margin(
    mask: Mask, measurement: MeasurementGrid, depth_far_mm: float
) -> tuple[int, int]:
    """Voxels per side (y, x) that hold every point whose shadow covers the measurement's centre
    at every gap and depth: max(0, ⌊R·(1/D_max + 1/z_max)/δ − (N − 1)/2⌋) (see the module
    docstring)."""
    widths = shadow_half_width_voxels(
        mask, measurement, float(measurement.gaps_mm.max()), depth_far_mm
    )
    rows, cols = measurement.shape[1:]
    return (
        max(0, math.floor(widths[0] - (rows - 1) / 2 + 1e-9)),
        max(0, math.floor(widths[1] - (cols - 1) / 2 + 1e-9)),
    )


def scene_margins(
    mask: Mask,
    measurement: MeasurementGrid,
    depth_range_mm: tuple[float, float],
    margin: SceneMargin,
) -> tuple[int, int]:
    """Voxels per side (y, x) of `margin`: a named field's, or the number on both axes."""
    if margin == "auto":
        return auto_scene_margin(mask, measurement, depth_range_mm[1])
    if margin == "full":
        return full_scene_margin(mask, measurement, depth_range_mm[0])
    if isinstance(margin, int) and not isinstance(margin, bool) and margin >= 0:
        return margin, margin
    raise InputError(f"scene_margin: expected auto, full or a whole number ≥ 0, got {margin!r}")


def margined_lateral_shape(
    mask: Mask,
    measurement: MeasurementGrid,
    depth_range_mm: tuple[float, float],
    margin: SceneMargin,
) -> tuple[int, int]:
    """The measurement's lateral shape widened by `scene_margins` voxels a side."""
    margins = scene_margins(mask, measurement, depth_range_mm, margin)
    rows, cols = measurement.shape[1:]
    return rows + 2 * margins[0], cols + 2 * margins[1]


@dataclass(frozen=True)
class ProblemPlan:
    """What a problem will be, from the geometry alone: grids, kernel shape, FFT size L."""

    measurement: MeasurementGrid
    scene: SceneGrid
    model: ModelPath
    planes: list[int]
    frame_shape: tuple[int, int]
    n_frames: int
    grid_planes: list[int] | None
    """The measurement planes kept for a subset of frames on the resampled path, else None."""

    @property
    def kernel_shape(self) -> tuple[int, int, int]:
        return KernelGrid.for_grids(self.measurement, self.scene).shape

    @property
    def fft_shape(self) -> tuple[int, ...]:
        return fft_shape(self.kernel_shape)

    @property
    def data_shape(self) -> tuple[int, int, int]:
        """The solver's data: raw frames (sensor model) or resampled planes."""
        if self.model == ModelPath.SENSOR:
            return (len(self.planes), *self.frame_shape)
        if self.grid_planes is None:
            return self.measurement.shape
        return (len(self.grid_planes), *self.measurement.shape[1:])


def plan_problem(
    geometry: StackGeometry,
    frame_shape: tuple[int, int],
    mask: Mask,
    *,
    depth_near_mm: float,
    depth_far_mm: float,
    model: ModelPath = ModelPath.RESAMPLED,
    planes: str | list[int] = "all",
    scene_lateral_shape: tuple[int, int] | None = None,
    scene_margin: SceneMargin = 0,
    off_axis: bool = False,
) -> ProblemPlan:
    """The grids of the problem `build_problem` would assemble, without any large array.

    `scene_lateral_shape` wins over `scene_margin`; `off_axis` centres the grid on the p̃ range
    the frames share (a region of interest off the sensor's centre).
    """
    chosen = select_planes(planes, geometry.gaps_mm)
    grid = largest_inside_grid(
        geometry.gaps_mm,
        geometry.pixel_pitch_mm,
        frame_shape,
        geometry.drift_px,
        centre="common" if off_axis else "axis",
    )
    lateral = scene_lateral_shape or margined_lateral_shape(
        mask, grid, (depth_near_mm, depth_far_mm), scene_margin
    )
    scene = SceneGrid.for_measurement(grid, depth_near_mm, depth_far_mm, lateral)
    subset = ModelPath(model) == ModelPath.RESAMPLED and len(chosen) < len(geometry.gaps_mm)
    return ProblemPlan(
        grid,
        scene,
        ModelPath(model),
        chosen,
        (int(frame_shape[0]), int(frame_shape[1])),
        len(geometry.gaps_mm),
        _grid_planes(grid, np.asarray(geometry.gaps_mm)[chosen]) if subset else None,
    )


def window_geometry(
    geometry: StackGeometry, frame_shape: tuple[int, int], window: SensorWindow
) -> StackGeometry:
    """The geometry of frames seen through `window`: binned pitch, drift plus window offset."""
    if window.is_identity:
        return geometry
    return StackGeometry(
        geometry.gaps_mm,
        window.drift_px(geometry.drift_px, frame_shape),
        geometry.pixel_pitch_mm * window.binning,
    )


def build_problem(
    frames: np.ndarray,
    geometry: StackGeometry,
    mask: Mask,
    *,
    depth_near_mm: float,
    depth_far_mm: float,
    model: ModelPath = ModelPath.RESAMPLED,
    planes: str | list[int] = "all",
    scene_lateral_shape: tuple[int, int] | None = None,
    scene_margin: SceneMargin = 0,
    off_axis: bool = False,
    workers: int | None = None,
) -> Problem:
    """Assemble the operator and the data for one stack (grids as `plan_problem`)."""
    frames = _check_frames(frames, geometry)
    plan = plan_problem(
        geometry,
        frames.shape[1:],
        mask,
        depth_near_mm=depth_near_mm,
        depth_far_mm=depth_far_mm,
        model=model,
        planes=planes,
        scene_lateral_shape=scene_lateral_shape,
        scene_margin=scene_margin,
        off_axis=off_axis,
    )
    return problem_from_plan(frames, geometry, mask, plan, workers=workers)


def model_operator(
    plan: ProblemPlan,
    geometry: StackGeometry,
    convolution: ConvolutionOperator,
) -> tuple[LinearOperator, PixelFootprint | None]:
    """The operator of `plan` on `convolution` K: P∘K (sensor; with P), K or S_z∘K."""
    if plan.model == ModelPath.SENSOR:
        chosen = plan.planes
        return sensor_exact_operator(
            convolution,
            plan.measurement,
            geometry.gaps_mm[chosen],
            geometry.pixel_pitch_mm,
            plan.frame_shape,
            geometry.drift_px[chosen],
        )
    if plan.grid_planes is None:
        return convolution, None
    return PlaneSubset(convolution, plan.grid_planes), None


class OperatorCache:
    """Operators kept across problems in one process (a sweep's worker): the convolution K per
    mask and grids, and the model operator (with its cached eigenpairs) per K, model and frame
    geometry. At most `size` of each, the least recently used dropped. Not thread-safe: one per
    thread."""

    def __init__(self, size: int = 2) -> None:
        self.size = size
        self._convolutions: OrderedDict[tuple[object, ...], ConvolutionOperator] = OrderedDict()
        self._models: OrderedDict[
            tuple[object, ...], tuple[LinearOperator, PixelFootprint | None]
        ] = OrderedDict()
        self.builds = 0

    @staticmethod
    def _mask_key(mask: Mask) -> tuple[object, ...]:
        cells = np.ascontiguousarray(mask.cells)
        return (mask.pitch_mm, cells.shape, hashlib.sha256(cells.tobytes()).hexdigest())

    def _remember(self, store: OrderedDict, key: tuple[object, ...], value: object) -> None:
        store[key] = value
        store.move_to_end(key)
        while len(store) > self.size:
            store.popitem(last=False)

    def convolution(
        self, mask: Mask, plan: ProblemPlan, workers: int | None
    ) -> ConvolutionOperator:
        key = (self._mask_key(mask), plan.measurement, plan.scene, workers)
        if key in self._convolutions:
            self._convolutions.move_to_end(key)
            return self._convolutions[key]
        convolution = ConvolutionOperator.for_model(
            mask, plan.measurement, plan.scene, falloff=True, workers=workers
        )
        self.builds += 1
        self._remember(self._convolutions, key, convolution)
        return convolution

    def model(
        self, mask: Mask, plan: ProblemPlan, geometry: StackGeometry, workers: int | None
    ) -> tuple[LinearOperator, PixelFootprint | None]:
        key = (
            self._mask_key(mask),
            plan.measurement,
            plan.scene,
            plan.model,
            tuple(plan.planes),
            tuple(plan.grid_planes or ()),
            plan.frame_shape,
            geometry.gaps_mm.tobytes(),
            geometry.drift_px.tobytes(),
            geometry.pixel_pitch_mm,
            workers,
        )
        if key in self._models:
            self._models.move_to_end(key)
            return self._models[key]
        built = model_operator(plan, geometry, self.convolution(mask, plan, workers))
        self._remember(self._models, key, built)
        return built


def problem_from_plan(
    frames: np.ndarray,
    geometry: StackGeometry,
    mask: Mask,
    plan: ProblemPlan,
    *,
    workers: int | None = None,
    cache: OperatorCache | None = None,
) -> Problem:
    """The problem of `plan` for these frames; `cache` reuses operators built for the same mask,
    grids and geometry (a sweep's worker keeps one)."""
    frames = _check_frames(frames, geometry)
    timings: dict[str, float] = {}
    start = time.perf_counter()
    if cache is None:
        convolution = ConvolutionOperator.for_model(
            mask, plan.measurement, plan.scene, falloff=True, workers=workers
        )
        operator, footprint = model_operator(plan, geometry, convolution)
    else:
        operator, footprint = cache.model(mask, plan, geometry, workers)
    timings["kernel_s"] = time.perf_counter() - start
    start = time.perf_counter()
    data = problem_data(frames, geometry, plan, footprint)
    timings["data_s"] = time.perf_counter() - start
    return Problem(
        operator,
        data,
        plan.measurement,
        plan.scene,
        plan.model,
        plan.planes,
        timings,
        plan,
        footprint,
    )


def problem_data(
    frames: np.ndarray,
    geometry: StackGeometry,
    plan: ProblemPlan,
    footprint: PixelFootprint | None,
) -> np.ndarray:
    """The solver's data from the frames: masked by the pixel footprint (sensor model), or
    resampled onto the measurement grid (and its planes for a subset)."""
    if footprint is not None:
        return footprint.mask_frames(frames[plan.planes])
    resampled, _ = resample_stack(
        frames, geometry.gaps_mm, geometry.pixel_pitch_mm, plan.measurement, geometry.drift_px
    )
    if plan.grid_planes is None:
        return resampled
    return np.ascontiguousarray(resampled[plan.grid_planes])


def _grid_planes(grid: MeasurementGrid, gaps_mm: np.ndarray) -> list[int]:
    """The grid planes nearest to the chosen frames' gaps (one each)."""
    index = np.rint((-1.0 / np.asarray(gaps_mm) - grid.d_tilde.start) / grid.d_tilde.step).astype(
        int
    )
    return sorted(set(np.clip(index, 0, grid.d_tilde.count - 1).tolist()))


def solve_problem(
    problem: Problem,
    *,
    solver: str = DEFAULT_SOLVER,
    lambda_rel: float | str = 0.003,
    iterations: int = 50,
    progress: bool | None = None,
    tol: float = 0.0,
    rank: int | None = None,
    noise: float | None = None,
    **options: object,
) -> Solution:
    """Run a registered solver (`recon.registry`) on an assembled problem; `rank`: the
    eigenpairs of a solver that takes them (default `recon.solvers.DEFLATED_RANK`), ignored by
    the others; `options`: the solver's own (its spec lists them). `lambda_rel="auto"` chooses
    λ (`recon.regularization_choice`) with `noise`, E‖n‖² in the data's units (None: GCV); the
    choice is `Solution.lambda_choice`."""
    spec = solver_spec(solver)
    if iterations < 1:
        raise InputError(f"iterations: expected ≥ 1, got {iterations}")
    if problem.model.value not in spec.models:
        raise InputError(
            f"solver {solver}: solves the {' or '.join(spec.models)} model, got {problem.model.value}"
        )
    if spec.eigenpairs and rank is not None:
        options = {"rank": rank, **options}
    spec.check_options(options)
    if lambda_rel == AUTO:
        choice, result = choose_lambda(
            spec,
            problem.operator,
            problem.data,
            iterations=iterations,
            noise=noise,
            tol=tol,
            options=dict(options),
        )
        return Solution(problem, result, choice)
    result = spec.solve(
        problem.operator,
        problem.data,
        lambda_rel=lambda_rel,
        max_iterations=iterations,
        tol=tol,
        progress=progress,
        **options,
    )
    return Solution(problem, result)


def psf_mask(
    frame: np.ndarray,
    gap_mm: float,
    source_depth_mm: float,
    pixel_pitch_mm: float,
    drift_px: tuple[float, float] = (0.0, 0.0),
    reference: Mask | None = None,
) -> Mask:
    """An effective mask from a measured point-source frame (diffraction and fabrication included).

    An on-axis point at depth z_s casts m(p/M) with M = (z_s + D)/z_s, shifted by the drift. The
    frame, shifted back by the drift, is therefore the mask sampled on cells of pitch Δp/M. Its
    level is set so its total transmission equals the `reference` mask's (or its peak to 1).
    """
    frame = np.asarray(frame, dtype=np.float64)
    if frame.ndim != 2:
        raise InputError(f"psf frame: expected a 2D frame, got shape {frame.shape}")
    magnification = (source_depth_mm + gap_mm) / source_depth_mm
    centred = ndi.shift(frame, (-drift_px[1], -drift_px[0]), order=3, mode="constant", cval=0.0)
    centred = np.clip(centred, 0.0, None)
    pitch_mm = pixel_pitch_mm / magnification
    if reference is not None:
        total = reference.cells.sum() * reference.pitch_mm**2
        cells = centred * total / (centred.sum() * pitch_mm**2)
    else:
        cells = centred / centred.max()
    return Mask(cells, pitch_mm, "psf")


FLOAT_BYTES = 4
COMPLEX_BYTES = 8
# Planes (for x and y) and rows (for z) of the FFT size that `MachineRates.measure` transforms.
RATE_PLANES = 8
RATE_ROWS = 16
# Kernel build, seconds per kernel voxel on two cores (benchmarks/kernel.py): separable masks,
# and the general path for any other mask (about 35× slower).
KERNEL_S_PER_VOXEL = {"separable": 2.5e-8, "general": 9e-7}
# Elementwise passes over float32 volumes per iteration, on top of the FFTs.
ELEMENTWISE_PASSES = 24
# Entries per row of a pixel-footprint matrix: 6 quadrature nodes × 4 cubic taps.
FOOTPRINT_ROW_ENTRIES = 24


@dataclass(frozen=True)
class ResourceEstimate:
    """Peak resident memory and wall time of one reconstruction, before it runs."""

    peak_bytes: int
    phases_bytes: dict[str, int]
    time_s: float
    iteration_s: float
    kernel_s: float
    iterations: int
    fft_shape: tuple[int, ...]
    scene_shape: tuple[int, int, int]
    data_shape: tuple[int, int, int]
    deflation_rank: int = 0
    """The deflated rank of a solver that takes eigenpairs (`deflation_rank`), else 0."""

    def describe(self) -> str:
        """One line: memory, time, and the sizes they follow from."""
        fft = "×".join(str(n) for n in self.fft_shape)
        scene = "×".join(str(n) for n in self.scene_shape)
        return (
            f"needs {format_bytes(self.peak_bytes)} and about {format_seconds(self.time_s)} "
            f"(FFT size L {fft}, scene {scene}, {self.iterations} iterations at "
            f"{self.iteration_s:.3g} s, kernel {self.kernel_s:.3g} s)"
        )

    def to_dict(self) -> dict[str, object]:
        return {
            "peak_bytes": self.peak_bytes,
            "phases_bytes": dict(self.phases_bytes),
            "time_s": self.time_s,
            "iteration_s": self.iteration_s,
            "kernel_s": self.kernel_s,
            "iterations": self.iterations,
            "fft_shape": list(self.fft_shape),
            "scene_shape": list(self.scene_shape),
            "data_shape": list(self.data_shape),
            "deflation_rank": self.deflation_rank,
        }


def format_bytes(count: float) -> str:
    """Bytes in GB (decimal) to two significant figures, or MB below 1 GB."""
    if count >= 1e9:
        return f"{count / 1e9:.2g} GB" if count < 1e10 else f"{count / 1e9:.0f} GB"
    return f"{count / 1e6:.0f} MB"


def format_seconds(seconds: float) -> str:
    if seconds < 120:
        return f"{seconds:.0f} s" if seconds >= 10 else f"{seconds:.2g} s"
    return f"{seconds / 60:.0f} min"


def _fft_flops(length: int, real: bool) -> float:
    return (2.5 if real else 5.0) * length * math.log2(max(length, 2))


def convolution_flops(
    fft: tuple[int, ...], source: tuple[int, int, int], target: tuple[int, int, int]
) -> tuple[float, float, float]:
    """Floating-point operations of one pruned valid convolution (`ConvolutionOperator`), per
    axis: (x, y, z), the spectrum product counted with z (both sweep the whole array)."""
    lz, ly, lx = fft
    half = lx // 2 + 1
    nz, ny, _ = source
    oz, oy, _ = target
    return (
        (nz * ny + oz * oy) * _fft_flops(lx, real=True),
        (nz + oz) * half * _fft_flops(ly, real=False),
        2 * ly * half * _fft_flops(lz, real=False) + 6.0 * lz * ly * half,
    )


def _sparse_rate(columns: int) -> float:
    """Flops per second of a pixel-footprint product (`recon.sensor_model`): a sparse matrix
    with 24 entries a row times a dense float32 block, best of three."""
    rows = 256
    rng = np.random.default_rng(0)
    indices = rng.integers(0, rows, (rows, FOOTPRINT_ROW_ENTRIES))
    matrix = scipy.sparse.csr_matrix(
        (
            np.ones(indices.size, dtype=np.float32),
            (np.repeat(np.arange(rows), FOOTPRINT_ROW_ENTRIES), indices.ravel()),
        ),
        shape=(rows, rows),
    )
    block = np.ones((rows, columns), dtype=np.float32)
    best = math.inf
    for _ in range(3):
        start = time.perf_counter()
        matrix @ block
        best = min(best, time.perf_counter() - start)
    return 2.0 * matrix.nnz * columns / max(best, 1e-9)


@dataclass(frozen=True)
class MachineRates:
    """Measured throughput: FFT flops per second along x, y and z at an FFT size, and bytes
    per second of elementwise work."""

    fft_flops_per_s: tuple[float, float, float]
    bytes_per_s: float
    sparse_flops_per_s: float = 1e9

    @classmethod
    def measure(
        cls, fft: tuple[int, ...] = (128, 256, 256), workers: int | None = None
    ) -> MachineRates:
        """Time the transforms of two slabs of the FFT size L, as the operator runs them:
        `RATE_PLANES` planes of its lateral shape for the x and y transforms, and the whole z
        length over `RATE_ROWS` rows for the z transform, so the line lengths and strides (and
        the caches they miss) are those of the real problem; and one pass over a float32
        array. Best of three; a small fraction of one iteration's FFTs."""
        lz, ly, lx = fft
        planes, rows = min(lz, RATE_PLANES), min(ly, RATE_ROWS)
        half = lx // 2 + 1
        real = np.ones((planes, ly, lx), dtype=np.float32)
        lateral = np.ones((planes, ly, half), dtype=np.complex64)
        axial = np.ones((lz, rows, half), dtype=np.complex64)
        flops = (
            planes * ly * _fft_flops(lx, real=True),
            planes * half * _fft_flops(ly, real=False),
            rows * half * _fft_flops(lz, real=False),
        )
        best = [math.inf, math.inf, math.inf]
        passes = math.inf
        for _ in range(3):
            timings = []
            start = time.perf_counter()
            for z in range(planes):
                lateral[z] = scipy.fft.rfft(real[z], axis=1, workers=workers)
            timings.append(time.perf_counter() - start)
            start = time.perf_counter()
            scipy.fft.fft(lateral, axis=1, overwrite_x=True, workers=workers)
            timings.append(time.perf_counter() - start)
            start = time.perf_counter()
            scipy.fft.fft(axial, axis=0, overwrite_x=True, workers=workers)
            timings.append(time.perf_counter() - start)
            best = [min(b, t) for b, t in zip(best, timings, strict=True)]
            start = time.perf_counter()
            np.multiply(real, 1.0, out=real)
            passes = min(passes, time.perf_counter() - start)
        rates = tuple(f / max(b, 1e-9) for f, b in zip(flops, best, strict=True))
        return cls((rates[0], rates[1], rates[2]), 2 * real.nbytes / passes, _sparse_rate(ly))

    def seconds(self, flops: tuple[float, float, float]) -> float:
        """Time of transforms with these flops along x, y and z."""
        return sum(f / r for f, r in zip(flops, self.fft_flops_per_s, strict=True))


def lanczos_volumes(rank: int) -> int:
    """Scene-shaped float32 arrays the rank-k eigen solve holds at its peak: ARPACK's
    `lanczos_basis_size(k)` Lanczos vectors and 3 work vectors, its start, two in the operator
    callback, the k + 1 Ritz vectors eigsh returns and the k kept of them."""
    return lanczos_basis_size(rank) + 3 + 1 + 2 + (rank + 1) + rank


def deflation_rank(plan: ProblemPlan, solver_buffers: int) -> int:
    """The deflated rank for `plan` (FISTA's step, SpaRSA's metric): `DEFLATED_RANK`, less where
    the eigen solve's arrays would outgrow what the iterations hold anyway (the two complex
    arrays at L and the solver's `solver_buffers` volumes), so that it never raises the peak;
    at least 1."""
    lz, ly, lx = plan.fft_shape
    budget = (
        2 * lz * ly * (lx // 2 + 1) * COMPLEX_BYTES
        + solver_buffers * math.prod(plan.scene.shape) * FLOAT_BYTES
    )
    scene_bytes = math.prod(plan.scene.shape) * FLOAT_BYTES
    rank = DEFLATED_RANK
    while rank > 1 and lanczos_volumes(rank) * scene_bytes > budget:
        rank -= 1
    return rank


def estimate_resources(
    plan: ProblemPlan,
    *,
    solver: str,
    iterations: int,
    rates: MachineRates,
    baseline_bytes: int = 0,
    load_bytes: int = 0,
    separable_mask: bool = True,
    lambda_path: bool = False,
) -> ResourceEstimate:
    """Peak memory and time of reconstructing `plan` with `solver` for `iterations`.

    Memory is `baseline_bytes` (the process as it stands) plus the largest phase: loading
    (`load_bytes`, what the caller holds while reading and binning the stack), building (the
    frames, the kernel and, while it lives, the spectrum and work array at L), and solving (the
    frames, the data, the operator's two complex arrays at L and its buffers, the solver's
    arrays as its registry entry declares them, `SolverSpec.memory`, with the eigenvectors of
    the deflated rank for a solver that takes eigenpairs). Time is the kernel build plus the
    solver's setup and `iterations` iterations, in forward+adjoint pairs as its entry counts
    them (`setup_pairs`, `iteration_pairs`), a pair being its FFT flops at the rate measured at
    this L and the elementwise passes; the estimate is for the machine as loaded when `rates`
    was measured. `lambda_path`: λ is chosen from the data (`recon.regularization_choice`),
    which holds the path's previous solution beside the solver's arrays (pass its iterations).
    """
    spec = solver_spec(solver)
    fft = plan.fft_shape
    lz, ly, lx = fft
    scene_n = math.prod(plan.scene.shape)
    measurement_n = math.prod(plan.measurement.shape)
    data_n = math.prod(plan.data_shape)
    kernel_n = math.prod(plan.kernel_shape)
    frames_n = plan.n_frames * math.prod(plan.frame_shape)
    spectrum_bytes = lz * ly * (lx // 2 + 1) * COMPLEX_BYTES
    plane_bytes = 2 * max(plan.scene.shape[1], plan.measurement.shape[1]) * lx * COMPLEX_BYTES
    operator_extra = measurement_n * FLOAT_BYTES if plan.model == ModelPath.SENSOR else 0
    if plan.grid_planes is not None:
        operator_extra += 2 * measurement_n * FLOAT_BYTES
    memory = spec.memory
    rank = deflation_rank(plan, memory.scene) if spec.eigenpairs else 0
    scene_buffers = memory.scene + rank + math.ceil(rank / 2) + int(rank > 0) + int(lambda_path)
    grid_bytes = memory.fft_real * lz * ly * lx * FLOAT_BYTES + memory.spectrum * spectrum_bytes
    frames_bytes = frames_n * FLOAT_BYTES
    data_bytes = data_n * FLOAT_BYTES
    phases = {
        "load": int(load_bytes),
        "build": frames_bytes + kernel_n * FLOAT_BYTES + 2 * spectrum_bytes + plane_bytes,
        "solve": frames_bytes
        + data_bytes
        + 2 * spectrum_bytes
        + plane_bytes
        + operator_extra
        + data_bytes  # the power iteration's buffer, kept on the operator
        + (scene_buffers * scene_n + memory.data * data_n) * FLOAT_BYTES
        + int(grid_bytes)
        + data_n,  # the finiteness check's boolean mask
    }
    if rank:
        phases["eigen"] = (
            frames_bytes
            + 2 * data_bytes
            + 2 * spectrum_bytes
            + plane_bytes
            + operator_extra
            + lanczos_volumes(rank) * scene_n * FLOAT_BYTES
        )
    pair_s = rates.seconds(
        convolution_flops(fft, plan.scene.shape, plan.measurement.shape)
    ) + rates.seconds(convolution_flops(fft, plan.measurement.shape, plan.scene.shape))
    elementwise_bytes = ELEMENTWISE_PASSES * (scene_n + data_n) * FLOAT_BYTES
    pair_s += elementwise_bytes / rates.bytes_per_s
    if plan.model == ModelPath.SENSOR:
        # P and Pᵀ: per frame, the rows' footprints over the grid's columns, then the columns'.
        rows, cols = plan.frame_shape
        grid_cols = plan.measurement.shape[2]
        flops = 2 * 2 * FOOTPRINT_ROW_ENTRIES * rows * (grid_cols + cols) * len(plan.planes)
        pair_s += flops / rates.sparse_flops_per_s
    iteration_s = spec.iteration_pairs * pair_s
    kernel_s = kernel_n * KERNEL_S_PER_VOXEL["separable" if separable_mask else "general"]
    time_s = kernel_s + iterations * iteration_s + spec.setup_pairs * pair_s
    return ResourceEstimate(
        peak_bytes=int(baseline_bytes + max(phases.values())),
        phases_bytes=phases,
        time_s=time_s,
        iteration_s=iteration_s,
        kernel_s=kernel_s,
        iterations=iterations,
        fft_shape=tuple(fft),
        scene_shape=plan.scene.shape,
        data_shape=plan.data_shape,
        deflation_rank=rank,
    )
