"""Exclusive ownership of a stage's serial port, naming the holder (DESIGN.md §6).

One process at a time owns a port. Its ownership is a lock file, one per port, keyed by the
device's real path (`/dev/serial/by-id/…` and `/dev/ttyUSB0` are the same port), in the per-user
runtime folder: `$ZCAM_RUNTIME_DIR`, else `$XDG_RUNTIME_DIR/zcam`, else `/tmp/zcam-<uid>` (made
mode 0700). The owner holds `fcntl.flock(LOCK_EX | LOCK_NB)` on it for as long as the port is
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
"""

from __future__ import annotations

import contextlib
import datetime
import hashlib
import json
import os
import shlex
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from zcam.rig.errors import PortBusy

if sys.platform != "win32":
    import fcntl

RUNTIME_ENV = "ZCAM_RUNTIME_DIR"
_LOCK_TRIES = 3
_LOCK_RETRY_S = 0.05
SOCKET_PATH_MAX = 107
"""AF_UNIX's sun_path holds 108 bytes, the terminating NUL included."""


def runtime_dir() -> Path:
    """The per-user folder of lock files and control sockets (made, mode 0700, if missing)."""
    if env := os.environ.get(RUNTIME_ENV):
        folder = Path(env)
    elif xdg := os.environ.get("XDG_RUNTIME_DIR"):
        folder = Path(xdg) / "zcam"
    else:
        folder = _fallback_dir()
    folder.mkdir(mode=0o700, parents=True, exist_ok=True)
    return folder


def _fallback_dir() -> Path:
    return Path(tempfile.gettempdir()) / f"zcam-{os.getuid()}"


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
        fallback = _fallback_dir()
        fallback.mkdir(mode=0o700, parents=True, exist_ok=True)
        path = fallback / f"{_digest(port)}.sock"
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


def holder(port: str) -> Holder | None:
    """The live owner of a port, or None when nobody holds its lock."""
    path = lock_path(port)
    try:
        fd = os.open(path, os.O_RDONLY)
    except FileNotFoundError:
        return None
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
        except BlockingIOError:
            return _parse_holder(Path(path).read_text(encoding="utf-8")) or Holder(
                0, "another process (its lock file is being written)", "", "", False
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
        path = lock_path(self.port)
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o600)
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
