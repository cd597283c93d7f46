"""Base model and value types shared by every settings block.

Every block forbids unknown keys (a typo must never be silently ignored), is frozen once
validated, and round-trips through JSON and TOML. Lengths are in millimetres, times in
seconds, as DESIGN.md §2 states.

A profile means what it says, so every value is strict and finite:

- a number is a TOML number: `true` or `"0.5"` is refused, not read as 1.0 or 0.5; an integer
  where a float is meant is accepted (1 → 1.0), a float where an integer is meant is not;
- `inf` and `nan` are refused everywhere (a timeout of `inf` would wait forever, a tolerance
  of `inf` would switch the read-back check off);
- integers fit in 64 bits; times (`Seconds`) are at most `MAX_SECONDS`, which `time.sleep` and
  the serial timeouts can honour;
- physical values have physical bounds: a length (`Length`, a gap, a depth, a stage reading) is
  at most `MAX_LENGTH_MM` in size, a pitch (`Pitch`, a mask cell, a pixel) lies in
  `PITCH_RANGE_MM`, so that no later product of them overflows or vanishes (1e308 mm, 1e-300 mm);
- a boolean is `true` or `false`, a string is a string.

The types below carry pydantic's names (`PositiveFloat`, `NonNegativeInt`, …) with those rules
added: the settings modules import them from here, never from pydantic. `ProfilePath` is a file
named in a profile: a relative path resolves against the profile's folder (the `base_dir` of
the validation context, which `config.profile.load_profile` sets), `~` against the home folder.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

from pydantic import (
    AfterValidator,
    AllowInfNan,
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Field,
    Strict,
    ValidationInfo,
)

MAX_SECONDS = 3600.0
"""The longest time a profile may state (an exposure, a timeout, a settle time), in s."""

Finite = Annotated[float, Strict(), AllowInfNan(False)]
"""A finite float; an int is taken as a float, a bool or a string is refused."""
PositiveFloat = Annotated[Finite, Field(gt=0)]
NonNegativeFloat = Annotated[Finite, Field(ge=0)]
Int = Annotated[int, Strict(), Field(ge=-(2**63), lt=2**63)]
"""A 64-bit integer; a float (even 2.0), a bool or a string is refused."""
PositiveInt = Annotated[Int, Field(gt=0)]
NonNegativeInt = Annotated[Int, Field(ge=0)]
Bool = Annotated[bool, Strict()]
Text = Annotated[str, Strict()]
Seconds = Annotated[NonNegativeFloat, Field(le=MAX_SECONDS)]
PositiveSeconds = Annotated[PositiveFloat, Field(le=MAX_SECONDS)]
MAX_LENGTH_MM = 10_000.0
"""The largest length a profile may state (a gap, a depth, a stage reading, a travel): 10 m."""
PITCH_RANGE_MM = (1e-4, 100.0)
"""The pitch of a mask cell or a sensor pixel: from 0.1 µm to 10 cm."""
Length = Annotated[Finite, Field(ge=-MAX_LENGTH_MM, le=MAX_LENGTH_MM)]
PositiveLength = Annotated[PositiveFloat, Field(le=MAX_LENGTH_MM)]
NonNegativeLength = Annotated[NonNegativeFloat, Field(le=MAX_LENGTH_MM)]
Pitch = Annotated[Finite, Field(ge=PITCH_RANGE_MM[0], le=PITCH_RANGE_MM[1])]


def _path_text(value: Any) -> Any:
    if isinstance(value, Path):
        return value
    if not isinstance(value, str):
        raise ValueError(f"expected a file path (a string), got {value!r}")
    if not value.strip():
        raise ValueError("expected a file path, got an empty string")
    return value


def _profile_relative(path: Path, info: ValidationInfo) -> Path:
    path = path.expanduser()
    base_dir = (info.context or {}).get("base_dir")
    if path.is_absolute() or base_dir is None:
        return path
    return Path(base_dir).resolve() / path


ProfilePath = Annotated[Path, BeforeValidator(_path_text), AfterValidator(_profile_relative)]


class Settings(BaseModel):
    """A frozen, strict settings block."""

    model_config = ConfigDict(extra="forbid", frozen=True, validate_default=True)


def ordered_range(value: tuple[float, float]) -> tuple[float, float]:
    """Validate a `[min, max]` pair with min < max."""
    low, high = value
    if not low < high:
        raise ValueError("expected [min, max] with min < max")
    return value
