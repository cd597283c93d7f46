"""`zcam export` writes OME-TIFF that Fiji reads with the right scale: a volume folder's
Cartesian volume with its voxel size in mm, a run's frames with the TIFF resolution tags, and a
warning for a file name Bio-Formats would not read as OME. Read back with tifffile."""

from __future__ import annotations

import xml.etree.ElementTree as ET

import numpy as np
import pytest
import tifffile

from zcam.recon.grids import Axis, SceneGrid
from zcam.rig.cli import main
from zcam.rig.storage.volumes import write_volume_folder

PITCH_MM = 0.05
DZ_MM, DY_MM, DX_MM = 0.5, 0.02, 0.025


def _ome_pixels(tif: tifffile.TiffFile) -> tuple[ET.Element, dict[str, str]]:
    root = ET.fromstring(tif.ome_metadata)
    ns = {"ome": root.tag.split("}")[0].strip("{")}
    return root.find(".//ome:Pixels", ns), ns


def _resolution_mm(tif: tifffile.TiffFile) -> tuple[float, float]:
    """Pixel size (mm) per the TIFF tags of the first page: (y, x)."""
    tags = tif.pages[0].tags
    assert tags["ResolutionUnit"].value == tifffile.RESUNIT.CENTIMETER
    x_num, x_den = tags["XResolution"].value
    y_num, y_den = tags["YResolution"].value
    return 10.0 * y_den / y_num, 10.0 * x_den / x_num


@pytest.fixture(scope="module")
def volume_dir(tmp_path_factory):
    root = tmp_path_factory.mktemp("vol")
    cartesian = np.random.default_rng(1).random((3, 5, 7), dtype=np.float32)
    axes_mm = (
        20.0 + DZ_MM * np.arange(3),
        -0.04 + DY_MM * np.arange(5),
        -0.075 + DX_MM * np.arange(7),
    )
    grid = SceneGrid(Axis(0.04, 0.001, 3), Axis(-0.01, 0.002, 5), Axis(-0.01, 0.002, 7))
    write_volume_folder(
        root / "vol",
        model_volume=np.zeros((3, 5, 7), np.float32),
        grid=grid,
        cartesian=cartesian,
        axes_mm=axes_mm,
        summary={"title": "test volume"},
    )
    return root / "vol", cartesian, axes_mm


def test_volume_exports_with_voxel_size_in_mm_and_depths(volume_dir, tmp_path, capsys):
    folder, cartesian, axes_mm = volume_dir
    out = tmp_path / "vol.ome.tif"
    assert main(["export", str(folder), "--ome-tiff", str(out)]) == 0
    assert "warning" not in capsys.readouterr().err
    with tifffile.TiffFile(out) as tif:
        np.testing.assert_array_equal(tif.asarray(), cartesian)
        pixels, ns = _ome_pixels(tif)
        assert _resolution_mm(tif) == pytest.approx((DY_MM, DX_MM))
    sizes = {a: float(pixels.get(f"PhysicalSize{a}")) for a in "XYZ"}
    assert sizes == pytest.approx({"X": DX_MM, "Y": DY_MM, "Z": DZ_MM})
    assert {pixels.get(f"PhysicalSize{a}Unit") for a in "XYZ"} == {"mm"}
    assert (pixels.get("SizeZ"), pixels.get("SizeY"), pixels.get("SizeX")) == ("3", "5", "7")
    depths = [float(p.get("PositionZ")) for p in pixels.findall("ome:Plane", ns)]
    np.testing.assert_allclose(depths, axes_mm[0])


def test_volume_export_refuses_allow_damaged(volume_dir, tmp_path, capsys):
    folder, _, _ = volume_dir
    argv = ["export", str(folder), "--ome-tiff", str(tmp_path / "v.ome.tif"), "--allow-damaged"]
    assert main(argv) == 2
    assert "--allow-damaged" in capsys.readouterr().err
    assert not (tmp_path / "v.ome.tif").exists()


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    root = tmp_path_factory.mktemp("run")
    frames = np.random.default_rng(0).integers(0, 4096, (3, 6, 8)).astype(np.uint16)
    gaps = np.asarray([5.0, 6.0, 8.0])
    np.savez(root / "stack.npz", frames=frames, gaps_mm=gaps, pixel_pitch_mm=PITCH_MM)
    assert (
        main(["import", str(root / "stack.npz"), "--out", str(root / "run"), "--mask", "mseq-2-6"])
        == 0
    )
    return root / "run", frames


def test_raw_export_sets_the_tiff_resolution_tags(run_dir, tmp_path):
    folder, frames = run_dir
    out = tmp_path / "raw.ome.tiff"
    assert main(["export", str(folder), "--ome-tiff", str(out)]) == 0
    with tifffile.TiffFile(out) as tif:
        np.testing.assert_array_equal(tif.asarray(), frames)
        assert _resolution_mm(tif) == pytest.approx((PITCH_MM, PITCH_MM))
        pixels, _ = _ome_pixels(tif)
    assert float(pixels.get("PhysicalSizeX")) == pytest.approx(PITCH_MM)


@pytest.mark.parametrize("name", ["raw.tif", "raw.tiff", "raw.ome"])
def test_a_name_without_ome_tif_warns_and_still_writes(run_dir, volume_dir, tmp_path, name, capsys):
    for source in (run_dir[0], volume_dir[0]):
        out = tmp_path / f"{source.name}-{name}"
        assert main(["export", str(source), "--ome-tiff", str(out)]) == 0
        err = capsys.readouterr().err
        assert "warning:" in err and ".ome.tif" in err and str(out) in err
        with tifffile.TiffFile(out) as tif:
            assert tif.is_ome


def test_import_refuses_a_volume_export_as_a_stack(volume_dir, tmp_path, capsys):
    folder, _, _ = volume_dir
    exported = tmp_path / "vol.ome.tif"
    assert main(["export", str(folder), "--ome-tiff", str(exported)]) == 0
    capsys.readouterr()
    argv = ["import", str(exported), "--out", str(tmp_path / "run"), "--mask", "mseq-2-5"]
    assert main([*argv, "--pixel-pitch-mm", "0.01"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [
        f"zcam: {exported}: a volume reconstructed by zcam (exported from a volume folder), not "
        "a z-stack of frames; import the frames it came from (zcam export RUN writes them)"
    ]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["vol.ome.tif"]
