"""`zcam demo`: the whole job on the bundled simulated rig, start to finish.

    zcam demo [--out DIR] [--quick] [--mask FILE [--mask-pitch-mm P]]

In order, each step through the same Python API as its own command:

1. acquire a point-source calibration stack (`acquire`, as `zcam acquire`, of the bundled
   `sim-point` profile: the `sim` rig with one bright point on the axis at `SOURCE_DEPTH_MM`);
2. calibrate it (`calibrate` and `write_report`, as `zcam calibrate --report`);
3. acquire the scene stack (the sim profile: the paper's five balls);
4. resample it with the calibrated gaps and drift, reconstruct, and write the volume and its
   projection images (`reconstruct`, as `zcam reconstruct`) on the scene the demo knows it
   needs (`truth_scene`);
5. compare the volume with the simulator's truth: where each ball shows, in voxels.

The demo knows its scene, so it reconstructs on a scene that holds every ball with
`TRUTH_PAD_VOXELS` to spare (`--scene-margin N` with N from `truth_scene`: 8 a side on the
bundled rig) instead of the command's default `auto`, the field the measurement constrains well
(45 and 15 a side here, about 1.35× the time per iteration, for a scene that has nothing out
there). Its summary says which scene it used, and what `auto` would have been (its larger
margin of the two axes).

`mask` (`--mask FILE`, `mask_file_settings`) puts another mask on the rig, in both stacks and
the reconstruction: the `[mask]` table of a profile or profile snippet (.toml: what
`zcam design-mask` writes as mask.toml) or a mask image (PNG or TIFF, one pixel per cell) at
`--mask-pitch-mm` (default: the rig's mask pitch). The profiles used are written to
DIR/profiles, so every step can be rerun by hand. `--quick` uses 16 positions and 20
iterations (for CI); the full demo the profile's 64 positions and its iterations. Each step's progress and timing goes to the `zcam.rig.workflows.demo` logger.
"""

from __future__ import annotations

import json
import logging
import math
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from zcam.config import toml_text
from zcam.config.errors import InputError
from zcam.config.optics import FileMask, MaskSettings
from zcam.config.profile import Profile, load_profile
from zcam.config.recon import ReconOptions
from zcam.config.sim import SpheresScene
from zcam.recon.evaluate import locate_points
from zcam.recon.masks import mask_from_settings
from zcam.recon.reconstruct import scene_margins
from zcam.rig.storage.volumes import open_volume
from zcam.rig.workflows.acquire import acquire
from zcam.rig.workflows.calibrate import calibrate, write_report
from zcam.rig.workflows.reconstruct import prepare, reconstruct

log = logging.getLogger(__name__)

SOURCE_DEPTH_MM = 100.0
"""Depth of the `sim-point` profile's point source on the axis."""
QUICK_POSITIONS = 16
QUICK_ITERATIONS = 20
CALIBRATION_PROFILE = "sim-point"
SCENE_PROFILE = "sim"
STEPS = 5
TRUTH_PAD_VOXELS = 8
"""Voxels the demo's scene keeps beyond the outermost ball's edge, on each side."""


def _quick(profile: Profile) -> Profile:
    return profile.model_copy(
        update={
            "plan": profile.plan.model_copy(update={"n_positions": QUICK_POSITIONS}),
            "recon": profile.recon.model_copy(update={"iterations": QUICK_ITERATIONS}),
        }
    )


def demo_profiles(quick: bool, mask: MaskSettings | None = None) -> tuple[Profile, Profile]:
    """(calibration profile, scene profile): the bundled `sim-point` and `sim` rigs, with
    `mask` in place of their mask when given."""
    calibration, scene = load_profile(CALIBRATION_PROFILE), load_profile(SCENE_PROFILE)
    if mask is not None:
        calibration = calibration.model_copy(update={"mask": mask})
        scene = scene.model_copy(update={"mask": mask})
    if quick:
        calibration, scene = _quick(calibration), _quick(scene)
    return calibration, scene


def mask_file_settings(path: str | Path, pitch_mm: float | None = None) -> MaskSettings:
    """The mask of a profile or snippet (.toml), or a mask image at `pitch_mm` (default: the
    bundled rig's pitch); the mask is read once here, so a bad file is refused before any work."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"--mask {path}: no such file")
    if path.suffix.lower() == ".toml":
        if pitch_mm is not None:
            raise InputError("--mask-pitch-mm: the .toml's [mask] table sets the pitch")
        settings = load_profile(path).mask
    else:
        pitch = load_profile(SCENE_PROFILE).mask.pitch_mm if pitch_mm is None else pitch_mm
        if not (math.isfinite(pitch) and pitch > 0):
            raise InputError(f"--mask-pitch-mm: expected a finite pitch > 0 mm, got {pitch}")
        settings = FileMask(pitch_mm=pitch, path=path.resolve())
    mask_from_settings(settings)
    return settings


def _write_profile(profile: Profile, path: Path) -> Path:
    path.write_text(toml_text.dumps(profile.model_dump(mode="json")), encoding="utf-8")
    load_profile(path)  # what we wrote must read back as the same rig
    return path


def default_out() -> Path:
    """./zcam-demo, or the first of ./zcam-demo-2, -3, … that does not exist."""
    base = Path("zcam-demo")
    candidate, n = base, 1
    while candidate.exists():
        n += 1
        candidate = Path(f"{base}-{n}")
    return candidate


def _step(number: int, title: str, work: Callable[[], object], timings: dict[str, float]) -> None:
    log.info("[%d/%d] %s …", number, STEPS, title)
    start = time.perf_counter()
    work()
    timings[title] = time.perf_counter() - start
    log.info("[%d/%d] %s: %.1f s", number, STEPS, title, timings[title])


def _spheres(profile: Profile) -> SpheresScene:
    scene = profile.sim.scene if profile.sim is not None else None
    if not isinstance(scene, SpheresScene):
        raise InputError(
            f"{profile.description}: expected a [sim.scene] of spheres to compare with"
        )
    return scene


def scene_centres_mm(profile: Profile) -> np.ndarray:
    """The (x, y, z) mm centres of the profile's simulated balls, shape (K, 3)."""
    return np.asarray(_spheres(profile).centres_mm, dtype=np.float64)


def truth_scene(
    run: Path, calibration: Path, profile: Profile, pad_voxels: int = TRUTH_PAD_VOXELS
) -> dict[str, Any]:
    """The scene margin (voxels a side) that holds every ball of `profile` with `pad_voxels`
    to spare, and what `auto` would take, from the planned grids of `run` (nothing is read).

    A ball of radius r at (x, y, z) spans x̃ ∈ x/z ± r/(z − r) (and ỹ alike); the margin is
    how far the farthest ball's edge lies past the measurement's own extent, plus the pad.
    """
    setup = prepare(run, calibration, ReconOptions.from_keywords(scene_margin=0))
    scene = setup.plan.scene
    centres = scene_centres_mm(profile)
    radius_mm = float(_spheres(profile).diameter_mm) / 2
    reach = radius_mm / (centres[:, 2] - radius_mm)
    beyond = 0
    for axis, column in ((scene.x_tilde_y, 1), (scene.x_tilde_x, 0)):
        centre = centres[:, column] / centres[:, 2]
        end = axis.start + axis.step * (axis.count - 1)
        below = (axis.start - np.min(centre - reach)) / axis.step
        above = (np.max(centre + reach) - end) / axis.step
        beyond = max(beyond, int(np.ceil(max(below, above, 0.0))))
    auto = scene_margins(setup.mask, setup.plan.measurement, setup.options.depth_range_mm, "auto")
    return {
        "margin_voxels": beyond + pad_voxels,
        "pad_voxels": pad_voxels,
        "auto_margin_voxels": max(auto),
    }


def evaluate_against_truth(volume_dir: Path, profile: Profile) -> list[dict[str, Any]]:
    """Where each ball of the scene shows in the reconstruction (voxels and µm)."""
    volume = open_volume(volume_dir)
    centres = scene_centres_mm(profile)
    reports = locate_points(volume.model_volume, volume.scene_grid, centres)
    return [
        {
            "centre_mm": centre.tolist(),
            "found": report.found,
            "offset_voxels": [float(v) for v in report.offset_voxels],
            "offset_um": [float(v) for v in report.offset_um],
            "axial_fwhm_voxels": report.axial_fwhm_voxels,
            "axial_fwhm_um": float(report.axial_fwhm_um),
        }
        for centre, report in zip(centres, reports, strict=True)
    ]


def run_demo(
    out: str | Path,
    *,
    quick: bool = False,
    progress: bool = True,
    mask: MaskSettings | None = None,
) -> dict[str, Any]:
    """Run the demo's five steps into the new folder `out` and return its summary.

    Parameters
    ----------
    out
        The demo's folder; it must not exist.
    quick
        16 positions and 20 iterations instead of the profile's.
    progress
        Show progress bars on stderr.
    mask
        The mask to put on the rig (`mask_file_settings`), instead of its mseq-2-8.
    """
    out = Path(out)
    if out.exists():
        raise InputError(f"{out}: already exists; choose another folder or remove it")
    calibration_profile, scene_profile = demo_profiles(quick, mask)
    out.mkdir(parents=True)
    profiles = out / "profiles"
    profiles.mkdir()
    calibration_toml = _write_profile(calibration_profile, profiles / "calibration.toml")
    scene_toml = _write_profile(scene_profile, profiles / "scene.toml")
    paths = {
        name: out / name
        for name in ("calibration-run", "scene-run", "volume", "calibration-report")
    }
    calibration_json = out / "calibration.json"
    timings: dict[str, float] = {}
    balls: list[dict[str, Any]] = []
    scene: dict[str, Any] = {}

    def calibrate_step() -> None:
        calibration = calibrate(paths["calibration-run"], source_depth_mm=SOURCE_DEPTH_MM)
        calibration.write(calibration_json)
        write_report(calibration, paths["calibration-report"])

    def reconstruct_step() -> None:
        scene.update(truth_scene(paths["scene-run"], calibration_json, scene_profile))
        result = reconstruct(
            paths["scene-run"],
            calibration_json,
            scene_margin=scene["margin_voxels"],
            progress=progress,
        )
        result.write(paths["volume"], truth_mm=scene_centres_mm(scene_profile))
        scene["shape"] = list(result.summary["scene_shape"])

    steps = (
        (
            "acquire the point-source stack",
            lambda: acquire(calibration_toml, paths["calibration-run"], progress=progress),
        ),
        ("calibrate", calibrate_step),
        (
            "acquire the scene stack",
            lambda: acquire(scene_toml, paths["scene-run"], progress=progress),
        ),
        ("resample and reconstruct", reconstruct_step),
        (
            "compare with the truth",
            lambda: balls.extend(evaluate_against_truth(paths["volume"], scene_profile)),
        ),
    )
    for number, (title, work) in enumerate(steps, start=1):
        _step(number, title, work, timings)
    summary = {
        "out": str(out),
        "quick": quick,
        "mask": mask_from_settings(scene_profile.mask).name,
        "timings_s": timings,
        "total_s": sum(timings.values()),
        "scene": scene,
        "balls": balls,
        "outputs": {k: str(v) for k, v in paths.items()} | {"calibration": str(calibration_json)},
    }
    (out / "demo.json").write_text(json.dumps(summary, indent=2) + "\n", encoding="utf-8")
    return summary
