"""Figures of a mask design's report (matplotlib, PNG): cost, spectrum inside the band, MTFs.

Units as in `zcam.recon.analysis.figures`: ρ in cycles per unit of α (p̃), f_z in mm (cycles per mm⁻¹
of z̃), ψ in degrees. Spectra are `zcam.recon.analysis.Spectrum` objects (|K|, axes shifted);
the band edge at lateral frequency f is |f_z| = a|f_x| + b|f_y| (`design_cost.Band`), drawn
from its half extents (b, a) in mm. Figures are drawn without pyplot, and matplotlib is
imported only when one is drawn.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from zcam.recon.analysis import Spectrum, polar_slice, rho_fz_map
from zcam.recon.analysis.figures import blank_figure


def cost_figure(
    comparison: dict[str, dict[str, Any]], history: list[dict[str, Any]], path: Path
) -> None:
    """Bars: each mask's cost relative to mseq-2-8 (log scale); line: the search's cost against
    iteration (gradient phase) and move (moves phase)."""
    fig = blank_figure((13, 4.5))
    bars, line = fig.subplots(1, 2, width_ratios=[1.4, 1])
    names = list(comparison)
    values = [comparison[name]["relative_to_mseq_2_8"] for name in names]
    colours = ["tab:red" if comparison[name].get("design") else "tab:gray" for name in names]
    bars.bar(range(len(names)), values, color=colours)
    bars.set_yscale("log")
    bars.axhline(1.0, color="k", lw=0.8, ls="--")
    bars.set_xticks(range(len(names)), names, rotation=30, ha="right", fontsize=8)
    bars.set(ylabel="Wiener cost / mseq-2-8's", title="design cost inside the band")
    for phase, colour in (("gradient", "tab:blue"), ("moves", "tab:orange")):
        starts = sorted({h["start"] for h in history if h["phase"] == phase})
        for number, start in enumerate(starts):
            points = [
                (h["seconds"], h["cost"])
                for h in history
                if (h["phase"], h["start"]) == (phase, start)
            ]
            seconds, costs = zip(*points, strict=True)
            label = (phase if phase == "moves" else "gradient, per start") if number == 0 else None
            line.plot(seconds, costs, ".-", color=colour, label=label, ms=3, lw=1)
    line.axhline(comparison["mseq-2-8"]["cost"], color="k", lw=0.8, ls="--", label="mseq-2-8")
    line.set_yscale("log")
    line.set(xlabel="search time (s)", ylabel="cost", title="cost per iteration and move")
    line.legend()
    fig.savefig(path, dpi=90)


def _reach(
    spectrum: Spectrum, half_extent_mm: tuple[float, float], rho: float, psi: np.ndarray
) -> np.ndarray:
    b, a = half_extent_mm
    return rho * (a * np.abs(np.cos(psi)) + b * np.abs(np.sin(psi)))


def spectrum_figure(
    spectra: dict[str, Spectrum], half_extent_mm: tuple[float, float], rho0: float, path: Path
) -> None:
    """Per mask (columns): log ∫|K^P| dψ over (ρ, f_z) with the butterfly |f_z| = R_m·ρ, and
    |K^P(ρ0, ψ, f_z)| with the band's edge ±h(ψ)ρ0, on one colour scale per row."""
    names = list(spectra)
    fig = blank_figure((5.5 * len(names), 9))
    axes = fig.subplots(2, len(names), squeeze=False)
    psi = np.linspace(-np.pi / 2, np.pi / 2, 181)[:-1] + np.pi / 360
    maps = {name: rho_fz_map(spectrum) for name, spectrum in spectra.items()}
    slices = {name: polar_slice(spectrum, rho0, psi) for name, spectrum in spectra.items()}
    top = max(float(values.max()) for _, values in maps.values())
    slice_top = max(float(values.max()) for values in slices.values())
    b, a = half_extent_mm
    for column, name in enumerate(names):
        spectrum = spectra[name]
        rho, values = maps[name]
        logged = np.log10(np.maximum(values, top * 1e-8))
        axis = axes[0, column]
        axis.imshow(
            logged,
            aspect="auto",
            origin="lower",
            cmap="viridis",
            vmin=np.log10(top) - 6,
            vmax=np.log10(top),
            extent=(rho[0], rho[-1], spectrum.f_z_mm[0], spectrum.f_z_mm[-1]),
        )
        edge = np.hypot(a, b) * rho
        axis.plot(rho, edge, "w--", lw=1, label="|f_z| = R_m·ρ")
        axis.plot(rho, -edge, "w--", lw=1)
        axis.set_ylim(spectrum.f_z_mm[0], spectrum.f_z_mm[-1])
        axis.set(
            title=f"{name}: log₁₀ ∫|K^P| dψ", xlabel="ρ (cycles per unit p̃)", ylabel="f_z (mm)"
        )
        axis = axes[1, column]
        axis.imshow(
            slices[name],
            aspect="auto",
            origin="lower",
            cmap="magma",
            vmin=0,
            vmax=slice_top,
            extent=(spectrum.f_z_mm[0], spectrum.f_z_mm[-1], -90, 90),
        )
        reach = _reach(spectrum, half_extent_mm, rho0, psi)
        axis.plot(reach, np.degrees(psi), "c-", lw=0.8)
        axis.plot(-reach, np.degrees(psi), "c-", lw=0.8)
        axis.set(title=f"{name}: |K^P(ρ0 = {rho0:.3g}, ψ, f_z)|", xlabel="f_z (mm)", ylabel="ψ (°)")
    fig.savefig(path, dpi=90)


def mtf_figure(curves: dict[str, dict[str, Any]], path: Path) -> None:
    """Lateral MTF(ρ) and axial MTF(f_z) of each mask on the kernel grid (`recon.analysis.mtf`:
    the sampled spectrum's marginals, as analysis.json's "measurement_grid"), log-log, with the
    fitted slopes; `zcam analyze` gives the continuous kernel's."""
    fig = blank_figure((11, 4.5))
    axes = fig.subplots(1, 2)
    for name, curve in curves.items():
        for axis, key, slope in (
            (axes[0], "lateral", "lateral_slope"),
            (axes[1], "axial", "axial_slope"),
        ):
            frequency, mtf = curve[key]
            keep = (frequency > 0) & (mtf > 0)
            fit = curve[slope]
            axis.loglog(
                frequency[keep],
                mtf[keep],
                lw=1.2,
                label=f"{name}: slope {fit['value']:.2f} on [{fit['range'][0]:.3g}, {fit['range'][1]:.3g}]",
            )
    axes[0].set(
        xlabel="ρ (cycles per unit p̃)",
        ylabel="MTF (normalized)",
        title="lateral MTF(ρ) on the kernel grid",
    )
    axes[1].set(
        xlabel="f_z (mm)", ylabel="MTF (normalized)", title="axial MTF(f_z) on the kernel grid"
    )
    for axis in axes:
        axis.legend(fontsize=8)
    fig.savefig(path, dpi=90)
