"""Files inside a run folder, opened so that nothing escapes it (DESIGN.md §5).

A run folder's members (run.json, journal.jsonl, truth.json, .lock, the Zarr arrays and their
chunk files) are plain files and folders. `Folder` opens every member component by component
beneath the run folder's own file descriptor with O_NOFOLLOW, so a symbolic link planted in the
folder is refused instead of followed: a write through it would land outside the folder, a read
would take someone else's file for a frame. The run folder itself may be a link. `refuse_links`
walks a whole folder before it is read or resumed and refuses any member that is a link or not
a plain file or folder (a FIFO named journal.jsonl would block a reader forever).

Nothing is written through a hard link either: a member linked from elsewhere (`cp -al RUN
SNAPSHOT` links every file of both) is never changed in place. `write` replaces an existing
member (a new file, fsync'd, renamed over it), and a member that `append`, `truncate` or `lock`
would change in place is first replaced by a copy of itself when its link count is above 1, so
resuming a snapshot leaves the run it was linked from as it was.

Writes are complete or they fail: `write_all` loops over short writes and raises `ShortWrite`
(an OSError that says how many bytes went out) when the disk takes no more. An appended line
that fails part-way is cut off again, so a journal never keeps half a line it reported as
failed. JSON records are replaced atomically: a fresh temporary sibling (O_EXCL), fsync'd,
renamed over the old file, and the folder fsync'd.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import json
import os
import stat
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from zcam.config.errors import InputError

LOCK_NAME = ".lock"
_DIR_FLAGS = os.O_RDONLY | os.O_DIRECTORY | os.O_NOFOLLOW | os.O_CLOEXEC
_LOCK_TRIES = 5
_LOCK_RETRY_S = 0.02


class ShortWrite(OSError):
    """A write that could not put all its bytes on disk."""


def link_refused(path: Path, root: Path) -> InputError:
    """The refusal of a run folder member that is a symbolic link."""
    return InputError(
        f"{path}: a symbolic link; a run folder's members must be plain files and folders "
        f"(a link would let zcam read or write outside {root})"
    )


def refuse_links(root: Path) -> None:
    """Refuse a folder with a member that is a link or neither a plain file nor a folder."""
    root = Path(root)
    for folder, dirs, files in os.walk(root):
        for name in (*dirs, *files):
            path = Path(folder, name)
            mode = os.lstat(path).st_mode
            if stat.S_ISLNK(mode):
                raise link_refused(path, root)
            if not (stat.S_ISREG(mode) or stat.S_ISDIR(mode)):
                raise InputError(
                    f"{path}: expected a plain file or folder in a run folder, got a special file"
                )


def write_all(fd: int, data: bytes | memoryview) -> None:
    """Write every byte of `data` to `fd`, or raise `ShortWrite` saying how far it got."""
    view = memoryview(data).cast("B")
    total, done = len(view), 0
    while done < total:
        try:
            written = os.write(fd, view[done:])
        except OSError as exc:
            raise ShortWrite(exc.errno, f"{exc.strerror} (wrote {done} of {total} bytes)") from exc
        if written <= 0:
            raise ShortWrite(errno.EIO, f"write made no progress (wrote {done} of {total} bytes)")
        done += written


class Folder:
    """An open run folder: members are reached beneath its descriptor, never through a link."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self.fd = os.open(self.path, os.O_RDONLY | os.O_DIRECTORY | os.O_CLOEXEC)
        self._lock_fd = -1

    def close(self) -> None:
        """Release the lock (if held) and the folder. Safe to call twice."""
        if self._lock_fd >= 0:
            os.close(self._lock_fd)
            self._lock_fd = -1
        if self.fd >= 0:
            os.close(self.fd)
            self.fd = -1

    def __enter__(self) -> Folder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _refuse(self, parts: Sequence[str], exc: OSError) -> InputError | OSError:
        """The error for a failed open of `parts`: a link or a non-folder is the user's input."""
        path = self.path.joinpath(*parts)
        if exc.errno in (errno.ELOOP, errno.ENOTDIR, errno.EMLINK):
            if path.is_symlink():
                return link_refused(path, self.path)
            return InputError(f"{path}: expected a folder of the run, got a file")
        return exc

    def _folder(self, parts: Sequence[str], make: bool) -> int:
        """A descriptor of the folder `parts` beneath this one (created when `make`)."""
        fd = os.dup(self.fd)
        try:
            for depth, part in enumerate(parts):
                try:
                    child = os.open(part, _DIR_FLAGS, dir_fd=fd)
                except FileNotFoundError:
                    if not make:
                        raise
                    with contextlib.suppress(FileExistsError):
                        os.mkdir(part, 0o755, dir_fd=fd)
                        os.fsync(fd)
                    child = os.open(part, _DIR_FLAGS, dir_fd=fd)
                except OSError as exc:
                    raise self._refuse(parts[: depth + 1], exc) from None
                os.close(fd)
                fd = child
        except BaseException:
            os.close(fd)
            raise
        return fd

    def _open(self, parts: Sequence[str], flags: int, make: bool = False) -> tuple[int, int]:
        """(descriptor of the member, descriptor of its folder); the caller closes both."""
        folder = self._folder(parts[:-1], make)
        try:
            # O_NONBLOCK: a FIFO planted as a member must not block the open (it is refused below).
            flags |= os.O_NOFOLLOW | os.O_CLOEXEC | os.O_NONBLOCK
            fd = os.open(parts[-1], flags, 0o644, dir_fd=folder)
        except OSError as exc:
            os.close(folder)
            if exc.errno == errno.ELOOP:
                raise link_refused(self.path.joinpath(*parts), self.path) from None
            raise
        try:
            if not stat.S_ISREG(os.fstat(fd).st_mode):
                raise InputError(
                    f"{self.path.joinpath(*parts)}: expected a plain file of the run, got "
                    "something else"
                )
        except BaseException:
            os.close(fd)
            os.close(folder)
            raise
        return fd, folder

    def exists(self, parts: Sequence[str]) -> bool:
        """Whether the member exists (a link counts as present, and is refused on opening)."""
        try:
            folder = self._folder(parts[:-1], make=False)
        except FileNotFoundError:
            return False
        try:
            os.stat(parts[-1], dir_fd=folder, follow_symlinks=False)
        except FileNotFoundError:
            return False
        finally:
            os.close(folder)
        return True

    def read(self, parts: Sequence[str]) -> bytes:
        """The whole member (FileNotFoundError when it is absent)."""
        fd, folder = self._open(parts, os.O_RDONLY)
        try:
            chunks = []
            while block := os.read(fd, 1 << 20):
                chunks.append(block)
            return b"".join(chunks)
        finally:
            os.close(fd)
            os.close(folder)

    def read_into(self, parts: Sequence[str], buffer: memoryview) -> tuple[int, bool]:
        """Fill `buffer` from the member: (bytes read, whether the member holds more)."""
        fd, folder = self._open(parts, os.O_RDONLY)
        try:
            view = buffer.cast("B")
            done = 0
            while done < len(view):
                count = os.readv(fd, [view[done:]])
                if count == 0:
                    break
                done += count
            return done, bool(os.read(fd, 1))
        finally:
            os.close(fd)
            os.close(folder)

    def write(self, parts: Sequence[str], data: bytes | memoryview) -> None:
        """Create the member with `data`, or replace an existing one (never writing into it:
        it may be linked from elsewhere), fsync'd with any folder it created."""
        try:
            fd, folder = self._open(parts, os.O_WRONLY | os.O_CREAT | os.O_EXCL, make=True)
        except FileExistsError:
            self._replace(parts, data)
            return
        try:
            write_all(fd, data)
            os.fsync(fd)
            os.fsync(folder)
        finally:
            os.close(fd)
            os.close(folder)

    def _replace(
        self, parts: Sequence[str], data: bytes | memoryview, tmp: str | None = None
    ) -> None:
        """Replace the member with a new file holding `data` (fsync'd, renamed over it), written
        first as `tmp` beside it (a name of its own unless given; a given one left by an earlier
        crash is removed first)."""
        folder = self._folder(parts[:-1], make=False)
        try:
            if tmp is None:
                tmp = f".{parts[-1]}.{os.getpid()}-{time.monotonic_ns()}.tmp"
            else:
                with contextlib.suppress(FileNotFoundError):
                    os.unlink(tmp, dir_fd=folder)
            fd = os.open(
                tmp,
                os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW | os.O_CLOEXEC,
                0o644,
                dir_fd=folder,
            )
            try:
                try:
                    write_all(fd, data)
                    os.fsync(fd)
                finally:
                    os.close(fd)
                os.replace(tmp, parts[-1], src_dir_fd=folder, dst_dir_fd=folder)
            except BaseException:
                with contextlib.suppress(OSError):
                    os.unlink(tmp, dir_fd=folder)
                raise
            os.fsync(folder)
        finally:
            os.close(folder)

    def _unlinked(self, parts: Sequence[str], fd: int, folder: int, flags: int) -> tuple[int, int]:
        """(fd, folder) of the member opened with `flags`, made its own file first when it is
        linked from elsewhere (a link count above 1): replaced by a copy of itself."""
        if os.fstat(fd).st_nlink <= 1:
            return fd, folder
        os.close(fd)
        os.close(folder)
        self._replace(parts, self.read(parts))
        return self._open(parts, flags)

    def append(self, name: str, line: bytes) -> None:
        """Append `line` whole and fsync it; on failure cut the file back to where it was."""
        flags = os.O_WRONLY | os.O_APPEND | os.O_CREAT
        fd, folder = self._unlinked((name,), *self._open((name,), flags), flags)
        try:
            start = os.fstat(fd).st_size
            try:
                write_all(fd, line)
                os.fsync(fd)
            except OSError:
                with contextlib.suppress(OSError):
                    os.ftruncate(fd, start)
                    os.fsync(fd)
                raise
            if start == 0:
                os.fsync(folder)
        finally:
            os.close(fd)
            os.close(folder)

    def truncate(self, name: str, size: int) -> None:
        """Cut the member back to `size` bytes, fsync'd."""
        fd, folder = self._unlinked((name,), *self._open((name,), os.O_WRONLY), os.O_WRONLY)
        try:
            os.ftruncate(fd, size)
            os.fsync(fd)
        finally:
            os.close(fd)
            os.close(folder)

    def write_json(self, name: str | Sequence[str], data: dict[str, Any]) -> None:
        """Replace the member `name` (a name, or the parts of a path beneath the folder)
        atomically with `data` as JSON (see the module docstring)."""
        parts = (name,) if isinstance(name, str) else tuple(name)
        text = (json.dumps(data, indent=2) + "\n").encode("utf-8")
        self._replace(parts, text, tmp=f".{parts[-1]}.tmp")

    def lock(self) -> None:
        """Take the folder's exclusive lock (held until `close`); refuse a folder in use."""
        flags = os.O_RDWR | os.O_CREAT
        fd, folder = self._unlinked((LOCK_NAME,), *self._open((LOCK_NAME,), flags), flags)
        os.close(folder)
        for attempt in range(_LOCK_TRIES):
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except BlockingIOError:
                if attempt == _LOCK_TRIES - 1:
                    os.close(fd)
                    raise InputError(
                        f"{self.path}: another zcam process is writing this run"
                    ) from None
                time.sleep(_LOCK_RETRY_S)  # a reader's probe holds it for microseconds
        self._lock_fd = fd


def lock_held(root: Path) -> bool:
    """Whether some process holds the folder's lock (is writing the run) right now."""
    try:
        fd = os.open(
            Path(root) / LOCK_NAME, os.O_RDONLY | os.O_NOFOLLOW | os.O_CLOEXEC | os.O_NONBLOCK
        )
    except OSError:
        return False
    try:
        fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
    except BlockingIOError:
        return True
    finally:
        os.close(fd)
    return False
