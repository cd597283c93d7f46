"""Figures of the resolution analysis, after the paper's Fig. 3 and Fig. 4 (matplotlib, PNG).

Axes carry the analysis' units: mask coordinates in mm, Radon offset s in mm, ψ in degrees,
ρ in cycles per unit of α (p̃), f_z in cycles per mm⁻¹ of z̃ (mm).

Each figure is a `matplotlib.figure.Figure` saved to a file, without pyplot: nothing here picks
or changes the matplotlib backend, no window opens, and matplotlib is imported only when a
figure is drawn (so importing this module, or `zcam --help`, does not import it).
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from zcam.recon.analysis.mask_analysis import MaskAnalysis
from zcam.recon.analysis.radon import mask_laplacian
from zcam.recon.analysis.spectrum import rho_fz_map

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

MAX_LAPLACIAN_PIXELS = 1024


def blank_figure(size_in: tuple[float, float]) -> Figure:
    """A constrained-layout figure of `size_in` inches, outside pyplot (saved, never shown)."""
    from matplotlib.figure import Figure

    return Figure(figsize=size_in, layout="constrained")


def _laplacian_panel(axis: Axes, analysis: MaskAnalysis) -> None:
    mask = analysis.mask
    pixel = max(mask.pitch_mm / 4, 2 * max(mask.half_extent_mm) / MAX_LAPLACIAN_PIXELS)
    image, half = mask_laplacian(mask, pixel, smoothing_mm=pixel)
    limit = float(np.percentile(np.abs(image), 99.5)) or 1.0
    axis.imshow(
        image,
        cmap="RdBu_r",
        vmin=-limit,
        vmax=limit,
        origin="lower",
        extent=(-half, half, -half, half),
    )
    axis.set(title="∇²m (smoothed)", xlabel="x (mm)", ylabel="y (mm)")


def figure_3(analysis: MaskAnalysis, path: Path) -> None:
    """Mask, Laplacian, Radon transform, ψ–f_z slices at ρ0 (measured, predicted), butterfly map."""
    mask, spectrum = analysis.mask, analysis.spectrum
    radius = mask.support_radius_mm
    fig = blank_figure((15, 9))
    axes = fig.subplots(2, 3)
    half_y, half_x = mask.half_extent_mm
    axes[0, 0].imshow(
        mask.cells, cmap="gray", origin="lower", extent=(-half_x, half_x, -half_y, half_y)
    )
    axes[0, 0].set(
        title=f"mask {mask.name} (R_m = {radius:.3g} mm)", xlabel="x (mm)", ylabel="y (mm)"
    )
    _laplacian_panel(axes[0, 1], analysis)
    psi_deg = np.degrees(analysis.psi)
    s = analysis.radon_s.values
    keep = np.abs(s) <= 1.2 * radius + 4 * analysis.radon_s.step
    limit = float(np.percentile(np.abs(analysis.radon[:, keep]), 99.5)) or 1.0
    axes[0, 2].imshow(
        analysis.radon[:, keep],
        aspect="auto",
        cmap="RdBu_r",
        vmin=-limit,
        vmax=limit,
        origin="lower",
        extent=(s[keep][0], s[keep][-1], psi_deg[0], psi_deg[-1]),
    )
    axes[0, 2].set(title="r_ℓ(s, ψ) of ∇²m (smoothed pitch/2)", xlabel="s (mm)", ylabel="ψ (°)")
    extent = (spectrum.f_z_mm[0], spectrum.f_z_mm[-1], psi_deg[0], psi_deg[-1])
    numbers = analysis.numbers["radon"]
    for axis, values, title in (
        (axes[1, 0], analysis.slice_measured, f"|K^P(ρ0 = {analysis.rho0:.3g}, ψ, f_z)|"),
        (
            axes[1, 1],
            analysis.slice_predicted,
            f"|r_ℓ ∗ h(−f_z/ρ0, ψ)| (corr. {numbers['correlation_band_limited']:.3f})",
        ),
    ):
        axis.imshow(values, aspect="auto", origin="lower", extent=extent, cmap="magma")
        axis.axvline(radius * analysis.rho0, color="c", lw=0.8)
        axis.axvline(-radius * analysis.rho0, color="c", lw=0.8)
        reach = max(2 * radius * analysis.rho0, 12 * spectrum.f_z_step_mm)
        axis.set_xlim(-min(reach, spectrum.f_z_nyquist_mm), min(reach, spectrum.f_z_nyquist_mm))
        axis.set(title=title, xlabel="f_z (mm)", ylabel="ψ (°)")
    rho, values = rho_fz_map(spectrum)
    logged = np.log10(np.maximum(values, values.max() * 1e-8))
    axes[1, 2].imshow(
        logged,
        aspect="auto",
        origin="lower",
        cmap="viridis",
        extent=(rho[0], rho[-1], spectrum.f_z_mm[0], spectrum.f_z_mm[-1]),
    )
    axes[1, 2].plot(rho, radius * rho, "w--", lw=1, label="|f_z| = R_m·ρ")
    axes[1, 2].plot(rho, -radius * rho, "w--", lw=1)
    axes[1, 2].set_ylim(spectrum.f_z_mm[0], spectrum.f_z_mm[-1])
    axes[1, 2].legend(loc="upper left", fontsize=8)
    axes[1, 2].set(title="log₁₀ ∫|K^P| dψ", xlabel="ρ (cycles per unit p̃)", ylabel="f_z (mm)")
    fig.savefig(path, dpi=90)


def _mtf_panel(
    axis: Axes,
    frequency: np.ndarray,
    mtf: np.ndarray,
    fit: dict,
    key: str,
    reference: float,
    label: str,
) -> None:
    positive = (frequency > 0) & (mtf > 0)
    axis.loglog(frequency[positive], mtf[positive], "k-", lw=1.2, label="MTF")
    lo, hi = fit[key]
    anchor = float(np.interp(lo, frequency, mtf))
    span = np.array([lo, hi])
    axis.loglog(
        span,
        anchor * (span / lo) ** fit["value"],
        "r-",
        lw=2,
        label=f"fit slope {fit['value']:.2f} on [{lo:.3g}, {hi:.3g}]",
    )
    axis.loglog(
        span, anchor * (span / lo) ** reference, "b--", lw=1, label=f"reference slope {reference:g}"
    )
    axis.set(xlabel=label, ylabel="MTF (normalized)")
    axis.legend(fontsize=8)


def figure_4(analysis: MaskAnalysis, path: Path) -> None:
    """Lateral and axial MTFs on log-log axes with their fits and the reference slopes."""
    fig = blank_figure((11, 4.5))
    axes = fig.subplots(1, 2)
    rho, lateral = analysis.lateral_curve
    f_z, axial = analysis.axial_curve
    _mtf_panel(
        axes[0],
        rho,
        lateral,
        analysis.numbers["lateral_slope"],
        "fit_rho",
        -2.0,
        "ρ (cycles per unit p̃)",
    )
    _mtf_panel(axes[1], f_z, axial, analysis.numbers["axial_slope"], "fit_f_z_mm", -1.0, "f_z (mm)")
    lo, hi = analysis.band.sigma_lo_mm, analysis.band.sigma_hi_mm
    window = f"σ ∈ [{lo:.2f}, {hi:.2f}] mm⁻¹, {analysis.band.regime}"
    axes[0].set_title(f"{analysis.mask.name}: lateral MTF(ρ), {window}", fontsize=9)
    axes[1].set_title(f"{analysis.mask.name}: axial MTF(f_z), {window}", fontsize=9)
    fig.savefig(path, dpi=90)


def coverage_figure(coverage: dict[str, dict[str, float]], path: Path) -> None:
    """Grouped bars: spectrum coverage per mask for each frame set (single, K frames, full)."""
    masks = list(coverage)
    labels = list(next(iter(coverage.values())))
    fig = blank_figure((2 + 1.8 * len(masks), 4))
    axis = fig.subplots()
    width = 0.8 / len(labels)
    for index, label in enumerate(labels):
        values = [100 * coverage[name][label] for name in masks]
        axis.bar(np.arange(len(masks)) + index * width, values, width, label=label)
    axis.set_xticks(np.arange(len(masks)) + 0.4 - width / 2, masks)
    axis.set(ylabel="frequencies above the noise floor (%)", title="static sensor vs z-stack")
    axis.legend()
    fig.savefig(path, dpi=90)
