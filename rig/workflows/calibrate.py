"""Calibrate the rig from point-source runs (`zcam calibrate`; DESIGN.md §4).

A run is read through `zcam.rig.storage`: its completed frames, their stage readings s (the
journal's `stage_mm`: whole steps, DESIGN.md §4) and planned gaps (the nominal gaps), its dark
frames, and its profile (mask, pixel pitch, bit depth). The source depth defaults to the
profile's simulated point source when there is one on the axis. With two runs, the difference
of the two depths is taken as known and z_s is fitted (see `zcam.calib.models`). A wavelength
fits against diffraction-aware templates; it defaults to the profile's simulated wavelength
when its renderer has diffraction on.

Every frame and dark is checked against its journal checksum as it is read: a run with missing
or damaged frames is refused (`DamagedRun`, naming them) unless `allow_damaged`, which leaves
them out and lists them in the calibration's inputs (`skipped_frames`). Frames with saturated
pixels are warned about. The drift degree is checked against the number of frames before any
registration: a polynomial needs more usable positions than it has terms.
"""

from __future__ import annotations

import math
import os
import shutil
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import Field

from zcam.calib.models import LeadFit
from zcam.calib.record import (
    MIN_POSITIONS,
    Calibration,
    PointSourceStack,
    ResidualImage,
    ideal_calibration,
    mask_inputs,
    residual_images,
)
from zcam.calib.record import calibrate as calibrate_stacks
from zcam.config.arguments import Arguments, as_path, shown
from zcam.config.base import Bool, Finite, Int, Text
from zcam.config.camera import camera_backend
from zcam.config.errors import InputError
from zcam.config.profile import Profile
from zcam.config.sim import PointsScene
from zcam.recon.masks import Mask, mask_from_settings
from zcam.rig.engine import RunState
from zcam.rig.storage.output_folders import check_output_folder, move_into_place, staging_folder
from zcam.rig.storage.runs import Run, open_run
from zcam.rig.workflows.acquire import ProfileSource, as_profile, run_acquisition, stopped_error

WORST_FRAMES = 3
"""Frames shown in a report's residual images: the worst-fitting ones."""

RunSource = Run | str | Path
"""An opened run, or the path of a run folder."""


def as_run(source: RunSource, name: str = "run") -> Run:
    """`source` as an opened run (InputError naming the folder when it is not one, or the
    parameter `name` when it is not a path)."""
    return (
        source
        if isinstance(source, Run)
        else open_run(as_path(name, source, "a Run or a run folder"))
    )


def warn_saturated(run: Run) -> None:
    """Warn when frames of the run have saturated pixels (counted per frame in its journal)."""
    note = run.saturation_note()
    if note is not None:
        warnings.warn(note, stacklevel=3)


def check_drift_degree(drift_degree: int, lead_mm: float | None, n_positions: int) -> None:
    """Refuse a drift model with as many terms as the run has positions, or more: a fit
    needs more positions than terms (and a degree of 10⁹ would never finish)."""
    lead_terms = 2 if lead_mm is not None else 0
    if drift_degree + 1 + lead_terms >= n_positions:
        most = n_positions - 2 - lead_terms
        raise InputError(
            f"drift_degree: expected at most {most} for the {n_positions} positions of the run "
            f"(a fit needs more positions than the model's terms), got {drift_degree}"
        )


def profile_source_depth_mm(profile: Profile) -> float | None:
    """Depth of the profile's simulated point source, when it has one on the axis."""
    scene = profile.sim.scene if profile.sim is not None else None
    if not isinstance(scene, PointsScene) or len(scene.positions_mm) != 1:
        return None
    x, y, z = scene.positions_mm[0]
    return float(z) if x == 0 and y == 0 else None


def profile_wavelength_mm(profile: Profile) -> float | None:
    """The simulated wavelength when the profile's renderer has diffraction on."""
    render = getattr(profile.sim, "render", None)
    return float(render.wavelength_mm) if render is not None and render.diffraction else None


def _positions(run: Run) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    frames = run.completed()
    if frames is None or len(run.indices) < MIN_POSITIONS:
        raise InputError(
            f"{run.path}: expected at least {MIN_POSITIONS} axial positions, got {len(run.indices)}"
        )
    return frames, run.stage_mm, run.gaps_mm


def stack_from_run(run: Run, source_depth_mm: float) -> PointSourceStack:
    """The point-source stack a run holds."""
    frames, stage_mm, gaps_mm = _positions(run)
    saturation = (
        float(2**run.profile.sensor.bit_depth - 1)
        if np.issubdtype(frames.dtype, np.integer)
        else None
    )
    return PointSourceStack(
        frames, stage_mm, gaps_mm, source_depth_mm, run.completed("dark"), saturation
    )


def source_depth(run: Run, given: float | None, option: str = "source_depth_mm") -> float:
    """The given source depth, else the run's simulated on-axis point source's."""
    depth = given if given is not None else profile_source_depth_mm(run.profile)
    if depth is None:
        raise InputError(
            f"{option}: expected the source depth in mm (the profile of {run.path} has no "
            "simulated on-axis point source to take it from)"
        )
    return depth


def check_compatible(first: Run, second: Run) -> None:
    """Two runs of one calibration must share the pixel pitch and the mask."""
    pitch, other = first.profile.frame_pixel_pitch_mm, second.profile.frame_pixel_pitch_mm
    if pitch != other:
        raise InputError(
            f"{second.path}: inconsistent pixel pitch: expected {pitch} mm as in {first.path}, "
            f"got {other} mm"
        )
    if first.profile.mask != second.profile.mask:
        raise InputError(f"{second.path}: mask: expected the mask of {first.path}, got another")


def run_mask(run: Run) -> Mask:
    """The run's mask; a file mask resolves against the run folder (as imported runs store it)."""
    return mask_from_settings(run.profile.mask, base_dir=run.path)


def as_lead_fit(value: LeadFit | str) -> LeadFit:
    """`value` as a `LeadFit` (InputError naming the choices)."""
    try:
        return LeadFit(value)
    except ValueError:
        choices = ", ".join(repr(f.value) for f in LeadFit)
        raise InputError(f"lead_fit: expected one of {choices}, got {value!r}") from None


def check_positive(**values: float | None) -> None:
    """Refuse a given value that is not finite and > 0, naming it."""
    for name, value in values.items():
        if value is not None and not (math.isfinite(value) and value > 0):
            raise InputError(f"{name}: expected a finite value > 0, got {value}")


def _sources(run_or_runs: RunSource | Sequence[RunSource]) -> list[RunSource]:
    sources = [run_or_runs] if isinstance(run_or_runs, Run | str | os.PathLike) else run_or_runs
    if not isinstance(sources, Sequence):
        raise InputError(
            f"run_or_runs: expected a run (a Run or its folder) or a list of two, got "
            f"{shown(run_or_runs)}"
        )
    if len(sources) not in (1, 2):
        raise InputError(
            f"run_or_runs: expected one point-source run, or two at different depths; got "
            f"{len(sources)}"
        )
    return list(sources)


def _depths(
    n_runs: int, source_depth_mm: float | tuple[float | None, ...] | None
) -> list[float | None]:
    if source_depth_mm is None or isinstance(source_depth_mm, float):
        depths = [source_depth_mm] + [None] * (n_runs - 1)
    else:
        depths = list(source_depth_mm)
    if len(depths) != n_runs:
        raise InputError(
            f"source_depth_mm: expected one depth per run ({n_runs}), got {len(depths)}"
        )
    check_positive(**{f"source_depth_mm[{k}]": d for k, d in enumerate(depths)})
    return depths


class CalibrateArguments(Arguments):
    """The arguments of `calibrate` by type; their ranges are checked where they are used."""

    source_depth_mm: Finite | tuple[Finite | None, ...] | None = Field(
        None, description="a source depth in mm, or a list of one per run"
    )
    ideal: Bool = False
    wavelength_nm: Finite | None = None
    drift_degree: Int = 2
    lead_mm: Finite | None = None
    lead_fit: LeadFit | Text = LeadFit.REFINE
    allow_damaged: Bool = False


def calibrate(
    run_or_runs: RunSource | Sequence[RunSource],
    *,
    source_depth_mm: float | Sequence[float] | None = None,
    ideal: bool = False,
    wavelength_nm: float | None = None,
    drift_degree: int = 2,
    lead_mm: float | None = None,
    lead_fit: LeadFit | str = LeadFit.REFINE,
    allow_damaged: bool = False,
) -> Calibration:
    """The calibration of the rig from a point-source run, or two at different depths.

    Parameters
    ----------
    run_or_runs
        A point-source run (a `Run` or its folder), or two: the source on the axis at two
        depths, whose difference is known, so that the source depth itself is fitted.
    source_depth_mm
        The source depth z_s (mm) of the run, or one per run. Default: the depth of the
        profile's simulated on-axis point source; with two runs the second depth is required.
    ideal
        Exact gaps from the run's plan and no drift, without fitting (ideal data, such as
        stacks rendered by another program).
    wavelength_nm
        Fit against diffraction-aware templates at this wavelength. Default: the profile's
        simulated wavelength when its renderer has diffraction on, else geometric templates.
    drift_degree
        Degree of the drift polynomial in the gap.
    lead_mm
        Lead-screw period of a periodic drift term, in stage readings: the stage reading per
        turn of the screw (steps per turn / steps per mm). None by default: no periodic term.
    lead_fit
        "refine" (default): fit the period within ±10 % of `lead_mm`, so that a period quoted
        as carriage travel per turn fits too; "hold": keep `lead_mm`; "search": find the period
        when `lead_mm` is not given.
    allow_damaged
        Leave out frames that are missing or fail their checksum (listed in the calibration's
        inputs, ``skipped_frames``) instead of refusing the run.

    Returns
    -------
    Calibration
        Per-position gaps, scale and drift, and the fitted models; `.write(path)` saves it.

    Raises
    ------
    InputError
        A run is not a point-source run zcam can read, the runs do not belong together, or a
        value is out of range.
    """
    arguments = CalibrateArguments.checked(
        source_depth_mm=source_depth_mm,
        ideal=ideal,
        wavelength_nm=wavelength_nm,
        drift_degree=drift_degree,
        lead_mm=lead_mm,
        lead_fit=lead_fit,
        allow_damaged=allow_damaged,
    )
    check_positive(wavelength_nm=wavelength_nm, lead_mm=lead_mm)
    lead_fit = as_lead_fit(lead_fit)
    if drift_degree < 0:
        raise InputError(f"drift_degree: expected 0 or more, got {drift_degree}")
    sources = _sources(run_or_runs)
    depths = _depths(len(sources), arguments.source_depth_mm)
    runs = [as_run(source, "run_or_runs").verified(allow_damaged) for source in sources]
    run, profile = runs[0], runs[0].profile
    for each in runs:
        warn_saturated(each)
    if not ideal and len(run.indices) >= MIN_POSITIONS:
        check_drift_degree(drift_degree, lead_mm, len(run.indices))
    if ideal:
        _, stage_mm, gaps_mm = _positions(run)
        return ideal_calibration(
            stage_mm,
            gaps_mm,
            profile.frame_pixel_pitch_mm,
            (run.frames.shape[1], run.frames.shape[2]),
            depths[0] or profile_source_depth_mm(profile),
            inputs={
                "run": str(run.path),
                "skipped_frames": run.skipped_json(),
                **mask_inputs(run_mask(run)),
            },
        )
    stack = stack_from_run(run, source_depth(run, depths[0]))
    wavelength_mm = wavelength_nm * 1e-6 if wavelength_nm else profile_wavelength_mm(profile)
    inputs: dict[str, Any] = {"run": str(run.path), "skipped_frames": run.skipped_json()}
    second = None
    if len(runs) == 2:
        check_compatible(run, runs[1])
        if depths[1] is None:
            raise InputError("source_depth_mm: expected the second run's source depth (mm)")
        second = stack_from_run(runs[1], depths[1])
        inputs["second_run"] = str(runs[1].path)
        inputs["second_skipped_frames"] = runs[1].skipped_json()
    return calibrate_stacks(
        stack,
        run_mask(run),
        profile.frame_pixel_pitch_mm,
        second=second,
        wavelength_mm=wavelength_mm,
        drift_degree=drift_degree,
        lead_mm=lead_mm,
        lead_fit=lead_fit,
        inputs=inputs,
    )


def check_report_folder(
    folder: str | Path, overwrite: bool = False, option: str = "report"
) -> Path:
    """Refuse a report folder that cannot be written, before any work: its parent must exist,
    and an existing folder only with `overwrite` (a file never); `option` names it."""
    return check_output_folder(folder, option=option, overwrite=overwrite)


def write_report(calibration: Calibration, folder: str | Path, overwrite: bool = False) -> Path:
    """Write the calibration's report plots into `folder`; return it.

    For a measured calibration the report also shows the worst-fitting frames of its run
    against the fitted template (the run named in the calibration's inputs). The folder is
    built under a temporary sibling name and moved into place (`rig.storage.output_folders`), so a
    failure leaves no half report; an existing folder is refused unless `overwrite`, which
    replaces it whole once the new one is complete.
    """
    from zcam.calib.report import write_report as write_plots

    folder = check_report_folder(folder, overwrite)
    images: dict[int, ResidualImage] = {}
    if calibration.kind == "measured" and calibration.inputs.get("run"):
        run = open_run(calibration.inputs["run"]).verified(
            allow_damaged=bool(calibration.inputs.get("skipped_frames"))
        )
        stack = stack_from_run(run, float(calibration.inputs["source_depth_mm"]))
        images = residual_images(
            stack, run_mask(run), calibration, WORST_FRAMES, calibration.inputs.get("wavelength_mm")
        )
    staging = staging_folder(folder)
    try:
        write_plots(calibration, staging, images)
        move_into_place(staging, folder, overwrite=overwrite)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    return folder


def summary(calibration: Calibration) -> dict[str, Any]:
    """The calibration's figures, as `zcam calibrate` prints them."""
    model = calibration.scale_model
    return {
        "kind": calibration.kind,
        "positions": len(calibration.stage_mm),
        "used": int(calibration.usable.sum()),
        "flagged": {str(k): f for k, f in enumerate(calibration.flags) if f},
        "source_depth_mm": model.source_depth_mm,
        "depth_fitted": model.depth_fitted,
        "source_depth_sigma_mm": model.source_depth_sigma_mm,
        "gap_at_stage_zero_mm": model.gap_at_stage_zero_mm,
        "gap_at_stage_zero_sigma_mm": model.gap_at_stage_zero_sigma_mm,
        "gap_per_stage_mm": model.gap_per_stage_mm,
        "gap_per_stage_sigma": model.gap_per_stage_sigma,
        "scale_residual_rms": model.residual_rms,
        "drift_residual_rms_px": list(calibration.drift_model.residual_rms_px),
        "lead_mm": calibration.drift_model.lead_mm,
        "lead_fitted": calibration.drift_model.lead_fitted,
        "gap_range_mm": [float(calibration.gaps_mm.min()), float(calibration.gaps_mm.max())],
        "max_drift_px": float(
            np.max(np.abs(calibration.drift_px[calibration.usable]), initial=0.0)
        ),
    }


def check_point_source_profile(profile: Profile, source_depth_mm: float | None, where: str) -> None:
    """Refuse, before anything moves, a profile that cannot give a point-source stack.

    A simulated camera must render one on-axis point source; any rig needs the source depth,
    given or taken from that simulated source.
    """
    simulated_depth = profile_source_depth_mm(profile)
    if camera_backend(profile.camera.kind).renders_at_stage and simulated_depth is None:
        raise InputError(
            f'{where}: [sim.scene]: expected one point source on the axis (kind = "points", '
            "positions_mm = [[0, 0, z_s]]) for a calibration stack"
        )
    if source_depth_mm is None and simulated_depth is None:
        raise InputError(
            f"source_depth_mm: expected the source depth in mm (the profile {where} has no "
            "simulated on-axis point source to take it from)"
        )


def acquire_point_source(
    profile: ProfileSource,
    out: str | Path,
    *,
    source_depth_mm: float | None = None,
    progress: bool = True,
) -> Run:
    """Acquire a point-source run for a calibration into the new folder `out`.

    The profile is checked before anything moves (see `check_point_source_profile`). Raises
    `AcquisitionStopped` when the run ends early; its frames are kept.
    """
    checked = as_profile(profile)
    check_point_source_profile(checked, source_depth_mm, str(profile))
    out = Path(out)
    if out.exists():
        raise InputError(
            f"{out}: already exists; give a new RUN folder to acquire into, or calibrate "
            "that run without --acquire"
        )
    status = run_acquisition(checked, out, progress=progress)
    if status.state is not RunState.COMPLETED:
        raise stopped_error(out, status)
    return open_run(out)
