"""Settings for the optical train: the mask, the sensor and the stage-to-gap geometry.

The mask lies in the plane z = 0, the sensor a gap D > 0 behind it (DESIGN.md §2). The stage
reading s (mm) maps to the gap by D = D0 + g·s, with D0 the gap at stage zero and g = ±1 times
any steps-per-mm error (DESIGN.md §4).
"""

from __future__ import annotations

import math
from typing import Annotated, Literal

from pydantic import Field, field_validator

from zcam.config.base import (
    Bool,
    Finite,
    Int,
    Length,
    NonNegativeInt,
    Pitch,
    PositiveInt,
    PositiveLength,
    ProfilePath,
    Settings,
)


class PinholeMask(Settings):
    """One open square cell of side `pitch_mm`."""

    kind: Literal["pinhole"] = "pinhole"
    pitch_mm: Pitch = 0.1


class StereoMask(Settings):
    """Two open cells `separation_mm` apart (centre to centre) along x."""

    kind: Literal["stereo"] = "stereo"
    pitch_mm: Pitch = 0.1
    separation_mm: PositiveLength = 1.0


class ApertureMask(Settings):
    """An open disc of `diameter_mm`, rasterized onto cells of `pitch_mm`."""

    kind: Literal["aperture"] = "aperture"
    pitch_mm: Pitch = 0.01
    diameter_mm: PositiveLength = 1.0


class MSequenceMask(Settings):
    """Separable M-sequence mask: the outer product of a length 2^order − 1 sequence.

    `signed = false` is the physical transmission max(0, s sᵀ); `signed = true` the ±1 pattern,
    for analysis only.
    """

    kind: Literal["mseq"] = "mseq"
    pitch_mm: Pitch = 0.03
    order: Annotated[Int, Field(ge=2, le=16)] = 8
    signed: Bool = False


class RandomMask(Settings):
    """Seeded random binary mask of `n_cells` × `n_cells`, open with probability `fill`."""

    kind: Literal["random"] = "random"
    pitch_mm: Pitch = 0.03
    n_cells: Annotated[PositiveInt, Field(le=10_000)] = 64
    fill: Annotated[Finite, Field(gt=0.0, lt=1.0)] = 0.5
    seed: NonNegativeInt = 0


class MuraMask(Settings):
    """Modified uniformly redundant array of prime side `size` (size ≡ 1 mod 4)."""

    kind: Literal["mura"] = "mura"
    pitch_mm: Pitch = 0.03
    size: Annotated[PositiveInt, Field(le=10_000)] = 101

    @field_validator("size")
    @classmethod
    def _prime_one_mod_four(cls, size: int) -> int:
        is_prime = size > 1 and all(size % d for d in range(2, math.isqrt(size) + 1))
        if not (is_prime and size % 4 == 1):
            raise ValueError("expected a prime ≡ 1 (mod 4), such as 5, 13, 101")
        return size


class FileMask(Settings):
    """A mask read from a PNG or TIFF image: each pixel one cell, transmission = value / max.

    A relative `path` is relative to the profile's folder.
    """

    kind: Literal["file"] = "file"
    pitch_mm: Pitch
    path: ProfilePath


MaskSettings = Annotated[
    PinholeMask | StereoMask | ApertureMask | MSequenceMask | RandomMask | MuraMask | FileMask,
    Field(discriminator="kind"),
]


class SensorSettings(Settings):
    """The image sensor: pixel pitch, shape as (rows, columns) and bit depth."""

    pixel_pitch_mm: Pitch = 0.0768
    shape: tuple[PositiveInt, PositiveInt] = (114, 171)
    bit_depth: Literal[8, 10, 12, 14, 16] = 12

    @field_validator("bit_depth", mode="before")
    @classmethod
    def _integer_depth(cls, bit_depth: object) -> object:
        if isinstance(bit_depth, bool) or not isinstance(bit_depth, int):
            raise ValueError(
                f"expected an integer bit depth (8, 10, 12, 14 or 16), got {bit_depth!r}"
            )
        return bit_depth

    @field_validator("shape")
    @classmethod
    def _sane_shape(cls, shape: tuple[int, int]) -> tuple[int, int]:
        if shape[0] * shape[1] > 100_000_000:
            raise ValueError("expected at most 1e8 pixels (rows, columns)")
        return shape


class GeometrySettings(Settings):
    """Mapping from stage reading s (mm) to gap D (mm): D = gap_at_stage_zero_mm + gap_per_stage_mm·s.

    `min_safe_gap_mm` is the closest the sensor may ever come to the mask: soft limits, plan
    approaches and homing are refused when they could bring the gap below it.
    """

    gap_at_stage_zero_mm: Length = 0.0
    gap_per_stage_mm: Finite = 1.0
    min_safe_gap_mm: PositiveLength = 0.5

    @field_validator("gap_per_stage_mm")
    @classmethod
    def _nonzero_gain(cls, gain: float) -> float:
        if not 1e-3 <= abs(gain) <= 1e3:
            raise ValueError(
                f"expected a finite, non-zero gain of magnitude 0.001 to 1000 (±1 for a nominal "
                f"stage), got {gain}"
            )
        return gain

    def gap_mm(self, stage_mm: float) -> float:
        """Gap for a stage reading."""
        return self.gap_at_stage_zero_mm + self.gap_per_stage_mm * stage_mm

    def stage_mm(self, gap_mm: float) -> float:
        """Stage reading that gives a gap."""
        return (gap_mm - self.gap_at_stage_zero_mm) / self.gap_per_stage_mm
