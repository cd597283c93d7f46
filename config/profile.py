"""Profiles: one TOML file holding every settings block of a rig.

A profile is named (a bundled file `config/profiles/NAME.toml`) or given by path. Loading
validates it completely; unknown keys are errors. Every problem becomes one line,

    rig.toml: stage.soft_limits_mm: expected [min, max] with min < max, got [5.0, 2.0]

naming the file, the dotted field, what was expected and what was given. `ProfileError`
carries those lines; the command line prints them and exits 2. A file that holds no keys at
all (empty, or only comments) is refused: it would silently mean "every default". A profile
file is at most `MAX_PROFILE_BYTES`.

Relative paths in a profile (a mask image, a scene file, a texture) resolve against the folder
of the profile file, whatever the current directory: `load_profile` makes them absolute, so the
validated profile (and the run record that keeps it) names the same files from anywhere.
"""

from __future__ import annotations

import contextlib
import tomllib
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any

import pydantic
from pydantic import model_validator

from zcam.config.arguments import as_path
from zcam.config.base import Settings, Text
from zcam.config.camera import CAMERA_BACKENDS, CameraBlock, SimCamera
from zcam.config.errors import InputError
from zcam.config.messages import validation_lines
from zcam.config.optics import GeometrySettings, MaskSettings, MSequenceMask, SensorSettings
from zcam.config.plan import PlanSettings
from zcam.config.recon import ReconSettings
from zcam.config.sim import SimSettings
from zcam.config.stage import (
    STAGE_BACKENDS,
    GrblStage,
    StageBlock,
    check_homing_geometry,
    default_sim_home_direction,
)

if TYPE_CHECKING:
    CameraSettings = CameraBlock
    StageSettings = StageBlock
else:
    CameraSettings = CAMERA_BACKENDS.block()
    StageSettings = STAGE_BACKENDS.block()

PROFILE_DIR = Path(__file__).parent / "profiles"
MAX_PROFILE_BYTES = 8 * 1024 * 1024
"""Profiles are hand-written text; a bigger file is not one (a run's frames, a log)."""


class ProfileError(InputError):
    """A profile that cannot be read or validated; `lines` holds one message per problem."""

    def __init__(self, lines: list[str]) -> None:
        super().__init__("\n".join(lines))
        self.lines = lines


class Profile(Settings):
    """Every settings block of one rig, validated: a frozen pydantic model.

    Get one with `zcam.load_profile(name_or_path)` (a bundled profile such as ``"sim"``, or a
    TOML file; every problem is one line of a `ProfileError`), or from a run: `Run.profile`
    is the profile it was acquired with. `zcam config show NAME` prints one with its defaults.

    Blocks: `mask` (pattern, cell pitch), `sensor` (pixel pitch, shape, bit depth), `geometry`
    (the nominal gap at stage zero and gap per stage mm), `plan` (gap range, positions, spacing,
    darks), `stage` (controller kind, port, soft limits, homing), `camera`, `sim` (the
    simulated rig's scene, noise and imperfections; None on a bench) and `recon` (defaults of
    `zcam.reconstruct`: depth range, solver, λ, iterations, binning, scene field).
    `[stage]` and `[camera]` are validated by the model their `kind` names in the stage and
    camera registries (config.registry). `model_dump(mode="json")` is the form a run record
    keeps; `model_copy(update=...)` changes a block (validated again by `validate_profile`).
    """

    description: Text = ""
    mask: MaskSettings = MSequenceMask()
    sensor: SensorSettings = SensorSettings()
    geometry: GeometrySettings = GeometrySettings()
    plan: PlanSettings = PlanSettings()
    stage: StageSettings = GrblStage()
    camera: CameraSettings = SimCamera()
    sim: SimSettings | None = None
    recon: ReconSettings = ReconSettings()

    @model_validator(mode="before")
    @classmethod
    def _sim_homes_away_from_the_mask(cls, data: Any) -> Any:
        return default_sim_home_direction(data)

    @model_validator(mode="after")
    def _sensor_stays_behind_the_mask(self) -> Profile:
        check_homing_geometry(self.stage, self.geometry, self.plan)
        if self.sim is not None:
            error_mm, safe_mm = self.sim.truth.gap_error_mm, self.geometry.min_safe_gap_mm
            if not error_mm < safe_mm:
                raise ValueError(
                    f"sim.truth.gap_error_mm: expected less than geometry.min_safe_gap_mm "
                    f"({safe_mm} mm), the margin the soft limits keep from the mask, got "
                    f"{error_mm} mm: the simulated sensor could reach the mask"
                )
        return self

    @model_validator(mode="after")
    def _camera_fits_the_sensor(self) -> Profile:
        self.camera.check_sensor(self.sensor)
        return self

    @property
    def frame_pixel_pitch_mm(self) -> float:
        """The pitch (mm) of the pixels the camera delivers: the sensor's, times its binning."""
        return self.sensor.pixel_pitch_mm * self.camera.frame_binning()


def bundled_profiles() -> list[str]:
    """Names of the profiles shipped with zcam."""
    return sorted(p.stem for p in PROFILE_DIR.glob("*.toml"))


def resolve_profile_path(name_or_path: str | Path) -> Path:
    """Map a bundled name or a path to the file it denotes."""
    path = Path(name_or_path)
    bundled = PROFILE_DIR / f"{name_or_path}.toml"
    if path.is_file() or path.suffix == ".toml" or len(path.parts) > 1:
        return path
    if bundled.is_file():
        return bundled
    raise ProfileError(
        [
            f"{name_or_path}: no such profile file or bundled profile "
            f"(bundled: {', '.join(bundled_profiles())})"
        ]
    )


def profile_source(name_or_path: str | Path) -> str:
    """How messages name a profile: its file name (`rig.toml`, `sim.toml`)."""
    return resolve_profile_path(name_or_path).name


def read_profile_text(path: Path) -> str:
    """The text of a profile file: a regular UTF-8 file of at most `MAX_PROFILE_BYTES`."""
    try:
        if path.is_dir():
            raise ProfileError([f"{path}: is a folder; expected a profile file (.toml)"])
        if not path.exists():
            raise ProfileError([f"{path}: no such profile file"])
        if not path.is_file():
            raise ProfileError([f"{path}: not a regular file; expected a profile file (.toml)"])
        with open(path, "rb") as handle:
            raw = handle.read(MAX_PROFILE_BYTES + 1)
    except OSError as exc:
        raise ProfileError(
            [f"{path}: cannot read profile ({exc.__class__.__name__}: {exc.strerror or exc})"]
        ) from None
    if len(raw) > MAX_PROFILE_BYTES:
        raise ProfileError(
            [f"{path}: expected a profile of at most {MAX_PROFILE_BYTES // 2**20} MiB of text"]
        )
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ProfileError(
            [f"{path}: expected UTF-8 text, got byte 0x{raw[exc.start]:02x} at offset {exc.start}"]
        ) from None


def load_profile(name_or_path: str | Path) -> Profile:
    """Read and validate a profile; raise `ProfileError` with one line per problem.

    Relative paths in it resolve against the profile file's folder.
    """
    path = resolve_profile_path(
        as_path("name_or_path", name_or_path, "a bundled profile's name or a profile file")
    )
    text = read_profile_text(path)
    return parse_profile(text, source=path.name, base_dir=path.parent)


def parse_profile(text: str, source: str = "<profile>", base_dir: Path | None = None) -> Profile:
    """Validate a profile's TOML text. Relative file paths in it resolve against `base_dir`.

    A text without a single key (empty, or only comments) is refused.
    """
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ProfileError([f"{source}: not valid TOML: {exc}"]) from None
    except RecursionError:
        raise ProfileError([f"{source}: not valid TOML: nested too deeply"]) from None
    if not data:
        raise ProfileError(
            [
                f"{source}: empty profile; start from `zcam config copy` "
                f"(zcam config copy NAME FILE; bundled: {', '.join(bundled_profiles())})"
            ]
        )
    return validate_profile(data, source=source, base_dir=base_dir)


def validate_profile(
    data: dict[str, Any], source: str = "<profile>", base_dir: Path | None = None
) -> Profile:
    """Validate a profile given as a dict; relative file paths resolve against `base_dir`."""
    try:
        return Profile.model_validate(data, context={"base_dir": base_dir})
    except pydantic.ValidationError as exc:
        raise ProfileError(
            [f"{source}: {line}" for line in validation_lines(exc, Profile)]
        ) from None
    except RecursionError:
        raise ProfileError([f"{source}: nested too deeply to be a profile"]) from None


@contextlib.contextmanager
def problems_of(source: str) -> Iterator[None]:
    """Name the profile file in every line of an `InputError` raised inside (`source: line`)."""
    try:
        yield
    except ProfileError:
        raise
    except InputError as exc:
        raise ProfileError([f"{source}: {line}" for line in str(exc).splitlines()]) from None


def missing_files(profile: pydantic.BaseModel, prefix: str = "") -> list[str]:
    """One `dotted.key: PATH: no such file` line per file the profile names that is not there."""
    lines = []
    for name in type(profile).model_fields:
        value = getattr(profile, name)
        if isinstance(value, Path) and not value.is_file():
            what = "is a folder, not a file" if value.is_dir() else "no such file"
            lines.append(f"{prefix}{name}: {value}: {what}")
        elif isinstance(value, pydantic.BaseModel):
            lines.extend(missing_files(value, f"{prefix}{name}."))
    return lines
