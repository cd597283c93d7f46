"""Exclusive ownership of a stage's serial port, naming the holder (DESIGN.md §6).

One process at a time owns a port. Its ownership is a lock file, one per port, keyed by the
device's real path (`/dev/serial/by-id/…` and `/dev/ttyUSB0` are the same port), in the per-user
runtime folder: `$ZCAM_RUNTIME_DIR`, else `$XDG_RUNTIME_DIR/zcam`, else `/tmp/zcam-<uid>`. The owner holds `fcntl.flock(LOCK_EX | LOCK_NB)` on it for as long as the port is
open, and writes into it, as one JSON object, who it is: `pid`, `command` (its command line),
`started` (ISO time), `socket` (its control socket, rig.devices.service) and `service` (true for
`zcam stage PROFILE serve`, which takes requests from other commands; false for an owner that
only takes `stop`). The kernel drops a flock when its holder dies, however it dies, so a lock
file left by a killed process is simply taken over. The serial device itself is also opened
with pyserial's `exclusive=True` (rig.devices.transport), which stops other software too.

Only serial devices are owned: `port = "sim"` (an emulator inside this process) and pyserial
URLs (`loop://`) have no lock, and on Windows, where the OS opens a COM port exclusively itself,
there is no lock file and no service (POSIX only: flock and AF_UNIX). Socket paths stay under the 108-byte AF_UNIX limit: the socket is
named by a short hash of the device path, and a runtime folder too deep for that falls back to
`/tmp/zcam-<uid>`.

Other local users must not reach any of it (DESIGN.md §6a, the threat model): a runtime folder
is made mode 0700 and, made or found, used only when it is a folder (not a link) owned by this
user with no permission for group or others; any other is refused in one line (`InputError`),
since another user who made `/tmp/zcam-<uid>` first could plant links or sockets in it. Lock
files are opened without following a link (O_NOFOLLOW), made with O_EXCL, and used only when
they are plain files of this user. The control socket (rig.devices.service) checks the
credentials of the other end of every connection.
"""

from __future__ import annotations

import contextlib
import datetime
import errno
import hashlib
import json
import os
import shlex
import stat
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from zcam.config.errors import InputError
from zcam.rig.errors import PortBusy

if sys.platform != "win32":
    import fcntl

RUNTIME_ENV = "ZCAM_RUNTIME_DIR"
_LOCK_TRIES = 3
_LOCK_RETRY_S = 0.05
_RECORD_MAX_BYTES = 1 << 16
SOCKET_PATH_MAX = 107
"""AF_UNIX's sun_path holds 108 bytes, the terminating NUL included."""


def runtime_dir() -> Path:
    """The per-user folder of lock files and control sockets, made (mode 0700) if missing and
    verified private (`private_dir`)."""
    if env := os.environ.get(RUNTIME_ENV):
        return private_dir(Path(env), RUNTIME_ENV)
    if xdg := os.environ.get("XDG_RUNTIME_DIR"):
        return private_dir(Path(xdg) / "zcam", "XDG_RUNTIME_DIR")
    return private_dir(_fallback_dir(), RUNTIME_ENV)


def _fallback_dir() -> Path:
    return Path(tempfile.gettempdir()) / f"zcam-{os.getuid()}"


def private_dir(folder: Path, variable: str) -> Path:
    """`folder`, made mode 0700 when missing (its parents too), once it is verified to be a
    folder of this user, not a link, that no other user may enter; InputError otherwise,
    naming `variable` (the setting that chooses another folder)."""
    try:
        os.mkdir(folder, 0o700)
    except FileNotFoundError:
        folder.parent.mkdir(mode=0o700, parents=True, exist_ok=True)
        with contextlib.suppress(FileExistsError):
            os.mkdir(folder, 0o700)
    except FileExistsError:
        pass
    except OSError as exc:
        raise InputError(
            f"{folder}: cannot make zcam's runtime folder ({exc.strerror}); set {variable} "
            "to a folder of yours"
        ) from None
    info = os.lstat(folder)
    me = os.geteuid()
    if stat.S_ISLNK(info.st_mode):
        problem = "is a symbolic link"
    elif not stat.S_ISDIR(info.st_mode):
        problem = "is not a folder"
    elif info.st_uid != me:
        problem = f"belongs to uid {info.st_uid}, not to you (uid {me})"
    elif info.st_mode & 0o077:
        problem = f"has mode {stat.S_IMODE(info.st_mode):04o}, open to other users"
    else:
        return folder
    raise InputError(
        f"{folder}: zcam's runtime folder (port locks and control sockets) {problem}; it must "
        f"be a folder of yours with mode 0700: remove it, or set {variable} to another"
    )


def is_owned_port(port: str) -> bool:
    """Whether a port is a serial device that takes a lock (not "sim", not a URL; not on
    Windows, which opens a COM port exclusively itself)."""
    return sys.platform != "win32" and port != "sim" and "://" not in port


def port_key(port: str) -> str:
    """The port's real path (links resolved): what its lock is keyed by."""
    return os.path.realpath(port)


def _digest(port: str) -> str:
    return hashlib.sha256(port_key(port).encode()).hexdigest()[:16]


def lock_path(port: str) -> Path:
    """The lock file of a port."""
    name = port_key(port).strip("/").replace("/", "_")
    return runtime_dir() / f"{name}-{_digest(port)}.lock"


def socket_path(port: str) -> Path:
    """The control socket of a port's owner, shorter than AF_UNIX's limit."""
    path = runtime_dir() / f"{_digest(port)}.sock"
    if len(os.fsencode(path)) > SOCKET_PATH_MAX:
        path = private_dir(_fallback_dir(), RUNTIME_ENV) / f"{_digest(port)}.sock"
    return path


def command_line(argv: list[str] | None = None) -> str:
    """This process's command line as the user typed it (`zcam …` for `python -m zcam …`)."""
    argv = list(sys.argv if argv is None else argv)
    head = Path(argv[0]).name if argv else ""
    if head in ("__main__.py", "zcam", "-m", "-c") or head.startswith("python"):
        argv = ["zcam", *argv[1:]]
    return shlex.join(argv)


@dataclass(frozen=True)
class Holder:
    """Who owns a port, as its lock file says."""

    pid: int
    command: str
    started: str
    socket: str
    service: bool

    def describe(self) -> str:
        """`"zcam acquire rig.toml --out run1" (pid 1234) since 14:02`."""
        since = self.started
        with contextlib.suppress(ValueError):
            since = datetime.datetime.fromisoformat(self.started).strftime("%H:%M")
        return f'"{self.command}" (pid {self.pid}) since {since}'


def _parse_holder(text: str) -> Holder | None:
    try:
        record: Any = json.loads(text)
        return Holder(
            int(record["pid"]),
            str(record["command"]),
            str(record["started"]),
            str(record["socket"]),
            bool(record["service"]),
        )
    except (ValueError, KeyError, TypeError):
        return None


def _open_lock(path: Path, *, create: bool) -> int:
    """A descriptor of the lock file `path` (made when `create` and missing), opened without
    following a link and refused unless it is a plain file of this user."""
    flags = os.O_NOFOLLOW | os.O_CLOEXEC | os.O_NONBLOCK
    try:
        if not create:
            fd = os.open(path, os.O_RDONLY | flags)
        else:
            try:
                fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_EXCL | flags, 0o600)
            except FileExistsError:
                fd = os.open(path, os.O_RDWR | flags)
    except OSError as exc:
        if exc.errno != errno.ELOOP:
            raise
        raise InputError(f"{path}: a port lock that is a symbolic link; remove it") from None
    info = os.fstat(fd)
    if stat.S_ISREG(info.st_mode) and info.st_uid == os.geteuid():
        return fd
    os.close(fd)
    raise InputError(
        f"{path}: a port lock that is not a plain file of yours (uid {info.st_uid}); remove it"
    )


def holder(port: str) -> Holder | None:
    """The live owner of a port, or None when nobody holds its lock."""
    path = lock_path(port)
    try:
        fd = _open_lock(path, create=False)
    except FileNotFoundError:
        return None
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
        except BlockingIOError:
            return _parse_holder(os.pread(fd, _RECORD_MAX_BYTES, 0).decode("utf-8", "replace")) or (
                Holder(0, "another process (its lock file is being written)", "", "", False)
            )
        fcntl.flock(fd, fcntl.LOCK_UN)
        return None
    finally:
        os.close(fd)


class PortLock:
    """The ownership of one port: `acquire` takes it (or raises PortBusy naming the holder),
    `release` gives it back. Used as a context manager too."""

    def __init__(self, port: str, *, service: bool = False) -> None:
        self.port = port
        self.service = service
        self.socket = socket_path(port)
        self._fd: int | None = None

    @property
    def held(self) -> bool:
        """True between `acquire` and `release`."""
        return self._fd is not None

    def acquire(self) -> None:
        """Take the port's lock and write who holds it; PortBusy when another process does."""
        fd = _open_lock(lock_path(self.port), create=True)
        for tries_left in range(_LOCK_TRIES - 1, -1, -1):
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except BlockingIOError:
                owner = holder(self.port)
                if owner is None and tries_left:
                    time.sleep(_LOCK_RETRY_S)  # a reader's brief shared lock (`holder`)
                    continue
                os.close(fd)
                raise PortBusy(
                    self.port, owner.describe() if owner else "another process"
                ) from None
        record = {
            "pid": os.getpid(),
            "command": command_line(),
            "started": datetime.datetime.now().astimezone().isoformat(timespec="seconds"),
            "socket": str(self.socket),
            "service": self.service,
            "port": self.port,
        }
        os.ftruncate(fd, 0)
        os.pwrite(fd, json.dumps(record).encode(), 0)
        os.fsync(fd)
        self._fd = fd

    def release(self) -> None:
        """Give the port back (the lock file stays, unlocked, for the next owner). Safe twice."""
        fd, self._fd = self._fd, None
        if fd is not None:
            with contextlib.suppress(OSError):
                os.ftruncate(fd, 0)
            os.close(fd)

    def __enter__(self) -> PortLock:
        self.acquire()
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()
