"""A Zaber ASCII-protocol device emulator (one axis) on a pseudo-terminal.

Wire format (Zaber ASCII protocol manual). A command is

    /[address] [axis [id]] command [data][:CC]        e.g. `/1 1 02 get pos:1D`

ended by `\\r`, `\\n` or both. Address 0 or none is a broadcast: every device answers it with
its own address. Axis 0 or none means the device itself. `id` is an optional message id
(0-99, only after an axis); `:CC` an optional checksum, the LRC of the bytes between the first
character and the colon (their sum plus CC is 0 mod 256), two hex digits. A command whose
checksum does not match is discarded unanswered (its address cannot be trusted either). A
device answers only commands addressed to it, with one reply line

    @aa a [id] FL STATUS WW data[:CC]\\r\\n       e.g. `@01 1 02 OK IDLE -- 0`

aa its address (two digits), a the axis of the command, id the command's message id (two
digits, present exactly when the command had one), FL `OK` or `RJ` (rejected), STATUS `BUSY`
while the axis moves else `IDLE`, WW the most urgent warning flag (`FS` stalled, `WL`
unexpected limit, `WR` no reference position, `NI` movement interrupted, `--` none) and data
(`0` for commands without one; the reason for a rejection: BADCOMMAND, BADDATA, BADAXIS,
BADMESSAGEID, DEVICEONLY). The reply carries a checksum when the command did, or when the
device setting `comm.checksum` is 1.

Info messages `#aa a [id] text` follow the reply of a command that reports more than one line
(`help`: one per supported command), with the command's id. Alert messages `!aa a STATUS WW`
are sent unprompted while `comm.alert` is 1 (0 as shipped): one each time the
axis comes to rest (a move's end, a stop, a stall, a limit). Both carry a checksum when
`comm.checksum` is 1.

Commands: `home`; `move abs|rel <microsteps>` (rejected with BADDATA outside
[limit.min, limit.max]); `move min [speed]` and `move max [speed]` (to limit.min and limit.max,
at maxspeed or the speed given, up to maxspeed, with or without a reference; the firmware's
optional acceleration after the speed is refused here with BADDATA); `move vel <speed>` (runs to the
travel end in the direction of the sign); `stop` (decelerates), `estop` (stops at once); `get <setting>`, `set <setting> <value>`;
`warnings` and `warnings clear` (which keeps WR); `help`. Settings of the axis: pos, maxspeed,
accel, limit.min, limit.max (writable), resolution and peripheralid (read-only). Settings of the
device, rejected with DEVICEONLY when an axis is named: comm.alert and comm.checksum (0 or 1,
writable), deviceid, system.serial, version, version.build and system.axiscount (read-only).
Axis settings read on axis 0 give the one axis's value. A movement command clears FS, WL and
NI; one that interrupts a movement sets NI, brakes the axis to rest and then runs the new move.

Units on the wire: positions in microsteps of `microstep_mm`; speed data = microsteps/s ·
1.6384; acceleration data = microsteps/s² · 1.6384 / 10000. The device powers up without a
reference (WR, reading 0 wherever the carriage is); `home` seeks the home sensor, pulls off to
stage zero, reads 0 and clears WR. The carriage reaching a physical end (below −0.1 mm or above
`travel_mm` + 0.1 mm) stops the axis with WL. `power_cycle()` (a power dip) halts the axis and
loses the reference (WR, reading 0 where the carriage is) at any moment, as the `reset_at`
fault does on a command. Timing and mechanics truth as in sim.motion.
"""

from __future__ import annotations

from dataclasses import dataclass

from zcam.config.errors import InputError
from zcam.sim.faults import Faults, FaultState
from zcam.sim.motion import Mechanics, Motion, Stopping, Trapezoid
from zcam.sim.pty import PtyDevice

SPEED_UNIT = 1.6384
ACCEL_UNIT = 1.6384 / 10000.0
HOME_PULLOFF_MM = 0.1
WARNING_ORDER = ("FS", "WL", "WR", "NI")
CLEARED_BY_MOTION = frozenset({"FS", "WL", "NI"})
AXIS_WRITABLE = ("pos", "maxspeed", "accel", "limit.min", "limit.max")
DEVICE_WRITABLE = ("comm.alert", "comm.checksum")
DEVICE_READ_ONLY = ("deviceid", "system.serial", "version", "version.build", "system.axiscount")
MAX_MESSAGE_ID = 99
RESOLUTION = 64
COMMAND_SUMMARY = (
    "home",
    "move abs|rel|vel <data>",
    "move min|max",
    "stop",
    "estop",
    "get <setting>",
    "set <setting> <value>",
    "warnings [clear]",
    "help",
)


@dataclass(frozen=True)
class ZaberEmulatorSettings:
    """The emulated device: identity, resolution, kinematics and mechanics truth."""

    time_scale: float = 1.0
    steps_error_rel: float = 0.0
    backlash_mm: float = 0.0
    power_on_carriage_mm: float = 0.0
    address: int = 1
    microstep_mm: float = 0.000047625
    max_speed_mm_s: float = 5.0
    accel_mm_s2: float = 50.0
    travel_mm: float = 20.0
    home_reading_mm: float = 0.0  # what `home` leaves the reading at: 0 on a stock device
    device_id: int = 50081
    peripheral_id: int = 0
    serial_number: int = 12345
    firmware_version: str = "7.38"
    firmware_build: int = 17645

    def __post_init__(self) -> None:
        if not 1 <= self.address <= 99:
            raise InputError(f"address: expected 1..99, got {self.address}")
        for name in ("microstep_mm", "max_speed_mm_s", "accel_mm_s2", "travel_mm"):
            if not getattr(self, name) > 0:
                raise InputError(f"{name}: expected > 0, got {getattr(self, name)}")


def lrc(text: str) -> int:
    """The Zaber ASCII checksum of a message's text between its first character and the colon:
    the two's complement of the byte sum, mod 256 (a character outside ASCII counts as `?`)."""
    return -sum(text.encode("ascii", "replace")) & 0xFF


@dataclass(frozen=True)
class ZaberCommand:
    """One received command line, split into its fields (see the module docstring)."""

    address: int
    axis: int
    message_id: int | None
    words: tuple[str, ...]
    checksummed: bool


def parse_command(line: str) -> ZaberCommand | None:
    """The command in a received line; None for a line that is not one or fails its checksum."""
    text = line.strip()
    if not text.startswith("/"):
        return None
    body = text[1:]
    checksummed = len(body) >= 3 and body[-3] == ":"
    if checksummed:
        body, checksum = body[:-3], body[-2:]
        if not _is_hex(checksum) or int(checksum, 16) != lrc(body):
            return None
    tokens = body.split()
    numbers: list[int] = []
    while tokens and tokens[0].isascii() and tokens[0].isdigit() and len(numbers) < 3:
        numbers.append(int(tokens.pop(0)))
    address, axis, *message_id = [*numbers, 0, 0][:2] + numbers[2:]
    return ZaberCommand(address, axis, next(iter(message_id), None), tuple(tokens), checksummed)


def _is_hex(text: str) -> bool:
    return all(c in "0123456789abcdefABCDEF" for c in text)


class _Reject(Exception):
    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason


class ZaberEmulator(PtyDevice):
    """A one-axis Zaber device behind a pty; see the module docstring."""

    def __init__(
        self, settings: ZaberEmulatorSettings | None = None, faults: Faults | None = None
    ) -> None:
        self.config = settings or ZaberEmulatorSettings()
        self.faults = faults or Faults()
        super().__init__("zaber", self.config.time_scale, self.faults.reply_delay_s)
        cfg = self.config
        self._fault = FaultState(self.faults)
        self._mech = Mechanics(cfg.steps_error_rel, cfg.backlash_mm, cfg.power_on_carriage_mm)
        self._settings = {
            "maxspeed": round(cfg.max_speed_mm_s / cfg.microstep_mm * SPEED_UNIT),
            "accel": max(1, round(cfg.accel_mm_s2 / cfg.microstep_mm * ACCEL_UNIT)),
            "limit.min": 0,
            "limit.max": round(cfg.travel_mm / cfg.microstep_mm),
        }
        self._device_settings = {"comm.alert": 0, "comm.checksum": 0}
        self._alert_after_reply = False
        self._warnings = {"WR"}
        self._motion: Motion | None = None
        self._then: list[tuple[str, float, float]] = []
        self._stall_s: float | None = None
        self._limit_s: float | None = None
        self._stall_pending = False
        self._commands = 0
        self._line = bytearray()

    # -- public accessors -----------------------------------------------------------------

    def position_mm(self) -> float:
        """The device's position reading, in mm (microsteps · microstep_mm)."""
        with self._lock:
            now = self.now_s()
            self._advance(now)
            return self._mech.controller_mm(now)

    def carriage_mm(self) -> float:
        """The true carriage travel from stage zero, in mm."""
        with self._lock:
            now = self.now_s()
            self._advance(now)
            return self._mech.carriage_mm(now)

    def carriage_span_mm(self) -> tuple[float, float]:
        """The lowest and highest true carriage positions so far, in mm."""
        with self._lock:
            now = self.now_s()
            self._advance(now)
            return self._mech.span_mm(now)

    def warnings(self) -> set[str]:
        """The warning flags now set."""
        with self._lock:
            self._advance(self.now_s())
            return set(self._warnings)

    def moving(self) -> bool:
        """Whether the axis is in motion now."""
        with self._lock:
            self._advance(self.now_s())
            return self._motion is not None

    def power_cycle(self) -> None:
        """A power dip now: the axis halts and loses its reference (WR, reading 0)."""
        with self._lock:
            self._advance(self.now_s())
            self._power_cycle()

    # -- PtyDevice hooks ------------------------------------------------------------------

    def _busy(self) -> bool:
        return self._motion is not None

    def _on_tick(self) -> None:
        self._advance(self.now_s())

    def _on_bytes(self, data: bytes) -> None:
        self._advance(self.now_s())
        for byte in data:
            if byte in b"\r\n":
                if self._line:
                    self._end_line()
            else:
                self._line.append(byte)

    # -- units ----------------------------------------------------------------------------

    def _steps(self, mm: float) -> int:
        return round(mm / self.config.microstep_mm)

    def _mm(self, steps: float) -> float:
        return steps * self.config.microstep_mm

    def _speed_mm_s(self, data: float) -> float:
        return self._mm(data / SPEED_UNIT)

    def _accel_mm_s2(self) -> float:
        return self._mm(self._settings["accel"] / ACCEL_UNIT)

    # -- motion ---------------------------------------------------------------------------

    def _advance(self, now: float) -> None:
        while self._motion is not None:
            events = [(self._motion.end_s, "end")]
            events += [(t, k) for t, k in ((self._stall_s, "FS"), (self._limit_s, "WL")) if t]
            t_event, kind = min(events)
            if t_event > now:
                return
            self._halt(t_event)
            if kind != "end":
                self._warnings.add(kind)
                self._then.clear()
            while self._then and self._motion is None:
                step, target_mm, speed_mm_s = self._then.pop(0)
                if step == "reference":
                    self._mech.reference(self.config.home_reading_mm)
                    self._warnings.discard("WR")
                else:
                    stalls, self._stall_pending = self._stall_pending, False
                    self._begin(
                        Trapezoid(
                            self._mech.controller_mm(t_event),
                            target_mm,
                            speed_mm_s,
                            self._accel_mm_s2(),
                            t_event,
                        ),
                        stalls,
                    )
            if self._motion is None:
                self._alert()

    def _begin(self, motion: Motion, stalls: bool = False) -> None:
        self._mech.begin(motion)
        self._motion = motion
        self._stall_s = None
        if stalls:
            fraction = self.faults.stall_fraction
            point = motion.start_mm + fraction * (motion.target_mm - motion.start_mm)
            self._stall_s = motion.time_at_mm(point)
        ends = (-HOME_PULLOFF_MM - 1e-9, self.config.travel_mm + HOME_PULLOFF_MM)
        hits = [t for t in (self._mech.time_carriage_reaches(x) for x in ends) if t is not None]
        self._limit_s = min(hits) if hits else None

    def _halt(self, t_s: float) -> None:
        self._mech.halt(t_s)
        self._motion = None
        self._stall_s = self._limit_s = None

    def _start_moving(self, now: float, plan: list[tuple[str, float, float]], stalls: bool) -> None:
        """Clear movement warnings, brake any motion (NI), then run `plan`."""
        self._warnings -= CLEARED_BY_MOTION
        self._then = plan
        motion = self._motion
        if motion is not None:
            self._warnings.add("NI")
            self._stall_pending = stalls
            self._mech.halt(now)
            self._begin(
                Stopping(
                    self._mech.controller_mm(now),
                    motion.velocity_mm_s(now),
                    self._accel_mm_s2(),
                    now,
                )
            )
            return
        _, target_mm, speed_mm_s = self._then.pop(0)
        here = self._mech.controller_mm(now)
        self._begin(Trapezoid(here, target_mm, speed_mm_s, self._accel_mm_s2(), now), stalls)

    def _brake(self, now: float, at_once: bool) -> None:
        motion = self._motion
        self._then = []
        if motion is None:
            return
        self._warnings.add("NI")
        speed = motion.velocity_mm_s(now)
        self._halt(now)
        if at_once:
            self._alert_after_reply = True
        else:
            self._begin(Stopping(self._mech.controller_mm(now), speed, self._accel_mm_s2(), now))

    # -- lines ----------------------------------------------------------------------------

    def _end_line(self) -> None:
        self._commands += 1
        command_number = self._commands
        text = self._line.decode("ascii", "replace")
        self._line.clear()
        if self._fault.resets_at(command_number):
            self._power_cycle()
            return
        if self._fault.resets_before(command_number):
            self._power_cycle()
        command = parse_command(text)
        if command is None or command.address not in (0, self.config.address):
            return
        now = self.now_s()
        info: list[str] = []
        message_id = command.message_id
        try:
            if message_id is not None and message_id > MAX_MESSAGE_ID:
                message_id = None
                raise _Reject("BADMESSAGEID")
            if command.axis not in (0, 1):
                raise _Reject("BADAXIS")
            flag, data = "OK", self._execute(list(command.words), command.axis, now, info)
        except _Reject as exc:
            flag, data = "RJ", exc.reason
        checksum = command.checksummed or self._device_settings["comm.checksum"] == 1
        status = "BUSY" if self._motion is not None else "IDLE"
        fields = [flag, status, self._top_warning(), data]
        lines = [self._message("@", command.axis, message_id, fields, checksum)]
        lines += [self._message("#", command.axis, message_id, [line], checksum) for line in info]
        for index, line in enumerate(lines):
            sent = self._fault.filter_reply(command_number, line) if index == 0 else line
            if sent is not None:
                self._write(sent)
        if self._alert_after_reply:
            self._alert_after_reply = False
            self._alert()
        if self._fault.disconnects_after(command_number):
            self._unplug_when_read()

    def _message(
        self, kind: str, axis: int, message_id: int | None, fields: list[str], checksum: bool
    ) -> bytes:
        """One outgoing line: `kind` is `@` (reply), `#` (info) or `!` (alert)."""
        head = [f"{self.config.address:02d}", str(axis)]
        if message_id is not None:
            head.append(f"{message_id:02d}")
        text = " ".join(head + fields)
        if checksum:
            text += f":{lrc(text):02X}"
        return f"{kind}{text}\r\n".encode("ascii")

    def _top_warning(self) -> str:
        return next((w for w in WARNING_ORDER if w in self._warnings), "--")

    def _alert(self) -> None:
        """The unprompted `!` message of an axis come to rest, when `comm.alert` is on."""
        if self._device_settings["comm.alert"] == 1:
            checksum = self._device_settings["comm.checksum"] == 1
            fields = ["IDLE", self._top_warning()]
            self._write(self._message("!", 1, None, fields, checksum))

    def _power_cycle(self) -> None:
        if self._motion is not None:
            self._halt(self.now_s())
        self._then = []
        self._mech.lose_position()
        self._warnings = {"WR"}

    def _execute(self, tokens: list[str], axis: int, now: float, info: list[str]) -> str:
        """Run one command; return the reply's data, appending any info lines to `info`."""
        if not tokens:
            return "0"
        word, args = tokens[0], tokens[1:]
        if word == "home" and not args:
            self._home(now)
        elif word == "move" and args:
            self._move(args, now)
        elif word in ("stop", "estop") and not args:
            self._brake(now, at_once=word == "estop")
        elif word == "get" and len(args) == 1:
            return self._get(args[0], axis, now)
        elif word == "set" and len(args) == 2:
            self._set(args[0], args[1], axis, now)
        elif word == "warnings" and args in ([], ["clear"]):
            flags = [w for w in WARNING_ORDER if w in self._warnings]
            if args:
                self._warnings &= {"WR"}
            return " ".join([f"{len(flags):02d}", *flags])
        elif word == "help" and not args:
            info += COMMAND_SUMMARY
        else:
            raise _Reject("BADCOMMAND")
        return "0"

    def _home(self, now: float) -> None:
        seek, pull = self._mech.homing_targets_mm(-HOME_PULLOFF_MM, HOME_PULLOFF_MM)
        speed = self._speed_mm_s(self._settings["maxspeed"])
        plan = [("move", seek, speed), ("move", pull, speed), ("reference", 0.0, 0.0)]
        self._start_moving(now, plan, stalls=False)

    def _move(self, args: list[str], now: float) -> None:
        low, high = self._settings["limit.min"], self._settings["limit.max"]
        maxspeed = self._settings["maxspeed"]
        if args[0] in ("min", "max"):
            speed = _integer(args[1]) if len(args) == 2 else maxspeed
            if len(args) > 2 or not 0 < speed <= maxspeed:
                raise _Reject("BADDATA")
            target = low if args[0] == "min" else high
            stalls = self._fault.next_move_stalls()
            self._start_moving(now, [("move", self._mm(target), self._speed_mm_s(speed))], stalls)
            return
        if len(args) != 2 or args[0] not in ("abs", "rel", "vel"):
            raise _Reject("BADCOMMAND")
        value = _integer(args[1])
        here = self._steps(self._mech.controller_mm(now))
        if args[0] == "vel":
            if abs(value) > maxspeed:
                raise _Reject("BADDATA")
            if value == 0:
                self._brake(now, at_once=False)
                return
            target, speed = (high if value > 0 else low), abs(value)
        else:
            target = value if args[0] == "abs" else here + value
            speed = maxspeed
            if not low <= target <= high:
                raise _Reject("BADDATA")
        stalls = self._fault.next_move_stalls()
        self._start_moving(now, [("move", self._mm(target), self._speed_mm_s(speed))], stalls)

    def _get(self, name: str, axis: int, now: float) -> str:
        device_values: dict[str, object] = {
            **self._device_settings,
            "deviceid": self.config.device_id,
            "system.serial": self.config.serial_number,
            "version": self.config.firmware_version,
            "version.build": self.config.firmware_build,
            "system.axiscount": 1,
        }
        axis_values: dict[str, object] = {
            "pos": self._steps(self._mech.controller_mm(now)),
            **self._settings,
            "resolution": RESOLUTION,
            "peripheralid": self.config.peripheral_id,
        }
        if name in device_values:
            if axis != 0:
                raise _Reject("DEVICEONLY")
            return str(device_values[name])
        if name not in axis_values:
            raise _Reject("BADCOMMAND")
        return str(axis_values[name])

    def _set(self, name: str, raw: str, axis: int, now: float) -> None:
        if name in DEVICE_WRITABLE:
            if axis != 0:
                raise _Reject("DEVICEONLY")
            value = _integer(raw)
            if value not in (0, 1):
                raise _Reject("BADDATA")
            self._device_settings[name] = value
            return
        if name in DEVICE_READ_ONLY:
            raise _Reject("DEVICEONLY" if axis != 0 else "BADCOMMAND")
        if name not in AXIS_WRITABLE:
            raise _Reject("BADCOMMAND")
        value = _integer(raw)
        if name in ("maxspeed", "accel") and value <= 0:
            raise _Reject("BADDATA")
        if name == "pos":
            if self._motion is not None:
                raise _Reject("BADDATA")
            self._mech.reference(self._mm(value))
            self._warnings.discard("WR")
            return
        self._settings[name] = value


def _integer(text: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise _Reject("BADDATA") from None
