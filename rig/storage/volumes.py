"""Reconstruction outputs on disk: a Zarr volume store, projection images and a summary.

    OUT/
      volume.zarr/          an OME-Zarr 0.5 image (a Zarr v3 group): napari and dask open it
        model               (z̃, ỹ, x̃) float32: mass of t″ per voxel of the scene grid
        cartesian           (z, y, x) float32: density t on a Cartesian grid in mm
      projections.png       maximum-intensity projections (xy, xz, yz) of `cartesian`, mm axes
      slices.png            orthogonal slices through the brightest voxel and a depth gallery
      lambda.png            the λ rule's curve, when λ was chosen from the data (auto)
      summary.json          solver, iterations, objective history, timings, grids

Each array's attributes give its axes with names, units, offsets and pitches (`axes`), and its
dimension names are those axes' names; the group is an OME-Zarr 0.5 image whose one dataset is
`cartesian` (axes z, y, x of type space in millimetres, scale and translation per axis), so NGFF
readers (napari-ome-zarr; ome-zarr-models validates it) place the volume in millimetres. The
folder is written under a temporary name and renamed when complete, so a failure never leaves a
half-written OUT; an existing OUT is refused, or with `overwrite` replaced only once the new one
is complete (`rig.storage.output_folders`), so a failure or an interrupt mid-way leaves the old volume
as it was.

summary.json names the run and the calibration it came from (`run`, `calibration`) relative to
the volume folder itself (schema version 2), so the folder and its inputs can move together and
be read from any working folder; `open_volume` makes them absolute again against the folder. An
absolute path is kept; a relative one not found beside the folder (a version 1 file, written
relative to the working folder of the time) is kept as written. In memory (`summary`) they are
absolute.

`Reconstruction` is what such a folder holds, in memory: `Reconstruction.write(OUT)` writes one
and `open_volume(OUT)` reads one back.
"""

from __future__ import annotations

import json
import os
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, cast

import numpy as np
import zarr

from zcam.config.arguments import as_path
from zcam.config.errors import InputError
from zcam.recon.grids import Axis, SceneGrid
from zcam.rig.storage.output_folders import check_output_folder, move_into_place, staging_folder
from zcam.rig.storage.volume_figures import (
    AxesMm,
    write_lambda_choice,
    write_projections,
    write_slices,
)

SUMMARY_SCHEMA_VERSION = 2
"""2: `run` and `calibration` relative to the volume folder; 1: relative to the working folder."""
SUMMARY_PATH_KEYS = ("run", "calibration")


def _relative_paths(summary: dict[str, Any], folder: Path) -> dict[str, Any]:
    """`summary` with its input paths relative to `folder` (see the module docstring)."""
    return {
        key: os.path.relpath(os.path.abspath(value), os.path.abspath(folder))
        if key in SUMMARY_PATH_KEYS and isinstance(value, str)
        else value
        for key, value in summary.items()
    }


def _absolute_paths(summary: dict[str, Any], folder: Path) -> dict[str, Any]:
    """`summary` with its input paths absolute again (see the module docstring)."""
    out = dict(summary)
    for key in SUMMARY_PATH_KEYS:
        value = out.get(key)
        if not isinstance(value, str) or not value or Path(value).is_absolute():
            continue
        beside = folder / value
        if beside.exists() or not Path(value).exists():
            out[key] = os.path.abspath(beside)
    return out


def _axis_entry(name: str, unit: str, values: np.ndarray) -> dict[str, Any]:
    pitch = float(values[1] - values[0]) if values.size > 1 else 0.0
    return {
        "name": name,
        "unit": unit,
        "offset": float(values[0]),
        "pitch": pitch,
        "count": int(values.size),
    }


def model_axes(grid: SceneGrid) -> list[dict[str, Any]]:
    """Axis records of a model volume: z̃ = 1/z in 1/mm, x̃ = x/z and ỹ = y/z as tangents."""
    named = (
        ("z_tilde", "1/millimeter", grid.z_tilde),
        ("y_tilde", "tangent", grid.x_tilde_y),
        ("x_tilde", "tangent", grid.x_tilde_x),
    )
    return [
        {"name": name, "unit": unit, "offset": axis.start, "pitch": axis.step, "count": axis.count}
        for name, unit, axis in named
    ]


def cartesian_axes_records(
    axes_mm: tuple[np.ndarray, np.ndarray, np.ndarray],
) -> list[dict[str, Any]]:
    """Axis records of a Cartesian volume, in mm."""
    return [_axis_entry(n, "millimeter", a) for n, a in zip(("z", "y", "x"), axes_mm, strict=True)]


def _ngff(axes: list[dict[str, Any]]) -> dict[str, Any]:
    return {
        "version": "0.5",
        "multiscales": [
            {
                "name": "cartesian",
                "axes": [{"name": a["name"], "type": "space", "unit": "millimeter"} for a in axes],
                "datasets": [
                    {
                        "path": "cartesian",
                        "coordinateTransformations": [
                            {"type": "scale", "scale": [a["pitch"] for a in axes]},
                            {"type": "translation", "translation": [a["offset"] for a in axes]},
                        ],
                    }
                ],
            }
        ],
    }


@dataclass
class Reconstruction:
    """A reconstructed volume, on the model's scene grid and in Cartesian millimetres.

    `volume` is the density t on (z, y, x) axes `axes_mm` (mm; zero outside the frustum the
    stack sees); `model_volume` is the mass of t″ per voxel of `scene_grid` (z̃, ỹ, x̃), what
    the solver returns; `summary` holds the solver, λ, iterations, objective history, timings.
    `truth_mm` (K, 3) as (x, y, z) in mm: the scene's true points where they are known (a
    simulated run), marked in the figures and kept in summary.json's `truth_mm`.
    """

    volume: np.ndarray
    axes_mm: AxesMm
    model_volume: np.ndarray
    scene_grid: SceneGrid
    summary: dict[str, Any] = field(default_factory=dict)
    truth_mm: np.ndarray | None = None

    def write(
        self,
        folder: str | Path,
        *,
        truth_mm: np.ndarray | None = None,
        vmax: float | None = None,
        overwrite: bool = False,
    ) -> Path:
        """Write the volume folder (see the module docstring); refuse an existing one unless
        `overwrite`, which replaces it once the new one is complete.

        `truth_mm` (K, 3) as (x, y, z) in mm marks known points in the figures (default: the
        reconstruction's own `truth_mm`); `vmax` puts several volumes' figures on one intensity
        scale.
        """
        truth = self.truth_mm if truth_mm is None else truth_mm
        write_volume_folder(
            Path(folder),
            model_volume=self.model_volume,
            grid=self.scene_grid,
            cartesian=self.volume,
            axes_mm=self.axes_mm,
            summary={**self.summary, "out": str(folder)},
            truth_mm=None if truth is None else np.asarray(truth, dtype=np.float64),
            vmax=vmax,
            overwrite=overwrite,
        )
        return Path(folder)


def _axis_values(record: dict[str, Any]) -> np.ndarray:
    return record["offset"] + record["pitch"] * np.arange(record["count"])


def _axis_records(array: zarr.Array) -> list[dict[str, Any]]:
    """The `axes` attribute of an array written by `write_volume_folder`."""
    # zarr types attributes as any JSON; these are the records of `model_axes` and
    # `cartesian_axes_records`.
    return cast("list[dict[str, Any]]", array.attrs["axes"])


def open_volume(folder: str | Path) -> Reconstruction:
    """The reconstruction in a volume folder written by `zcam reconstruct` or `.write`.

    Parameters
    ----------
    folder
        The volume folder: volume.zarr, projections.png, slices.png and summary.json.

    Returns
    -------
    Reconstruction
        The Cartesian `.volume` on `.axes_mm`, the model volume on its scene grid, and the
        `.summary` (solver, λ, iterations, objective history, timings).

    Raises
    ------
    InputError
        `folder` is not a readable volume folder.
    """
    folder = as_path("folder", folder, "a volume folder")
    store = folder / "volume.zarr"
    if not store.is_dir():
        raise InputError(f"{folder}: expected a volume folder holding volume.zarr")
    try:
        group = zarr.open_group(str(store), mode="r")
        model, cartesian = group["model"], group["cartesian"]
        summary = json.loads((folder / "summary.json").read_text(encoding="utf-8"))
    except (KeyError, OSError, ValueError) as error:
        raise InputError(f"{folder}: not a readable volume folder ({error})") from None
    if not (isinstance(model, zarr.Array) and isinstance(cartesian, zarr.Array)):
        raise InputError(f"{folder}: not a readable volume folder (model, cartesian: not arrays)")
    grid = SceneGrid(*(Axis(a["offset"], a["pitch"], a["count"]) for a in _axis_records(model)))
    axes = _axis_records(cartesian)
    truth = summary.get("truth_mm")
    return Reconstruction(
        volume=np.asarray(cartesian[...]),
        axes_mm=(_axis_values(axes[0]), _axis_values(axes[1]), _axis_values(axes[2])),
        model_volume=np.asarray(model[...]),
        scene_grid=grid,
        summary=_absolute_paths(summary, folder),
        truth_mm=None if truth is None else np.asarray(truth, dtype=np.float64).reshape(-1, 3),
    )


def write_volume_folder(
    out: Path,
    *,
    model_volume: np.ndarray,
    grid: SceneGrid,
    cartesian: np.ndarray,
    axes_mm: AxesMm,
    summary: dict[str, Any],
    truth_mm: np.ndarray | None = None,
    vmax: float | None = None,
    overwrite: bool = False,
) -> None:
    """Write OUT atomically (temporary sibling folder, then rename); refuse an existing OUT
    unless `overwrite`, which swaps the new folder in once it is complete.

    `truth_mm` (K, 3) as (x, y, z) marks known points in the figures; `vmax` fixes their
    intensity scale (see `volume_figures`).
    """
    out = check_output_folder(out, option="out", overwrite=overwrite)
    staging = staging_folder(out)
    try:
        group = zarr.open_group(str(staging / "volume.zarr"), mode="w")
        cartesian_records = cartesian_axes_records(axes_mm)
        group.attrs["ome"] = _ngff(cartesian_records)
        for name, data, records in (
            ("model", model_volume, model_axes(grid)),
            ("cartesian", cartesian, cartesian_records),
        ):
            array = group.create_array(
                name,
                shape=data.shape,
                dtype=np.float32,
                chunks=(1, *data.shape[1:]),
                dimension_names=[record["name"] for record in records],
            )
            array[...] = data.astype(np.float32, copy=False)
            array.attrs["axes"] = records
        title = summary.get("title", "reconstruction")
        for path, write in (("projections.png", write_projections), ("slices.png", write_slices)):
            write(staging / path, cartesian, axes_mm, title, truth_mm=truth_mm, vmax=vmax)
        if "lambda_choice" in summary:
            write_lambda_choice(staging / "lambda.png", summary["lambda_choice"], title)
        payload = {
            "schema": "zcam.reconstruction",
            "schema_version": SUMMARY_SCHEMA_VERSION,
            **_relative_paths(summary, out),
            **({} if truth_mm is None else {"truth_mm": truth_mm.tolist()}),
        }
        (staging / "summary.json").write_text(
            json.dumps(payload, indent=2, default=_jsonable) + "\n"
        )
        move_into_place(staging, out, overwrite=overwrite)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise


def _jsonable(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    raise TypeError(f"cannot write {type(value).__name__} to JSON")
