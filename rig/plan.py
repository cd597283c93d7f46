"""Acquisition plans expanded into events, checked before anything moves.

A `config.plan.PlanSettings` holds gaps (mm); expanding it through the profile's geometry
D = D0 + g·s gives stage targets s (mm, stage readings). Each event is small frozen data:

- `index` is the slot in its array (frames, or darks), `sequence` the order of acquisition;
- frames are stored by ascending gap for `inverse` and `linear` spacing (so the stack is
  ordered like the model's d̃ axis), and in the given order for `explicit` gaps;
- every frame is approached from the plan's side (`from_near`: towards larger gaps, so the
  stack is visited near to far): the stage first goes to `approach_mm`, `overshoot_mm` of
  stage travel short of the target on the near (or far) side, then to `target_mm`;
- dark frames come first, at the first frame's position, and only capture;
- with a stage that positions in whole steps (GRBL), `checked_plan` rounds every target and
  approach to the position the controller actually reaches (`stage.quantize_mm`), and an event's
  `gap_mm` is the gap of that rounded target: the gaps the run records are the ones visited.

`checked_plan` runs every check a plan gets before anything moves, and reports every problem,
one line each, naming the key to change:

- `check_backlash` refuses an overshoot shorter than the stage's `backlash_mm` (the approach
  would not take up the play);
- `check_limits` refuses a plan whose targets or approach positions leave the soft limits,
  naming the first offender;
- `check_tolerance` refuses a `position_tolerance_mm` of half the smallest step between two
  positions or more (a read-back could then sit nearer the neighbouring position);
- `check_duration` refuses a move longer than `MAX_SECONDS` on the stage's motion profile (no
  timeout could cover it); `estimate_duration_s` sums the motion-profile times of every move,
  the settle times and the exposures. The motion profile (`stage_motion`) is the slower of the
  profile's speed and acceleration and the controller's where the profile states them
  (`[stage.controller_settings]` `$11x`, `$12x` for GRBL);
- `check_devices` refuses the simulated camera with a real stage, and a camera asked for another
  frame shape than `sensor.shape` (the camera's frames are checked again when it opens).

None needs a device, so `zcam plan` runs them dry, and `zcam config check` runs the same
`checked_plan`: no profile passes one and fails the other.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from typing import Any, Literal

import numpy as np

from zcam.config.base import MAX_SECONDS
from zcam.config.errors import InputError
from zcam.config.optics import GeometrySettings
from zcam.config.plan import PlanSettings
from zcam.config.profile import Profile
from zcam.config.stage import StageBlock
from zcam.recon.grids import inverse_gaps_mm
from zcam.rig.devices.stage import check_sim_camera
from zcam.rig.devices.timing import move_duration_s

EventKind = Literal["dark", "frame"]
MoveTime = Callable[[float], float]
"""Seconds a move of a given length (mm of stage travel) takes, from rest to rest."""


@dataclass(frozen=True)
class Event:
    """One capture: where the stage goes and how the frame is exposed."""

    sequence: int
    kind: EventKind
    index: int
    target_mm: float
    approach_mm: float
    gap_mm: float
    exposure_s: float
    n_average: int
    settle_s: float

    def to_json(self) -> dict[str, object]:
        return asdict(self)


def plan_gaps_mm(plan: PlanSettings) -> np.ndarray:
    """The plan's gaps (mm) in storage order: ascending, or as given when explicit."""
    if plan.spacing == "explicit":
        return np.asarray(plan.gaps_mm, dtype=np.float64)
    if plan.n_positions == 1:
        return np.asarray([plan.gap_near_mm], dtype=np.float64)
    if plan.spacing == "inverse":
        return np.asarray(inverse_gaps_mm(plan.gap_near_mm, plan.gap_far_mm, plan.n_positions))
    return np.linspace(plan.gap_near_mm, plan.gap_far_mm, plan.n_positions)


def approach_sign(plan: PlanSettings, geometry: GeometrySettings) -> float:
    """+1 when the final move to each target increases the stage reading, −1 otherwise."""
    towards_far = 1.0 if plan.approach == "from_near" else -1.0
    return towards_far * math.copysign(1.0, geometry.gap_per_stage_mm)


def expand_plan(
    plan: PlanSettings,
    geometry: GeometrySettings,
    quantize_mm: Callable[[float], float] | None = None,
) -> tuple[Event, ...]:
    """Events in acquisition order: the darks, then one frame per gap.

    `quantize_mm` maps a stage target to the reading the stage really reaches (whole steps);
    targets, approaches and gaps are then those.
    """
    reach = quantize_mm or float
    gaps_mm = plan_gaps_mm(plan)
    slots = list(range(len(gaps_mm)))
    if plan.spacing != "explicit" and plan.approach == "from_far":
        slots.reverse()
    sign = approach_sign(plan, geometry)
    frames = []
    for sequence, slot in enumerate(slots, start=plan.n_dark):
        nominal_mm = geometry.stage_mm(float(gaps_mm[slot]))
        target_mm = reach(nominal_mm)
        gap_mm = geometry.gap_mm(target_mm) if quantize_mm else float(gaps_mm[slot])
        frames.append(
            Event(
                sequence,
                "frame",
                slot,
                target_mm,
                reach(nominal_mm - sign * plan.overshoot_mm),
                gap_mm,
                plan.exposure_s,
                plan.n_average,
                plan.settle_s,
            )
        )
    first = frames[0]
    darks = [
        Event(
            k,
            "dark",
            k,
            first.target_mm,
            first.approach_mm,
            first.gap_mm,
            plan.exposure_s,
            plan.n_average,
            plan.settle_s,
        )
        for k in range(plan.n_dark)
    ]
    return tuple(darks + frames)


def check_backlash(plan: PlanSettings, backlash_mm: float) -> None:
    """Refuse an overshoot shorter than the stage's backlash."""
    if plan.overshoot_mm < backlash_mm:
        raise InputError(
            f"plan.overshoot_mm: expected at least stage.backlash_mm ({backlash_mm} mm), "
            f"got {plan.overshoot_mm}"
        )


def _gap_key(plan: PlanSettings | None, gap_mm: float) -> str:
    """The plan key that sets a gap: `gaps_mm[i]`, or the end of the range nearer to it."""
    if plan is None:
        return "plan"
    if plan.spacing == "explicit":
        return f"plan.gaps_mm[{plan.gaps_mm.index(gap_mm)}]" if gap_mm in plan.gaps_mm else "plan"
    nearer_near = abs(gap_mm - plan.gap_near_mm) <= abs(gap_mm - plan.gap_far_mm)
    return "plan.gap_near_mm" if nearer_near else "plan.gap_far_mm"


def check_limits(
    events: Sequence[Event], soft_limits_mm: tuple[float, float], plan: PlanSettings | None = None
) -> None:
    """Refuse the plan if any approach or target position lies outside the soft limits.

    Positions are checked in the order the stage would visit them; the message names the first
    one outside [low, high] (inclusive), and the `plan` key that put it there when `plan` is given.
    """
    low, high = soft_limits_mm
    for event in events:
        for role, position_mm in (("approach", event.approach_mm), ("target", event.target_mm)):
            if not low <= position_mm <= high:
                key = (
                    "plan.overshoot_mm"
                    if role == "approach" and plan is not None and low <= event.target_mm <= high
                    else _gap_key(plan, event.gap_mm)
                )
                raise InputError(
                    f"{key}: {event.kind} {event.index} (gap {event.gap_mm:.4f} mm) {role} "
                    f"position {position_mm:.4f} mm: expected inside the stage soft limits "
                    f"[{low}, {high}] mm (stage.soft_limits_mm)"
                )


def check_tolerance(events: Sequence[Event], position_tolerance_mm: float) -> None:
    """Refuse a read-back tolerance of half the smallest step between two targets or more."""
    targets_mm = sorted({event.target_mm for event in events})
    steps_mm = [b - a for a, b in itertools.pairwise(targets_mm)]
    if steps_mm and not position_tolerance_mm < min(steps_mm) / 2:
        raise InputError(
            f"stage.position_tolerance_mm: expected below half the smallest step between two "
            f"plan positions ({min(steps_mm) / 2:.4g} mm), got {position_tolerance_mm}"
        )


def check_duration(events: Sequence[Event], move_time_s: MoveTime) -> None:
    """Refuse a plan with a move that takes longer than `MAX_SECONDS` (no timeout covers it)."""
    longest_mm = max(moves_mm(events), default=0.0)
    longest_s = move_time_s(longest_mm)
    if not longest_s <= MAX_SECONDS:
        raise InputError(
            f"stage.max_speed_mm_s: the longest move of the plan ({longest_mm:.4g} mm) takes "
            f"{longest_s:.4g} s with stage.max_speed_mm_s and stage.accel_mm_s2; expected at "
            f"most {MAX_SECONDS:g} s"
        )


def check_devices(profile: Profile) -> None:
    """Refuse the simulated camera with a real stage (it renders at an emulator's position),
    and a camera asked for frames of another shape than `sensor.shape`."""
    check_sim_camera(profile.camera.kind, profile.stage)
    requested = getattr(profile.camera, "frame_shape", None)
    if requested is not None and tuple(requested) != tuple(profile.sensor.shape):
        rows, columns = profile.sensor.shape
        raise InputError(
            f"camera.frame_shape: expected sensor.shape [{rows}, {columns}] (the frames stored "
            f"are the frames the camera delivers), got [{requested[0]}, {requested[1]}]"
        )


def moves_mm(events: Sequence[Event], start_mm: float | None = None) -> list[float]:
    """Lengths (mm) of every move the engine commands, in order, starting from `start_mm`.

    Without a start the stage is taken to rest at the first approach position.
    """
    here = events[0].approach_mm if start_mm is None else start_mm
    lengths = []
    for event in events:
        for position_mm in (event.approach_mm, event.target_mm):
            lengths.append(abs(position_mm - here))
            here = position_mm
    return lengths


def estimate_duration_s(
    events: Sequence[Event],
    move_time_s: MoveTime,
    discard_frames: int = 0,
    start_mm: float | None = None,
) -> float:
    """Physical time of the plan: every move, every settle and every exposure (s).

    Each event exposes `discard_frames` stale frames plus `n_average` kept ones.
    """
    motion_s = sum(move_time_s(length) for length in moves_mm(events, start_mm) if length > 0)
    settle_s = sum(event.settle_s for event in events)
    exposure_s = sum(event.exposure_s * (event.n_average + discard_frames) for event in events)
    return motion_s + settle_s + exposure_s


@dataclass(frozen=True)
class StageMotion:
    """The top speed (mm/s) and acceleration (mm/s²) estimates and timeouts assume, and the
    profile keys they come from."""

    max_speed_mm_s: float
    accel_mm_s2: float
    speed_from: str
    accel_from: str

    def describe(self) -> str:
        return (
            f"{self.max_speed_mm_s:g} mm/s ({self.speed_from}), {self.accel_mm_s2:g} mm/s² "
            f"({self.accel_from})"
        )


def stage_motion(stage: StageBlock) -> StageMotion:
    """The slower of the profile's `max_speed_mm_s` and `accel_mm_s2` and what the profile
    states of the controller's own (`StageBlock.stated_motion`: a GRBL axis's `$11x` and
    `$12x` in `[stage.controller_settings]`, which GRBL holds to whatever the profile says, and
    the driver refuses a controller whose settings differ from the stated ones).
    Nothing here opens the port: a controller's value the profile does not state is not known
    to `zcam plan`, whose estimate then assumes the profile's (the driver's timeouts use the
    controller's, read on connect)."""
    speed = (stage.max_speed_mm_s, "stage.max_speed_mm_s")
    accel = (stage.accel_mm_s2, "stage.accel_mm_s2")
    stated_speed, stated_accel = stage.stated_motion()
    if stated_speed is not None and stated_speed[0] < speed[0]:
        speed = stated_speed
    if stated_accel is not None and stated_accel[0] < accel[0]:
        accel = stated_accel
    return StageMotion(speed[0], accel[0], speed[1], accel[1])


def stage_move_time(profile: Profile) -> MoveTime:
    """The profile stage's trapezoidal motion profile (`rig.timing`) at `stage_motion`."""
    motion = stage_motion(profile.stage)
    return lambda distance_mm: move_duration_s(
        distance_mm, motion.max_speed_mm_s, motion.accel_mm_s2
    )


def profile_duration_s(profile: Profile, events: Sequence[Event]) -> float:
    """Physical duration of the events on the profile's stage and camera (s)."""
    return estimate_duration_s(events, stage_move_time(profile), profile.camera.discard_frames)


@dataclass(frozen=True)
class CheckedPlan:
    """A plan expanded for one profile and checked against its stage's soft limits."""

    events: tuple[Event, ...]
    soft_limits_mm: tuple[float, float]

    @property
    def frames(self) -> tuple[Event, ...]:
        return tuple(e for e in self.events if e.kind == "frame")

    @property
    def darks(self) -> tuple[Event, ...]:
        return tuple(e for e in self.events if e.kind == "dark")


def checked_plan(profile: Profile) -> CheckedPlan:
    """Expand the profile's plan and refuse it unless it is safe to run (the module docstring).

    Every problem is one line of the InputError, each naming the key to change.
    """
    events = expand_plan(profile.plan, profile.geometry, profile.stage.quantize_mm)
    checks: tuple[Callable[[], None], ...] = (
        lambda: check_backlash(profile.plan, profile.stage.backlash_mm),
        lambda: check_limits(events, profile.stage.soft_limits_mm, profile.plan),
        lambda: check_tolerance(events, profile.stage.position_tolerance_mm),
        lambda: check_duration(events, stage_move_time(profile)),
        lambda: check_devices(profile),
    )
    problems = []
    for check in checks:
        try:
            check()
        except InputError as exc:
            problems.append(str(exc))
    if problems:
        raise InputError("\n".join(problems))
    return CheckedPlan(events, profile.stage.soft_limits_mm)


def plan_summary(profile: Profile, plan: CheckedPlan) -> dict[str, Any]:
    """A checked plan as data: its limits, duration estimate and events (`zcam plan --json`)."""
    motion = stage_motion(profile.stage)
    return {
        "soft_limits_mm": list(plan.soft_limits_mm),
        "limits": "ok",
        "estimate_s": profile_duration_s(profile, plan.events),
        "motion": {
            "max_speed_mm_s": motion.max_speed_mm_s,
            "accel_mm_s2": motion.accel_mm_s2,
            "speed_from": motion.speed_from,
            "accel_from": motion.accel_from,
        },
        "events": [event.to_json() for event in plan.events],
    }


UM_PER_MM = 1000.0
MS_PER_S = 1000.0


def useq_sequence(profile: Profile, plan: CheckedPlan) -> Any:
    """The plan's frames as a useq-schema `MDASequence` (the `micromanager` extra), for a
    pymmcore-plus user to run or inspect with their own tools.

    The z plan holds the stage reading of every frame in the order the engine visits them, in
    µm (Micro-Manager's stage unit); a setup event sets the exposure (ms). Dark frames, the
    backlash approach and averaging have no place in an MDASequence: `metadata["zcam"]` states
    them, with each frame's gap (uniform in 1/gap, as the plan is) and stage reading in mm.
    """
    try:
        import useq
    except ModuleNotFoundError:
        raise InputError(
            "--useq: needs useq-schema, which is not installed here: "
            "pip install 'zcam[micromanager]'"
        ) from None
    frames = plan.frames
    exposure_ms = profile.plan.exposure_s * MS_PER_S
    return useq.MDASequence(
        z_plan=useq.ZAbsolutePositions(absolute=[e.target_mm * UM_PER_MM for e in frames]),
        setup=useq.MDAEvent(exposure=exposure_ms),
        metadata={
            "zcam": {
                "description": profile.description,
                "spacing": profile.plan.spacing,
                "stage_mm": [e.target_mm for e in frames],
                "gap_mm": [e.gap_mm for e in frames],
                "approach_mm": [e.approach_mm for e in frames],
                "exposure_s": profile.plan.exposure_s,
                "n_average": profile.plan.n_average,
                "n_dark": len(plan.darks),
                "settle_s": profile.plan.settle_s,
                "pixel_pitch_mm": profile.frame_pixel_pitch_mm,
                "note": (
                    "z positions are stage readings in µm; zcam also approaches each from "
                    "approach_mm (backlash) and takes the dark frames with the light blocked"
                ),
            }
        },
    )
