"""Settings for an acquisition plan: which gaps to visit, and how.

Positions are always absolute gaps in mm (there is no relative form, so a missing reference can
never turn a relative plan into an absolute one). `spacing = "inverse"` places `n_positions` gaps
uniformly in 1/D between `gap_near_mm` and `gap_far_mm`, which is what the convolutional model
needs (DESIGN.md §3); `"linear"` spaces them uniformly in D; `"explicit"` takes `gaps_mm`.
Every position is approached from the same side (`approach`), after an overshoot of
`overshoot_mm` beyond the target, so backlash is always taken up the same way. A failed event
(a stage timeout or rejected command, a camera timeout, a stale frame) is tried again up to
`retries` times before the run stops. Explicit gaps are strictly monotonic (increasing or
decreasing, no gap twice), so the stack is one sweep and never revisits a position.
"""

from __future__ import annotations

import itertools
from typing import Annotated, Literal

from pydantic import Field, field_validator, model_validator

from zcam.config.base import (
    Int,
    NonNegativeInt,
    NonNegativeLength,
    PositiveInt,
    PositiveLength,
    PositiveSeconds,
    Seconds,
    Settings,
)


class PlanSettings(Settings):
    """A z-stack plan, in gaps (mm)."""

    gap_near_mm: PositiveLength = 5.0
    gap_far_mm: PositiveLength = 10.0
    n_positions: Annotated[Int, Field(ge=1, le=100_000)] = 64
    spacing: Literal["inverse", "linear", "explicit"] = "inverse"
    gaps_mm: Annotated[tuple[PositiveLength, ...], Field(max_length=100_000)] = ()
    approach: Literal["from_near", "from_far"] = "from_near"
    overshoot_mm: NonNegativeLength = 0.05
    settle_s: Seconds = 0.05
    exposure_s: PositiveSeconds = 0.005
    n_average: Annotated[PositiveInt, Field(le=10_000)] = 1
    n_dark: Annotated[NonNegativeInt, Field(le=10_000)] = 0
    retries: Annotated[Int, Field(ge=0, le=100)] = 2

    @field_validator("gaps_mm")
    @classmethod
    def _monotonic(cls, gaps_mm: tuple[float, ...]) -> tuple[float, ...]:
        steps = [b - a for a, b in itertools.pairwise(gaps_mm)]
        if all(step > 0 for step in steps) or all(step < 0 for step in steps):
            return gaps_mm
        for index, step in enumerate(steps, start=1):
            if step == 0:
                raise ValueError(
                    f"expected distinct gaps, but gaps_mm[{index}] = {gaps_mm[index]} repeats "
                    f"gaps_mm[{index - 1}], got {list(gaps_mm)}"
                )
        turn = next(k for k in range(1, len(steps)) if (steps[k] > 0) != (steps[0] > 0))
        raise ValueError(
            f"expected strictly increasing or strictly decreasing gaps, but gaps_mm[{turn + 1}] "
            f"= {gaps_mm[turn + 1]} turns back, got {list(gaps_mm)}"
        )

    @model_validator(mode="after")
    def _consistent(self) -> PlanSettings:
        if self.spacing == "explicit":
            if len(self.gaps_mm) == 0:
                raise ValueError("gaps_mm: expected a list of gaps when spacing = 'explicit'")
        else:
            if not self.gap_near_mm < self.gap_far_mm:
                raise ValueError(
                    f"gap_near_mm: expected gap_near_mm < gap_far_mm, got {self.gap_near_mm} "
                    f"and {self.gap_far_mm}"
                )
            if self.gaps_mm:
                raise ValueError(
                    f"gaps_mm: only allowed with spacing = 'explicit', not {self.spacing!r}"
                )
        return self
