"""Amplitude masks as piecewise-constant cells in physical coordinates.

Conventions (shared with ../shared/fixtures): the mask lies in the plane z = 0, centred on the
optical axis. `cells[a, b]` (row a, column b) is the transmission of the square of side
`pitch_mm` centred at ((b − (n_cols−1)/2)·pitch, (a − (n_rows−1)/2)·pitch); x runs along columns,
y along rows, both in mm. Outside the cells the mask is opaque (0).

Because m is piecewise constant, its cumulative integral F(x, y) = ∫∫_{x'<x, y'<y} m is exactly
bilinear inside each cell. Box integrals over any rectangles therefore come exactly from F
interpolated bilinearly at the rectangles' corners; on a tensor grid of corners this is two thin
sparse matrix products, W_y · C · W_xᵀ, which is how `box_integrals` and `cell_average` work and
what the 3D kernel builds on.

Many masks are sums of a few separable terms, m(x, y) = Σ_r f_r(y)·g_r(x) with f_r, g_r piecewise
constant on the cells (a pinhole or a stereo pair: one term; `mseq-2-N`: two, b bᵀ + (1−b)(1−b)ᵀ).
`Mask.separable` finds such a decomposition of `cells` (pivoted Gram–Schmidt on the columns,
stopping when the remainder is below a relative tolerance), and `SeparableMask` integrates it
exactly: a box integral is Σ_r (∫ f_r over the y-interval)·(∫ g_r over the x-interval), each a
1D cumulative sum interpolated linearly.

Named masks (`mask_from_name`): `pinhole`, `stereo`, `aperture`, `mseq-2-N` (the physical
transmission max(0, s sᵀ) with s = 2b − 1 and b SciPy's `max_len_seq(N)`), `mseq-2-N:signed`
(the ±1 pattern s sᵀ, for analysis only), `random`, `mura`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import scipy.signal
import scipy.sparse

from zcam.config.errors import InputError
from zcam.config.optics import (
    ApertureMask,
    FileMask,
    MaskSettings,
    MSequenceMask,
    MuraMask,
    PinholeMask,
    RandomMask,
    StereoMask,
)


@dataclass(frozen=True, eq=False)
class Mask:
    """A mask: `cells` (rows ↔ y, columns ↔ x) of side `pitch_mm`, centred on the axis."""

    cells: np.ndarray
    pitch_mm: float
    name: str = "mask"
    _cumulative: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        cells = np.asarray(self.cells, dtype=np.float64)
        if cells.ndim != 2 or cells.size == 0:
            raise InputError(f"mask cells: expected a non-empty 2D array, got shape {cells.shape}")
        if not np.all(np.isfinite(cells)):
            raise InputError("mask cells: expected finite values")
        if not (self.pitch_mm > 0 and math.isfinite(self.pitch_mm)):
            raise InputError(f"mask pitch_mm: expected > 0, got {self.pitch_mm}")
        cells.setflags(write=False)
        object.__setattr__(self, "cells", cells)
        cumulative = np.zeros((cells.shape[0] + 1, cells.shape[1] + 1))
        cumulative[1:, 1:] = cells.cumsum(0).cumsum(1) * self.pitch_mm**2
        object.__setattr__(self, "_cumulative", cumulative)

    @property
    def shape(self) -> tuple[int, int]:
        return self.cells.shape

    @property
    def half_extent_mm(self) -> tuple[float, float]:
        """Half-width of the cell array along (y, x), in mm."""
        return (self.shape[0] * self.pitch_mm / 2, self.shape[1] * self.pitch_mm / 2)

    @property
    def support_radius_mm(self) -> float:
        """R_m: radius of the smallest centred disc holding every non-zero cell."""
        rows, cols = np.nonzero(self.cells)
        if rows.size == 0:
            return 0.0
        y = (rows - (self.shape[0] - 1) / 2) * self.pitch_mm
        x = (cols - (self.shape[1] - 1) / 2) * self.pitch_mm
        half = self.pitch_mm / 2
        return float(np.max(np.hypot(np.abs(x) + half, np.abs(y) + half)))

    def transmission(self, x_mm: np.ndarray, y_mm: np.ndarray) -> np.ndarray:
        """Point values m(x, y) (on a cell edge, the cell above and to the right)."""
        x_mm, y_mm = np.broadcast_arrays(
            np.asarray(x_mm, dtype=np.float64), np.asarray(y_mm, dtype=np.float64)
        )
        col = np.floor(x_mm / self.pitch_mm + self.shape[1] / 2).astype(np.int64)
        row = np.floor(y_mm / self.pitch_mm + self.shape[0] / 2).astype(np.int64)
        inside = (col >= 0) & (col < self.shape[1]) & (row >= 0) & (row < self.shape[0])
        values = np.zeros(col.shape)
        values[inside] = self.cells[row[inside], col[inside]]
        return values

    def _corner_weights(self, edges_mm: np.ndarray, n_cells: int) -> scipy.sparse.csr_matrix:
        """Sparse linear interpolation from cell corners (n_cells + 1 of them) to `edges_mm`."""
        position = np.clip(
            np.asarray(edges_mm, dtype=np.float64) / self.pitch_mm + n_cells / 2, 0, n_cells
        )
        left = np.minimum(np.floor(position).astype(np.int64), max(n_cells - 1, 0))
        frac = position - left
        rows = np.repeat(np.arange(position.size), 2)
        cols = np.stack([left, left + 1], axis=1).ravel()
        weights = np.stack([1 - frac, frac], axis=1).ravel()
        return scipy.sparse.csr_matrix((weights, (rows, cols)), shape=(position.size, n_cells + 1))

    def cumulative_integral(self, x_edges_mm: np.ndarray, y_edges_mm: np.ndarray) -> np.ndarray:
        """F(x_j, y_i) = ∫∫_{x<x_j, y<y_i} m dx dy (mm²) on the tensor grid, shape (len(y), len(x))."""
        weights_y = self._corner_weights(y_edges_mm, self.shape[0])
        weights_x = self._corner_weights(x_edges_mm, self.shape[1])
        partial = weights_y @ self._cumulative
        return np.asarray((weights_x @ partial.T).T)

    def box_integrals(self, x_edges_mm: np.ndarray, y_edges_mm: np.ndarray) -> np.ndarray:
        """∫∫ m over each rectangle between consecutive edges (mm²), shape (len(y)−1, len(x)−1).

        Edges may be descending (as when they are divided by a negative σ); the result is then
        the integral with the orientation's sign, positive when both axes are descending.
        """
        cumulative = self.cumulative_integral(x_edges_mm, y_edges_mm)
        return np.diff(np.diff(cumulative, axis=0), axis=1)

    def cell_average(self, x_edges_mm: np.ndarray, y_edges_mm: np.ndarray) -> np.ndarray:
        """Mean transmission over each rectangle of the grid, shape (len(y)−1, len(x)−1)."""
        area = np.outer(np.diff(y_edges_mm), np.diff(x_edges_mm))
        return self.box_integrals(x_edges_mm, y_edges_mm) / area

    def separable(self, max_rank: int, rtol: float) -> SeparableMask | None:
        """`cells` as at most `max_rank` separable terms, or None when it needs more.

        The terms reproduce `cells` to a Frobenius norm of `rtol`·‖cells‖ (exactly, up to
        rounding, for a mask of rank ≤ `max_rank`).
        """
        residual = self.cells.copy()
        tolerance = rtol**2 * float(np.sum(self.cells**2))
        basis: list[np.ndarray] = []
        while float(np.sum(residual**2)) > tolerance:
            if len(basis) == max_rank:
                return None
            column = residual[:, np.argmax(np.sum(residual**2, axis=0))]
            direction = column / np.linalg.norm(column)
            residual -= np.outer(direction, direction @ residual)
            basis.append(direction)
        rows = np.array(basis).reshape(len(basis), self.shape[0])
        return SeparableMask(rows, rows @ self.cells, self.pitch_mm)


def _interval_integrals(factors: np.ndarray, pitch_mm: float, edges_mm: np.ndarray) -> np.ndarray:
    """∫ of each piecewise-constant factor (rows of `factors`, on centred cells) over intervals.

    `edges_mm` has any shape (..., E) and any order; the result is (R, ..., E−1), negative for
    descending edges. Outside the cells the factors are 0.
    """
    edges_mm = np.asarray(edges_mm, dtype=np.float64)
    n_terms, n_cells = factors.shape
    corners_mm = (np.arange(n_cells + 1) - n_cells / 2) * pitch_mm
    cumulative = np.zeros((n_terms, n_cells + 1))
    cumulative[:, 1:] = np.cumsum(factors, axis=1) * pitch_mm
    out = np.empty((n_terms, *edges_mm.shape[:-1], edges_mm.shape[-1] - 1))
    for term, values in enumerate(cumulative):
        out[term] = np.diff(np.interp(edges_mm, corners_mm, values), axis=-1)
    return out


@dataclass(frozen=True)
class SeparableMask:
    """cells = Σ_r row_factors[r] ⊗ col_factors[r]: shapes (R, n_rows) and (R, n_cols)."""

    row_factors: np.ndarray
    col_factors: np.ndarray
    pitch_mm: float

    @property
    def rank(self) -> int:
        return self.row_factors.shape[0]

    @property
    def cells(self) -> np.ndarray:
        """The cells the terms reproduce, shape (n_rows, n_cols)."""
        return self.row_factors.T @ self.col_factors

    def row_integrals(self, y_edges_mm: np.ndarray) -> np.ndarray:
        """∫ f_r dy (mm) between consecutive y edges (last axis), shape (R, ..., E−1)."""
        return _interval_integrals(self.row_factors, self.pitch_mm, y_edges_mm)

    def col_integrals(self, x_edges_mm: np.ndarray) -> np.ndarray:
        """∫ g_r dx (mm) between consecutive x edges (last axis), shape (R, ..., E−1)."""
        return _interval_integrals(self.col_factors, self.pitch_mm, x_edges_mm)


def max_length_sequence(order: int) -> np.ndarray:
    """The binary maximal-length sequence b (length 2^order − 1) of SciPy's default state and taps."""
    return scipy.signal.max_len_seq(order)[0].astype(np.int8)


def mseq_cells(order: int, signed: bool = False) -> np.ndarray:
    """Separable M-sequence pattern: s sᵀ with s = 2b − 1, or max(0, s sᵀ) when not signed."""
    s = 2.0 * max_length_sequence(order) - 1.0
    pattern = np.outer(s, s)
    return pattern if signed else np.maximum(pattern, 0.0)


def mura_cells(size: int) -> np.ndarray:
    """MURA of prime side `size` (Gottesman & Fenimore 1989): row 0 closed, column 0 open."""
    residues = {(k * k) % size for k in range(1, size)}
    c = np.array([1 if i in residues else -1 for i in range(size)])
    cells = (np.outer(c, c) == 1).astype(np.float64)
    cells[0, :] = 0.0
    cells[1:, 0] = 1.0
    return cells


def stereo_cells(pitch_mm: float, separation_mm: float) -> np.ndarray:
    """Two single open cells, `separation_mm` apart centre to centre along x."""
    gap_cells = round(separation_mm / pitch_mm)
    if gap_cells < 1 or not math.isclose(gap_cells * pitch_mm, separation_mm, rel_tol=1e-6):
        raise InputError(
            f"mask.separation_mm: expected a positive multiple of pitch_mm ({pitch_mm}), got {separation_mm}"
        )
    cells = np.zeros((1, gap_cells + 1))
    cells[0, [0, -1]] = 1.0
    return cells


def aperture_cells(pitch_mm: float, diameter_mm: float) -> np.ndarray:
    """Cells whose centre lies inside a centred disc of `diameter_mm`."""
    n = max(1, math.ceil(diameter_mm / pitch_mm))
    centres = (np.arange(n) - (n - 1) / 2) * pitch_mm
    return (np.hypot(centres[:, None], centres[None, :]) <= diameter_mm / 2).astype(np.float64)


def random_cells(n_cells: int, fill: float, seed: int) -> np.ndarray:
    """Seeded random binary cells, open with probability `fill`."""
    return (np.random.default_rng(seed).random((n_cells, n_cells)) < fill).astype(np.float64)


MAX_MASK_IMAGE_PIXELS = 100_000_000
"""The most pixels a mask image may have (a sensor's own cap): its header is checked before
it is decoded, so a PNG or TIFF that claims 40000 × 40000 pixels in a few bytes is refused."""


def _image_pixels(path: Path) -> int:
    """The pixels a PNG's IHDR or a TIFF's page headers say the image has."""
    import tifffile

    if path.suffix.lower() in (".tif", ".tiff"):
        try:
            with tifffile.TiffFile(path) as tif:
                return sum(math.prod(page.shape) for page in tif.pages)
        except (tifffile.TiffFileError, ValueError, IndexError) as exc:
            raise InputError(f"{path}: cannot read as a TIFF image ({exc})") from None
    with open(path, "rb") as handle:
        head = handle.read(24)
    if head[:8] != b"\x89PNG\r\n\x1a\n" or head[12:16] != b"IHDR":
        raise InputError(f"{path}: cannot read as an image (expected PNG or TIFF)")
    return int.from_bytes(head[16:20], "big") * int.from_bytes(head[20:24], "big")


def read_mask_image(path: Path) -> np.ndarray:
    """Transmission cells from a PNG or TIFF image: grayscale value divided by the maximum.
    Only a plain file is opened (a FIFO would block), and one whose header claims more than
    `MAX_MASK_IMAGE_PIXELS` is refused before it is decoded."""
    import cv2
    import tifffile

    if not path.exists():
        raise InputError(f"{path}: mask image not found")
    if not path.is_file():
        raise InputError(f"{path}: expected a mask image file, got a folder, FIFO or device")
    pixels = _image_pixels(path)
    if pixels > MAX_MASK_IMAGE_PIXELS:
        raise InputError(
            f"{path}: the mask image claims {pixels} pixels, more than {MAX_MASK_IMAGE_PIXELS}"
        )
    if path.suffix.lower() in (".tif", ".tiff"):
        image: np.ndarray | None = tifffile.imread(path)
    else:
        image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if image is None:
            raise InputError(f"{path}: cannot read as an image (expected PNG or TIFF)")
        if image.ndim == 3:
            image = cv2.cvtColor(image[..., :3], cv2.COLOR_BGR2GRAY)
    image = np.asarray(image, dtype=np.float64)
    if image.ndim != 2:
        raise InputError(f"{path}: expected a single-channel 2D image, got shape {image.shape}")
    peak = image.max()
    if not peak > 0:
        raise InputError(f"{path}: the mask image is entirely opaque")
    return image / peak


def mask_from_settings(settings: MaskSettings, base_dir: Path | None = None) -> Mask:
    """Build the mask a profile describes; relative file paths resolve against `base_dir`."""
    pitch = settings.pitch_mm
    match settings:
        case PinholeMask():
            return Mask(np.ones((1, 1)), pitch, "pinhole")
        case StereoMask():
            return Mask(stereo_cells(pitch, settings.separation_mm), pitch, "stereo")
        case ApertureMask():
            return Mask(aperture_cells(pitch, settings.diameter_mm), pitch, "aperture")
        case MSequenceMask():
            suffix = ":signed" if settings.signed else ""
            return Mask(
                mseq_cells(settings.order, settings.signed),
                pitch,
                f"mseq-2-{settings.order}{suffix}",
            )
        case RandomMask():
            return Mask(
                random_cells(settings.n_cells, settings.fill, settings.seed), pitch, "random"
            )
        case MuraMask():
            return Mask(mura_cells(settings.size), pitch, f"mura-{settings.size}")
        case FileMask():
            path = (
                settings.path
                if settings.path.is_absolute() or base_dir is None
                else base_dir / settings.path
            )
            return Mask(read_mask_image(path), pitch, path.name)
    raise InputError(f"mask.kind: unknown mask {settings!r}")


DEFAULT_PITCH_MM = {
    "pinhole": 0.1,
    "stereo": 0.1,
    "aperture": 0.01,
    "mseq": 0.03,
    "random": 0.03,
    "mura": 0.03,
}


def mask_from_name(name: str, pitch_mm: float | None = None) -> Mask:
    """A named mask: `pinhole`, `stereo`, `aperture`, `mseq-2-N[:signed]`, `random`, `mura`."""
    base, _, variant = name.partition(":")
    if base.startswith("mseq-2-"):
        order_text = base.removeprefix("mseq-2-")
        if not order_text.isdigit() or not 2 <= int(order_text) <= 16:
            raise InputError(f"mask {name!r}: expected mseq-2-N with 2 ≤ N ≤ 16")
        if variant not in ("", "signed"):
            raise InputError(f"mask {name!r}: the only variant is ':signed'")
        settings = MSequenceMask(
            pitch_mm=pitch_mm or DEFAULT_PITCH_MM["mseq"],
            order=int(order_text),
            signed=variant == "signed",
        )
        return mask_from_settings(settings)
    kinds = {
        "pinhole": PinholeMask,
        "stereo": StereoMask,
        "aperture": ApertureMask,
        "random": RandomMask,
        "mura": MuraMask,
    }
    if base not in kinds or variant:
        raise InputError(
            f"mask {name!r}: expected one of pinhole, stereo, aperture, mseq-2-N, mseq-2-N:signed, random, mura"
        )
    return mask_from_settings(kinds[base](pitch_mm=pitch_mm or DEFAULT_PITCH_MM[base]))
