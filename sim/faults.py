"""Faults injected into a controller emulator (GRBL or Zaber), one dataclass for both.

Commands are counted from 1 as complete received lines; real-time bytes (GRBL `?`, `!`, `~`,
0x18, 0x85) are not commands. Each field is off by default (None or 0):

- `drop_reply_to=N`: every line of the reply to command N is never sent (the command itself
  still executes), so a driver waiting for it times out.
- `corrupt_reply_to=N`: one byte of the first reply line to command N is altered (XOR 0x01):
  the byte at index `corrupt_byte` of the line's text (default 0, the first: `ok` becomes `nk`,
  `@01 ...` becomes `A01 ...`; negative counts back from the end of the text, before the line
  ending, so -1 alters the last digit of `@01 1 OK IDLE -- 1000`; clamped to the text).
- `reply_delay_s=X`: every byte the emulator sends leaves X wall-clock seconds late (not scaled
  by `time_scale`); order is kept.
- `stall_on_move=N`: the Nth motion command stalls after `stall_fraction` of its distance: the
  carriage and the reported position stop there. GRBL raises ALARM:1 (a stall detector wired to
  the limit input, as with sensorless drivers); Zaber stops and sets the FS warning.
- `reset_at=N`: the controller power-cycles on receiving command N, which is discarded: its
  position reads 0 again while the carriage stays put. GRBL prints its banner mid-session (and
  its alarm lock if homing is enabled); Zaber sets WR (no reference).
- `reset_before=N`: the controller power-cycles just before command N arrives, then receives
  N whole after its boot and executes it: a reset a moment before a line was sent (a brown-out,
  a DTR toggle), which the sender learns only from the banner that its reply follows. GRBL with
  `$22=0` then runs a motion line from its new zero; with `$22=1` it answers error:9. A Zaber
  sets WR and runs it.
- `disconnect_after=N`: the cable is pulled right after the reply to command N: nothing received
  later is acted on and nothing more is sent; once the driver has read that reply the pty
  master closes, so its next read or write fails. `replug()` on the emulator plugs it back in
  (a new port). A GRBL board loses its power with the cable (motion halts); a Zaber does not.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import TYPE_CHECKING

from zcam.config.errors import InputError

if TYPE_CHECKING:
    from zcam.config.sim import StageFaults


def _check_index(name: str, value: int | None) -> None:
    if value is not None and (isinstance(value, bool) or not isinstance(value, int) or value < 1):
        raise InputError(f"Faults.{name}: expected a command number >= 1 or None, got {value!r}")


@dataclass(frozen=True)
class Faults:
    """Which faults to inject; see the module docstring for each."""

    drop_reply_to: int | None = None
    corrupt_reply_to: int | None = None
    corrupt_byte: int = 0
    reply_delay_s: float = 0.0
    stall_on_move: int | None = None
    stall_fraction: float = 0.5
    reset_at: int | None = None
    reset_before: int | None = None
    disconnect_after: int | None = None

    def __post_init__(self) -> None:
        for name in (
            "drop_reply_to",
            "corrupt_reply_to",
            "stall_on_move",
            "reset_at",
            "reset_before",
            "disconnect_after",
        ):
            _check_index(name, getattr(self, name))
        if isinstance(self.corrupt_byte, bool) or not isinstance(self.corrupt_byte, int):
            raise InputError(f"Faults.corrupt_byte: expected an integer, got {self.corrupt_byte!r}")
        if not 0.0 <= self.reply_delay_s < math.inf:
            raise InputError(
                f"Faults.reply_delay_s: expected a finite number >= 0, got {self.reply_delay_s}"
            )
        if not 0.0 < self.stall_fraction < 1.0:
            raise InputError(
                f"Faults.stall_fraction: expected in (0, 1), got {self.stall_fraction}"
            )


def faults_from_settings(settings: StageFaults) -> Faults:
    """The `Faults` a profile's `[sim.stage_faults]` block asks for (same field names)."""
    return Faults(**{field.name: getattr(settings, field.name) for field in fields(Faults)})


class FaultState:
    """Applies `Faults` to a stream of replies; owned by one emulator."""

    def __init__(self, faults: Faults) -> None:
        self.faults = faults
        self._corrupted = False
        self.moves = 0

    def filter_reply(self, command: int | None, line: bytes) -> bytes | None:
        """The bytes to send for one reply line to `command` (None: unsolicited), or None."""
        if command is None:
            return line
        if command == self.faults.drop_reply_to:
            return None
        if command == self.faults.corrupt_reply_to and not self._corrupted:
            self._corrupted = True
            text_end = len(line.rstrip(b"\r\n"))
            offset = self.faults.corrupt_byte
            index = min(max(offset if offset >= 0 else text_end + offset, 0), text_end - 1)
            return line[:index] + bytes([line[index] ^ 0x01]) + line[index + 1 :]
        return line

    def resets_at(self, command: int) -> bool:
        return command == self.faults.reset_at

    def resets_before(self, command: int) -> bool:
        return command == self.faults.reset_before

    def disconnects_after(self, command: int) -> bool:
        return command == self.faults.disconnect_after

    def next_move_stalls(self) -> bool:
        """Count one motion command; True if it is the one that stalls."""
        self.moves += 1
        return self.moves == self.faults.stall_on_move
