"""What the analysis finds for one mask: `MaskAnalysis`, which the pipeline returns
(`analyze_kernel`) and the figures draw (`figures.figure_3`, `figure_4`)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from zcam.recon.analysis.continuous import AnalysisBand
from zcam.recon.analysis.spectrum import Spectrum
from zcam.recon.grids import Axis, KernelGrid
from zcam.recon.masks import Mask


@dataclass(frozen=True)
class MaskAnalysis:
    """Everything the figures and analysis.json need for one mask.

    mask, grid: the mask and the kernel grid analysed. spectrum: |K| of the windowed kernel.
    rho0: the radius (cycles per unit α) of the Radon check; psi: its angles (radians).
    slice_measured, slice_predicted: |K^P(ρ0, ψ, f_z)| and the band-limited |r_ℓ ∗ h|, each
    (len(psi), len(spectrum.f_z_mm)). radon_s, radon: r_ℓ(s, ψ) of the smoothed mask on the s
    axis (mm), (len(psi), radon_s.count). numbers: the figures of the mask's entry in
    analysis.json (without the bounds and coverage `analyze` adds). band: the continuous kernel's analysis band; lateral_curve (ρ, MTF(ρ)) and
    axial_curve (f_z in mm, MTF(f_z)): its marginal MTFs, normalized at their first sample.
    """

    mask: Mask
    grid: KernelGrid
    spectrum: Spectrum
    rho0: float
    psi: np.ndarray
    slice_measured: np.ndarray
    slice_predicted: np.ndarray
    radon_s: Axis
    radon: np.ndarray
    numbers: dict
    band: AnalysisBand
    lateral_curve: tuple[np.ndarray, np.ndarray]
    axial_curve: tuple[np.ndarray, np.ndarray]
