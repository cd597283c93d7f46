"""The mask-design cost: the 3D spectrum inside the achievable band, as a function of the cells.

Spectrum. K is the spectrum `zcam.recon.analysis.spectrum.kernel_spectrum` computes: the real
FFT (lengths L = next fast length per axis) of the cell-averaged kernel k̄ of m(α/σ) (or
m(α/σ)/σ² with fall-off) on a `KernelGrid`, under the separable Hann window (or without it:
the spectrum of the operator's kernel), kept here as the unshifted half spectrum
(L_z, L_y, L_x/2 + 1) with the FFT's frequency order. It is linear in the
mask's cells. For a mask of cells C (n_rows × n_cols, pitch c) and σ quadrature node q of plane
j (`zcam.recon.kernel.sigma_nodes`), the windowed kernel plane is Σ_q A_jq · C · B_jqᵀ, where
row i of A_jq (sparse, a few taps) holds the lengths (mm) of α_y voxel i's interval divided by σ
that fall in each cell row, times the Hann window along α_y and the node's scale (quadrature
weight × h_z(j) × (σ² or 1)/voxel area); B_jq likewise along x. A separable pair C = f gᵀ
therefore has the plane spectrum Σ_q (F_y A_jq f)(F_x B_jq g)ᵀ, one outer product per node, and

    K = FFT_σ[ Σ_pairs Σ_q Ŷ_jq ⊗ X̂_jq ],    Ŷ_jq = FFT_y(A_jq f),  X̂_jq = rFFT_x(B_jq g),

a batched product (N_σ, L_y, Q)·(N_σ, Q, L_x/2+1) and one FFT along σ (`SpectrumModel`). A
general mask goes through its windowed kernel planes and a 3D real FFT (`SpectrumModel.cells`).

Band. Inside |f_z| ≤ R_m·ρ (the butterfly, DESIGN.md §3) and ρ ≤ ρ_max (default the lateral
Nyquist frequency of the p̃ grid, 1/(2δ_p): the frequency the pixel pitch allows). For cells
inside the rectangle |x| ≤ a, |y| ≤ b the Radon transform r_ℓ(s, ψ) vanishes beyond the
rectangle's support function h(ψ) = a|cos ψ| + b|sin ψ| ≤ R_m, so K^P = −r_ℓ(−f_z/ρ)/(4π²ρ³)
vanishes for |f_z| > h(ψ)ρ = a|f_x| + b|f_y|: the band is that set (`Band`), the same for every
mask compared on one design extent. Sums over the half spectrum count each stored column for
the full-spectrum columns it stands for (1 or 2), so they equal sums over the whole spectrum.

Cost (DESIGN.md §3). For a circulant model i = k ⊛ t + n with white noise of variance σ² per
voxel and a white scene prior of power P per voxel, the Wiener (Tikhonov with λ = σ²/P)
estimate has the expected squared error Σ_f 1/(|K_f|²/σ² + 1/P) (per frequency the posterior
variance of a scalar Gaussian). Restricted to the band, that is `wiener_cost`; frequencies
outside the band carry nothing for any mask of the extent. Its gradient with respect to K is
∂C/∂K̄ = w·φ'(|K|²)·K with φ(x) = 1/(x/σ² + 1/P), and it reaches the cells through the adjoint
of the linear map above (`SpectrumModel.pair_gradient`, `SpectrumModel.cells_gradient`): exact,
up to rounding. The worst-case |K| over the band is `worst_case`.

Precision: "single" (float32/complex64, the default) or "double" (float64/complex128, for
gradient checks). Cost sums are accumulated in float64 either way.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import scipy.fft
import scipy.sparse

from zcam.config.errors import InputError
from zcam.recon.analysis.spectrum import WORKERS, hann
from zcam.recon.grids import Axis, KernelGrid
from zcam.recon.kernel import _check_sigma, _node_scales, sigma_nodes

Precision = Literal["single", "double"]

DTYPES = {"single": (np.float32, np.complex64), "double": (np.float64, np.complex128)}


def fft_lengths(grid: KernelGrid) -> tuple[int, int, int]:
    """The spectrum's FFT lengths: the next fast (real) length per axis, as `kernel_spectrum`."""
    z, y, x = (scipy.fft.next_fast_len(n, real=True) for n in grid.shape)
    return z, y, x


@dataclass(frozen=True)
class Band:
    """The achievable band of a design extent on a kernel grid, in the unshifted half spectrum.

    half_extent_mm: (b, a), the half extents along y and x of the cell array the band belongs
    to. rho_max: the largest lateral frequency (cycles per unit α). index: flat indices of the
    band's points in the half spectrum of shape `shape`; weights: the full-spectrum columns each
    stands for (1 or 2).
    """

    shape: tuple[int, int, int]
    half_extent_mm: tuple[float, float]
    rho_max: float
    index: np.ndarray
    weights: np.ndarray
    f_z_mm: np.ndarray = field(repr=False)
    f_y: np.ndarray = field(repr=False)
    f_x: np.ndarray = field(repr=False)

    @classmethod
    def for_grid(
        cls,
        grid: KernelGrid,
        half_extent_mm: tuple[float, float],
        rho_max: float | None = None,
    ) -> Band:
        """The band |f_z| ≤ a|f_x| + b|f_y|, ρ ≤ rho_max (default: the lateral Nyquist ρ)."""
        b, a = half_extent_mm
        if not (a > 0 and b > 0 and math.isfinite(a) and math.isfinite(b)):
            raise InputError(f"design extent: expected half extents > 0 mm, got {half_extent_mm}")
        lengths = fft_lengths(grid)
        f_z = scipy.fft.fftfreq(lengths[0], grid.sigma.step)
        f_y = scipy.fft.fftfreq(lengths[1], grid.alpha_y.step)
        f_x = scipy.fft.rfftfreq(lengths[2], grid.alpha_x.step)
        nyquist = min(1 / (2 * grid.alpha_y.step), 1 / (2 * grid.alpha_x.step))
        rho_max = nyquist if rho_max is None else rho_max
        if not 0 < rho_max <= nyquist * (1 + 1e-12):
            raise InputError(f"rho_max: expected 0 < ρ_max ≤ {nyquist:.6g}, got {rho_max}")
        lateral = np.hypot(f_y[:, None], f_x[None, :]) <= rho_max * (1 + 1e-12)
        reach = a * np.abs(f_x)[None, :] + b * np.abs(f_y)[:, None]
        inside = (np.abs(f_z)[:, None, None] <= reach[None] * (1 + 1e-12)) & lateral[None]
        columns = np.full(f_x.size, 2.0)
        columns[0] = 1.0
        if lengths[2] % 2 == 0:
            columns[-1] = 1.0
        index = np.flatnonzero(inside)
        weights = np.broadcast_to(columns, inside.shape).ravel()[index]
        shape = (lengths[0], lengths[1], f_x.size)
        return cls(shape, (b, a), float(rho_max), index, weights, f_z, f_y, f_x)

    @property
    def count(self) -> float:
        """Points of the full spectrum in the band (Σ weights)."""
        return float(self.weights.sum())

    def values(self, spectrum: np.ndarray) -> np.ndarray:
        """The half spectrum's values at the band's points."""
        return spectrum.reshape(-1)[self.index]

    def scatter(self, values: np.ndarray, dtype: type) -> np.ndarray:
        """A half spectrum that holds `values` at the band's points and 0 elsewhere."""
        out: np.ndarray = np.zeros(int(np.prod(self.shape)), dtype=dtype)
        out[self.index] = values
        return out.reshape(self.shape)

    def coordinates(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(f_z mm, f_y, f_x) of each band point."""
        iz, iy, ix = np.unravel_index(self.index, self.shape)
        return self.f_z_mm[iz], self.f_y[iy], self.f_x[ix]


@dataclass(frozen=True)
class Noise:
    """The Wiener cost's noise variance σ² per voxel and signal power P per voxel.

    `for_scene`: a scene of V lit voxels of unit value among N has P = V/N. Its brightest
    measurement is at most V·k̄, every shadow overlapping where the mask is open (k̄ the open
    kernel's value averaged over the σ planes: 1 for m(α/σ), the mean of 1/σ² with fall-off),
    and a dynamic range of D dB puts the noise at σ = V·k̄·10^(−D/20).
    """

    sigma2: float
    power: float

    def __post_init__(self) -> None:
        for name, value in (("noise variance", self.sigma2), ("signal power", self.power)):
            if not (math.isfinite(value) and value > 0):
                raise InputError(f"{name}: expected a finite value > 0, got {value}")

    @classmethod
    def for_scene(
        cls, dynamic_range_db: float, lit_voxels: float, scene_voxels: int, kernel_level: float
    ) -> Noise:
        if not 0 < lit_voxels <= scene_voxels:
            raise InputError(
                f"lit_voxels: expected 0 < V ≤ the scene's {scene_voxels} voxels, got {lit_voxels}"
            )
        sigma = lit_voxels * kernel_level * 10 ** (-dynamic_range_db / 20)
        return cls(sigma**2, lit_voxels / scene_voxels)

    @property
    def knee(self) -> float:
        """|K| = σ/√P, where a frequency's error falls to half its prior power P."""
        return math.sqrt(self.sigma2 / self.power)


def kernel_level(grid: KernelGrid, falloff: bool) -> float:
    """k̄: the open kernel's value averaged over the σ planes (1, or the mean of 1/σ²)."""
    return float(np.mean(grid.sigma.values**-2.0)) if falloff else 1.0


def wiener_terms(magnitude2: np.ndarray, noise: Noise) -> np.ndarray:
    """φ(|K|²) = 1/(|K|²/σ² + 1/P) per point, float64."""
    return 1.0 / (np.asarray(magnitude2, dtype=np.float64) / noise.sigma2 + 1.0 / noise.power)


def wiener_cost(band_values: np.ndarray, band: Band, noise: Noise) -> float:
    """C = Σ_band w·1/(|K|²/σ² + 1/P): the expected squared error of the Wiener estimate."""
    magnitude2 = np.square(np.abs(band_values), dtype=np.float64)
    return float(band.weights @ wiener_terms(magnitude2, noise))


def wiener_weights(band_values: np.ndarray, band: Band, noise: Noise) -> np.ndarray:
    """∂C/∂K̄ at the band's points: w·φ'(|K|²)·K, φ'(x) = −(1/σ²)/(x/σ² + 1/P)², in the
    precision of `band_values`."""
    terms = wiener_terms(np.square(np.abs(band_values)), noise)
    slope = np.square(terms, out=terms)
    slope *= band.weights
    slope *= -1 / noise.sigma2
    return slope.astype(band_values.real.dtype, copy=False) * band_values


def worst_case(band_values: np.ndarray) -> float:
    """min |K| over the band."""
    return float(np.min(np.abs(band_values)))


@dataclass(frozen=True)
class WienerCost:
    """`wiener_cost` and its weights ∂C/∂K̄ for one band and noise: band values ↦ (C, weights)."""

    band: Band
    noise: Noise

    def __call__(self, band_values: np.ndarray) -> tuple[float, np.ndarray]:
        return (
            wiener_cost(band_values, self.band, self.noise),
            wiener_weights(band_values, self.band, self.noise),
        )

    def value(self, band_values: np.ndarray) -> float:
        return wiener_cost(band_values, self.band, self.noise)


def gauss_nodes(sigma: Axis, count: int) -> tuple[np.ndarray, np.ndarray]:
    """`count` Gauss–Legendre nodes per σ voxel (shape (N_σ, count)) and weights summing to 1."""
    if count < 1:
        raise InputError(f"σ nodes per voxel: expected ≥ 1, got {count}")
    unit_nodes, unit_weights = np.polynomial.legendre.leggauss(count)
    return sigma.values[:, None] + sigma.step * unit_nodes[None, :] / 2, unit_weights / 2


def _flat(count: int) -> np.ndarray:
    return np.ones(count, np.float32)


def _interval_taps(
    edges: np.ndarray, sigmas: np.ndarray, n_cells: int, pitch_mm: float
) -> scipy.sparse.csr_matrix:
    """Sparse (len(sigmas)·(len(edges) − 1), n_cells): row (q, i) holds the length (mm) of the
    interval [edges_i, edges_{i+1}]/σ_q inside each cell (cells centred, of side `pitch_mm`)."""
    scaled = edges[None, :] / sigmas[:, None] / pitch_mm + n_cells / 2
    lo = np.minimum(scaled[:, :-1], scaled[:, 1:]).ravel()
    hi = np.maximum(scaled[:, :-1], scaled[:, 1:]).ravel()
    span = int(np.ceil(np.max(hi - lo))) + 1
    first = np.floor(lo).astype(np.int64)
    rows, cols, values = [], [], []
    for offset in range(span):
        cell = first + offset
        overlap = np.minimum(hi, cell + 1) - np.maximum(lo, cell)
        keep = (overlap > 0) & (cell >= 0) & (cell < n_cells)
        rows.append(np.flatnonzero(keep))
        cols.append(cell[keep])
        values.append(overlap[keep] * pitch_mm)
    return scipy.sparse.csr_matrix(
        (np.concatenate(values), (np.concatenate(rows), np.concatenate(cols))),
        shape=(lo.size, n_cells),
    )


class SpectrumModel:
    """K of masks of `shape` cells (rows ↔ y, columns ↔ x) of side `pitch_mm` on `grid`.

    `window`: the Hann window of the analysis spectrum (default), or none: the spectrum of the
    kernel the reconstruction's operator convolves with. `nodes`: Gauss nodes per σ voxel
    (default: the kernel's own quadrature). `precision`: "single" or "double".

    `rows` (sparse, (N_σ·Q·N_αy, n_rows)) and `cols` ((N_σ·Q·N_αx, n_cols)) are the maps A and B
    of the module docstring, stacked over planes j and nodes q, the windows and the node scales
    folded into `rows`. Transforms of factors have shape (N_σ, Q, L_y) and (N_σ, Q, L_x/2 + 1).
    """

    def __init__(
        self,
        grid: KernelGrid,
        shape: tuple[int, int],
        pitch_mm: float,
        *,
        falloff: bool = False,
        precision: Precision = "single",
        nodes: int | None = None,
        window: bool = True,
    ) -> None:
        _check_sigma(grid)
        if precision not in DTYPES:
            raise InputError(f"precision: expected single or double, got {precision!r}")
        self.grid, self.shape, self.pitch_mm, self.falloff = grid, tuple(shape), pitch_mm, falloff
        self.real, self.complex = DTYPES[precision]
        self.lengths = fft_lengths(grid)
        sigmas, weights = (
            sigma_nodes(grid.sigma) if nodes is None else gauss_nodes(grid.sigma, nodes)
        )
        self.n_nodes = sigmas.shape[1]
        scales = np.stack([_node_scales(plane, weights, grid, falloff) for plane in sigmas])
        taper = hann if window else _flat
        scales *= taper(grid.sigma.count)[:, None]
        row_weight = np.outer(scales.ravel(), taper(grid.alpha_y.count)).ravel()
        rows = _interval_taps(grid.alpha_y.edges, sigmas.ravel(), shape[0], pitch_mm)
        self.rows = (scipy.sparse.diags(row_weight) @ rows).tocsr()
        col_weight = np.tile(taper(grid.alpha_x.count).astype(np.float64), sigmas.size)
        cols = _interval_taps(grid.alpha_x.edges, sigmas.ravel(), shape[1], pitch_mm)
        self.cols = (scipy.sparse.diags(col_weight) @ cols).tocsr()

    def _blocks(self, values: np.ndarray, axis: Axis) -> np.ndarray:
        return values.reshape(self.grid.sigma.count, self.n_nodes, axis.count, *values.shape[1:])

    def row_transform(self, factor: np.ndarray) -> np.ndarray:
        """Ŷ = FFT_y(A f) for a row factor f (n_rows,), shape (N_σ, Q, L_y)."""
        taps = self._blocks(self.rows @ np.asarray(factor, np.float64), self.grid.alpha_y)
        return scipy.fft.fft(
            taps.astype(self.real), n=self.lengths[1], axis=-1, workers=WORKERS
        ).astype(self.complex, copy=False)

    def col_transform(self, factor: np.ndarray) -> np.ndarray:
        """X̂ = rFFT_x(B g) for a column factor g (n_cols,), shape (N_σ, Q, L_x/2 + 1)."""
        taps = self._blocks(self.cols @ np.asarray(factor, np.float64), self.grid.alpha_x)
        return scipy.fft.rfft(
            taps.astype(self.real), n=self.lengths[2], axis=-1, workers=WORKERS
        ).astype(self.complex, copy=False)

    def planes(self, row_hats: np.ndarray, col_hats: np.ndarray) -> np.ndarray:
        """G_j = Σ_q Ŷ_jq ⊗ X̂_jq summed over pairs: row_hats (N_σ, P·Q, L_y) and col_hats
        (N_σ, P·Q, L_x/2 + 1), pairs stacked along the node axis; shape (N_σ, L_y, L_x/2 + 1).
        A sum of outer products (the inner dimension is a few nodes, where a batched matrix
        product is slow)."""
        out = row_hats[:, 0, :, None] * col_hats[:, 0, None, :]
        for node in range(1, row_hats.shape[1]):
            out += row_hats[:, node, :, None] * col_hats[:, node, None, :]
        return out

    def spectrum_of_planes(self, planes: np.ndarray) -> np.ndarray:
        """K = FFT_σ of the plane spectra, the half spectrum (L_z, L_y, L_x/2 + 1)."""
        return scipy.fft.fft(planes, n=self.lengths[0], axis=0, workers=WORKERS)

    def pairs(self, pairs: list[tuple[np.ndarray, np.ndarray]]) -> np.ndarray:
        """K of the mask Σ f_r g_rᵀ given as (row factor, column factor) pairs."""
        rows = np.concatenate([self.row_transform(f) for f, _ in pairs], axis=1)
        cols = np.concatenate([self.col_transform(g) for _, g in pairs], axis=1)
        return self.spectrum_of_planes(self.planes(rows, cols))

    def kernel_planes(self, cells: np.ndarray) -> np.ndarray:
        """The windowed kernel Σ_q A_jq C B_jqᵀ of any cells, shape `grid.shape`, real."""
        cells = np.asarray(cells, np.float64)
        if cells.shape != self.shape:
            raise InputError(f"cells: expected shape {self.shape}, got {cells.shape}")
        n_sigma, q = self.grid.sigma.count, self.n_nodes
        ny, nx = self.grid.alpha_y.count, self.grid.alpha_x.count
        out = np.empty(self.grid.shape, self.real)
        for j in range(n_sigma):
            rows = self.rows[j * q * ny : (j + 1) * q * ny]
            cols = self.cols[j * q * nx : (j + 1) * q * nx]
            left = (rows @ cells).reshape(q, ny, self.shape[1])
            plane = np.zeros((ny, nx))
            for node in range(q):
                plane += (cols[node * nx : (node + 1) * nx] @ left[node].T).T
            out[j] = plane
        return out

    def cells(self, cells: np.ndarray) -> np.ndarray:
        """K of any cells through their windowed kernel planes and a 3D real FFT."""
        transform = scipy.fft.rfftn(self.kernel_planes(cells), s=self.lengths, workers=WORKERS)
        return transform.astype(self.complex, copy=False)

    def adjoint_planes(self, weights: np.ndarray, band: Band) -> np.ndarray:
        """U = FFT_σᴴ of the band weights ∂C/∂K̄ (scattered), shape (N_σ, L_y, L_x/2 + 1)."""
        full = band.scatter(weights, self.complex)
        back = scipy.fft.ifft(full, axis=0, workers=WORKERS, overwrite_x=True)
        back = back[: self.grid.sigma.count]
        back *= self.lengths[0]
        return back

    def row_gradient(self, adjoint: np.ndarray, col_hats: np.ndarray) -> np.ndarray:
        """∂C/∂f for the pairs' row factor with column transforms `col_hats` (N_σ, Q, L_xr)."""
        a = np.conj(np.matmul(adjoint, np.conj(col_hats).transpose(0, 2, 1)))  # (N_σ, L_y, Q)
        per_row = scipy.fft.fft(a, axis=1, workers=WORKERS)[:, : self.grid.alpha_y.count]
        taps = 2 * np.real(per_row).transpose(0, 2, 1).reshape(-1)
        return np.asarray(self.rows.T @ taps.astype(np.float64))

    def col_gradient(self, adjoint: np.ndarray, row_hats: np.ndarray) -> np.ndarray:
        """∂C/∂g for the pairs' column factor with row transforms `row_hats` (N_σ, Q, L_y)."""
        b = np.conj(np.matmul(np.conj(row_hats), adjoint))  # (N_σ, Q, L_xr)
        per_col = scipy.fft.fft(b, n=self.lengths[2], axis=2, workers=WORKERS)
        taps = 2 * np.real(per_col[:, :, : self.grid.alpha_x.count]).reshape(-1)
        return np.asarray(self.cols.T @ taps.astype(np.float64))

    def cells_gradient(self, weights: np.ndarray, band: Band) -> np.ndarray:
        """∂C/∂C_ab for any cells, from the band weights ∂C/∂K̄, shape `shape`."""
        full = band.scatter(2 * weights / band.weights, self.complex)
        image = scipy.fft.irfftn(full, s=self.lengths, workers=WORKERS)
        image *= float(np.prod(self.lengths))
        n_sigma, q = self.grid.sigma.count, self.n_nodes
        ny, nx = self.grid.alpha_y.count, self.grid.alpha_x.count
        out = np.zeros(self.shape)
        for j in range(n_sigma):
            rows = self.rows[j * q * ny : (j + 1) * q * ny]
            cols = self.cols[j * q * nx : (j + 1) * q * nx]
            plane = np.asarray(image[j, :ny, :nx], np.float64)
            for node in range(q):
                out += (
                    rows[node * ny : (node + 1) * ny].T
                    @ (cols[node * nx : (node + 1) * nx].T @ plane.T).T
                )
        return out
