"""Motion of an emulated stage axis: trapezoidal profiles and the mechanics truth.

Conventions. Positions are in mm along one axis, speeds in mm/s, accelerations in mm/s², and
times in *physical* seconds of the emulated machine; an emulator maps them to wall-clock time
through its `time_scale` (0.01 runs a 1 s move in 10 ms). Every motion is monotone: it moves
one way or stands still, and it starts or ends at rest.

Mechanics. The controller position c is what the firmware believes. The motor's true travel is
m = m0 + c·(1 + steps_error_rel), and the carriage x follows the motor through a play of width
backlash_mm: x stays in [m, m + backlash_mm]. A carriage pushed in + rides on the motor; pushed
in − it trails by the backlash, so reversing direction first takes up the play.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol

from zcam.config.errors import InputError


def move_duration_s(distance_mm: float, max_speed_mm_s: float, accel_mm_s2: float) -> float:
    """Time of a rest-to-rest trapezoidal move over |distance_mm|, in seconds.

    Accelerates at `accel_mm_s2` to `max_speed_mm_s` (or to the peak speed the distance allows,
    a triangle), cruises, and decelerates symmetrically.
    """
    if not max_speed_mm_s > 0:
        raise InputError(f"max_speed_mm_s: expected > 0, got {max_speed_mm_s}")
    if not accel_mm_s2 > 0:
        raise InputError(f"accel_mm_s2: expected > 0, got {accel_mm_s2}")
    distance = abs(distance_mm)
    peak = min(max_speed_mm_s, math.sqrt(distance * accel_mm_s2))
    if peak == 0.0:
        return 0.0
    return distance / peak + peak / accel_mm_s2


class Motion(Protocol):
    """A monotone motion of one coordinate in time."""

    @property
    def start_s(self) -> float: ...

    @property
    def start_mm(self) -> float: ...

    @property
    def target_mm(self) -> float: ...

    @property
    def end_s(self) -> float: ...

    def position_mm(self, t_s: float) -> float: ...

    def velocity_mm_s(self, t_s: float) -> float: ...

    def time_at_mm(self, position_mm: float) -> float:
        """First time the coordinate reaches `position_mm` (clipped to the motion's range)."""
        ...


@dataclass(frozen=True)
class Trapezoid:
    """A rest-to-rest move from `start_mm` to `target_mm` beginning at `start_s`."""

    start_mm: float
    target_mm: float
    max_speed_mm_s: float
    accel_mm_s2: float
    start_s: float = 0.0

    def __post_init__(self) -> None:
        move_duration_s(0.0, self.max_speed_mm_s, self.accel_mm_s2)

    @property
    def distance_mm(self) -> float:
        return abs(self.target_mm - self.start_mm)

    @property
    def peak_speed_mm_s(self) -> float:
        return min(self.max_speed_mm_s, math.sqrt(self.distance_mm * self.accel_mm_s2))

    @property
    def duration_s(self) -> float:
        return move_duration_s(self.distance_mm, self.max_speed_mm_s, self.accel_mm_s2)

    @property
    def end_s(self) -> float:
        return self.start_s + self.duration_s

    @property
    def _sign(self) -> float:
        return 1.0 if self.target_mm >= self.start_mm else -1.0

    def _ramp(self) -> tuple[float, float]:
        """Duration and length of the acceleration phase."""
        peak = self.peak_speed_mm_s
        return peak / self.accel_mm_s2, peak * peak / (2.0 * self.accel_mm_s2)

    def _travel_mm(self, tau_s: float) -> float:
        total, accel = self.duration_s, self.accel_mm_s2
        tau = min(max(tau_s, 0.0), total)
        ramp_s, ramp_mm = self._ramp()
        if tau <= ramp_s:
            return 0.5 * accel * tau * tau
        if tau <= total - ramp_s:
            return ramp_mm + self.peak_speed_mm_s * (tau - ramp_s)
        rest = total - tau
        return self.distance_mm - 0.5 * accel * rest * rest

    def position_mm(self, t_s: float) -> float:
        return self.start_mm + self._sign * self._travel_mm(t_s - self.start_s)

    def velocity_mm_s(self, t_s: float) -> float:
        total, tau = self.duration_s, t_s - self.start_s
        if not 0.0 < tau < total:
            return 0.0
        speed = min(self.peak_speed_mm_s, self.accel_mm_s2 * tau, self.accel_mm_s2 * (total - tau))
        return self._sign * speed

    def time_at_mm(self, position_mm: float) -> float:
        travel = min(max(self._sign * (position_mm - self.start_mm), 0.0), self.distance_mm)
        ramp_s, ramp_mm = self._ramp()
        if travel <= ramp_mm:
            tau = math.sqrt(2.0 * travel / self.accel_mm_s2)
        elif travel <= self.distance_mm - ramp_mm:
            tau = ramp_s + (travel - ramp_mm) / self.peak_speed_mm_s
        else:
            tau = self.duration_s - math.sqrt(2.0 * (self.distance_mm - travel) / self.accel_mm_s2)
        return self.start_s + tau


@dataclass(frozen=True)
class Stopping:
    """Deceleration to rest from `speed_mm_s` (signed) at `start_mm`, beginning at `start_s`."""

    start_mm: float
    speed_mm_s: float
    accel_mm_s2: float
    start_s: float = 0.0

    @property
    def duration_s(self) -> float:
        return abs(self.speed_mm_s) / self.accel_mm_s2

    @property
    def end_s(self) -> float:
        return self.start_s + self.duration_s

    @property
    def target_mm(self) -> float:
        return self.start_mm + self.speed_mm_s * abs(self.speed_mm_s) / (2.0 * self.accel_mm_s2)

    def position_mm(self, t_s: float) -> float:
        tau = min(max(t_s - self.start_s, 0.0), self.duration_s)
        return (
            self.start_mm
            + self.speed_mm_s * tau
            - math.copysign(0.5 * self.accel_mm_s2 * tau * tau, self.speed_mm_s)
        )

    def velocity_mm_s(self, t_s: float) -> float:
        tau = t_s - self.start_s
        if not 0.0 < tau < self.duration_s:
            return 0.0
        return self.speed_mm_s - math.copysign(self.accel_mm_s2 * tau, self.speed_mm_s)

    def time_at_mm(self, position_mm: float) -> float:
        speed = abs(self.speed_mm_s)
        full = abs(self.target_mm - self.start_mm)
        travel = min(
            max(math.copysign(1.0, self.speed_mm_s) * (position_mm - self.start_mm), 0.0), full
        )
        root = math.sqrt(max(speed * speed - 2.0 * self.accel_mm_s2 * travel, 0.0))
        return self.start_s + (speed - root) / self.accel_mm_s2


@dataclass(frozen=True)
class Projected:
    """One axis of a multi-axis path: `origin_mm + ratio · s(t)` for a path motion s."""

    path: Motion
    origin_mm: float
    ratio: float

    @property
    def start_s(self) -> float:
        return self.path.start_s

    @property
    def start_mm(self) -> float:
        return self.origin_mm + self.ratio * self.path.start_mm

    @property
    def target_mm(self) -> float:
        return self.origin_mm + self.ratio * self.path.target_mm

    @property
    def end_s(self) -> float:
        return self.path.end_s

    def position_mm(self, t_s: float) -> float:
        return self.origin_mm + self.ratio * self.path.position_mm(t_s)

    def velocity_mm_s(self, t_s: float) -> float:
        return self.ratio * self.path.velocity_mm_s(t_s)

    def time_at_mm(self, position_mm: float) -> float:
        if self.ratio == 0.0:
            return self.end_s
        return self.path.time_at_mm((position_mm - self.origin_mm) / self.ratio)


class Mechanics:
    """The controller position and the true carriage of one axis along successive motions.

    Not thread-safe; the emulator that owns it serializes access.
    """

    def __init__(self, steps_error_rel: float, backlash_mm: float, carriage_mm: float) -> None:
        if not steps_error_rel > -1.0:
            raise InputError(f"steps_error_rel: expected > -1, got {steps_error_rel}")
        if backlash_mm < 0.0:
            raise InputError(f"backlash_mm: expected >= 0, got {backlash_mm}")
        self._gain = 1.0 + steps_error_rel
        self._backlash_mm = backlash_mm
        self._controller_mm = 0.0
        self._motor_offset_mm = carriage_mm
        self._carriage_mm = carriage_mm
        self._span_mm = (carriage_mm, carriage_mm)
        self._motion: Motion | None = None

    @property
    def moving(self) -> bool:
        return self._motion is not None

    def begin(self, motion: Motion) -> None:
        """Follow `motion`, which starts from the current controller position."""
        self._motion = motion

    def controller_mm(self, t_s: float) -> float:
        if self._motion is None:
            return self._controller_mm
        return self._motion.position_mm(t_s)

    def motor_mm(self, t_s: float) -> float:
        return self._motor_offset_mm + self.controller_mm(t_s) * self._gain

    def carriage_mm(self, t_s: float) -> float:
        motor = self.motor_mm(t_s)
        return min(max(self._carriage_mm, motor), motor + self._backlash_mm)

    def halt(self, t_s: float) -> None:
        """Stop where the motion is at `t_s` (the end of the motion, or a sudden stop)."""
        carriage = self.carriage_mm(t_s)
        self._controller_mm = self.controller_mm(t_s)
        self._carriage_mm = carriage
        self._span_mm = (min(self._span_mm[0], carriage), max(self._span_mm[1], carriage))
        self._motion = None

    def span_mm(self, t_s: float) -> tuple[float, float]:
        """The lowest and highest carriage positions so far, up to `t_s` (every motion is
        monotone, so its extremes are where it starts and where it halts)."""
        carriage = self.carriage_mm(t_s)
        return (min(self._span_mm[0], carriage), max(self._span_mm[1], carriage))

    def time_carriage_reaches(self, carriage_mm: float) -> float | None:
        """When the current motion brings the carriage to `carriage_mm`, or None if it never does."""
        motion = self._motion
        if motion is None:
            return None
        rising = motion.target_mm > motion.start_mm
        motor_needed = carriage_mm if rising else carriage_mm - self._backlash_mm
        controller = (motor_needed - self._motor_offset_mm) / self._gain
        low, high = sorted((motion.start_mm, motion.target_mm))
        ahead = carriage_mm > self._carriage_mm if rising else carriage_mm < self._carriage_mm
        if not (ahead and low <= controller <= high) or low == high:
            return None
        return motion.time_at_mm(controller)

    def homing_targets_mm(self, switch_mm: float, pulloff_mm: float) -> tuple[float, float]:
        """Controller positions ending a seek onto a home switch below, then the pull-off.

        The seek moves down until the carriage presses the switch at `switch_mm`; the pull-off
        moves up until the carriage sits `pulloff_mm` above it.
        """
        seek = (switch_mm - self._backlash_mm - self._motor_offset_mm) / self._gain
        pull = (switch_mm + pulloff_mm - self._motor_offset_mm) / self._gain
        return seek, pull

    def reference(self, controller_mm: float = 0.0) -> None:
        """Declare the controller to read `controller_mm` here (after homing); nothing moves."""
        motor = self.motor_mm(0.0)
        self._controller_mm = controller_mm
        self._motor_offset_mm = motor - controller_mm * self._gain

    def lose_position(self) -> None:
        """A controller reset at rest: it reads 0 again; the carriage and motor stay put."""
        motor = self.motor_mm(0.0)
        self._controller_mm = 0.0
        self._motor_offset_mm = motor
