"""Turn a z-stack taken elsewhere into a regular run folder (`zcam import`).

What the command does, for its user: where each value comes from (first found wins: the
options, then the source, then an explicitly given profile, never the default profile's pitch
or mask), how the stored frames are oriented, their stage read-backs, and that nothing is left
half-written, is written once, in `zcam import --help` (the docstring of `zcam.rig.cli.import_stack`).
This module implements it: `import_stack` is the Python API, `import_request` the work.

A source that lacks gaps, a pixel pitch or a mask with nothing given in their place is refused
with one line that names everything it lacks at once (`check_complete`); for an `.npz` the line
speaks of its keys (`gaps_mm`, `pixel_pitch_mm`, `mask_cells` with `mask_pitch_mm`) and lists
the keys it has. The run is built in a temporary sibling folder and renamed into place only when
complete, after every source file has been hashed again and found unchanged.
"""

from __future__ import annotations

import dataclasses
import math
import os
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import tifffile

from zcam.config.arguments import Arguments, PathArgument
from zcam.config.base import Bool, Finite, Text
from zcam.config.errors import InputError
from zcam.config.names import option, setting
from zcam.config.profile import Profile, load_profile, resolve_profile_path, validate_profile
from zcam.recon.masks import DEFAULT_PITCH_MM, mask_from_settings, read_mask_image
from zcam.rig.plan import CheckedPlan, expand_plan
from zcam.rig.storage import importers
from zcam.rig.storage.importers import SourceFormat, SourceStack
from zcam.rig.storage.memory_budget import check_claim
from zcam.rig.storage.output_folders import check_writable
from zcam.rig.storage.runs import Run, RunWriter, now_iso, open_run

DEFAULT_PROFILE = "sim"
MASK_FILE_NAME = "mask_cells.tif"
NAMED_MASK_KINDS = {
    "pinhole": "pinhole",
    "stereo": "stereo",
    "aperture": "aperture",
    "random": "random",
    "mura": "mura",
}


@dataclass(frozen=True)
class Orientation:
    """How to turn source frames into DESIGN.md's axes: transpose, then flip x, then flip y."""

    flip_x: bool = False
    flip_y: bool = False
    transpose: bool = False

    def frame(self, frame: np.ndarray) -> np.ndarray:
        """One frame (H, W) reoriented: a view (the writer stores it C-contiguous)."""
        if self.transpose:
            frame = frame.T
        if self.flip_x:
            frame = frame[:, ::-1]
        if self.flip_y:
            frame = frame[::-1, :]
        return frame

    def frame_shape(self, shape: tuple[int, ...]) -> tuple[int, int]:
        """The (H, W) of a reoriented frame of source (N, H, W) `shape`."""
        rows, columns = shape[1], shape[2]
        return (columns, rows) if self.transpose else (rows, columns)


class ResolvedFrames:
    """The source's frames in ascending gap and reoriented, produced one at a time as they are
    indexed: the import never holds the reordered stack (nor, for an `.npz`, the source's)."""

    ndim = 3

    def __init__(
        self,
        frames: np.ndarray | importers.StoredFrames,
        order: np.ndarray,
        orientation: Orientation,
    ) -> None:
        self._frames, self._order, self._orientation = frames, order, orientation
        self.dtype = np.dtype(frames.dtype)
        rows, columns = orientation.frame_shape(tuple(frames.shape))
        self.shape: tuple[int, int, int] = (len(order), rows, columns)
        self.size = math.prod(self.shape)

    def __len__(self) -> int:
        return self.shape[0]

    def __getitem__(self, k: int) -> np.ndarray:
        return self._orientation.frame(self._frames[int(self._order[k])])

    def max(self) -> Any:
        return self._frames.max()


@dataclass(frozen=True)
class ImportRequest:
    """Everything `zcam import` was asked to do; `profile_dir` is set when a profile was given."""

    source: Path
    out: Path
    profile: Profile
    profile_dir: Path | None = None
    gaps_file: Path | None = None
    pixel_pitch_mm: float | None = None
    orientation: Orientation = Orientation()
    mask_name: str | None = None
    mask_cells_file: Path | None = None
    mask_pitch_mm: float | None = None
    useq_file: Path | None = None


@dataclass(frozen=True)
class ResolvedStack:
    """Frames in ascending gap with one gap, stage reading and exposure each."""

    frames: ResolvedFrames
    gaps_mm: np.ndarray
    stage_mm: np.ndarray
    exposure_s: np.ndarray
    source_index: np.ndarray
    gaps_from: str


def _finite_positive(value: float | None, option: str) -> None:
    if value is not None and not (math.isfinite(value) and value > 0):
        raise InputError(f"{option}: expected a finite value > 0 mm, got {value}")


def validate_request(request: ImportRequest) -> None:
    """Refuse options that cannot work, before anything is read."""
    out = request.out
    if out.exists():
        raise InputError(f"{option('out')} {out}: already exists; choose a new folder")
    if not out.absolute().parent.is_dir():
        raise InputError(
            f"{option('out')} {out}: the folder {out.absolute().parent} does not exist"
        )
    check_writable(out.absolute().parent, f"{option('out')} {out}")
    _finite_positive(request.pixel_pitch_mm, option("pixel_pitch_mm"))
    _finite_positive(request.mask_pitch_mm, option("mask_pitch_mm"))
    if request.mask_cells_file is not None and request.mask_pitch_mm is None:
        raise InputError(
            f"{option('mask_cells_file')}: expected {setting('mask_pitch_mm', 'P')} (the cell "
            "pitch in mm) with it"
        )
    if request.mask_pitch_mm is not None and not (request.mask_name or request.mask_cells_file):
        raise InputError(
            f"{option('mask_pitch_mm')}: expected {setting('mask', 'NAME')} or "
            f"{setting('mask_cells_file', 'FILE')} with it"
        )
    if request.useq_file is not None and request.gaps_file is not None:
        raise InputError(
            f"{option('useq_file')}: give either {option('useq_file')} or "
            f"{option('gaps_mm_file')}, not both"
        )
    for name, path in (
        ("gaps_mm_file", request.gaps_file),
        ("mask_cells_file", request.mask_cells_file),
        ("useq_file", request.useq_file),
    ):
        if path is not None and not path.is_file():
            raise InputError(f"{option(name)} {path}: no such file")


def check_gaps(gaps_mm: np.ndarray, n_frames: int, origin: str) -> None:
    """One finite, positive gap per frame, strictly monotonic."""
    if gaps_mm.ndim != 1 or gaps_mm.size != n_frames:
        raise InputError(
            f"{origin}: expected one gap per frame, got {n_frames} frames and {gaps_mm.size} gaps"
        )
    bad = ~np.isfinite(gaps_mm) | (gaps_mm <= 0)
    if bad.any():
        k = int(np.argmax(bad))
        raise InputError(f"{origin}: expected finite gaps > 0 mm, got {gaps_mm[k]} at frame {k}")
    steps = np.diff(gaps_mm)
    if steps.size and not (np.all(steps > 0) or np.all(steps < 0)):
        k = int(np.argmax(np.sign(steps) != np.sign(steps[0]))) + 1
        raise InputError(
            f"{origin}: expected strictly monotonic gaps, got {gaps_mm[k - 1]} then {gaps_mm[k]} "
            f"mm at frames {k - 1} and {k}"
        )


def _gaps_and_stage(
    stack: SourceStack, request: ImportRequest
) -> tuple[np.ndarray, np.ndarray, str]:
    geometry = request.profile.geometry
    if request.gaps_file is not None and stack.format is not SourceFormat.FOLDER:
        gaps, origin = (
            importers.read_gaps_csv(request.gaps_file),
            f"{option('gaps_mm_file')} {request.gaps_file}",
        )
    elif stack.gaps_mm is not None:
        key = "npz key 'gaps_mm'" if stack.format is SourceFormat.NPZ else "gaps"
        gaps, origin = stack.gaps_mm, f"{request.source}: {key}"
        if stack.stage_mm is not None:
            check_gaps(gaps, len(stack.frames), origin)
            return gaps, stack.stage_mm, origin
    elif stack.stage_mm is not None:
        gaps = np.asarray([geometry.gap_mm(float(s)) for s in stack.stage_mm])
        where = f"{option('useq_file')} {request.useq_file}" if request.useq_file else "PositionZ"
        check_gaps(gaps, len(stack.frames), f"{request.source}: {where} through the geometry")
        return gaps, stack.stage_mm, f"{where} through the profile geometry"
    else:
        raise InputError(
            f"{request.source}: no gaps in the source (no PositionZ on every plane); "
            f"give {setting('gaps_mm_file', 'FILE')}"
        )
    check_gaps(gaps, len(stack.frames), origin)
    return gaps, np.asarray([geometry.stage_mm(float(g)) for g in gaps]), origin


def check_complete(stack: SourceStack, request: ImportRequest) -> None:
    """Refuse, in one line naming all of them, the values neither the source nor the options
    give: gaps, pixel pitch, mask (see the module docstring)."""
    npz = stack.format is SourceFormat.NPZ
    explicit_profile = request.profile_dir is not None
    missing = []
    if request.gaps_file is None and stack.gaps_mm is None and stack.stage_mm is None:
        missing.append(
            f"gaps (no npz key 'gaps_mm'): add it or give {setting('gaps_mm_file', 'FILE')}"
            if npz
            else f"gaps (no PositionZ on every plane): give {setting('gaps_mm_file', 'FILE')}, "
            f"or {setting('useq_file', 'FILE')} (the MDASequence that took it)"
        )
    if request.pixel_pitch_mm is None and stack.pixel_pitch_mm is None and not explicit_profile:
        where = "no npz key 'pixel_pitch_mm'" if npz else "none in the source"
        missing.append(
            f"a pixel pitch ({where}): give {setting('pixel_pitch_mm', 'P')} or a "
            f"{option('profile')}"
        )
    explicit_mask = request.mask_name is not None or request.mask_cells_file is not None
    if not explicit_mask and stack.mask_cells is not None and stack.mask_pitch_mm is None:
        missing.append(
            "the mask's cell pitch (npz key 'mask_cells' without 'mask_pitch_mm'): add it"
            if npz
            else "the mask's cell pitch (mask cells without a pitch)"
        )
    elif not (explicit_mask or stack.mask_cells is not None or explicit_profile):
        where = "no npz key 'mask_cells'" if npz else "none in the source"
        missing.append(
            f"a mask ({where}): give {setting('mask', 'NAME')}, "
            f"{setting('mask_cells_file', 'FILE')} {setting('mask_pitch_mm', 'P')}, "
            f"or a {option('profile')}"
        )
    if missing:
        keys = f" (npz keys: {', '.join(stack.metadata.get('keys', []))})" if npz else ""
        raise InputError(f"{request.source}: lacks {'; '.join(missing)}{keys}")


def resolve_stack(stack: SourceStack, request: ImportRequest) -> ResolvedStack:
    """Reoriented frames in ascending gap, with their gaps, stage readings and exposures."""
    gaps, stage, origin = _gaps_and_stage(stack, request)
    exposure = (
        stack.exposure_s
        if stack.exposure_s is not None
        else np.full(gaps.size, request.profile.plan.exposure_s)
    )
    order = np.arange(gaps.size)
    if gaps.size > 1 and gaps[1] < gaps[0]:
        order = order[::-1]
    return ResolvedStack(
        ResolvedFrames(stack.frames, order, request.orientation),
        gaps[order],
        stage[order],
        exposure[order],
        order,
        origin,
    )


def resolve_pixel_pitch(stack: SourceStack, request: ImportRequest) -> tuple[float, str]:
    """The pixel pitch (mm) and where it came from."""
    if request.pixel_pitch_mm is not None:
        return request.pixel_pitch_mm, option("pixel_pitch_mm")
    if stack.pixel_pitch_mm is not None:
        return stack.pixel_pitch_mm, f"{request.source}"
    if request.profile_dir is not None:
        return request.profile.frame_pixel_pitch_mm, option("profile")
    raise InputError(
        f"{request.source}: no pixel pitch in the source; give "
        f"{setting('pixel_pitch_mm', 'P')} or a {option('profile')}"
    )


def mask_settings_from_name(name: str, pitch_mm: float | None) -> dict[str, Any]:
    """Profile mask settings for a bundled mask name (`recon.masks.mask_from_name`'s names)."""
    base, _, variant = name.partition(":")
    if base.startswith("mseq-2-") and base.removeprefix("mseq-2-").isdigit():
        if variant not in ("", "signed"):
            raise InputError(f"{option('mask')} {name}: the only variant is ':signed'")
        return {
            "kind": "mseq",
            "order": int(base.removeprefix("mseq-2-")),
            "signed": variant == "signed",
            "pitch_mm": pitch_mm or DEFAULT_PITCH_MM["mseq"],
        }
    if base not in NAMED_MASK_KINDS or variant:
        raise InputError(
            f"{option('mask')} {name}: expected one of {', '.join(NAMED_MASK_KINDS)}, mseq-2-N, "
            "mseq-2-N:signed"
        )
    kind = NAMED_MASK_KINDS[base]
    return {"kind": kind, "pitch_mm": pitch_mm or DEFAULT_PITCH_MM[kind]}


def read_mask_cells(path: Path) -> np.ndarray:
    """Transmission cells from .npy, .png or .tif(f): values divided by their maximum."""
    where = f"{option('mask_cells_file')} {path}"
    if path.suffix.lower() != ".npy":
        if path.suffix.lower() not in importers.FRAME_SUFFIXES:
            raise InputError(f"{where}: expected a .npy, .png, .tif or .tiff file")
        check_claim(importers.frame_file_claim(path), where, "the mask image")
        return read_mask_image(path)
    try:
        with open(path, "rb") as handle:
            claim = importers.npy_claim(handle, where)
    except OSError as exc:
        raise InputError(f"{where}: cannot read ({exc.strerror})") from None
    check_claim(claim, where, "the mask cells")
    try:
        cells = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as exc:
        raise InputError(
            f"{option('mask_cells_file')} {path}: cannot read as .npy ({exc})"
        ) from None
    return normalized_cells(cells, f"{option('mask_cells_file')} {path}")


def normalized_cells(cells: np.ndarray, where: str) -> np.ndarray:
    """Cells (2D, finite, ≥ 0, some open) divided by their maximum."""
    cells = np.asarray(cells)
    if cells.ndim != 2 or cells.dtype.kind not in "uif" or cells.size == 0:
        raise InputError(f"{where}: expected a 2D numeric array, got {cells.dtype} {cells.shape}")
    cells = cells.astype(np.float64)
    if not np.all(np.isfinite(cells)) or cells.min() < 0 or not cells.max() > 0:
        raise InputError(f"{where}: expected finite transmissions ≥ 0, some > 0")
    return cells / cells.max()


def resolve_mask(
    stack: SourceStack, request: ImportRequest
) -> tuple[dict[str, Any], np.ndarray | None, str]:
    """Mask settings for the run's profile, cells to copy into the run (or None), the origin."""
    if request.mask_name is not None:
        return (
            mask_settings_from_name(request.mask_name, request.mask_pitch_mm),
            None,
            option("mask"),
        )
    if request.mask_cells_file is not None:
        cells = read_mask_cells(request.mask_cells_file)
        return (
            _file_mask(request.mask_pitch_mm),
            cells,
            f"{option('mask_cells_file')} {request.mask_cells_file}",
        )
    if stack.mask_cells is not None:
        if stack.mask_pitch_mm is None:
            raise InputError(f"{request.source}: has mask_cells but no mask_pitch_mm")
        cells = normalized_cells(stack.mask_cells, f"{request.source}: mask_cells")
        return _file_mask(stack.mask_pitch_mm), cells, f"{request.source}: mask_cells"
    if request.profile_dir is None:
        raise InputError(
            f"{request.source}: no mask; give {setting('mask', 'NAME')}, "
            f"{setting('mask_cells_file', 'FILE')} or a {option('profile')}"
        )
    mask = request.profile.mask
    if mask.kind == "file":
        cells = mask_from_settings(mask, base_dir=request.profile_dir).cells
        return _file_mask(mask.pitch_mm), cells, "profile (file copied)"
    return mask.model_dump(mode="json"), None, "profile"


def _file_mask(pitch_mm: float | None) -> dict[str, Any]:
    return {"kind": "file", "pitch_mm": pitch_mm, "path": MASK_FILE_NAME}


def bit_depth(frames: ResolvedFrames, profile_bits: int) -> int:
    """Bit depth of integer frames: 8 for 8-bit, else the profile's if the data fit it, else 16."""
    if frames.dtype.itemsize == 1:
        return 8
    if np.issubdtype(frames.dtype, np.integer) and frames.size and frames.max() >= 2**profile_bits:
        return 16
    return profile_bits


def imported_profile(
    request: ImportRequest, resolved: ResolvedStack, pitch_mm: float, mask: dict[str, Any]
) -> Profile:
    """The run's profile: the given one with this stack's sensor, mask and explicit gaps."""
    data = request.profile.model_dump(mode="json")
    frames = resolved.frames
    data["description"] = f"imported from {request.source.name}"
    data["sim"] = None
    data["mask"] = mask
    data["sensor"].update(
        pixel_pitch_mm=pitch_mm / request.profile.camera.frame_binning(),
        shape=list(frames.shape[1:]),
        bit_depth=bit_depth(frames, request.profile.sensor.bit_depth),
    )
    data["plan"].update(
        spacing="explicit",
        gaps_mm=[float(g) for g in resolved.gaps_mm],
        n_positions=len(resolved.gaps_mm),
        n_dark=0,
        n_average=1,
    )
    return validate_profile(data, source=f"{request.source}: imported profile")


def write_run(
    path: Path,
    profile: Profile,
    resolved: ResolvedStack,
    cells: np.ndarray | None,
    imported: dict[str, Any],
) -> None:
    """Write a complete run folder at `path` (which must not exist)."""
    events = expand_plan(profile.plan, profile.geometry)
    plan = CheckedPlan(events, profile.stage.soft_limits_mm)
    frames = resolved.frames
    dtype = importers.frame_dtype(frames.dtype, str(imported["source"]))
    _, rows, columns = frames.shape
    writer = RunWriter.create(path, profile, plan, (rows, columns), dtype)
    try:
        if cells is not None:
            tifffile.imwrite(path / MASK_FILE_NAME, cells.astype(np.float32))
        writer.begin_session("import", {"source_format": imported["format"]})
        for event in plan.frames:
            k = event.index
            info = {
                "commanded_mm": event.target_mm,
                "approach_mm": event.approach_mm,
                "readback_mm": float(resolved.stage_mm[k]),
                "exposure_s": float(resolved.exposure_s[k]),
                "n_average": 1,
                "source_index": int(resolved.source_index[k]),
                "attempts": 1,
                "failed_attempts": [],
            }
            writer.write_frame(event, frames[k], info)
        writer.save_record(imported=imported)
        writer.end_session("completed", f"imported {len(events)} frames from {imported['source']}")
    finally:
        writer.close()


def with_useq_positions(stack: SourceStack, request: ImportRequest) -> SourceStack:
    """The stack with the z positions (and exposures) of `--useq`'s MDASequence, which take
    the place of the source's own gaps and positions."""
    if request.useq_file is None:
        return stack
    stage_mm, exposure_s = importers.read_useq_positions(request.useq_file, len(stack.frames))
    return dataclasses.replace(
        stack,
        gaps_mm=None,
        stage_mm=stage_mm,
        exposure_s=exposure_s if exposure_s is not None else stack.exposure_s,
    )


def import_request(request: ImportRequest) -> None:
    """Import as `request` says (see the module docstring)."""
    validate_request(request)
    fmt = importers.detect_format(request.source)
    mapping = request.gaps_file if fmt is SourceFormat.FOLDER else None
    paths = importers.source_files(request.source, fmt, mapping)
    if request.gaps_file is not None and fmt is not SourceFormat.FOLDER:
        paths.append(request.gaps_file)
    if request.useq_file is not None:
        paths.append(request.useq_file)
    before = importers.fingerprint(paths)
    stack = with_useq_positions(importers.read_source(request.source, fmt, mapping), request)
    check_complete(stack, request)
    resolved = resolve_stack(stack, request)
    pitch_mm, pitch_from = resolve_pixel_pitch(stack, request)
    mask, cells, mask_from = resolve_mask(stack, request)
    profile = imported_profile(request, resolved, pitch_mm, mask)
    imported = {
        "source": str(request.source.absolute()),
        "format": fmt.value,
        "sha256": importers.combined_sha256(before[: len(stack.files)]),
        "files": [digest.to_json() for digest in before],
        "imported": now_iso(),
        "gaps_from": resolved.gaps_from,
        "pixel_pitch_from": pitch_from,
        "mask_from": mask_from,
        "orientation": vars(request.orientation),
        "reversed": bool(resolved.source_index[0] != 0),
        "source_metadata": stack.metadata,
    }
    out = request.out
    staging = Path(tempfile.mkdtemp(prefix=f".{out.name}.import-", dir=out.absolute().parent))
    try:
        write_run(staging / out.name, profile, resolved, cells, imported)
        changes = importers.changed_files(before, importers.fingerprint(paths))
        if changes:
            raise InputError(f"{changes[0]} while it was being imported; import it again")
        if out.exists():
            raise InputError(
                f"{option('out')} {out}: appeared while importing; choose a new folder"
            )
        os.rename(staging / out.name, out)
    finally:
        shutil.rmtree(staging, ignore_errors=True)


def import_summary(run: Run) -> dict[str, Any]:
    """What an imported run holds and where it came from (what `zcam import` prints)."""
    imported = run.record["imported"]
    frames = run.frames
    return {
        "out": str(run.path),
        "source": imported["source"],
        "format": imported["format"],
        "sha256": imported["sha256"],
        "frames": int(frames.shape[0]),
        "frame_shape": list(frames.shape[1:]),
        "dtype": np.dtype(frames.dtype).str,
        "gap_range_mm": [float(run.gaps_mm[0]), float(run.gaps_mm[-1])],
        "pixel_pitch_mm": run.profile.frame_pixel_pitch_mm,
        "mask": run.profile.mask.model_dump(mode="json"),
    }


class ImportArguments(Arguments):
    """The arguments of `import_stack` by type; their values are checked by `validate_request`."""

    source: PathArgument
    out: PathArgument
    profile: PathArgument | None = None
    gaps_mm_file: PathArgument | None = None
    pixel_pitch_mm: Finite | None = None
    flip_x: Bool = False
    flip_y: Bool = False
    transpose: Bool = False
    mask: Text | None = None
    mask_cells_file: PathArgument | None = None
    mask_pitch_mm: Finite | None = None
    useq_file: PathArgument | None = None


def import_stack(
    source: str | Path,
    out: str | Path,
    *,
    profile: str | Path | None = None,
    gaps_mm_file: str | Path | None = None,
    pixel_pitch_mm: float | None = None,
    flip_x: bool = False,
    flip_y: bool = False,
    transpose: bool = False,
    mask: str | None = None,
    mask_cells_file: str | Path | None = None,
    mask_pitch_mm: float | None = None,
    useq_file: str | Path | None = None,
) -> Run:
    """Import a z-stack taken with other software into the new run folder `out`.

    Parameters
    ----------
    source
        An OME-TIFF, a multi-page TIFF, an ``.npz`` (``frames``, ``gaps_mm``, …) or a folder
        of frames.
    out
        The run folder to create; it must not exist. Nothing is left there on failure.
    profile
        A bundled profile's name or a profile file for everything the source does not say
        (default: the bundled ``sim``, whose pixel pitch is never taken).
    gaps_mm_file
        A CSV of gaps in mm, one per frame (for a folder: rows of file name, gap).
    pixel_pitch_mm
        The sensor's pixel pitch, when the source does not give it.
    flip_x, flip_y, transpose
        Reorient the frames so that rows grow with +y and columns with +x: transpose first,
        then reverse the columns, then the rows.
    mask
        A bundled mask's name (``mseq-2-8``, ``pinhole``, …). With neither it nor
        `mask_cells_file`, the mask comes from the source or from an explicit `profile`.
    mask_cells_file
        The mask's cells (.npy, .png, .tif); needs `mask_pitch_mm`.
    mask_pitch_mm
        The cell pitch of `mask` or `mask_cells_file`.
    useq_file
        The useq-schema MDASequence (JSON) that took the stack, for its z positions: a
        pymmcore-plus MDA's OME-TIFF records none.

    Returns
    -------
    Run
        The new run, complete, with its frames in ascending gap.
    """
    given = ImportArguments.checked(
        source=source,
        out=out,
        profile=profile,
        gaps_mm_file=gaps_mm_file,
        pixel_pitch_mm=pixel_pitch_mm,
        flip_x=flip_x,
        flip_y=flip_y,
        transpose=transpose,
        mask=mask,
        mask_cells_file=mask_cells_file,
        mask_pitch_mm=mask_pitch_mm,
        useq_file=useq_file,
    )
    name = given.profile if given.profile is not None else DEFAULT_PROFILE
    request = ImportRequest(
        source=given.source,
        out=given.out,
        profile=load_profile(name),
        profile_dir=resolve_profile_path(name).parent if given.profile is not None else None,
        gaps_file=given.gaps_mm_file,
        pixel_pitch_mm=given.pixel_pitch_mm,
        orientation=Orientation(given.flip_x, given.flip_y, given.transpose),
        mask_name=given.mask,
        mask_cells_file=given.mask_cells_file,
        mask_pitch_mm=given.mask_pitch_mm,
        useq_file=given.useq_file,
    )
    import_request(request)
    return open_run(given.out)
