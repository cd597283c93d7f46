"""Templates: what a frame of an on-axis point source looks like, for a given scale and drift.

Conventions. A frame has shape (H, W) = (rows, columns) and pixel pitch Δp (mm). Pixel edges
along x sit at p_e = (e − W/2)·Δp for e = 0 … W (likewise along y), so the sensor centre is the
origin. A point source on the axis casts a pattern P (the mask, or its diffraction pattern)
scaled by M about the sensor centre and displaced by the drift (dx, dy) in pixels (dx along
columns, dy along rows): pixel (r, c) integrates P over the rectangle whose edges, in pattern
coordinates, are u_e = (p_e − dx·Δp) / M and v_e = (p_e − dy·Δp) / M.

P is piecewise constant on square cells (the mask itself, or a finely sampled diffraction
pattern), so the integral over any rectangle comes exactly from the bilinear cumulative
integral F at the rectangle's corners (as in `recon.masks`). A template value is that integral
divided by the cell area of one pixel at unit scale, Δp²: the mean transmission at M = 1.
Because u_e and v_e are affine in the pixel index, F is sampled through two sparse
interpolation matrices, and the partial derivatives with respect to (M, dx, dy) follow exactly
from the derivatives of the interpolation weights.

`diffraction_pattern` gives P for a plane wave through the mask after the effective distance
D·z_s/(z_s + D): the Fresnel pattern of a spherical wave from z_s at gap D is that pattern
magnified by M = (z_s + D)/z_s (Fresnel scaling), so the same template machinery
applies with a diffraction-aware P.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import scipy.fft
import scipy.sparse

from zcam.calib.errors import CalibrationError
from zcam.config.errors import InputError
from zcam.recon.masks import Mask

Window = tuple[slice, slice]
"""Rows and columns of a frame (slices with explicit, in-range start and stop)."""


@dataclass(frozen=True)
class Rendered:
    """A template and its partial derivatives, each (rows, columns) of the window, float64.

    The arrays may be transposed views; copy them where contiguous memory matters.
    """

    values: np.ndarray
    d_scale: np.ndarray
    d_dx: np.ndarray
    d_dy: np.ndarray


def _pixel_matrices(
    positions: np.ndarray, n_cells: int, factors: tuple[np.ndarray, ...]
) -> tuple[scipy.sparse.csr_matrix, ...]:
    """Sparse maps from cell corners to pixel differences along one axis.

    `positions` (n_pixels + 1,) are the pixel edges in cells from the pattern's corner. The
    first matrix interpolates the cumulative integral linearly at each edge and differences
    consecutive edges (row p: edge p + 1 minus edge p); each further one does the same with
    the interpolation weights' derivative in position times one factor per edge. Every row
    holds four entries (repeated columns add up), so the CSR arrays are built directly.
    """
    n_pixels = positions.size - 1
    clipped = np.clip(positions, 0, n_cells)
    inside = ((positions > 0) & (positions < n_cells)).astype(np.float64)
    left = np.minimum(np.floor(clipped).astype(np.int64), n_cells - 1)
    frac = clipped - left
    indices = np.stack([left[1:], left[1:] + 1, left[:-1], left[:-1] + 1], axis=1).ravel()
    indptr = np.arange(0, 4 * n_pixels + 1, 4)
    shape = (n_pixels, n_cells + 1)

    def build(low: np.ndarray, high: np.ndarray) -> scipy.sparse.csr_matrix:
        data = np.stack([low[1:], high[1:], -low[:-1], -high[:-1]], axis=1).ravel()
        return scipy.sparse.csr_matrix((data, indices, indptr), shape=shape)

    matrices = [build(1 - frac, frac)]
    matrices += [build(-inside * factor, inside * factor) for factor in factors]
    return tuple(matrices)


def _span(window: Window | None, n_pixels: int, axis: int) -> tuple[int, int]:
    if window is None:
        return 0, n_pixels
    part = window[axis]
    if not (0 <= part.start < part.stop <= n_pixels) or part.step not in (None, 1):
        raise InputError(
            f"template window: expected slices within 0…{n_pixels} along axis {axis}, got {part}"
        )
    return part.start, part.stop


@dataclass(frozen=True, eq=False)
class Template:
    """A piecewise-constant pattern (`cells`, square cells of `cell_mm`) seen on a sensor.

    The cumulative table of the cells (and its transpose, contiguous) is computed once.
    `window` arguments render only part of the frame; the default is the whole frame.
    """

    cells: np.ndarray
    cell_mm: float
    shape: tuple[int, int]
    pixel_pitch_mm: float
    _cumulative: np.ndarray = field(init=False, repr=False)
    _cumulative_t: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        cells = np.asarray(self.cells, dtype=np.float64)
        if cells.ndim != 2 or min(cells.shape) < 1:
            raise InputError(f"template cells: expected a 2D array, got shape {cells.shape}")
        if not (self.cell_mm > 0 and self.pixel_pitch_mm > 0):
            raise InputError(
                f"template: expected positive cell_mm and pixel_pitch_mm, got {self.cell_mm} "
                f"and {self.pixel_pitch_mm}"
            )
        cumulative = np.zeros((cells.shape[0] + 1, cells.shape[1] + 1))
        cumulative[1:, 1:] = cells.cumsum(0).cumsum(1)
        object.__setattr__(self, "cells", cells)
        object.__setattr__(self, "_cumulative", cumulative)
        object.__setattr__(self, "_cumulative_t", np.ascontiguousarray(cumulative.T))

    @classmethod
    def from_mask(cls, mask: Mask, shape: tuple[int, int], pixel_pitch_mm: float) -> Template:
        """The ideal (geometric) template: the mask at its design pitch."""
        return cls(mask.cells, mask.pitch_mm, (shape[0], shape[1]), pixel_pitch_mm)

    def _ratio(self, scale: float) -> float:
        """Pattern cells per pixel at `scale`."""
        return self.pixel_pitch_mm / (self.cell_mm * scale)

    def _axis(
        self, axis: int, scale: float, drift_px: float, window: Window | None
    ) -> tuple[scipy.sparse.csr_matrix, ...]:
        """Differenced weights along one axis, and their derivatives in scale and drift."""
        n_pixels, n_cells = self.shape[axis], self.cells.shape[axis]
        first, stop = _span(window, n_pixels, axis)
        pixel_edges = np.arange(first, stop + 1) - n_pixels / 2
        # Pattern coordinate of each pixel edge, in cells from the pattern's corner.
        ratio = self._ratio(scale)
        positions = (pixel_edges - drift_px) * ratio + n_cells / 2
        d_scale = -(pixel_edges - drift_px) * ratio / scale
        d_drift = np.full(pixel_edges.size, -ratio)
        return _pixel_matrices(positions, n_cells, (d_scale, d_drift))

    def _normalization(self) -> float:
        return (self.cell_mm / self.pixel_pitch_mm) ** 2

    def support_window(
        self, scale: float, drift_px: tuple[float, float], margin_px: int = 0
    ) -> Window:
        """The pixels the pattern covers at `scale` and `drift_px`, grown by `margin_px`.

        Outside it the template and all its derivatives are zero.
        """
        spans = []
        for axis, drift in ((0, drift_px[1]), (1, drift_px[0])):
            n_pixels, n_cells = self.shape[axis], self.cells.shape[axis]
            half_px = n_cells / (2 * self._ratio(scale))
            low = math.floor(n_pixels / 2 + drift - half_px) - margin_px
            high = math.ceil(n_pixels / 2 + drift + half_px) + margin_px
            low, high = max(low, 0), min(high, n_pixels)
            spans.append(slice(low, high) if low < high else slice(0, n_pixels))
        return spans[0], spans[1]

    def render(
        self, scale: float, drift_px: tuple[float, float], window: Window | None = None
    ) -> np.ndarray:
        """Template at `scale` and `drift_px` = (dx, dy), shape (H, W) or the window's."""
        wy = self._axis(0, scale, drift_px[1], window)[0]
        wx = self._axis(1, scale, drift_px[0], window)[0]
        return np.asarray(wy @ (wx @ self._cumulative_t).T) * self._normalization()

    def render_with_gradient(
        self, scale: float, drift_px: tuple[float, float], window: Window | None = None
    ) -> Rendered:
        """Template and its exact derivatives in scale, dx and dy (on `window`)."""
        wy, wy_scale, wy_drift = self._axis(0, scale, drift_px[1], window)
        wx, wx_scale, wx_drift = self._axis(1, scale, drift_px[0], window)
        norm = self._normalization()
        by_x = np.ascontiguousarray((wx @ self._cumulative_t).T) * norm  # (n_rows + 1, W)
        by_y_t = np.ascontiguousarray((wy @ self._cumulative).T) * norm  # (n_cols + 1, H)
        values = wy @ by_x
        d_scale = (wy_scale @ by_x) + (wx_scale @ by_y_t).T
        d_dx = (wx_drift @ by_y_t).T
        d_dy = wy_drift @ by_x
        return Rendered(values, d_scale, d_dx, d_dy)


def diffraction_pattern(
    mask: Mask,
    distance_mm: float,
    wavelength_mm: float,
    oversample: int = 4,
    margin_mm: float = 0.0,
) -> tuple[np.ndarray, float]:
    """Intensity of a unit plane wave through `mask` (amplitude √m) after `distance_mm`.

    The mask is sampled at `oversample` points per cell on a grid padded by `margin_mm` (default:
    eight Fresnel lengths √(λz)) and propagated (complex64) by the angular spectrum,
    exp(i·2πz(√(1/λ² − f²) − 1/λ)), evanescent waves dropped. Returns (intensity cells, sample
    pitch in mm); the intensity is 1 where the wave passes unobstructed.
    """
    if not (distance_mm > 0 and wavelength_mm > 0 and oversample >= 1):
        raise InputError(
            f"diffraction: expected distance_mm > 0, wavelength_mm > 0, oversample ≥ 1, got "
            f"{distance_mm}, {wavelength_mm}, {oversample}"
        )
    sample_mm = mask.pitch_mm / oversample
    margin_mm = margin_mm or 8 * math.sqrt(wavelength_mm * distance_mm)
    pad = math.ceil(margin_mm / sample_mm)
    field_in = np.kron(mask.cells, np.ones((oversample, oversample)))
    size = [scipy.fft.next_fast_len(n + 2 * pad) for n in field_in.shape]
    field_pad = np.zeros(size, dtype=np.complex64)
    top, left = (size[0] - field_in.shape[0]) // 2, (size[1] - field_in.shape[1]) // 2
    field_pad[top : top + field_in.shape[0], left : left + field_in.shape[1]] = np.sqrt(field_in)
    fy = scipy.fft.fftfreq(size[0], sample_mm)
    fx = scipy.fft.fftfreq(size[1], sample_mm)
    f2 = fy[:, None] ** 2 + fx[None, :] ** 2
    inverse_wavelength = 1.0 / wavelength_mm
    propagating = f2 < inverse_wavelength**2
    root = np.sqrt(np.where(propagating, inverse_wavelength**2 - f2, 0.0))
    # 2πz(√(1/λ² − f²) − 1/λ), written without cancellation.
    phase = -2 * np.pi * distance_mm * f2 / (inverse_wavelength + root)
    transfer = np.where(propagating, np.exp(1j * phase), 0).astype(np.complex64)
    spectrum = scipy.fft.fft2(field_pad, workers=-1) * transfer
    intensity = np.abs(scipy.fft.ifft2(spectrum, workers=-1)) ** 2
    # Centre the sampled pattern on the axis: crop symmetrically about the mask's centre.
    keep_y = min(top, size[0] - top - field_in.shape[0])
    keep_x = min(left, size[1] - left - field_in.shape[1])
    cropped = intensity[
        top - keep_y : top + field_in.shape[0] + keep_y,
        left - keep_x : left + field_in.shape[1] + keep_x,
    ]
    return cropped.astype(np.float64), sample_mm


def diffraction_template(
    mask: Mask,
    gap_mm: float,
    source_depth_mm: float,
    wavelength_mm: float,
    shape: tuple[int, int],
    pixel_pitch_mm: float,
) -> Template:
    """Template of the diffracted pattern of a point source at `source_depth_mm`, gap `gap_mm`.

    The pattern is the plane-wave Fresnel pattern at D·z_s/(z_s + D); the template applies the
    magnification M = (z_s + D)/z_s itself, as for the geometric template.
    """
    effective_mm = gap_mm * source_depth_mm / (source_depth_mm + gap_mm)
    cells, sample_mm = diffraction_pattern(mask, effective_mm, wavelength_mm)
    return Template(cells, sample_mm, (shape[0], shape[1]), pixel_pitch_mm)


class DiffractionTemplates:
    """Diffraction-aware templates for one source depth, cached by effective distance.

    `for_scale(M)` returns the template for the gap D = z_s·(M − 1), reusing the last one when
    its effective distance is within `relative_tolerance` of the one asked for.
    """

    def __init__(
        self,
        mask: Mask,
        source_depth_mm: float,
        wavelength_mm: float,
        shape: tuple[int, int],
        pixel_pitch_mm: float,
        relative_tolerance: float = 1e-4,
    ) -> None:
        self.mask = mask
        self.source_depth_mm = source_depth_mm
        self.wavelength_mm = wavelength_mm
        self.shape = (shape[0], shape[1])
        self.pixel_pitch_mm = pixel_pitch_mm
        self.relative_tolerance = relative_tolerance
        self._last: tuple[float, Template] | None = None

    def for_scale(self, scale: float) -> Template:
        """Template for the gap that `scale` implies at this source depth."""
        gap_mm = self.source_depth_mm * (scale - 1.0)
        if not gap_mm > 0:
            raise CalibrationError(
                f"scale: a registered scale of {scale} implies a gap of {gap_mm:.4g} mm, at or "
                "behind the mask (a point source at finite depth scales the mask by more than 1)"
            )
        distance = gap_mm * self.source_depth_mm / (self.source_depth_mm + gap_mm)
        if self._last is not None and abs(self._last[0] / distance - 1) < self.relative_tolerance:
            return self._last[1]
        template = diffraction_template(
            self.mask,
            gap_mm,
            self.source_depth_mm,
            self.wavelength_mm,
            self.shape,
            self.pixel_pitch_mm,
        )
        self._last = (distance, template)
        return template
