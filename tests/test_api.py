"""The Python API as a researcher uses it in a notebook: `import zcam`, then the pipeline.

- The README's "From Python" example runs as written (in a fresh folder, on the simulated rig),
  and the volume it writes finds the paper's five balls near the simulator's truth.
- A wheel of zcam installed next to PyPI's `config` and `rig` packages: both sides import, and
  `zcam demo --quick` runs from that install.
- Volumes round-trip exactly through `Reconstruction.write` and `open_volume`; the API's
  keyword arguments are checked before any work, naming the argument.
"""

from __future__ import annotations

import dataclasses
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
    from zcam.config.recon import ReconOptions
    from zcam.rig.workflows.reconstruct import prepare

    inputs = (folder / "scene-run", folder / "calibration.json")
    assert list(volume.model_volume.shape) == list(prepare(*inputs).plan.scene.shape)
    full = prepare(*inputs, ReconOptions(scene_margin="full")).plan.scene.shape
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
        (
            {"solver": "lsqr"},
            "solver: expected one of 'tikhonov', 'fista', 'tv', 'sparsa', 'admm', 'admm-tv', "
            "'admm-tikhonov', got 'lsqr'",
        ),
        ({"solver": "FISTA"}, "solver: expected a solver's name: lower-case letters, digits"),
        ({"iterations": 0}, "iterations: expected greater than 0, got 0"),
        ({"iterations": 2.5}, "iterations: expected an integer, got 2.5"),
        (
            {"lambda_rel": float("nan")},
            "lambda_rel: expected a finite number > 0 or 'auto', got nan",
        ),
        ({"lambda_rel": "0.01"}, "lambda_rel: expected a finite number > 0 or 'auto', got '0.01'"),
        ({"model": "exact"}, "model: expected 'sensor' or 'resampled', got 'exact'"),
        ({"kernel": "measured"}, "kernel: expected 'mask' or 'psf', got 'measured'"),
        ({"depth_range_mm": (10.0, 5.0)}, "depth_range_mm: expected 0 < near < far, got 10.0 5.0"),
        ({"depth_range_mm": 5}, "depth_range_mm: expected (near, far) depths in mm"),
        (
            {"depth_range_mm": (5.0, 1e308)},
            "depth_range_mm: expected (near, far) depths in mm, 0 < near < far ≤ 10000, got",
        ),
        ({"binning": 2.0}, "binning: expected an integer, got 2.0"),
        ({"roi_px": (0, 0, 8)}, "roi_px: expected (x, y, width, height) in whole pixels"),
        ({"scene_margin": "wide"}, "scene_margin: expected 'auto', 'full' or a whole number"),
        ({"planes": 3}, "planes: expected 'all', 'farthest' or a list of frame indices, got 3"),
        ({"progress": "yes"}, "progress: expected True or False, got 'yes'"),
        ({"allow_damaged": 1}, "allow_damaged: expected True or False, got 1"),
    ],
)
def test_reconstruct_names_a_bad_keyword_before_reading_anything(tmp_path, kwargs, message):
    with pytest.raises(zcam.InputError, match=re.escape(message)) as raised:
        zcam.reconstruct(tmp_path / "no-run", tmp_path / "no.json", **kwargs)
    assert len(str(raised.value).splitlines()) == 1


@pytest.mark.parametrize(
    ("call", "message"),
    [
        (lambda: zcam.open_run(5), "path: expected a run folder (a str or a pathlib.Path), got 5"),
        (lambda: zcam.open_volume(None), "folder: expected a volume folder"),
        (lambda: zcam.load_profile(3.0), "name_or_path: expected a bundled profile's name"),
        (lambda: zcam.acquire("sim", 5), "out: expected a path"),
        (lambda: zcam.acquire(["sim"], "run"), "profile: expected a Profile, a bundled"),
        (lambda: zcam.acquire("sim", "run", home="no"), "home: expected True or False"),
        (lambda: zcam.reconstruct(5, "c.json"), "run: expected a Run or a run folder"),
        (lambda: zcam.calibrate(7), "run_or_runs: expected a run (a Run or its folder)"),
        (lambda: zcam.import_stack(b"s.tif", "run"), "source: expected a path"),
        (
            lambda: zcam.import_stack("s.tif", "run", pixel_pitch_mm="0.01"),
            "pixel_pitch_mm: expected a number, got '0.01'",
        ),
        (lambda: zcam.import_stack("s.tif", "run", flip_x=1), "flip_x: expected True or False"),
        (lambda: zcam.Calibration.read(5), "path: expected a calibration file"),
    ],
)
def test_a_wrong_type_is_one_line_naming_the_parameter(tmp_path, monkeypatch, call, message):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(zcam.InputError, match=re.escape(message)) as raised:
        call()
    assert len(str(raised.value).splitlines()) == 1
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize(
    ("runs", "kwargs", "message"),
    [
        (["a", "b", "c"], {}, "expected one point-source run, or two"),
        (["a"], {"source_depth_mm": [100.0, 150.0]}, "expected one depth per run (1), got 2"),
        (["a"], {"source_depth_mm": -5.0}, "source_depth_mm[0]: expected a finite value > 0"),
        (["a"], {"drift_degree": -1}, "drift_degree: expected 0 or more"),
        (["a"], {"wavelength_nm": 0.0}, "wavelength_nm: expected a finite value > 0"),
        (["a"], {"source_depth_mm": "100"}, "source_depth_mm: expected a source depth in mm, or"),
        (["a"], {"drift_degree": 2.5}, "drift_degree: expected an integer, got 2.5"),
        (["a"], {"ideal": "yes"}, "ideal: expected True or False, got 'yes'"),
        (["a"], {"lead_mm": "5"}, "lead_mm: expected a number, got '5'"),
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


SMALL_SHAPE = (24, 32)


def _small_run(path: Path) -> Path:
    """A completed run of six random 12-bit frames and a dark, written with `RunWriter`."""
    from zcam.config.profile import validate_profile
    from zcam.rig.plan import checked_plan
    from zcam.rig.storage.runs import RunWriter

    profile = validate_profile(
        {
            "sensor": {"shape": list(SMALL_SHAPE), "pixel_pitch_mm": 0.02},
            "mask": {"kind": "mseq", "order": 5, "pitch_mm": 0.03},
            "plan": {"gap_near_mm": 5.0, "gap_far_mm": 10.0, "n_positions": 6, "n_dark": 1},
            "stage": {"kind": "grbl", "soft_limits_mm": [4.0, 11.0]},
            "recon": {"depth_near_mm": 20.0, "depth_far_mm": 60.0, "scene_margin": 0},
        }
    )
    plan = checked_plan(profile)
    writer = RunWriter.create(path, profile, plan, SMALL_SHAPE, np.uint16)
    rng = np.random.default_rng(5)
    for event in plan.events:
        frame = rng.integers(100, 4000, SMALL_SHAPE, dtype=np.uint16)
        writer.write_frame(event, frame, {"readback_mm": event.target_mm})
    writer.end_session("completed")
    writer.close()
    return path


def _ideal(run_dir: Path) -> zcam.Calibration:
    from zcam.calib.record import ideal_calibration

    run = zcam.open_run(run_dir)
    return ideal_calibration(run.stage_mm, run.gaps_mm, 0.02, SMALL_SHAPE)


def test_messages_to_a_python_caller_name_parameters_not_flags(tmp_path):
    from zcam.rig.workflows.reconstruct import check_memory, prepare

    run_dir = _small_run(tmp_path / "run")
    calibration = _ideal(run_dir)
    setup = prepare(run_dir, calibration)
    with pytest.raises(zcam.InputError, match=r"free: try binning=2$"):
        check_memory(setup, available_bytes=setup.estimate.peak_bytes - 1)
    with pytest.raises(zcam.InputError) as taken:
        zcam.acquire("sim", run_dir)
    assert "choose a new out or add resume=True" in str(taken.value)
    (run_dir / "frames.zarr" / "0" / "c" / "2" / "0" / "0").unlink()
    with pytest.raises(zcam.InputError) as damaged:
        zcam.reconstruct(run_dir, calibration, iterations=1, progress=False)
    assert "frame 2 (missing chunk" in str(damaged.value)
    assert "allow_damaged=True skips them" in str(damaged.value)
    for message in (taken.value, damaged.value):
        assert "--" not in str(message), message


def test_progress_shows_a_bar_where_stderr_is_not_a_terminal(tmp_path, capfd):
    run_dir = _small_run(tmp_path / "run")
    calibration = _ideal(run_dir)
    zcam.reconstruct(run_dir, calibration, solver="fista", iterations=3, progress=False)
    assert "3/3" not in capfd.readouterr().err
    zcam.reconstruct(run_dir, calibration, solver="fista", iterations=3, progress=True)
    bar = capfd.readouterr().err
    assert "100%" in bar and "3/3" in bar, bar


def test_calibration_write_refuses_an_existing_file_and_a_missing_folder(tmp_path):
    calibration = _ideal(_small_run(tmp_path / "run"))
    path = tmp_path / "calibration.json"
    assert calibration.write(path) == path
    written = path.read_bytes()
    with pytest.raises(zcam.InputError, match=r"already exists.*or overwrite=True$"):
        calibration.write(path)
    assert path.read_bytes() == written
    with pytest.raises(zcam.InputError, match=r"the folder .*nowhere does not exist"):
        calibration.write(tmp_path / "nowhere" / "calibration.json")
    with pytest.raises(zcam.InputError, match=r"overwrite: expected True or False, got 'yes'"):
        calibration.write(path, overwrite="yes")
    second = dataclasses.replace(calibration, inputs={"note": "the second"})
    second.write(path, overwrite=True)
    assert zcam.Calibration.read(path).inputs == {"note": "the second"}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["calibration.json", "run"]


def test_numpy_numbers_count_as_the_numbers_they_hold():
    from zcam.config.recon import ReconOptions

    options = ReconOptions.checked(
        iterations=np.int64(30),
        lambda_rel=np.float32(0.5),
        planes=np.arange(3),
        roi_px=(np.int64(2), 0, 8, 8),
        depth_range_mm=np.array([5.0, 10.0]),
    )
    assert (options.iterations, options.lambda_rel, options.planes) == (30, 0.5, [0, 1, 2])
    assert (options.roi_px, options.depth_range_mm) == ((2, 0, 8, 8), (5.0, 10.0))
    with pytest.raises(zcam.InputError, match=r"^iterations: expected an integer, got 30.0$"):
        ReconOptions.checked(iterations=np.float64(30))
    with pytest.raises(zcam.InputError, match=r"^binning: expected an integer, got True$"):
        ReconOptions.checked(binning=np.bool_(True))
