"""Design a mask for a rig's 3D resolution (`zcam design-mask`, `zcam.design_mask`).

The rig comes from a profile (its sensor, its plan's gaps, its recon depths, and its mask's
pitch and cell count as the design's defaults) or from its numbers (`DesignSettings`); the
search is `zcam.recon.mask_design.search` on the cost of `zcam.recon.analysis.design_cost`
(DESIGN.md §3). The output folder, OUT, appears whole (`rig.storage.output_folders`) and holds:

- cells.npy (float64, rows ↔ y, columns ↔ x, 1 open) and cells.png (1 pixel per cell, 8-bit,
  255 open; 16-bit for a grey design), as `recon.masks` reads them;
- mask.svg: the open cells as filled rectangles at physical size in mm (one per run of open
  cells in a row), viewed from the scene side with x to the right and y up;
- mask.toml: a profile snippet, `[mask] kind = "file"` at the design's pitch naming
  cells.png beside it (a valid profile on its own: `zcam analyze --profile OUT/mask.toml`);
- report.json: the settings, the cost's definition and noise, the design's cost, worst-case
  |K| and open area, the same figures for the library masks (mseq-2-8, MURA, stereo, a random
  mask of the design's open area over the same extent, the pinhole, …), the marginal MTFs'
  slopes, and the search's history (cost per iteration and per move, evaluations, time);
- cost.png (cost of every mask; cost against iteration), spectrum.png (|K| inside the band:
  ρ–f_z maps and ψ–f_z slices at ρ0, the design beside mseq-2-8) and mtf.png (marginal MTFs
  with their fitted slopes).

While it runs, the search is saved after every round and move in a hidden sibling,
`.OUT.design/` (`checkpoint.npz`, with the settings it belongs to); `resume=True`
(`--resume`) continues from it, exactly where it stopped, and refuses different settings. A
design left unfinished without `resume` is refused (`--overwrite` starts it again). Progress
goes to this module's logger and to an optional callback.
"""

from __future__ import annotations

import itertools
import json
import logging
import math
import os
import shutil
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from zcam.config.design import DesignRig, DesignSettings
from zcam.config.errors import InputError
from zcam.config.files import software_version, write_json_atomic
from zcam.config.profile import Profile, load_profile
from zcam.recon import mask_design
from zcam.recon.analysis import design_cost
from zcam.recon.grids import KernelGrid, MeasurementGrid, SceneGrid
from zcam.recon.mask_design import SearchState, SearchTask
from zcam.recon.masks import Mask, mask_from_name, mask_from_settings, mura_cells, random_cells
from zcam.rig.storage.output_folders import check_output_folder, move_into_place

logger = logging.getLogger(__name__)

CHECKPOINT = "checkpoint.npz"
RANDOM_SEED = 0
"""Seed of the random comparison mask."""
RIG_KEYS = tuple(DesignRig.model_fields)


@dataclass(frozen=True)
class MaskDesign:
    """A finished design: its cells (rows ↔ y), the mask, report.json's contents, and OUT."""

    cells: np.ndarray
    mask: Mask
    report: dict[str, Any]
    folder: Path


def design_settings(profile: Profile | str | Path | None = None, **options: Any) -> DesignSettings:
    """The validated settings: `options` (DesignSettings' fields, and DesignRig's at the top
    level) over the profile's rig and mask (pitch, cells) over the defaults.

    Raises InputError, one line per problem naming the field.
    """
    import pydantic

    from zcam.config.profile import validation_lines

    data: dict[str, Any] = {}
    rig: dict[str, Any] = {}
    if profile is not None:
        loaded = load_profile(profile) if isinstance(profile, (str, Path)) else profile
        if loaded.plan.spacing != "inverse":
            raise InputError(
                f"plan.spacing: expected 'inverse' for the convolutional model, got "
                f"{loaded.plan.spacing!r}"
            )
        rig = {
            "pixel_pitch_mm": loaded.sensor.pixel_pitch_mm,
            "sensor_shape": tuple(loaded.sensor.shape),
            "gap_near_mm": loaded.plan.gap_near_mm,
            "gap_far_mm": loaded.plan.gap_far_mm,
            "n_positions": loaded.plan.n_positions,
            "depth_near_mm": loaded.recon.depth_near_mm,
            "depth_far_mm": loaded.recon.depth_far_mm,
        }
        mask = mask_from_settings(loaded.mask)
        data = {"pitch_mm": mask.pitch_mm, "cells": mask.shape}
    for key, value in options.items():
        if value is None:
            continue
        if key in RIG_KEYS:
            rig[key] = value
        else:
            data[key] = value
    try:
        return DesignSettings.model_validate({**data, "rig": rig})
    except pydantic.ValidationError as error:
        raise InputError("\n".join(validation_lines(error, DesignSettings))) from None


def grids(rig: DesignRig) -> tuple[MeasurementGrid, SceneGrid, KernelGrid]:
    """The rig's measurement, scene and kernel grids (DESIGN.md §3)."""
    measurement = MeasurementGrid.from_stack(
        rig.gap_near_mm, rig.gap_far_mm, rig.n_positions, rig.pixel_pitch_mm, rig.sensor_shape
    )
    scene = SceneGrid.for_measurement(measurement, rig.depth_near_mm, rig.depth_far_mm)
    return measurement, scene, KernelGrid.for_grids(measurement, scene)


def comparison_masks(settings: DesignSettings, open_area: float) -> list[Mask]:
    """The library masks a design is compared with: the paper's (pinhole, stereo, mseq-2-4 at
    0.1 mm, mseq-2-8), the aperture, MURA (the library's, and the largest that fits the design's
    cells), and a random mask of the design's open area and extent."""
    masks = [
        mask_from_name("pinhole"),
        mask_from_name("stereo"),
        mask_from_name("aperture"),
        Mask(mask_from_name("mseq-2-4", 0.1).cells, 0.1, "mseq-2-4@0.1"),
        mask_from_name("mseq-2-8"),
        mask_from_name("mura"),
    ]
    size = _largest_mura_size(min(settings.cells))
    if size is not None and size != 101:
        masks.append(
            Mask(mura_cells(size), settings.pitch_mm, f"mura-{size}@{settings.pitch_mm:g}")
        )
    rows, cols = settings.cells
    cells = random_cells(max(rows, cols), open_area, RANDOM_SEED)[:rows, :cols]
    masks.append(Mask(cells, settings.pitch_mm, f"random-{open_area:.2f}"))
    return masks


def _largest_mura_size(limit: int) -> int | None:
    """The largest prime p ≡ 1 (mod 4) with p ≤ limit, or None."""
    for size in range(limit, 4, -1):
        if size % 4 == 1 and all(size % d for d in range(2, math.isqrt(size) + 1)):
            return size
    return None


def write_png(cells: np.ndarray, path: Path) -> None:
    """The cells as an image, 1 pixel per cell: 8-bit (255 open) when binary, else 16-bit."""
    import cv2

    binary = bool(np.all((cells == 0) | (cells == 1)))
    top = 255 if binary else 65535
    image = np.rint(np.clip(cells, 0, 1) * top).astype(np.uint8 if binary else np.uint16)
    if not cv2.imwrite(str(path), image):
        raise OSError(f"{path}: cannot write the PNG")


def svg_text(cells: np.ndarray, pitch_mm: float) -> str:
    """The open cells as filled rectangles at physical size (mm), viewed from the scene side:
    x (columns) to the right, y (rows) up, so cell row 0 is at the bottom. One rectangle per
    run of equal open cells in a row; a grey cell's opacity is its transmission."""
    rows, cols = cells.shape
    width, height = cols * pitch_mm, rows * pitch_mm
    lines = [
        '<?xml version="1.0" encoding="UTF-8"?>',
        f'<svg xmlns="http://www.w3.org/2000/svg" width="{width:.6g}mm" height="{height:.6g}mm" '
        f'viewBox="0 0 {width:.6g} {height:.6g}" shape-rendering="crispEdges">',
        f"<title>zcam mask design: {rows} × {cols} cells of {pitch_mm:g} mm; filled = open "
        "(transmitting), viewed from the scene, y up</title>",
        f'<rect x="0" y="0" width="{width:.6g}" height="{height:.6g}" fill="white"/>',
    ]
    for row in range(rows):
        values = cells[row]
        y = (rows - 1 - row) * pitch_mm
        edges = np.flatnonzero(np.diff(np.concatenate([[-1.0], values, [-1.0]])) != 0)
        for start, stop in itertools.pairwise(edges):
            value = float(values[start])
            if value <= 0:
                continue
            opacity = "" if value >= 1 else f' fill-opacity="{value:.4g}"'
            lines.append(
                f'<rect x="{start * pitch_mm:.6g}" y="{y:.6g}" width="{(stop - start) * pitch_mm:.6g}" '
                f'height="{pitch_mm:.6g}"{opacity}/>'
            )
    lines.append("</svg>")
    return "\n".join(lines) + "\n"


def snippet_text(settings: DesignSettings, cost_line: str) -> str:
    """mask.toml: a `[mask]` table of kind "file" naming cells.png beside it."""
    return (
        f"# zcam design-mask ({software_version()}): {settings.cells[0]} × {settings.cells[1]} "
        f"{settings.structure} {settings.levels} cells of {settings.pitch_mm:g} mm.\n"
        f"# {cost_line}\n"
        "# The path is relative to this file's folder; keep cells.png beside it, or make it\n"
        "# absolute when you copy this table into another profile.\n"
        "[mask]\n"
        'kind = "file"\n'
        f"pitch_mm = {settings.pitch_mm!r}\n"
        'path = "cells.png"\n'
    )


def save_checkpoint(state: SearchState, settings: DesignSettings, path: Path) -> None:
    """The search state and its settings in one .npz, replaced atomically."""
    meta = {
        "settings": settings.model_dump(mode="json"),
        "phase": state.phase,
        "reference_cost": state.reference_cost,
        "cost": state.cost,
        "start": state.start,
        "best_cost": state.best_cost if state.best_x is not None else None,
        "iterations": state.iterations,
        "moves": state.moves,
        "evaluations": state.evaluations,
        "elapsed_s": state.elapsed_s,
        "history": state.history,
    }
    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "wb") as handle:
        best = state.best_x if state.best_x is not None else np.zeros(0)
        np.savez(handle, x=state.x, best_x=best, meta=np.array(json.dumps(meta)))
        handle.flush()
        os.fsync(handle.fileno())
    os.replace(tmp, path)


def load_checkpoint(path: Path, settings: DesignSettings) -> SearchState:
    """The saved state; InputError when it was saved for other settings (naming them)."""
    try:
        with np.load(path) as archive:
            x = np.asarray(archive["x"], np.float64)
            best_x = np.asarray(archive["best_x"], np.float64)
            meta = json.loads(str(archive["meta"]))
    except (OSError, ValueError, KeyError) as error:
        raise InputError(f"{path}: cannot read the saved design ({error})") from None
    saved = meta["settings"]
    given = settings.model_dump(mode="json")
    differing = sorted(key for key in given if saved.get(key) != given[key])
    if differing:
        raise InputError(
            f"--resume: the unfinished design was started with other settings ({', '.join(differing)}); "
            "give the same ones, or --overwrite to start again"
        )
    return SearchState(
        meta["phase"],
        x,
        reference_cost=meta["reference_cost"],
        cost=meta["cost"],
        start=meta["start"],
        iterations=meta["iterations"],
        best_x=best_x if meta["best_cost"] is not None else None,
        best_cost=meta["best_cost"] if meta["best_cost"] is not None else math.inf,
        moves=meta["moves"],
        evaluations=meta["evaluations"],
        elapsed_s=meta["elapsed_s"],
        history=meta["history"],
    )


def work_folder(out: Path) -> Path:
    """The hidden sibling an unfinished design of `out` is kept in."""
    return out.with_name(f".{out.name}.design")


def _spectrum(model: design_cost.SpectrumModel, half: np.ndarray) -> Any:
    """The `analysis.Spectrum` (|K|, axes shifted) of a half spectrum."""
    import scipy.fft

    from zcam.recon.analysis import Spectrum

    grid, lengths = model.grid, model.lengths
    return Spectrum(
        np.abs(scipy.fft.fftshift(half, axes=(0, 1))).astype(np.float32),
        scipy.fft.fftshift(scipy.fft.fftfreq(lengths[0], grid.sigma.step)),
        scipy.fft.fftshift(scipy.fft.fftfreq(lengths[1], grid.alpha_y.step)),
        scipy.fft.rfftfreq(lengths[2], grid.alpha_x.step),
        lengths[2],
    )


def _mtf_numbers(spectrum: Any, extent_radius_mm: float) -> dict[str, Any]:
    """Marginal MTFs of a sampled spectrum and their log-log slopes (`recon.analysis.mtf`)."""
    from zcam.recon import analysis

    rho, lateral = analysis.lateral_mtf(spectrum)
    f_z, axial = analysis.axial_mtf(spectrum)
    lateral_range = analysis.lateral_fit_range(spectrum)
    lo, hi, inside = analysis.axial_fit_range(spectrum, extent_radius_mm)
    lateral_fit = analysis.fit_tail_slope(rho, lateral, *lateral_range)
    axial_fit = analysis.fit_tail_slope(f_z, axial, lo, hi)
    return {
        "lateral": (rho, lateral),
        "axial": (f_z, axial),
        "lateral_slope": {"value": lateral_fit.slope, "range": [lateral_fit.lo, lateral_fit.hi]},
        "axial_slope": {
            "value": axial_fit.slope,
            "range": [axial_fit.lo, axial_fit.hi],
            "inside_butterfly": inside,
        },
    }


def evaluate_masks(
    masks: list[Mask], grid: KernelGrid, task: SearchTask, settings: DesignSettings
) -> dict[str, dict[str, Any]]:
    """Cost, cost relative to mseq-2-8's, worst-case |K| and open area of each mask, on the
    kernel's own quadrature; with the half spectrum under "spectrum" (dropped from the report)."""
    numbers: dict[str, dict[str, Any]] = {}
    for mask in masks:
        model = design_cost.SpectrumModel(
            grid,
            mask.shape,
            mask.pitch_mm,
            falloff=settings.falloff,
            window=settings.window == "hann",
        )
        half = model.cells(mask.cells)
        values = task.design.band.values(half)
        numbers[mask.name] = {
            "cost": task.cost(values)[0],
            "worst_case_abs_k": design_cost.worst_case(values),
            "open_area": float(mask.cells.mean()),
            "pitch_mm": mask.pitch_mm,
            "cells": list(mask.shape),
            "spectrum": (model, half),
        }
    reference = numbers["mseq-2-8"]["cost"]
    for entry in numbers.values():
        entry["relative_to_mseq_2_8"] = entry["cost"] / reference
    return numbers


def search_task(settings: DesignSettings) -> tuple[SearchTask, dict[str, Any]]:
    """The search of `settings` and what the report says about its cost (grids, band, noise)."""
    _, scene, grid = grids(settings.rig)
    band = design_cost.Band.for_grid(grid, settings.half_extent_mm)
    noise = design_cost.Noise.for_scene(
        settings.dynamic_range_db,
        settings.lit_voxels,
        int(np.prod(scene.shape)),
        design_cost.kernel_level(grid, settings.falloff),
    )
    window = settings.window == "hann"
    model = design_cost.SpectrumModel(
        grid,
        settings.cells,
        settings.pitch_mm,
        falloff=settings.falloff,
        nodes=mask_design.SEARCH_NODES,
        window=window,
    )
    structure = (
        mask_design.SeparableDesign
        if settings.structure == "separable"
        else mask_design.GeneralDesign
    )
    cost = design_cost.WienerCost(band, noise)
    reference = mask_from_name("mseq-2-8")
    reference_model = design_cost.SpectrumModel(
        grid,
        reference.shape,
        reference.pitch_mm,
        falloff=settings.falloff,
        nodes=mask_design.SEARCH_NODES,
        window=window,
    )
    baseline = cost.value(band.values(reference_model.cells(reference.cells)))
    design = structure(model, band)
    task = mask_design.SearchTask(
        design,
        cost,
        settings.open_area,
        settings.min_feature_cells,
        settings.levels == "binary",
        settings.iterations,
        settings.moves,
        start_point=lambda k: design.initial(
            np.random.default_rng([settings.seed, k]), settings.start
        ),
        starts=settings.starts,
        baseline=(reference.name, baseline),
    )
    about = {
        "definition": "C = Σ_band w/(|K|²/σ² + 1/P): the Wiener estimate's expected squared "
        "error over |f_z| ≤ a|f_x| + b|f_y|, ρ ≤ ρ_max (DESIGN.md §3)",
        "spectrum": ("Hann-windowed " if window else "unwindowed ")
        + "kernel of m(α/σ)"
        + ("/σ²" if settings.falloff else ""),
        "kernel_shape": list(grid.shape),
        "scene_shape": list(scene.shape),
        "band_points": band.count,
        "band_half_extent_mm": list(band.half_extent_mm),
        "rho_max": band.rho_max,
        "noise_sigma2": noise.sigma2,
        "signal_power": noise.power,
        "knee_abs_k": noise.knee,
        "search_nodes_per_sigma_voxel": mask_design.SEARCH_NODES,
    }
    return task, about


def _prepare_work(out: Path, settings: DesignSettings, *, resume: bool, overwrite: bool):
    """The work folder and the state to continue from (None: start anew)."""
    work = work_folder(out)
    checkpoint = work / CHECKPOINT
    if resume:
        if out.exists():
            raise InputError(f"--resume {out}: the design is already complete")
        if not checkpoint.is_file():
            raise InputError(f"--resume {out}: no unfinished design to continue ({work} is absent)")
        return work, load_checkpoint(checkpoint, settings)
    if work.exists():
        if not overwrite:
            raise InputError(
                f"--out {out}: an unfinished design is kept in {work}; --resume continues it, "
                "--overwrite starts again"
            )
        shutil.rmtree(work)
    return work, None


def design_mask(
    out: str | Path,
    *,
    profile: Profile | str | Path | None = None,
    resume: bool = False,
    overwrite: bool = False,
    progress: Callable[[str], None] | None = None,
    **options: Any,
) -> MaskDesign:
    """Design a mask for a rig (module docstring) and write it, with its report, to `out`.

    Parameters
    ----------
    out
        The output folder; it must not exist unless `overwrite` (replace it once the new one is
        complete) or `resume` (continue the unfinished design kept beside it).
    profile
        A profile, or its name or path, for the rig's numbers and the mask's pitch and cells.
        Default: the settings' defaults, the paper's Fig. 5 rig and mseq-2-8's extent.
    resume, overwrite
        Continue an interrupted design of `out` / start it again, replacing `out`.
    progress
        Called with one line of text per gradient round and move.
    **options
        Any field of `zcam.config.design.DesignSettings` (pitch_mm, cells, open_area,
        min_feature_mm, structure, levels, dynamic_range_db, lit_voxels, falloff, window,
        start, seed, starts, iterations, moves) or of `DesignRig` (pixel_pitch_mm, sensor_shape, gap_near_mm,
        gap_far_mm, n_positions, depth_near_mm, depth_far_mm).

    Returns
    -------
    MaskDesign
        The cells, the mask, the report (report.json's contents) and the folder.

    Raises
    ------
    InputError
        For invalid settings (one line per field), an output folder that cannot be written, or
        a `resume` without an unfinished design of the same settings.
    """
    settings = design_settings(profile, **options)
    out = check_output_folder(out, option="--out", overwrite=overwrite, resume=resume)
    task, about = search_task(settings)
    work, state = _prepare_work(out, settings, resume=resume, overwrite=overwrite)
    if state is None:
        state = mask_design.start_state(task)
    work.mkdir(exist_ok=True)
    state = mask_design.search(
        task,
        state,
        on_state=lambda current: save_checkpoint(current, settings, work / CHECKPOINT),
        progress=progress,
    )
    cells = task.design.cells(state.x).copy()
    mask = Mask(cells, settings.pitch_mm, "design")
    report = _report(settings, about, task, state, mask, work)
    (work / CHECKPOINT).unlink()
    move_into_place(work, out, overwrite=overwrite)
    return MaskDesign(cells, mask, report, out)


def _report(
    settings: DesignSettings,
    about: dict[str, Any],
    task: SearchTask,
    state: SearchState,
    mask: Mask,
    folder: Path,
) -> dict[str, Any]:
    """Evaluate the design and the library masks, write every output into `folder`."""
    from zcam.recon.analysis import design_figures

    _, _, grid = grids(settings.rig)
    masks = [mask, *comparison_masks(settings, float(mask.cells.mean()))]
    numbers = evaluate_masks(masks, grid, task, settings)
    numbers["design"]["design"] = True
    spectra = {name: _spectrum(*numbers[name].pop("spectrum")) for name in ("design", "mseq-2-8")}
    for entry in numbers.values():
        entry.pop("spectrum", None)
    radius = math.hypot(*settings.half_extent_mm)
    curves = {name: _mtf_numbers(spectrum, radius) for name, spectrum in spectra.items()}
    np.save(folder / "cells.npy", mask.cells)
    write_png(mask.cells, folder / "cells.png")
    (folder / "mask.svg").write_text(svg_text(mask.cells, settings.pitch_mm), encoding="utf-8")
    design = numbers["design"]
    cost_line = (
        f"cost {design['cost']:.6g} ({design['relative_to_mseq_2_8']:.4f} × mseq-2-8's), "
        f"worst-case |K| {design['worst_case_abs_k']:.4g}, open area {design['open_area']:.3f}"
    )
    (folder / "mask.toml").write_text(snippet_text(settings, cost_line), encoding="utf-8")
    design_figures.cost_figure(numbers, state.history, folder / "cost.png")
    rho0 = spectra["design"].rho_nyquist / 4
    design_figures.spectrum_figure(spectra, settings.half_extent_mm, rho0, folder / "spectrum.png")
    design_figures.mtf_figure(curves, folder / "mtf.png")
    seconds = max(state.elapsed_s, 1e-9)
    report = {
        "software_version": software_version(),
        "settings": settings.model_dump(mode="json"),
        "cost": about,
        "design": {**design, "min_feature_mm": settings.feature_mm, "summary": cost_line},
        "comparison": {name: entry for name, entry in numbers.items() if name != "design"},
        "mtf": {
            name: {key: curve[key] for key in ("lateral_slope", "axial_slope")}
            for name, curve in curves.items()
        },
        "search": {
            "starts": settings.starts,
            "iterations": sum(
                1 for entry in state.history if entry["phase"] == "gradient" and entry["step"] > 0
            ),
            "moves": state.moves,
            "evaluations": state.evaluations,
            "seconds": state.elapsed_s,
            "evaluations_per_s": state.evaluations / seconds,
            "start_cost": state.reference_cost,
            "history": state.history,
        },
        "outputs": [
            "cells.npy",
            "cells.png",
            "mask.svg",
            "mask.toml",
            "cost.png",
            "spectrum.png",
            "mtf.png",
        ],
    }
    write_json_atomic(folder / "report.json", _plain(report))
    return _plain(report)


def _plain(value: Any) -> Any:
    """`value` as plain JSON values (numpy scalars and arrays to numbers and lists)."""

    def convert(item: Any) -> Any:
        if isinstance(item, np.ndarray):
            return item.tolist()
        if isinstance(item, np.generic):
            return item.item()
        raise TypeError(f"not JSON-serializable: {type(item).__name__}")

    return json.loads(json.dumps(value, default=convert))
