"""Resampling raw z-stack frames into the model's measurement i_t(p̃, d̃) (DESIGN.md §3–4).

For frame k, taken at the calibrated true gap D_k with lateral drift (dx_k, dy_k):

    i_t(p̃, d̃_k) = D_k² · i(p = −p̃·D_k + drift_k)

Pixel convention (shared with ../shared/fixtures): pixel (row i, column j) of an (H, W) frame
has its centre at p = ((j − (W−1)/2)·Δp, (i − (H−1)/2)·Δp); columns grow with +x, rows with +y.
`drift_px` is the observed shift of the image content, in pixels, as (dx, dy) = (columns,
rows): content that an ideal rig puts at column j appears at column j + dx. Resampling removes
it by sampling at the shifted position.

Interpolator. The target grid is a tensor product and the map from p̃ to pixels is separable
(columns depend only on p̃_x, rows only on p̃_y), so each frame is resampled exactly as
W_y · frame · W_xᵀ with two thin sparse matrices of interpolation weights, at full floating-point
coordinate precision. The weights are Keys' cubic convolution kernel (a = −1/2: interpolating,
exact for quadratics), with the edge pixel repeated beyond the frame. benchmarks/resample.py
measures the choice against the convolution model on the independent fixture (paper's balls):

    interpolator                      overall   nearest plane   farthest plane
    Keys cubic (this module)          1.73 %    3.35 %          1.65 %
    bilinear (sparse, = cv2 linear)   2.19 %    4.23 %          1.65 %
    map_coordinates order 3           2.10 %    3.01 %          8.3 % (edge handling)
    cv2.remap INTER_CUBIC (a = −3/4)  1.75 %    3.15 %          1.65 %

`cv2.remap` is documented to quantize coordinates to 1/32 px; with float maps in OpenCV 5.1 its
bilinear result matched the sparse bilinear map to 1e-7, so quantization is not what decides.
The cubic beats bilinear because bilinear interpolation blurs, and the near planes are already
blurrier than the model (see DESIGN.md §3, pixel footprint); the sparse map keeps exact
coordinates, needs no per-frame coordinate arrays, and is the fastest.

Anti-aliasing. Where the target sampling step δ·D_k exceeds the pixel pitch (only when a frame is
farther than the grid's D_max, or the grid is coarser than the sensor), the weights become a
triangle prefilter of half-width δ·D_k/Δp pixels, normalized to unit sum.

Along d̃: when the calibrated d̃_k = −1/D_k are not uniform, the resampled planes are interpolated
linearly in d̃ onto the uniform grid of the measurement (`MeasurementGrid`).

Binning and region of interest (`SensorWindow`). A window crops the frames to a region of
interest (x, y, width, height in pixels of the full frame; the whole frame by default), trimmed
at its far edges to whole bins, and averages n × n pixels into one: a binned pixel is the mean
irradiance over its n·Δp square, so the model sees a sensor of pitch n·Δp and everything
downstream (grids, kernel, footprint) uses that pitch. The optical axis stays where it is: a
window whose centre is off the full frame's centre adds the offset (full-frame centre minus
window centre, in binned pixels) to the drift, and the drift itself is divided by n. With an
off-centre window the measurement grid is centred on the p̃ range common to every frame
(`largest_inside_grid(centre="common")`) instead of on the axis.
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Literal

import numpy as np
import scipy.sparse

from zcam.config.errors import InputError
from zcam.recon.grids import Axis, MeasurementGrid
from zcam.recon.operator import usable_cores


@dataclass(frozen=True)
class SensorWindow:
    """A region of interest (x, y, width, height) px of the full frame and an n × n binning."""

    binning: int = 1
    roi_px: tuple[int, int, int, int] | None = None

    def __post_init__(self) -> None:
        if self.binning < 1:
            raise InputError(f"bin: expected an integer ≥ 1, got {self.binning}")
        if self.roi_px is not None:
            x, y, width, height = self.roi_px
            if x < 0 or y < 0 or width < self.binning or height < self.binning:
                raise InputError(
                    f"roi: expected x, y ≥ 0 and width, height ≥ the binning {self.binning}, "
                    f"got {list(self.roi_px)}"
                )

    @property
    def is_identity(self) -> bool:
        return self.binning == 1 and self.roi_px is None

    def region(self, frame_shape: tuple[int, int]) -> tuple[slice, slice]:
        """Rows and columns of the full frame that the window keeps (whole bins only)."""
        rows, cols = frame_shape
        x, y, width, height = self.roi_px or (0, 0, cols, rows)
        if x + width > cols or y + height > rows:
            raise InputError(
                f"roi: x + width and y + height must lie within the {cols}×{rows} frame, got "
                f"{list(self.roi_px or ())}"
            )
        n = self.binning
        return slice(y, y + height // n * n), slice(x, x + width // n * n)

    def shape(self, frame_shape: tuple[int, int]) -> tuple[int, int]:
        """The binned frame shape (rows, columns)."""
        rows, cols = self.region(frame_shape)
        return (rows.stop - rows.start) // self.binning, (cols.stop - cols.start) // self.binning

    def offset_px(self, frame_shape: tuple[int, int]) -> tuple[float, float]:
        """(dx, dy) in binned pixels: the full frame's centre minus the window's centre."""
        rows, cols = self.region(frame_shape)
        return tuple(
            ((n - 1) / 2 - (s.start + (s.stop - s.start - 1) / 2)) / self.binning
            for n, s in ((frame_shape[1], cols), (frame_shape[0], rows))
        )

    def drift_px(self, drift_px: np.ndarray, frame_shape: tuple[int, int]) -> np.ndarray:
        """Full-frame drifts (N, 2) as (dx, dy) px → drifts of the windowed, binned frames."""
        offset = np.asarray(self.offset_px(frame_shape))
        return np.asarray(drift_px, dtype=np.float64) / self.binning + offset

    def apply(self, frame: np.ndarray) -> np.ndarray:
        """One frame (H, W) or a stack (N, H, W) cropped and binned, float32 (block means)."""
        values = np.asarray(frame)
        rows, cols = self.region(values.shape[-2:])
        cropped = values[..., rows, cols]
        if self.binning == 1:
            return np.ascontiguousarray(cropped, dtype=np.float32)
        n = self.binning
        blocks = cropped.reshape(
            *cropped.shape[:-2], cropped.shape[-2] // n, n, cropped.shape[-1] // n, n
        )
        return blocks.mean(axis=(-3, -1), dtype=np.float32)


def keys_cubic(offset: np.ndarray) -> np.ndarray:
    """Keys' cubic convolution kernel (a = −1/2): interpolating, exact for quadratics."""
    t = np.abs(offset)
    near = (1.5 * t - 2.5) * t * t + 1.0
    far = ((-0.5 * t + 2.5) * t - 4.0) * t + 2.0
    return np.where(t <= 1.0, near, np.where(t < 2.0, far, 0.0))


def cubic_weights(positions_px: np.ndarray, n_pixels: int) -> scipy.sparse.csr_matrix:
    """Rows of Keys cubic weights at `positions_px` over pixels 0 … n − 1 (edge pixels repeated)."""
    positions_px = np.asarray(positions_px, dtype=np.float64)
    columns = np.floor(positions_px).astype(np.int64)[:, None] + np.arange(-1, 3)[None, :]
    weights = keys_cubic(columns - positions_px[:, None])
    rows = np.broadcast_to(np.arange(positions_px.size)[:, None], columns.shape)
    return scipy.sparse.csr_matrix(
        (
            weights.ravel().astype(np.float32),
            (rows.ravel(), np.clip(columns, 0, n_pixels - 1).ravel()),
        ),
        shape=(positions_px.size, n_pixels),
    )


def sampling_weights(
    positions_px: np.ndarray, n_pixels: int, step_px: float
) -> scipy.sparse.csr_matrix:
    """Cubic interpolation where the sampling is at least as fine as the pixels, else a
    normalized triangle prefilter as wide as the sampling step."""
    if step_px <= 1.0 + 1e-9:
        return cubic_weights(positions_px, n_pixels)
    return tent_weights(positions_px, n_pixels, step_px)


def tent_weights(
    positions_px: np.ndarray, n_pixels: int, half_width_px: float = 1.0
) -> scipy.sparse.csr_matrix:
    """Rows of tent (triangle) weights centred at `positions_px` over pixel indices 0 … n − 1.

    Half-width 1 is linear interpolation. Wider tents are normalized to unit sum. A position
    farther than the half-width outside the frame gets an all-zero row.
    """
    half_width_px = max(float(half_width_px), 1.0)
    reach = int(np.ceil(half_width_px))
    positions_px = np.asarray(positions_px, dtype=np.float64)
    base = np.floor(positions_px).astype(np.int64)
    offsets = np.arange(-reach + 1, reach + 1)
    columns = base[:, None] + offsets[None, :]
    weights = np.maximum(0.0, 1.0 - np.abs(columns - positions_px[:, None]) / half_width_px)
    inside = (columns >= 0) & (columns < n_pixels)
    weights = np.where(inside, weights, 0.0)
    if half_width_px > 1.0:
        totals = weights.sum(axis=1, keepdims=True)
        weights = np.divide(weights, totals, out=np.zeros_like(weights), where=totals > 0)
    rows = np.broadcast_to(np.arange(positions_px.size)[:, None], columns.shape)
    keep = inside & (weights != 0)
    return scipy.sparse.csr_matrix(
        (weights[keep].astype(np.float32), (rows[keep], columns[keep])),
        shape=(positions_px.size, n_pixels),
    )


def pixel_positions(
    p_tilde: np.ndarray, gap_mm: float, pixel_pitch_mm: float, n_pixels: int, drift_px: float
) -> np.ndarray:
    """Fractional pixel index sampled for each p̃ at gap D: −p̃·D/Δp + (n−1)/2 + drift."""
    return -p_tilde * gap_mm / pixel_pitch_mm + (n_pixels - 1) / 2 + drift_px


def largest_inside_grid(
    gaps_mm: np.ndarray,
    pixel_pitch_mm: float,
    sensor_shape: tuple[int, int],
    drift_px: np.ndarray | None = None,
    centre: Literal["axis", "common"] = "axis",
) -> MeasurementGrid:
    """The measurement grid over the calibrated gap range with the most p̃ samples per axis
    that fall inside every frame (so drift never samples off the sensor).

    `centre`: "axis" centres the p̃ axes on the optical axis (p̃ = 0); "common" centres them on
    the p̃ range that every frame sees, for a window off the sensor's centre (`SensorWindow`).
    """
    gaps_mm = np.asarray(gaps_mm, dtype=np.float64)
    drift_px = (
        np.zeros((gaps_mm.size, 2)) if drift_px is None else np.asarray(drift_px, dtype=np.float64)
    )
    near, far = float(gaps_mm.min()), float(gaps_mm.max())
    grid = MeasurementGrid.from_stack(near, far, gaps_mm.size, pixel_pitch_mm, sensor_shape)
    axes = []
    for axis, n_pixels, drift in (
        (grid.p_tilde_y, sensor_shape[0], drift_px[:, 1]),
        (grid.p_tilde_x, sensor_shape[1], drift_px[:, 0]),
    ):
        # Pixel index j = −p̃·D/Δp + (n−1)/2 + drift lies in [0, n−1] for p̃ in [low, high].
        low = np.max((drift - (n_pixels - 1) / 2) * pixel_pitch_mm / gaps_mm)
        high = np.min((drift + (n_pixels - 1) / 2) * pixel_pitch_mm / gaps_mm)
        middle = (low + high) / 2 if centre == "common" else 0.0
        max_half = min(high - middle, middle - low) / axis.step
        count = min(n_pixels, int(np.floor(2 * max_half + 1e-9)) + 1)
        axes.append(Axis.around(middle, axis.step, count))
    return MeasurementGrid(grid.d_tilde, axes[0], axes[1])


def d_tilde_weights(d_tilde_frames: np.ndarray, target: Axis) -> scipy.sparse.csr_matrix:
    """Linear interpolation along d̃ from the frames' d̃_k to the uniform target axis
    (targets outside the frames' range take the nearest frame)."""
    order = np.argsort(d_tilde_frames)
    sorted_d = d_tilde_frames[order]
    values = np.clip(target.values, sorted_d[0], sorted_d[-1])
    right = np.clip(np.searchsorted(sorted_d, values, side="right"), 1, sorted_d.size - 1)
    left = right - 1
    span = sorted_d[right] - sorted_d[left]
    frac = np.divide(values - sorted_d[left], span, out=np.zeros_like(values), where=span > 0)
    rows = np.repeat(np.arange(values.size), 2)
    cols = np.stack([order[left], order[right]], axis=1).ravel()
    weights = np.stack([1 - frac, frac], axis=1).ravel()
    return scipy.sparse.csr_matrix(
        (weights, (rows, cols)), shape=(values.size, d_tilde_frames.size)
    )


def resample_frame(
    frame: np.ndarray,
    gap_mm: float,
    pixel_pitch_mm: float,
    grid: MeasurementGrid,
    drift_px: tuple[float, float] = (0.0, 0.0),
) -> np.ndarray:
    """One frame onto the grid's (p̃_y, p̃_x) plane: D² · frame(−p̃·D + drift), float32."""
    rows, cols = frame.shape
    step_px = grid.p_tilde_x.step * gap_mm / pixel_pitch_mm
    weights_x = sampling_weights(
        pixel_positions(grid.p_tilde_x.values, gap_mm, pixel_pitch_mm, cols, drift_px[0]),
        cols,
        step_px,
    )
    weights_y = sampling_weights(
        pixel_positions(grid.p_tilde_y.values, gap_mm, pixel_pitch_mm, rows, drift_px[1]),
        rows,
        step_px,
    )
    partial = weights_y @ np.asarray(frame, dtype=np.float32)
    plane = (weights_x @ partial.T).T
    return (plane * np.float32(gap_mm**2)).astype(np.float32, copy=False)


def resample_stack(
    frames: np.ndarray,
    gaps_mm: np.ndarray,
    pixel_pitch_mm: float,
    grid: MeasurementGrid | None = None,
    drift_px: np.ndarray | None = None,
) -> tuple[np.ndarray, MeasurementGrid]:
    """Resample a stack (N, H, W) at true gaps D_k into i_t on `grid` (N_d̃, N_ỹ, N_x̃).

    The grid defaults to `largest_inside_grid` over the gaps' range. Returns (i_t, grid).
    """
    frames = np.asarray(frames)
    gaps_mm = np.asarray(gaps_mm, dtype=np.float64)
    if frames.ndim != 3:
        raise InputError(f"frames: expected a stack of shape (N, H, W), got shape {frames.shape}")
    if gaps_mm.shape != (frames.shape[0],):
        raise InputError(
            f"gaps_mm: expected {frames.shape[0]} gaps (one per frame), got {gaps_mm.size}"
        )
    if not np.all(np.isfinite(gaps_mm)) or np.any(gaps_mm <= 0):
        raise InputError("gaps_mm: expected finite gaps > 0")
    drift_px = (
        np.zeros((gaps_mm.size, 2)) if drift_px is None else np.asarray(drift_px, dtype=np.float64)
    )
    if drift_px.shape != (gaps_mm.size, 2):
        raise InputError(f"drift_px: expected shape ({gaps_mm.size}, 2), got {drift_px.shape}")
    if grid is None:
        grid = largest_inside_grid(gaps_mm, pixel_pitch_mm, frames.shape[1:], drift_px)
    planes = np.empty((frames.shape[0], *grid.shape[1:]), dtype=np.float32)

    def resample_one(k: int) -> None:
        planes[k] = resample_frame(frames[k], gaps_mm[k], pixel_pitch_mm, grid, tuple(drift_px[k]))

    # The sparse products release the GIL, so frames resample in parallel.
    with ThreadPoolExecutor(max_workers=usable_cores()) as pool:
        list(pool.map(resample_one, range(frames.shape[0])))
    along = d_tilde_weights(-1.0 / gaps_mm, grid.d_tilde)
    if _is_identity(along):
        return planes, grid
    flat = planes.reshape(planes.shape[0], -1)
    return np.asarray(along @ flat, dtype=np.float32).reshape(grid.shape), grid


def _is_identity(matrix: scipy.sparse.csr_matrix, atol: float = 1e-9) -> bool:
    if matrix.shape[0] != matrix.shape[1]:
        return False
    return abs(matrix - scipy.sparse.identity(matrix.shape[0])).max() <= atol
