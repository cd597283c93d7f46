"""The on-disk cache of 3D kernels: where it is, how big it may grow, and what it holds.

Kernels are .npy files named by a key of everything they depend on (`zcam.recon.kernel`);
beside them, .npz files hold the top eigenpairs of an operator's AᵀA (the deflated FISTA step's
Lanczos setup, `zcam.recon.operator.LinearOperator.top_eigenpairs`), named by a digest of what
the operator computes. The folder is `$ZCAM_CACHE_DIR/kernels`, or `~/.cache/zcam/kernels`
without the variable. The cache holds at most `$ZCAM_CACHE_MAX_MB` megabytes (default
`DEFAULT_MAX_MB`): after each new entry the least recently used ones (by modification time,
refreshed on every load) are removed until it fits, and an entry larger than the whole cap is
not kept at all. Files are written beside their final name and renamed into place, so a reader
never sees half of one. `zcam cache info|clear` shows and empties it."""

from __future__ import annotations

import os
import tempfile
import zipfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np

from zcam.config.errors import InputError

DEFAULT_MAX_MB = 2048.0
PATTERNS = ("kernel-*.npy", "eigen-*.npz")


def default_cache_dir() -> Path:
    """$ZCAM_CACHE_DIR/kernels, or ~/.cache/zcam/kernels when the variable is unset."""
    root = os.environ.get("ZCAM_CACHE_DIR")
    base = Path(root) if root else Path.home() / ".cache" / "zcam"
    return base / "kernels"


def max_cache_bytes() -> int:
    """The cache's cap in bytes, from $ZCAM_CACHE_MAX_MB (megabytes, ≥ 0)."""
    text = os.environ.get("ZCAM_CACHE_MAX_MB")
    if text is None:
        return int(DEFAULT_MAX_MB * 1e6)
    try:
        megabytes = float(text)
    except ValueError:
        megabytes = -1.0
    if not (megabytes >= 0 and np.isfinite(megabytes)):
        raise InputError(f"ZCAM_CACHE_MAX_MB: expected a size in MB ≥ 0, got {text!r}")
    return int(megabytes * 1e6)


@dataclass(frozen=True)
class CacheInfo:
    """What the cache folder holds: its entries (kernels and eigenpairs), their total size, and
    the cap."""

    folder: Path
    files: int
    total_bytes: int
    max_bytes: int
    eigenpair_sets: int = 0
    """How many of the `files` are eigenpair sets (the rest are kernels)."""

    @property
    def kernels(self) -> int:
        return self.files - self.eigenpair_sets


def _entries(folder: Path) -> list[tuple[float, int, Path]]:
    """(mtime, size, path) of every entry in `folder`, least recently used first."""
    entries = []
    for path in (path for pattern in PATTERNS for path in folder.glob(pattern)):
        try:
            status = path.stat()
        except FileNotFoundError:
            continue
        entries.append((status.st_mtime, status.st_size, path))
    return sorted(entries)


def cache_info(folder: Path | None = None) -> CacheInfo:
    """The cache's contents and cap."""
    folder = default_cache_dir() if folder is None else folder
    entries = _entries(folder) if folder.is_dir() else []
    eigenpair_sets = sum(path.suffix == ".npz" for _, _, path in entries)
    total_bytes = sum(size for _, size, _ in entries)
    return CacheInfo(folder, len(entries), total_bytes, max_cache_bytes(), eigenpair_sets)


def clear_cache(folder: Path | None = None) -> int:
    """Remove every cached kernel and eigenpair set; return how many files were removed."""
    folder = default_cache_dir() if folder is None else folder
    removed = 0
    for _, _, path in _entries(folder) if folder.is_dir() else []:
        path.unlink(missing_ok=True)
        removed += 1
    return removed


def load(path: Path, shape: tuple[int, ...]) -> np.ndarray | None:
    """The cached kernel at `path` when it is whole and of `shape` (float32); marks it used."""
    try:
        values = np.load(path, allow_pickle=False)
    except (OSError, ValueError):
        return None
    if values.shape != shape or values.dtype != np.float32:
        return None
    os.utime(path)
    return values


def _evict(folder: Path, max_bytes: int) -> None:
    entries = _entries(folder)
    total = sum(size for _, size, _ in entries)
    for _, size, path in entries:
        if total <= max_bytes:
            break
        path.unlink(missing_ok=True)
        total -= size


def load_arrays(
    path: Path, expected: dict[str, tuple[tuple[int, ...], str]]
) -> dict[str, np.ndarray] | None:
    """The arrays of the cached .npz at `path` when it holds exactly `expected` (name → shape,
    dtype); marks it used."""
    try:
        with np.load(path, allow_pickle=False) as stored:
            arrays = {name: stored[name] for name in stored.files}
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile):
        return None
    found = {name: (array.shape, array.dtype.str) for name, array in arrays.items()}
    if found != {name: (shape, np.dtype(dtype).str) for name, (shape, dtype) in expected.items()}:
        return None
    os.utime(path)
    return arrays


def save(path: Path, values: np.ndarray) -> bool:
    """Keep `values` at `path` (.npy) within the cap (oldest entries go first); False if too
    large."""
    return _keep(path, values.nbytes, lambda stream: np.save(stream, values, allow_pickle=False))


def save_arrays(path: Path, arrays: dict[str, np.ndarray]) -> bool:
    """Keep `arrays` at `path` (.npz, uncompressed) within the cap; False if too large."""
    size = sum(array.nbytes for array in arrays.values())
    named: dict[str, Any] = dict(arrays)
    return _keep(path, size, lambda stream: np.savez(stream, **named))


def _keep(path: Path, size_bytes: int, write: Callable[[BinaryIO], object]) -> bool:
    max_bytes = max_cache_bytes()
    if size_bytes > max_bytes:
        return False
    path.parent.mkdir(parents=True, exist_ok=True)
    _evict(path.parent, max_bytes - size_bytes)
    handle, temporary = tempfile.mkstemp(dir=path.parent, suffix=path.suffix + ".part")
    try:
        with os.fdopen(handle, "wb") as stream:
            write(stream)
        os.replace(temporary, path)
    except BaseException:
        Path(temporary).unlink(missing_ok=True)
        raise
    return True
