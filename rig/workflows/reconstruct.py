"""Reconstruct a 3D volume from a run and its calibration (`zcam reconstruct`).

The frames' true gaps and drifts come from the calibration, evaluated at each frame's stage
reading s_k (the journal's `stage_mm`, DESIGN.md §4): D_k = D0 + g·s_k, drift δ(D_k). Dark frames, when the run has them, are averaged
and subtracted. Defaults (solver, λ, iterations, depth range) come from the run's profile
`[recon]` block. The `psf` kernel is built from the calibration's own point-source run (the
frame nearest the middle of its gap range, de-scaled to mask coordinates), which captures
diffraction and fabrication errors that the ideal mask misses.

The default model is `sensor`, by measurement: on the independent fixture it predicts every raw
frame within 1.9 % (the resampled path is 3.4 % off at the nearest plane, 1.7 % overall;
tests/test_sensor_model.py, benchmarks/resample.py); both localize every Fig. 5 ball (tests/
test_paper_fig5.py), and on the demo rig the sensor path also centres the ball on the nearest
end plane (Δỹ 0.01 voxel against 1.01 resampled), at the same cost per iteration.

Before any frame is read, `prepare` resolves the options (a `config.recon.ReconOptions`, which
`reconstruct`'s keywords, the command line's flags and a sweep's tasks are checked into once;
the profile's `[recon]` supplies what is not given), applies the binning and region of interest
(`recon.resample.SensorWindow`: the model uses the binned pitch) and plans the problem; its
`estimate` gives the peak memory and time, which `reconstruct` logs and checks against the
memory available (`check_memory` refuses with one line naming a binning that fits). The solver
is looked up in recon's registry (`recon.registry`) as the options are resolved, before any
frame is read: an unknown name is refused in one line listing the registered ones. `execute`
then runs it. With `lambda_rel="auto"` λ is chosen from the data as it runs
(`recon.regularization_choice`), with the noise the run knows (`frame_noise`: the simulated
camera's model, or its dark frames; GCV where it knows none); the summary's `lambda_choice`
records the rule, λ and the curve (lambda.png draws it). The Cartesian volume is resampled a few depth planes at a time, after the operator
and the solver's buffers are gone.

A calibration belongs to its mask: one fitted on another mask than the run's is refused, naming
both (`calib.record.check_fitted_mask`). A run whose gaps reach beyond the gaps the calibration
was fitted on (by more than half their spacing) is reconstructed with the calibration's models
extrapolated, and a warning that the volume's summary also records (`warnings`).

Every frame and dark is checked against its journal checksum as it is read: a run with missing
or damaged frames is refused (`DamagedRun`, naming them) unless `allow_damaged`, which leaves
them out and lists them in the summary's `skipped_frames`. Frames with saturated pixels are
warned about. Progress goes to the `zcam.rig.workflows.reconstruct` logger; warnings (no dark
frames, saturation, skipped frames, an undersampled PSF) are `UserWarning`s.
"""

from __future__ import annotations

import functools
import logging
import math
import os
import resource
import time
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from zcam.calib.record import Calibration, check_fitted_mask
from zcam.config.arguments import checked_bool
from zcam.config.camera import SimCamera
from zcam.config.errors import InputError
from zcam.config.names import option, setting
from zcam.config.profile import Profile
from zcam.config.recon import AUTO, ReconOptions
from zcam.config.sim import PointsScene, SpheresScene
from zcam.recon.grids import SceneGrid
from zcam.recon.kernel import separable_terms
from zcam.recon.masks import Mask, mask_from_settings
from zcam.recon.reconstruct import (
    MachineRates,
    ModelPath,
    OperatorCache,
    ProblemPlan,
    ResourceEstimate,
    SceneMargin,
    StackGeometry,
    estimate_resources,
    format_bytes,
    plan_problem,
    problem_from_plan,
    psf_mask,
    solve_problem,
    window_geometry,
)
from zcam.recon.registry import default_lambda_rel, solver_spec
from zcam.recon.regularization_choice import iterations_budget, noise_energy
from zcam.recon.resample import SensorWindow
from zcam.recon.scene import cartesian_axes, to_cartesian
from zcam.rig.storage.runs import Run, open_run
from zcam.rig.storage.volumes import Reconstruction
from zcam.rig.workflows.calibrate import RunSource, as_run, run_mask, warn_saturated

log = logging.getLogger(__name__)

PITCH_RTOL = 1e-6


def run_frames(run: Run) -> np.ndarray:
    """The completed frames (slot order) as float32, less the mean dark frame when there is one."""
    stored = run.completed()
    if stored is None:
        raise InputError(f"{run.path}: the run has no completed frames")
    frames = stored.astype(np.float32)
    darks = run.completed("dark")
    if darks is not None:
        frames -= darks.astype(np.float32).mean(axis=0)
    elif np.issubdtype(stored.dtype, np.integer):
        warnings.warn(
            f"{run.path} has no dark frames, so the camera's offset stays in the data "
            "(set plan.n_dark in the profile to take some)",
            stacklevel=2,
        )
    return frames


def calibrated_geometry(run: Run, calibration: Calibration) -> StackGeometry:
    """True gaps and drifts of a run's frames from a calibration; checks they belong together."""
    pitch = run.profile.frame_pixel_pitch_mm
    if not math.isclose(pitch, calibration.pixel_pitch_mm, rel_tol=PITCH_RTOL):
        raise InputError(
            f"{run.path}: pixel pitch {pitch} mm differs from the calibration's {calibration.pixel_pitch_mm} mm"
        )
    shape = tuple(run.frames.shape[1:])
    if shape != tuple(calibration.frame_shape):
        raise InputError(
            f"{run.path}: frame shape {shape} differs from the calibration's {tuple(calibration.frame_shape)}"
        )
    gaps = np.asarray(calibration.gap_mm_at(run.stage_mm), dtype=np.float64)
    if np.any(~np.isfinite(gaps)) or np.any(gaps <= 0):
        raise InputError(
            f"{run.path}: the calibration maps this run's stage readings to non-positive gaps"
        )
    return StackGeometry(gaps, np.asarray(calibration.drift_px_at(gaps), dtype=np.float64), pitch)


def _named(calibration_path: Path | None) -> str:
    return str(calibration_path) if calibration_path is not None else "(given as an object)"


def extrapolation_note(
    run: Run, calibration: Calibration, geometry: StackGeometry, calibration_path: Path | None
) -> str | None:
    """A warning when the run's gaps reach beyond the gaps the calibration was fitted on by
    more than half their mean spacing (its scale and drift models are extrapolated there),
    else None."""
    fitted = np.asarray(calibration.gaps_mm, dtype=np.float64)[calibration.usable]
    fitted = fitted[np.isfinite(fitted)]
    if fitted.size < 2:
        return None
    low, high = float(fitted.min()), float(fitted.max())
    margin = (high - low) / (fitted.size - 1) / 2
    near, far = float(np.min(geometry.gaps_mm)), float(np.max(geometry.gaps_mm))
    if low - margin <= near and far <= high + margin:
        return None
    return (
        f"{run.path}: gaps {near:.3f}–{far:.3f} mm reach beyond the {low:.3f}–{high:.3f} mm the "
        f"calibration {_named(calibration_path)} was fitted on; its gap and drift models are "
        "extrapolated there (calibrate over the run's whole range)"
    )


def _resolve(path_text: str, near: Path | None) -> Path:
    path = Path(path_text)
    if path.is_absolute() or near is None or not (near.parent / path).exists():
        return path
    return near.parent / path


def kernel_mask(
    kind: str, run: Run, calibration: Calibration, calibration_path: Path | None = None
) -> Mask:
    """The ideal mask from the run's profile, or the PSF-derived one from the calibration's run.

    A relative run path in the calibration is looked up beside `calibration_path` (the
    calibration file; `Calibration.read` has already done so), then from the working folder (a
    file written before run paths were stored relative to it).
    """
    ideal = mask_from_settings(run.profile.mask, base_dir=run.path)
    if kind == "mask":
        return ideal
    source = calibration.inputs.get("run")
    depth = calibration.inputs.get("source_depth_mm")
    if not source or not depth:
        raise InputError(
            f"{calibration_path or 'calibration'}: the psf kernel needs a measured calibration "
            "that names its point-source run"
        )
    psf_run = open_run(_resolve(str(source), calibration_path))
    k = int(np.argmin(np.abs(calibration.gaps_mm - np.median(calibration.gaps_mm))))
    frame = run_frames(psf_run)[k]
    measured = psf_mask(
        frame,
        float(calibration.gaps_mm[k]),
        float(depth),
        calibration.pixel_pitch_mm,
        tuple(calibration.drift_px[k]),
        reference=ideal,
    )
    if measured.pitch_mm > ideal.pitch_mm / 2:
        warnings.warn(
            f"the point-source frame samples the mask every {measured.pitch_mm:.4f} mm, "
            f"coarser than half its {ideal.pitch_mm} mm cells; the PSF kernel will be blurred "
            "(a finer sensor or a nearer source helps; kernel 'mask' avoids it)",
            stacklevel=2,
        )
    return measured


def as_calibration(source: Calibration | str | Path) -> tuple[Calibration, Path | None]:
    """A calibration and the file it came from (None for one given as an object)."""
    if isinstance(source, Calibration):
        return source, None
    path = Path(source)
    if path.is_dir():
        raise InputError(
            f"{path}: expected a calibration file (as zcam calibrate writes), got a folder"
        )
    if not path.is_file():
        raise InputError(f"{path}: no such calibration file")
    return Calibration.read(path), path


@dataclass
class ReconstructionSetup:
    """A reconstruction with every option resolved (`options`: none is None) and its problem
    planned; nothing large is loaded yet (`prepare`). `estimate` is its peak memory and time."""

    run: Run
    calibration: Calibration
    calibration_path: Path | None
    options: ReconOptions
    window: SensorWindow
    mask: Mask
    geometry: StackGeometry
    """The frames' geometry as the model sees them: windowed and binned."""
    plan: ProblemPlan
    estimate: ResourceEstimate
    warnings: list[str] = field(default_factory=list)
    """What `prepare` warned about, which the volume's summary also records."""

    @property
    def lambda_rel(self) -> float | str:
        """λ_rel: the option's, else the profile's, else the solver's default; or "auto"
        (chosen from the data as the reconstruction runs)."""
        assert self.options.lambda_rel is not None, "prepare resolves it"
        return self.options.lambda_rel

    @property
    def auto_lambda(self) -> bool:
        """λ is chosen from the data (`lambda_rel` "auto")."""
        return self.options.lambda_rel == AUTO

    def summary(self) -> dict[str, Any]:
        """The options and the estimate, as `--dry-run` prints them."""
        options = self.options
        return {
            "run": str(self.run.path),
            "solver": options.solver,
            "lambda_rel": self.lambda_rel,
            "iterations": options.iterations,
            "tol": options.tol,
            "model": options.model,
            "kernel": options.kernel,
            "depth_range_mm": list(options.depth_range_mm),
            "bin": self.window.binning,
            "roi": list(self.window.roi_px) if self.window.roi_px else None,
            "scene_margin": options.scene_margin,
            "frame_shape": list(self.plan.frame_shape),
            "pixel_pitch_mm": self.geometry.pixel_pitch_mm,
            "estimate": self.estimate.to_dict(),
            "available_bytes": available_memory_bytes(),
        }


def available_memory_bytes() -> int:
    """Memory the system can give this process now: MemAvailable on Linux, else free pages."""
    try:
        with open("/proc/meminfo") as stream:
            for line in stream:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return int(os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE"))


def resident_bytes() -> int:
    """This process's resident memory now (Linux), else its peak so far."""
    try:
        with open("/proc/self/statm") as stream:
            return int(stream.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    except OSError:
        return int(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss) * 1024


def frame_shape(run: Run) -> tuple[int, int]:
    """(rows, columns) of the run's full frames."""
    rows, cols = run.frames.shape[1:]
    return int(rows), int(cols)


def _load_bytes(run: Run, window: SensorWindow, noise: bool = False) -> int:
    """What `run_frames` and the window hold at once: the stored stack, its float32 copy and
    the binned copy (or the darks being averaged); with `noise` (λ chosen from the data), the
    frames' noise variance and a draw of it too."""
    n_frames = len(run.frame_entries)
    shape = frame_shape(run)
    pixels = n_frames * math.prod(shape)
    stored = pixels * np.dtype(run.frames.dtype).itemsize
    binned = 0 if window.is_identity else n_frames * math.prod(window.shape(shape)) * 4
    return pixels * 4 * (3 if noise else 1) + max(stored, binned)


@functools.cache
def _rates(fft: tuple[int, ...]) -> MachineRates:
    """This machine's FFT and memory throughput at the FFT size `fft`, measured once per
    process and size."""
    return MachineRates.measure(fft)


def prepare(
    run: RunSource,
    calibration: Calibration | str | Path,
    options: ReconOptions | None = None,
    *,
    allow_damaged: bool = False,
) -> ReconstructionSetup:
    """Resolve a reconstruction's options (checked: `ReconOptions.checked`; default: all left
    to the profile) against the run's profile and recon's solver registry, and plan it; no
    frames are read. `allow_damaged` as `reconstruct`'s."""
    opened = as_run(run)
    resolved = resolve_options(opened, options or ReconOptions())
    run = opened.verified(allow_damaged)
    warn_saturated(run)
    calibration, calibration_path = as_calibration(calibration)
    auto = resolved.lambda_rel == AUTO
    near, far = resolved.depth_range_mm
    window = SensorWindow(resolved.binning, resolved.roi_px)
    check_fitted_mask(calibration, run_mask(run), str(run.path), _named(calibration_path))
    full = calibrated_geometry(run, calibration)
    note = extrapolation_note(run, calibration, full, calibration_path)
    if note is not None:
        warnings.warn(note, stacklevel=2)
    full_shape = frame_shape(run)
    geometry = window_geometry(full, full_shape, window)
    mask = kernel_mask(resolved.kernel, run, calibration, calibration_path)
    plan = plan_problem(
        geometry,
        window.shape(full_shape),
        mask,
        depth_near_mm=near,
        depth_far_mm=far,
        model=ModelPath(resolved.model),
        planes=resolved.planes,
        scene_margin=resolved.scene_margin,
        off_axis=window.roi_px is not None,
    )
    estimate = estimate_resources(
        plan,
        solver=resolved.solver,
        iterations=iterations_budget(resolved.iterations) if auto else resolved.iterations,
        rates=_rates(plan.fft_shape),
        baseline_bytes=resident_bytes(),
        load_bytes=_load_bytes(run, window, auto),
        separable_mask=separable_terms(mask) is not None,
        lambda_path=auto,
    )
    return ReconstructionSetup(
        run=run,
        calibration=calibration,
        calibration_path=calibration_path,
        options=resolved,
        window=window,
        mask=mask,
        geometry=geometry,
        plan=plan,
        estimate=estimate,
        warnings=[] if note is None else [note],
    )


def known_solver(options: ReconOptions) -> ReconOptions:
    """`options`, with the solver they name (if any) looked up in recon's registry first: an
    unknown one is refused in one line listing the registered ones, before any work."""
    if "solver" in options.model_fields_set:
        solver_spec(options.solver)
    return options


def resolve_options(run: Run, options: ReconOptions) -> ReconOptions:
    """`options` resolved against the run profile's `[recon]` block (`ReconOptions.resolved`),
    with its solver looked up in recon's registry first: an unknown name is refused in one line
    listing the registered ones, naming the option, or the profile's `recon.solver` when it
    came from there; a solver that cannot solve the chosen model says which it solves."""
    if "solver" in options.model_fields_set:
        spec = solver_spec(options.solver)
    else:
        spec = solver_spec(run.profile.recon.solver, f"{run.path}: recon.solver")
    if options.model not in spec.models:
        raise InputError(
            f"solver {spec.name}: solves the {' or '.join(spec.models)} model only, got model "
            f"{options.model} ({setting('model', spec.models[0])})"
        )
    return options.resolved(run.profile.recon, default_lambda_rel)


MAX_SUGGESTED_BIN = 16


def check_memory(setup: ReconstructionSetup, available_bytes: int | None = None) -> None:
    """Refuse a reconstruction whose estimate exceeds the available memory, in one line that
    says what would fit ("needs 31 GB, 22 GB free: try --bin 2")."""
    free = available_memory_bytes() if available_bytes is None else available_bytes
    needed = setup.estimate.peak_bytes
    if needed <= free:
        return
    advice = f"no binning up to {MAX_SUGGESTED_BIN} fits; free memory or use {option('roi_px')}"
    full_shape = frame_shape(setup.run)
    for factor in range(setup.window.binning + 1, MAX_SUGGESTED_BIN + 1):
        window = SensorWindow(factor, setup.window.roi_px)
        try:
            shape = window.shape(full_shape)
            trial_plan = plan_problem(
                window_geometry(
                    calibrated_geometry(setup.run, setup.calibration),
                    full_shape,
                    window,
                ),
                shape,
                setup.mask,
                depth_near_mm=setup.options.depth_range_mm[0],
                depth_far_mm=setup.options.depth_range_mm[1],
                model=ModelPath(setup.options.model),
                planes=setup.plan.planes,
                scene_margin=setup.options.scene_margin,
                off_axis=window.roi_px is not None,
            )
        except InputError:
            break
        auto = setup.auto_lambda
        iterations = setup.options.iterations
        estimate = estimate_resources(
            trial_plan,
            solver=setup.options.solver,
            iterations=iterations_budget(iterations) if auto else iterations,
            rates=_rates(trial_plan.fft_shape),
            baseline_bytes=needed - max(setup.estimate.phases_bytes.values()),
            load_bytes=_load_bytes(setup.run, window, auto),
            separable_mask=separable_terms(setup.mask) is not None,
            lambda_path=auto,
        )
        if estimate.peak_bytes <= free:
            advice = f"try {setting('binning', factor)}"
            break
    raise InputError(f"needs {format_bytes(needed)}, {format_bytes(free)} free: {advice}")


def reconstruct(
    run: RunSource,
    calibration: Calibration | str | Path,
    *,
    solver: str | None = None,
    lambda_rel: float | str | None = None,
    iterations: int | None = None,
    tol: float | None = None,
    model: str = ModelPath.SENSOR.value,
    kernel: str = "mask",
    planes: str | Sequence[int] = "all",
    depth_range_mm: tuple[float, float] | None = None,
    binning: int | None = None,
    roi_px: Sequence[int] | None = None,
    scene_margin: SceneMargin | None = None,
    progress: bool = True,
    allow_damaged: bool = False,
) -> Reconstruction:
    """Reconstruct the 3D volume of a run with its calibration.

    Parameters
    ----------
    run
        The scene run (a `Run` or its folder), from `acquire` or `import_stack`.
    calibration
        A `Calibration` or its file (``calibration.json``); `Calibration.ideal`-style
        calibrations (exact gaps, no drift) work too.
    solver
        A name of recon's solver registry (`zcam.recon.registry.solver_names()`): ``"sparsa"``
        (non-negative L1, the fastest to its minimum), ``"fista"`` (L1), ``"tv"`` (3D total
        variation), ``"tikhonov"`` (CG), ``"admm"``, ``"admm-tv"``, ``"admm-tikhonov"`` (ADMM,
        resampled model), or one registered with `zcam.recon.registry.register_solver`.
        Default: the run profile's ``recon.solver`` (``"sparsa"``).
    lambda_rel
        Regularization relative to the data (λ_abs = λ_rel·‖Aᵀi‖∞ with ‖A‖ = 1; ·‖A‖² for
        Tikhonov), or ``"auto"``: chosen from the data, by the discrepancy principle where the
        run knows its noise (the simulated camera's model, or two or more dark frames), else by
        GCV (`zcam.recon.regularization_choice`; the summary's ``lambda_choice`` and lambda.png
        show the curve). Default: ``recon.lambda_rel``, else the solver's (0.003 for L1 and
        Tikhonov, 3e-4 for TV).
    iterations
        The solver's iteration budget. Default: ``recon.iterations``.
    tol
        Stop sooner when the objective changes by at most this, relative, over an iteration;
        0 runs the whole budget. Default: ``recon.tol``.
    model
        ``"sensor"``: raw pixels against P∘K (default); ``"resampled"``: the data resampled
        into (p̃, d̃) against K.
    kernel
        ``"mask"``: the ideal mask of the profile; ``"psf"``: the de-scaled point-source frame
        of the calibration's run.
    planes
        ``"all"``, ``"farthest"``, or the frame indices of a static-sensor subset.
    depth_range_mm
        (near, far) scene depths in mm. Default: ``recon.depth_near_mm``, ``depth_far_mm``.
    binning
        Average n × n pixels into one; the model uses the binned pitch. Default: ``recon.bin``.
    roi_px
        (x, y, width, height): the region of interest in pixels of the full frame, before
        binning. Default: ``recon.roi``, else the whole frame.
    scene_margin
        Voxels the scene extends beyond the measurement on each side laterally, or a field:
        ``"auto"``, the field the measurement constrains well (every point whose shadow covers
        the measurement's centre at every gap; at the paper's size 45 and 15 voxels a side,
        about 1.35× the time per iteration of 0), or ``"full"``, every point whose shadow
        falls on the sensor at some gap (200 a side there, 15× the scene voxels and about 6×
        the time per iteration). Default: ``recon.scene_margin`` (``"auto"``).
    progress
        Show the solver's progress bar on stderr, whether or not it is a terminal (in a
        notebook too).
    allow_damaged
        Leave out frames that are missing or fail their checksum (listed in the summary's
        ``skipped_frames``) instead of refusing the run.

    Returns
    -------
    Reconstruction
        `.volume` on `.axes_mm` (z, y, x in mm), the model volume and its scene grid, and a
        `.summary` (with the estimate, iterations and times); `.write(folder)` saves it,
        `open_volume(folder)` reads it back.

    Raises `InputError` before anything large is allocated when the estimated peak memory
    exceeds the memory available ("needs 31 GB, 22 GB free: try --bin 2").
    """
    options = known_solver(
        ReconOptions.from_keywords(
            solver=solver,
            lambda_rel=lambda_rel,
            iterations=iterations,
            tol=tol,
            model=model,
            kernel=kernel,
            planes=planes,
            depth_range_mm=depth_range_mm,
            binning=binning,
            roi_px=roi_px,
            scene_margin=scene_margin,
        )
    )
    progress = checked_bool("progress", progress)
    allow_damaged = checked_bool("allow_damaged", allow_damaged)
    setup = prepare(run, calibration, options, allow_damaged=allow_damaged)
    log.info("estimate: %s", setup.estimate.describe())
    check_memory(setup)
    return execute(setup, progress=progress)


def load_frames(setup: ReconstructionSetup) -> np.ndarray:
    """The run's frames, dark-subtracted, through the setup's window (float32)."""
    return setup.window.apply(run_frames(setup.run))


QUANTIZATION_VARIANCE_ADU2 = 1.0 / 12.0


def frame_noise(run: Run, frames: np.ndarray) -> tuple[np.ndarray | None, str]:
    """The per-pixel noise variance (ADU²) of the run's dark-subtracted full `frames`, and where
    it came from; None where the run does not know it.

    The simulated camera's model (the profile's `sim.noise` and camera gain g·adu_per_e ADU per
    electron): read noise (g·read_noise_e)², quantization 1/12, shot noise g·signal, and the
    mean dark's own noise (read and quantization over n_dark). Otherwise two or more dark
    frames: their per-pixel variance (read noise and quantization, mean over the sensor), times
    1 + 1/n_dark; without a gain the shot noise is not known and not counted."""
    darks = run.completed("dark")
    n_dark = 0 if darks is None else len(darks)
    profile = run.profile
    if isinstance(profile.camera, SimCamera) and profile.sim is not None:
        noise = profile.sim.noise
        full_scale = 2**profile.sensor.bit_depth - 1
        adu_per_e = noise.adu_per_e or (full_scale - noise.dark_offset_adu) / noise.full_well_e
        gain = profile.camera.gain * adu_per_e
        floor = (gain * noise.read_noise_e) ** 2 if noise.read_noise else 0.0
        floor += QUANTIZATION_VARIANCE_ADU2
        floor *= 1.0 + (1.0 / n_dark if n_dark else 0.0)
        variance = np.full(frames.shape, floor, dtype=np.float32)
        if noise.shot_noise:
            variance += gain * np.maximum(frames, 0.0)
        return variance, "camera model (sim.noise, camera gain): read, quantization and shot noise"
    if darks is not None and n_dark >= 2:
        read = float(darks.astype(np.float32).var(axis=0, ddof=1).mean(dtype=np.float64))
        variance = np.full(frames.shape, read * (1.0 + 1.0 / n_dark), dtype=np.float32)
        return variance, f"{n_dark} dark frames: read noise (shot noise unknown without a gain)"
    return None, "unknown: no camera model and fewer than two dark frames"


def execute(
    setup: ReconstructionSetup,
    *,
    progress: bool = True,
    cache: OperatorCache | None = None,
    workers: int | None = None,
) -> Reconstruction:
    """Run a prepared reconstruction; `cache` reuses operators built for the same mask, grids
    and geometry (a sweep's worker keeps one), `workers` FFT threads (default: every core)."""
    start = time.perf_counter()
    run, plan, options = setup.run, setup.plan, setup.options
    auto = setup.auto_lambda
    raw = run_frames(run)
    frames = setup.window.apply(raw)
    variance, noise_source = frame_noise(run, raw) if auto else (None, "")
    del raw
    near, far = options.depth_range_mm
    log.info(
        "%d frames of %d×%d (bin %d), %s model, %s kernel, depths %g–%g mm",
        *frames.shape,
        setup.window.binning,
        options.model,
        options.kernel,
        near,
        far,
    )
    problem = problem_from_plan(
        frames, setup.geometry, setup.mask, plan, workers=workers, cache=cache
    )
    del frames
    log.info(
        "kernel and operator %.1f s, data %.1f s; scene %s, %d of %d frames",
        problem.timings_s["kernel_s"],
        problem.timings_s["data_s"],
        problem.scene.shape,
        len(problem.planes),
        plan.n_frames,
    )
    energy = None
    if variance is not None:
        data_of, window, geometry = problem.data_of, setup.window, setup.geometry
        energy = noise_energy(variance, lambda noise: data_of(window.apply(noise), geometry))
    del variance
    solve_start = time.perf_counter()
    solution = solve_problem(
        problem,
        solver=options.solver,
        lambda_rel=setup.lambda_rel,
        iterations=options.iterations,
        tol=options.tol,
        progress=progress,
        rank=setup.estimate.deflation_rank or None,
        noise=energy,
    )
    result, chosen = solution.result, solution.lambda_choice
    choice: dict[str, Any] | None = None
    lambda_rel = float(chosen.lambda_rel if chosen is not None else setup.lambda_rel)
    if chosen is not None:
        choice = {
            **chosen.to_dict(),
            "noise_source": noise_source,
            "path_s": time.perf_counter() - solve_start - result.elapsed_s,
        }
        log.info("λ_rel %.3g by %s (%s)", lambda_rel, chosen.rule, noise_source)
    del solution
    scene, timings = problem.scene, problem.timings_s
    del problem
    log.info(
        "%s: %d iterations in %.1f s (%s)",
        options.solver,
        result.iterations,
        result.elapsed_s,
        result.stop_reason,
    )
    cartesian, axes_mm = cartesian_volume(result.volume, scene)
    summary = {
        "title": (
            f"{run.path.name}: {options.solver}, λ_rel {lambda_rel:.3g}"
            f"{' (auto)' if auto else ''}, {options.model} model"
        ),
        "run": os.path.abspath(run.path),
        "calibration": os.path.abspath(setup.calibration_path) if setup.calibration_path else None,
        "solver": options.solver,
        "lambda_rel": lambda_rel,
        "lambda_abs": result.lambda_abs,
        "iterations": result.iterations,
        "tol": options.tol,
        "stop_reason": str(result.stop_reason),
        "model": options.model,
        "kernel": options.kernel,
        "planes": plan.planes,
        "skipped_frames": run.skipped_json(),
        "warnings": list(setup.warnings),
        "depth_range_mm": [near, far],
        "bin": setup.window.binning,
        "roi": list(setup.window.roi_px) if setup.window.roi_px else None,
        "pixel_pitch_mm": setup.geometry.pixel_pitch_mm,
        "scene_margin": options.scene_margin,
        "scene_shape": list(scene.shape),
        "estimate": setup.estimate.to_dict(),
        "history": result.history,
        **({"lambda_choice": choice} if choice is not None else {}),
        "timings_s": {
            **timings,
            "solver_s": result.elapsed_s,
            "solver_setup_s": result.setup_s,
            "total_s": time.perf_counter() - start,
        },
    }
    return Reconstruction(
        volume=cartesian,
        axes_mm=axes_mm,
        model_volume=result.volume,
        scene_grid=scene,
        summary=summary,
        truth_mm=simulated_truth_mm(run.profile),
    )


def simulated_truth_mm(profile: Profile) -> np.ndarray | None:
    """The (x, y, z) mm centres of the profile's simulated points or balls when its frames are
    renders of them (the virtual camera), else None: what the figures mark as the truth."""
    scene = profile.sim.scene if profile.sim is not None else None
    if profile.camera.kind != "sim":
        return None
    if isinstance(scene, SpheresScene):
        return np.asarray(scene.centres_mm, dtype=np.float64).reshape(-1, 3)
    if isinstance(scene, PointsScene):
        return np.asarray(scene.positions_mm, dtype=np.float64).reshape(-1, 3)
    return None


CARTESIAN_CHUNK_PLANES = 8


def cartesian_volume(
    volume: np.ndarray, scene: SceneGrid
) -> tuple[np.ndarray, tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """`to_cartesian`, a few depth planes at a time (its coordinate arrays are float64)."""
    z, y, x = cartesian_axes(scene)
    out = np.empty((z.size, y.size, x.size), dtype=np.float32)
    for first in range(0, z.size, CARTESIAN_CHUNK_PLANES):
        chunk = slice(first, first + CARTESIAN_CHUNK_PLANES)
        out[chunk], _ = to_cartesian(volume, scene, (z[chunk], y, x))
    return out, (z, y, x)
