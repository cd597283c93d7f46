"""Resolution analysis of the 3D kernel (paper §4, DESIGN.md §3): spectrum, marginal MTFs, Radon
check, butterfly, coverage, and the per-mask pipeline.

Modules, each stating its conventions:

- `spectrum`: |K| of the Hann-windowed kernel on its `KernelGrid` (axes, signs, polar form).
- `butterfly`: the share of spectral energy inside |f_z| ≤ R_m·ρ.
- `radon`: r_ℓ, the Radon transform of the mask's Laplacian, exact from the cell corners, and
  the band-limited prediction of |K^P(ρ0, ψ, f_z)| it is checked against.
- `mtf`: marginal MTFs of the sampled spectrum and log-log slope fits.
- `continuous`: MTFs of the continuous kernel over the analysis band, where the tail laws
  MTF(ρ) ∝ ρ⁻² and MTF(f_z) ∝ f_z⁻¹ are measured, and the band's fit ranges.
- `coverage`: the spectrum a subset of the stack's frames keeps (a static sensor's).
- `mask_analysis`: `MaskAnalysis`, everything found for one mask.
- `pipeline`: `analyze_kernel` (one kernel → `MaskAnalysis`) and `analyze` (masks and grids →
  `MaskAnalyses`, whose `summary` is analysis.json and whose `write` draws the figures).
- `figures`: the paper's Fig. 3 and Fig. 4 for one mask, and the coverage figure (PNG).

Everything listed in `__all__` is importable from here. Importing this package imports numpy
and scipy but not matplotlib (`figures` imports it only when it draws).
"""

from zcam.recon.analysis.butterfly import DC_BINS, MARGIN_BINS, butterfly_fraction
from zcam.recon.analysis.continuous import (
    ANALYSIS_SPAN,
    AXIAL_RATIO,
    INTERMEDIATE_RATIO,
    LATERAL_RATIO,
    REACH_BUDGET,
    RESOLVE,
    AnalysisBand,
    analysis_band,
    continuous_axial_mtf,
    continuous_curves,
    continuous_lateral_mtf,
    corner_density_per_mm,
    corner_radius_mm,
    hann_sigma,
    tangent_angles,
)
from zcam.recon.analysis.coverage import frame_sets, spectrum_coverage
from zcam.recon.analysis.mask_analysis import MaskAnalysis
from zcam.recon.analysis.mtf import (
    SlopeFit,
    axial_fit_range,
    axial_mtf,
    fit_tail_slope,
    lateral_fit_range,
    lateral_mtf,
)
from zcam.recon.analysis.pipeline import (
    PAPER_MASKS,
    MaskAnalyses,
    analysis_grids,
    analyze,
    analyze_kernel,
    figure_stem,
    format_summary,
    parse_mask,
)
from zcam.recon.analysis.radon import (
    band_limited_radon,
    corner_deltas,
    correlation,
    default_angles,
    laplacian_radon,
    mask_laplacian,
)
from zcam.recon.analysis.spectrum import (
    WORKERS,
    Spectrum,
    hann,
    kernel_spectrum,
    polar_slice,
    rho_fz_map,
    window,
)

__all__ = [
    "ANALYSIS_SPAN",
    "AXIAL_RATIO",
    "DC_BINS",
    "INTERMEDIATE_RATIO",
    "LATERAL_RATIO",
    "MARGIN_BINS",
    "PAPER_MASKS",
    "REACH_BUDGET",
    "RESOLVE",
    "WORKERS",
    "AnalysisBand",
    "MaskAnalyses",
    "MaskAnalysis",
    "SlopeFit",
    "Spectrum",
    "analysis_band",
    "analysis_grids",
    "analyze",
    "analyze_kernel",
    "axial_fit_range",
    "axial_mtf",
    "band_limited_radon",
    "butterfly_fraction",
    "continuous_axial_mtf",
    "continuous_curves",
    "continuous_lateral_mtf",
    "corner_deltas",
    "corner_density_per_mm",
    "corner_radius_mm",
    "correlation",
    "default_angles",
    "figure_stem",
    "fit_tail_slope",
    "format_summary",
    "frame_sets",
    "hann",
    "hann_sigma",
    "kernel_spectrum",
    "laplacian_radon",
    "lateral_fit_range",
    "lateral_mtf",
    "mask_laplacian",
    "parse_mask",
    "polar_slice",
    "rho_fz_map",
    "spectrum_coverage",
    "tangent_angles",
    "window",
]
