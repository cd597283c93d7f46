"""Scenes for the renderer: weighted points and textured planes, built from settings.

Conventions (DESIGN.md §2): x along sensor columns, y along rows, depth z > 0 in front of the
mask, all in mm. A `Scene` holds point sources (rows [x, y, z], weights in arbitrary radiance
units; spheres and point clouds become points) and textured planes. A plane's texture row a,
column b is the radiance of the texel centred at
(cx + (b − (cols−1)/2)·texel_w, cy + (a − (rows−1)/2)·texel_h), rows along +y like mask cells;
the plane's depth at (x, y) is depth + tilt_x·(x − cx) + tilt_y·(y − cy).
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pydantic

from zcam.config.errors import InputError
from zcam.config.messages import validation_lines
from zcam.config.sim import (
    CloudScene,
    FileScene,
    ObjectSettings,
    PlaneScene,
    PointsScene,
    SceneFile,
    SceneSettings,
    SpheresScene,
)


@dataclass(frozen=True, eq=False)
class TexturedPlane:
    """A rectangle of piecewise-constant radiance on a (possibly tilted) plane."""

    texture: np.ndarray
    size_mm: tuple[float, float]
    centre_mm: tuple[float, float]
    depth_mm: float
    tilt: tuple[float, float] = (0.0, 0.0)

    @property
    def texel_mm(self) -> tuple[float, float]:
        """Texel (width along x, height along y) in mm."""
        rows, cols = self.texture.shape
        return (self.size_mm[0] / cols, self.size_mm[1] / rows)

    @property
    def depth_range_mm(self) -> tuple[float, float]:
        """Nearest and farthest depth of the rectangle."""
        spread = abs(self.tilt[0]) * self.size_mm[0] / 2 + abs(self.tilt[1]) * self.size_mm[1] / 2
        return (self.depth_mm - spread, self.depth_mm + spread)

    def depth_at(self, x_mm: np.ndarray, y_mm: np.ndarray) -> np.ndarray:
        """Depth of the plane at lateral positions (mm)."""
        return (
            self.depth_mm
            + self.tilt[0] * (x_mm - self.centre_mm[0])
            + self.tilt[1] * (y_mm - self.centre_mm[1])
        )

    def covers(self, x_mm: np.ndarray | float, y_mm: np.ndarray | float) -> np.ndarray:
        """True where (x, y) lies inside the rectangle."""
        return (np.abs(x_mm - self.centre_mm[0]) <= self.size_mm[0] / 2) & (
            np.abs(y_mm - self.centre_mm[1]) <= self.size_mm[1] / 2
        )


@dataclass(frozen=True, eq=False)
class Scene:
    """Point sources (positions (N, 3) mm, weights (N,)) and textured planes."""

    positions_mm: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    weights: np.ndarray = field(default_factory=lambda: np.zeros(0))
    planes: tuple[TexturedPlane, ...] = ()

    def __post_init__(self) -> None:
        positions = np.asarray(self.positions_mm, dtype=np.float64).reshape(-1, 3)
        weights = np.asarray(self.weights, dtype=np.float64).reshape(-1)
        if positions.shape[0] != weights.shape[0]:
            raise InputError(
                f"scene: expected one weight per point ({positions.shape[0]}), got {weights.shape[0]}"
            )
        if positions.size and not (np.all(np.isfinite(positions)) and np.all(positions[:, 2] > 0)):
            raise InputError("scene positions_mm: expected finite points with depth z > 0")
        object.__setattr__(self, "positions_mm", positions)
        object.__setattr__(self, "weights", weights)

    def __add__(self, other: Scene) -> Scene:
        return Scene(
            np.concatenate([self.positions_mm, other.positions_mm]),
            np.concatenate([self.weights, other.weights]),
            self.planes + other.planes,
        )


def point_source(
    depth_mm: float, x_mm: float = 0.0, y_mm: float = 0.0, weight: float = 1.0
) -> Scene:
    """One point source; on the axis by default (the calibration source)."""
    return Scene(np.array([[x_mm, y_mm, depth_mm]]), np.array([weight]))


def ball_lattice(diameter_mm: float, lattice_mm: float) -> np.ndarray:
    """Offsets (K, 3) of the lattice points k·lattice_mm within a ball of `diameter_mm`."""
    radius = diameter_mm / 2
    n = math.floor(radius / lattice_mm + 1e-9)
    steps = np.arange(-n, n + 1) * lattice_mm
    offsets = np.stack(np.meshgrid(steps, steps, steps, indexing="ij"), axis=-1).reshape(-1, 3)
    keep = np.sum(offsets**2, axis=1) <= radius**2 * (1 + 1e-9)
    return offsets[keep]


def spheres(
    centres_mm: np.ndarray,
    diameter_mm: float,
    lattice_mm: float = 0.02,
    weights: np.ndarray | None = None,
) -> Scene:
    """Solid balls as lattices of points; each ball's point weights sum to its weight."""
    centres = np.asarray(centres_mm, dtype=np.float64).reshape(-1, 3)
    ball_weights = (
        np.ones(len(centres)) if weights is None or len(weights) == 0 else np.asarray(weights)
    )
    offsets = ball_lattice(diameter_mm, lattice_mm)
    positions = (centres[:, None, :] + offsets[None, :, :]).reshape(-1, 3)
    point_weights = np.repeat(ball_weights / len(offsets), len(offsets))
    return Scene(positions, point_weights)


def _texture(settings: PlaneScene, base_dir: Path | None) -> np.ndarray:
    rows, cols = settings.texels
    row, col = np.mgrid[0:rows, 0:cols]
    match settings.pattern:
        case "checker":
            texture = ((row + col) % 2 == 0).astype(np.float64)
        case "bars":
            texture = (col % 2 == 0).astype(np.float64) * np.ones((rows, 1))
        case "uniform":
            texture = np.ones((rows, cols))
        case _:
            texture = _read_texture(_resolve(settings.path, base_dir))
    return texture * settings.radiance


def _read_texture(path: Path) -> np.ndarray:
    if not path.is_file():
        raise InputError(f"{path}: texture file not found")
    if path.suffix.lower() == ".npy":
        image = np.load(path)
    else:
        from zcam.recon.masks import read_mask_image

        return read_mask_image(path)
    image = np.asarray(image, dtype=np.float64)
    if image.ndim != 2 or not np.all(np.isfinite(image)) or image.min() < 0 or not image.max() > 0:
        raise InputError(f"{path}: expected a 2D non-negative texture with some radiance")
    return image / image.max()


def _resolve(path: Path | None, base_dir: Path | None) -> Path:
    assert path is not None
    return path if path.is_absolute() or base_dir is None else base_dir / path


def _cloud(settings: CloudScene, base_dir: Path | None) -> Scene:
    if settings.path is None:
        rng = np.random.default_rng(settings.seed)
        low, high = np.array(settings.box_min_mm), np.array(settings.box_max_mm)
        positions = low + (high - low) * rng.random((settings.n_points, 3))
        return Scene(positions, np.full(settings.n_points, settings.weight))
    path = _resolve(settings.path, base_dir)
    if not path.is_file():
        raise InputError(f"{path}: point cloud file not found")
    rows = np.asarray(np.load(path), dtype=np.float64)
    if rows.ndim != 2 or rows.shape[1] not in (3, 4) or not np.all(np.isfinite(rows)):
        raise InputError(
            f"{path}: expected a finite (N, 3) or (N, 4) array, got shape {rows.shape}"
        )
    if np.any(rows[:, 2] <= 0):
        raise InputError(f"{path}: expected depth z > 0 (in front of the mask) for every point")
    weights = rows[:, 3] if rows.shape[1] == 4 else np.ones(len(rows))
    return Scene(rows[:, :3], weights * settings.weight)


def scene_from_object(settings: ObjectSettings, base_dir: Path | None = None) -> Scene:
    """The scene of one object block."""
    match settings:
        case PointsScene():
            weights = settings.weights or (1.0,) * len(settings.positions_mm)
            return Scene(np.array(settings.positions_mm), np.array(weights))
        case SpheresScene():
            return spheres(
                np.array(settings.centres_mm),
                settings.diameter_mm,
                settings.lattice_mm,
                np.array(settings.weights),
            )
        case PlaneScene():
            plane = TexturedPlane(
                _texture(settings, base_dir),
                settings.size_mm,
                settings.centre_mm,
                settings.depth_mm,
                settings.tilt,
            )
            return Scene(planes=(plane,))
        case CloudScene():
            return _cloud(settings, base_dir)
    raise InputError(f"sim.scene.kind: unknown scene {settings!r}")


def load_scene_file(path: Path) -> Scene:
    """Read a TOML scene file of `[[objects]]`; problems raise `InputError` naming the file."""
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        raise InputError(f"{path}: cannot read scene file ({exc})") from None
    try:
        content = SceneFile.model_validate(data)
    except pydantic.ValidationError as exc:
        raise InputError(
            "\n".join(f"{path}: {line}" for line in validation_lines(exc, SceneFile))
        ) from None
    scene = Scene()
    for item in content.objects:
        scene = scene + scene_from_object(item, path.parent)
    return scene


def scene_from_settings(settings: SceneSettings, base_dir: Path | None = None) -> Scene:
    """The scene a profile's `[sim.scene]` block describes."""
    if isinstance(settings, FileScene):
        return load_scene_file(_resolve(settings.path, base_dir))
    return scene_from_object(settings, base_dir)
