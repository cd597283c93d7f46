"""Runs on disk (DESIGN.md §5): a folder that survives any crash without losing a frame.

    RUN/
      run.json        the run record: schema_version, software version, the validated profile,
                      the expanded plan, array layout, firmware, sessions, status; replaced
                      atomically (write a temporary file, fsync, os.replace, fsync the folder)
      frames.zarr/    an OME-Zarr 0.5 image (a Zarr v3 group; napari-ome-zarr and other NGFF
                      readers open it, `ome_metadata`): its `ome` attributes give the axes
                      (frame: the slot, y and x: space in millimetres), their scale and
                      translation (pixel pitch; the optical axis at 0), and one dataset:
        0/            the Zarr v3 array (N, H, W), chunks (1, H, W), the frames' own dtype,
                      dimension names (frame, y, x); slot k holds plan frame k (ascending gap);
                      dask opens it directly (`da.from_zarr("RUN/frames.zarr/0")`).
                      Chunks are uncompressed (the `bytes` codec, little-endian): the writer puts
                      a frame's chunk file (0/c/k/0/0) on disk itself, exactly the bytes its
                      checksum covers, and fsyncs it with its new folders
                      Its Zarr attributes describe it for napari and dask (`array_attributes`):
                      `pixel_pitch_mm`, `units`, a `scale` per axis (z in frames, y and x in mm),
                      the planned `gap_mm` of every slot and, per slot, the `stage_mm` and
                      `readback_mm` of its frame (null until taken); written when the run is
                      created and rewritten atomically (zarr.json replaced) when a session ends
      darks.zarr/     the same for the dark frames, when the plan has any
      journal.jsonl   append-only, one JSON line per completed frame, fsync'd after the frame's
                      chunk file has been fsync'd; `saturated_px` counts its pixels at or above
                      the sensor's full scale, 2^bit_depth − 1
      .lock           flock'd by the one process writing the run

Record schema 2 is this layout. A schema 1 run (written before issue 24) has the bare arrays at
frames.zarr/ and darks.zarr/ themselves (chunks frames.zarr/c/k/0/0), no OME metadata; it opens,
verifies and resumes as it is, in its own layout (`array_parts` gives an array's place from the
record's schema version, never from a path the record states).

A new run folder is built as a hidden sibling (`.RUN.new-…`) and renamed to RUN once its record
is on disk, so a kill at any moment leaves either no RUN or a RUN with its run.json. A folder
without run.json (left by an older zcam, or made by hand) that holds no frames can be replaced
(`leftover_folder`). Every member is reached beneath the folder without following links
(`zcam.rig.storage.folder`); a folder with a link among its members is refused.

`FrameWriter` commits frames on a background thread so that the engine's next move overlaps
the previous frame's writes and fsyncs; each frame is still written chunk first, journal line
second, in submission order. A frame handed over but not yet committed when the process dies has
no journal line, so a resumed run takes it again; the engine waits for the writer on teardown.
Every write is complete or raises `StorageError` (a full disk: a journal line that could not be
written whole is cut off again, and the run fails).

A frame exists iff its journal line exists and the line's sha256 matches the stored chunk; the
checksum is over the frame's C-order bytes in the array's dtype, little-endian. A last line
without its newline was cut off by a crash: it is ignored (and cut away before a resumed run
appends), so its frame is taken again. If a slot has several lines (a frame retaken on resume
because its chunk no longer matched), the last one counts.

Readers verify what they read: `Run.completed` checks every frame against its checksum as it
reads it, and `Run.verified` also counts the planned frames that were never taken; a damaged or
missing frame raises `DamagedRun`, which names them, unless `allow_damaged` skips them (the
skipped frames are in `Run.skipped`). A run whose record says "running" while no process holds
its lock was stopped without being able to say so (killed, or its last record write failed):
`Run.status` reports it "interrupted".
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import os
import queue
import shutil
import threading
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import zarr
import zarr.codecs

from zcam.config.arguments import as_path
from zcam.config.errors import InputError
from zcam.config.files import fsync_path, software_version
from zcam.config.names import option, setting
from zcam.config.profile import Profile, validate_profile
from zcam.rig.errors import DamagedRun, InvalidFrame, StorageError
from zcam.rig.plan import CheckedPlan, Event
from zcam.rig.storage.folder import LOCK_NAME, Folder, lock_held, refuse_links
from zcam.rig.storage.memory_budget import check_claim
from zcam.rig.storage.output_folders import remove_stale_staging, staging_name

log = logging.getLogger(__name__)

SCHEMA_VERSION = 2
"""2: each array is dataset "0" of an OME-Zarr image group; 1: the arrays are bare (read still)."""
BARE_ARRAYS_SCHEMA = 1
IMAGE_DATASET = "0"
"""The array's path inside its OME-Zarr image group (record schema 2)."""
RECORD_NAME = "run.json"
JOURNAL_NAME = "journal.jsonl"
TRUTH_NAME = "truth.json"
ARRAY_NAMES = {"frame": "frames.zarr", "dark": "darks.zarr"}
LEFTOVER_MEMBERS = frozenset({*ARRAY_NAMES.values(), LOCK_NAME, f".{RECORD_NAME}.tmp"})
"""What a folder left by a start killed before its run.json may hold (see `leftover_folder`)."""
_HEX_DIGITS = frozenset("0123456789abcdef")

Slot = tuple[str, int]
"""(kind, index): which array and which plane a frame occupies."""


def now_iso() -> str:
    """The current UTC time, ISO 8601."""
    return datetime.now(UTC).isoformat(timespec="milliseconds")


def frame_sha256(frame: npt.ArrayLike, dtype: np.dtype) -> str:
    """sha256 of a frame's C-order bytes in `dtype`, little-endian."""
    data = np.ascontiguousarray(frame, dtype=np.dtype(dtype).newbyteorder("<"))
    return hashlib.sha256(data.data.cast("B")).hexdigest()


def check_frame(
    frame: npt.ArrayLike, shape: tuple[int, ...], dtype: np.dtype, source: str
) -> np.ndarray:
    """The frame as stored (C-contiguous, in `dtype`), or `InvalidFrame` naming what is wrong.

    Refused: another shape; a non-numeric dtype; float pixels for an integer array; integers
    outside `dtype`'s range (a cast would wrap 65536 to 0); NaN or infinite values.
    """
    array = np.asarray(frame)
    dtype = np.dtype(dtype)
    shape = tuple(shape)

    def refuse(detail: str) -> InvalidFrame:
        return InvalidFrame(source, "store frame", detail=f"invalid frame: {detail}")

    if array.shape != shape:
        raise refuse(f"expected shape {shape}, got {array.shape}")
    if array.dtype.kind not in "uif":
        raise refuse(f"expected {dtype} pixels, got {array.dtype}")
    if array.dtype.kind == "f":
        finite = np.isfinite(array)
        if not finite.all():
            bad = array[~finite]
            raise refuse(
                f"{int(np.isnan(bad).sum())} NaN and {int(np.isinf(bad).sum())} infinite pixels"
            )
    if array.dtype == dtype:
        return np.ascontiguousarray(array)
    if dtype.kind in "ui":
        if array.dtype.kind == "f":
            raise refuse(f"expected {dtype} pixels, got {array.dtype}")
        if not np.can_cast(array.dtype, dtype, "safe"):
            info = np.iinfo(dtype)
            low, high = array.min(), array.max()
            if low < info.min or high > info.max:
                raise refuse(
                    f"pixel values {low}..{high} do not fit {dtype} ({info.min}..{info.max}); "
                    "storing them would wrap around"
                )
    elif array.size and float(np.abs(array).max()) > float(np.finfo(dtype).max):
        raise refuse(f"pixel values beyond the range of {dtype}")
    return np.ascontiguousarray(array, dtype=dtype)


def saturated_pixels(frame: np.ndarray, full_scale: float) -> int:
    """Pixels at or above the sensor's full scale."""
    return int(np.count_nonzero(frame >= full_scale))


def _raw_chunks(array: zarr.Array) -> bool:
    """Whether the array stores a chunk as its plain little-endian bytes (no filter, no
    compressor), which is what `RunWriter` creates; older runs go through zarr."""
    serializer = array.serializer
    return (
        not array.filters
        and not array.compressors
        and isinstance(serializer, zarr.codecs.BytesCodec)
        and (serializer.endian is None or serializer.endian.value == "little")
    )


def array_parts(record: dict[str, Any], kind: str) -> tuple[str, ...]:
    """Where the `kind` array lies in the run folder, by the record's schema version:
    frames.zarr/0 (schema 2: dataset "0" of an OME-Zarr image), frames.zarr (schema 1)."""
    if record.get("schema_version") == BARE_ARRAYS_SCHEMA:
        return (ARRAY_NAMES[kind],)
    return (ARRAY_NAMES[kind], IMAGE_DATASET)


def chunk_parts(array: tuple[str, ...], index: int, ndim_rest: int = 2) -> tuple[str, ...]:
    """Path of plane `index`'s chunk inside the run folder, for the array at `array`
    (`array_parts`): Zarr v3's default chunk key encoding, <array>/c/index/0/0."""
    return (*array, "c", str(index), *(["0"] * ndim_rest))


# --- the journal -------------------------------------------------------------------------------


def _is_finite_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def _check_entry(entry: Any, where: str) -> dict[str, Any]:
    """A journal line's object, or InputError naming the line and the key."""
    if not isinstance(entry, dict):
        raise InputError(f"{where}: expected a JSON object, got {type(entry).__name__}")
    kind = entry.get("kind")
    if kind not in ARRAY_NAMES:
        raise InputError(f"{where}: kind: expected 'frame' or 'dark', got {kind!r:.40}")
    index = entry.get("index")
    if type(index) is not int or index < 0:
        raise InputError(f"{where}: index: expected an integer ≥ 0, got {index!r:.40}")
    digest = entry.get("sha256")
    if not (isinstance(digest, str) and len(digest) == 64 and set(digest) <= _HEX_DIGITS):
        raise InputError(f"{where}: sha256: expected 64 hex digits, got {digest!r:.80}")
    for key in ("gap_mm", "readback_mm", "commanded_mm"):
        value = entry.get(key, 0.0 if key == "commanded_mm" else None)
        if not _is_finite_number(value):
            raise InputError(f"{where}: {key}: expected a finite number (mm), got {value!r:.40}")
    for key, least in (("saturated_px", 0), ("attempts", 1)):
        value = entry.get(key, least)
        if type(value) is not int or value < least:
            raise InputError(f"{where}: {key}: expected an integer ≥ {least}, got {value!r:.40}")
    return entry


def parse_journal(data: bytes, path: Path) -> tuple[list[dict[str, Any]], bool]:
    """(every complete line's entry, whether a last line was cut off without its newline)."""
    *lines, tail = data.split(b"\n")
    entries = []
    for number, line in enumerate(lines, start=1):
        if not line.strip():
            continue
        where = f"{path}: line {number}"
        try:
            entry = json.loads(line)
        except (ValueError, RecursionError):
            raise InputError(f"{where}: expected a JSON object, got {line[:60]!r}") from None
        entries.append(_check_entry(entry, where))
    return entries, bool(tail.strip())


def read_journal(path: Path) -> list[dict[str, Any]]:
    """Every complete line of a journal, in order; a final line cut off by a crash is dropped."""
    path = Path(path)
    try:
        with Folder(path.parent) as folder:
            data = folder.read((path.name,))
    except FileNotFoundError:
        return []
    return parse_journal(data, path)[0]


def latest_by_slot(entries: list[dict[str, Any]]) -> dict[Slot, dict[str, Any]]:
    """The last journal line of each slot."""
    return {(entry["kind"], int(entry["index"])): entry for entry in entries}


# --- the record --------------------------------------------------------------------------------


def _expect(value: Any, ok: bool, where: str, expected: str) -> Any:
    if not ok:
        raise InputError(f"{where}: expected {expected}, got {json.dumps(value)[:60]}")
    return value


def check_record(record: Any, path: Path) -> dict[str, Any]:
    """The run record's structure, or InputError naming the file and the key."""
    _expect(record, isinstance(record, dict), f"{path}", "a run record (a JSON object)")
    version = record.get("schema_version")
    if type(version) is not int or version > SCHEMA_VERSION:
        raise InputError(
            f"{path}: schema_version: expected ≤ {SCHEMA_VERSION}, got {version!r:.40}"
        )
    for key in ("status", "created", "updated"):
        _expect(record.get(key), isinstance(record.get(key), str), f"{path}: {key}", "a string")
    for key in ("profile", "plan", "arrays"):
        _expect(record.get(key), isinstance(record.get(key), dict), f"{path}: {key}", "an object")
    for key, kind in (("firmware", dict), ("sessions", list)):
        if key in record:
            _expect(record[key], isinstance(record[key], kind), f"{path}: {key}", kind.__name__)
    sessions = record.get("sessions", [])
    for k, session in enumerate(sessions):
        _expect(session, isinstance(session, dict), f"{path}: sessions[{k}]", "an object")
    arrays = record["arrays"]
    _expect(arrays, "frame" in arrays, f"{path}: arrays", "an entry 'frame'")
    counts = {}
    for kind, layout in arrays.items():
        where = f"{path}: arrays.{kind}"
        _expect(kind, kind in ARRAY_NAMES, f"{path}: arrays", "keys 'frame' and 'dark' only")
        _expect(layout, isinstance(layout, dict), where, "an object")
        shape = layout.get("shape")
        _expect(
            shape,
            isinstance(shape, list)
            and len(shape) == 3
            and all(type(n) is int and n > 0 for n in shape),
            f"{where}.shape",
            "[frames, rows, columns] of positive integers",
        )
        try:
            dtype = np.dtype(layout.get("dtype"))
        except (TypeError, ValueError):
            dtype = np.dtype(object)
        _expect(
            layout.get("dtype"),
            isinstance(layout.get("dtype"), str) and dtype.kind in "uif" and dtype.itemsize <= 8,
            f"{where}.dtype",
            "an integer or float dtype such as '<u2'",
        )
        counts[kind] = shape[0]
    plan = record["plan"]
    events = _expect(
        plan.get("events"), isinstance(plan.get("events"), list), f"{path}: plan.events", "a list"
    )
    seen: set[Slot] = set()
    for k, event in enumerate(events):
        where = f"{path}: plan.events[{k}]"
        _expect(event, isinstance(event, dict), where, "an object")
        kind, index = event.get("kind"), event.get("index")
        _expect(kind, kind in counts, f"{where}.kind", f"one of {sorted(counts)}")
        _expect(
            index,
            type(index) is int and 0 <= index < counts[kind] and (kind, index) not in seen,
            f"{where}.index",
            f"a new slot 0 ≤ index < {counts[kind]}",
        )
        seen.add((kind, index))
    return record


def _read_json_member(folder: Folder, name: str, what: str) -> Any:
    path = folder.path / name
    try:
        check_claim(os.stat(path, follow_symlinks=False).st_size, str(path), what)
        data = folder.read((name,))
        return json.loads(data.decode("utf-8"))
    except RecursionError:
        raise InputError(f"{path}: cannot read the {what} (nested too deeply)") from None
    except (UnicodeDecodeError, ValueError) as exc:
        if isinstance(exc, InputError):
            raise
        raise InputError(f"{path}: cannot read the {what} ({exc})") from None


def check_truth(run_dir: Path) -> None:
    """Refuse a run whose truth.json (the simulated rig's, when there is one) is not what the
    simulator writes: an object of schema 1 or 2 whose values are finite numbers or lists of
    them."""
    path = Path(run_dir) / TRUTH_NAME
    with Folder(run_dir) as folder:
        if not folder.exists((TRUTH_NAME,)):
            return
        truth = _read_json_member(folder, TRUTH_NAME, "simulator's truth")
    _expect(truth, isinstance(truth, dict), str(path), "the simulator's truth (a JSON object)")
    schema = truth.get("schema")
    _expect(schema, schema in (1, 2) and type(schema) is int, f"{path}: schema", "1 or 2")
    for key in ("gap_at_stage_zero_mm", "gap_per_stage_mm"):
        _expect(truth.get(key), key in truth, f"{path}: {key}", "a number (mm)")
    for key, value in truth.items():
        values = value if isinstance(value, list) else [value]
        _expect(
            value,
            all(_is_finite_number(v) for v in values),
            f"{path}: {key}",
            "a finite number or a list of them",
        )


def read_record(run_dir: Path) -> dict[str, Any]:
    """The run record, refusing a folder that is not a run, a newer schema or a bad structure."""
    run_dir = Path(run_dir)
    if run_dir.is_file():
        raise InputError(f"{run_dir}: expected a run folder (with {RECORD_NAME}), got a file")
    if not run_dir.is_dir():
        raise InputError(f"{run_dir}: no such run folder")
    try:
        with Folder(run_dir) as folder:
            record = _read_json_member(folder, RECORD_NAME, "run record")
    except FileNotFoundError:
        raise InputError(f"{run_dir}: not a run folder (no {RECORD_NAME})") from None
    except OSError as exc:
        raise InputError(
            f"{run_dir / RECORD_NAME}: cannot read the run record ({exc.strerror})"
        ) from None
    return check_record(record, run_dir / RECORD_NAME)


def _open_array(run_dir: Path, record: dict[str, Any], kind: str, mode: str) -> zarr.Array:
    """The run's array of `kind` (at `array_parts`), refusing one that does not match the
    record's layout."""
    layout = record["arrays"][kind]
    location = run_dir.joinpath(*array_parts(record, kind))
    where = location / "zarr.json"
    try:
        array = zarr.open_array(str(location), mode=mode)
    except (Exception, RecursionError) as exc:
        raise InputError(f"{where}: cannot open the {kind} array ({exc})") from None
    shape, dtype = tuple(layout["shape"]), np.dtype(layout["dtype"])
    if array.shape != shape or array.dtype != dtype or array.chunks != (1, *shape[1:]):
        raise InputError(
            f"{where}: expected shape {list(shape)}, dtype {dtype.str}, one chunk per frame, as "
            f"{RECORD_NAME} says; got {list(array.shape)}, {array.dtype.str}, chunks {list(array.chunks)}"
        )
    return array


# --- reading -----------------------------------------------------------------------------------


@dataclass(frozen=True)
class Damage:
    """A planned frame that cannot be used, and why."""

    kind: str
    index: int
    reason: str

    def __str__(self) -> str:
        return f"{self.kind} {self.index}: {self.reason}"


def _ranges(indices: list[int]) -> str:
    """'3, 5-9, 12' for sorted indices."""
    parts, start = [], 0
    for k in range(1, len(indices) + 1):
        if k == len(indices) or indices[k] != indices[k - 1] + 1:
            first, last = indices[start], indices[k - 1]
            parts.append(str(first) if first == last else f"{first}-{last}")
            start = k
    return ", ".join(parts)


def describe_damage(damage: list[Damage], limit: int = 4) -> str:
    """Damaged frames grouped by kind and reason: 'frames 10, 12-14 (checksum mismatch); …'."""
    groups: dict[tuple[str, str], list[int]] = {}
    for item in damage:
        groups.setdefault((item.kind, item.reason.split(" (")[0]), []).append(item.index)
    texts = [
        f"{kind}{'s' if len(indices) > 1 else ''} {_ranges(sorted(indices))} ({reason})"
        for (kind, reason), indices in groups.items()
    ]
    more = f"; and {len(texts) - limit} more groups" if len(texts) > limit else ""
    return "; ".join(texts[:limit]) + more


@dataclass
class Run:
    """A run folder opened for reading: its record, journal, arrays and profile.

    Get one with `zcam.open_run(path)`, or as `zcam.acquire` and `zcam.import_stack` return it.
    It holds `record` (run.json: schema version, plan, status, sessions), `journal` (the last
    line of each slot: index, gap, stage reading, checksum), `frames` and `darks` (the Zarr
    arrays, opened read-only) and `profile` (validated again).

    Main methods: `completed()` stacks the finished frames in slot order (`completed("dark")`
    the darks), each checked against its checksum; `verified(allow_damaged=False)` checks every
    planned frame and returns the run (refusing a damaged one with `DamagedRun`, or leaving
    its bad frames out, listed in `skipped`); `verify()` lists problems without raising;
    `missing()` the planned frames never taken. `gaps_mm`, `stage_mm` and `readback_mm` give
    each completed frame's planned gap, stage reading and read-back; `status` is run.json's,
    or "interrupted" for a run killed while acquiring.
    """

    path: Path
    record: dict[str, Any]
    journal: list[dict[str, Any]]
    """The effective journal: the last line of each slot, frames then darks, by index (only the
    verified ones in a `verified` run)."""
    frames: zarr.Array
    darks: zarr.Array | None
    profile: Profile
    journal_torn: bool = False
    """Whether the journal's last line was cut off (its frame counts as not taken)."""
    skipped: list[Damage] = field(default_factory=list)
    """The frames a `verified(allow_damaged=True)` run leaves out, with the reason."""
    _stacks: dict[str, np.ndarray | None] = field(default_factory=dict, repr=False)

    @property
    def recorded_status(self) -> str:
        """The status run.json states."""
        return str(self.record.get("status", "unknown"))

    @property
    def status(self) -> str:
        """The run's status: run.json's, except that "running" with no process holding the run
        (it was killed, or could not write its record) is "interrupted"."""
        status = self.recorded_status
        if status == "running" and not lock_held(self.path):
            return "interrupted"
        return status

    @property
    def frame_entries(self) -> list[dict[str, Any]]:
        return [e for e in self.journal if e["kind"] == "frame"]

    @property
    def indices(self) -> np.ndarray:
        """Slots of the completed frames, ascending."""
        return np.asarray([e["index"] for e in self.frame_entries], dtype=np.int64)

    @property
    def gaps_mm(self) -> np.ndarray:
        """The plan's gap (mm) of every completed frame, in slot order."""
        return np.asarray([e["gap_mm"] for e in self.frame_entries], dtype=np.float64)

    @property
    def readback_mm(self) -> np.ndarray:
        """The stage read-back (mm) of every completed frame, in slot order."""
        return np.asarray([e["readback_mm"] for e in self.frame_entries], dtype=np.float64)

    @property
    def stage_mm(self) -> np.ndarray:
        """The stage reading (mm) of every completed frame, in slot order: the journal's
        `stage_mm` (DESIGN.md §4), or the read-back where a line has none (older runs)."""
        return np.asarray(
            [e.get("stage_mm", e["readback_mm"]) for e in self.frame_entries], dtype=np.float64
        )

    def saturated(self) -> dict[int, int]:
        """Saturated pixel counts of the completed frames that have any, by slot."""
        return {
            int(e["index"]): int(e["saturated_px"])
            for e in self.frame_entries
            if e.get("saturated_px", 0) > 0
        }

    def saturation_note(self) -> str | None:
        """One line naming the frames with saturated pixels, or None when there are none."""
        counts = self.saturated()
        if not counts:
            return None
        worst = sorted(counts.items(), key=lambda item: -item[1])[:3]
        listed = ", ".join(f"frame {k}: {n} px" for k, n in worst)
        bits = self.profile.sensor.bit_depth
        return (
            f"{self.path}: {len(counts)} of {len(self.frame_entries)} frames have saturated pixels "
            f"(at {2**bits - 1}, the {bits}-bit full scale; {listed}{', …' if len(counts) > 3 else ''}): "
            "their bright parts are clipped; a shorter exposure or less gain avoids it"
        )

    def array(self, kind: str) -> zarr.Array:
        if kind == "dark":
            if self.darks is None:
                raise InputError(f"{self.path}: this run has no dark frames")
            return self.darks
        return self.frames

    def _read_checked(self, folder: Folder, entry: dict[str, Any], out: np.ndarray) -> str | None:
        """Read the frame of a journal line into `out`; the reason it is unusable, or None."""
        kind, index = entry["kind"], int(entry["index"])
        array = self.array(kind)
        parts = chunk_parts(array_parts(self.record, kind), index, array.ndim - 1)
        name = "/".join(parts)
        try:
            if _raw_chunks(array):
                count, more = folder.read_into(parts, out.data)
                if count < out.nbytes:
                    return f"truncated chunk ({count} of {out.nbytes} bytes in {name})"
                if more:
                    return f"oversized chunk (more than {out.nbytes} bytes in {name})"
            else:
                if not folder.exists(parts):
                    raise FileNotFoundError(name)
                out[...] = np.asarray(array[index])
        except FileNotFoundError:
            return f"missing chunk ({name})"
        except OSError as exc:
            return f"unreadable chunk ({name}: {exc.strerror or exc})"
        except InputError:
            raise
        except Exception as exc:
            return f"unreadable chunk ({name}: {exc})"
        if hashlib.sha256(out.data.cast("B")).hexdigest() != entry["sha256"]:
            return "checksum mismatch"
        return None

    def _load(self, kind: str, keep: bool = True) -> tuple[np.ndarray | None, list[Damage]]:
        """The verified frames of `kind` stacked in slot order (None when there are none, or
        when `keep` is false), and the journal lines whose frame failed verification."""
        entries = [e for e in self.journal if e["kind"] == kind]
        if not entries or (kind == "dark" and self.darks is None):
            return None, []
        array = self.array(kind)
        little = array.dtype.newbyteorder("<")
        frame_shape = tuple(array.shape[1:])
        frame_bytes = int(np.prod(frame_shape)) * little.itemsize
        count = len(entries) if keep else 1
        check_claim(count * frame_bytes, str(self.path / ARRAY_NAMES[kind]), f"{count} frames")
        out = np.empty((count, *frame_shape), dtype=little)
        damage, good = [], 0
        with Folder(self.path) as folder:
            for entry in entries:
                reason = self._read_checked(folder, entry, out[good if keep else 0])
                if reason is not None:
                    damage.append(Damage(kind, int(entry["index"]), reason))
                elif keep:
                    good += 1
        if not keep:
            return None, damage
        return out[:good].astype(array.dtype, copy=False), damage

    def _damaged(self, damage: list[Damage]) -> DamagedRun:
        planned = len(self.record["plan"]["events"])
        return DamagedRun(
            f"{self.path}: {len(damage)} of {planned} planned frames cannot be used: "
            f"{describe_damage(damage)}; `zcam inspect {self.path}` lists them, "
            f"{setting('allow_damaged')} skips them",
            [str(d) for d in damage],
        )

    def completed(self, kind: str = "frame") -> np.ndarray | None:
        """The completed frames (or darks) stacked in slot order, in their stored dtype; None
        when there are none. Each is checked against its checksum as it is read: `DamagedRun`
        names the frames that fail."""
        if kind in self._stacks:
            return self._stacks[kind]
        stack, damage = self._load(kind)
        if damage:
            raise self._damaged(damage)
        return stack

    def verify(self) -> list[str]:
        """Problems found: journal lines whose chunk is missing, cut short or does not match."""
        damage = []
        for kind in ARRAY_NAMES:
            damage += self._load(kind, keep=False)[1]
        return [str(d) for d in damage]

    def missing(self) -> list[Slot]:
        """Planned slots without a journal line, in acquisition order."""
        done = {(e["kind"], int(e["index"])) for e in self.journal}
        planned = [(e["kind"], int(e["index"])) for e in self.record["plan"]["events"]]
        return [slot for slot in planned if slot not in done]

    def _not_taken_reason(self) -> str:
        status = self.status
        if status == "running":
            return "not taken yet (the run is still acquiring)"
        if status == "completed":
            return f"no journal line (cut off; {setting('resume')} takes it again)"
        return f"not taken (the run is {status}; {setting('resume')} takes it)"

    def verified(self, allow_damaged: bool = False) -> Run:
        """This run with every frame and dark read and checked, and every planned one present.

        Raises `DamagedRun` naming the frames that are missing, damaged or never taken; with
        `allow_damaged` the returned run leaves them out instead (listed in `skipped`).
        """
        if set(self._stacks) == set(ARRAY_NAMES) and (allow_damaged or not self.skipped):
            return self
        stacks, damage = {}, []
        for kind in ARRAY_NAMES:
            stacks[kind], bad = self._load(kind)
            damage += bad
        unusable = {(d.kind, d.index) for d in damage}
        reason = self._not_taken_reason()
        damage += [Damage(kind, index, reason) for kind, index in self.missing()]
        if damage and not allow_damaged:
            raise self._damaged(damage)
        if damage:
            warnings.warn(
                f"{self.path}: skipping {len(damage)} frames that cannot be used: "
                f"{describe_damage(damage)}",
                stacklevel=2,
            )
        journal = [e for e in self.journal if (e["kind"], int(e["index"])) not in unusable]
        return replace(self, journal=journal, skipped=damage, _stacks=stacks)

    def skipped_json(self) -> list[dict[str, Any]]:
        """The skipped frames as data, for an output's record of what it left out."""
        return [{"kind": d.kind, "index": d.index, "reason": d.reason} for d in self.skipped]


def _planned_counts(record: dict[str, Any]) -> dict[str, int]:
    return {kind: int(layout["shape"][0]) for kind, layout in record["arrays"].items()}


def _read_run_journal(run_dir: Path, record: dict[str, Any]) -> tuple[list[dict[str, Any]], bool]:
    path = run_dir / JOURNAL_NAME
    try:
        with Folder(run_dir) as folder:
            check_claim(os.stat(path, follow_symlinks=False).st_size, str(path), "journal")
            data = folder.read((JOURNAL_NAME,))
    except FileNotFoundError:
        return [], False
    entries, torn = parse_journal(data, path)
    counts = _planned_counts(record)
    for number, entry in enumerate(entries, start=1):
        kind, index = entry["kind"], entry["index"]
        if kind not in counts or index >= counts[kind]:
            raise InputError(
                f"{path}: entry {number} ({kind} {index}): index: expected a planned slot "
                f"(0 ≤ index < {counts.get(kind, 0)} for {kind})"
            )
    return entries, torn


def open_run(path: str | Path) -> Run:
    """Open a run folder (from `acquire` or `import_stack`) for reading.

    Parameters
    ----------
    path
        The run folder: frames.zarr, journal.jsonl and run.json; the record and the
        profile are validated again.

    Returns
    -------
    Run
        The run's record, profile (validated again), journal entries and frame arrays:
        `completed()` stacks the finished frames in slot order, `gaps_mm` and `readback_mm`
        give each one's planned gap and stage read-back, `verify()` lists damaged frames.

    Raises
    ------
    InputError
        `path` is not a run folder zcam can read; the message names the file.
    """
    run_dir = as_path("path", path, "a run folder")
    record = read_record(run_dir)
    refuse_links(run_dir)
    profile = validate_profile(record["profile"], source=f"{run_dir / RECORD_NAME}: profile")
    check_truth(run_dir)
    entries, torn = _read_run_journal(run_dir, record)
    by_slot = latest_by_slot(entries)
    order = sorted(by_slot, key=lambda slot: (slot[0] != "frame", slot[1]))
    arrays = record["arrays"]
    darks = _open_array(run_dir, record, "dark", "r") if arrays.get("dark") else None
    return Run(
        run_dir,
        record,
        [by_slot[s] for s in order],
        _open_array(run_dir, record, "frame", "r"),
        darks,
        profile,
        journal_torn=torn,
    )


# --- new folders -------------------------------------------------------------------------------


def leftover_folder(path: Path) -> bool:
    """Whether `path` is a folder without run.json and without frames that nothing holds: an
    empty folder, or what a start killed before its record was written leaves. Such a folder
    can be replaced by a new run."""
    path = Path(path)
    if path.is_symlink() or not path.is_dir() or (path / RECORD_NAME).exists():
        return False
    names = {p.name for p in path.iterdir()}
    if not names <= LEFTOVER_MEMBERS or lock_held(path):
        return False
    for name in ARRAY_NAMES.values():
        folder = path / name
        if folder.is_symlink() or (folder.exists() and not folder.is_dir()):
            return False
        chunks = (folder / "c", folder / IMAGE_DATASET / "c")  # schema 1, schema 2
        if folder.is_dir() and any(
            p.is_file() or p.is_symlink() for c in chunks for p in c.rglob("*")
        ):
            return False
    return True


def remove_leftover(path: Path) -> None:
    """Remove a `leftover_folder` (and nothing else)."""
    if not leftover_folder(path):
        raise InputError(
            f"{path}: already exists; choose a new {option('out')} or add {setting('resume')}"
        )
    shutil.rmtree(path)


def check_new_run_folder(path: Path) -> None:
    """Refuse, before anything moves, a new run's folder that cannot be made.

    It must not exist (a `leftover_folder` is the caller's to replace), its parent must be a
    folder in which zcam can create one: that is tried for real, so a read-only file system or
    a folder without permission is found now.
    """
    path = Path(path)
    parent = path.absolute().parent
    if path.is_symlink() or path.exists():
        kind = "a file" if path.is_file() else "a folder"
        raise InputError(
            f"{path}: already exists ({kind}); choose a new {option('out')} or add "
            f"{setting('resume')}"
        )
    if not parent.exists():
        raise InputError(f"{path}: parent folder {parent} does not exist")
    if not parent.is_dir():
        raise InputError(f"{path}: {parent} is not a folder")
    remove_stale_staging(path, keep=lock_held)
    probe = parent / staging_name(path, "probe")
    try:
        os.mkdir(probe)
        os.rmdir(probe)
    except OSError as exc:
        raise InputError(
            f"{path}: cannot create a run folder in {parent} ({exc.strerror})"
        ) from None


def _make_staging(path: Path) -> Path:
    parent = path.absolute().parent
    while True:
        staging = parent / staging_name(path)
        try:
            os.mkdir(staging)
        except FileExistsError:
            continue
        except FileNotFoundError:
            raise InputError(f"{path}: parent folder does not exist") from None
        except OSError as exc:
            raise InputError(
                f"{path}: cannot create a run folder in {parent} ({exc.strerror})"
            ) from None
        return staging


# --- writing -----------------------------------------------------------------------------------


def _storage_error(path: Path, action: str, exc: OSError) -> StorageError:
    return StorageError(str(path), action, detail=exc.strerror or str(exc))


def _started_with(recorded: dict[str, Any], profile: Profile) -> bool:
    """Whether a run recorded with the profile `recorded` was started with `profile`.

    The record is read with today's profile model, so a run recorded before a setting existed
    resumes with that setting at its default; anything the record states must be the same.
    """
    given = profile.model_dump(mode="json")
    if recorded == given:
        return True
    try:
        return validate_profile(recorded).model_dump(mode="json") == given
    except InputError:
        return False


class RunWriter:
    """Writes one run folder: frames, journal lines and the record. Holds the folder's lock."""

    def __init__(
        self, path: Path, record: dict[str, Any], arrays: dict[str, zarr.Array], folder: Folder
    ) -> None:
        self.path = path
        self.record = record
        self.arrays = arrays
        self.folder = folder
        self.done: dict[Slot, dict[str, Any]] = {}
        self.full_scale = float(2 ** int(record["profile"]["sensor"]["bit_depth"]) - 1)

    @classmethod
    def create(
        cls,
        path: str | Path,
        profile: Profile,
        plan: CheckedPlan,
        frame_shape: tuple[int, int],
        dtype: np.dtype | str,
    ) -> RunWriter:
        """Make a new run folder, whole or not at all; refuse one that exists."""
        run_dir = Path(path)
        if run_dir.is_symlink() or run_dir.exists():
            raise InputError(
                f"{run_dir}: already exists; choose a new {option('out')} or add "
                f"{setting('resume')}"
            )
        remove_stale_staging(run_dir, keep=lock_held)
        staging = _make_staging(run_dir)
        folder = Folder(staging)
        try:
            folder.lock()
            record = _new_record(staging, profile, plan, frame_shape, np.dtype(dtype))
            writer = cls(staging, record, {}, folder)
            writer.save_record()
            try:
                os.rename(staging, run_dir)
            except OSError as exc:
                raise InputError(
                    f"{run_dir}: already exists; choose a new {option('out')} or add "
                    f"{setting('resume')}"
                    if run_dir.exists()
                    else f"{run_dir}: cannot create the run folder ({exc.strerror})"
                ) from None
        except BaseException:
            folder.close()
            shutil.rmtree(staging, ignore_errors=True)
            raise
        fsync_path(run_dir.absolute().parent)
        writer.path = folder.path = run_dir
        writer.arrays = {
            kind: _open_array(run_dir, record, kind, "r+") for kind in record["arrays"]
        }
        return writer

    @classmethod
    def resume(cls, path: str | Path, profile: Profile) -> tuple[RunWriter, list[Slot]]:
        """Reopen a run to continue it: same profile required; returns the slots to retake.

        Every journal line is checked against its chunk; slots whose chunk does not match are
        returned so the engine takes them again (their new lines supersede the old).
        """
        run_dir = Path(path)
        record = read_record(run_dir)
        refuse_links(run_dir)
        if not _started_with(record["profile"], profile):
            raise InputError(
                f"{run_dir}: {option('resume')} needs the profile the run was started with; the given "
                f"profile differs (see `zcam inspect {run_dir}`)"
            )
        folder = Folder(run_dir)
        try:
            try:
                folder.lock()
            except OSError as exc:
                raise InputError(
                    f"{run_dir}: cannot write in the run folder ({exc.strerror})"
                ) from None
            run = open_run(run_dir)
            arrays = {
                kind: _open_array(run_dir, run.record, kind, "r+") for kind in run.record["arrays"]
            }
            writer = cls(run_dir, run.record, arrays, folder)
            if run.journal_torn:
                writer._cut_torn_line()
            damaged = {(d.kind, d.index) for d in _journal_damage(run)}
        except BaseException:
            folder.close()
            raise
        retake = []
        for entry in run.journal:
            slot = (entry["kind"], int(entry["index"]))
            if slot in damaged:
                retake.append(slot)
            else:
                writer.done[slot] = entry
        return writer, retake

    def close(self) -> None:
        """Release the folder's lock. Safe to call twice."""
        self.folder.close()

    def _cut_torn_line(self) -> None:
        data = self.folder.read((JOURNAL_NAME,))
        keep = data.rfind(b"\n") + 1
        log.info(
            "%s: cutting off a last line left incomplete when the run stopped (%d bytes); its "
            "frame is taken again",
            self.path / JOURNAL_NAME,
            len(data) - keep,
        )
        try:
            self.folder.truncate(JOURNAL_NAME, keep)
        except OSError as exc:
            raise _storage_error(self.path / JOURNAL_NAME, "cut off a torn line", exc) from None

    def is_done(self, event: Event) -> bool:
        return (event.kind, event.index) in self.done

    def check_frame_layout(self, shape: tuple[int, int], dtype: np.dtype | str) -> None:
        """Refuse a camera whose frames do not fit the run's arrays."""
        layout = self.record["arrays"]["frame"]
        if list(shape) != layout["shape"][1:] or np.dtype(dtype).str != layout["dtype"]:
            raise InputError(
                f"{self.path}: frames: expected shape {layout['shape'][1:]} dtype {layout['dtype']}, "
                f"the camera gives {list(shape)} {np.dtype(dtype).str}"
            )

    def check_frame(self, kind: str, frame: np.ndarray, source: str) -> np.ndarray:
        """The frame as the `kind` array stores it, or `InvalidFrame` (see `check_frame`)."""
        array = self.arrays[kind]
        return check_frame(frame, tuple(array.shape[1:]), array.dtype, source)

    def write_frame(self, event: Event, frame: np.ndarray, info: dict[str, Any]) -> dict[str, Any]:
        """Check and store a frame, then commit it with its journal line; return the line.

        The chunk file is written and fsync'd first, so a journal line never names a frame
        that is not on disk.
        """
        array = self.arrays[event.kind]
        stored = self.check_frame(event.kind, frame, f"{event.kind} {event.index}")
        self._write_chunk(event.kind, event.index, stored)
        entry = {
            "kind": event.kind,
            "index": event.index,
            "sequence": event.sequence,
            **info,
            "gap_mm": event.gap_mm,
            "saturated_px": saturated_pixels(stored, self.full_scale),
            "sha256": frame_sha256(stored, array.dtype),
            "written": time.time(),
        }
        self._append_journal(entry)
        self.done[(event.kind, event.index)] = entry
        return entry

    def _write_chunk(self, kind: str, index: int, frame: np.ndarray) -> None:
        array = self.arrays[kind]
        parts = chunk_parts(array_parts(self.record, kind), index, array.ndim - 1)
        try:
            if _raw_chunks(array):
                little = np.ascontiguousarray(frame, dtype=array.dtype.newbyteorder("<"))
                self.folder.write(parts, little.data.cast("B"))
            else:
                refuse_links(self.path / ARRAY_NAMES[kind])
                array[index] = frame
                fsync_path(self.path.joinpath(*parts))
                for depth in range(len(parts) - 1, 0, -1):
                    fsync_path(self.path.joinpath(*parts[:depth]))
        except OSError as exc:
            raise _storage_error(
                self.path.joinpath(*parts), f"write the chunk of {kind} {index}", exc
            ) from None

    def _append_journal(self, entry: dict[str, Any]) -> None:
        line = (json.dumps(entry, separators=(",", ":")) + "\n").encode("utf-8")
        try:
            self.folder.append(JOURNAL_NAME, line)
        except OSError as exc:
            raise _storage_error(
                self.path / JOURNAL_NAME,
                f"append the line of {entry['kind']} {entry['index']}",
                exc,
            ) from None

    def save_record(self, **changes: Any) -> None:
        """Update fields of the run record and replace run.json atomically."""
        self.record.update(changes)
        self.record["updated"] = now_iso()
        try:
            self.folder.write_json(RECORD_NAME, self.record)
        except OSError as exc:
            raise _storage_error(self.path / RECORD_NAME, "write the run record", exc) from None

    def begin_session(self, kind: str, firmware: dict[str, Any]) -> None:
        """Record the start of an acquisition session (`start` or `resume`) and its devices."""
        self.record["sessions"].append({"kind": kind, "started": now_iso(), "firmware": firmware})
        self.save_record(status="running", firmware=firmware)

    def end_session(self, status: str, message: str = "") -> None:
        """Record how the session ended and the run's status, and the arrays' attributes."""
        session = self.record["sessions"][-1] if self.record["sessions"] else {}
        session.update(ended=now_iso(), outcome=status, message=message, frames_done=len(self.done))
        self.save_record(status=status)
        self.save_attributes()

    def save_attributes(self) -> None:
        """Rewrite each array's Zarr attributes from the record and the frames taken so far.

        The attributes only describe what the record and journal hold, so a failed write (a full
        disk) keeps the previous zarr.json whole and warns instead of failing the run."""
        for kind in self.record["arrays"]:
            parts = (*array_parts(self.record, kind), "zarr.json")
            try:
                meta = json.loads(self.folder.read(parts))
                meta["attributes"] = array_attributes(self.record, kind, self.done)
                self.folder.write_json(parts, meta)
            except OSError as exc:
                warnings.warn(
                    f"{self.path.joinpath(*parts)}: could not update the array attributes "
                    f"({exc.strerror}); the frames, journal and run.json are intact",
                    stacklevel=2,
                )


def array_attributes(
    record: dict[str, Any], kind: str, done: dict[Slot, dict[str, Any]]
) -> dict[str, Any]:
    """The Zarr attributes of the `kind` array: pixel pitch, units, per-axis scale, and the
    gap (mm) planned for every slot with the stage reading and read-back of each frame taken."""
    binning = int(record["profile"]["camera"].get("binning", 1))
    pitch_mm = float(record["profile"]["sensor"]["pixel_pitch_mm"]) * binning
    events = sorted(
        (e for e in record["plan"]["events"] if e["kind"] == kind), key=lambda e: e["index"]
    )
    taken = [done.get((kind, int(e["index"]))) for e in events]
    return {
        "pixel_pitch_mm": pitch_mm,
        "units": {"z": "frame", "y": "mm", "x": "mm", "gap_mm": "mm", "stage_mm": "mm"},
        "scale": [1.0, pitch_mm, pitch_mm],
        "gap_mm": [float(e["gap_mm"]) for e in events],
        "stage_mm": [None if t is None else t.get("stage_mm", t["readback_mm"]) for t in taken],
        "readback_mm": [None if t is None else t["readback_mm"] for t in taken],
    }


FRAME_AXES = ("frame", "y", "x")
"""The dimension names of a run's arrays (record schema 2; schema 1 named them z, y, x)."""


def ome_metadata(record: dict[str, Any], kind: str) -> dict[str, Any]:
    """The `ome` attributes of the `kind` image group: OME-Zarr 0.5 multiscales with one
    dataset, the array "0". Axes: `frame`, the slot (a custom type with no unit: the frames are
    uniform in neither gap nor time; `gap_mm` in the array's attributes gives each slot's gap),
    then y and x (space, millimetre), scaled by the pixel pitch and translated so that the
    frame's centre, the optical axis, is at y = x = 0 (DESIGN.md §2's pixel convention)."""
    pitch_mm = float(record["profile"]["sensor"]["pixel_pitch_mm"])
    _, rows, cols = record["arrays"][kind]["shape"]
    return {
        "version": "0.5",
        "multiscales": [
            {
                "name": ARRAY_NAMES[kind].removesuffix(".zarr"),
                "axes": [
                    {"name": "frame", "type": "frame"},
                    {"name": "y", "type": "space", "unit": "millimeter"},
                    {"name": "x", "type": "space", "unit": "millimeter"},
                ],
                "datasets": [
                    {
                        "path": IMAGE_DATASET,
                        "coordinateTransformations": [
                            {"type": "scale", "scale": [1.0, pitch_mm, pitch_mm]},
                            {
                                "type": "translation",
                                "translation": [
                                    0.0,
                                    -(rows - 1) / 2 * pitch_mm,
                                    -(cols - 1) / 2 * pitch_mm,
                                ],
                            },
                        ],
                    }
                ],
            }
        ],
    }


def _journal_damage(run: Run) -> list[Damage]:
    damage = []
    for kind in ARRAY_NAMES:
        damage += run._load(kind, keep=False)[1]
    return damage


def _new_record(
    run_dir: Path,
    profile: Profile,
    plan: CheckedPlan,
    frame_shape: tuple[int, int],
    dtype: np.dtype,
) -> dict[str, Any]:
    """Create the arrays of a new run in `run_dir`; return its record."""
    counts = {"frame": len(plan.frames), "dark": len(plan.darks)}
    kinds = [kind for kind, count in counts.items() if count]
    record = {
        "schema_version": SCHEMA_VERSION,
        "software": {"name": "zcam", "version": software_version()},
        "created": now_iso(),
        "updated": now_iso(),
        "status": "created",
        "profile": profile.model_dump(mode="json"),
        "plan": {
            "settings": profile.plan.model_dump(mode="json"),
            "soft_limits_mm": list(plan.soft_limits_mm),
            "events": [event.to_json() for event in plan.events],
        },
        "arrays": {
            kind: {
                "path": "/".join((ARRAY_NAMES[kind], IMAGE_DATASET)),
                "shape": [counts[kind], *frame_shape],
                "dtype": dtype.str,
            }
            for kind in kinds
        },
        "firmware": {},
        "sessions": [],
    }
    for kind in kinds:
        image = zarr.create_group(
            store=str(run_dir / ARRAY_NAMES[kind]),
            attributes={"ome": ome_metadata(record, kind)},
        )
        image.create_array(
            IMAGE_DATASET,
            shape=(counts[kind], *frame_shape),
            chunks=(1, *frame_shape),
            dtype=dtype,
            fill_value=0,
            compressors=None,
            dimension_names=FRAME_AXES,
            attributes=array_attributes(record, kind, {}),
        )
    return record


Committed = Callable[[Event, np.ndarray, dict[str, Any]], None]
"""Told of a frame once it is on disk: its event, the frame and its journal line."""


class FrameWriter:
    """Commits frames through a `RunWriter` on one background thread, in submission order.

    `submit` returns at once (it blocks only while `depth` frames are pending). The first error
    of the thread (a full disk: `StorageError`) stops it committing: the frames queued after it
    get no journal line, and `submit`, `check` and `flush` raise that error in the caller's
    thread. `close` waits for every pending frame; call it before the run record is written.
    `committed`, when given, is called on the thread with each frame whose journal line is on
    disk, before the next frame is written (the engine's sinks, rig.engine).
    """

    def __init__(
        self, writer: RunWriter, depth: int = 4, committed: Committed | None = None
    ) -> None:
        if depth < 1:
            raise InputError(f"depth: expected ≥ 1, got {depth}")
        self.writer = writer
        self.committed = committed
        self._queue: queue.Queue[tuple[Event, np.ndarray, dict[str, Any]] | None] = queue.Queue(
            depth
        )
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._commit, name="zcam-frame-writer", daemon=True)
        self._thread.start()

    def submit(self, event: Event, frame: np.ndarray, info: dict[str, Any]) -> None:
        """Queue a frame for `RunWriter.write_frame`; raise the thread's error if it has one."""
        self.check()
        if not self._thread.is_alive():
            raise RuntimeError("frame writer: submit after close")
        self._queue.put((event, frame, info))

    def check(self) -> None:
        """Raise the error that stopped the thread, if any."""
        if self._error is not None:
            raise self._error

    def flush(self) -> None:
        """Wait until every submitted frame is committed (or dropped after an error); raise it."""
        self._queue.join()
        self.check()

    def close(self) -> None:
        """Flush, then stop the thread. Safe to call twice; raises the thread's error."""
        if self._thread.is_alive():
            self._queue.put(None)
            self._thread.join()
        self.check()

    def _commit(self) -> None:
        while True:
            item = self._queue.get()
            try:
                if item is None:
                    return
                if self._error is None:
                    entry = self.writer.write_frame(*item)
                    if self.committed is not None:
                        self.committed(item[0], item[1], entry)
            except OSError as exc:
                self._error = _storage_error(self.writer.path, "write a frame", exc)
            except BaseException as exc:
                self._error = exc
            finally:
                self._queue.task_done()
