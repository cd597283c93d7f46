"""Settings for reconstruction: the scene's depth range, the solver and its regularization.

Two models: `ReconSettings` is a profile's `[recon]` block (its keys are the profile's:
`depth_near_mm`, `depth_far_mm`, `bin`, `roi`), and `ReconOptions` is one reconstruction's
options, with one name each, which the Python API's keywords (`zcam.reconstruct`), the command
line's flags (`zcam reconstruct`: `--iters` is `iterations`, `--bin` `binning`, `--roi`
`roi_px`, `--lambda` `lambda_rel`) and each task of a sweep are checked into once; an option
left None takes the run profile's `[recon]` value (`ReconOptions.resolved`).

`solver` names a solver of recon's registry (`recon.registry`, the one place that maps a name
to a solver): config does not import recon, so here a name is checked for its shape alone
(`SolverName`), and the registry refuses an unknown one, listing the registered ones, before
any work. The default is `sparsa`, non-negative L1 (`DEFAULT_SOLVER`).

`lambda_rel` is relative to the data (recon.solvers states the convention): for the L1 and TV
solvers, λ = lambda_rel · ‖Aᵀi‖∞ with A normalized to ‖A‖ = 1; for Tikhonov,
λ = lambda_rel · ‖A‖². So one value works across exposures and operator scalings. Left unset,
it is the solver's default (its registry entry, `recon.registry.default_lambda_rel`), measured
on the paper's Fig. 5 experiment: L1 localizes every point from 0.1× to 3× its 0.003
(tests/test_paper_fig5.py); Tikhonov does at 0.003 too; TV at 0.003 blurs the balls laterally
by up to 1.4 voxels and localizes them at 3e-4 and 3e-5, so its default is 3e-4. `"auto"`
(`AUTO`) chooses λ from the data as the reconstruction runs (`recon.regularization_choice`).

`iterations` is a budget; `tol` stops sooner, when the objective changes by at most `tol`
relative over an iteration (recon.solvers), 0 to always run the budget. `bin` averages n × n
pixels into one and `roi` = [x, y, width, height] (pixels of the full frame) crops to a region
of interest first; the model then uses the binned pitch (recon.resample.SensorWindow).
`scene_margin` widens the scene beyond the measurement laterally: voxels per side, "auto" (the
default) for the field the measurement constrains well (every point whose shadow covers the
measurement's centre at every gap), or "full" for every point whose shadow falls on the sensor
at some gap, at several times the cost (recon.reconstruct and DESIGN.md §3 give the rule and the
cost). `model` is the forward model the solver fits (recon.reconstruct.ModelPath), `kernel` the
mask it is built from, `planes` the frames it uses (recon.reconstruct.plan_problem).
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable
from typing import Annotated, Any, Literal

from pydantic import AfterValidator, Field, PlainValidator, model_validator

from zcam.config.arguments import Arguments
from zcam.config.base import (
    MAX_LENGTH_MM,
    NonNegativeFloat,
    NonNegativeInt,
    PositiveInt,
    PositiveLength,
    Settings,
    Text,
)

DEFAULT_SOLVER = "sparsa"
DEFAULT_TOL = 0.0
AUTO = "auto"
"""`lambda_rel = "auto"`: λ chosen from the data (module docstring)."""
SOLVER_NAME = re.compile(r"[a-z][a-z0-9_-]*")
LAMBDA_REL_FORMS = "a finite number > 0 or 'auto'"


def _solver_name(name: str) -> str:
    if SOLVER_NAME.fullmatch(name) is None:
        raise ValueError(
            "expected a solver's name: lower-case letters, digits, '-' and '_' "
            "(recon.registry lists the solvers)"
        )
    return name


def _lambda_rel(value: Any) -> float | str:
    """`value` as a λ_rel: "auto", or a number (not a bool, not a string) finite and > 0."""
    if value == AUTO:
        return AUTO
    number = isinstance(value, int | float) and not isinstance(value, bool)
    if not (number and math.isfinite(value) and value > 0):
        raise ValueError(f"expected {LAMBDA_REL_FORMS}")
    return float(value)


SolverName = Annotated[Text, AfterValidator(_solver_name)]
"""The name a registered solver could have (`recon.registry` checks that one is)."""
LambdaRel = Annotated[float | str, PlainValidator(_lambda_rel)]
"""λ_rel: a finite number > 0, or "auto" (module docstring); one message for either form."""
RegionPx = tuple[NonNegativeInt, NonNegativeInt, PositiveInt, PositiveInt]
"""(x, y, width, height) in pixels of the full frame."""
SceneMarginSetting = Literal["auto", "full"] | NonNegativeInt
"""Voxels per side, "auto" or "full" (module docstring)."""


class ReconSettings(Settings):
    """How to turn a stack into a volume: a profile's `[recon]` block."""

    depth_near_mm: PositiveLength = 5.0
    depth_far_mm: PositiveLength = 10.0
    solver: SolverName = DEFAULT_SOLVER
    lambda_rel: LambdaRel | None = None
    iterations: PositiveInt = 50
    tol: NonNegativeFloat = DEFAULT_TOL
    bin: PositiveInt = 1
    roi: RegionPx | None = None
    scene_margin: SceneMarginSetting = "auto"

    @model_validator(mode="after")
    def _depth_range(self) -> ReconSettings:
        if not self.depth_near_mm < self.depth_far_mm:
            raise ValueError(
                f"depth_near_mm: expected depth_near_mm < depth_far_mm, got {self.depth_near_mm} "
                f"and {self.depth_far_mm}"
            )
        return self


PROFILE_DEFAULTS = ReconSettings()
"""The `[recon]` block of a profile that says nothing about it."""


class ReconOptions(Arguments):
    """One reconstruction's options, checked before any work (`ReconOptions.checked(**options)`,
    one `InputError` line per wrong option, naming it as its reader knows it: `binning` to a
    Python caller, `--bin` on the command line). An option not given takes the run profile's
    `[recon]` value (`resolved`); `lambda_rel` None is the solver's default. The solver's name
    is checked for its shape here and against recon's registry by the reconstruction (module
    docstring)."""

    solver: SolverName = PROFILE_DEFAULTS.solver
    lambda_rel: LambdaRel | None = None
    iterations: PositiveInt = PROFILE_DEFAULTS.iterations
    tol: NonNegativeFloat = PROFILE_DEFAULTS.tol
    model: Literal["sensor", "resampled"] = "sensor"
    kernel: Literal["mask", "psf"] = "mask"
    planes: Text | list[NonNegativeInt] = Field(
        default="all", description="'all', 'farthest' or a list of frame indices"
    )
    depth_range_mm: tuple[PositiveLength, PositiveLength] = Field(
        default=(PROFILE_DEFAULTS.depth_near_mm, PROFILE_DEFAULTS.depth_far_mm),
        description=f"(near, far) depths in mm, 0 < near < far ≤ {MAX_LENGTH_MM:g}",
    )
    binning: PositiveInt = PROFILE_DEFAULTS.bin
    roi_px: RegionPx | None = Field(
        default=PROFILE_DEFAULTS.roi, description="(x, y, width, height) in whole pixels"
    )
    scene_margin: SceneMarginSetting = Field(
        default=PROFILE_DEFAULTS.scene_margin,
        description="'auto', 'full' or a whole number of voxels ≥ 0",
    )

    @classmethod
    def from_keywords(cls, **keywords: Any) -> ReconOptions:
        """`checked` options from keywords, a keyword that is None not given (the profile's)."""
        return cls.checked(**{name: value for name, value in keywords.items() if value is not None})

    @model_validator(mode="after")
    def _near_before_far(self) -> ReconOptions:
        near, far = self.depth_range_mm
        if not near < far:
            raise ValueError(f"depth_range_mm: expected 0 < near < far, got {near} {far}")
        return self

    def resolved(
        self, defaults: ReconSettings, default_lambda_rel: Callable[[str], float]
    ) -> ReconOptions:
        """These options, each one not given taken from `defaults` (a run profile's `[recon]`
        block), and `lambda_rel` from the solver's default (`default_lambda_rel(solver)`,
        recon's registry) when neither gives one."""
        profile = {
            "solver": defaults.solver,
            "lambda_rel": defaults.lambda_rel,
            "iterations": defaults.iterations,
            "tol": defaults.tol,
            "depth_range_mm": (defaults.depth_near_mm, defaults.depth_far_mm),
            "binning": defaults.bin,
            "roi_px": defaults.roi,
            "scene_margin": defaults.scene_margin,
        }
        chosen = {**profile, **{name: getattr(self, name) for name in self.model_fields_set}}
        if chosen["lambda_rel"] is None:
            chosen["lambda_rel"] = default_lambda_rel(chosen["solver"])
        return self.model_copy(update=chosen)

    def updated(self, **keywords: Any) -> ReconOptions:
        """These options with `keywords` given too (`from_keywords`: checked, None not given)."""
        given = self.model_dump(include=self.model_fields_set)
        return self.from_keywords(**{**given, **keywords})

    def given(self) -> dict[str, Any]:
        """The options given (not left to the profile), as JSON values."""
        return self.model_dump(mode="json", include=self.model_fields_set)
