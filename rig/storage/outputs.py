"""Output folders that appear whole: checked before the work, built beside, swapped in.

Every command that writes a folder (`zcam reconstruct --out`, a sweep's `--out`,
`zcam calibrate --report`) checks it before any work with `check_output_folder`: its parent
must exist, it must not be a file, and an existing folder is refused unless the caller replaces
it (`overwrite`) or continues it (`resume`). The refusal is one line that names the option and
the path (`--out vol: already exists; …`).

The folder is then built under a hidden temporary sibling (`staging_folder`) and moved into
place by `move_into_place`: a new folder by one rename; an existing one (`overwrite`) is renamed
aside, the new one renamed in and only then the old one deleted, so a failure or an interrupt at
any point before leaves the old folder as it was.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from pathlib import Path

from zcam.config.errors import InputError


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
    return folder


def staging_folder(folder: Path) -> Path:
    """A new hidden folder beside `folder`, to build it in."""
    return Path(tempfile.mkdtemp(prefix=f".{folder.name}.", dir=_parent(folder)))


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
