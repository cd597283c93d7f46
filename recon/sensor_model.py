"""The sensor-exact model: scene → raw pixels of each frame, A = P ∘ K (DESIGN.md §3).

K is the 3D convolution (`recon.operator.ConvolutionOperator`) onto the fine measurement grid
i_t(p̃, d̃). P maps that fine model to the raw frames without ever interpolating the data:

- Frame k was taken at the calibrated true gap D_k with drift (dx_k, dy_k) pixels (content that
  an ideal rig puts at column j appears at column j + dx; conventions as in `recon.resample`).
  Pixel column j therefore sees the sensor interval p ∈ [p_j − Δp/2, p_j + Δp/2] with
  p_j = (j − (W−1)/2 − dx_k)·Δp, that is p̃ ∈ −[p_j ± Δp/2]/D_k, one grid pitch wide at D_max and
  two at D_max/2: the pixel footprint.
- The pixel value is the mean irradiance over the pixel, i = i_t/D_k², so
  frame_k = (1/D_k²) · W_y,k · plane_k · W_x,kᵀ, and plane_k is the model interpolated linearly
  along d̃ to d̃_k = −1/D_k (the identity when the calibrated gaps lie on the uniform grid).
- The cell-averaged kernel already averages i_t over one grid pitch in α, so a model sample is
  the mean of i_t over [p̃_n ± δ/2]. The rest of the footprint, width Δp/D_k − δ (zero at
  D_max), is averaged by `QUADRATURE_NODES`-point Gauss–Legendre quadrature of Keys' cubic
  interpolant of the samples: W_x,k[j, n] = Σ_q w_q · keys(p̃_q − n). Measured against the
  independent fixture (tests/test_sensor_model.py), this gives ≤ 1.9 % per plane for the
  paper's balls, against ≤ 2.5 % for a linear interpolant and ≤ 2.9 % for the full footprint
  over a linear interpolant.
- Pixels whose footprint leaves the p̃ grid see scene outside the model and are excluded:
  their rows of W are zero, and `valid_pixels` marks them so the data can be masked the same way
  (`mask_frames`).

P is separable and sparse: two thin sparse products per frame, negligible next to the FFTs of K.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse

from zcam.config.errors import InputError
from zcam.recon.grids import Axis, MeasurementGrid
from zcam.recon.operator import DTYPE, Composed, ConvolutionOperator, LinearOperator
from zcam.recon.resample import keys_cubic

QUADRATURE_NODES = 6


def footprint_weights(
    axis: Axis, gap_mm: float, pixel_pitch_mm: float, n_pixels: int, drift_px: float
) -> tuple[scipy.sparse.csr_matrix, np.ndarray]:
    """(W, valid): W[j, n], the weight of grid sample n in pixel j's footprint mean.

    `valid[j]` is False where the footprint (with the interpolant's support) leaves the grid;
    those rows are zero.
    """
    centres_mm = (np.arange(n_pixels) - (n_pixels - 1) / 2 - drift_px) * pixel_pitch_mm
    centre = (-centres_mm / gap_mm - axis.start) / axis.step
    width = pixel_pitch_mm / (gap_mm * axis.step)
    residual_width = max(width - 1.0, 0.0)
    nodes, node_weights = np.polynomial.legendre.leggauss(QUADRATURE_NODES)
    points = centre[:, None] + nodes[None, :] * residual_width / 2
    base = np.floor(points).astype(np.int64)
    row_parts, col_parts, value_parts = [], [], []
    for offset in range(-1, 3):
        sample = base + offset
        weight = keys_cubic(points - sample) * node_weights[None, :] / 2
        row_parts.append(np.broadcast_to(np.arange(n_pixels)[:, None], sample.shape).ravel())
        col_parts.append(sample.ravel())
        value_parts.append(weight.ravel())
    rows, cols, values = (np.concatenate(a) for a in (row_parts, col_parts, value_parts))
    valid = (centre - width / 2 >= 1.0) & (centre + width / 2 <= axis.count - 2.0)
    keep = valid[rows] & (values != 0)
    matrix = scipy.sparse.csr_matrix(
        (values[keep], (rows[keep], cols[keep])), shape=(n_pixels, axis.count)
    )
    return matrix, valid


def plane_weights(d_tilde_frames: np.ndarray, axis: Axis) -> scipy.sparse.csr_matrix:
    """Linear interpolation from the uniform d̃ axis to each frame's d̃_k (clamped to the axis)."""
    position = np.clip((np.asarray(d_tilde_frames) - axis.start) / axis.step, 0, axis.count - 1)
    left = np.minimum(np.floor(position).astype(np.int64), max(axis.count - 2, 0))
    frac = position - left
    right = np.minimum(left + 1, axis.count - 1)
    rows = np.repeat(np.arange(position.size), 2)
    cols = np.stack([left, right], axis=1).ravel()
    weights = np.stack([1 - frac, frac], axis=1).ravel()
    return scipy.sparse.csr_matrix((weights, (rows, cols)), shape=(position.size, axis.count))


class PixelFootprint(LinearOperator):
    """P: fine model i_t (N_d̃, N_ỹ, N_x̃) → raw frames (N_frames, H, W) at true gaps with drift."""

    def __init__(
        self,
        grid: MeasurementGrid,
        gaps_mm: np.ndarray,
        pixel_pitch_mm: float,
        sensor_shape: tuple[int, int],
        drift_px: np.ndarray | None = None,
    ) -> None:
        gaps_mm = np.asarray(gaps_mm, dtype=np.float64)
        if (
            gaps_mm.ndim != 1
            or gaps_mm.size == 0
            or np.any(~np.isfinite(gaps_mm))
            or np.any(gaps_mm <= 0)
        ):
            raise InputError("gaps_mm: expected a non-empty list of finite gaps > 0")
        drift_px = (
            np.zeros((gaps_mm.size, 2))
            if drift_px is None
            else np.asarray(drift_px, dtype=np.float64)
        )
        if drift_px.shape != (gaps_mm.size, 2):
            raise InputError(f"drift_px: expected shape ({gaps_mm.size}, 2), got {drift_px.shape}")
        rows, cols = sensor_shape
        super().__init__(grid.shape, (gaps_mm.size, rows, cols))
        self.gaps_mm = gaps_mm
        along = plane_weights(-1.0 / gaps_mm, grid.d_tilde)
        self._planes = [
            (along.indices[a:b], along.data[a:b].astype(DTYPE))
            for a, b in zip(along.indptr[:-1], along.indptr[1:], strict=True)
        ]
        self._weights_x, self._weights_y = [], []
        self.valid_pixels = np.zeros(self.output_shape, dtype=bool)
        for k, gap in enumerate(gaps_mm):
            wx, valid_x = footprint_weights(
                grid.p_tilde_x, gap, pixel_pitch_mm, cols, drift_px[k, 0]
            )
            wy, valid_y = footprint_weights(
                grid.p_tilde_y, gap, pixel_pitch_mm, rows, drift_px[k, 1]
            )
            scale = 1.0 / gap**2
            self._weights_x.append(wx.astype(DTYPE))
            self._weights_y.append((wy * scale).astype(DTYPE).tocsr())
            self.valid_pixels[k] = valid_y[:, None] & valid_x[None, :]
        self._weights_x_t = [w.T.tocsr() for w in self._weights_x]
        self._weights_y_t = [w.T.tocsr() for w in self._weights_y]
        self._plane = np.empty(grid.shape[1:], dtype=DTYPE)

    def mask_frames(self, frames: np.ndarray) -> np.ndarray:
        """The frames with pixels outside the model's field set to zero (float32 copy)."""
        return np.where(self.valid_pixels, np.asarray(frames, dtype=DTYPE), np.float32(0.0)).astype(
            DTYPE
        )

    def _forward(self, x: np.ndarray, out: np.ndarray) -> None:
        for k, (planes, weights) in enumerate(self._planes):
            self._plane.fill(0.0)
            for plane, weight in zip(planes, weights, strict=True):
                self._plane += weight * x[plane]
            out[k] = (self._weights_x[k] @ (self._weights_y[k] @ self._plane).T).T

    def _adjoint(self, y: np.ndarray, out: np.ndarray) -> None:
        out.fill(0.0)
        for k, (planes, weights) in enumerate(self._planes):
            back = (self._weights_x_t[k] @ (self._weights_y_t[k] @ y[k]).T).T
            for plane, weight in zip(planes, weights, strict=True):
                out[plane] += weight * back


def sensor_exact_operator(
    convolution: ConvolutionOperator,
    grid: MeasurementGrid,
    gaps_mm: np.ndarray,
    pixel_pitch_mm: float,
    sensor_shape: tuple[int, int],
    drift_px: np.ndarray | None = None,
) -> tuple[Composed, PixelFootprint]:
    """A = P ∘ K for raw frames; returns (A, P) so callers can mask the data with P."""
    footprint = PixelFootprint(grid, gaps_mm, pixel_pitch_mm, sensor_shape, drift_px)
    return Composed(footprint, convolution), footprint
