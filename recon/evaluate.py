"""Judging a reconstruction against known point sources, in voxels of the scene grid.

For each true point (x, y, z) mm, its model position is (z̃, ỹ, x̃) = (1/z, y/z, x/z), at the
fractional voxel index (z̃ − z̃_0)/Δ, (ỹ − ỹ_0)/δ, (x̃ − x̃_0)/δ. `locate_points` takes the
brightest 3×3×3 local maximum of the volume within a search window around that index, and
reports its offset from the truth in voxels, and the axial FWHM: the number of voxels along z̃
through the peak, contiguous with it, at or above half its value. A point with no local maximum
in the window is reported as not found (offsets NaN).

Offsets and widths are also given in micrometres at the point's depth z: a voxel spans
z²·Δz̃ in z (since z = 1/z̃, to first order), and z·δ in y and x (since y = ỹ·z).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.ndimage as ndi

from zcam.recon.grids import SceneGrid


@dataclass(frozen=True)
class PointReport:
    """How one true point shows in a volume (offsets in voxels: found − true)."""

    true_index: tuple[float, float, float]
    found_index: tuple[int, int, int] | None
    offset_voxels: tuple[float, float, float]
    axial_fwhm_voxels: int
    voxel_um: tuple[float, float, float] = (np.nan, np.nan, np.nan)
    """Size of one voxel (z, y, x) in µm at the true point's depth."""

    @property
    def offset_um(self) -> tuple[float, float, float]:
        """Offsets (z, y, x) in µm, found − true, at the true point's depth.

        z grows away from the mask while z̃ = 1/z shrinks, so a positive z̃ offset (in voxels)
        is a negative z offset here.
        """
        (oz, oy, ox), (vz, vy, vx) = self.offset_voxels, self.voxel_um
        return (-oz * vz, oy * vy, ox * vx)

    @property
    def axial_fwhm_um(self) -> float:
        """The axial FWHM in µm at the true point's depth."""
        return self.axial_fwhm_voxels * self.voxel_um[0]

    @property
    def found(self) -> bool:
        return self.found_index is not None

    def within(self, lateral_voxels: float, axial_voxels: float) -> bool:
        """Found, and within the given distances of the truth (lateral in x̃ and ỹ)."""
        dz, dy, dx = self.offset_voxels
        return (
            self.found
            and abs(dy) <= lateral_voxels
            and abs(dx) <= lateral_voxels
            and abs(dz) <= axial_voxels
        )


def true_indices(points_mm: np.ndarray, grid: SceneGrid) -> np.ndarray:
    """Fractional voxel indices (K, 3) as (z̃, ỹ, x̃) of points (K, 3) given as (x, y, z) mm."""
    points_mm = np.asarray(points_mm, dtype=np.float64).reshape(-1, 3)
    z_tilde = 1.0 / points_mm[:, 2]
    return np.stack(
        [
            (z_tilde - grid.z_tilde.start) / grid.z_tilde.step,
            (points_mm[:, 1] * z_tilde - grid.x_tilde_y.start) / grid.x_tilde_y.step,
            (points_mm[:, 0] * z_tilde - grid.x_tilde_x.start) / grid.x_tilde_x.step,
        ],
        axis=1,
    )


def voxel_size_um(grid: SceneGrid, depth_mm: float) -> tuple[float, float, float]:
    """Size (z, y, x) in µm of one voxel of `grid` at depth `depth_mm`."""
    return (
        1e3 * depth_mm**2 * grid.z_tilde.step,
        1e3 * depth_mm * grid.x_tilde_y.step,
        1e3 * depth_mm * grid.x_tilde_x.step,
    )


def axial_fwhm(volume: np.ndarray, index: tuple[int, int, int]) -> int:
    """Voxels along z̃ through `index`, contiguous with it, at or above half its value."""
    profile = volume[:, index[1], index[2]]
    half = profile[index[0]] / 2
    low = index[0]
    while low > 0 and profile[low - 1] >= half:
        low -= 1
    high = index[0]
    while high < profile.size - 1 and profile[high + 1] >= half:
        high += 1
    return high - low + 1


def locate_points(
    volume: np.ndarray,
    grid: SceneGrid,
    points_mm: np.ndarray,
    window_voxels: tuple[int, int, int] = (4, 3, 3),
) -> list[PointReport]:
    """The brightest local maximum near each true point (window half-sizes in z̃, ỹ, x̃)."""
    volume = np.asarray(volume, dtype=np.float32)
    is_peak = (volume == ndi.maximum_filter(volume, size=3, mode="constant", cval=-np.inf)) & (
        volume > 0
    )
    reports = []
    points_mm = np.asarray(points_mm, dtype=np.float64).reshape(-1, 3)
    for truth, point in zip(true_indices(points_mm, grid), points_mm, strict=True):
        voxel_um = voxel_size_um(grid, float(point[2]))
        centre = np.rint(truth).astype(int)
        low = np.maximum(centre - window_voxels, 0)
        high = np.minimum(centre + window_voxels + 1, volume.shape)
        region = tuple(slice(a, b) for a, b in zip(low, high, strict=True))
        candidates = np.argwhere(is_peak[region])
        if candidates.size == 0:
            reports.append(PointReport(tuple(truth), None, (np.nan, np.nan, np.nan), 0, voxel_um))
            continue
        values = volume[region][tuple(candidates.T)]
        best_z, best_y, best_x = (int(v) for v in candidates[np.argmax(values)] + low)
        best = (best_z, best_y, best_x)
        dz, dy, dx = (float(b - t) for b, t in zip(best, truth, strict=True))
        offset = (dz, dy, dx)
        fwhm = axial_fwhm(volume, best)
        reports.append(PointReport(tuple(truth), best, offset, fwhm, voxel_um))
    return reports
