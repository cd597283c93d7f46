"""Zaber ASCII stage driver: one axis of a Zaber device, over a `SerialTransport`.

Protocol (Zaber ASCII, v6/v7). A command is `/aa x [id] command data[:CC]\\n` (device
address aa, axis x, 0 for the whole device). Every reply is one line

    @aa x [id] OK|RJ IDLE|BUSY ww data[:CC]

parsed strictly into a `ZaberReply` and checked against the request's address and axis. `RJ`
is a rejection (data names the reason: BADCOMMAND, BADDATA, …). `ww` is the highest-priority
warning flag (`--` for none); the full set comes from `warnings`. Alerts (`!aa x …`) and info
lines (`#aa x …`) are tolerated between replies.

Message ids and checksums (profile keys `message_ids`, `checksums`; both off by default, as
the bench has run). With `message_ids` every command carries an id, 0-99 in turn, and only the
reply that echoes it is taken as the answer: a reply with another id (a late answer to an
earlier command that timed out) is logged and skipped, so a late reply can never be read as
the answer to the next command. With `checksums` every command ends in `:CC`, the LRC of the
text between `/` and the colon (the byte sum plus CC is 0 mod 256), and every reply must carry
a checksum that matches (the device answers a checksummed command with one, or always with
`set comm.checksum 1`); a reply without one is refused as malformed. A checksum present on a
reply is verified either way.

Positions: the device counts microsteps; mm = microsteps / `microsteps_per_mm`, the read-back
is `get pos`. A move is `move abs N`, acknowledged with BUSY; completion is polled (`get pos`
every `poll_interval_s`) until the axis is IDLE, then the read-back must be within tolerance,
then the settle time passes. The poll deadline comes from the move's trapezoidal profile
(`rig.timing`, with the device's own maxspeed and accel when it reports them) plus a margin.

Safety. The rules every stage keeps are `StageBase`'s (rig.devices.stage): soft limits are
checked before any byte is sent. `home` travels toward smaller readings
to the home sensor and must end reading 0 (`home_reading_mm`), else it is an alarm and the stage
stays unhomed. `WR` (no reference position) means
the stage is not homed: absolute moves are refused until `home()`, unless the profile sets
`allow_unhomed` (readings are then relative to the carriage at the device's power-up:
`reference` "power-up"). The device keeps its reference between connections (it does not reset
when its port opens), so a stage homed by an earlier command stays homed (`reference` "homed").
`WR` appearing after the stage was homed means the device reset and lost its position: moves
are refused until `home()`, and when the reply that shows it answers a motion command (which a
device without its reference still runs) the axis is stopped at once. A fault flag (`F…`)
during motion is an alarm. A move or homing still BUSY past its deadline is stopped
(decelerating) before the timeout is raised, and the error says where it came to rest.
"""

from __future__ import annotations

import logging
import re
import time
from dataclasses import dataclass

from zcam.config.optics import GeometrySettings
from zcam.config.stage import ZaberStage as ZaberSettings
from zcam.rig.devices.stage import Reached, StageBase
from zcam.rig.devices.timing import move_duration_s
from zcam.rig.devices.transport import SerialTransport, TransportClosed
from zcam.rig.errors import (
    StageAlarm,
    StageDisconnected,
    StageError,
    StageRejected,
    StageTimeout,
)

log = logging.getLogger(__name__)

MIN_FIRMWARE = 6.0
MOTION_COMMANDS = ("move", "home")
NO_WARNING = "--"
NOT_HOMED = "WR"
HOME_DIRECTION = -1  # `home` seeks the home sensor at the low end of the travel, then reads 0
SPEED_UNITS_PER_STEP_S = 1.6384
ACCEL_UNITS_PER_STEP_S2 = 1.6384 / 10000

WARNING_MESSAGES: dict[str, str] = {
    "FD": "driver disabled",
    "FQ": "encoder error",
    "FS": "stalled and stopped",
    "FT": "excessive twist",
    "FB": "stream bounds error",
    "FP": "interpolated path deviation",
    "FE": "limit error",
    "FM": "peripheral not supported",
    "FO": "driver overheated or shorted",
    "WH": "device not homed",
    "WL": "unexpected limit trigger",
    "WP": "invalid calibration type",
    "WV": "voltage out of range",
    "WT": "controller temperature high",
    "WM": "displaced when stationary",
    "WR": "no reference position (not homed)",
    "NC": "manual control",
    "NI": "command interrupted",
    "ND": "stream discontinuity",
    "NU": "setting update pending",
    "NJ": "joystick calibrating",
}

MAX_MESSAGE_ID = 99

_REPLY = re.compile(
    r"^@(\d{2}) (\d) (?:(\d{2}) )?(OK|RJ) (IDLE|BUSY) (\S\S) (\S.*?)(?::([0-9A-Fa-f]{2}))?$"
)
_ASIDE = re.compile(r"^[!#](\d{2}) (\d)( .*)?$")


def checksum(text: str) -> int:
    """The Zaber ASCII LRC of a message's text between its first character and the colon
    (a character outside ASCII, as a garbled byte decodes, counts as `?`)."""
    return -sum(text.encode("ascii", "replace")) & 0xFF


def command_line(
    address: int, axis: int, command: str, message_id: int | None = None, checksummed: bool = False
) -> str:
    """The wire text of one command (without its line ending)."""
    fields = [str(address), str(axis)]
    if message_id is not None:
        fields.append(f"{message_id:02d}")
    if command:
        fields.append(command)
    body = " ".join(fields)
    return f"/{body}:{checksum(body):02X}" if checksummed else f"/{body}"


def warning_message(flag: str) -> str:
    """Zaber's meaning of a warning flag."""
    return WARNING_MESSAGES.get(flag, "unknown warning flag")


class ZaberReplyError(ValueError):
    """A line that is not a Zaber ASCII reply."""


@dataclass(frozen=True)
class ZaberReply:
    """One `@aa x [id] OK|RJ IDLE|BUSY ww data[:CC]` reply."""

    address: int
    axis: int
    message_id: int | None
    checksummed: bool
    accepted: bool
    busy: bool
    warning: str
    data: str
    line: str

    @property
    def values(self) -> list[str]:
        """The data split on spaces."""
        return self.data.split()


def parse_reply(line: str) -> ZaberReply | None:
    """Parse a reply; None for an alert or info line; raise `ZaberReplyError` otherwise."""
    text = line.strip()
    if _ASIDE.match(text):
        return None
    match = _REPLY.match(text)
    if not match:
        raise ZaberReplyError(f"not a Zaber ASCII reply: {text!r}")
    address, axis, message_id, flag, status, warning, data, check = match.groups()
    if check is not None:
        _check_checksum(text[: text.rindex(":")], check)
    return ZaberReply(
        address=int(address),
        axis=int(axis),
        message_id=None if message_id is None else int(message_id),
        checksummed=check is not None,
        accepted=flag == "OK",
        busy=status == "BUSY",
        warning=warning,
        data=data,
        line=text,
    )


def _check_checksum(body: str, check: str) -> None:
    if checksum(body[1:]) != int(check, 16):
        raise ZaberReplyError(f"checksum mismatch in {body!r}:{check}")


class ZaberStageDriver(StageBase):
    """The Stage (rig.stage) for one axis of a Zaber device: its wire protocol below a
    `StageBase`, which checks the rules."""

    HOMING_HINT = "check the device's limit.home settings"
    settings: ZaberSettings

    def __init__(
        self,
        settings: ZaberSettings,
        port: str | None = None,
        name: str = "",
        geometry: GeometrySettings | None = None,
    ) -> None:
        self.port = port or settings.port
        name = name or f"zaber:{self.port}/{settings.address}/{settings.axis_number}"
        super().__init__(settings, name, geometry)
        self.transport = SerialTransport(self.port, settings.baudrate)
        self.warnings: frozenset[str] = frozenset()
        self._firmware = ""
        self._next_id = 0
        self._max_speed_mm_s = settings.max_speed_mm_s
        self._accel_mm_s2 = settings.accel_mm_s2

    @property
    def firmware(self) -> str:
        """Device id and firmware version, e.g. `Zaber device 30222 firmware 7.15`."""
        return self._firmware

    def _requires_reference(self) -> bool:
        """Absolute moves need the device's reference (no `WR`), unless `allow_unhomed`:
        readings are then relative to the carriage at the device's power-up."""
        return not self.settings.allow_unhomed

    # connection

    def _do_connect(self) -> None:
        """Open the port, identify the device, check the firmware, read warnings and speeds."""
        try:
            self.transport.open()
        except TransportClosed as exc:
            raise StageDisconnected(self.name, "connect", detail=str(exc)) from exc
        self._flush()
        device_id = self._request("get deviceid", axis=0).data
        version = self._request("get version", axis=0).data
        self._firmware = f"Zaber device {device_id} firmware {version}"
        try:
            major = float(version)
        except ValueError:
            major = 0.0
        if major < MIN_FIRMWARE:
            raise StageRejected(
                self.name,
                "get version",
                version,
                f"unsupported firmware: expected ASCII protocol >= {MIN_FIRMWARE}, got {version}",
            )
        self._read_warnings()
        self._homed = NOT_HOMED not in self.warnings
        self._read_motion_settings()
        if not self._homed:
            log.debug("%s: stage not homed (WR); home() before absolute moves", self.name)

    def _read_warnings(self) -> None:
        reply = self._request("warnings")
        _count, *flags = reply.values or ["0"]
        self.warnings = frozenset(flags)
        for flag in sorted(self.warnings):  # WR is said by `reference` and the refusals
            level = logging.DEBUG if flag == NOT_HOMED else logging.WARNING
            log.log(level, "%s: warning %s (%s)", self.name, flag, warning_message(flag))

    def _read_motion_settings(self) -> None:
        steps = self.settings.microsteps_per_mm
        speed = self._optional_number("get maxspeed")
        accel = self._optional_number("get accel")
        if speed:
            self._max_speed_mm_s = speed / SPEED_UNITS_PER_STEP_S / steps
        if accel:
            self._accel_mm_s2 = accel / ACCEL_UNITS_PER_STEP_S2 / steps

    def _optional_number(self, command: str) -> float | None:
        try:
            return float(self._request(command).data)
        except (StageRejected, ValueError):
            return None

    def _do_close(self) -> None:
        self.transport.close()

    # motion

    def to_microsteps(self, position_mm: float) -> int:
        """The device position for a reading in mm."""
        return round(position_mm * self.settings.microsteps_per_mm)

    def to_mm(self, microsteps: int | float) -> float:
        """The reading in mm for a device position."""
        return float(microsteps) / self.settings.microsteps_per_mm

    def _do_move_to(self, target_mm: float) -> Reached:
        command = f"move abs {self.to_microsteps(target_mm)}"
        start_mm = self.position()
        self._request(command)
        motion_s = move_duration_s(target_mm - start_mm, self._max_speed_mm_s, self._accel_mm_s2)
        readback_mm = self._wait_idle(command, motion_s + self.settings.timeout_margin_s)
        return Reached(
            readback_mm,
            command=command,
            device_position=f"pos {self.to_microsteps(readback_mm)}",
        )

    def _do_position(self) -> float:
        """The device's position on the axis (mm)."""
        return self._position_of(self._request("get pos"), "get pos")

    def _prepare_homing(self) -> int:
        return HOME_DIRECTION

    def _do_home(self) -> Reached:
        """Home the axis and wait for it; clears `WR` and a reset condition."""
        self._request("home")
        timeout_s = (
            move_duration_s(
                self.settings.homing_travel_mm, self.settings.homing_speed_mm_s, self._accel_mm_s2
            )
            + self.settings.timeout_margin_s
        )
        self._wait_idle("home", timeout_s)
        self._read_warnings()
        if NOT_HOMED in self.warnings:
            raise StageAlarm(self.name, "home", "WR", "homing ended without a reference position")
        return Reached(self.position(), command="home")

    def _do_stop(self) -> None:
        """Decelerate to a stop now, keeping the position."""
        self._halt("stop")

    def _do_emergency_stop(self) -> None:
        """Stop at once (`estop`), without deceleration."""
        self._halt("estop")

    def _halt(self, command: str) -> None:
        """Send a stop (under the stop flag, which the caller holds) and wait for rest."""
        with self.transport.lock:
            self._request(command, check=False)
            decel_s = self._max_speed_mm_s / self._accel_mm_s2
            self._wait_idle(command, decel_s + self.settings.timeout_margin_s, stopping=True)

    # helpers

    def _unhomed_error(self, command: str) -> StageError:
        if self._position_lost:
            return StageDisconnected(
                self.name,
                command,
                "WR",
                "device reset and lost its reference position; home() first",
            )
        return StageRejected(
            self.name,
            command,
            "WR",
            "stage not homed (no reference position); home() first or set "
            "stage.allow_unhomed = true",
        )

    def _wait_idle(self, command: str, timeout_s: float, stopping: bool = False) -> float:
        """Poll `get pos` until the axis is IDLE; return the position (mm)."""
        deadline = time.monotonic() + timeout_s
        while True:
            if not stopping:
                self._check_stop(command)
            reply = self._request("get pos", checked_for=command, check=not stopping)
            position_mm = self._position_of(reply, command)
            if not reply.busy:
                return position_mm
            if time.monotonic() > deadline:
                detail = f"still BUSY after {timeout_s:.2f} s"
                if not stopping:
                    detail += self._stop_after_timeout()
                raise StageTimeout(self.name, command, reply.line, detail)
            time.sleep(self.settings.poll_interval_s)

    def _stop_after_timeout(self) -> str:
        """Stop an axis still moving past its deadline (decelerating); what happened, to add
        to the timeout's message."""
        try:
            with self._stopping():
                self._halt("stop")
            return f"; stopped it (stop) at reading {self.position():.4f} mm"
        except StageError as exc:
            return f"; stopping it failed: {exc}"

    def _check_flags(self, command: str, reply: ZaberReply) -> None:
        flag = reply.warning
        if flag == NOT_HOMED and self._homed:
            self._lose_position()
            stopped = ""
            if command.startswith(MOTION_COMMANDS):
                self._request("stop", check=False)  # the device runs moves without a reference
                stopped = "; the axis was stopped at once"
            raise StageDisconnected(
                self.name,
                command,
                reply.line,
                f"device reset (WR after homing){stopped}; home() first",
            )
        if flag.startswith("F"):
            raise StageAlarm(
                self.name, command, reply.line, f"fault {flag}: {warning_message(flag)}"
            )
        if flag not in (NO_WARNING, NOT_HOMED) and flag not in self.warnings:
            log.warning("%s: warning %s (%s)", self.name, flag, warning_message(flag))
            self.warnings = self.warnings | {flag}

    def _position_of(self, reply: ZaberReply, command: str) -> float:
        try:
            return self.to_mm(int(reply.values[0]))
        except (ValueError, IndexError) as exc:
            raise StageRejected(self.name, command, reply.line, "expected a position") from exc

    def _flush(self) -> None:
        try:
            self.transport.flush_input()
        except TransportClosed as exc:
            raise StageDisconnected(self.name, "flush", detail=str(exc)) from exc

    def _request(
        self, command: str, axis: int | None = None, checked_for: str = "", check: bool = True
    ) -> ZaberReply:
        """Send one command and return its accepted reply (validated address and axis).

        The reply's warning flag is checked first (a reset or a fault raises), on behalf of
        `checked_for` when the command serves another one (a poll during a move); a stop
        passes `check=False`, as no flag may keep it from halting the axis.
        """
        axis = self.settings.axis_number if axis is None else axis
        address = self.settings.address
        with self.transport.lock:
            message_id = self._take_id()
            line = command_line(address, axis, command, message_id, self.settings.checksums)
            try:
                self.transport.write_line(line)
            except TransportClosed as exc:
                raise StageDisconnected(self.name, command, detail=str(exc)) from exc
            reply = self._await_reply(command, address, axis, message_id)
        if check:
            self._check_flags(checked_for or command, reply)
        if not reply.accepted:
            raise StageRejected(self.name, command, reply.line, f"rejected: {reply.data}")
        return reply

    def _take_id(self) -> int | None:
        """The next message id (0-99 in turn), or None without `message_ids`."""
        if not self.settings.message_ids:
            return None
        message_id = self._next_id
        self._next_id = (message_id + 1) % (MAX_MESSAGE_ID + 1)
        return message_id

    def _await_reply(
        self, command: str, address: int, axis: int, message_id: int | None
    ) -> ZaberReply:
        deadline = time.monotonic() + self.settings.reply_timeout_s
        while True:
            remaining = deadline - time.monotonic()
            try:
                line = self.transport.read_line(remaining) if remaining > 0 else None
            except TransportClosed as exc:
                raise StageDisconnected(self.name, command, detail=str(exc)) from exc
            if line is None:
                self._flush()
                raise StageTimeout(
                    self.name, command, detail=f"no reply within {self.settings.reply_timeout_s} s"
                )
            try:
                reply = parse_reply(line)
            except ZaberReplyError as exc:
                self._flush()
                raise StageRejected(self.name, command, line, f"malformed reply ({exc})") from exc
            if reply is None:
                log.debug("%s: aside %r", self.name, line)
                continue
            if self.settings.checksums and not reply.checksummed:
                self._flush()
                raise StageRejected(
                    self.name, command, reply.line, "malformed reply (no checksum; checksums on)"
                )
            if message_id is not None and reply.message_id != message_id:
                if reply.message_id is None:
                    self._flush()
                    raise StageRejected(
                        self.name,
                        command,
                        reply.line,
                        f"malformed reply (no message id; expected {message_id:02d})",
                    )
                log.debug("%s: skipped a late reply %r", self.name, reply.line)
                continue
            if (reply.address, reply.axis) != (address, axis):
                self._flush()
                raise StageRejected(
                    self.name,
                    command,
                    reply.line,
                    f"reply from device {reply.address} axis {reply.axis}, expected {address} {axis}",
                )
            return reply
