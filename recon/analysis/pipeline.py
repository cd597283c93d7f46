"""The analysis pipeline: one kernel → `MaskAnalysis`; masks and grids → `MaskAnalyses`.

`analyze_kernel` runs every check of the package on one kernel array: the sampled spectrum and
its marginal MTFs (`spectrum`, `mtf`), the Radon check at ρ0 (`radon`), the butterfly fraction
(`butterfly`) and the continuous-kernel MTFs with their tail slopes (`continuous`). `analyze`
does that for a list of masks on the grids of a profile (or given grids), adds the closed-form
bounds (`zcam.recon.resolution`) and, on request, the spectrum coverage of frame subsets
(`coverage`), and returns a `MaskAnalyses`; its `summary` is analysis.json, and `write` draws
the figures (`figures`, which imports matplotlib only when it draws) and writes the file.

Masks are `Mask` objects or names as in `zcam.recon.masks.mask_from_name`, optionally with a
pitch in mm: "mseq-2-4@0.1" (`parse_mask`). Without a profile the grids are the profile
defaults: the paper's configuration (114 × 171 pixels of 0.0768 mm, gaps 5–10 mm in 64 steps
uniform in 1/gap, scene depths 5–10 mm). Nothing here prints: progress goes to an optional
callback and to this module's logger (INFO). Invalid input raises `InputError`.
"""

from __future__ import annotations

import json
import logging
import shutil
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import numpy as np

from zcam.config.errors import InputError
from zcam.recon import resolution
from zcam.recon.analysis import figures
from zcam.recon.analysis.butterfly import DC_BINS, MARGIN_BINS, butterfly_fraction
from zcam.recon.analysis.continuous import analysis_band, continuous_curves
from zcam.recon.analysis.coverage import frame_sets, spectrum_coverage
from zcam.recon.analysis.mask_analysis import MaskAnalysis
from zcam.recon.analysis.mtf import (
    axial_fit_range,
    axial_mtf,
    fit_tail_slope,
    lateral_fit_range,
    lateral_mtf,
)
from zcam.recon.analysis.radon import (
    band_limited_radon,
    correlation,
    default_angles,
    laplacian_radon,
)
from zcam.recon.analysis.spectrum import kernel_spectrum, polar_slice
from zcam.recon.grids import KernelGrid, MeasurementGrid, SceneGrid
from zcam.recon.kernel import kernel as build_kernel
from zcam.recon.masks import Mask, mask_from_name, mask_from_settings

if TYPE_CHECKING:
    from zcam.config.profile import Profile

logger = logging.getLogger(__name__)

PAPER_MASKS = ("pinhole", "stereo", "mseq-2-4@0.1", "mseq-2-8")
"""The masks of the paper's Fig. 3/4 (mseq-2-8 at its default pitch, 0.03 mm)."""


def analyze_kernel(
    mask: Mask,
    grid: KernelGrid,
    kernel: np.ndarray,
    *,
    falloff: bool = False,
    rho0: float | None = None,
    n_angles: int = 180,
) -> MaskAnalysis:
    """Spectrum, MTFs and their tail slopes, Radon check at ρ0 and butterfly fraction of a kernel.

    ρ0 defaults to ρ_Nyquist/4 (below the aliasing band, several f_z bins across the butterfly).
    """
    spectrum = kernel_spectrum(kernel, grid)
    radius = mask.support_radius_mm
    rho0 = spectrum.rho_nyquist / 4 if rho0 is None else rho0
    psi = default_angles(n_angles)
    measured = polar_slice(spectrum, rho0, psi)
    s_of_fz = -spectrum.f_z_mm / rho0
    predicted = band_limited_radon(mask, psi, rho0, grid, s_of_fz, falloff=falloff)
    smoothing = spectrum.f_z_step_mm / rho0
    radon_s, radon = laplacian_radon(mask, psi, smoothing)
    smoothed = np.stack([np.interp(s_of_fz, radon_s.values, np.abs(row)) for row in radon])
    rho, lateral = lateral_mtf(spectrum)
    f_z, axial = axial_mtf(spectrum)
    grid_lateral = fit_tail_slope(rho, lateral, *lateral_fit_range(spectrum))
    lo, hi, inside = axial_fit_range(spectrum, radius)
    grid_axial = fit_tail_slope(f_z, axial, lo, hi)
    band = analysis_band(mask, grid.sigma.stop + grid.sigma.step / 2)
    lateral_curve, axial_curve = continuous_curves(mask, band, falloff=falloff)
    lateral_fit = fit_tail_slope(*lateral_curve, *band.lateral_fit)
    axial_fit = fit_tail_slope(*axial_curve, *band.axial_fit)
    numbers = {
        "mask": mask.name,
        "pitch_mm": mask.pitch_mm,
        "support_radius_mm": radius,
        "falloff": falloff,
        "kernel_shape": list(grid.shape),
        "window": "hann (σ, α_y, α_x)",
        "rho_nyquist": spectrum.rho_nyquist,
        "f_z_nyquist_mm": spectrum.f_z_nyquist_mm,
        "rho_step": spectrum.rho_step,
        "f_z_step_mm": spectrum.f_z_step_mm,
        "analysis_sigma_mm": [band.sigma_lo_mm, band.sigma_hi_mm],
        "regime": band.regime,
        "lateral_slope": {
            "value": lateral_fit.slope,
            "fit_rho": [lateral_fit.lo, lateral_fit.hi],
            "n_points": lateral_fit.n_points,
            "theory": -2.0,
        },
        "axial_slope": {
            "value": axial_fit.slope,
            "fit_f_z_mm": [axial_fit.lo, axial_fit.hi],
            "n_points": axial_fit.n_points,
            "theory": -1.0,
        },
        "measurement_grid": {
            "lateral_slope": grid_lateral.slope,
            "fit_rho": [grid_lateral.lo, grid_lateral.hi],
            "axial_slope": grid_axial.slope,
            "fit_f_z_mm": [grid_axial.lo, grid_axial.hi],
            "axial_fit_inside_butterfly": inside,
        },
        "radon": {
            "rho0": rho0,
            "correlation_band_limited": correlation(measured, predicted),
            "correlation_smoothed": correlation(measured, smoothed),
            "smoothing_mm": smoothing,
        },
        "butterfly": {
            "energy_fraction": butterfly_fraction(spectrum, radius),
            "margin_bins": MARGIN_BINS,
            "dc_bins": DC_BINS,
        },
    }
    return MaskAnalysis(
        mask,
        grid,
        spectrum,
        rho0,
        psi,
        measured,
        predicted,
        radon_s,
        radon,
        numbers,
        band,
        lateral_curve,
        axial_curve,
    )


def parse_mask(text: str) -> Mask:
    """The mask named `NAME` or `NAME@PITCH_MM` (pitch in mm), named `text` when it has a pitch.

    NAME is as in `zcam.recon.masks.mask_from_name`; without a pitch it takes that name's
    default pitch. Raises `InputError` naming `text`.
    """
    name, _, pitch_text = text.partition("@")
    pitch = None
    if pitch_text:
        try:
            pitch = float(pitch_text)
        except ValueError:
            raise InputError(f"mask {text!r}: expected NAME or NAME@PITCH_MM") from None
        if not (np.isfinite(pitch) and pitch > 0):
            raise InputError(f"mask {text!r}: expected a finite pitch > 0 mm, got {pitch}")
    mask = mask_from_name(name, pitch)
    return Mask(mask.cells, mask.pitch_mm, text if pitch_text else mask.name)


def analysis_grids(profile: Profile) -> tuple[MeasurementGrid, SceneGrid]:
    """Measurement and scene grids of a profile: its plan's gaps (spaced uniformly in 1/gap, the
    only spacing the convolutional model takes), its sensor, and its recon depth range."""
    plan = profile.plan
    if plan.spacing != "inverse":
        raise InputError(
            f"plan.spacing: expected 'inverse' for the convolutional model, got {plan.spacing!r}"
        )
    measurement = MeasurementGrid.from_stack(
        plan.gap_near_mm,
        plan.gap_far_mm,
        plan.n_positions,
        profile.frame_pixel_pitch_mm,
        profile.sensor.shape,
    )
    scene = SceneGrid.for_measurement(
        measurement, profile.recon.depth_near_mm, profile.recon.depth_far_mm
    )
    return measurement, scene


def figure_stem(mask_name: str) -> str:
    """File-name stem of a mask's figures: the name with ':' and '@' as '_'."""
    return mask_name.replace(":", "_").replace("@", "_")


@dataclass(frozen=True)
class MaskAnalyses:
    """The analysis of several masks on one pair of grids.

    measurement, scene: the grids. results: each mask's `MaskAnalysis` by mask name, in the
    order given. coverage: per mask name, the spectrum-coverage fraction of each frame set
    ("single", "evenly_K", "full"); empty when `analyze` ran without `planes`. summary: what
    analysis.json holds, as plain JSON values (dicts, lists, str, float, int, bool):
    {"grid": {"measurement", "scene", "kernel": shapes}, "masks": {name: numbers}}, numbers
    being `MaskAnalysis.numbers` plus "bounds" (the closed-form limits) and, with coverage,
    "coverage".
    """

    measurement: MeasurementGrid
    scene: SceneGrid
    results: dict[str, MaskAnalysis]
    coverage: dict[str, dict[str, float]] = field(default_factory=dict)
    summary: dict[str, Any] = field(default_factory=dict)

    def write(self, folder: str | Path) -> Path:
        """Write each mask's figures, the coverage figure and analysis.json into `folder`.

        Parameters
        ----------
        folder : str or Path
            Output folder, created (with its parents) when missing. Files in it are replaced:
            ``<stem>_fig3.png`` and ``<stem>_fig4.png`` per mask (stem: `figure_stem`),
            ``coverage.png`` when there is coverage, and ``analysis.json`` (`summary`).

        Returns
        -------
        Path
            The folder (analysis.json is written last).

        Raises
        ------
        InputError
            When `folder` exists and is not a folder.

        Notes
        -----
        A folder this call created is removed again when writing fails or is interrupted.
        """
        from zcam.config.files import write_json_atomic

        folder = Path(folder)
        if folder.exists() and not folder.is_dir():
            raise InputError(f"{folder}: expected an output folder, got a file")
        created = not folder.exists()
        try:
            folder.mkdir(parents=True, exist_ok=True)
            for name, result in self.results.items():
                stem = figure_stem(name)
                figures.figure_3(result, folder / f"{stem}_fig3.png")
                figures.figure_4(result, folder / f"{stem}_fig4.png")
            if self.coverage:
                figures.coverage_figure(self.coverage, folder / "coverage.png")
            write_json_atomic(folder / "analysis.json", self.summary)
        except BaseException:
            if created:
                shutil.rmtree(folder, ignore_errors=True)
            raise
        return folder


def analyze(
    masks: Mask | str | Sequence[Mask | str] | None = None,
    *,
    measurement: MeasurementGrid | None = None,
    scene: SceneGrid | None = None,
    profile: Profile | str | Path | None = None,
    falloff: bool = False,
    planes: int | None = None,
    noise_floor: float = 1e-3,
    cache_dir: Path | Literal[False] | None = None,
    progress: Callable[[str], None] | None = None,
) -> MaskAnalyses:
    """Resolution analysis of each mask (paper §4, Fig. 3/4): spectrum, marginal MTFs and their
    tail slopes, Radon check, butterfly fraction, closed-form bounds and optional coverage.

    Computes only; nothing is written (see `MaskAnalyses.write`) and nothing printed.

    Parameters
    ----------
    masks : Mask, str, sequence of them, or None
        The masks, as `Mask` objects or names ``NAME`` or ``NAME@PITCH_MM`` (`parse_mask`).
        Default: the profile's mask when `profile` is given, else `PAPER_MASKS`. Names must be
        unique: results are keyed by mask name.
    measurement : MeasurementGrid, optional
        The stack's grid. Default: the profile's plan and sensor (`analysis_grids`).
    scene : SceneGrid, optional
        The scene grid, with the measurement's pitches. Default: the profile's depth range
        (``recon.depth_near_mm`` to ``recon.depth_far_mm``) on `measurement`'s pitches.
    profile : Profile, str or Path, optional
        A profile, or the name or path of one (`zcam.config.profile.load_profile`), for the
        grids that are not given and the default mask. Default: ``Profile()``, the paper's
        configuration, and `PAPER_MASKS`.
    falloff : bool
        Analyse the fall-off kernel m(α/σ)/σ² (reconstruction's) instead of m(α/σ) (the paper's
        Eq. 7, the MTF analysis'). Default False.
    planes : int, optional
        Also compute the spectrum coverage of one frame, `planes` evenly spaced frames and the
        full stack (1 ≤ planes ≤ the stack's frames). Default None: no coverage.
    noise_floor : float
        Coverage floor relative to the full stack's largest singular value, 0 < value < 1.
        Default 1e-3.
    cache_dir : Path, False or None
        Kernel disk cache (`zcam.recon.kernel.kernel`): a folder, False for none, or None for
        the default cache folder. Default None.
    progress : callable, optional
        Called with one line of text after each mask (``"NAME: done in T s"``). Each line
        also goes to this module's logger at INFO. Default None.

    Returns
    -------
    MaskAnalyses
        Per-mask results, coverage and the analysis.json `summary`.

    Raises
    ------
    InputError
        For an unknown mask name or bad pitch, a duplicate mask name, a profile that cannot be
        read or whose plan is not spaced in 1/gap, grids whose pitches differ, or `planes` or
        `noise_floor` out of range.
    """
    loaded = _load(profile)
    chosen = _masks(masks, loaded if profile is not None else None)
    if measurement is None:
        measurement, default_scene = analysis_grids(loaded)
        scene = default_scene if scene is None else scene
    elif scene is None:
        scene = SceneGrid.for_measurement(
            measurement, loaded.recon.depth_near_mm, loaded.recon.depth_far_mm
        )
    n_frames = measurement.shape[0]
    if planes is not None and not 1 <= planes <= n_frames:
        raise InputError(f"planes: expected 1 ≤ K ≤ {n_frames} (the stack's frames), got {planes}")
    if not 0 < noise_floor < 1:
        raise InputError(f"noise_floor: expected 0 < value < 1, got {noise_floor}")
    grid = KernelGrid.for_grids(measurement, scene)
    gaps = measurement.gaps_mm
    pixel_pitch_mm = measurement.p_tilde_x.step * gaps[-1]
    depths_mm = [float(d) for d in scene.depths_mm[[-1, 0]]]
    results: dict[str, MaskAnalysis] = {}
    coverage: dict[str, dict[str, float]] = {}
    numbers_by_mask: dict[str, dict] = {}
    for mask in chosen:
        start = time.perf_counter()
        values = build_kernel(mask, measurement, scene, falloff=falloff, cache_dir=cache_dir)
        result = analyze_kernel(mask, grid, values, falloff=falloff)
        bounds = resolution.ResolutionLimits(mask.support_radius_mm, pixel_pitch_mm, gaps[-1])
        numbers = {**result.numbers, "bounds": resolution.report(bounds, depths_mm)}
        if planes is not None:
            sets = frame_sets(n_frames, planes)
            cover = spectrum_coverage(values, scene.shape[0], sets, noise_floor)
            numbers["coverage"] = {
                "noise_floor_rel": noise_floor,
                "fractions": cover,
                "gaps_mm": {label: gaps[rows].tolist() for label, rows in sets.items()},
            }
            coverage[mask.name] = cover
        results[mask.name] = result
        numbers_by_mask[mask.name] = numbers
        _report(progress, f"{mask.name}: done in {time.perf_counter() - start:.1f} s")
    summary = {
        "grid": {
            "measurement": list(measurement.shape),
            "scene": list(scene.shape),
            "kernel": list(grid.shape),
        },
        "masks": numbers_by_mask,
    }
    return MaskAnalyses(measurement, scene, results, coverage, _plain(summary))


def format_summary(summary: dict[str, Any]) -> str:
    """One line per mask of a `MaskAnalyses.summary`: slopes and their fit ranges, regime, Radon
    correlation, butterfly fraction and, when present, coverage."""
    lines = []
    for name, numbers in summary["masks"].items():
        lateral, axial = numbers["lateral_slope"], numbers["axial_slope"]
        line = (
            f"{name}: lateral slope {lateral['value']:.2f} on ρ∈[{lateral['fit_rho'][0]:.3g}, "
            f"{lateral['fit_rho'][1]:.3g}], axial slope {axial['value']:.2f} on f_z∈"
            f"[{axial['fit_f_z_mm'][0]:.3g}, {axial['fit_f_z_mm'][1]:.3g}] mm ({numbers['regime']}), "
            f"Radon corr. "
            f"{numbers['radon']['correlation_band_limited']:.3f}, butterfly "
            f"{numbers['butterfly']['energy_fraction']:.4f}"
        )
        if "coverage" in numbers:
            line += ", coverage " + ", ".join(
                f"{label} {value:.4f}" for label, value in numbers["coverage"]["fractions"].items()
            )
        lines.append(line)
    return "\n".join(lines)


def _load(profile: Profile | str | Path | None) -> Profile:
    from zcam.config.profile import Profile, load_profile

    if profile is None:
        return Profile()
    if isinstance(profile, (str, Path)):
        return load_profile(profile)
    return profile


def _masks(masks: Mask | str | Sequence[Mask | str] | None, profile: Profile | None) -> list[Mask]:
    if masks is None:
        masks = [mask_from_settings(profile.mask)] if profile is not None else list(PAPER_MASKS)
    elif isinstance(masks, (Mask, str)):
        masks = [masks]
    chosen = [mask if isinstance(mask, Mask) else parse_mask(mask) for mask in masks]
    if not chosen:
        raise InputError("masks: expected at least one mask")
    names = [mask.name for mask in chosen]
    for name in names:
        if names.count(name) > 1:
            raise InputError(
                f"masks: {name!r} given {names.count(name)} times (names key the results)"
            )
    return chosen


def _report(progress: Callable[[str], None] | None, message: str) -> None:
    logger.info(message)
    if progress is not None:
        progress(message)


def _plain(value: Any) -> Any:
    """`value` as plain JSON values (numpy scalars and arrays to floats and lists)."""
    return json.loads(json.dumps(value, default=_to_json))


def _to_json(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    raise TypeError(f"not JSON-serializable: {type(value).__name__}")
