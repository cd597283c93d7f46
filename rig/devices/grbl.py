"""GRBL 1.1 stage driver: one axis of a GRBL controller, over a `SerialTransport`.

Protocol (GRBL 1.1 interface docs). Lines are sent one at a time; each gets exactly one `ok`
or `error:N`, in order. Between them the controller may emit status reports `<…>` (answers to
the real-time `?`), messages `[MSG:…]`/`[VER:…]`/`[GC:…]`, settings `$N=value`, startup lines
`$N0=…` and their results `>…:ok`, `ALARM:N`, and the banner `Grbl 1.1h ['$' for help]` after
any reset. Every line is parsed strictly into a `GrblReply`; a line that is none of these is a
malformed reply.

Staying in step. A reply that came too late, or a garbled one, leaves the driver out of step
with the controller, so before its next line it resynchronises: it ends any partial line, sends
`T<k>` and `$G` and drops everything until the `[GC:…T<k>…]` report and its `ok` (the tool
number, otherwise unused by GRBL, makes the marker unique; in an alarm, where G-code is locked,
the first `[GC:]` counts). A late reply is thus never taken as the answer to the next command.
Connecting and homing retry a transient fault (a lost or garbled reply) `TRANSIENT_RETRIES`
times, as the acquisition retries a move.

Connecting in any state. The port may open onto a controller left moving, in a feed hold, in a
critical alarm or in inch mode by an earlier session (a board without auto-reset keeps its
state). `connect` first asks `?` only; a controller that ignores it is in a critical alarm
(ALARM:1/2), which only a soft reset clears (motion has already stopped), so it is reset. It
identifies the firmware (`$I`, `$$`, `$G`, `$N`) only when the controller is idle or in alarm,
and otherwise says what it found in `state_note`. `stop()` works from every state.

Machine coordinates (DESIGN.md §6). GRBL's machine position (MPos) after homing is −`$27`
(homing toward positive) or −`$13x` + `$27` (toward negative; 0 with the homing-force-origin
build option), and its soft-limit workspace is [−`$13x`, 0]. A stage reading is
`MPos + offset` with the offset that makes home read the profile's `home_position_mm`. Moves
are `G21 G90 G53 G1` (millimetres and absolute in every block, whatever a startup line or an
earlier program left) with the profile's feed capped at `$11x`, to targets rounded to whole
steps (`$10x`), as GRBL rounds them. A move is complete when the `G4 P0` planner sync after it
is acknowledged and a `?` read-back reports Idle at the rounded target within the tolerance
(plus half the report's last digit); then the settle time passes. Positions reported in inches
(`$13=1`, 4 decimals) are converted.

Safety. The rules every stage keeps (soft limits, the safe gap, the unhomed refusal, the homing
and read-back checks, the stop flag) are `StageBase`'s (rig.devices.stage); this driver adds its
protocol's. A target outside the soft limits or the controller's workspace is refused before any
byte is sent; so is a homing cycle that would cross the soft limits (`check_homing_move`, with
the controller's own `$23`). Startup lines that change units or distance mode or move are
refused on connect.

Trusting a position (DESIGN.md §6). MPos restarts at 0 wherever the carriage is whenever the
controller resets (an Arduino resets GRBL each time its port opens; `$22=0` does not lock it
afterwards), so with a homing cycle (`homing = "cycle"`) a reading is trusted only once this
driver has seen `$H` complete since the controller's last reset (`reference` "homed"): every
connection starts unhomed, and moves are refused (StageNotHomed) until `home()`, or `unlock()`
(the user's explicit `$X`: "unverified"). A profile with a homing cycle is refused against a
controller with `$22=0`, one without (`homing = "none"`, readings relative to the carriage at
the controller's last power-up or reset: "power-up") against `$22=1`. A reset that shows itself
later, by its banner or its `[MSG:'$H'|'$X' to unlock]`, marks the position lost: moves are
refused until `home()` (or `unlock()`), and when it arrives while a line of the driver's is
pending (which the reset controller may have taken as a motion from its new zero) the driver
soft-resets it at once, so nothing keeps moving. An alarm locks moves the same way; `$X` is
never sent on the driver's own initiative.

Overrides and timeouts. Another program may have left the feed or rapid override at another
value (`Ov:` in a status report; it survives between connections on a board that does not
reset): before its first move, and whenever a report shows them off 100 %, the driver sets both
back to 100 % (real-time 0x90 and 0x95), as it sets G21 and G90 in every block, so that its
timeouts and the plan's estimates hold. A move that times out while the controller still moves
is stopped (feed hold, wait for rest, the `stop()` sequence) and the error says so.

`$10=0` (reports in WPos). MPos is WPos + WCO; GRBL sends `WCO:` on the first report after a
reset, right after an offset changes, and at least every 10th report (30th while busy), so the
driver asks `?` again until a report with `WCO:` has come (it never writes `$10`, an EEPROM
setting that other software may rely on).
"""

from __future__ import annotations

import logging
import re
import time
from collections.abc import Callable
from contextlib import AbstractContextManager
from dataclasses import dataclass, field
from enum import StrEnum
from typing import TypeVar

from zcam.config.optics import GeometrySettings
from zcam.config.stage import GRBL_READBACK_MM, round_half_away
from zcam.config.stage import GrblStage as GrblSettings
from zcam.rig.devices.stage import Reached, StageBase
from zcam.rig.devices.timing import move_duration_s
from zcam.rig.devices.transport import SerialTransport, TransportClosed
from zcam.rig.errors import (
    StageAlarm,
    StageDisconnected,
    StageError,
    StageLimit,
    StageNotHomed,
    StageRejected,
    StageTimeout,
)

log = logging.getLogger(__name__)

_T = TypeVar("_T")

SUPPORTED_VERSION = "1.1"
STATUS_QUERY = b"?"
FEED_HOLD = b"!"
CYCLE_START = b"~"
SOFT_RESET = b"\x18"
FEED_OVERRIDE_100 = b"\x90"
RAPID_OVERRIDE_100 = b"\x95"
TRANSIENT_RETRIES = 2
MM_PER_INCH = 25.4
_READ_SLICE_S = 0.05
_PROBE_INTERVAL_S = 0.05
_STOP_POLL_S = 0.02
_RESYNC_POLL_S = 0.25
_MAX_TOOL = 255
_MOVING = ("Run", "Jog", "Home")
_IDENTIFIABLE = ("Idle", "Alarm")  # $I and $N answer error:8 in any other state
_RESETTING_ALARMS = (3, 6, 7, 8, 9, 10)  # the controller resets (banner) right after these
_STOP_COMMANDS = ("!", "~", "ctrl-x")
_UNINTERRUPTED = (*_STOP_COMMANDS, "?")  # a status query ends within its reply timeout, and a
# stop waits for it rather than fail it (the virtual camera reads the position as it captures)
_QUERIES = ("?", "!", "~", "ctrl-x", "probe", "watch")  # a reset seen here stops nothing
_LOSSLESS_ALARMS = (2, 4, 5)  # soft limit, probe: GRBL keeps the machine position
_WCO_REPORTS = 31  # GRBL sends WCO: at least every 30th report, even while busy
_UNLOCK_MESSAGE = "to unlock"

ERROR_MESSAGES: dict[int, str] = {
    1: "G-code words consist of a letter and a value; letter was not found",
    2: "numeric value format is not valid or missing an expected value",
    3: "'$' system command was not recognized or supported",
    4: "negative value received for an expected positive value",
    5: "homing cycle is not enabled via settings",
    6: "minimum step pulse time must be greater than 3 µs",
    7: "EEPROM read failed; reset and restored to default values",
    8: "'$' command cannot be used unless Grbl is IDLE",
    9: "G-code locked out during alarm or jog state",
    10: "soft limits cannot be enabled without homing also enabled",
    11: "max characters per line exceeded; line was not processed",
    12: "'$' setting value exceeds the maximum step rate supported",
    13: "safety door detected as opened and door state initiated",
    14: "build info or startup line exceeded EEPROM line length limit",
    15: "jog target exceeds machine travel; command ignored",
    16: "jog command with no '=' or contains prohibited g-code",
    17: "laser mode requires PWM output",
    20: "unsupported or invalid g-code command found in block",
    21: "more than one g-code command from same modal group found in block",
    22: "feed rate has not yet been set or is undefined",
    23: "g-code command in block requires an integer value",
    24: "two g-code commands that both require the use of the XYZ axis words were detected",
    25: "a g-code word was repeated in the block",
    26: "a g-code command requires XYZ axis words in the block, but none were detected",
    27: "N line number value is not within the valid range of 1 - 9,999,999",
    28: "a g-code command is missing some required P or L value words",
    29: "only work coordinate systems G54-G59 are supported",
    30: "G53 requires either a G0 seek or G1 feed motion mode to be active",
    31: "there are unused axis words in the block and G80 motion mode cancel is active",
    32: "a G2 or G3 arc has no XYZ axis words in the selected plane",
    33: "the motion command has an invalid target",
    34: "a G2 or G3 arc with the radius definition had a mathematical error",
    35: "a G2 or G3 arc with the offset definition is missing the IJK offset word",
    36: "there are unused, leftover g-code words that aren't used by any command in the block",
    37: "G43.1 dynamic tool length offset cannot apply an offset to an unconfigured axis",
    38: "tool number greater than max supported value",
}

ALARM_MESSAGES: dict[int, str] = {
    1: "hard limit triggered; machine position is likely lost, re-homing is highly recommended",
    2: "G-code motion target exceeds machine travel; machine position safely retained",
    3: "reset while in motion; position cannot be guaranteed, re-homing is highly recommended",
    4: "probe fail: the probe is not in the expected initial state",
    5: "probe fail: the probe did not contact the workpiece within the programmed travel",
    6: "homing fail: reset during active homing cycle",
    7: "homing fail: safety door was opened during active homing cycle",
    8: "homing fail: cycle failed to clear limit switch when pulling off",
    9: "homing fail: could not find limit switch within search distance",
    10: "homing fail: second limit switch not found (dual-axis homing)",
}

STATE_NOTES: dict[str, str] = {
    "Run": "controller is moving (Run), left so by an earlier session; stop it first",
    "Jog": "controller is jogging, left so by an earlier session; stop it first",
    "Home": "controller is homing, started by an earlier session; stop it (reset) or wait",
    "Hold": "controller is in feed hold; resume it or stop it first",
    "Door": "controller's safety door is open; close it, then resume",
    "Sleep": "controller is asleep ($SLP); home or unlock it (a reset wakes it)",
    "Check": "controller is in check mode ($C): moves would only be checked; send $C to leave it",
    "Alarm": "controller is locked in alarm since before this connection; home or unlock it",
}


POWER_UP_LOCK = (
    "controller reset on connect and is locked in alarm until homed ($22=1); home or unlock it"
)


def error_message(code: int) -> str:
    """GRBL's meaning of `error:code`."""
    return ERROR_MESSAGES.get(code, "unknown error code")


def alarm_message(code: int) -> str:
    """GRBL's meaning of `ALARM:code`."""
    return ALARM_MESSAGES.get(code, "unknown alarm code")


class ReplyKind(StrEnum):
    """What a line from the controller is."""

    OK = "ok"
    ERROR = "error"
    ALARM = "alarm"
    STATUS = "status"
    MESSAGE = "message"
    SETTING = "setting"
    STARTUP_LINE = "startup_line"
    BANNER = "banner"


@dataclass(frozen=True)
class StatusReport:
    """A parsed `<State|MPos:x,y,z|…>` report; positions in mm, None when not reported.

    `inches` is true when the coordinates came with 4 decimals (`$13=1`); they are converted.
    """

    state: str
    substate: int | None
    mpos_mm: tuple[float, ...] | None
    wpos_mm: tuple[float, ...] | None
    wco_mm: tuple[float, ...] | None
    fields: dict[str, str] = field(default_factory=dict)
    inches: bool = False


@dataclass(frozen=True)
class GrblReply:
    """One line from the controller. `code` for ok/error/alarm/setting numbers, else None."""

    kind: ReplyKind
    line: str
    code: int | None = None
    status: StatusReport | None = None
    value: str = ""


class GrblReplyError(ValueError):
    """A line that is not a GRBL 1.1 reply."""


def _garbled(device: str, command: str, line: str, detail: str) -> StageRejected:
    """A malformed reply: a StageRejected marked transient (line noise), retried where
    retrying is safe."""
    error = StageRejected(device, command, line, detail)
    error.transient = True  # type: ignore[attr-defined]
    return error


def _transient(error: StageError) -> bool:
    return isinstance(error, StageTimeout) or bool(getattr(error, "transient", False))


_STATES = ("Idle", "Run", "Hold", "Jog", "Alarm", "Door", "Check", "Home", "Sleep")
_BANNER = re.compile(r"^Grbl (\d+\.\d+[a-z]?) \['\$' for help\]$")
_NUMBERED = re.compile(r"^(error|ALARM):(\d+)$")
_MESSAGE = re.compile(r"^\[([A-Za-z0-9.]+):(.*)\]$")
_SETTING = re.compile(r"^\$(\d+)=(-?\d+(?:\.\d+)?)$")
_STARTUP_LINE = re.compile(r"^\$N(\d)=(.*)$")
_STARTUP = re.compile(r"^>.*:(ok|error:\d+)$")
_NUMBER = r"-?\d+(?:\.\d+)?"
_VECTOR = re.compile(rf"^{_NUMBER}(?:,{_NUMBER})*$")
_STARTUP_FORBIDDEN = re.compile(r"G0*(?:20|91)(?![.\d])|G0*[0-3](?![.\d])|G28|G30|G38|[XYZ]")


def _vector(text: str, line: str) -> tuple[float, ...]:
    if not _VECTOR.match(text):
        raise GrblReplyError(f"malformed coordinates {text!r} in {line!r}")
    return tuple(float(v) for v in text.split(","))


def parse_status(line: str) -> StatusReport:
    """Parse a status report `<Idle|MPos:0.000,0.000,5.000|FS:0,0>` (inches converted)."""
    if not (line.startswith("<") and line.endswith(">")):
        raise GrblReplyError(f"not a status report: {line!r}")
    head, *rest = line[1:-1].split("|")
    state, _, sub = head.partition(":")
    if state not in _STATES or (sub and not sub.isdigit()):
        raise GrblReplyError(f"unknown machine state {head!r} in {line!r}")
    fields: dict[str, str] = {}
    for item in rest:
        key, sep, value = item.partition(":")
        if not sep or not key.isalpha():
            raise GrblReplyError(f"malformed field {item!r} in {line!r}")
        fields[key] = value
    texts = {k: fields[k] for k in ("MPos", "WPos", "WCO") if k in fields}
    if "MPos" not in texts and "WPos" not in texts:
        raise GrblReplyError(f"status report without MPos or WPos: {line!r}")
    frame = texts.get("MPos", texts.get("WPos", ""))
    inches = bool(re.search(r"\.\d{4}(?:,|$)", frame))
    scale = MM_PER_INCH if inches else 1.0
    positions = {k: tuple(v * scale for v in _vector(t, line)) for k, t in texts.items()}
    return StatusReport(
        state=state,
        substate=int(sub) if sub else None,
        mpos_mm=positions.get("MPos"),
        wpos_mm=positions.get("WPos"),
        wco_mm=positions.get("WCO"),
        fields=fields,
        inches=inches,
    )


def parse_reply(line: str) -> GrblReply:
    """Classify and parse one line; raise `GrblReplyError` for anything else."""
    text = line.strip()
    if text == "ok":
        return GrblReply(ReplyKind.OK, text)
    if numbered := _NUMBERED.match(text):
        kind = ReplyKind.ERROR if numbered.group(1) == "error" else ReplyKind.ALARM
        return GrblReply(kind, text, code=int(numbered.group(2)))
    if text.startswith("<"):
        return GrblReply(ReplyKind.STATUS, text, status=parse_status(text))
    if message := _MESSAGE.match(text):
        return GrblReply(ReplyKind.MESSAGE, text, value=f"{message.group(1)}:{message.group(2)}")
    if setting := _SETTING.match(text):
        return GrblReply(
            ReplyKind.SETTING, text, code=int(setting.group(1)), value=setting.group(2)
        )
    if startup := _STARTUP_LINE.match(text):
        return GrblReply(
            ReplyKind.STARTUP_LINE, text, code=int(startup.group(1)), value=startup.group(2)
        )
    if banner := _BANNER.match(text):
        return GrblReply(ReplyKind.BANNER, text, value=banner.group(1))
    if _STARTUP.match(text):
        return GrblReply(ReplyKind.MESSAGE, text, value=text)
    raise GrblReplyError(f"not a GRBL 1.1 reply: {text!r}")


@dataclass(frozen=True)
class MachineMap:
    """Stage readings ↔ GRBL machine positions of the axis: reading = MPos + `offset_mm`.

    Targets are rounded to whole steps counted from home (`home_reading_mm`, where MPos is on
    the step grid), half away from zero, as GRBL rounds a target.
    """

    offset_mm: float
    steps_per_mm: float
    home_reading_mm: float
    workspace_mm: tuple[float, float] | None  # MPos range allowed by soft limits ($20=1)

    def mpos_mm(self, reading_mm: float) -> float:
        return reading_mm - self.offset_mm

    def reading_mm(self, mpos_mm: float) -> float:
        return mpos_mm + self.offset_mm

    def quantize_mm(self, reading_mm: float) -> float:
        steps = round_half_away((reading_mm - self.home_reading_mm) * self.steps_per_mm)
        return self.home_reading_mm + steps / self.steps_per_mm


class GrblStageDriver(StageBase):
    """The Stage (rig.stage) for one axis of a GRBL 1.1 controller: its wire protocol below a
    `StageBase`, which checks the rules."""

    HOME_COMMAND = "$H"
    HOMING_HINT = "check $23, $27 and the firmware's homing options"
    settings: GrblSettings

    def __init__(
        self,
        settings: GrblSettings,
        port: str | None = None,
        name: str = "",
        geometry: GeometrySettings | None = None,
    ) -> None:
        self.port = port or settings.port
        super().__init__(settings, name or f"grbl:{self.port}", geometry)
        self.axis_index = "XYZ".index(settings.axis)
        self.transport = SerialTransport(self.port, settings.baudrate)
        self.controller_settings: dict[int, float] = {}
        self.startup_lines: dict[int, str] = {}
        self.build_options = ""
        self.modal: tuple[str, ...] = ()
        self.alarm_code: int | None = None
        self._firmware = ""
        self._banner = ""
        self._identified = False
        self._alarm_lock = False
        self._expect_reset = False
        self._after_banner = False
        self._overrides_reset = False
        self.overrides: tuple[int, ...] | None = None
        self._dirty = False
        self._marker = 0
        self._last_position_mm: float | None = None
        self._wco_mm: tuple[float, ...] | None = None
        self._map: MachineMap | None = None
        self._max_speed_mm_s = settings.max_speed_mm_s
        self._accel_mm_s2 = settings.accel_mm_s2

    @property
    def firmware(self) -> str:
        """Banner and build info, e.g. `Grbl 1.1h ['$' for help]; VER:1.1h.20190830:; OPT:…`."""
        return self._firmware

    def _locked(self) -> bool:
        """An alarm, or the alarm lock after a reset, refuses moves until home() or unlock()."""
        return self.alarm_code is not None or self._alarm_lock

    @property
    def identified(self) -> bool:
        """Whether the firmware, settings and startup lines have been read (and checked)."""
        return self._identified

    # connection

    def _do_connect(self) -> None:
        """Open the port, find out the controller's state with `?`, identify it when it is idle
        or in alarm, and check its settings against the profile."""
        try:
            self.transport.open()
        except TransportClosed as exc:
            raise StageDisconnected(self.name, "connect", detail=str(exc)) from exc
        with self.transport.lock:
            self._banner, self._identified, self._map = "", False, None
            self.alarm_code, self._alarm_lock = None, False
            self._overrides_reset, self.overrides, self._wco_mm = False, None, None
            self._connect_once()

    def _retry_transient(self, what: str, attempt: Callable[[], _T]) -> _T:
        for tries_left in range(TRANSIENT_RETRIES, -1, -1):
            try:
                return attempt()
            except (StageTimeout, StageRejected) as exc:
                if tries_left == 0 or not _transient(exc):
                    raise
                self._dirty = True
                log.warning("%s: %s failed (%s); retrying", self.name, what, exc)
        raise AssertionError("unreachable: the last try re-raises")

    def _connect_once(self) -> None:
        status = self._probe("connect", self.settings.connect_timeout_s)
        note = ""
        if status is None:
            self._soft_reset("connect")
            status = self._probe("connect", self.settings.connect_timeout_s)
            if status is None:
                raise StageTimeout(
                    self.name, "?", detail="no status report, even after a soft reset "
                    "(is this a GRBL 1.1?)",
                )  # fmt: skip
            note = (
                "controller was in a critical alarm (hard or soft limit) and ignored '?'; "
                "it was reset and is now locked in alarm; home or unlock it"
            )
        self.found_state = status.state
        powered_up = bool(self._banner) and not note
        self.reset_on_connect = bool(self._banner)
        if status.state == "Alarm":
            self._alarm_lock = True
            if powered_up:
                note = POWER_UP_LOCK
        self.state_note = note or STATE_NOTES.get(status.state, "")
        if status.state in _IDENTIFIABLE:
            self._retry_transient("identification", self._identify)
        if self.state_note:
            level = logging.DEBUG if self.state_note == POWER_UP_LOCK else logging.WARNING
            log.log(level, "%s: %s", self.name, self.state_note)

    def _probe(self, command: str, timeout_s: float) -> StatusReport | None:
        """Ask `?` until a status report comes (banners, alarms and line noise noted or
        skipped); None when nothing answers within `timeout_s`."""
        deadline = time.monotonic() + timeout_s
        self._dirty = True
        while time.monotonic() < deadline:
            self._write(STATUS_QUERY, command)
            until = min(deadline, time.monotonic() + _PROBE_INTERVAL_S)
            while True:
                try:
                    reply = self._next_reply("probe", until)
                except StageRejected as exc:
                    log.debug("%s: ignored line noise on connect: %r", self.name, exc.reply)
                    continue
                if reply is None:
                    break
                if reply.kind is ReplyKind.BANNER:
                    self._banner = reply.line
                elif reply.kind is ReplyKind.ALARM:
                    self._record_alarm(reply.code)
                elif reply.kind is ReplyKind.MESSAGE and _UNLOCK_MESSAGE in reply.value:
                    self._alarm_lock = True
                elif reply.status is not None:
                    return reply.status
        return None

    def _identify(self) -> None:
        """`$I`, `$$`, `$G`, `$N`: firmware, settings, parser state and startup lines."""
        timeout_s = self.settings.connect_timeout_s
        build = [r.value for r in self._command("$I", timeout_s) if r.kind is ReplyKind.MESSAGE]
        version = next((b.split(":")[1] for b in build if b.startswith("VER:")), "")
        if not version and self._banner:
            version = self._banner.split()[1]
        parts = (self._banner, *(b for b in build if b.startswith(("VER:", "OPT:"))))
        self._firmware = "; ".join(part for part in parts if part)
        if not version.startswith(SUPPORTED_VERSION):
            raise StageRejected(
                self.name,
                "$I",
                self._firmware,
                f"unsupported firmware: expected Grbl {SUPPORTED_VERSION}, got {version or 'none'}",
            )
        options = next((b[4:] for b in build if b.startswith("OPT:")), "")
        self.build_options = options.split(",")[0]
        replies = self._command("$$", timeout_s)
        self.controller_settings = {
            r.code: float(r.value)
            for r in replies
            if r.kind is ReplyKind.SETTING and r.code is not None
        }
        self._read_modal(self._command("$G", timeout_s))
        self.startup_lines = {
            r.code: r.value
            for r in self._command("$N", timeout_s)
            if r.kind is ReplyKind.STARTUP_LINE and r.code is not None
        }
        self._check_controller()
        self._identified = True

    def _read_modal(self, replies: list[GrblReply]) -> None:
        report = next((r.value for r in replies if r.value.startswith("GC:")), "")
        self.modal = tuple(report[3:].split())
        if "G20" in self.modal:
            log.info("%s: controller was in inch mode (G20); every move states G21", self.name)

    def _check_controller(self) -> None:
        """Refuse a controller whose settings or startup lines differ from what the profile
        (and the coordinate convention) relies on; derive rates and the machine map."""
        s, i, profile = self.controller_settings, self.axis_index, self.settings
        for line_number, text in self.startup_lines.items():
            if text and _STARTUP_FORBIDDEN.search(text.upper().replace(" ", "")):
                raise StageRejected(
                    self.name,
                    "$N",
                    f"$N{line_number}={text}",
                    f"startup line $N{line_number}={text} changes units or distance mode or "
                    f"moves the machine after every reset; clear it with `$N{line_number}=`",
                )
        expected = profile.derived_controller_settings() | profile.controller_settings_by_number()
        # $22 first: on a controller that cannot home, the homing settings say nothing
        for number, wanted in sorted(expected.items(), key=lambda item: (item[0] != 22, item)):
            have = s.get(number)
            if have is None:
                raise StageRejected(self.name, "$$", "", f"controller does not report ${number}")
            if number == 23:
                bit = 1 << i
                same = (int(have) & bit) == (int(wanted) & bit)
                if number in profile.controller_settings_by_number():
                    same = int(have) == int(wanted)
            else:
                same = abs(have - wanted) <= 1e-6 * max(1.0, abs(wanted))
            if not same and number == 22:
                raise StageRejected(self.name, "$$", f"$22={have:g}", _homing_mismatch(profile))
            if not same:
                raise StageRejected(
                    self.name,
                    "$$",
                    f"${number}={have:g}",
                    f"{_describe_setting(number, i)}: profile says {wanted:g}, controller has "
                    f"${number}={have:g}",
                )
        if (rate := s.get(110 + i)) is not None:
            self._max_speed_mm_s = min(profile.max_speed_mm_s, rate / 60.0)
        if (accel := s.get(120 + i)) is not None:
            self._accel_mm_s2 = accel
        self._map = self._machine_map()

    def _machine_map(self) -> MachineMap:
        s, i = self.controller_settings, self.axis_index
        steps, travel, pulloff = s[100 + i], s.get(130 + i, 0.0), s.get(27, 1.0)
        negative = bool(int(s.get(23, 0)) & (1 << i))
        if not self.settings.homes:  # readings are MPos, from the carriage at the last reset
            return MachineMap(0.0, steps, 0.0, None)
        if "Z" in self.build_options:  # homing force origin: MPos 0 at home
            home_mpos = 0.0
            workspace = (0.0, travel) if negative else (-travel, 0.0)
        else:
            home_mm = -travel + pulloff if negative else -pulloff
            home_mpos = round_half_away(home_mm * steps) / steps
            workspace = (-travel, 0.0)
        home_reading = self.settings.home_reading_mm
        limited = bool(s.get(20, 0)) and travel > 0
        return MachineMap(
            home_reading - home_mpos, steps, home_reading, workspace if limited else None
        )

    def _do_close(self) -> None:
        self.transport.close()

    def notice_unasked(self) -> bool:
        """Read the lines the controller sent while no command was under way (a service calls
        this between requests): a banner or an alarm-lock message marks the position lost at
        once. True when the position was lost by what was read."""
        with self.transport.lock:
            lost = self._position_lost
            while True:
                try:
                    line = self.transport.read_line(_PROBE_INTERVAL_S / 5)
                except TransportClosed as exc:
                    raise StageDisconnected(self.name, "watch", detail=str(exc)) from exc
                if line is None:
                    return self._position_lost and not lost
                try:
                    reply = parse_reply(line)
                except GrblReplyError:
                    self._dirty = True
                    continue
                if reply.kind is ReplyKind.BANNER:
                    self._on_banner("watch", reply, pending=False)
                elif reply.kind is ReplyKind.MESSAGE and _UNLOCK_MESSAGE in reply.value:
                    self._on_unlock_message("watch", reply, pending=False)
                elif reply.kind is ReplyKind.ALARM:
                    self._note_alarm(reply)
                elif reply.status is not None:
                    self._note_report(reply.status)
                else:
                    self._dirty = True  # a late reply: resynchronise before the next line

    # motion

    def _motion_lock(self) -> AbstractContextManager[object]:
        """A move holds the port until it ends (the stop's real-time bytes still go out)."""
        return self.transport.lock

    def _ready_for_motion(self, command: str) -> None:
        """Input that arrived meanwhile (a banner among it) counts before a move; a controller
        busy since before this connection is identified once idle (or refused), and check
        mode refused."""
        self._drain(command)
        if self._position_lost or self._locked():
            return  # the base refuses it as unhomed
        self._ensure_identified(command)
        if self.found_state == "Check":
            raise StageRejected(self.name, command, "<Check>", STATE_NOTES["Check"])

    def _do_move_to(self, target_mm: float) -> Reached:
        machine = self._require_map()
        target_mm = machine.quantize_mm(target_mm)
        mpos_mm = machine.mpos_mm(target_mm)
        decimals = 4 if machine.steps_per_mm <= 5000 else 5
        feed = self._max_speed_mm_s * 60
        command = f"G21 G90 G53 G1 {self.settings.axis}{mpos_mm:.{decimals}f} F{feed:.1f}"
        self._check_workspace(command, mpos_mm, machine)
        self._reset_overrides(command)
        start_mm = self._last_position_mm
        if start_mm is None:
            start_mm = self._reading(self._status(command))
        motion_s = move_duration_s(target_mm - start_mm, self._max_speed_mm_s, self._accel_mm_s2)
        try:
            self._command(command, self.settings.reply_timeout_s)
            self._command("G4 P0", motion_s + self.settings.timeout_margin_s)
        except StageTimeout as exc:
            raise self._stopped_after_timeout(command, exc) from exc
        reached = self._settled_position(command, target_mm)
        self.found_state, self.state_note = "Idle", ""
        return reached

    def _reset_overrides(self, command: str) -> None:
        """Feed and rapid overrides back to 100 % (real-time bytes) before the first move and
        whenever a report showed them elsewhere: the timeouts assume the programmed feed."""
        off = self.overrides is not None and self.overrides[:2] != (100, 100)
        if self._overrides_reset and not off:
            return
        if off and self.overrides is not None:
            feed, rapid = self.overrides[:2]
            log.warning(
                "%s: feed override %d %%, rapid override %d %% (Ov:, left by another program); "
                "set back to 100 %%",
                self.name,
                feed,
                rapid,
            )
        self._write(FEED_OVERRIDE_100 + RAPID_OVERRIDE_100, command)
        self._overrides_reset, self.overrides = True, None

    def _stopped_after_timeout(self, command: str, exc: StageTimeout) -> StageTimeout:
        """The error for a move that timed out: first stop the stage if it still moves (feed
        hold, then the stop sequence), and say what happened."""
        detail = exc.detail
        try:
            state = self._status(command).state
        except StageError as probe:
            detail += f"; no status after it ({probe.detail}): stop it (zcam stage PROFILE stop)"
            return StageTimeout(self.name, exc.command, exc.reply, detail)
        if state not in (*_MOVING, "Hold"):
            return StageTimeout(
                self.name, exc.command, exc.reply, f"{detail}; the stage is {state}"
            )
        try:
            self._write(FEED_HOLD, "!")
            self._settle_hold()
            where = f" at reading {self._reading(self._status('!')):.4f} mm"
        except StageError as stop:
            detail += f"; the stage was still moving ({state}) and stopping it failed: {stop}"
            return StageTimeout(self.name, exc.command, exc.reply, detail)
        finally:
            self._dirty, self._last_position_mm = True, None
        detail += f"; the stage was still moving ({state}): stopped it (feed hold){where}"
        return StageTimeout(self.name, exc.command, exc.reply, detail)

    def _check_workspace(self, command: str, mpos_mm: float, machine: MachineMap) -> None:
        if machine.workspace_mm is None:
            return
        low, high = machine.workspace_mm
        if not low <= mpos_mm <= high:
            raise StageLimit(
                self.name,
                command,
                detail=f"target MPos {mpos_mm:.4f} mm outside the controller's soft-limit "
                f"workspace [{low:g}, {high:g}] mm (${130 + self.axis_index}); check "
                "stage.home_position_mm and the controller's travel",
            )

    def _settled_position(self, command: str, target_mm: float) -> Reached:
        """Where the move ended: Idle, at the read-back (within half the report's last digit,
        which the base adds to the tolerance)."""
        status = self._status(command)
        readback_mm = self._reading(status)
        self._last_position_mm = readback_mm
        if status.state != "Idle":
            raise StageRejected(
                self.name, command, f"<{status.state}>", "motion did not end in Idle"
            )
        return Reached(
            readback_mm,
            target_mm,
            resolution_mm=(0.0001 * MM_PER_INCH if status.inches else GRBL_READBACK_MM) / 2,
            command=command,
            device_position=f"MPos {self._require_map().mpos_mm(readback_mm):.4f}",
        )

    def quantize_mm(self, position_mm: float) -> float:
        """The reading a move to `position_mm` ends at: whole steps from home."""
        return self._require_map().quantize_mm(position_mm)

    def _do_position(self) -> float:
        """The stage reading (mm): the controller's machine position plus the offset."""
        with self.transport.lock:
            self._ensure_identified("?")
            position_mm = self._reading(self._status("?"))
        self._last_position_mm = position_mm
        return position_mm

    def state(self) -> str:
        """The controller's machine state (`Idle`, `Run`, `Hold`, `Alarm`, …)."""
        with self.transport.lock:
            return self._status("?").state

    def _prepare_homing(self) -> int:
        """A controller that cannot take `$H` now is reset or refused (`_prepare_for_line`);
        it then homes the way its `$23` says."""
        self._prepare_for_line("$H")
        negative = bool(int(self.controller_settings.get(23, 0)) & (1 << self.axis_index))
        return -1 if negative else 1

    def _do_home(self) -> Reached:
        """Run `$H` and wait for it (transient faults retried); clears a reset or alarm."""
        return self._retry_transient("homing", self._home_once)

    def _home_once(self) -> Reached:
        self._homed = False
        self._command("$H", self._homing_timeout_s())
        self._position_lost = False
        self.alarm_code = None
        self._alarm_lock = False
        self.found_state, self.state_note = "Idle", ""
        status = self._status("$H")
        reading_mm = self._reading(status)
        self._last_position_mm = reading_mm
        return Reached(reading_mm, command="$H", device_position=status.fields.get("MPos", ""))

    def unlock(self) -> None:
        """Send `$X` (the user's explicit decision): clear the alarm without homing. The
        position is then unverified."""
        with self.transport.lock:
            self._prepare_for_line("$X")
            self._command("$X", self.settings.reply_timeout_s)
            self._unlock_unverified()
            self.alarm_code = None
            self._alarm_lock = False
            self._last_position_mm = None
            self.found_state, self.state_note = "Idle", ""
        log.warning("%s: unlocked without homing ($X): the position is not verified", self.name)

    def resume(self) -> str:
        """Cycle start `~`: leave a completed feed hold (resuming any interrupted move);
        return the state that follows."""
        with self.transport.lock:
            self._write(CYCLE_START, "~")
            deadline = time.monotonic() + self.settings.reply_timeout_s
            status = self._status("~")
            while status.state == "Hold" and time.monotonic() < deadline:
                time.sleep(_STOP_POLL_S)
                status = self._status("~")
            self._dirty = True
            self._last_position_mm = None
            if status.state == "Hold":
                raise StageRejected(
                    self.name, "~", f"<Hold:{status.substate}>", "the feed hold did not end"
                )
            if status.state != self.found_state:
                self.found_state = status.state
                self.state_note = STATE_NOTES.get(status.state, "")
            return status.state

    def _do_stop(self) -> None:
        """Stop motion with deceleration, keeping the position, from any state: feed hold at
        once, wait for the hold to complete, then flush what remains (a soft reset once the
        machine is at rest, which raises no alarm; or `~` when the hold found it idle)."""
        try:
            self._write(FEED_HOLD, "!")
            with self.transport.lock:
                self._settle_hold()
        finally:
            self._last_position_mm = None
            self._dirty = True

    def _settle_hold(self) -> None:
        decel_s = self._max_speed_mm_s / self._accel_mm_s2
        deadline = time.monotonic() + decel_s + self.settings.timeout_margin_s
        resend_at = time.monotonic() + decel_s / 2 + self.settings.reply_timeout_s
        first = ""
        while True:
            try:
                status = self._status("!")
            except StageTimeout:
                log.warning("%s: no status after '!': a critical alarm has stopped it", self.name)
                return
            except StageAlarm as exc:
                log.warning("%s: an alarm stopped the machine: %s", self.name, exc.reply)
                return
            first = first or status.state
            settled = status.state == "Hold" and status.substate == 0
            if settled or status.state in ("Alarm", "Sleep", "Door", "Check", "Home"):
                break
            if status.state == "Idle" and status.state != first:
                return  # a jog cancelled by the hold
            if status.state == "Idle" and first == "Idle" and time.monotonic() > deadline:
                return
            if time.monotonic() > deadline:
                break
            if status.state in ("Run", "Jog") and time.monotonic() > resend_at:
                self._write(FEED_HOLD, "!")
                resend_at = deadline
            time.sleep(_STOP_POLL_S)
        if status.state == "Hold" and status.substate == 0:
            if first == "Idle":
                self._write(CYCLE_START, "~")  # the hold found it idle: nothing to flush
                while status.state == "Hold" and time.monotonic() < deadline:
                    status = self._status("~")
            else:
                self._soft_reset("!")  # flush the planner; at rest, so no alarm
            self.found_state, self.state_note = "Idle", ""
            return
        if status.state == "Home":
            self._soft_reset("!")  # a homing cycle stops only by a reset (ALARM:6)
            self.found_state, self.state_note = "Alarm", "homing was stopped (ALARM:6): home again"
            log.warning("%s: %s", self.name, self.state_note)
            return
        if status.state in ("Run", "Jog", "Hold"):
            self._soft_reset("!")
            limit_s = decel_s + self.settings.timeout_margin_s
            raise StageAlarm(
                self.name,
                "!",
                f"<{status.state}>",
                f"the stage did not come to rest within {limit_s:.2f} s of the feed hold; it was "
                "reset (position not guaranteed): home again",
            )

    def _do_emergency_stop(self) -> None:
        """Soft reset at once: motion halts without deceleration; position must be re-homed."""
        self._expect_reset = True  # before the byte: a reader holding the port may see the banner
        self._write(SOFT_RESET, "ctrl-x")
        with self.transport.lock:
            self._await_banner("ctrl-x")
            self._lose_position()
            self._last_position_mm = None

    # helpers

    def _interrupted(self) -> None:
        self._dirty = True  # a line may be pending: resynchronise before the next one

    def _unhomed_error(self, command: str) -> StageError:
        """Why a move is refused, without sending it: a reset that lost the position, an
        alarm, or no homing cycle that this connection saw since the controller's last reset."""
        if self._position_lost:
            return StageDisconnected(
                self.name,
                command,
                detail="controller reset and lost its position; home() or unlock() first",
            )
        if self._locked():
            meaning = (
                alarm_message(self.alarm_code)
                if self.alarm_code is not None
                else "locked since before this connection"
            )
            code = f"ALARM:{self.alarm_code}" if self.alarm_code is not None else "Alarm"
            return StageAlarm(
                self.name,
                command,
                code,
                f"controller in alarm ({meaning}); home() or unlock() first",
            )
        return StageNotHomed(
            self.name,
            command,
            detail="not homed: this connection has seen no homing cycle since the "
            "controller's last reset (MPos restarts at 0 wherever the carriage is); home() "
            "first, or unlock() to move unverified",
        )

    def _ensure_identified(self, command: str) -> None:
        """Identify a controller that was busy on connect, once it is idle (or refuse)."""
        if self._identified:
            return
        status = self._probe(command, self.settings.reply_timeout_s)
        state = status.state if status is not None else "no answer"
        if status is None or status.state not in _IDENTIFIABLE:
            note = STATE_NOTES.get(state, "controller does not answer '?'")
            raise StageRejected(self.name, command, f"<{state}>", note)
        self.found_state = status.state
        self.state_note = STATE_NOTES.get(status.state, "")
        self._retry_transient("identification", self._identify)

    def _prepare_for_line(self, command: str) -> None:
        """Before `$H`/`$X`: a controller that cannot answer lines is reset (a critical alarm,
        a completed hold or sleep: nothing moves), one that moves is refused; then identify."""
        status = self._probe(command, self.settings.reply_timeout_s)
        if (
            status is None
            or status.state == "Sleep"
            or (status.state == "Hold" and status.substate == 0)
        ):
            self._soft_reset(command)
            status = self._probe(command, self.settings.connect_timeout_s)
            if status is None:
                raise StageTimeout(self.name, command, detail="no status report after a reset")
        if status.state in (*_MOVING, "Hold"):
            raise StageRejected(self.name, command, f"<{status.state}>", STATE_NOTES[status.state])
        self.found_state = status.state
        if not self._identified:
            self._retry_transient("identification", self._identify)

    def _require_map(self) -> MachineMap:
        if self._map is None:
            raise StageRejected(
                self.name,
                "?",
                f"<{self.found_state}>",
                f"controller not identified yet ({self.state_note or 'not connected'})",
            )
        return self._map

    def _homing_timeout_s(self) -> float:
        s = self.controller_settings
        travel_mm = s.get(130 + self.axis_index, self.settings.homing_travel_mm)
        seek_mm_s = s.get(25, self.settings.homing_speed_mm_s * 60) / 60
        feed_mm_s = s.get(24, self.settings.homing_speed_mm_s * 60) / 60
        pulloff_mm = s.get(27, self.settings.homing_pulloff_mm)
        accel = self._accel_mm_s2
        return (
            move_duration_s(1.5 * travel_mm, seek_mm_s, accel)
            + move_duration_s(5 * pulloff_mm, feed_mm_s, accel)
            + 2 * move_duration_s(pulloff_mm, seek_mm_s, accel)
            + self.settings.timeout_margin_s
        )

    def _reading(self, status: StatusReport) -> float:
        return self._require_map().reading_mm(self._machine_position(status))

    def _machine_position(self, status: StatusReport) -> float:
        self._note_report(status)
        if status.mpos_mm is not None:
            return status.mpos_mm[self.axis_index]
        if status.wpos_mm is not None and self._wco_mm is not None:
            return status.wpos_mm[self.axis_index] + self._wco_mm[self.axis_index]
        raise StageRejected(self.name, "?", "", "status reports WPos without a WCO yet")

    def _note_report(self, status: StatusReport) -> None:
        """Keep the work offset (`WCO:`) and the overrides (`Ov:`) a report carries."""
        if status.wco_mm is not None:
            self._wco_mm = status.wco_mm
        if (text := status.fields.get("Ov")) is not None:
            try:
                self.overrides = tuple(int(value) for value in text.split(","))
            except ValueError:
                log.debug("%s: unreadable overrides %r", self.name, text)

    def _write(self, data: bytes, command: str) -> None:
        try:
            self.transport.write(data)
        except TransportClosed as exc:
            raise StageDisconnected(self.name, command, detail=str(exc)) from exc

    def _drain(self, command: str) -> None:
        """Drop input already received, noting a banner or an alarm among it."""
        try:
            dropped = self.transport.flush_input()
        except TransportClosed as exc:
            raise StageDisconnected(self.name, command, detail=str(exc)) from exc
        for raw in re.split(rb"[\r\n]+", dropped):
            line = raw.decode("ascii", "replace").strip()
            if not line:
                continue
            try:
                reply = parse_reply(line)
            except GrblReplyError:
                continue
            if reply.kind is ReplyKind.BANNER:
                self._on_banner(command, reply, pending=False)
            elif reply.kind is ReplyKind.MESSAGE and _UNLOCK_MESSAGE in reply.value:
                self._on_unlock_message(command, reply, pending=False)
            elif reply.kind is ReplyKind.ALARM:
                self._note_alarm(reply)
            elif reply.status is not None:
                self._note_report(reply.status)
        if dropped:
            log.debug("%s: dropped stale input %r", self.name, dropped)

    def _next_reply(self, command: str, deadline: float) -> GrblReply | None:
        """The next parsed line before `deadline`, or None; handles resets and stop requests."""
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return None
            if command not in _UNINTERRUPTED:
                self._check_stop(command)
            try:
                line = self.transport.read_line(min(remaining, _READ_SLICE_S))
            except TransportClosed as exc:
                raise StageDisconnected(self.name, command, detail=str(exc)) from exc
            if line is None:
                continue
            try:
                reply = parse_reply(line)
            except GrblReplyError as exc:
                self._dirty = True
                raise _garbled(self.name, command, line, f"malformed reply ({exc})") from exc
            if reply.kind is ReplyKind.BANNER:
                self._on_banner(command, reply, pending=command not in _QUERIES)
            elif reply.kind is ReplyKind.MESSAGE and _UNLOCK_MESSAGE in reply.value:
                self._on_unlock_message(command, reply, pending=command not in _QUERIES)
            elif reply.kind is not ReplyKind.MESSAGE:
                self._after_banner = False
            return reply

    def _on_banner(self, command: str, reply: GrblReply, pending: bool) -> None:
        """The banner ends every reset: expected after the driver's own (or on connect), else
        the controller reset by itself (power, DTR, another program) and lost its position."""
        self._banner = reply.line
        if self._expect_reset or command == "probe":
            self._expect_reset = False
            self._after_banner = True
            return
        self._reset_seen(command, reply, pending, "banner")

    def _on_unlock_message(self, command: str, reply: GrblReply, pending: bool) -> None:
        """`[MSG:'$H'|'$X' to unlock]` follows the banner of a reset into the alarm lock; one
        that follows no banner shows a reset whose banner was lost."""
        self._alarm_lock = True
        if self._after_banner or command == "probe":
            self._after_banner = False
            return
        self._reset_seen(command, reply, pending, "its alarm-lock message")

    def _reset_seen(self, command: str, reply: GrblReply, pending: bool, sign: str) -> None:
        """A reset that the driver did not cause: the position is lost. When a line of the
        driver's is pending, the reset controller may have taken it as a motion from its new
        zero, so it is soft-reset at once; a status query or a stop just notes it."""
        self._lose_position()
        self._dirty, self._last_position_mm, self._wco_mm = True, None, None
        self._overrides_reset = False
        self._after_banner = reply.kind is ReplyKind.BANNER  # its alarm-lock message may follow
        log.warning("%s: controller reset mid-session (%s): position lost", self.name, sign)
        if not pending:
            if command in _QUERIES:
                return
            raise StageDisconnected(
                self.name,
                command,
                reply.line,
                f"controller reset mid-session ({sign}); position lost: home() or unlock() first",
            )
        self._soft_reset(command)
        raise StageDisconnected(
            self.name,
            command,
            reply.line,
            f"controller reset mid-session ({sign}) while {command!r} was pending; position "
            "lost, and the controller was reset again at once in case it had taken that line "
            "as a motion: home() or unlock() first",
        )

    def _command(self, line: str, timeout_s: float) -> list[GrblReply]:
        """Send one line and wait for its `ok`; return the lines that came before it."""
        with self.transport.lock:
            if self._dirty:
                self._resync(line)
            try:
                self.transport.write_line(line)
            except TransportClosed as exc:
                raise StageDisconnected(self.name, line, detail=str(exc)) from exc
            deadline = time.monotonic() + timeout_s
            collected: list[GrblReply] = []
            while True:
                reply = self._next_reply(line, deadline)
                if reply is None:
                    self._dirty = True
                    raise StageTimeout(self.name, line, detail=f"no 'ok' within {timeout_s:.2f} s")
                if reply.kind is ReplyKind.OK:
                    return collected
                if reply.kind is ReplyKind.ERROR:
                    raise StageRejected(
                        self.name,
                        line,
                        reply.line,
                        f"{reply.line}: {error_message(reply.code or 0)}",
                    )
                self._check_alarm(line, reply)
                if reply.kind is not ReplyKind.STATUS:
                    collected.append(reply)

    def _resync(self, command: str) -> None:
        """Get back in step: end any partial line, send a unique marker (`T<k>`, `$G`) and drop
        every line until its `[GC:…]` report and `ok`. The deadline extends while the
        controller reports motion (the marker waits behind a running `G4 P0`)."""
        self._drain(command)
        self._marker = self._marker % _MAX_TOOL + 1
        tag = f"T{self._marker}"
        self._write(f"\n{tag}\n$G\n".encode("ascii"), command)
        patience_s = self.settings.reply_timeout_s + self.settings.timeout_margin_s
        cap = time.monotonic() + self._homing_timeout_s() + patience_s
        deadline = time.monotonic() + patience_s
        poll_at = time.monotonic() + _RESYNC_POLL_S
        locked = False
        marked = False
        while True:
            now = time.monotonic()
            if now >= deadline:
                raise StageTimeout(
                    self.name, command, detail="out of step with the controller: no answer to "
                    f"the resynchronisation marker ({tag}, $G) within {patience_s:.2f} s",
                )  # fmt: skip
            if now >= poll_at:
                self._write(STATUS_QUERY, command)
                poll_at = now + _RESYNC_POLL_S
            reply = self._next_reply("resync", min(deadline, poll_at))
            if reply is None:
                continue
            if reply.status is not None:
                if reply.status.state in _MOVING:
                    deadline = min(cap, max(deadline, time.monotonic() + patience_s))
                if reply.status.state == "Hold":
                    raise StageRejected(self.name, command, reply.line, STATE_NOTES["Hold"])
                locked = reply.status.state == "Alarm"
            elif reply.kind is ReplyKind.ERROR and reply.code == 9:
                locked = True
            elif reply.kind is ReplyKind.ALARM:
                self._check_alarm(command, reply)
            elif reply.value.startswith("GC:"):
                words = reply.value[3:].split()
                marked = tag in words or locked
                if marked:
                    self.modal = tuple(words)
            elif reply.kind is ReplyKind.OK and marked:
                self._dirty = False
                return

    def _note_alarm(self, reply: GrblReply) -> None:
        self._record_alarm(reply.code)
        self._dirty = True
        self._last_position_mm = None
        if reply.code in _RESETTING_ALARMS:
            self._expect_reset = True

    def _record_alarm(self, code: int | None) -> None:
        """An alarm locks moves; all but a soft-limit or probe alarm also lose the homing."""
        self.alarm_code = code
        if code not in _LOSSLESS_ALARMS:
            self._homed = self._unverified = False

    def _check_alarm(self, command: str, reply: GrblReply) -> None:
        if reply.kind is ReplyKind.ALARM:
            self._note_alarm(reply)
            raise StageAlarm(
                self.name, command, reply.line, f"{reply.line}: {alarm_message(reply.code or 0)}"
            )

    def _status(self, command: str) -> StatusReport:
        """Ask `?` and return the status report (other lines in between are tolerated); with
        WPos reports (`$10=0`), ask again until one has brought the WCO."""
        for _ in range(_WCO_REPORTS):
            status = self._one_status(command)
            self._note_report(status)
            if status.mpos_mm is not None or self._wco_mm is not None:
                return status
        raise StageRejected(
            self.name,
            f"{command} (?)",
            "",
            f"status reports WPos ($10=0) and no WCO in {_WCO_REPORTS} reports",
        )

    def _one_status(self, command: str) -> StatusReport:
        self._drain(command)
        self._write(STATUS_QUERY, command)
        deadline = time.monotonic() + self.settings.reply_timeout_s
        while True:
            reply = self._next_reply(command, deadline)
            if reply is None:
                self._dirty = True
                raise StageTimeout(self.name, f"{command} (?)", detail="no status report")
            self._check_alarm(command, reply)
            if reply.status is not None:
                return reply.status

    def _soft_reset(self, command: str) -> None:
        self._expect_reset = True
        self._write(SOFT_RESET, command)
        self._await_banner(command)

    def _await_banner(self, command: str) -> None:
        deadline = time.monotonic() + self.settings.connect_timeout_s
        while self._expect_reset:
            try:
                reply = self._next_reply(command, deadline)
            except StageRejected:
                continue
            if reply is None:
                self._expect_reset = False
                raise StageTimeout(self.name, command, detail="no banner after soft reset")
            if reply.kind is ReplyKind.ALARM:
                self._record_alarm(reply.code)
                self._alarm_lock = True
            elif reply.kind is ReplyKind.MESSAGE and _UNLOCK_MESSAGE in reply.value:
                self._alarm_lock = True
        self._dirty, self._wco_mm = True, None


def _homing_mismatch(profile: GrblSettings) -> str:
    if profile.homes:
        return (
            'stage.homing = "cycle" (the profile homes the stage), but the controller has $22=0: '
            "homing is disabled, $H cannot run and the position after every reset is wherever "
            'the carriage was; enable it on the controller ($22=1), or set stage.homing = "none" '
            "if the rig has no homing switch"
        )
    return (
        'stage.homing = "none", but the controller has $22=1 (homing enabled: it locks in alarm '
        'after every reset); set $22=0 on it, or stage.homing = "cycle" to home it'
    )


def _describe_setting(number: int, axis: int) -> str:
    names = {
        100 + axis: "steps per mm",
        27: "homing pull-off (stage.homing_pulloff_mm)",
        23: "homing direction bit (stage.home_direction)",
    }
    return names.get(number, f"stage.controller_settings ${number}")
