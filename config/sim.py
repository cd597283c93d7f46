"""Settings for the simulated rig: the scene, rendering options, sensor noise and imperfections.

Scene coordinates follow DESIGN.md §2: x along sensor columns, y along rows, depth z > 0 in
front of the mask, all in mm. A scene block is discriminated by `kind`:

- `points`: point sources at `positions_mm` ([x, y, z] each) with `weights` (default 1 each);
- `spheres`: solid balls of `diameter_mm` at `centres_mm`, each a lattice of points
  `lattice_mm` apart whose weights sum to the ball's weight;
- `plane`: a textured rectangle of `size_mm` (width, height) centred at `centre_mm` (x, y) on
  the plane z = `depth_mm`, optionally tilted: z = depth + tilt[0]·(x − cx) + tilt[1]·(y − cy)
  (tangents). The texture is a built-in `pattern` or an image `path` (PNG, TIFF or .npy);
- `cloud`: a point cloud, `n_points` seeded uniform points in a box, or read from a .npy file
  of rows [x, y, z] or [x, y, z, weight];
- `file`: a small TOML scene file holding `[[objects]]` of the kinds above (for several objects).

Imperfections (`[sim.truth]`) are magnitudes; each actual value is drawn from the profile's
`seed` (zero magnitude = ideal rig). Drift is in pixels: the shift of the image content on the
sensor, along (columns, rows).
"""

from __future__ import annotations

import math
from typing import Annotated, Literal

from pydantic import Field, ValidationError, field_validator, model_validator

from zcam.config.base import (
    Bool,
    Finite,
    Int,
    NonNegativeFloat,
    NonNegativeInt,
    NonNegativeLength,
    PositiveFloat,
    PositiveInt,
    PositiveLength,
    ProfilePath,
    Settings,
    Text,
)
from zcam.config.errors import InputError
from zcam.config.messages import validation_lines

Vector3 = tuple[Finite, Finite, Finite]


def _in_front(positions: tuple[Vector3, ...]) -> tuple[Vector3, ...]:
    for index, position in enumerate(positions):
        if position[2] <= 0:
            raise ValueError(
                f"expected depth z > 0 (in front of the mask) for every entry, "
                f"got z = {position[2]} at index {index}"
            )
    return positions


def _matching_weights(weights: tuple[float, ...], n_items: int) -> None:
    if weights and len(weights) != n_items:
        raise ValueError(
            f"weights: expected one weight per object ({n_items}) or none, got {len(weights)}"
        )


class PointsScene(Settings):
    """Point sources."""

    kind: Literal["points"] = "points"
    positions_mm: Annotated[tuple[Vector3, ...], Field(max_length=1_000_000)] = ((0.0, 0.0, 100.0),)
    weights: Annotated[tuple[NonNegativeFloat, ...], Field(max_length=1_000_000)] = ()

    @field_validator("positions_mm")
    @classmethod
    def _positions(cls, positions: tuple[Vector3, ...]) -> tuple[Vector3, ...]:
        return _in_front(positions)

    @model_validator(mode="after")
    def _weights(self) -> PointsScene:
        _matching_weights(self.weights, len(self.positions_mm))
        return self


class SpheresScene(Settings):
    """Solid balls, each a lattice of points whose weights sum to the ball's weight."""

    kind: Literal["spheres"] = "spheres"
    centres_mm: Annotated[tuple[Vector3, ...], Field(max_length=10_000)] = ((0.0, 0.0, 7.5),)
    diameter_mm: PositiveFloat = 0.2
    lattice_mm: PositiveFloat = 0.02
    weights: tuple[NonNegativeFloat, ...] = ()

    @field_validator("centres_mm")
    @classmethod
    def _centres(cls, centres: tuple[Vector3, ...]) -> tuple[Vector3, ...]:
        return _in_front(centres)

    @model_validator(mode="after")
    def _consistent(self) -> SpheresScene:
        _matching_weights(self.weights, len(self.centres_mm))
        if self.diameter_mm / self.lattice_mm > 200:
            raise ValueError(
                f"lattice_mm: expected at most 200 lattice steps per diameter, got "
                f"{self.diameter_mm / self.lattice_mm:.0f}"
            )
        for index, centre in enumerate(self.centres_mm):
            if centre[2] - self.diameter_mm / 2 <= 0:
                raise ValueError(
                    f"centres_mm: expected every ball in front of the mask (z − diameter/2 > 0), "
                    f"got z = {centre[2]} at index {index}"
                )
        return self


class PlaneScene(Settings):
    """A textured rectangle on a (possibly tilted) plane."""

    kind: Literal["plane"] = "plane"
    depth_mm: PositiveFloat = 50.0
    size_mm: tuple[PositiveFloat, PositiveFloat] = (20.0, 20.0)
    centre_mm: tuple[Finite, Finite] = (0.0, 0.0)
    tilt: tuple[Finite, Finite] = (0.0, 0.0)
    pattern: Literal["checker", "bars", "uniform", "file"] = "checker"
    texels: tuple[PositiveInt, PositiveInt] = (8, 8)
    path: ProfilePath | None = None
    radiance: NonNegativeFloat = 1.0

    @model_validator(mode="after")
    def _consistent(self) -> PlaneScene:
        if (self.pattern == "file") != (self.path is not None):
            raise ValueError("path: expected a texture path exactly when pattern = 'file'")
        if self.texels[0] * self.texels[1] > 16_000_000:
            raise ValueError(f"texels: expected at most 1.6e7 texels, got {list(self.texels)}")
        half_w, half_h = self.size_mm[0] / 2, self.size_mm[1] / 2
        nearest = self.depth_mm - abs(self.tilt[0]) * half_w - abs(self.tilt[1]) * half_h
        if nearest <= 0:
            raise ValueError(
                f"tilt: expected the whole tilted plane in front of the mask (z > 0), its "
                f"nearest corner is at z = {nearest:.4g}"
            )
        return self


class CloudScene(Settings):
    """A point cloud: seeded uniform points in a box, or rows read from a .npy file."""

    kind: Literal["cloud"] = "cloud"
    path: ProfilePath | None = None
    n_points: PositiveInt = 100
    box_min_mm: Vector3 = (-2.0, -2.0, 5.0)
    box_max_mm: Vector3 = (2.0, 2.0, 10.0)
    weight: NonNegativeFloat = 1.0
    seed: NonNegativeInt = 0

    @model_validator(mode="after")
    def _box(self) -> CloudScene:
        if not all(lo < hi for lo, hi in zip(self.box_min_mm, self.box_max_mm, strict=True)):
            raise ValueError(
                f"box_min_mm: expected box_min_mm < box_max_mm on every axis, got "
                f"{list(self.box_min_mm)} and {list(self.box_max_mm)}"
            )
        if self.box_min_mm[2] <= 0:
            raise ValueError(
                f"box_min_mm: expected depth z > 0 (in front of the mask), got z = {self.box_min_mm[2]}"
            )
        if self.n_points > 1_000_000:
            raise ValueError(f"n_points: expected at most 1e6 points, got {self.n_points}")
        return self


class FileScene(Settings):
    """A TOML scene file with `[[objects]]` tables (points, spheres, plane, cloud)."""

    kind: Literal["file"] = "file"
    path: ProfilePath


ObjectSettings = Annotated[
    PointsScene | SpheresScene | PlaneScene | CloudScene, Field(discriminator="kind")
]
SceneSettings = Annotated[
    PointsScene | SpheresScene | PlaneScene | CloudScene | FileScene,
    Field(discriminator="kind"),
]


class SceneFile(Settings):
    """The content of a scene file: a list of objects, rendered together."""

    description: Text = ""
    objects: tuple[ObjectSettings, ...] = Field(min_length=1)


class RenderSettings(Settings):
    """Which physical effects the renderer includes (DESIGN.md §3 is fall-off only).

    `tilt_slices`: a tilted plane's depth bands, and the most tiles per axis a tilted sensor is
    cut into for point sources (sim.render).
    """

    falloff: Bool = True
    obliquity: Bool = False
    diffraction: Bool = False
    wavelength_mm: PositiveFloat = 550e-6
    diffraction_oversample: Annotated[Int, Field(ge=1, le=16)] = 4
    occlusion: Bool = False
    occlusion_tiles: Annotated[Int, Field(ge=1, le=16)] = 2
    plane_supersample: Annotated[Int, Field(ge=1, le=8)] = 1
    tilt_slices: Annotated[Int, Field(ge=1, le=256)] = 16

    @field_validator("wavelength_mm")
    @classmethod
    def _optical(cls, wavelength_mm: float) -> float:
        if not wavelength_mm < 0.1:
            raise ValueError(f"expected a wavelength below 0.1 mm, got {wavelength_mm}")
        return wavelength_mm


class NoiseSettings(Settings):
    """The sensor's photometry: electrons from irradiance, noise, conversion to ADU.

    electrons = irradiance · exposure_s · electrons_per_unit_s (capped at full well);
    ADU = dark_offset_adu + camera gain · adu_per_e · electrons (+ read noise), quantized to
    the sensor's bit depth. `adu_per_e = 0` means full well maps to full scale.
    """

    full_well_e: PositiveFloat = 20_000.0
    read_noise_e: NonNegativeFloat = 5.0
    dark_offset_adu: NonNegativeFloat = 64.0
    adu_per_e: NonNegativeFloat = 0.0
    electrons_per_unit_s: PositiveFloat = 1.0e8
    shot_noise: Bool = True
    read_noise: Bool = True

    @property
    def dynamic_range_db(self) -> float:
        """20·log10(full_well / read_noise), infinite without read noise."""
        if self.read_noise_e == 0:
            return math.inf
        return 20 * math.log10(self.full_well_e / self.read_noise_e)


class CameraFaults(Settings):
    """Faults of the virtual camera, by capture number (0-based count of `capture` calls)."""

    drop_captures: tuple[NonNegativeInt, ...] = ()
    stale_captures: tuple[NonNegativeInt, ...] = ()
    saturate_captures: tuple[NonNegativeInt, ...] = ()


class StageFaults(Settings):
    """Faults of the emulated stage controller (`[sim.stage_faults]`), by command number.

    Commands are counted from 1 as complete lines received by the emulator; each key is off by
    default and means what the same field of `zcam.sim.faults.Faults` means: `drop_reply_to`,
    `corrupt_reply_to` (the byte `corrupt_byte` of that reply altered), `reply_delay_s` (every
    reply late by that many wall-clock seconds), `stall_on_move` (the Nth motion command stalls
    after `stall_fraction` of its distance), `reset_at` (a power cycle on that command),
    `reset_before` (a power cycle just before it, which then runs) and `disconnect_after` (the
    cable pulled after that reply). `zcam sim serve --faults` takes the
    same keys as `KEY=VALUE,...`.
    """

    drop_reply_to: PositiveInt | None = None
    corrupt_reply_to: PositiveInt | None = None
    corrupt_byte: Int = 0
    reply_delay_s: Annotated[NonNegativeFloat, Field(le=60.0)] = 0.0
    stall_on_move: PositiveInt | None = None
    stall_fraction: Annotated[PositiveFloat, Field(lt=1.0)] = 0.5
    reset_at: PositiveInt | None = None
    reset_before: PositiveInt | None = None
    disconnect_after: PositiveInt | None = None

    @classmethod
    def from_spec(cls, spec: str) -> StageFaults:
        """Parse `KEY=VALUE,...` (values: integers, numbers or `none`), validated like a profile.

        Raises `InputError` naming the key for a malformed item, an unknown key or a bad value.
        """
        values: dict[str, object] = {}
        for item in filter(None, (part.strip() for part in spec.split(","))):
            key, sep, text = (part.strip() for part in item.partition("="))
            if not sep or not key or not text:
                raise InputError(f"--faults: expected KEY=VALUE, got {item!r}")
            if key in values:
                raise InputError(f"--faults: {key} given twice")
            values[key] = _spec_value(text)
        try:
            return cls.model_validate(values)
        except ValidationError as exc:
            raise InputError(
                f"--faults: {validation_lines(exc, cls)[0]} (keys: {', '.join(cls.model_fields)})"
            ) from None


def _spec_value(text: str) -> int | float | None:
    if text.lower() == "none":
        return None
    try:
        return int(text)
    except ValueError:
        pass
    try:
        return float(text)
    except ValueError:
        raise InputError(
            f"--faults: expected an integer, a number or 'none', got {text!r}"
        ) from None


class TruthSettings(Settings):
    """Magnitudes of the rig's imperfections; zero is an ideal rig.

    gap_error_mm: |D0_true − D0_nominal| (sign drawn from the seed); steps_error_rel: relative
    steps-per-mm error, true travel = commanded · (1 + steps_error_rel); backlash_mm: lost
    motion on reversal; drift_px: peak of the smooth polynomial drift (pixels) over the plan's
    gap range, of degree drift_order; leadscrew_px: amplitude of the periodic term, whose period
    lead_mm is in stage readings (the stage reading per screw turn, DESIGN.md §4; the carriage
    moves lead_mm·(1 + steps_error_rel) per period); tilt: peak sensor tilt (tangent) about
    each axis.
    """

    gap_error_mm: NonNegativeLength = 0.0
    steps_error_rel: Annotated[Finite, Field(gt=-0.5, lt=0.5)] = 0.0
    backlash_mm: NonNegativeLength = 0.0
    drift_px: NonNegativeFloat = 0.0
    drift_order: Annotated[Int, Field(ge=1, le=5)] = 2
    leadscrew_px: NonNegativeFloat = 0.0
    lead_mm: PositiveLength = 1.0
    tilt: Annotated[Finite, Field(ge=0.0, le=0.1)] = 0.0


class SimSettings(Settings):
    """The simulated rig."""

    seed: NonNegativeInt = 0
    time_scale: Annotated[PositiveFloat, Field(le=1000.0)] = 1.0
    scene: SceneSettings = SpheresScene()
    render: RenderSettings = RenderSettings()
    noise: NoiseSettings = NoiseSettings()
    truth: TruthSettings = TruthSettings()
    camera_faults: CameraFaults = CameraFaults()
    stage_faults: StageFaults = StageFaults()
