"""Settings for reconstruction: the scene's depth range, the solver and its regularization.

`lambda_rel` is relative to the data (recon.solvers states the convention): for FISTA-L1 and TV,
λ = lambda_rel · ‖Aᵀi‖∞ with A normalized to ‖A‖ = 1; for Tikhonov, λ = lambda_rel · ‖A‖². So
one value works across exposures and operator scalings. Left unset, it is the solver's default
(`DEFAULT_LAMBDA_REL`), measured on the paper's Fig. 5 experiment: FISTA localizes every point
from 0.1× to 3× its 0.003 (tests/test_paper_fig5.py); Tikhonov does at 0.003 too; TV at 0.003
blurs the balls laterally by up to 1.4 voxels and localizes them at 3e-4 and 3e-5, so its
default is 3e-4.

`iterations` is a budget; `tol` stops sooner, when the objective changes by at most `tol`
relative over an iteration (recon.solvers), 0 to always run the budget. `bin` averages n × n
pixels into one and `roi` = [x, y, width, height] (pixels of the full frame) crops to a region
of interest first; the model then uses the binned pitch (recon.resample.SensorWindow).
`scene_margin` widens the scene beyond the measurement laterally: voxels per side, "auto" (the
default) for the field the measurement constrains well (every point whose shadow covers the
measurement's centre at every gap), or "full" for every point whose shadow falls on the sensor
at some gap, at several times the cost (recon.reconstruct and DESIGN.md §3 give the rule and the
cost).
"""

from __future__ import annotations

from typing import Literal

from pydantic import model_validator

from zcam.config.base import (
    NonNegativeFloat,
    NonNegativeInt,
    PositiveFloat,
    PositiveInt,
    PositiveLength,
    Settings,
)

DEFAULT_LAMBDA_REL = {"fista": 0.003, "tikhonov": 0.003, "tv": 0.0003}
DEFAULT_TOL = 0.0


class ReconSettings(Settings):
    """How to turn a stack into a volume."""

    depth_near_mm: PositiveLength = 5.0
    depth_far_mm: PositiveLength = 10.0
    solver: Literal["tikhonov", "fista", "tv"] = "fista"
    lambda_rel: PositiveFloat | None = None
    iterations: PositiveInt = 50
    tol: NonNegativeFloat = DEFAULT_TOL
    bin: PositiveInt = 1
    roi: tuple[NonNegativeInt, NonNegativeInt, PositiveInt, PositiveInt] | None = None
    scene_margin: Literal["auto", "full"] | NonNegativeInt = "auto"

    def lambda_for(self, solver: str | None = None) -> float:
        """The profile's `lambda_rel`, or the default of `solver` (the profile's solver if None)."""
        return (
            self.lambda_rel
            if self.lambda_rel is not None
            else DEFAULT_LAMBDA_REL[solver or self.solver]
        )

    @model_validator(mode="after")
    def _depth_range(self) -> ReconSettings:
        if not self.depth_near_mm < self.depth_far_mm:
            raise ValueError(
                f"depth_near_mm: expected depth_near_mm < depth_far_mm, got {self.depth_near_mm} "
                f"and {self.depth_far_mm}"
            )
        return self
