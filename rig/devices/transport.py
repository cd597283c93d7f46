"""The serial port, owned by composition: protocol drivers talk through a `SerialTransport`.

The transport moves bytes and lines and nothing else: it opens the port (a device path, or any
pyserial URL such as `loop://`), writes raw bytes or a line, reads one line against a deadline
and flushes stale input. A device path is opened with pyserial's `exclusive=True`, so a second
program cannot open it meanwhile (rig.devices.ownership names the holder first). Lines are ASCII; the end-of-line (`\\r`, `\\n` or both) is stripped.
Protocol logic (GRBL, Zaber) sits above it and never touches pyserial, which is what lets the
same driver talk to an emulator's pty or to a USB adapter.

One re-entrant lock exists per port name, shared by every transport on that port: a driver
holds `transport.lock` for a whole request/reply exchange. Raw writes are serialized by a second,
short-held lock, so a real-time byte (GRBL's feed hold) can go out while another thread waits
for a reply. A closed port, a vanished device or an I/O error raises `TransportClosed`.
"""

from __future__ import annotations

import sys
import threading
import time

import serial

if sys.platform == "win32":  # Windows has no termios: only pyserial's and the OS's errors
    PORT_ERRORS = (serial.SerialException, OSError)
else:  # POSIX: pyserial's termios calls raise termios.error (not OSError) once a device is gone
    from termios import error as _termios_error

    PORT_ERRORS = (serial.SerialException, OSError, _termios_error)

_REGISTRY_LOCK = threading.Lock()
_PORT_LOCKS: dict[str, threading.RLock] = {}


def port_lock(port: str) -> threading.RLock:
    """The one exchange lock of a port."""
    with _REGISTRY_LOCK:
        return _PORT_LOCKS.setdefault(port, threading.RLock())


class TransportClosed(ConnectionError):
    """The port is closed, or the device behind it went away."""


class SerialTransport:
    """Line-oriented access to one serial port."""

    def __init__(self, port: str, baudrate: int = 115200, eol: bytes = b"\n") -> None:
        self.port = port
        self.baudrate = baudrate
        self.eol = eol
        self.lock = port_lock(port)
        self._write_lock = threading.Lock()
        self._serial: serial.SerialBase | None = None
        self._buffer = bytearray()

    @property
    def is_open(self) -> bool:
        """True between `open` and `close`."""
        return self._serial is not None and self._serial.is_open

    def open(self) -> None:
        """Open the port (8N1, no flow control); a device path exclusively (TIOCEXCL and
        flock: another program cannot open it while this one has it)."""
        exclusive = {} if "://" in self.port else {"exclusive": True}
        try:
            self._serial = serial.serial_for_url(
                self.port, baudrate=self.baudrate, timeout=0.0, **exclusive
            )
        except (*PORT_ERRORS, ValueError) as exc:
            raise TransportClosed(f"{self.port}: cannot open ({exc})") from exc
        self._buffer.clear()

    def close(self) -> None:
        """Close the port; safe to call twice."""
        port, self._serial = self._serial, None
        if port is not None:
            try:
                port.close()
            except PORT_ERRORS:
                pass

    def _port(self) -> serial.SerialBase:
        if self._serial is None or not self._serial.is_open:
            raise TransportClosed(f"{self.port}: port is not open")
        return self._serial

    def write(self, data: bytes) -> None:
        """Write raw bytes and wait until they have left the buffer."""
        port = self._port()
        with self._write_lock:
            try:
                port.write(data)
                port.flush()
            except PORT_ERRORS as exc:
                raise TransportClosed(f"{self.port}: write failed ({exc})") from exc

    def write_line(self, text: str) -> None:
        """Write one line of ASCII text followed by the end-of-line."""
        self.write(text.encode("ascii") + self.eol)

    def flush_input(self) -> bytes:
        """Drop everything received but not yet read; return it (for logging)."""
        port = self._port()
        try:
            pending = bytes(self._buffer) + port.read(port.in_waiting)
        except PORT_ERRORS as exc:
            raise TransportClosed(f"{self.port}: read failed ({exc})") from exc
        self._buffer.clear()
        return pending

    def read_line(self, timeout_s: float) -> str | None:
        """The next non-empty line, or None when none is complete within `timeout_s`."""
        deadline = time.monotonic() + max(0.0, timeout_s)
        while True:
            line = self._pop_line()
            if line is not None:
                return line
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return None
            self._fill(remaining)

    def _pop_line(self) -> str | None:
        while True:
            ends = [i for i in (self._buffer.find(b"\n"), self._buffer.find(b"\r")) if i >= 0]
            if not ends:
                return None
            end = min(ends)
            raw = bytes(self._buffer[:end])
            del self._buffer[: end + 1]
            if raw.strip():
                return raw.decode("ascii", errors="replace").strip()

    def _fill(self, timeout_s: float) -> None:
        port = self._port()
        try:
            port.timeout = timeout_s
            first = port.read(1)
            if first:
                self._buffer += first + port.read(port.in_waiting)
        except (*PORT_ERRORS, TypeError) as exc:
            raise TransportClosed(f"{self.port}: read failed ({exc})") from exc
