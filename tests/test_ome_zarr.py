"""Runs and volumes as OME-Zarr 0.5 images, checked with ome-zarr-models (PyPI), and runs of
the layout before it (run record schema 1, bare arrays) still read and resumed as they are."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import ome_zarr_models
import pytest
import zarr
from ome_zarr_models.v05.image import Image

from zcam.config.profile import validate_profile
from zcam.recon.grids import Axis, SceneGrid
from zcam.rig.plan import checked_plan
from zcam.rig.storage.runs import RunWriter, open_run
from zcam.rig.storage.volumes import Reconstruction, open_volume

SCHEMA_1_RUN = Path(__file__).parent / "data" / "run-schema1"
SHAPE = (6, 9)
PITCH_MM = 0.05


def _profile():
    return validate_profile(
        {
            "sensor": {"shape": list(SHAPE), "pixel_pitch_mm": PITCH_MM},
            "plan": {"gap_near_mm": 5.0, "gap_far_mm": 8.0, "n_positions": 3, "n_dark": 1},
            "stage": {"kind": "grbl", "soft_limits_mm": [4.0, 11.0]},
        }
    )


def _frame(seed):
    return np.random.default_rng(seed).integers(0, 4096, SHAPE, dtype=np.uint16)


def _info(event):
    return {
        "commanded_mm": event.target_mm,
        "readback_mm": event.target_mm,
        "exposure_s": event.exposure_s,
        "attempts": 1,
    }


@pytest.fixture
def run_dir(tmp_path):
    profile = _profile()
    plan = checked_plan(profile)
    writer = RunWriter.create(tmp_path / "run", profile, plan, SHAPE, np.uint16)
    for event in plan.events:
        writer.write_frame(event, _frame(event.sequence), _info(event))
    writer.end_session("completed")
    writer.close()
    return tmp_path / "run", plan


def _image(path):
    """The OME-Zarr image at `path` as ome-zarr-models validates it (it raises otherwise)."""
    group = zarr.open_group(str(path), mode="r")
    opened = ome_zarr_models.open_ome_zarr(group)
    assert isinstance(opened, Image), type(opened)
    return Image.from_zarr(group)


def _axes_and_transforms(image):
    (multiscale,) = image.ome_attributes.multiscales
    (dataset,) = multiscale.datasets
    scale, translation = dataset.coordinateTransformations
    return multiscale.axes, dataset.path, scale.scale, translation.translation


@pytest.mark.parametrize("name", ["frames.zarr", "darks.zarr"])
def test_a_runs_arrays_are_valid_ome_zarr_images(run_dir, name):
    path, plan = run_dir
    axes, dataset, scale, translation = _axes_and_transforms(_image(path / name))
    assert [(a.name, a.type, a.unit) for a in axes] == [
        ("frame", "frame", None),
        ("y", "space", "millimeter"),
        ("x", "space", "millimeter"),
    ]
    assert list(scale) == [1.0, PITCH_MM, PITCH_MM]
    # DESIGN.md §2: pixel (i, j) is centred at ((j − (W−1)/2)·Δp, (i − (H−1)/2)·Δp).
    rows, cols = SHAPE
    assert list(translation) == pytest.approx(
        [0.0, -(rows - 1) / 2 * PITCH_MM, -(cols - 1) / 2 * PITCH_MM]
    )
    array = zarr.open_array(str(path / name / dataset), mode="r")
    assert array.metadata.dimension_names == ("frame", "y", "x")
    kind = "frame" if name == "frames.zarr" else "dark"
    for event in (e for e in plan.events if e.kind == kind):
        np.testing.assert_array_equal(array[event.index], _frame(event.sequence))
    assert array.chunks == (1, *SHAPE)


def test_a_volume_folder_is_a_valid_ome_zarr_image(tmp_path):
    grid = SceneGrid(Axis(0.1, 0.01, 4), Axis(-0.05, 0.01, 11), Axis(-0.06, 0.01, 13))
    axes_mm = (np.linspace(5.0, 10.0, 4), np.linspace(-0.5, 0.5, 11), np.linspace(-0.6, 0.6, 13))
    volume = np.random.default_rng(0).random((4, 11, 13), dtype=np.float32)
    Reconstruction(volume, axes_mm, volume, grid, {"title": "t"}).write(tmp_path / "vol")
    axes, dataset, scale, translation = _axes_and_transforms(
        _image(tmp_path / "vol" / "volume.zarr")
    )
    assert [(a.name, a.type, a.unit) for a in axes] == [
        (name, "space", "millimeter") for name in ("z", "y", "x")
    ]
    assert list(scale) == pytest.approx([float(a[1] - a[0]) for a in axes_mm])
    assert list(translation) == pytest.approx([float(a[0]) for a in axes_mm])
    store = zarr.open_group(str(tmp_path / "vol" / "volume.zarr"), mode="r")
    assert store[dataset].metadata.dimension_names == ("z", "y", "x")
    assert store["model"].metadata.dimension_names == ("z_tilde", "y_tilde", "x_tilde")
    np.testing.assert_array_equal(open_volume(tmp_path / "vol").volume, volume)


@pytest.fixture
def schema_1_run(tmp_path):
    """A copy of a run written before issue 24 (tests/data/README.md)."""
    return Path(shutil.copytree(SCHEMA_1_RUN, tmp_path / "old-run"))


def test_a_schema_1_run_still_opens_and_verifies(schema_1_run):
    from zcam.rig.storage.inspect import inspect_run

    run = open_run(schema_1_run)
    assert run.record["schema_version"] == 1 and run.status == "completed"
    assert run.verify() == [] and inspect_run(schema_1_run)["problems"] == []
    # The frames are where that layout put them: a bare array at frames.zarr.
    bare = zarr.open_array(str(schema_1_run / "frames.zarr"), mode="r")
    np.testing.assert_array_equal(run.completed(), bare[...])
    np.testing.assert_array_equal(
        run.completed("dark"), zarr.open_array(str(schema_1_run / "darks.zarr"))[...]
    )


def test_a_schema_1_run_resumes_in_its_own_layout(schema_1_run):
    """A damaged frame of an old run is retaken into the old layout's chunk, and the run
    verifies again; nothing of the new layout appears in it."""
    chunk = schema_1_run / "frames.zarr" / "c" / "1" / "0" / "0"
    good = chunk.read_bytes()
    chunk.write_bytes(bytes(len(good)))
    run = open_run(schema_1_run)
    assert run.verify() == ["frame 1: checksum mismatch"]
    writer, retake = RunWriter.resume(schema_1_run, run.profile)
    assert retake == [("frame", 1)]
    event = next(e for e in checked_plan(run.profile).events if (e.kind, e.index) == ("frame", 1))
    frame = np.frombuffer(good, dtype=run.frames.dtype.newbyteorder("<")).reshape(
        run.frames.shape[1:]
    )
    writer.write_frame(event, frame, _info(event))
    writer.end_session("completed")
    writer.close()
    assert chunk.read_bytes() == good
    reopened = open_run(schema_1_run)
    assert reopened.verify() == [] and reopened.record["schema_version"] == 1
    assert not (schema_1_run / "frames.zarr" / "0").exists()
    attributes = json.loads((schema_1_run / "frames.zarr" / "zarr.json").read_text())["attributes"]
    assert attributes["readback_mm"][1] == pytest.approx(event.target_mm)
