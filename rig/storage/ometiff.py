"""OME-TIFF export of a run or a volume, for Fiji and other OME readers.

Run: each plane's `PositionZ` is its stage read-back in mm (what Micro-Manager stores there, and
what `zcam import` maps through a profile's geometry); the image's Description holds JSON
`{"zcam": {"gaps_mm": [...], "stage_mm": [...], ...}}`, so the gap of every plane travels with
the file and a re-import needs no profile to recover it.

Volume: the Cartesian density t (z, y, x) of a volume folder as float32, with `PhysicalSizeX/Y/Z`
in mm from its axes, each plane's `PositionZ` its depth in mm, and the axes' offsets and pitches
in the Description (`{"zcam": {"axes": [...]}}`).

Both set the TIFF resolution tags (pixels per centimetre, `ResolutionUnit` = centimetre) beside
the OME sizes, so readers that ignore OME still see the pixel size, and both warn when the file
name does not end `.ome.tif` or `.ome.tiff` (Fiji's Bio-Formats then does not read the OME
metadata). The file is written beside its final name and renamed into place, so a failed export
leaves nothing.

Every frame of a run is checked against its journal checksum as it is read; a run with damaged or
missing frames is refused (`DamagedRun`, naming them) unless `allow_damaged`, which exports the
frames that verify and lists the ones left out in the Description (`skipped_frames`).
"""

from __future__ import annotations

import json
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import tifffile

from zcam.config.errors import InputError
from zcam.rig.storage.output_folders import check_writable
from zcam.rig.storage.runs import open_run
from zcam.rig.storage.volumes import cartesian_axes_records, open_volume

EXPORT_TAG = "zcam"
OME_SUFFIXES = (".ome.tif", ".ome.tiff")
MM_PER_CM = 10.0


def _check_target(path: Path) -> None:
    if path.exists():
        raise InputError(f"{path}: already exists; choose another file name")
    if not path.parent.is_dir():
        raise InputError(f"{path}: folder {path.parent} does not exist")
    check_writable(path.parent, str(path))
    if not path.name.lower().endswith(OME_SUFFIXES):
        warnings.warn(
            f"{path}: the name does not end .ome.tif or .ome.tiff, so Fiji and other OME "
            "readers may ignore its OME metadata (pixel size, positions)",
            stacklevel=3,
        )


def _write(
    path: Path, stack: np.ndarray, metadata: dict[str, Any], pitch_yx_mm: tuple[float, float]
) -> None:
    """Write `stack` as OME-TIFF with the resolution tags of the (y, x) pixel size in mm,
    whole or not at all."""
    y_per_cm, x_per_cm = (MM_PER_CM / pitch for pitch in pitch_yx_mm)
    tmp = path.with_name(f".{path.name}.tmp")
    try:
        tifffile.imwrite(
            tmp,
            stack,
            ome=True,
            metadata=metadata,
            photometric="minisblack",
            resolution=(x_per_cm, y_per_cm),
            resolutionunit=tifffile.RESUNIT.CENTIMETER,
        )
        tmp.replace(path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def export_ome_tiff(run_dir: str | Path, path: str | Path, *, allow_damaged: bool = False) -> int:
    """Write the run's completed frames to an OME-TIFF at `path`; return the number of planes.

    `path` must not exist and its folder must (InputError otherwise). Damaged or missing frames
    refuse the export (`DamagedRun`) unless `allow_damaged` leaves them out.
    """
    path = Path(path)
    _check_target(path)
    run = open_run(run_dir).verified(allow_damaged)
    if not len(run.indices):
        raise InputError(f"{run_dir}: no completed frames to export")
    pitch_mm = run.profile.frame_pixel_pitch_mm
    gaps_mm = run.gaps_mm.tolist()
    stage_mm = run.readback_mm.tolist()
    stack = run.completed()
    assert stack is not None  # the run has completed frames (checked above)
    description = {
        EXPORT_TAG: {
            "schema_version": 1,
            "run": str(run_dir),
            "gaps_mm": gaps_mm,
            "stage_mm": stage_mm,
            "pixel_pitch_mm": pitch_mm,
            "skipped_frames": run.skipped_json(),
        }
    }
    metadata = {
        "axes": "ZYX",
        "Name": Path(run_dir).name,
        "Description": json.dumps(description),
        "PhysicalSizeX": pitch_mm,
        "PhysicalSizeXUnit": "mm",
        "PhysicalSizeY": pitch_mm,
        "PhysicalSizeYUnit": "mm",
        "Plane": {"PositionZ": stage_mm, "PositionZUnit": ["mm"] * len(stage_mm)},
    }
    _write(path, stack, metadata, (pitch_mm, pitch_mm))
    return len(gaps_mm)


def export_volume_ome_tiff(volume_dir: str | Path, path: str | Path) -> int:
    """Write a volume folder's Cartesian volume (mm axes) to an OME-TIFF; return its planes.

    `path` must not exist and its folder must (InputError otherwise).
    """
    path = Path(path)
    _check_target(path)
    volume = open_volume(volume_dir)
    axes = cartesian_axes_records(volume.axes_mm)
    z, y, x = axes
    if not (y["pitch"] > 0 and x["pitch"] > 0):
        raise InputError(f"{volume_dir}: the volume's y and x axes have no pitch to export")
    depths_mm = [float(v) for v in volume.axes_mm[0]]
    metadata: dict[str, Any] = {
        "axes": "ZYX",
        "Name": Path(volume_dir).name,
        "Description": json.dumps({EXPORT_TAG: {"schema_version": 1, "axes": axes}}),
        "PhysicalSizeX": x["pitch"],
        "PhysicalSizeXUnit": "mm",
        "PhysicalSizeY": y["pitch"],
        "PhysicalSizeYUnit": "mm",
        "Plane": {"PositionZ": depths_mm, "PositionZUnit": ["mm"] * len(depths_mm)},
    }
    if z["pitch"] > 0:
        metadata.update(PhysicalSizeZ=z["pitch"], PhysicalSizeZUnit="mm")
    stack = np.ascontiguousarray(volume.volume, dtype=np.float32)
    _write(path, stack, metadata, (y["pitch"], x["pitch"]))
    return len(depths_mm)
