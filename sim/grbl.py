"""A GRBL 1.1h controller emulator on a pseudo-terminal, as strict as the firmware.

Wire format (gnea/grbl doc/markdown/interface.md, commands.md, jogging.md; behaviour as the
firmware's own sources do it). Every received line ends at `\\r` or at `\\n` (each one ends a
line, so `\\r\\n` is two lines and gets two `ok`) and is answered by one `ok` or `error:N`, in
order, after any `[...]` or `$` lines it prints. Before a line is parsed, spaces and control
characters, `(...)` and `;` comments and `/` are dropped and letters are upper-cased; a line of
more than 79 kept characters answers error:11. Replies end with `\\r\\n`. Real-time bytes are
taken out of the stream wherever they appear and acted on at once: `?` status report, `!` feed
hold, `~` cycle start, 0x18 soft reset, 0x85 jog cancel, and the overrides: 0x90-0x94 feed (reset,
±10 %, ±1 %, within 10-200 %), 0x95-0x97 rapid (100, 50, 25 %), 0x99-0x9D spindle (as feed); the
other bytes 0x80-0xFF (the accessory toggles among them) are swallowed.

Behaviour emulated (each is the firmware's):
- Power-up: the banner `\\r\\nGrbl 1.1h ['$' for help]\\r\\n` after a `boot_s` window in which
  received bytes are lost. With `auto_reset` (default, as an Arduino) opening the port powers the
  board up again, losing the position; without it the machine keeps its state between
  connections: position, modal state (G20), the overrides, a feed hold, an alarm, a move still
  running. With homing enabled (`$22=1`) the machine powers up locked in Alarm (`[MSG:'$H'|'$X'
  to unlock]`), else Idle, running the startup lines (`$N0`, `$N1`, each answered `>line:ok`).
  `power_cycle()` is a brown-out (or a DTR toggle, which resets an Arduino) at any moment: the
  motion halts, the position is lost, and the banner follows the boot window.
- Settings: stock GRBL 1.1h defaults (`$20`-`$23` = 0, so it boots Idle; `$10x` = 250 steps/mm,
  `$11x` = 500 mm/min, `$12x` = 10 mm/s², `$13x` = 200 mm, `$25` = 500 mm/min), checked on write
  as the firmware checks them (error:4 negative, error:6 step pulse, error:10 soft limits without
  homing, error:3 unknown). Stock 1.1h accepts any step rate (`$110=999999` is taken: its
  MAX_STEP_RATE_HZ check is compiled out); `max_step_rate_hz` builds the emulator with it, so
  that a `$10x`/`$11x` pair above that rate answers error:12.
- `$I` answers `[VER:1.1h.20190830:]` and `[OPT:V,15,128]` (variable spindle, 15 planner blocks,
  128-byte serial buffer; no homing-force-origin option). `$G`, `$#`, `$N`, `$Nx=line` (which
  executes the line, so `$N0=G20` also sets inches now), `$C` check mode (leaving it resets),
  `$SLP` sleep (only a reset leaves it, into Alarm), `$RST=$|#|*`, `$X`, `$H`, `$J=`.
- G-code: the parser's steps in order. A block is checked completely before anything changes, so
  a rejected line changes no modal state; the error codes are the firmware's (for example
  `G0 G1 Z1` error:24 before the modal-group check, `G80 Z1` error:31, unused words error:36,
  `N10000000` is the largest line number accepted). G0/G1 (G93/G94, G20/G21, G90/G91, G53),
  G4 dwell, G10 L2/L20, G17-G19, G28/G30 and G28.1/G30.1, G40, G43.1/G49, G54-G59, G61,
  G80, G92/G92.1, M0/M1/M2/M30, M3/M4/M5, M8/M9, F, S, T, N. Work offsets are kept and
  reported (`WPos` with `$10=0`, `|WCO:`); G92 and the tool offset clear on reset, the G54-G59,
  G28 and G30 data persist. Arcs (G2/G3, radius or offset form, in the G17-G19 plane) are
  checked as gc_execute_line checks them (error:22 without a feed rate first, then 26, 32, 33,
  34, 35) and run as mc_arc runs them: chords of at most `$12` deviation, in inverse time at F
  times the chord count as mm/min (as 1.1h plans them). Probing (G38.2-G38.5) runs with no probe
  wired, as on the stage rig: G38.2 and G38.3 move to the target and find no contact (ALARM:5
  for G38.2, none for G38.3), G38.4 and G38.5 fail at once (ALARM:4: the probe is not in
  contact), each followed by `[PRB:x,y,z:0]` and the line's `ok`; ALARM:4 and 5 lock G-code as
  any alarm does. A probe move takes no feed override.
- Motion: each block runs its own rest-to-rest trapezoid (sim.motion) at the `$11x` rates and
  `$12x` accelerations, in real time scaled by `time_scale`; targets are rounded to whole steps
  (half away from zero) and MPos is reported in whole steps. The planner holds 15 blocks and a
  motion line's `ok` waits for room. `G4 P<s>` answers once every queued move has finished and
  the dwell has passed; so do M3/M4/M5 and M8/M9 when they change the spindle or coolant state.
- Status report `<State|MPos:x,y,z|Bf:15,128|FS:feed,speed|Pn:Z|WCO:x,y,z|Ov:100,100,100>`:
  `$10` bit 0 picks MPos or WPos, bit 1 adds `Bf:`; `Pn:` appears while a limit switch is pressed;
  `|WCO:` on the first report after a reset, then every 10th (every 30th while busy) and right
  after an offset changes; `|Ov:` on the report after a `|WCO:` one, then every 10th (20th busy).
  `$13=1` reports inches with 4 decimals. States: Idle, Run, Jog, Hold:1 (decelerating), Hold:0,
  Home, Alarm, Check, Sleep. `Ov:` gives the overrides; a change puts it in the next report.
- Overrides: a feed override scales a G1 block's feed (capped at the `$11x` rates), a rapid
  override the G0 rate; jogs, homing and probing take none. Every reset restores 100 %. A
  change applies to the blocks that start after it (the firmware also replans the running one;
  only the client on the port can change it, and zcam's driver does so only at rest).
- Feed hold: `!` decelerates; a report asked for right after it (within `HOLD_LATENCY_S`) still
  shows the state from before the hold, as the firmware's main loop applies the hold after the
  report it had prepared. During a hold no line is answered until `~` or a reset (`$$` gets its error:8 only after
  `~`). `~` resumes once the hold is complete. On an idle machine `!` gives Hold:0 at once. `!` in a
  jog cancels it (as 0x85).
- Limits: GRBL's workspace with soft limits (`$20=1`) is [−`$13x`, 0] in machine coordinates; a
  G-code target outside raises ALARM:2 (after a controlled stop if moving), a jog target outside
  answers error:15. Homing (`$H`) seeks the switch at `$25` toward `$23`'s direction (a set bit
  homes that axis toward negative) over 1.5 × `$13x`, pulls off `$27`, locates the switch again at
  `$24` within 5 × `$27`, pulls off again, and sets MPos to −`$27` (homing toward positive) or
  −`$13x` + `$27` (toward negative); startup lines then run. A switch not found raises ALARM:9, one
  still pressed after the pull-off ALARM:8; either is followed by the homing's `ok`, a reset and
  the banner. With `$21=1` the carriage reaching a limit switch halts it at once with ALARM:1.
  ALARM:1 and ALARM:2 are critical: `[MSG:Reset to continue]`, then nothing is answered, not
  even `?`, and input is discarded until 0x18.
- Soft reset: while moving it raises ALARM:3 (ALARM:6 while homing) and the machine stays in
  Alarm; a line still waiting for its `ok` (a dwell, homing, a full planner, a soft-limit line)
  gets it as the firmware unwinds, before or after the ALARM:3 line (`reset_reply_order`), always
  before the banner. Parser modes return to their defaults, G92 offsets clear, startup lines run.
- A disconnect fault cuts the board's power with its USB link: motion halts where it is, and the
  board powers up (position lost) when the port is opened again (`replug()`).

The physical stage axis (`stage_axis`) carries the mechanics truth of sim.motion: `position_mm()`
is what GRBL believes (MPos), `carriage_mm()` the true carriage position, with `steps_error_rel`
and `backlash_mm`, in a frame of the caller's choosing: a homing cycle with the initial settings
leaves the motor at `home_motor_mm` (the carriage rides on the motor when pushed toward +, trails
it by the backlash when pushed toward −), which places the home switch; the switch at the far end
of the axis sits one pull-off beyond the far end of the soft-limit workspace. The carriage powers
up at `power_on_carriage_mm` (default: where homing leaves the motor). Other axes move
without mechanics and home at once. `carriage_span_mm()` is the range the carriage has covered.
"""

from __future__ import annotations

import math
import re
import time
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, replace
from typing import Literal

from zcam.config.errors import InputError
from zcam.sim.faults import Faults, FaultState
from zcam.sim.motion import Mechanics, Motion, Projected, Stopping, Trapezoid
from zcam.sim.pty import PtyDevice

AXES = "XYZ"
BANNER = b"\r\nGrbl 1.1h ['$' for help]\r\n"
UNLOCK_MESSAGE = "[MSG:'$H'|'$X' to unlock]"
CRITICAL_MESSAGE = "[MSG:Reset to continue]"
BUILD_INFO = ("[VER:1.1h.20190830:]", "[OPT:V,15,128]")
HELP = "[HLP:$$ $# $G $I $N $x=val $Nx=line $J=line $SLP $C $X $H ~ ! ? ctrl-x]"
PLANNER_BLOCKS = 15
SERIAL_RX_BYTES = 128
LINE_MAX_CHARS = 79
MAX_LINE_NUMBER = 10_000_000
MAX_TOOL_NUMBER = 255
OVERRIDE_RANGE_PCT = (10, 200)
RAPID_OVERRIDES_PCT = {0x95: 100, 0x96: 50, 0x97: 25}
FEED_OVERRIDE_STEPS = {0x91: 10, 0x92: -10, 0x93: 1, 0x94: -1}
SPINDLE_OVERRIDE_STEPS = {0x9A: 10, 0x9B: -10, 0x9C: 1, 0x9D: -1}
ARC_ANGULAR_TRAVEL_EPSILON = 5e-7
PROBE_MODES = {382: "toward", 383: "toward", 384: "away", 385: "away"}  # G38.2-G38.5
PROBE_NO_ERROR = (383, 385)
N_STARTUP_LINES = 2
EEPROM_LINE_BYTES = 80
N_COORDINATE_SYSTEMS = 6
HOMING_SEARCH_SCALE = 1.5
HOMING_LOCATE_SCALE = 5.0
WCO_REFRESH = {"idle": 10, "busy": 30}
OVR_REFRESH = {"idle": 10, "busy": 20}
MM_PER_INCH = 25.4
HOLD_LATENCY_S = 0.02
"""A report asked for within this long (wall clock) after `!` shows the state from before."""
M0_PAUSE = -1  # the parser's program-flow code for M0 (0 means running)

DEFAULT_TABLE: dict[int, float] = {
    0: 10, 1: 25, 2: 0, 3: 0, 4: 0, 5: 0, 6: 0, 10: 1, 11: 0.010, 12: 0.002, 13: 0,
    20: 0, 21: 0, 22: 0, 23: 0, 24: 25.0, 25: 500.0, 26: 250, 27: 1.0,
    30: 1000, 31: 0, 32: 0,
    100: 250.0, 101: 250.0, 102: 250.0, 110: 500.0, 111: 500.0, 112: 500.0,
    120: 10.0, 121: 10.0, 122: 10.0, 130: 200.0, 131: 200.0, 132: 200.0,
}  # fmt: skip
INTEGER_SETTINGS = frozenset({0, 1, 2, 3, 4, 5, 6, 10, 13, 20, 21, 22, 23, 26, 30, 31, 32})
BOOLEAN_SETTINGS = frozenset({4, 5, 6, 13, 20, 21, 22, 32})

OK = 0
E_LETTER, E_NUMBER, E_STATEMENT, E_NEGATIVE, E_SETTING_DISABLED = 1, 2, 3, 4, 5
E_STEP_PULSE, E_IDLE, E_LOCKED, E_SOFT_NEEDS_HOMING, E_OVERFLOW, E_STEP_RATE = 6, 8, 9, 10, 11, 12
E_JOG_TRAVEL, E_JOG_INVALID, E_UNSUPPORTED, E_MODAL, E_FEED, E_INTEGER = 15, 16, 20, 21, 22, 23
E_LINE_LENGTH = 14
E_AXIS_CONFLICT, E_REPEATED, E_NO_AXIS_WORDS, E_LINE_NUMBER, E_VALUE_MISSING = 24, 25, 26, 27, 28
E_COORD_SYSTEM, E_G53_MOTION, E_AXIS_WORDS_EXIST, E_UNUSED, E_TLO_AXIS, E_MAX_VALUE = (
    29, 30, 31, 36, 37, 38,
)  # fmt: skip
E_NO_AXIS_WORDS_IN_PLANE, E_INVALID_TARGET, E_ARC_RADIUS, E_NO_OFFSETS_IN_PLANE = 32, 33, 34, 35
A_HARD_LIMIT, A_SOFT_LIMIT, A_ABORT, A_HOMING_RESET, A_PULLOFF, A_NOT_FOUND = 1, 2, 3, 6, 8, 9
A_PROBE_INITIAL, A_PROBE_CONTACT = 4, 5
PLANE_AXES = {17: (0, 1, 2), 18: (2, 0, 1), 19: (1, 2, 0)}  # (axis 0, axis 1, linear axis)

Vector = tuple[float, float, float]
ZERO: Vector = (0.0, 0.0, 0.0)
_WORD = re.compile(r"([A-Z])([-+]?(?:\d+\.?\d*|\.\d+))?")
_VALUE_LETTERS = "FIJKLNPRSTXYZ"
_IDLE_REPORT_STATES = ("Idle", "Alarm", "Check", "Sleep")


@dataclass(frozen=True)
class GrblEmulatorSettings:
    """The emulated machine: timing, mechanics truth, where homing leaves the carriage,
    port behaviour and `$` setting overrides of the stock defaults."""

    time_scale: float = 1.0
    steps_error_rel: float = 0.0
    backlash_mm: float = 0.0
    home_motor_mm: float = 0.0
    power_on_carriage_mm: float | None = None
    stage_axis: str = "Z"
    overrides: Mapping[int, float] = field(default_factory=dict)
    boot_s: float = 0.02
    auto_reset: bool = True
    reset_reply_order: Literal["alarm-ok", "ok-alarm"] = "alarm-ok"
    max_step_rate_hz: float | None = None

    def __post_init__(self) -> None:
        if self.stage_axis not in AXES:
            raise InputError(f"stage_axis: expected one of X, Y, Z, got {self.stage_axis!r}")
        unknown = sorted(set(self.overrides) - set(DEFAULT_TABLE))
        if unknown:
            raise InputError(f"overrides: unknown GRBL settings {unknown}")
        if self.boot_s < 0:
            raise InputError(f"boot_s: expected >= 0, got {self.boot_s}")
        if self.max_step_rate_hz is not None and not self.max_step_rate_hz > 0:
            raise InputError(f"max_step_rate_hz: expected > 0 or None, got {self.max_step_rate_hz}")
        if self.reset_reply_order not in ("alarm-ok", "ok-alarm"):
            raise InputError(
                f"reset_reply_order: expected 'alarm-ok' or 'ok-alarm', got {self.reset_reply_order!r}"
            )


class _GcodeError(Exception):
    def __init__(self, code: int) -> None:
        super().__init__(code)
        self.code = code


@dataclass
class _Block:
    """One planned motion (machine coordinates, mm, on the step grid)."""

    target: Vector
    rate_mm_min: float | None
    jog: bool
    queued_s: float
    stalls: bool = False
    overridden: bool = True  # False for a probe move (jogs take no override either)


@dataclass
class _Segment:
    """One motion of the tool point: `origin + unit · s(t)` with s a path motion."""

    path: Motion
    origin: Vector
    unit: Vector
    kind: str  # block, stop, or a homing phase: seek, pull, locate
    block: _Block | None = None
    stall_s: float | None = None
    limit_s: float | None = None
    switch_s: float | None = None

    def position(self, t_s: float) -> Vector:
        s = self.path.position_mm(t_s)
        x, y, z = (o + u * s for o, u in zip(self.origin, self.unit, strict=True))
        return (x, y, z)

    def next_event(self) -> tuple[float, str]:
        events = [(self.path.end_s, "end")]
        for t_s, kind in ((self.stall_s, "stall"), (self.limit_s, "limit")):
            if t_s is not None:
                events.append((t_s, kind))
        if self.switch_s is not None:
            events.append((self.switch_s, "switch"))
        return min(events)


@dataclass
class _Modal:
    """The g-code parser state (GRBL's gc_state): modes, feed, speed, offsets, position (mm)."""

    motion: int = 0
    coord: int = 0
    plane: int = 17
    inches: bool = False
    absolute: bool = True
    inverse_time: bool = False
    spindle: int = 5
    flood: bool = False
    tool: int = 0
    feed_mm_min: float = 0.0
    speed: float = 0.0
    program_flow: int = 0
    tlo_mm: float = 0.0
    g92: Vector = ZERO
    position: Vector = ZERO


@dataclass
class _Step:
    """One action of an executing line, in the firmware's order of execution."""

    kind: str  # sync, dwell, move, call, hold, home, probe, probe_end
    dwell_s: float = 0.0
    block: _Block | None = None
    action: Callable[[], None] | None = None
    code: int = 0  # a probe's motion mode (382-385)


@dataclass
class _Exec:
    """The line being executed: its `ok` is sent once every step has run."""

    command: int
    steps: deque[_Step]
    dwell_end_s: float | None = None
    blocked: bool = False  # a soft-limit alarm: the ok comes only when the reset unwinds it


class GrblEmulator(PtyDevice):
    """GRBL 1.1h behind a pty; see the module docstring. Use as a context manager."""

    def __init__(
        self, settings: GrblEmulatorSettings | None = None, faults: Faults | None = None
    ) -> None:
        self.config = settings or GrblEmulatorSettings()
        self.faults = faults or Faults()
        super().__init__("grbl", self.config.time_scale, self.faults.reply_delay_s)
        self._fault = FaultState(self.faults)
        self._table = dict(DEFAULT_TABLE) | {k: float(v) for k, v in self.config.overrides.items()}
        self._axis = AXES.index(self.config.stage_axis)
        power_on = self.config.power_on_carriage_mm
        start_mm = self.config.home_motor_mm if power_on is None else power_on
        self._mech = Mechanics(self.config.steps_error_rel, self.config.backlash_mm, start_mm)
        self._home_switch_mm, self._far_switch_mm = self._place_switches()
        self._steps = [0, 0, 0]
        self._pos: Vector = ZERO
        self._commands = 0
        self._line = bytearray()
        self._overflow = False
        self._comment = ""
        self._lines: deque[tuple[int, str]] = deque()
        self._queue: deque[_Block] = deque()
        self._segment: _Segment | None = None
        self._homing: deque[tuple[str, float, float]] = deque()
        self._resume: _Block | None = None
        self._after_stop = "hold"
        self._exec: _Exec | None = None
        self._t_free = 0.0
        self._boot_until: float | None = None
        self._critical = False
        self._hold_complete = False
        self._shown_state: str | None = None
        self._shown_until = 0.0
        self._wco_counter = 0
        self._ovr_counter = 0
        self._overrides_pct = [100, 100, 100]  # feed, rapid, spindle
        self._probe_position: Vector = ZERO
        self._probe_succeeded = False
        self._coord_data: list[Vector] = [ZERO] * N_COORDINATE_SYSTEMS
        self._g28: Vector = ZERO
        self._g30: Vector = ZERO
        self._startup = [""] * N_STARTUP_LINES
        self._user_info = ""
        self._gc = _Modal()
        self._state = "Alarm" if self._homing_enabled else "Idle"

    # -- public accessors -----------------------------------------------------------------

    def position_mm(self) -> float:
        """GRBL's machine position (MPos) of the stage axis, in mm, in whole steps."""
        with self._lock:
            now = self.now_s()
            self._advance(now)
            return self._reported_positions(now)[self._axis]

    def carriage_mm(self) -> float:
        """The true carriage position of the stage axis, in mm."""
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

    def state(self) -> str:
        """The state word the machine is in now (e.g. `Idle`, `Hold:0`)."""
        with self._lock:
            self._advance(self.now_s())
            return self._state_word()

    def setting(self, number: int) -> float:
        """The current value of `$number`."""
        with self._lock:
            return self._table[number]

    def overrides_pct(self) -> tuple[int, int, int]:
        """The feed, rapid and spindle overrides now, in %."""
        with self._lock:
            feed, rapid, spindle = self._overrides_pct
            return feed, rapid, spindle

    def power_cycle(self) -> None:
        """A brown-out, or a DTR toggle that resets an Arduino, now: the steppers halt where
        they are, the position is lost, and the banner comes after the boot window."""
        with self._lock:
            self._power_up()

    @property
    def home_switch_mm(self) -> float:
        """The true carriage position at which the homing switch of the stage axis trips."""
        return self._home_switch_mm

    # -- PtyDevice hooks ------------------------------------------------------------------

    def _on_connect(self) -> None:
        if self.config.auto_reset:
            self._power_up()

    def _on_unplug(self) -> None:
        # The board is powered by its USB link: pulling the cable halts the steppers where they
        # are; it powers up again (position lost) when its port is next opened.
        now = self.now_s()
        self._commit(now)
        self._exec = None
        self._clear_motion_and_input()
        self._state = "Idle"

    def _busy(self) -> bool:
        return self._segment is not None or self._boot_until is not None or self._exec is not None

    def _next_event_s(self) -> float | None:
        now = self.now_s()
        due = []
        if self._boot_until is not None:
            due.append(self._boot_until - time.monotonic())
        if self._segment is not None:
            due.append((self._segment.next_event()[0] - now) * self.time_scale)
        if self._exec is not None and self._exec.dwell_end_s is not None:
            due.append((self._exec.dwell_end_s - now) * self.time_scale)
        return min(due, default=None)

    def _on_tick(self) -> None:
        if self._boot_until is not None and time.monotonic() >= self._boot_until:
            self._boot_until = None
            self._greet()
        now = self.now_s()
        self._advance(now)
        self._pump(now)

    def _on_bytes(self, data: bytes) -> None:
        if self._boot_until is not None:
            return
        now = self.now_s()
        self._advance(now)
        for byte in data:
            if byte >= 0x80 or byte in b"?!~\x18":
                self._realtime(byte, now)
            elif self._critical:
                continue
            elif byte in b"\r\n":
                self._end_line()
            else:
                self._take(chr(byte))
        self._pump(now)

    # -- settings helpers -----------------------------------------------------------------

    @property
    def _homing_enabled(self) -> bool:
        return bool(self._table[22])

    def _steps_per_mm(self, axis: int) -> float:
        return self._table[100 + axis]

    def _max_rate_mm_s(self, axis: int) -> float:
        return self._table[110 + axis] / 60.0

    def _accel(self, axis: int) -> float:
        return self._table[120 + axis]

    def _travel(self, axis: int) -> float:
        return self._table[130 + axis]

    def _pulloff(self) -> float:
        return self._table[27]

    def _homes_negative(self, axis: int) -> bool:
        return bool(int(self._table[23]) & (1 << axis))

    def _inch_reports(self) -> bool:
        return bool(self._table[13])

    def _place_switches(self) -> tuple[float, float]:
        """(home, far) switch carriage positions for the initial settings, such that a homing
        cycle leaves the motor at `home_motor_mm`: the final pull-off moves the motor by `$27`
        scaled by the steps error, and a carriage pushed toward − trails the motor by the
        backlash (sim.motion), so the switch it trips when homing toward − sits that much
        higher. The far switch sits one pull-off beyond the far end of the workspace."""
        sign = -1.0 if self._homes_negative(self._axis) else 1.0
        gain = 1.0 + self.config.steps_error_rel
        pulloff, travel = self._pulloff(), self._travel(self._axis)
        home_motor = self.config.home_motor_mm
        trail = self.config.backlash_mm if sign < 0 else 0.0
        home = home_motor + sign * pulloff * gain + trail
        far = home_motor - sign * ((travel - pulloff) * gain + pulloff)
        return home, far

    def _home_mpos(self, axis: int) -> float:
        """The machine position GRBL sets for a homed axis (after the pull-off), on its steps."""
        pulloff = self._pulloff()
        mm = -self._travel(axis) + pulloff if self._homes_negative(axis) else -pulloff
        return _round_half_away(mm * self._steps_per_mm(axis)) / self._steps_per_mm(axis)

    # -- output ---------------------------------------------------------------------------

    def _push(self, text: str) -> None:
        self._write(text.encode("ascii") + b"\r\n")

    def _reply(self, command: int, text: str) -> None:
        line = self._fault.filter_reply(command, text.encode("ascii") + b"\r\n")
        if line is not None:
            self._write(line)

    def _finish(self, command: int, code: int) -> None:
        self._reply(command, "ok" if code == OK else f"error:{code}")
        if self._fault.disconnects_after(command):
            self._unplug_when_read()

    def _greet(self) -> None:
        """The end of a reset or power-up: banner, then the alarm lock or the startup lines."""
        self._write(BANNER)
        if self._state in ("Alarm", "Sleep"):
            self._state = "Alarm"
            self._push(UNLOCK_MESSAGE)
        else:
            self._state = "Idle"
            self._run_startup_lines()

    def _run_startup_lines(self) -> None:
        for text in self._startup:
            if text:
                self._push(f">{text}:{_status_text(self._execute_startup(text))}")

    def _execute_startup(self, text: str) -> int:
        try:
            steps = self._gcode(text, jog=False)
        except _GcodeError as exc:
            return exc.code
        for step in steps:
            if step.kind == "call" and step.action is not None:
                step.action()
            elif step.kind == "move" and step.block is not None:
                self._queue_block(step.block, self.now_s())
        return OK

    def _status_report(self, now: float) -> str:
        machine = self._reported_positions(now)
        wco = self._wco()
        mask = int(self._table[10])
        if mask & 1:
            frame, coords = "MPos", machine
        else:
            frame, coords = "WPos", _sub(machine, wco)
        stale = self._shown_state is not None and time.monotonic() <= self._shown_until
        state = self._shown_state if stale and self._shown_state else self._state_word()
        self._shown_state = None
        fields = [state, f"{frame}:{self._format_axes(coords)}"]
        if mask & 2:
            used = len(self._queue) + (self._segment is not None)
            fields.append(f"Bf:{PLANNER_BLOCKS - used},{SERIAL_RX_BYTES}")
        speed_mm_min = 0.0
        if self._segment is not None:
            speed_mm_min = abs(self._segment.path.velocity_mm_s(now)) * 60.0
        spindle = self._gc.speed * self._overrides_pct[2] / 100 if self._gc.spindle != 5 else 0.0
        fields.append(f"FS:{self._format_rate(speed_mm_min)},{round(spindle)}")
        if self._switch_pressed(now):
            fields.append(f"Pn:{AXES[self._axis]}")
        busy = "idle" if self._state in _IDLE_REPORT_STATES else "busy"
        if self._wco_counter > 0:
            self._wco_counter -= 1
        else:
            self._wco_counter = WCO_REFRESH[busy] - 1
            if self._ovr_counter == 0:
                self._ovr_counter = 1
            fields.append(f"WCO:{self._format_axes(wco)}")
        if self._ovr_counter > 0:
            self._ovr_counter -= 1
        else:
            self._ovr_counter = OVR_REFRESH[busy] - 1
            fields.append("Ov:" + ",".join(str(pct) for pct in self._overrides_pct))
            accessories = "S" if self._gc.spindle == 3 else "C" if self._gc.spindle == 4 else ""
            accessories += "F" if self._gc.flood else ""
            if accessories:
                fields.append(f"A:{accessories}")
        return "<" + "|".join(fields) + ">"

    def _format_axes(self, values: Vector) -> str:
        if self._inch_reports():
            return ",".join(f"{round(v / MM_PER_INCH, 4) + 0.0:.4f}" for v in values)
        return ",".join(f"{round(v, 3) + 0.0:.3f}" for v in values)

    def _format_rate(self, mm_min: float) -> str:
        if self._inch_reports():
            return f"{mm_min / MM_PER_INCH:.1f}"
        return f"{round(mm_min)}"

    def _state_word(self) -> str:
        if self._state == "Hold":
            return "Hold:0" if self._hold_complete else "Hold:1"
        return self._state

    def _switch_pressed(self, now: float) -> bool:
        carriage = self._mech.carriage_mm(now)
        sign = -1.0 if self._homes_negative(self._axis) else 1.0
        tol = 1e-9
        return (
            sign * (carriage - self._home_switch_mm) >= -tol
            or sign * (self._far_switch_mm - carriage) >= -tol
        )

    # -- positions and motion -------------------------------------------------------------

    def _positions(self, now: float) -> Vector:
        if self._segment is None:
            return self._pos
        return self._segment.position(now)

    def _reported_positions(self, now: float) -> Vector:
        """Machine positions in whole steps (as GRBL counts them)."""
        x, y, z = (
            _round_half_away(p * self._steps_per_mm(i)) / self._steps_per_mm(i)
            for i, p in enumerate(self._positions(now))
        )
        return (x, y, z)

    def _on_steps(self, target: Vector) -> Vector:
        x, y, z = (
            _round_half_away(t * self._steps_per_mm(i)) / self._steps_per_mm(i)
            for i, t in enumerate(target)
        )
        return (x, y, z)

    def _wco(self) -> Vector:
        x, y, z = (
            c + g for c, g in zip(self._coord_data[self._gc.coord], self._gc.g92, strict=True)
        )
        return (x, y, z + self._gc.tlo_mm)

    def _start_segment(
        self, path: Motion, unit: Vector, kind: str, block: _Block | None = None
    ) -> _Segment:
        segment = _Segment(path, self._pos, unit, kind, block)
        self._mech.begin(Projected(path, self._pos[self._axis], unit[self._axis]))
        if kind == "block" and block is not None and block.stalls:
            length = path.target_mm - path.start_mm
            segment.stall_s = path.time_at_mm(path.start_mm + self.faults.stall_fraction * length)
        if kind in ("seek", "locate"):
            segment.switch_s = self._mech.time_carriage_reaches(self._home_switch_mm)
        elif self._table[21] and kind in ("block", "stop"):
            hits = [
                self._mech.time_carriage_reaches(x)
                for x in (self._home_switch_mm, self._far_switch_mm)
            ]
            times = [t for t in hits if t is not None]
            segment.limit_s = min(times) if times else None
        self._segment = segment
        return segment

    def _start_block(self, block: _Block, start_s: float) -> None:
        delta = [t - p for t, p in zip(block.target, self._pos, strict=True)]
        length = math.sqrt(sum(d * d for d in delta))
        if length == 0.0:
            self._pos = block.target
            return
        ux, uy, uz = (d / length for d in delta)
        unit = (ux, uy, uz)
        rapid_mm_s = math.inf
        for axis, u in enumerate(unit):
            if u != 0.0:
                rapid_mm_s = min(rapid_mm_s, self._max_rate_mm_s(axis) / abs(u))
        feed_pct, rapid_pct, _ = self._overrides_pct
        if not block.rate_mm_min:  # a rapid (G0, G28, G30): the rapid override
            speed = rapid_mm_s * rapid_pct / 100
        else:  # plan_compute_profile_nominal_speed: feed override, capped at the rapid rate
            scale = feed_pct / 100 if block.overridden and not block.jog else 1.0
            speed = min(block.rate_mm_min / 60.0 * scale, rapid_mm_s)
        path = Trapezoid(0.0, length, speed, self._path_accel(unit), start_s)
        self._start_segment(path, unit, "block", block)

    def _start_homing_phase(self, start_s: float) -> None:
        kind, distance_mm, rate_mm_min = self._homing.popleft()
        unit = [0.0, 0.0, 0.0]
        unit[self._axis] = 1.0 if distance_mm >= 0 else -1.0
        speed = min(rate_mm_min / 60.0, self._max_rate_mm_s(self._axis))
        path = Trapezoid(0.0, abs(distance_mm), speed, self._accel(self._axis), start_s)
        self._start_segment(path, (unit[0], unit[1], unit[2]), kind)

    def _begin_stop(self, now: float, after: str) -> None:
        """Decelerate the current segment to rest; `after` says what follows."""
        segment = self._segment
        if segment is None or segment.kind == "stop":
            self._after_stop = after if segment is not None else self._after_stop
            return
        self._commit(now)
        speed = segment.path.velocity_mm_s(now)
        self._resume = segment.block
        stop = Stopping(0.0, speed, self._path_accel(segment.unit), now)
        self._after_stop = after
        self._start_segment(stop, segment.unit, "stop", segment.block).stall_s = None

    def _path_accel(self, unit: Vector) -> float:
        accel = math.inf
        for axis, u in enumerate(unit):
            if u != 0.0:
                accel = min(accel, self._accel(axis) / abs(u))
        return accel if math.isfinite(accel) else 1.0

    def _commit(self, t_s: float) -> None:
        """Freeze the current segment's position at `t_s` and drop the segment."""
        if self._segment is not None:
            self._pos = self._segment.position(t_s)
            self._mech.halt(t_s)
            self._segment = None
            self._t_free = t_s

    def _advance(self, now: float) -> None:
        """Run every motion event up to `now`, in time order."""
        while True:
            segment = self._segment
            if segment is None:
                if not self._start_next(now):
                    return
                continue
            t_event, kind = segment.next_event()
            if t_event > now:
                return
            self._commit(t_event)
            if kind == "end":
                self._segment_done(segment)
            elif kind == "switch":
                self._switch_found(segment)
            else:
                self._critical_alarm(A_HARD_LIMIT)

    def _start_next(self, now: float) -> bool:
        if self._homing:
            self._start_homing_phase(self._t_free)
            return True
        if self._state in ("Run", "Jog") and self._queue:
            block = self._queue.popleft()
            self._start_block(block, max(self._t_free, block.queued_s))
            return True
        if self._state in ("Run", "Jog"):
            self._state = "Idle"
        return False

    def _segment_done(self, segment: _Segment) -> None:
        if segment.kind == "block":
            self._pos = segment.block.target if segment.block is not None else self._pos
        elif segment.kind == "stop":
            self._stopped()
        elif segment.kind in ("seek", "locate"):
            self._homing_failed(A_NOT_FOUND)
        elif segment.kind == "pull":
            if self._switch_pressed(self._t_free):
                self._homing_failed(A_PULLOFF)
            elif not self._homing:
                self._homed()

    def _switch_found(self, segment: _Segment) -> None:
        """The switch tripped during a seek or locate: the steppers stop at once."""
        del segment
        if not self._homing:
            self._homing_failed(A_NOT_FOUND)

    def _homed(self) -> None:
        homed = [self._home_mpos(i) for i in range(3)]
        self._pos = (homed[0], homed[1], homed[2])
        self._mech.reference(self._pos[self._axis])
        self._gc.position = self._pos
        self._state = "Idle"

    def _homing_failed(self, code: int) -> None:
        """ALARM:code, then the `$H` line's ok and a reset (as limits_go_home unwinds)."""
        self._homing.clear()
        self._state = "Alarm"
        self._push(f"ALARM:{code}")
        self._release_exec()
        self._reset_machine()
        self._greet()

    def _stopped(self) -> None:
        after = self._after_stop
        if after == "soft_alarm":
            self._critical_alarm(A_SOFT_LIMIT)
        elif after == "jog_cancel":
            self._queue.clear()
            self._resume = None
            self._gc.position = self._pos
            self._state = "Idle"
        else:
            self._hold_complete = True

    def _critical_alarm(self, code: int) -> None:
        self._queue.clear()
        self._homing.clear()
        self._resume = None
        self._gc.position = self._pos
        self._state = "Alarm"
        self._critical = True
        if self._exec is not None:
            self._exec.blocked = True
        self._push(f"ALARM:{code}")
        self._push(CRITICAL_MESSAGE)

    # -- real-time commands ---------------------------------------------------------------

    def _realtime(self, byte: int, now: float) -> None:
        if self._critical and byte != 0x18:
            return
        if byte == ord("?"):
            self._push(self._status_report(now))
        elif byte == ord("!"):
            self._feed_hold(now)
        elif byte == ord("~"):
            self._cycle_start()
        elif byte == 0x18:
            self._soft_reset(now)
        elif byte == 0x85 and self._state == "Jog":
            self._begin_stop(now, "jog_cancel")
        elif 0x90 <= byte <= 0x9D:
            self._override(byte)

    def _override(self, byte: int) -> None:
        """A feed, rapid or spindle override command; a change shows in the next report."""
        feed, rapid, spindle = self._overrides_pct
        low, high = OVERRIDE_RANGE_PCT
        if byte == 0x90:
            feed = 100
        elif byte in FEED_OVERRIDE_STEPS:
            feed = min(max(feed + FEED_OVERRIDE_STEPS[byte], low), high)
        elif byte in RAPID_OVERRIDES_PCT:
            rapid = RAPID_OVERRIDES_PCT[byte]
        elif byte == 0x99:
            spindle = 100
        elif byte in SPINDLE_OVERRIDE_STEPS:
            spindle = min(max(spindle + SPINDLE_OVERRIDE_STEPS[byte], low), high)
        if [feed, rapid, spindle] != self._overrides_pct:
            self._overrides_pct = [feed, rapid, spindle]
            self._ovr_counter = 0

    def _feed_hold(self, now: float) -> None:
        before = self._state_word()
        if self._state == "Jog":
            self._begin_stop(now, "jog_cancel")
        elif self._state == "Run":
            self._state = "Hold"
            self._hold_complete = False
            self._begin_stop(now, "hold")
        elif self._state == "Idle":
            self._state = "Hold"
            self._hold_complete = True
        if self._state_word() != before:
            self._shown_state = before
            self._shown_until = time.monotonic() + HOLD_LATENCY_S

    def _cycle_start(self) -> None:
        if self._state != "Hold" or not self._hold_complete:
            return
        if self._resume is not None:
            self._queue.appendleft(self._resume)
            self._resume = None
        self._t_free = max(self._t_free, self.now_s())
        self._hold_complete = False
        self._state = "Run" if self._queue else "Idle"

    def _soft_reset(self, now: float) -> None:
        homing = bool(self._homing) or (
            self._segment is not None and self._segment.kind in ("seek", "pull", "locate")
        )
        moving = self._segment is not None or homing
        self._commit(now)
        alarm = None
        if moving or (self._state == "Hold" and not self._hold_complete):
            alarm = A_HOMING_RESET if homing else A_ABORT
            self._state = "Alarm"
        if alarm is not None and self.config.reset_reply_order == "alarm-ok":
            self._push(f"ALARM:{alarm}")
            self._release_exec()
        elif alarm is not None:
            self._release_exec()
            self._push(f"ALARM:{alarm}")
        else:
            self._release_exec()
        self._reset_machine()
        self._greet()

    def _release_exec(self) -> None:
        if self._exec is not None:
            self._finish(self._exec.command, OK)
            self._exec = None

    def _reset_machine(self) -> None:
        """What a soft reset clears: motion, input, the parser (the position is kept)."""
        if self._state in ("Check", "Hold", "Run", "Jog", "Home"):
            self._state = "Idle"
        self._clear_motion_and_input()
        self._gc = _Modal(position=self._pos)
        self._wco_counter = 0
        self._ovr_counter = 0
        self._overrides_pct = [100, 100, 100]
        self._shown_state = None

    def _clear_motion_and_input(self) -> None:
        self._segment = None
        self._queue.clear()
        self._homing.clear()
        self._resume = None
        self._lines.clear()
        self._line.clear()
        self._overflow = False
        self._comment = ""
        self._critical = False
        self._hold_complete = False
        self._t_free = self.now_s()

    def _power_up(self) -> None:
        """Power-on reset: position lost (MPos 0), state from $22, banner after the boot window."""
        self._commit(self.now_s())
        self._exec = None
        self._mech.lose_position()
        self._pos = ZERO
        self._state = "Alarm" if self._homing_enabled else "Idle"
        self._reset_machine()
        self._state = "Alarm" if self._homing_enabled else "Idle"
        self._boot_until = time.monotonic() + self.config.boot_s

    # -- lines ----------------------------------------------------------------------------

    def _take(self, char: str) -> None:
        """One received character of a line, filtered as protocol_main_loop does."""
        if self._comment == "(":
            if char == ")":
                self._comment = ""
            return
        if self._comment == ";" or char <= " " or char == "/":
            return
        if char == "(":
            self._comment = "("
        elif char == ";":
            self._comment = ";"
        elif len(self._line) >= LINE_MAX_CHARS:
            self._overflow = True
        else:
            self._line.append(ord(char.upper()) if char.isascii() else ord("?"))

    def _end_line(self) -> None:
        self._commands += 1
        text, overflow = self._line.decode("ascii", "replace"), self._overflow
        self._line.clear()
        self._overflow = False
        self._comment = ""
        if self._fault.resets_at(self._commands):
            self._power_up()
            return
        if self._fault.resets_before(self._commands):
            self._power_up()  # the line then waits for the boot to end
        self._lines.append((self._commands, "\x00" if overflow else text))

    def _pump(self, now: float) -> None:
        while self._boot_until is None and not self._critical:
            if self._exec is not None and not self._run_exec(now):
                return
            if not self._lines or self._state in ("Hold", "Sleep"):
                return
            command, text = self._lines.popleft()
            self._execute(command, text, now)
            self._advance(now)

    def _motion_pending(self) -> bool:
        """A block still in the planner (one a hold interrupted included), or homing."""
        return (
            self._segment is not None
            or bool(self._queue)
            or bool(self._homing)
            or self._resume is not None
        )

    def _planned_end(self) -> Vector:
        if self._queue:
            return self._queue[-1].target
        if self._segment is not None and self._segment.block is not None:
            return self._segment.block.target
        return self._pos

    def _run_exec(self, now: float) -> bool:
        """Run the executing line's steps as far as they can go; True once it has answered."""
        exe = self._exec
        assert exe is not None
        if exe.blocked:
            return False
        while exe.steps:
            step = exe.steps[0]
            waits = ("sync", "dwell", "home", "probe", "probe_end")
            if step.kind in waits and self._motion_pending():
                return False
            if step.kind == "home" and self._state == "Home":
                return False
            if step.kind == "dwell":
                if exe.dwell_end_s is None:
                    exe.dwell_end_s = max(self._t_free, now) + step.dwell_s
                if now < exe.dwell_end_s:
                    return False
            if step.kind == "move":
                assert step.block is not None
                if len(self._queue) + (self._segment is not None) >= PLANNER_BLOCKS:
                    return False
                if not self._plan_move(step.block, now):
                    return False
            if step.kind == "probe" and PROBE_MODES[step.code] == "away":
                exe.steps.clear()
                self._probe_failed_at_start(step)
                break
            if step.kind == "probe":
                assert step.block is not None
                if not self._plan_move(step.block, now):
                    return False
            exe.steps.popleft()
            if step.kind == "call" and step.action is not None:
                step.action()
            elif step.kind == "hold":
                self._feed_hold(now)
                self._shown_state = None
            elif step.kind == "home":
                self._run_startup_lines()
            elif step.kind == "probe_end":
                self._probe_ended(step.code)
            if self._exec is not exe:
                return self._exec is None
        self._exec = None
        self._finish(exe.command, OK)
        return True

    def _plan_move(self, block: _Block, now: float) -> bool:
        """mc_line: the soft-limit check, then the planner (a no-op in check mode)."""
        if self._table[20] and not block.jog and not self._within_travel(block.target):
            self._soft_limit(now)
            return False
        if self._state == "Check" or block.target == self._planned_end():
            return True
        block.stalls = self._fault.next_move_stalls()
        self._queue_block(block, now)
        return True

    def _execute(self, command: int, text: str, now: float) -> None:
        if text == "\x00":
            self._finish(command, E_OVERFLOW)
            return
        try:
            if not text:
                steps: list[_Step] = []
            elif text.startswith("$"):
                code = self._system(command, text, now)
                if code is not None:
                    self._finish(command, code)
                return
            elif self._state in ("Alarm", "Jog"):
                raise _GcodeError(E_LOCKED)
            else:
                steps = self._gcode(text, jog=False)
        except _GcodeError as exc:
            self._finish(command, exc.code)
            return
        self._start_exec(command, steps, now)

    # -- $ commands -----------------------------------------------------------------------

    def _system(self, command: int, line: str, now: float) -> int | None:
        """A `$` line: its status code, or None once it has answered (or will) by itself."""
        head = line[1:2]
        if line == "$":
            self._reply(command, HELP)
            return OK
        if head == "J":
            if self._state not in ("Idle", "Jog"):
                return E_IDLE
            if line[2:3] != "=":
                return E_STATEMENT
            self._start_exec(command, self._gcode(line[3:], jog=True), now)
            return None
        if head in ("$", "G", "C", "X"):
            if len(line) != 2:
                return E_STATEMENT
            return self._view_or_toggle(command, head)
        if self._state not in ("Idle", "Alarm"):
            return E_IDLE
        if head == "#":
            if line != "$#":
                return E_STATEMENT
            for text in self._parameters():
                self._reply(command, text)
            return OK
        if head == "H":
            return self._home(command) if line == "$H" else E_STATEMENT
        if head == "S":
            if line != "$SLP":
                return E_STATEMENT
            self._finish(command, OK)
            self._commit(now)
            self._clear_motion_and_input()
            self._state = "Sleep"
            self._push("[MSG:Sleeping]")
            return None
        if head == "I":
            return self._build_info(command, line)
        if head == "R":
            return self._restore(command, line)
        if line == "$N":
            for i, text in enumerate(self._startup):
                self._reply(command, f"$N{i}={text}")
            return OK
        return self._store(command, line, now)

    def _start_exec(self, command: int, steps: list[_Step], now: float) -> None:
        self._exec = _Exec(command, deque(steps))
        self._run_exec(now)

    def _view_or_toggle(self, command: int, head: str) -> int | None:
        if head == "$":
            if self._state in ("Run", "Hold"):
                return E_IDLE
            for number, value in self._table.items():
                self._reply(command, f"${number}={_format_setting(number, value)}")
        elif head == "G":
            self._reply(command, self._parser_state())
        elif head == "C":
            if self._state == "Check":
                self._push("[MSG:Disabled]")
                self._finish(command, OK)
                self._reset_machine()
                self._greet()
                return None
            if self._state != "Idle":
                return E_IDLE
            self._state = "Check"
            self._push("[MSG:Enabled]")
        elif self._state == "Alarm":
            self._reply(command, "[MSG:Caution: Unlocked]")
            self._state = "Idle"
        return OK

    def _build_info(self, command: int, line: str) -> int:
        if line == "$I":
            version, options = BUILD_INFO
            self._reply(command, version.replace(":]", f":{self._user_info}]"))
            self._reply(command, options)
            return OK
        if not line.startswith("$I="):
            return E_STATEMENT
        self._user_info = line[3:]
        return OK

    def _restore(self, command: int, line: str) -> int | None:
        match = re.fullmatch(r"\$RST=([$#*])", line)
        if match is None:
            return E_STATEMENT
        what = match.group(1)
        if what in "$*":
            self._table = dict(DEFAULT_TABLE)
        if what in "#*":
            self._coord_data = [ZERO] * N_COORDINATE_SYSTEMS
            self._g28 = self._g30 = ZERO
        if what == "*":
            self._startup = [""] * N_STARTUP_LINES
        self._push("[MSG:Restoring defaults]")
        self._finish(command, OK)
        self._reset_machine()
        self._greet()
        return None

    def _store(self, command: int, line: str, now: float) -> int | None:
        """`$x=value` or `$Nx=line` (which runs the line, then stores it)."""
        match = re.fullmatch(r"\$(N?)([-+]?(?:\d+\.?\d*|\.\d+))?(=?)(.*)", line)
        if match is None or match.group(2) is None:
            return E_NUMBER
        startup, number_text, equals, rest = match.groups()
        if not equals:
            return E_STATEMENT
        if startup:
            if self._state != "Idle":
                return E_IDLE
            if len(rest) + 1 > EEPROM_LINE_BYTES:
                return E_LINE_LENGTH
            index = math.trunc(float(number_text))
            steps = self._gcode(rest, jog=False) if rest else []
            steps.append(_Step("call", action=lambda: self._store_startup(index, rest)))
            self._start_exec(command, steps, now)
            return None
        if re.fullmatch(r"[-+]?(?:\d+\.?\d*|\.\d+)", rest) is None:
            return E_STATEMENT if re.match(r"[-+]?(?:\d|\.\d)", rest) else E_NUMBER
        number, value = float(number_text), float(rest)
        if number > 255:
            return E_STATEMENT
        return self._store_setting(int(number), value)

    def _store_startup(self, index: int, text: str) -> None:
        if 0 <= index < N_STARTUP_LINES:
            self._startup[index] = text

    def _store_setting(self, number: int, value: float) -> int:
        """settings_store_global_setting: the firmware's checks, then the value."""
        if value < 0:
            return E_NEGATIVE
        if number >= 100:
            if number not in self._table:
                return E_STATEMENT
            axis = number % 10
            limit_hz = self.config.max_step_rate_hz
            if limit_hz is not None and number // 10 in (10, 11):
                other = self._table[(110 if number // 10 == 10 else 100) + axis]
                if value * other > limit_hz * 60:
                    return E_STEP_RATE
            self._table[number] = value
            return OK
        if number not in self._table:
            return E_STATEMENT
        if number in INTEGER_SETTINGS:
            value = float(math.trunc(value))
        if number == 0 and value < 3:
            return E_STEP_PULSE
        if number in BOOLEAN_SETTINGS:
            value = 1.0 if value else 0.0
        if number == 20 and value and not self._homing_enabled:
            return E_SOFT_NEEDS_HOMING
        self._table[number] = value
        if number == 22 and not value:
            self._table[20] = 0.0
        return OK

    def _parser_state(self) -> str:
        gc = self._gc
        motion = f"38.{gc.motion - 380}" if gc.motion in PROBE_MODES else str(gc.motion)
        words = [
            f"G{motion}",
            f"G{54 + gc.coord}",
            f"G{gc.plane}",
            "G20" if gc.inches else "G21",
            "G90" if gc.absolute else "G91",
            "G93" if gc.inverse_time else "G94",
        ]
        words += [f"M{gc.spindle}", "M8" if gc.flood else "M9", f"T{gc.tool}"]
        words += [f"F{self._format_rate(gc.feed_mm_min)}", f"S{round(gc.speed)}"]
        return "[GC:" + " ".join(words) + "]"

    def _parameters(self) -> list[str]:
        names = [f"G{54 + i}" for i in range(N_COORDINATE_SYSTEMS)]
        lines = [
            f"[{n}:{self._format_axes(v)}]" for n, v in zip(names, self._coord_data, strict=True)
        ]
        lines += [f"[G28:{self._format_axes(self._g28)}]", f"[G30:{self._format_axes(self._g30)}]"]
        lines.append(f"[G92:{self._format_axes(self._gc.g92)}]")
        tlo = self._format_axes((0.0, 0.0, self._gc.tlo_mm)).split(",")[2]
        lines += [f"[TLO:{tlo}]", self._probe_report()]
        return lines

    def _probe_report(self) -> str:
        return f"[PRB:{self._format_axes(self._probe_position)}:{int(self._probe_succeeded)}]"

    def _home(self, command: int) -> int | None:
        if not self._homing_enabled:
            return E_SETTING_DISABLED
        self._state = "Home"
        self._t_free = max(self._t_free, self.now_s())
        sign = -1.0 if self._homes_negative(self._axis) else 1.0
        pulloff, travel = self._pulloff(), self._travel(self._axis)
        seek, feed = self._table[25], self._table[24]
        self._homing.extend(
            [
                ("seek", sign * HOMING_SEARCH_SCALE * travel, seek),
                ("pull", -sign * pulloff, seek),
                ("locate", sign * HOMING_LOCATE_SCALE * pulloff, feed),
                ("pull", -sign * pulloff, seek),
            ]
        )
        self._exec = _Exec(command, deque([_Step("home")]))
        return None

    # -- G-code ---------------------------------------------------------------------------

    def _gcode(self, line: str, jog: bool) -> list[_Step]:
        """gc_execute_line: parse and check the whole block, then commit the parser state and
        return the actions to run in order. Raise _GcodeError (nothing changed) on an error."""
        gc = self._gc
        block = replace(gc)
        if jog:
            block.motion, block.inverse_time = 1, False
        groups: set[str] = set()
        values: dict[str, float] = {}
        axes: dict[int, float] = {}
        axis_command = ""
        non_modal = 0.0
        tlo_dynamic = False
        for letter, value in _parse_words(line):
            whole = math.trunc(value)
            mantissa = round(100 * (value - whole))
            if letter == "G":
                group, axis_command, non_modal, mantissa, tlo_dynamic = self._g_word(
                    whole, mantissa, block, axis_command, non_modal, tlo_dynamic
                )
                if mantissa > 0:
                    raise _GcodeError(E_INTEGER)
            elif letter == "M":
                if mantissa > 0:
                    raise _GcodeError(E_INTEGER)
                group = _m_word(whole, block)
            else:
                if letter not in _VALUE_LETTERS:
                    raise _GcodeError(E_UNSUPPORTED)
                if letter == "T" and value > MAX_TOOL_NUMBER:
                    raise _GcodeError(E_MAX_VALUE)
                if letter in values:
                    raise _GcodeError(E_REPEATED)
                if letter in "FNPTS" and value < 0:
                    raise _GcodeError(E_NEGATIVE)
                values[letter] = value
                if letter in AXES:
                    axes[AXES.index(letter)] = value
                continue
            if group in groups:
                raise _GcodeError(E_MODAL)
            groups.add(group)
        return self._check_and_commit(
            block, groups, values, axes, axis_command, non_modal, tlo_dynamic, jog
        )

    @staticmethod
    def _g_word(
        whole: int,
        mantissa: int,
        block: _Modal,
        axis_command: str,
        non_modal: float,
        tlo_dynamic: bool,
    ) -> tuple[str, str, float, int, bool]:
        """One G word: (modal group, axis command, non-modal code, remaining mantissa, G43.1)."""
        if whole in (10, 28, 30, 92):
            if mantissa == 0:
                if axis_command:
                    raise _GcodeError(E_AXIS_CONFLICT)
                axis_command = "non_modal"
            if whole != 10:
                if mantissa not in (0, 10):
                    raise _GcodeError(E_UNSUPPORTED)
                non_modal, mantissa = whole + mantissa / 100, 0
            else:
                non_modal = whole
            return "G0", axis_command, non_modal, mantissa, tlo_dynamic
        if whole in (4, 53):
            return "G0", axis_command, float(whole), mantissa, tlo_dynamic
        if whole in (0, 1, 2, 3, 38):
            if axis_command:
                raise _GcodeError(E_AXIS_CONFLICT)
            block.motion = whole
            if whole == 38:
                if mantissa not in (20, 30, 40, 50):
                    raise _GcodeError(E_UNSUPPORTED)
                block.motion, mantissa = 380 + mantissa // 10, 0
            return "G1", "motion", non_modal, mantissa, tlo_dynamic
        if whole == 80:
            block.motion = 80
            return "G1", axis_command, non_modal, mantissa, tlo_dynamic
        if whole in (17, 18, 19):
            block.plane = whole
            return "G2", axis_command, non_modal, mantissa, tlo_dynamic
        if whole in (90, 91):
            if mantissa == 0:
                block.absolute = whole == 90
                return "G3", axis_command, non_modal, mantissa, tlo_dynamic
            if mantissa != 10 or whole == 90:
                raise _GcodeError(E_UNSUPPORTED)
            return "G4", axis_command, non_modal, 0, tlo_dynamic
        if whole in (93, 94):
            block.inverse_time = whole == 93
            return "G5", axis_command, non_modal, mantissa, tlo_dynamic
        if whole in (20, 21):
            block.inches = whole == 20
            return "G6", axis_command, non_modal, mantissa, tlo_dynamic
        if whole == 40:
            return "G7", axis_command, non_modal, mantissa, tlo_dynamic
        if whole in (43, 49):
            if axis_command:
                raise _GcodeError(E_AXIS_CONFLICT)
            if whole == 43 and mantissa != 10:
                raise _GcodeError(E_UNSUPPORTED)
            return "G8", "tlo", non_modal, 0, whole == 43
        if 54 <= whole <= 59:
            block.coord = whole - 54
            return "G12", axis_command, non_modal, mantissa, tlo_dynamic
        if whole == 61:
            if mantissa != 0:
                raise _GcodeError(E_UNSUPPORTED)
            return "G13", axis_command, non_modal, mantissa, tlo_dynamic
        raise _GcodeError(E_UNSUPPORTED)

    def _check_and_commit(
        self,
        block: _Modal,
        groups: set[str],
        values: dict[str, float],
        axes: dict[int, float],
        axis_command: str,
        non_modal: float,
        tlo_dynamic: bool,
        jog: bool,
    ) -> list[_Step]:
        gc = self._gc
        if axes and not axis_command:
            axis_command = "motion"
        if "N" in values and math.trunc(values["N"]) > MAX_LINE_NUMBER:
            raise _GcodeError(E_LINE_NUMBER)
        scale = MM_PER_INCH if block.inches else 1.0
        feed = values.get("F", 0.0)
        if jog:
            if "F" not in values:
                raise _GcodeError(E_FEED)
            feed *= scale
        elif block.inverse_time:
            if axis_command == "motion" and block.motion not in (0, 80) and "F" not in values:
                raise _GcodeError(E_FEED)
        elif "F" in values:
            feed *= scale
        elif not gc.inverse_time:
            feed = gc.feed_mm_min
        speed = values.get("S", gc.speed)
        used = {"N", "F", "S", "T"} if not jog else {"N", "F"}
        if non_modal == 4:
            if "P" not in values:
                raise _GcodeError(E_VALUE_MISSING)
            used.add("P")
        target = {i: v * scale for i, v in axes.items()}
        if axis_command == "tlo" and tlo_dynamic and set(target) != {2}:
            raise _GcodeError(E_TLO_AXIS)
        coord_system = self._coord_data[block.coord]
        steps: list[_Step] = []
        machine: Vector = gc.position
        intermediate: Vector | None = None
        if non_modal == 10:
            steps.append(self._g10_step(block, values, target))
            used |= {"L", "P"}
        elif non_modal == 92:
            if not target:
                raise _GcodeError(E_NO_AXIS_WORDS)
            offset = tuple(
                gc.position[i] - coord_system[i] - target[i] - (gc.tlo_mm if i == 2 else 0.0)
                if i in target
                else gc.g92[i]
                for i in range(3)
            )
            steps.append(
                _Step("call", action=lambda: self._set_g92((offset[0], offset[1], offset[2])))
            )
        else:
            if axis_command != "tlo" and target:
                machine = self._block_target(block, target, coord_system, non_modal == 53)
            if non_modal in (28, 30):
                stored = self._g28 if non_modal == 28 else self._g30
                if target:
                    intermediate = machine
                    x, y, z = (stored[i] if i in target else gc.position[i] for i in range(3))
                    machine = (x, y, z)
                else:
                    axis_command, machine = "", stored
                    intermediate = None
            elif non_modal == 53 and block.motion not in (0, 1):
                raise _GcodeError(E_G53_MOTION)
        arc: tuple[Vector, float] | None = None
        if block.motion == 80:
            if target:
                raise _GcodeError(E_AXIS_WORDS_EXIST)
        elif axis_command == "motion":
            if block.motion != 0 and feed == 0.0:
                raise _GcodeError(E_FEED)
            if block.motion in (2, 3):
                arc = self._check_arc(block, values, axes, machine, scale, used)
            elif block.motion in PROBE_MODES:
                if not axes:
                    raise _GcodeError(E_NO_AXIS_WORDS)
                if machine == gc.position:
                    raise _GcodeError(E_INVALID_TARGET)
            elif not target:
                axis_command = ""
        if axis_command:
            used |= set(AXES)
        if set(values) - used:
            raise _GcodeError(E_UNUSED)
        if jog:
            return self._jog_steps(groups, non_modal, machine, feed)
        tlo_mm = gc.tlo_mm
        if axis_command == "tlo":
            tlo_mm = target.get(2, 0.0) if tlo_dynamic else 0.0
        return self._commit_block(
            block,
            values,
            feed,
            speed,
            axis_command,
            non_modal,
            machine,
            intermediate,
            tlo_mm,
            steps,
            arc,
        )

    def _check_arc(
        self,
        block: _Modal,
        values: dict[str, float],
        axes: dict[int, float],
        target: Vector,
        scale: float,
        used: set[str],
    ) -> tuple[Vector, float]:
        """gc_execute_line's G2/G3 checks; the centre offset from the current position (mm)
        and the radius, for mc_arc. Marks R or I, J, K used."""
        position = self._gc.position
        axis_0, axis_1, _ = PLANE_AXES[block.plane]
        if not axes:
            raise _GcodeError(E_NO_AXIS_WORDS)
        if axis_0 not in axes and axis_1 not in axes:
            raise _GcodeError(E_NO_AXIS_WORDS_IN_PLANE)
        x, y = target[axis_0] - position[axis_0], target[axis_1] - position[axis_1]
        offset = [0.0, 0.0, 0.0]
        if "R" in values:
            used.add("R")
            if target == position:
                raise _GcodeError(E_INVALID_TARGET)
            radius = values["R"] * scale
            h_x2_div_d = 4.0 * radius * radius - x * x - y * y
            if h_x2_div_d < 0:
                raise _GcodeError(E_ARC_RADIUS)
            h_x2_div_d = -math.sqrt(h_x2_div_d) / math.hypot(x, y)
            if block.motion == 3:
                h_x2_div_d = -h_x2_div_d
            if radius < 0:
                h_x2_div_d, radius = -h_x2_div_d, -radius
            offset[axis_0] = 0.5 * (x - y * h_x2_div_d)
            offset[axis_1] = 0.5 * (y + x * h_x2_div_d)
        else:
            letters = "IJK"
            if letters[axis_0] not in values and letters[axis_1] not in values:
                raise _GcodeError(E_NO_OFFSETS_IN_PLANE)
            used.update(letters)
            offset = [values.get(letter, 0.0) * scale for letter in letters]
            target_r = math.hypot(x - offset[axis_0], y - offset[axis_1])
            radius = math.hypot(offset[axis_0], offset[axis_1])
            delta_r = abs(target_r - radius)
            if delta_r > 0.005 and (delta_r > 0.5 or delta_r > 0.001 * radius):
                raise _GcodeError(E_INVALID_TARGET)
        return (offset[0], offset[1], offset[2]), radius

    def _arc_points(
        self, plane: int, clockwise: bool, target: Vector, offset: Vector, radius: float
    ) -> tuple[list[Vector], int]:
        """mc_arc: the chord end points from the current position to `target`, each on the
        arc, as many as keep the chords within `$12` of it (the last one is the target), and
        mc_arc's segment count (0 when the arc is a single line)."""
        start = self._gc.position
        axis_0, axis_1, linear = PLANE_AXES[plane]
        centre = (start[axis_0] + offset[axis_0], start[axis_1] + offset[axis_1])
        r0, r1 = -offset[axis_0], -offset[axis_1]
        t0, t1 = target[axis_0] - centre[0], target[axis_1] - centre[1]
        travel = math.atan2(r0 * t1 - r1 * t0, r0 * t0 + r1 * t1)
        if clockwise and travel >= -ARC_ANGULAR_TRAVEL_EPSILON:
            travel -= 2 * math.pi
        elif not clockwise and travel <= ARC_ANGULAR_TRAVEL_EPSILON:
            travel += 2 * math.pi
        tolerance = self._table[12]
        chord = math.sqrt(tolerance * (2 * radius - tolerance)) if 2 * radius > tolerance else 0.0
        segments = math.floor(abs(0.5 * travel * radius) / chord) if chord > 0 else 0
        points: list[Vector] = []
        angle0 = math.atan2(r1, r0)
        for i in range(1, segments):
            point = list(start)
            angle = angle0 + travel * i / segments
            point[axis_0] = centre[0] + radius * math.cos(angle)
            point[axis_1] = centre[1] + radius * math.sin(angle)
            point[linear] = start[linear] + (target[linear] - start[linear]) * i / segments
            points.append((point[0], point[1], point[2]))
        return [*points, target], segments

    def _block_target(
        self, block: _Modal, target: dict[int, float], coord_system: Vector, absolute_override: bool
    ) -> Vector:
        gc = self._gc
        out = []
        for i in range(3):
            if i not in target:
                out.append(gc.position[i])
            elif absolute_override:
                out.append(target[i])
            elif block.absolute:
                tlo = gc.tlo_mm if i == 2 else 0.0
                out.append(target[i] + coord_system[i] + gc.g92[i] + tlo)
            else:
                out.append(target[i] + gc.position[i])
        return (out[0], out[1], out[2])

    def _g10_step(self, block: _Modal, values: dict[str, float], target: dict[int, float]) -> _Step:
        gc = self._gc
        if not target:
            raise _GcodeError(E_NO_AXIS_WORDS)
        if "P" not in values and "L" not in values:
            raise _GcodeError(E_VALUE_MISSING)
        index = math.trunc(values.get("P", 0.0))
        if index > N_COORDINATE_SYSTEMS:
            raise _GcodeError(E_COORD_SYSTEM)
        mode = math.trunc(values.get("L", 0.0))
        if mode != 20 and (mode != 2 or "R" in values):
            raise _GcodeError(E_UNSUPPORTED)
        system = index - 1 if index > 0 else block.coord
        data = list(self._coord_data[system])
        for i, value in target.items():
            if mode == 20:
                data[i] = gc.position[i] - gc.g92[i] - value - (gc.tlo_mm if i == 2 else 0.0)
            else:
                data[i] = value
        stored: Vector = (data[0], data[1], data[2])
        return _Step("call", action=lambda: self._set_coord_data(system, stored))

    def _jog_steps(
        self, groups: set[str], non_modal: float, target: Vector, feed: float
    ) -> list[_Step]:
        if groups - {"G3", "G6", "G0"} or non_modal not in (0, 53):
            raise _GcodeError(E_JOG_INVALID)
        if self._table[20] and not self._within_travel(target):
            raise _GcodeError(E_JOG_TRAVEL)
        self._gc.position = target
        return [_Step("move", block=_Block(self._on_steps(target), feed, True, 0.0))]

    def _commit_block(
        self,
        block: _Modal,
        values: dict[str, float],
        feed: float,
        speed: float,
        axis_command: str,
        non_modal: float,
        machine: Vector,
        intermediate: Vector | None,
        tlo_mm: float,
        offsets: list[_Step],
        arc: tuple[Vector, float] | None,
    ) -> list[_Step]:
        """Step 4 of the parser: the new state, and the actions in the firmware's order."""
        gc = self._gc
        check = self._state == "Check"
        actions: list[_Step] = []
        speed_changed = speed != gc.speed and gc.spindle != 5
        if (block.spindle != gc.spindle or speed_changed) and not check:
            actions.append(_Step("sync"))
        if block.flood != gc.flood and not check:
            actions.append(_Step("sync"))
        if non_modal == 4 and not check:
            actions.append(_Step("dwell", dwell_s=values["P"]))
        new = replace(block, feed_mm_min=0.0 if block.inverse_time else feed, speed=speed)
        new.tool = math.trunc(values.get("T", gc.tool))
        new.tlo_mm = tlo_mm
        new.program_flow = 0
        if new.tlo_mm != gc.tlo_mm or new.coord != gc.coord:
            actions.append(_Step("call", action=self._flag_wco_change))
        actions += offsets
        if non_modal in (28, 30):
            for point in (intermediate, machine):
                if point is not None:
                    move = _Block(self._on_steps(point), None, False, 0.0)
                    actions.append(_Step("move", block=move))
            new.position = machine
        elif non_modal in (28.1, 30.1):
            position, slot = gc.position, "_g28" if non_modal == 28.1 else "_g30"
            actions.append(_Step("call", action=lambda: setattr(self, slot, position)))
        elif non_modal == 92.1:
            actions.append(_Step("call", action=lambda: self._set_g92(ZERO)))
        if axis_command == "motion" and arc is not None:
            actions += self._arc_steps(block, feed, machine, arc)
            new.position = machine
        elif axis_command == "motion" and block.motion in PROBE_MODES:
            actions += self._probe_steps(block.motion, feed, machine, check)
            new.position = machine
        elif axis_command == "motion":
            rate = None
            if block.motion == 1:
                rate = math.dist(machine, gc.position) * feed if block.inverse_time else feed
            actions.append(_Step("move", block=_Block(self._on_steps(machine), rate, False, 0.0)))
            new.position = machine
        if block.program_flow:
            actions.append(_Step("sync"))
            if block.program_flow == M0_PAUSE and not check:
                actions.append(_Step("hold"))
            elif block.program_flow in (2, 30):
                actions.append(_Step("call", action=self._program_end))
        self._gc = new
        return actions

    def _arc_steps(
        self, block: _Modal, feed: float, target: Vector, arc: tuple[Vector, float]
    ) -> list[_Step]:
        """The arc's chords as planner moves; in inverse time mc_arc plans every chord at F
        times their count as a feed in mm/min (one chord keeps its inverse time)."""
        offset, radius = arc
        points, segments = self._arc_points(block.plane, block.motion == 2, target, offset, radius)
        start = self._gc.position
        steps = []
        for point in points:
            if not block.inverse_time:
                rate = feed
            elif segments:
                rate = feed * segments
            else:
                rate = math.dist(point, start) * feed
            steps.append(_Step("move", block=_Block(self._on_steps(point), rate, False, 0.0)))
        return steps

    def _probe_steps(self, mode: int, feed: float, target: Vector, check: bool) -> list[_Step]:
        """mc_probe_cycle: nothing in check mode; else wait for the planner, check the probe's
        initial state, move (no feed override) and report."""
        if check:
            return []
        start = self._gc.position
        move = _Block(self._on_steps(target), feed, False, 0.0, overridden=False)

        def keep_position() -> None:
            self._gc.position = start

        return [
            _Step("sync"),
            _Step("probe", block=move, code=mode, action=keep_position),
            _Step("probe_end", code=mode),
        ]

    def _probe_failed_at_start(self, step: _Step) -> None:
        """No probe is wired, so a probe away from contact is not in contact: ALARM:4, no
        motion, the parser keeps its position."""
        if step.action is not None:
            step.action()
        self._probe_alarm(A_PROBE_INITIAL)

    def _probe_ended(self, mode: int) -> None:
        """The probe move ended without contact: ALARM:5 unless G38.3/G38.5, then the report."""
        self._probe_succeeded = False
        if mode in PROBE_NO_ERROR:
            self._probe_position = self._pos
        else:
            self._probe_alarm(A_PROBE_CONTACT)
        self._push(self._probe_report())

    def _probe_alarm(self, code: int) -> None:
        self._state = "Alarm"
        self._push(f"ALARM:{code}")

    def _set_g92(self, offset: Vector) -> None:
        self._gc.g92 = offset
        self._flag_wco_change()

    def _set_coord_data(self, system: int, data: Vector) -> None:
        self._coord_data[system] = data
        if system == self._gc.coord:
            self._flag_wco_change()

    def _flag_wco_change(self) -> None:
        self._wco_counter = 0

    def _program_end(self) -> None:
        gc = self._gc
        gc.motion, gc.plane, gc.absolute, gc.inverse_time = 1, 17, True, False
        gc.coord, gc.spindle, gc.flood = 0, 5, False
        self._flag_wco_change()
        self._push("[MSG:Pgm End]")

    def _within_travel(self, target: Vector) -> bool:
        return all(
            self._travel(i) == 0 or -self._travel(i) <= t <= 0.0 for i, t in enumerate(target)
        )

    def _soft_limit(self, now: float) -> None:
        assert self._exec is not None
        self._exec.blocked = True
        if self._segment is not None:
            self._state = "Hold"
            self._hold_complete = False
            self._begin_stop(now, "soft_alarm")
        else:
            self._critical_alarm(A_SOFT_LIMIT)

    def _queue_block(self, block: _Block, now: float) -> None:
        if self._segment is None and not self._queue:
            self._t_free = max(self._t_free, now)
        block.queued_s = now
        self._queue.append(block)
        if self._state == "Idle":
            self._state = "Jog" if block.jog else "Run"


def _m_word(whole: int, block: _Modal) -> str:
    """One M word: sets the block's program flow, spindle or coolant; returns its modal group."""
    if whole in (0, 1, 2, 30):
        if whole == 0:
            block.program_flow = M0_PAUSE
        elif whole != 1:
            block.program_flow = whole
        return "M4"
    if whole in (3, 4, 5):
        block.spindle = whole
        return "M7"
    if whole in (8, 9):
        block.flood = whole == 8
        return "M8"
    raise _GcodeError(E_UNSUPPORTED)


def _parse_words(line: str) -> list[tuple[str, float]]:
    """Split a filtered (spaceless, upper-case) block into (letter, value) words."""
    words = []
    position = 0
    while position < len(line):
        if not "A" <= line[position] <= "Z":
            raise _GcodeError(E_LETTER)
        match = _WORD.match(line, position)
        if match is None or match.group(2) is None:
            raise _GcodeError(E_NUMBER)
        words.append((match.group(1), float(match.group(2))))
        position = match.end()
    return words


def _round_half_away(value: float) -> int:
    return int(math.copysign(math.floor(abs(value) + 0.5), value))


def _sub(a: Vector, b: Vector) -> Vector:
    return (a[0] - b[0], a[1] - b[1], a[2] - b[2])


def _status_text(code: int) -> str:
    return "ok" if code == OK else f"error:{code}"


def _format_setting(number: int, value: float) -> str:
    return str(int(value)) if number in INTEGER_SETTINGS else f"{value:.3f}"
