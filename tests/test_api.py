"""The Python API as a researcher uses it in a notebook: `import zcam`, then the pipeline.

- The README's "From Python" example runs as written (in a fresh folder, on the simulated rig),
  and the volume it writes finds the paper's five balls near the simulator's truth.
- A wheel of zcam installed next to PyPI's `config` and `rig` packages: both sides import, and
  `zcam demo --quick` runs from that install.
- Volumes round-trip exactly through `Reconstruction.write` and `open_volume`; the API's
  keyword arguments are checked before any work, naming the argument.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import zcam
from zcam.recon.evaluate import locate_points
from zcam.recon.grids import Axis, SceneGrid
from zcam.rig.storage.volumes import Reconstruction

REPO = Path(__file__).resolve().parents[1]


def readme_example() -> str:
    text = (REPO / "README.md").read_text(encoding="utf-8")
    section = text.split("## From Python", 1)[1]
    return re.search(r"```python\n(.*?)```", section, re.S).group(1)


@pytest.fixture(scope="module")
def readme_run(tmp_path_factory) -> tuple[Path, subprocess.CompletedProcess[str]]:
    folder = tmp_path_factory.mktemp("notebook")
    result = subprocess.run(
        [sys.executable, "-c", readme_example()],
        capture_output=True,
        text=True,
        timeout=900,
        cwd=folder,
    )
    return folder, result


@pytest.mark.e2e
@pytest.mark.slow
def test_the_readme_example_runs_and_finds_every_ball(readme_run):
    folder, result = readme_run
    assert result.returncode == 0, result.stderr
    assert len(readme_example().strip().splitlines()) <= 12
    shape_line, solver_line = result.stdout.strip().splitlines()
    volume = zcam.open_volume(folder / "volume")
    assert shape_line.startswith(str(volume.volume.shape))
    assert solver_line == "fista" == volume.summary["solver"]
    centres = zcam.load_profile("sim").sim.scene.centres_mm
    reports = locate_points(volume.model_volume, volume.scene_grid, np.asarray(centres))
    assert all(report.within(1.5, 2) for report in reports), reports
    calibration = zcam.Calibration.read(folder / "calibration.json")
    assert calibration.kind == "measured" and calibration.usable.all()
    # Issue 24: the default scene is the well-constrained field, not the full one, and the
    # figures know the simulated balls.
    from zcam.rig.workflows.reconstruct import prepare

    inputs = (folder / "scene-run", folder / "calibration.json")
    assert list(volume.model_volume.shape) == list(prepare(*inputs).plan.scene.shape)
    full = prepare(*inputs, scene_margin="full").plan.scene.shape
    assert np.prod(volume.model_volume.shape) * 4 < np.prod(full)
    np.testing.assert_array_equal(volume.truth_mm, np.asarray(centres))


def _site_with_pypi_namesakes(site: Path) -> str:
    """Install PyPI's `config` and `rig` into `site`; stand-ins of the same names if offline."""
    pip = [sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--target", str(site)]
    download = subprocess.run(
        [*pip, "config==0.5.1", "rig==2.4.1"],
        capture_output=True,
        text=True,
        timeout=300,
    )
    if download.returncode == 0:
        return "PyPI"
    for name in ("config", "rig"):
        (site / name).mkdir(exist_ok=True)
        (site / name / "__init__.py").write_text(f'"""A stand-in for PyPI\'s {name}."""\n')
    return "stand-ins (PyPI unreachable)"


@pytest.mark.e2e
@pytest.mark.slow
def test_a_wheel_install_lives_beside_pypi_config_and_rig(tmp_path):
    wheels, site, source = tmp_path / "wheels", tmp_path / "site", tmp_path / "source"
    # Built from a copy, so that the build leaves nothing in the checkout.
    shutil.copytree(REPO, source, ignore=shutil.ignore_patterns(".*", "build", "*.egg-info"))
    build = subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "-w", str(wheels), str(source)],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert build.returncode == 0, build.stderr
    (wheel,) = wheels.glob("zcam-*.whl")
    install = subprocess.run(
        [sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--target", str(site), wheel],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert install.returncode == 0, install.stderr
    top_level = sorted(p.name for p in site.iterdir() if p.name not in ("bin",))
    assert [name for name in top_level if not name.endswith(".dist-info")] == ["zcam"], top_level
    origin = _site_with_pypi_namesakes(site)
    check = (
        "import config, rig, zcam, zcam.config, zcam.rig.cli\n"
        f"site = {str(site)!r}\n"
        "assert config.__file__.startswith(site + '/config/'), config.__file__\n"
        "assert rig.__file__.startswith(site + '/rig/'), rig.__file__\n"
        "assert zcam.config.__file__.startswith(site + '/zcam/config/'), zcam.config.__file__\n"
        "assert zcam.config.load_profile('sim').plan.n_positions == 64\n"
    )
    env = {**os.environ, "PYTHONPATH": str(site)}
    both = subprocess.run(
        [sys.executable, "-c", check], capture_output=True, text=True, env=env, cwd=tmp_path
    )
    assert both.returncode == 0, f"{origin}: {both.stderr}"
    demo = subprocess.run(
        [sys.executable, "-m", "zcam", "-q", "demo", "--quick", "--out", str(tmp_path / "demo")],
        capture_output=True,
        text=True,
        env=env,
        cwd=tmp_path,
        timeout=600,
    )
    assert demo.returncode == 0, demo.stderr
    assert (tmp_path / "demo" / "volume" / "volume.zarr").is_dir()


def test_a_reconstruction_round_trips_through_its_folder(tmp_path):
    rng = np.random.default_rng(3)
    grid = SceneGrid(Axis(0.1, 0.01, 4), Axis(-0.2, 0.005, 5), Axis(-0.3, 0.005, 6))
    axes_mm = (np.linspace(5, 10, 3), np.linspace(-1, 1, 4), np.linspace(-2, 2, 5))
    original = Reconstruction(
        volume=rng.random((3, 4, 5), dtype=np.float32),
        axes_mm=axes_mm,
        model_volume=rng.random(grid.shape, dtype=np.float32),
        scene_grid=grid,
        summary={"title": "synthetic", "solver": "fista", "iterations": 3},
    )
    original.write(tmp_path / "volume", truth_mm=[[0.0, 0.0, 7.5]])
    assert {p.name for p in (tmp_path / "volume").iterdir()} == {
        "volume.zarr",
        "projections.png",
        "slices.png",
        "summary.json",
    }
    again = zcam.open_volume(tmp_path / "volume")
    np.testing.assert_array_equal(again.volume, original.volume)
    np.testing.assert_array_equal(again.model_volume, original.model_volume)
    for read, written in zip(again.axes_mm, axes_mm, strict=True):
        np.testing.assert_allclose(read, written, rtol=1e-12)
    assert again.scene_grid == grid
    assert again.summary["solver"] == "fista" and again.summary["out"] == str(tmp_path / "volume")
    with pytest.raises(zcam.InputError, match="already exists"):
        original.write(tmp_path / "volume")


def test_open_volume_names_a_folder_that_is_not_one(tmp_path):
    with pytest.raises(zcam.InputError, match=f"{tmp_path}: expected a volume folder"):
        zcam.open_volume(tmp_path)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"solver": "admm"}, "solver: expected one of tikhonov, fista, tv"),
        ({"iterations": 0}, "iterations: expected ≥ 1"),
        ({"lambda_rel": float("nan")}, "lambda_rel: expected a finite value > 0"),
        ({"model": "exact"}, "model: expected one of"),
        ({"kernel": "measured"}, "kernel: expected one of mask, psf"),
        ({"depth_range_mm": (10.0, 5.0)}, "depth_range_mm: expected 0 < near < far"),
    ],
)
def test_reconstruct_names_a_bad_keyword_before_reading_anything(tmp_path, kwargs, message):
    with pytest.raises(zcam.InputError, match=re.escape(message)):
        zcam.reconstruct(tmp_path / "no-run", tmp_path / "no.json", **kwargs)


@pytest.mark.parametrize(
    ("runs", "kwargs", "message"),
    [
        (["a", "b", "c"], {}, "expected one point-source run, or two"),
        (["a"], {"source_depth_mm": [100.0, 150.0]}, "expected one depth per run (1), got 2"),
        (["a"], {"source_depth_mm": -5.0}, "source_depth_mm[0]: expected a finite value > 0"),
        (["a"], {"drift_degree": -1}, "drift_degree: expected 0 or more"),
        (["a"], {"wavelength_nm": 0.0}, "wavelength_nm: expected a finite value > 0"),
    ],
)
def test_calibrate_names_a_bad_argument(tmp_path, runs, kwargs, message):
    with pytest.raises(zcam.InputError, match=re.escape(message)):
        zcam.calibrate([tmp_path / r for r in runs], **kwargs)


def test_acquire_checks_the_plan_and_the_folder_before_any_device(tmp_path):
    (tmp_path / "taken").mkdir()
    (tmp_path / "taken" / "notes.txt").write_text("someone's data\n")
    with pytest.raises(zcam.InputError, match="already exists"):
        zcam.acquire("sim", tmp_path / "taken")
    with pytest.raises(zcam.InputError, match="no such run to resume"):
        zcam.acquire("sim", tmp_path / "none", resume=True)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["taken"]


def test_the_figures_slice_through_the_brightest_voxel_and_cover_every_depth(tmp_path):
    from zcam.rig.storage.volume_figures import slice_positions

    volume = np.zeros((40, 6, 7), dtype=np.float32)
    volume[17, 2, 5] = 3.0
    peak, slabs = slice_positions(volume, 12)
    assert peak == (17, 2, 5)
    assert [k for slab in slabs for k in slab] == list(range(40)) and len(slabs) == 12
    assert {len(slab) for slab in slabs} == {3, 4}
    assert slice_positions(volume[:5], 12)[1] == [range(k, k + 1) for k in range(5)]
