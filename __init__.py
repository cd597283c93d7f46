"""zcam: a lensless camera whose sensor moves behind a fixed mask, from the bench to a 3D volume.

The whole pipeline from Python, on the bundled simulated rig (`stage.port = "sim"`)::

    import zcam

    zcam.acquire("sim-point", "cal-run")           # a point source on the axis, 100 mm out
    calibration = zcam.calibrate("cal-run", source_depth_mm=100)
    run = zcam.acquire("sim", "scene-run")         # the paper's five 0.2 mm balls
    result = zcam.reconstruct(run, calibration, solver="fista")
    result.write("volume")                         # zcam.open_volume("volume") reads it back

The API (each function's docstring has its Parameters section):

- `open_run(path) -> Run`: a run folder (frames, journal, record), as acquired or imported.
- `acquire(profile, out, *, resume, home, progress, sinks) -> Run`: acquire a profile's z-stack;
  each `FrameSink` in `sinks` sees every frame as it is taken, once it is on disk.
- `import_stack(source, out, …) -> Run`: a stack taken with other software, as a run.
- `calibrate(run_or_runs, *, source_depth_mm, …) -> Calibration`: per-position gaps, scale
  and drift from point-source runs; `Calibration.read(path)` / `.write(path)`.
- `reconstruct(run, calibration, *, solver, lambda_rel, iterations, tol, model, kernel, planes,
  depth_range_mm, binning, roi_px, scene_margin, …) -> Reconstruction`: the 3D volume, with `.volume`, `.axes_mm`,
  `.summary` and `.write(folder)`; `open_volume(folder)` reads one back.
- `reconstruct_many(runs, calibration, out, *, settings, scheduler, resume, …) -> SweepOutcome`:
  every (run, setting) into out/<run>/<setting>/, on dask.distributed when installed.
- `analyze(masks, …)`: the 3D MTF and resolution analysis of masks (paper §4).
- `open_stage(profile) -> StageControl`: the profile's stage, to home, move (to a reading or a
  gap), stop and ask for its status, as `zcam stage` does.
- `load_profile(name_or_path) -> Profile`: a validated rig profile.

Errors derive from `ZcamError`: `InputError` (invalid input: a profile, an argument, a file),
`RigError` (a device or a run that failed; `AcquisitionStopped` keeps its frames and can be
resumed) and `CalibrationError` (data that admit no physical fit).
Conventions (units, axes, the model, the files on disk) are in the design contract, DESIGN.md,
which ships inside the package: its path is
`importlib.resources.files("zcam") / "docs" / "DESIGN.md"` (docs/DESIGN.md in the repository).
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

_EXPORTS = {
    "open_run": "zcam.rig.storage.runs",
    "Run": "zcam.rig.storage.runs",
    "acquire": "zcam.rig.workflows.acquire",
    "import_stack": "zcam.rig.workflows.import_stack",
    "calibrate": "zcam.rig.workflows.calibrate",
    "Calibration": "zcam.calib.record",
    "reconstruct": "zcam.rig.workflows.reconstruct",
    "reconstruct_many": "zcam.rig.workflows.sweep",
    "Reconstruction": "zcam.rig.storage.volumes",
    "open_volume": "zcam.rig.storage.volumes",
    "analyze": "zcam.recon.analysis",
    "open_stage": "zcam.rig.workflows.stage",
    "design_mask": "zcam.rig.workflows.design_mask",
    "load_profile": "zcam.config.profile",
    "Profile": "zcam.config.profile",
    "ZcamError": "zcam.config.errors",
    "InputError": "zcam.config.errors",
    "CalibrationError": "zcam.calib.errors",
    "FrameSink": "zcam.rig.engine",
    "RigError": "zcam.rig.errors",
    "AcquisitionStopped": "zcam.rig.errors",
}
"""Each public name and the module that defines it; imported on first use, so that
`import zcam` (and `zcam --help`) stays cheap."""

__all__ = [
    "AcquisitionStopped",
    "Calibration",
    "CalibrationError",
    "FrameSink",
    "InputError",
    "Profile",
    "Reconstruction",
    "RigError",
    "Run",
    "ZcamError",
    "acquire",
    "analyze",
    "calibrate",
    "import_stack",
    "load_profile",
    "open_run",
    "open_stage",
    "open_volume",
    "reconstruct",
    "reconstruct_many",
]

if TYPE_CHECKING:
    from zcam.calib.errors import CalibrationError
    from zcam.calib.record import Calibration
    from zcam.config.errors import InputError, ZcamError
    from zcam.config.profile import Profile, load_profile
    from zcam.recon.analysis import analyze
    from zcam.rig.engine import FrameSink
    from zcam.rig.errors import AcquisitionStopped, RigError
    from zcam.rig.storage.runs import Run, open_run
    from zcam.rig.storage.volumes import Reconstruction, open_volume
    from zcam.rig.workflows.acquire import acquire
    from zcam.rig.workflows.calibrate import calibrate
    from zcam.rig.workflows.import_stack import import_stack
    from zcam.rig.workflows.reconstruct import reconstruct
    from zcam.rig.workflows.stage import open_stage
    from zcam.rig.workflows.sweep import reconstruct_many


def __getattr__(name: str) -> Any:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'zcam' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *__all__})
