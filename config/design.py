"""Settings for mask design (`zcam design-mask`, `zcam.design_mask`): the rig, the mask, the search.

The rig's numbers default to the paper's Fig. 5 configuration (the profile defaults: 114 × 171
pixels of 0.0768 mm, 64 gaps from 5 to 10 mm uniform in 1/gap, scene depths 5–10 mm); a profile
supplies them instead (`DesignRig.from_profile`). The mask is `cells` (rows, columns) of side
`pitch_mm`, by default the mseq-2-8 extent (255 × 255 cells of 0.03 mm). Lengths in mm.

`open_area` bounds the open fraction of the cells; `min_feature_mm` (a whole number of cells,
default one) is the fabrication's smallest feature: every run of equal values in a separable
design's sequences, and every open or closed region of a general one, is at least that wide.
The cost (recon.analysis.design_cost) is on the analysis spectrum (`window` "hann", as
`zcam analyze` shows it) or on the operator's (`window` "none"), of m(α/σ) or with `falloff`
m(α/σ)/σ², for a scene of `lit_voxels` lit voxels at `dynamic_range_db`; the search (recon.mask_design) runs `iterations` gradient iterations from
each of `starts` starts seeded by `seed`, then up to `moves` discrete moves from the best.
"""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import Field, model_validator

from zcam.config.base import (
    Bool,
    Finite,
    NonNegativeInt,
    PositiveFloat,
    PositiveInt,
    Settings,
)

Fraction = Annotated[Finite, Field(ge=0.0, le=1.0)]


class DesignRig(Settings):
    """The rig a mask is designed for: sensor, stack and scene depths."""

    pixel_pitch_mm: PositiveFloat = 0.0768
    sensor_shape: tuple[PositiveInt, PositiveInt] = (114, 171)
    gap_near_mm: PositiveFloat = 5.0
    gap_far_mm: PositiveFloat = 10.0
    n_positions: Annotated[PositiveInt, Field(ge=2)] = 64
    depth_near_mm: PositiveFloat = 5.0
    depth_far_mm: PositiveFloat = 10.0

    @model_validator(mode="after")
    def _ranges(self) -> DesignRig:
        if not self.gap_near_mm < self.gap_far_mm:
            raise ValueError(
                f"gap_near_mm: expected less than gap_far_mm ({self.gap_far_mm}), got {self.gap_near_mm}"
            )
        if not self.depth_near_mm < self.depth_far_mm:
            raise ValueError(
                f"depth_near_mm: expected less than depth_far_mm ({self.depth_far_mm}), got "
                f"{self.depth_near_mm}"
            )
        return self


class DesignSettings(Settings):
    """What to design and how: mask cells and constraints, cost, search."""

    rig: DesignRig = DesignRig()
    pitch_mm: PositiveFloat = 0.03
    cells: tuple[Annotated[PositiveInt, Field(le=4096)], Annotated[PositiveInt, Field(le=4096)]] = (
        255,
        255,
    )
    open_area: tuple[Fraction, Fraction] = (0.4, 0.6)
    min_feature_mm: PositiveFloat | None = None
    structure: Literal["separable", "general"] = "separable"
    levels: Literal["binary", "grey"] = "binary"
    dynamic_range_db: PositiveFloat = 71.95
    lit_voxels: PositiveFloat = 300.0
    falloff: Bool = False
    window: Literal["hann", "none"] = "hann"
    start: Literal["random", "mseq"] = "random"
    seed: NonNegativeInt = 0
    starts: Annotated[PositiveInt, Field(le=1000)] = 8
    iterations: PositiveInt = 30
    moves: NonNegativeInt = 100

    @model_validator(mode="after")
    def _consistent(self) -> DesignSettings:
        low, high = self.open_area
        if not low < high:
            raise ValueError(f"open_area: expected [min, max] with min < max, got [{low}, {high}]")
        if self.min_feature_cells < 1 or not (
            abs(self.min_feature_cells * self.pitch_mm - self.feature_mm) <= 1e-9 * self.feature_mm
        ):
            raise ValueError(
                f"min_feature_mm: expected a whole number of cells of {self.pitch_mm} mm, got "
                f"{self.feature_mm}"
            )
        if self.min_feature_cells > min(self.cells):
            raise ValueError(
                f"min_feature_mm: expected at most the mask's {min(self.cells)} cells, got "
                f"{self.min_feature_cells}"
            )
        return self

    @property
    def feature_mm(self) -> float:
        """The smallest feature (mm): `min_feature_mm`, or one cell."""
        return self.pitch_mm if self.min_feature_mm is None else self.min_feature_mm

    @property
    def min_feature_cells(self) -> int:
        """The smallest feature in cells."""
        return round(self.feature_mm / self.pitch_mm)

    @property
    def half_extent_mm(self) -> tuple[float, float]:
        """Half extents (y, x) of the cell array (mm)."""
        return (self.cells[0] * self.pitch_mm / 2, self.cells[1] * self.pitch_mm / 2)
