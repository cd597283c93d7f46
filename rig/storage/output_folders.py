"""Output folders that appear whole: checked before the work, built beside, swapped in.

Every command that writes a folder (`zcam reconstruct --out`, a sweep's `--out`,
`zcam calibrate --report`) checks it before any work with `check_output_folder`: its parent
must exist, it must not be a file, an existing folder is refused unless the caller replaces
it (`overwrite`) or continues it (`resume`), and a file must be makeable where it goes
(`check_writable`, also used for the files that `calibrate`, `export` and `import` write: a
read-only file system is refused before the work, not met as a raw OSError after it). The refusal is one line that names the option and
the path (`--out vol: already exists; …`).

The folder is then built under a hidden temporary sibling (`staging_folder`) and moved into
place by `move_into_place`: a new folder by one rename; an existing one (`overwrite`) is renamed
aside, the new one renamed in and only then the old one deleted, so a failure or an interrupt at
any point before leaves the old folder as it was.

A hidden folder under construction is named for the process that builds it,
`.NAME.new-<host>-<pid>-<random>` (`staging_name`), so that one left by a killed process (a
start or a sweep's worker, SIGKILLed) is recognised and removed the next time a folder of that
name is built (`remove_stale_staging`): its host is this one and its process is gone. A folder
renamed aside by an `--overwrite` that was killed is left alone: it may be the only copy of the
old folder.
"""

from __future__ import annotations

import logging
import os
import re
import secrets
import shutil
import socket
import tempfile
from collections.abc import Callable
from pathlib import Path

from zcam.config.errors import InputError

log = logging.getLogger(__name__)

STAGING_MARK = ".new-"
_HOST = re.sub(r"[^A-Za-z0-9_]", "_", socket.gethostname())[:40] or "host"
_TAGGED = re.compile(r"(?P<host>[A-Za-z0-9_]+)-(?P<pid>\d+)-[A-Za-z0-9_]+")


def _parent(folder: Path) -> Path:
    return folder.parent if str(folder.parent) else Path(".")


def check_output_folder(
    folder: str | Path,
    *,
    option: str = "--out",
    overwrite: bool = False,
    resume: bool = False,
) -> Path:
    """Refuse an output folder that cannot be written, before any work.

    `option` names it in the message: a command-line option (`--out`, `--report`), or the
    Python argument (`out`); `overwrite` allows an existing folder to be replaced, `resume` one
    to be continued.
    """
    folder = Path(folder)
    if folder.exists() and not folder.is_dir():
        raise InputError(f"{option} {folder}: expected a folder, got a file")
    if not _parent(folder).is_dir():
        raise InputError(f"{option} {folder}: the folder {_parent(folder)} does not exist")
    if folder.exists() and not (overwrite or resume):
        replace = "add --overwrite" if option.startswith("--") else "pass overwrite=True"
        raise InputError(
            f"{option} {folder}: already exists; choose another folder or {replace} to replace it"
        )
    check_writable(folder if resume and folder.is_dir() else _parent(folder), f"{option} {folder}")
    return folder


def check_writable(folder: Path, what: str) -> None:
    """Refuse, in one line naming `what`, a folder in which no file can be made (a read-only
    file system, no permission): tried for real, with a hidden file made and removed."""
    probe = Path(folder) / f".zcam-probe-{os.getpid()}-{secrets.token_hex(4)}"
    try:
        os.close(os.open(probe, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW, 0o600))
        os.unlink(probe)
    except OSError as exc:
        raise InputError(f"{what}: cannot write in {folder} ({exc.strerror})") from None


def staging_name(folder: Path, tag: str | None = None) -> str:
    """The name of a hidden sibling of `folder` that this process builds it in."""
    return f".{folder.name}{STAGING_MARK}{_HOST}-{os.getpid()}-{tag or secrets.token_hex(4)}"


def _process_gone(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    except PermissionError:  # alive, another user's
        pass
    return False


def left_by_dead_process(name: str, folder: Path) -> bool:
    """Whether `name` is a staging folder of `folder` (`staging_name`) whose process, on this
    host, is gone."""
    prefix = f".{folder.name}{STAGING_MARK}"
    tagged = _TAGGED.fullmatch(name[len(prefix) :]) if name.startswith(prefix) else None
    return bool(tagged and tagged["host"] == _HOST and _process_gone(int(tagged["pid"])))


def remove_stale_staging(folder: Path, keep: Callable[[Path], bool] = lambda _: False) -> None:
    """Remove the staging folders of `folder` left by processes that are gone (unless `keep`)."""
    parent = _parent(folder)
    try:
        names = [entry.name for entry in os.scandir(parent)]
    except OSError:
        return
    for name in names:
        candidate = parent / name
        if left_by_dead_process(name, folder) and not candidate.is_symlink():
            if candidate.is_dir() and not keep(candidate):
                log.info("removing %s, left by a process that was killed", candidate)
                shutil.rmtree(candidate, ignore_errors=True)


def staging_folder(folder: Path) -> Path:
    """A new hidden folder beside `folder`, to build it in (stale ones of killed processes are
    removed first)."""
    remove_stale_staging(folder)
    while True:
        staging = _parent(folder) / staging_name(folder)
        try:
            os.mkdir(staging, 0o700)
        except FileExistsError:
            continue
        return staging


def move_into_place(staging: Path, folder: Path, *, overwrite: bool = False) -> None:
    """Move the complete `staging` to `folder`, replacing an existing one only if `overwrite`.

    The old folder is renamed aside first and deleted only once the new one is in place; if
    the new one cannot be moved in, the old one is put back.
    """
    if not folder.exists():
        os.rename(staging, folder)
        return
    if not overwrite:
        raise InputError(f"{folder}: appeared while it was being written; it is left as it was")
    aside = Path(tempfile.mkdtemp(prefix=f".{folder.name}.old.", dir=_parent(folder)))
    old = aside / folder.name
    os.rename(folder, old)
    try:
        os.rename(staging, folder)
    except BaseException:
        os.rename(old, folder)
        shutil.rmtree(aside, ignore_errors=True)
        raise
    shutil.rmtree(aside, ignore_errors=True)
