"""Readers for z-stacks taken elsewhere: each returns a `SourceStack` for `zcam import`.

Formats (`detect_format` picks one from the path):

- `ome-tiff`: an OME-TIFF as Micro-Manager, pymmcore-plus or tifffile write it. The first image
  must be one z-stack (SizeC = SizeT = 1). The pixel pitch comes from `PhysicalSizeX` (and
  `PhysicalSizeY`, which must agree), each plane's stage reading from `PositionZ`, both in their
  stated units (absent units: µm, the OME default for lengths and Micro-Manager's stage unit).
  `PositionZ` is a stage reading, not a gap: `zcam import` maps it through the profile's
  geometry D = D0 + g·s. A file written by `zcam export` also carries every plane's gap in its
  Description (JSON under the key "zcam"), which is read as the gaps; the export of a volume
  (its Description holds the volume's axes instead) is refused: its planes are depths of a
  reconstruction, not frames.
- `tiff`: a plain multi-page TIFF, one frame per page; gaps come from a CSV.
- `npz`: a numpy archive laid out like ../shared/fixtures/fig5: `frames` (N, H, W), `gaps_mm`
  (N,), and when present `pixel_pitch_mm`, `mask_cells`, `mask_pitch_mm`.
- `folder`: a folder of per-frame TIFF or PNG files and a CSV of `file,gap_mm` rows.

CSV files: one value per field, an optional header line, blank lines ignored. A gaps CSV has
one column (gap in mm); a folder's CSV has two (file name relative to the folder, gap in mm).
A folder's CSV names files inside that folder only: an absolute path, a `..` or a link that
leads outside it is refused before any file is read.

Sizes are checked before anything is allocated (`zcam.rig.storage.memory_budget`): what a TIFF's page
headers, an npz member's .npy header and zip entry, or a PNG's IHDR claim is compared with the
memory budget, and a larger claim is refused naming the file.

Frames keep the source's dtype, except float64, which becomes float32 (the numerics' precision).
Every frame must share one shape and one dtype and be single-channel. A reader never guesses a
value the source does not hold: a missing value is `None`, for the caller to fill from a
profile or refuse. `fingerprint` gives the size and sha256 of every file a source is read from,
so the caller can check that none changed while it was being read.
"""

from __future__ import annotations

import csv
import hashlib
import io
import json
import math
import os
import stat
import struct
import warnings
import xml.etree.ElementTree as ET
import zipfile
from collections.abc import Sequence
from dataclasses import dataclass, field
from enum import Enum
from pathlib import Path
from typing import Any

import numpy as np
import tifffile

from zcam.config.errors import InputError
from zcam.config.names import option, setting
from zcam.rig.storage.memory_budget import check_claim, memory_budget_bytes

TIFF_SUFFIXES = (".tif", ".tiff")
FRAME_SUFFIXES = (*TIFF_SUFFIXES, ".png")
LENGTH_UNITS_PER_MM = {"nm": 1e6, "µm": 1e3, "um": 1e3, "micron": 1e3, "mm": 1.0}
LENGTH_MM_PER_UNIT = {"cm": 10.0, "m": 1000.0}
DEFAULT_OME_LENGTH_UNIT = "µm"


class SourceFormat(Enum):
    OME_TIFF = "ome-tiff"
    TIFF = "tiff"
    NPZ = "npz"
    FOLDER = "folder"


@dataclass(frozen=True)
class SourceStack:
    """What a source holds: frames (N, H, W), and whichever of the other values it states.

    `gaps_mm` are gaps (mm); `stage_mm` are stage readings (mm) that the profile's geometry
    turns into gaps. `exposure_s` is per frame. `files` are every file read.
    """

    format: SourceFormat
    frames: np.ndarray | StoredFrames
    files: tuple[Path, ...]
    gaps_mm: np.ndarray | None = None
    stage_mm: np.ndarray | None = None
    pixel_pitch_mm: float | None = None
    mask_cells: np.ndarray | None = None
    mask_pitch_mm: float | None = None
    exposure_s: np.ndarray | None = None
    metadata: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class FileDigest:
    """Size (bytes) and sha256 of one file."""

    path: Path
    size: int
    sha256: str

    def to_json(self) -> dict[str, Any]:
        return {"path": str(self.path), "size": self.size, "sha256": self.sha256}


def open_regular(path: Path) -> io.BufferedReader:
    """`path` opened for reading once it is known to be a plain file: a FIFO (or a device)
    named as a source file would block the open, or a read, forever. InputError otherwise."""
    fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | os.O_CLOEXEC)
    try:
        if not stat.S_ISREG(os.fstat(fd).st_mode):
            raise InputError(f"{path}: expected a plain file, got a FIFO, socket or device")
        os.set_blocking(fd, True)
        return os.fdopen(fd, "rb")
    except BaseException:
        os.close(fd)
        raise


def file_digest(path: Path) -> FileDigest:
    """Size and sha256 of a file, read in 1 MiB blocks."""
    digest = hashlib.sha256()
    size = 0
    try:
        with open_regular(path) as handle:
            while block := handle.read(1 << 20):
                digest.update(block)
                size += len(block)
    except OSError as exc:
        raise InputError(f"{path}: cannot read ({exc.strerror or exc})") from None
    return FileDigest(Path(path), size, digest.hexdigest())


def fingerprint(paths: Sequence[Path]) -> tuple[FileDigest, ...]:
    """Digests of the files, in the given order."""
    return tuple(file_digest(Path(p)) for p in paths)


def combined_sha256(digests: Sequence[FileDigest]) -> str:
    """One file's sha256, or for several the sha256 of their `name sha256` lines."""
    if len(digests) == 1:
        return digests[0].sha256
    lines = "".join(f"{d.path.name} {d.sha256}\n" for d in digests)
    return hashlib.sha256(lines.encode("utf-8")).hexdigest()


def changed_files(before: Sequence[FileDigest], after: Sequence[FileDigest]) -> list[str]:
    """One description per file whose size or checksum differs between two fingerprints."""
    changes = []
    for old, new in zip(before, after, strict=True):
        if old.size != new.size:
            changes.append(f"{old.path}: size changed from {old.size} to {new.size} bytes")
        elif old.sha256 != new.sha256:
            changes.append(f"{old.path}: checksum changed (same size, {old.size} bytes)")
    return changes


def detect_format(source: Path) -> SourceFormat:
    """The format of a source path; refuse one that is missing or of no known format."""
    if source.is_dir():
        return SourceFormat.FOLDER
    if not source.is_file():
        raise InputError(f"{source}: no such file or folder")
    suffix = source.suffix.lower()
    if suffix == ".npz":
        return SourceFormat.NPZ
    if suffix in TIFF_SUFFIXES:
        with _open_tiff(source) as tif:
            return SourceFormat.OME_TIFF if tif.is_ome else SourceFormat.TIFF
    raise InputError(
        f"{source}: unknown format {suffix or '(no suffix)'!r}: expected an OME-TIFF or "
        "multi-page TIFF (.tif, .tiff), a numpy archive (.npz) or a folder of TIFF/PNG frames"
    )


def _open_tiff(path: Path) -> tifffile.TiffFile:
    try:
        return tifffile.TiffFile(path)
    except (tifffile.TiffFileError, ValueError, OSError) as exc:
        raise InputError(f"{path}: cannot read as TIFF ({exc})") from None


def frame_dtype(dtype: np.dtype, where: str) -> np.dtype:
    """The dtype frames are stored in: the source's, float64 → float32; refuse others."""
    dtype = np.dtype(dtype)
    if dtype == np.float64:
        return np.dtype(np.float32)
    if dtype.kind in "ui" or dtype == np.float32:
        return dtype
    raise InputError(f"{where}: frames: expected integer, float32 or float64 pixels, got {dtype}")


def check_uniform(frames: Sequence[np.ndarray], names: Sequence[str], where: str) -> None:
    """Refuse frames that are not single-channel 2D, or that differ in shape or dtype."""
    if not frames:
        raise InputError(f"{where}: no frames found")
    first = frames[0]
    for frame, name in zip(frames, names, strict=True):
        if frame.ndim != 2:
            raise InputError(
                f"{where}: {name}: expected a single-channel 2D frame, got shape {frame.shape}"
            )
        if frame.shape != first.shape or frame.dtype != first.dtype:
            raise InputError(
                f"{where}: frames of mixed shape or dtype: {names[0]} is {first.shape} {first.dtype}, "
                f"{name} is {frame.shape} {frame.dtype}"
            )


def stack_frames(frames: Sequence[np.ndarray], names: Sequence[str], where: str) -> np.ndarray:
    """Uniform frames as one (N, H, W) array in their storage dtype."""
    check_uniform(frames, names, where)
    return np.stack(frames).astype(frame_dtype(frames[0].dtype, where), copy=False)


def length_mm(value: float, unit: str, where: str) -> float:
    """A length in `unit` converted to mm."""
    if unit in LENGTH_UNITS_PER_MM:
        return value / LENGTH_UNITS_PER_MM[unit]
    if unit in LENGTH_MM_PER_UNIT:
        return value * LENGTH_MM_PER_UNIT[unit]
    known = ", ".join([*LENGTH_UNITS_PER_MM, *LENGTH_MM_PER_UNIT])
    raise InputError(f"{where}: expected a length unit ({known}), got {unit!r}")


def _positive_scalar(value: Any, where: str) -> float:
    number = float(np.asarray(value, dtype=np.float64).reshape(-1)[0])
    if np.size(value) != 1 or not (math.isfinite(number) and number > 0):
        raise InputError(f"{where}: expected one finite value > 0, got {np.asarray(value)!r}")
    return number


def _csv_rows(path: Path, columns: int) -> list[tuple[int, list[str]]]:
    """(line number, fields) of every non-blank row, the header (if any) dropped."""
    try:
        with open_regular(path) as handle:
            text = handle.read().decode("utf-8-sig")
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"{path}: cannot read as a CSV text file ({exc})") from None
    rows = []
    for number, fields in enumerate(csv.reader(text.splitlines()), start=1):
        fields = [f.strip() for f in fields]
        while fields and fields[-1] == "":
            fields.pop()
        if fields:
            rows.append((number, fields))
    if rows and not _is_number(rows[0][1][-1]):
        rows = rows[1:]
    for number, fields in rows:
        if len(fields) != columns or not _is_number(fields[-1]):
            expected = "one gap (mm)" if columns == 1 else "a file name and a gap (mm)"
            raise InputError(
                f"{path}: line {number}: expected {expected} per line, got {','.join(fields)!r}"
            )
    return rows


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def read_gaps_csv(path: Path) -> np.ndarray:
    """A one-column CSV of gaps (mm), as float64."""
    rows = _csv_rows(path, columns=1)
    if not rows:
        raise InputError(f"{path}: expected one gap (mm) per line, found none")
    return np.asarray([float(fields[0]) for _, fields in rows], dtype=np.float64)


def npy_claim(handle: Any, where: str) -> int:
    """Bytes the .npy header read from `handle` says its array holds (InputError if none)."""
    try:
        version = np.lib.format.read_magic(handle)
        if version == (1, 0):
            shape, _, dtype = np.lib.format.read_array_header_1_0(handle)
        else:
            shape, _, dtype = np.lib.format.read_array_header_2_0(handle)
    except (ValueError, OSError, EOFError, SyntaxError) as exc:
        raise InputError(f"{where}: not a numpy array ({exc})") from None
    if dtype.hasobject:
        raise InputError(f"{where}: expected numeric arrays, got dtype {dtype} (Python objects)")
    return math.prod(shape) * dtype.itemsize


def check_npz_claims(path: Path, budget: int | None = None) -> None:
    """Refuse an archive whose members claim more than the memory budget, read or inflated."""
    limit = memory_budget_bytes() if budget is None else budget
    total = 0
    try:
        with zipfile.ZipFile(path) as archive:
            for info in archive.infolist():
                where = f"{path}: {info.filename}"
                check_claim(info.file_size, where, "the member, inflated,", limit)
                if not info.filename.endswith(".npy"):
                    continue
                with archive.open(info) as member:
                    claim = npy_claim(member, where)
                check_claim(claim, where, "the array", limit)
                total += claim
    except (zipfile.BadZipFile, OSError, EOFError) as exc:
        raise InputError(f"{path}: cannot read as a numpy .npz archive ({exc})") from None
    check_claim(total, str(path), "its arrays together", limit)


def tiff_claim(tif: tifffile.TiffFile, path: Path) -> int:
    """Bytes the page headers of a TIFF say its pages hold."""
    total = 0
    for page in tif.pages:
        dtype = getattr(page, "dtype", None)
        total += math.prod(page.shape) * (np.dtype(dtype).itemsize if dtype is not None else 1)
    return total


_PNG_CHANNELS = {0: 1, 2: 3, 3: 3, 4: 2, 6: 4}


def png_claim(path: Path) -> int:
    """Bytes a PNG's IHDR says its decoded image holds (InputError when it has none)."""
    try:
        with open_regular(path) as handle:
            head = handle.read(26)
    except OSError as exc:
        raise InputError(f"{path}: cannot read ({exc.strerror})") from None
    if len(head) < 26 or head[:8] != b"\x89PNG\r\n\x1a\n" or head[12:16] != b"IHDR":
        raise InputError(f"{path}: cannot read as a PNG image (no PNG header)")
    width, height, depth, colour = struct.unpack(">IIBB", head[16:26])
    return width * height * _PNG_CHANNELS.get(colour, 4) * (2 if depth == 16 else 1)


def frame_file_claim(path: Path) -> int:
    """Bytes the header of a TIFF or PNG frame file says it holds."""
    if path.suffix.lower() in TIFF_SUFFIXES:
        with _open_tiff(path) as tif:
            return tiff_claim(tif, path)
    return png_claim(path)


NPZ_KEYS = ("frames", "gaps_mm", "pixel_pitch_mm", "mask_cells", "mask_pitch_mm")
"""The keys of an .npz source that `read_npz` reads."""


class StoredFrames:
    """The frames (N, H, W) of an uncompressed .npy member of a file, read one at a time from
    the file as they are indexed (`frames[k]`, a new array): an import holds one frame of them,
    not the stack. Supports what an import asks of its frames: shape, dtype, len, max."""

    ndim = 3

    def __init__(self, path: Path, offset: int, shape: tuple[int, ...], dtype: np.dtype) -> None:
        self.path, self.offset, self.dtype = path, offset, np.dtype(dtype)
        self.shape = tuple(int(n) for n in shape)
        self.size = math.prod(self.shape)
        self._frame_bytes = math.prod(self.shape[1:]) * self.dtype.itemsize

    def __len__(self) -> int:
        return self.shape[0]

    def __getitem__(self, k: int) -> np.ndarray:
        if not 0 <= k < self.shape[0]:
            raise IndexError(k)
        frame = np.empty(self.shape[1:], self.dtype)
        view = frame.data.cast("B")
        with open_regular(self.path) as handle:
            handle.seek(self.offset + k * self._frame_bytes)
            done = 0
            while done < len(view):
                count = handle.readinto(view[done:])
                if not count:
                    raise InputError(f"{self.path}: the frames end early (at frame {k})")
                done += count
        return frame

    def max(self) -> Any:
        return max(self[k].max() for k in range(len(self)))


def _stored_member(path: Path, name: str) -> StoredFrames | None:
    """The array of an uncompressed (ZIP_STORED), C-order .npy member of an archive, as
    `StoredFrames`. None when the member is compressed, Fortran-ordered, not 3-D or absent (it
    is then read whole)."""
    with zipfile.ZipFile(path) as archive:
        try:
            info = archive.getinfo(name)
        except KeyError:
            return None
        if info.compress_type != zipfile.ZIP_STORED:
            return None
    with open(path, "rb") as handle:
        handle.seek(info.header_offset)
        local = handle.read(30)
        if len(local) < 30 or local[:4] != b"PK\x03\x04":
            return None
        name_length, extra_length = struct.unpack("<HH", local[26:30])
        handle.seek(info.header_offset + 30 + name_length + extra_length)
        version = np.lib.format.read_magic(handle)
        read_header = (
            np.lib.format.read_array_header_1_0
            if version == (1, 0)
            else np.lib.format.read_array_header_2_0
        )
        shape, fortran, dtype = read_header(handle)
        offset = handle.tell()
    if fortran or dtype.hasobject or len(shape) != 3 or not math.prod(shape):
        return None
    return StoredFrames(path, offset, shape, dtype)


def read_npz(path: Path) -> SourceStack:
    """A numpy archive with `frames` and `gaps_mm` (and optional pitches and mask cells); an
    uncompressed `frames` (np.savez's) is read frame by frame as it is written (`StoredFrames`),
    not loaded whole."""
    check_npz_claims(path)
    try:
        frames_map = _stored_member(path, "frames.npy")
        with np.load(path, allow_pickle=False) as archive:
            data = {
                key: archive[key]
                for key in archive.files
                if not (key == "frames" and frames_map is not None)
            }
        if frames_map is not None:
            data["frames"] = frames_map
    except (OSError, ValueError, zipfile.BadZipFile, EOFError, struct.error) as exc:
        raise InputError(f"{path}: cannot read as a numpy .npz archive ({exc})") from None
    if "frames" not in data:
        raise InputError(
            f"{path}: expected npz key 'frames' (an (N, H, W) array), got keys "
            f"{', '.join(sorted(data)) or 'none'}"
        )
    unknown = sorted(set(data) - set(NPZ_KEYS))
    if unknown:
        warnings.warn(
            f"{path}: npz key{'s' if len(unknown) > 1 else ''} {', '.join(unknown)} not read "
            f"(zcam reads {', '.join(NPZ_KEYS)})",
            stacklevel=2,
        )
    frames = data["frames"]
    if frames.ndim != 3:
        raise InputError(f"{path}: npz key 'frames': expected shape (N, H, W), got {frames.shape}")
    frame_dtype(frames.dtype, f"{path}: npz key 'frames'")  # stored so, frame by frame
    gaps = data.get("gaps_mm")
    mask_cells = data.get("mask_cells")
    return SourceStack(
        SourceFormat.NPZ,
        frames,
        (path,),
        gaps_mm=None if gaps is None else np.asarray(gaps, dtype=np.float64).reshape(-1),
        pixel_pitch_mm=_optional_pitch(data, "pixel_pitch_mm", path),
        mask_cells=None if mask_cells is None else np.asarray(mask_cells),
        mask_pitch_mm=_optional_pitch(data, "mask_pitch_mm", path),
        metadata={"keys": sorted(data)},
    )


def _optional_pitch(data: dict[str, np.ndarray], key: str, path: Path) -> float | None:
    return _positive_scalar(data[key], f"{path}: npz key '{key}'") if key in data else None


def read_tiff_pages(path: Path) -> SourceStack:
    """A plain multi-page TIFF: one frame per page, in page order."""
    with _open_tiff(path) as tif:
        check_claim(tiff_claim(tif, path), str(path), "its pages")
        frames = [page.asarray() for page in tif.pages]
    names = [f"page {k}" for k in range(len(frames))]
    return SourceStack(SourceFormat.TIFF, stack_frames(frames, names, str(path)), (path,))


def _ome_namespace(root: ET.Element) -> dict[str, str]:
    return {"ome": root.tag.split("}")[0].strip("{")} if root.tag.startswith("{") else {"ome": ""}


def _ome_float(element: ET.Element, name: str, path: Path, default: str = "") -> float:
    text = element.get(name, default)
    try:
        return float(text)
    except ValueError:
        raise InputError(f"{path}: OME-XML {name}: expected a number, got {text!r}") from None


def _ome_int(element: ET.Element, name: str, path: Path, default: str) -> int:
    value = _ome_float(element, name, path, default)
    if value != int(value):
        raise InputError(f"{path}: OME-XML {name}: expected an integer, got {value}")
    return int(value)


def _ome_pitch_mm(pixels: ET.Element, path: Path) -> float | None:
    pitches = []
    for axis in ("X", "Y"):
        value = pixels.get(f"PhysicalSize{axis}")
        if value is None:
            continue
        unit = pixels.get(f"PhysicalSize{axis}Unit", DEFAULT_OME_LENGTH_UNIT)
        pitch = length_mm(
            _ome_float(pixels, f"PhysicalSize{axis}", path), unit, f"{path}: PhysicalSize{axis}Unit"
        )
        pitches.append(_positive_scalar(pitch, f"{path}: PhysicalSize{axis}"))
    if len(pitches) == 2 and not math.isclose(pitches[0], pitches[1], rel_tol=1e-9):
        raise InputError(
            f"{path}: expected square pixels, got PhysicalSizeX {pitches[0]} mm and "
            f"PhysicalSizeY {pitches[1]} mm"
        )
    return pitches[0] if pitches else None


def _ome_plane_values(
    planes: list[ET.Element], size_z: int, path: Path
) -> tuple[np.ndarray | None, np.ndarray | None]:
    """Stage readings (mm) and exposures (s) by TheZ; None where any plane lacks them."""
    stage = np.full(size_z, np.nan)
    exposure = np.full(size_z, np.nan)
    for plane in planes:
        z = _ome_int(plane, "TheZ", path, "0")
        if not 0 <= z < size_z:
            raise InputError(f"{path}: Plane TheZ {z}: expected 0 ≤ TheZ < SizeZ = {size_z}")
        if plane.get("PositionZ") is not None:
            unit = plane.get("PositionZUnit", DEFAULT_OME_LENGTH_UNIT)
            stage[z] = length_mm(
                _ome_float(plane, "PositionZ", path), unit, f"{path}: PositionZUnit"
            )
        if plane.get("ExposureTime") is not None:
            unit = plane.get("ExposureTimeUnit", "s")
            scale = {"s": 1.0, "ms": 1e-3, "µs": 1e-6, "us": 1e-6}.get(unit)
            if scale is None:
                raise InputError(f"{path}: ExposureTimeUnit: expected s, ms or µs, got {unit!r}")
            exposure[z] = _ome_float(plane, "ExposureTime", path) * scale
    return (
        None if np.isnan(stage).any() else stage,
        None if np.isnan(exposure).any() else exposure,
    )


def _zcam_export(description: ET.Element | None) -> dict[str, Any]:
    """What `zcam export` stored under "zcam" in the image Description ({} for other files)."""
    text = (description.text or "") if description is not None else ""
    try:
        stored = json.loads(text).get("zcam", {}) if text.lstrip().startswith("{") else {}
    except (json.JSONDecodeError, AttributeError):
        return {}
    return stored if isinstance(stored, dict) else {}


def refuse_volume_export(description: ET.Element | None, path: Path) -> None:
    """Refuse an OME-TIFF that `zcam export` wrote from a volume folder (its Description holds
    the volume's axes and no gaps): its planes are depths of a reconstruction, not frames."""
    stored = _zcam_export(description)
    if "axes" in stored and "gaps_mm" not in stored:
        raise InputError(
            f"{path}: a volume reconstructed by zcam (exported from a volume folder), not a "
            "z-stack of frames; import the frames it came from (zcam export RUN writes them)"
        )


def _zcam_export_gaps(
    description: ET.Element | None, n_planes: int, path: Path
) -> np.ndarray | None:
    """Gaps stored by `zcam export` in the image Description, or None for other files."""
    gaps = _zcam_export(description).get("gaps_mm")
    if gaps is None:
        return None
    gaps = np.asarray(gaps, dtype=np.float64)
    if gaps.shape != (n_planes,):
        raise InputError(
            f"{path}: the zcam Description lists {gaps.size} gaps for {n_planes} planes"
        )
    return gaps


def read_ome_tiff(path: Path) -> SourceStack:
    """The first image of an OME-TIFF: one z-stack, its pixel pitch and plane positions."""
    with _open_tiff(path) as tif:
        try:
            root = ET.fromstring(tif.ome_metadata or "")
        except ET.ParseError as exc:
            raise InputError(f"{path}: cannot parse the OME-XML ({exc})") from None
        refuse_volume_export(root.find(".//ome:Image/ome:Description", _ome_namespace(root)), path)
        series = tif.series[0]
        check_claim(
            math.prod(series.shape) * np.dtype(series.dtype).itemsize, str(path), "its first image"
        )
        data = series.asarray()
        axes = series.axes
    ns = _ome_namespace(root)
    pixels = root.find(".//ome:Image/ome:Pixels", ns)
    if pixels is None:
        raise InputError(f"{path}: the OME-XML has no Image/Pixels element")
    sizes = {axis: _ome_int(pixels, f"Size{axis}", path, "1") for axis in "CTZ"}
    if sizes["C"] != 1 or sizes["T"] != 1:
        raise InputError(
            f"{path}: expected one z-stack (SizeC = SizeT = 1), got SizeC {sizes['C']}, "
            f"SizeT {sizes['T']}"
        )
    keep = [k for k, axis in enumerate(axes) if axis in "ZYX" or data.shape[k] != 1]
    data = data.squeeze(axis=tuple(k for k in range(data.ndim) if k not in keep))
    if "Z" not in axes:
        data = data[np.newaxis]
    if data.ndim != 3:
        raise InputError(
            f"{path}: expected a single-channel z-stack (Z, Y, X), got axes {axes} {series.shape}"
        )
    stage_mm, exposure_s = _ome_plane_values(pixels.findall("ome:Plane", ns), data.shape[0], path)
    description = root.find(".//ome:Image/ome:Description", ns)
    return SourceStack(
        SourceFormat.OME_TIFF,
        data.astype(frame_dtype(data.dtype, str(path)), copy=False),
        (path,),
        gaps_mm=_zcam_export_gaps(description, data.shape[0], path),
        stage_mm=stage_mm,
        pixel_pitch_mm=_ome_pitch_mm(pixels, path),
        exposure_s=exposure_s,
        metadata={
            "creator": root.get("Creator", ""),
            "axes": axes,
            "dimension_order": pixels.get("DimensionOrder", ""),
        },
    )


def _read_frame_file(path: Path) -> np.ndarray:
    if path.suffix.lower() in TIFF_SUFFIXES:
        with _open_tiff(path) as tif:
            if len(tif.pages) != 1:
                raise InputError(f"{path}: expected one frame per file, got {len(tif.pages)} pages")
            return tif.pages[0].asarray()
    import cv2

    from zcam.rig.devices.opencv_camera import quiet_opencv

    quiet_opencv()
    image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise InputError(f"{path}: cannot read as a PNG image")
    return image


def folder_csv(folder: Path, mapping: Path | None) -> Path:
    """The CSV mapping a folder's file names to gaps: the one given, or the folder's only one."""
    if mapping is not None:
        return mapping
    found = sorted(p for p in folder.iterdir() if p.suffix.lower() == ".csv" and p.is_file())
    if len(found) != 1:
        raise InputError(
            f"{folder}: expected one CSV of `file,gap_mm` rows in the folder (or "
            f"{setting('gaps_mm_file', 'FILE')}), "
            f"got {len(found)}"
        )
    return found[0]


def folder_member(folder: Path, name: str, mapping: Path, line: int) -> Path:
    """The file `name` of a folder's CSV, refused when it lies outside the folder."""
    candidate = Path(name)
    inside = folder / candidate
    root = folder.resolve()
    if (
        candidate.is_absolute()
        or ".." in candidate.parts
        or not inside.resolve().is_relative_to(root)
    ):
        raise InputError(
            f"{mapping}: line {line}: {name!r} is outside the source folder {folder}; the CSV "
            "may name only files inside it"
        )
    return inside


def read_frame_folder(folder: Path, mapping: Path) -> SourceStack:
    """Per-frame TIFF/PNG files in the order of the CSV `mapping` (file name, gap in mm)."""
    rows = _csv_rows(mapping, columns=2)
    names = [fields[0] for _, fields in rows]
    for number, fields in rows:
        folder_member(folder, fields[0], mapping, number)
    listed = {folder / name for name in names}
    unlisted = sorted(
        p.name for p in folder.iterdir() if p.suffix.lower() in FRAME_SUFFIXES and p not in listed
    )
    if unlisted:
        raise InputError(f"{mapping}: frame files not listed: {', '.join(unlisted[:5])}")
    paths = [folder / name for name in names]
    for number_fields, path in zip(rows, paths, strict=True):
        if path.suffix.lower() not in FRAME_SUFFIXES or not path.is_file():
            raise InputError(
                f"{mapping}: line {number_fields[0]}: expected a TIFF or PNG file in {folder}, "
                f"got {path.name!r}"
            )
    budget = memory_budget_bytes()
    claims = [frame_file_claim(path) for path in paths]
    for path, claim in zip(paths, claims, strict=True):
        check_claim(claim, str(path), "the frame", budget)
    check_claim(sum(claims), str(folder), f"its {len(paths)} frames", budget)
    frames = [_read_frame_file(path) for path in paths]
    return SourceStack(
        SourceFormat.FOLDER,
        stack_frames(frames, names, str(folder)),
        (mapping, *paths),
        gaps_mm=np.asarray([float(fields[1]) for _, fields in rows], dtype=np.float64),
        metadata={"csv": str(mapping), "files": names},
    )


def source_files(source: Path, fmt: SourceFormat, mapping: Path | None) -> list[Path]:
    """Every file a source will be read from (before reading it)."""
    if fmt is not SourceFormat.FOLDER:
        return [source]
    table = folder_csv(source, mapping)
    rows = _csv_rows(table, columns=2)
    return [table, *(folder_member(source, fields[0], table, number) for number, fields in rows)]


def read_source(source: Path, fmt: SourceFormat, mapping: Path | None = None) -> SourceStack:
    """Read a source of a known format; `mapping` is a folder's CSV when not in the folder."""
    match fmt:
        case SourceFormat.NPZ:
            return read_npz(source)
        case SourceFormat.OME_TIFF:
            return read_ome_tiff(source)
        case SourceFormat.TIFF:
            return read_tiff_pages(source)
        case SourceFormat.FOLDER:
            return read_frame_folder(source, folder_csv(source, mapping))
    raise InputError(f"{source}: unknown format {fmt}")


# -- a pymmcore-plus MDA's z positions (useq-schema) -----------------------------------------

MAX_SEQUENCE_BYTES = 16 * 2**20
"""An MDASequence is a small JSON document; a bigger file is not one."""


def read_useq_positions(path: Path, n_planes: int) -> tuple[np.ndarray, np.ndarray | None]:
    """The stage readings (mm, by z index) and exposures (s, or None) of the z-stack that a
    useq-schema MDASequence takes: the sequence a pymmcore-plus MDA ran (its JSON, as
    `zcam plan --useq` writes or `MDASequence.model_dump_json()` gives).

    pymmcore-plus's OMETiffWriter records no plane positions (only PhysicalSizeZ for a stepped
    z plan), so an OME-TIFF it wrote gets its z positions from the sequence that took it. The
    sequence must take one z-stack (no time points, positions or channels beyond one) of
    `n_planes` planes with a z position each (µm, Micro-Manager's stage unit); the exposure is
    the events' (ms), else the setup event's.
    """
    where = f"{option('useq_file')} {path}"
    try:
        import useq
    except ModuleNotFoundError:
        raise InputError(
            f"{where}: needs useq-schema, which is not installed here: "
            "pip install 'zcam[micromanager]'"
        ) from None
    try:
        if path.stat().st_size > MAX_SEQUENCE_BYTES:
            raise InputError(f"{where}: expected an MDASequence (JSON) of at most 16 MiB")
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"{where}: cannot read as a text file ({exc})") from None
    try:
        sequence = useq.MDASequence.model_validate_json(text)
    except ValueError as exc:
        first = str(exc).splitlines()
        detail = first[1] + ": " + first[2].strip() if len(first) > 2 else str(exc)
        raise InputError(f"{where}: not a useq-schema MDASequence ({detail})") from None
    extra = {axis: size for axis, size in sequence.sizes.items() if axis != "z" and size > 1}
    if extra:
        raise InputError(
            f"{where}: expected one z-stack, got axes {dict(sequence.sizes)} (sizes > 1 "
            f"besides z: {', '.join(extra)})"
        )
    events = list(sequence)
    positions = [(int(e.index.get("z", 0)), e.z_pos) for e in events if e.z_pos is not None]
    if len(events) != n_planes or len(positions) != n_planes:
        raise InputError(
            f"{where}: expected {n_planes} events with a z position, one per plane of "
            f"the source, got {len(events)} ({len(positions)} with one)"
        )
    stage_mm = np.full(n_planes, np.nan)
    for z, z_um in positions:
        stage_mm[z] = z_um / 1000.0
    setup_ms = sequence.setup.exposure if sequence.setup is not None else None
    exposures = [(int(e.index.get("z", 0)), e.exposure or setup_ms) for e in events]
    exposure_s = np.full(n_planes, np.nan)
    for z, ms in exposures:
        if ms is None:
            return stage_mm, None
        exposure_s[z] = ms / 1000.0
    return stage_mm, exposure_s
