"""Settings for reconstruction: the scene's depth range, the solver and its regularization.

`solver` names a solver of recon's registry (`recon.registry`, which checks the name: config
does not import recon); the default is `sparsa`, non-negative L1. `lambda_rel` is relative to
the data (recon.solvers states the convention): for the L1 and TV solvers,
λ = lambda_rel · ‖Aᵀi‖∞ with A normalized to ‖A‖ = 1; for Tikhonov, λ = lambda_rel · ‖A‖². So
one value works across exposures and operator scalings. Left unset, it is the solver's default
(its registry entry), measured on the paper's Fig. 5 experiment: L1 localizes every point from
0.1× to 3× its 0.003 (tests/test_paper_fig5.py); Tikhonov does at 0.003 too; TV at 0.003 blurs
the balls laterally by up to 1.4 voxels and localizes them at 3e-4 and 3e-5, so its default is
3e-4. `"auto"` chooses λ from the data (`recon.regularization_choice`).

`iterations` is a budget; `tol` stops sooner, when the objective changes by at most `tol`
relative over an iteration (recon.solvers), 0 to always run the budget. `bin` averages n × n
pixels into one and `roi` = [x, y, width, height] (pixels of the full frame) crops to a region
of interest first; the model then uses the binned pitch (recon.resample.SensorWindow).
`scene_margin` widens the scene beyond the measurement laterally: voxels per side, or "auto" to
hold every point whose shadow falls on the sensor at some gap (recon.reconstruct states the
cost).
"""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import Field, model_validator

from zcam.config.base import (
    NonNegativeFloat,
    NonNegativeInt,
    PositiveFloat,
    PositiveInt,
    Settings,
    Text,
)

DEFAULT_SOLVER = "sparsa"
DEFAULT_TOL = 0.0
AUTO = "auto"
SolverName = Annotated[Text, Field(pattern=r"^[a-z][a-z0-9_-]*$")]
"""A registry name: lower-case letters, digits, `-` and `_` (recon.registry checks it exists)."""
LambdaRel = PositiveFloat | Literal["auto"]


class ReconSettings(Settings):
    """How to turn a stack into a volume."""

    depth_near_mm: PositiveFloat = 5.0
    depth_far_mm: PositiveFloat = 10.0
    solver: SolverName = DEFAULT_SOLVER
    lambda_rel: LambdaRel | None = None
    iterations: PositiveInt = 50
    tol: NonNegativeFloat = DEFAULT_TOL
    bin: PositiveInt = 1
    roi: tuple[NonNegativeInt, NonNegativeInt, PositiveInt, PositiveInt] | None = None
    scene_margin: Literal["auto"] | NonNegativeInt = "auto"

    @model_validator(mode="after")
    def _depth_range(self) -> ReconSettings:
        if not self.depth_near_mm < self.depth_far_mm:
            raise ValueError(
                f"depth_near_mm: expected depth_near_mm < depth_far_mm, got {self.depth_near_mm} "
                f"and {self.depth_far_mm}"
            )
        return self
