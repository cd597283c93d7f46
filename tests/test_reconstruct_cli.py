"""`zcam reconstruct` through the command line on a small imported stack.

Three points rendered by the simulator through an mseq-2-5 mask onto a 48 × 64 sensor at 12 gaps
are imported (`zcam import`), given an ideal calibration (`zcam calibrate --ideal`) and
reconstructed. The tests read the outputs back and check them against the truth and the grids,
and try the inputs a tired person would type.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
import scipy.fft
import zarr

from zcam.config.errors import InputError
from zcam.config.recon import ReconOptions
from zcam.recon.evaluate import locate_points
from zcam.recon.grids import Axis, SceneGrid, inverse_gaps_mm
from zcam.recon.masks import mask_from_name
from zcam.recon.registry import default_lambda_rel, solver_choices
from zcam.rig.cli import main as zcam
from zcam.rig.storage.runs import open_run
from zcam.rig.workflows import reconstruct as workflow
from zcam.sim.render import Renderer, SensorGeometry
from zcam.sim.scenes import Scene

PITCH_MM = 0.05
POINTS_MM = np.array([[0.2, -0.1, 12.0], [-0.3, 0.2, 16.0], [0.1, 0.3, 20.0]])


@pytest.fixture(scope="module")
def stack(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("reconstruct")
    gaps = inverse_gaps_mm(5.0, 10.0, 12)
    renderer = Renderer(mask_from_name("mseq-2-5", 0.08), SensorGeometry((48, 64), PITCH_MM))
    frames = np.stack([renderer.render(Scene(POINTS_MM, np.ones(3)), g) for g in gaps]).astype(
        np.float32
    )
    np.savez(tmp / "stack.npz", frames=frames, gaps_mm=gaps, pixel_pitch_mm=PITCH_MM)
    assert (
        zcam(
            [
                "-q",
                "import",
                str(tmp / "stack.npz"),
                "--out",
                str(tmp / "run"),
                "--mask",
                "mseq-2-5",
                "--mask-pitch-mm",
                "0.08",
            ]
        )
        == 0
    )
    assert (
        zcam(["-q", "calibrate", str(tmp / "run"), "--ideal", "--out", str(tmp / "cal.json")]) == 0
    )
    return tmp


def reconstruct(stack, out_name, *extra):
    return zcam(
        [
            "-q",
            "reconstruct",
            str(stack / "run"),
            "--calibration",
            str(stack / "cal.json"),
            "--out",
            str(stack / out_name),
            "--depth-range-mm",
            "10",
            "25",
            *extra,
        ]
    )


def read_model(volume_dir):
    array = zarr.open_group(str(volume_dir / "volume.zarr"), mode="r")["model"]
    axes = [Axis(a["offset"], a["pitch"], a["count"]) for a in array.attrs["axes"]]
    return np.asarray(array[...]), SceneGrid(*axes)


@pytest.fixture(scope="module")
def fista_volume(stack):
    assert reconstruct(stack, "fista", "--solver", "fista", "--iters", "60") == 0
    return stack / "fista"


@pytest.mark.slow
def test_outputs_hold_the_volume_its_axes_and_the_history(fista_volume, keep_figure):
    volume, grid = read_model(fista_volume)
    assert volume.shape == grid.shape
    assert grid.x_tilde_x.step == pytest.approx(PITCH_MM / 10.0)  # δ = Δp / D_max
    assert grid.z_tilde.start == pytest.approx(1 / 25)
    group = zarr.open_group(str(fista_volume / "volume.zarr"), mode="r")
    assert [a["unit"] for a in group["cartesian"].attrs["axes"]] == ["millimeter"] * 3
    assert group.attrs["ome"]["multiscales"][0]["datasets"][0]["path"] == "cartesian"
    summary = json.loads((fista_volume / "summary.json").read_text())
    assert summary["solver"] == "fista" and summary["iterations"] == 60
    assert len(summary["history"]["objective"]) == 60
    assert summary["history"]["objective"][-1] < summary["history"]["objective"][0]
    projections = keep_figure(fista_volume / "projections.png", "reconstruct-projections.png")
    assert projections.shape[:2] == (528, 1650)  # 15 × 4.8 in at 110 dpi
    slices = keep_figure(fista_volume / "slices.png", "reconstruct-slices.png")
    assert slices.shape[:2] == (810, 1620)  # the slices, then 8 slabs in two rows, at 90 dpi


def test_points_are_found_where_they_were(fista_volume):
    volume, grid = read_model(fista_volume)
    for report in locate_points(volume, grid, POINTS_MM):
        assert report.within(lateral_voxels=1, axial_voxels=1), report


@pytest.mark.slow
def test_tv_and_tikhonov_at_their_default_lambda_find_the_points(stack, capsys):
    for solver in ("tv", "tikhonov"):
        argv = ("--solver", solver, "--iters", "40", "--scene-margin", "0", "--json")
        assert reconstruct(stack, solver, *argv) == 0
        printed = json.loads(capsys.readouterr().out)
        assert printed["lambda_rel"] == {"tv": 3e-4, "tikhonov": 3e-3}[solver]
        volume, grid = read_model(stack / solver)
        for report in locate_points(volume, grid, POINTS_MM):
            assert report.within(lateral_voxels=1, axial_voxels=2), (solver, report)


@pytest.mark.slow
def test_static_sensor_uses_one_frame_and_the_sensor_model_runs(stack, capsys):
    argv = ("--planes", "farthest", "--iters", "10", "--scene-margin", "0", "--json")
    assert reconstruct(stack, "static", *argv) == 0
    printed = json.loads(capsys.readouterr().out)
    assert printed["planes"] == [11]
    assert (
        reconstruct(stack, "sensor", "--model", "sensor", "--iters", "30", "--scene-margin", "0")
        == 0
    )
    volume, grid = read_model(stack / "sensor")
    assert all(
        r.within(lateral_voxels=1, axial_voxels=2) for r in locate_points(volume, grid, POINTS_MM)
    )


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--iters", "0"], "--iters: expected greater than 0, got 0"),
        (["--lambda", "-1"], "--lambda: expected a finite number > 0 or 'auto', got -1.0"),
        (["--lambda", "nan"], "--lambda: expected a finite number > 0 or 'auto', got nan"),
        (["--planes", "99"], "planes: expected indices in 0…11"),
        (["--planes", "near"], "planes: expected all, farthest or indices"),
        (["--kernel", "psf"], "the psf kernel needs a measured calibration"),
        (["--tol", "-1"], "--tol: expected at least 0, got -1.0"),
        (["--bin", "0"], "--bin: expected greater than 0, got 0"),
        (["--roi", "40", "0", "48", "48"], "roi: x + width and y + height must lie within"),
        (["--roi", "0", "0", "1", "8", "--bin", "2"], "roi: expected x, y ≥ 0 and width, height"),
        (
            ["--solver", "fista,lsqr"],
            f"--solver: expected {solver_choices()}, got 'lsqr'",
        ),
        (["--solver", "FISTA"], "--solver: expected a solver's name: lower-case letters"),
        (["--roi", "-1", "0", "8", "8"], "--roi: expected (x, y, width, height) in whole pixels"),
        (["--depth-range-mm", "25", "10"], "--depth-range-mm: expected 0 < near < far"),
        (["--lambda", "0.01,x"], "--lambda: expected numbers (or auto) separated by commas"),
        (["--lambda", "auto,-1"], "--lambda: expected a finite number > 0 or 'auto', got -1.0"),
    ],
)
def test_bad_options_exit_2_with_one_line_and_no_output(stack, capsys, extra, message):
    assert reconstruct(stack, "bad", *extra) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0], err
    assert not (stack / "bad").exists()


def test_the_command_line_parses_into_the_options_the_api_and_the_sweep_check():
    from zcam.config.names import command_line_names
    from zcam.config.recon import ReconSettings
    from zcam.rig.cli import FLAGS, build_parser
    from zcam.rig.cli.reconstruct import parse_options
    from zcam.rig.workflows.sweep import sweep_options

    argv = ["reconstruct", "r1", "r2", "--calibration", "c.json", "--iters", "7", "--bin", "2"]
    argv += ["--roi", "1", "2", "8", "8", "--lambda", "0.01,0.1", "--solver", "tv"]
    argv += ["--depth-range-mm", "6", "9", "--scene-margin", "0", "--model", "resampled"]
    parsed = parse_options(build_parser().parse_args(argv))
    common = dict(iterations=7, binning=2, roi_px=(1, 2, 8, 8), depth_range_mm=(6.0, 9.0))
    api = [
        ReconOptions.from_keywords(
            solver="tv", lambda_rel=lam, model="resampled", scene_margin=0, **common
        )
        for lam in (0.01, 0.1)
    ]
    settings = [{"solver": "tv", "lambda_rel": lam, "model": "resampled"} for lam in (0.01, 0.1)]
    sweep = sweep_options(ReconOptions.from_keywords(scene_margin=0, **common), settings)
    assert parsed == api == sweep
    profile = ReconSettings(solver="fista", iterations=30, bin=3, tol=0.5, depth_far_mm=12.0)
    resolved = parsed[0].resolved(profile, default_lambda_rel)
    assert (resolved.solver, resolved.lambda_rel, resolved.iterations) == ("tv", 0.01, 7)
    assert (resolved.binning, resolved.depth_range_mm, resolved.tol) == (2, (6.0, 9.0), 0.5)
    defaults = ReconOptions().resolved(profile, default_lambda_rel)
    assert (defaults.solver, defaults.lambda_rel, defaults.binning) == ("fista", 0.003, 3)
    assert defaults.depth_range_mm == (5.0, 12.0) and defaults.roi_px is None
    assert ReconOptions().resolved(ReconSettings(), default_lambda_rel).solver == "sparsa"
    auto = parse_options(build_parser().parse_args([*argv[:5], "--lambda", "auto,0.01"]))
    assert [options.lambda_rel for options in auto] == ["auto", 0.01]
    from_profile = ReconOptions().resolved(ReconSettings(lambda_rel="auto"), default_lambda_rel)
    assert from_profile.lambda_rel == "auto"  # kept, not replaced by the solver's default
    with pytest.raises(InputError, match=r"^binning: expected greater than 0, got 0$"):
        ReconOptions.from_keywords(binning=0)
    with command_line_names(FLAGS), pytest.raises(InputError, match=r"^--bin: expected greater"):
        ReconOptions.from_keywords(binning=0)


def test_bad_depth_range_calibration_and_out_are_refused(stack, capsys):
    assert (
        zcam(
            [
                "-q",
                "reconstruct",
                str(stack / "run"),
                "--calibration",
                str(stack / "cal.json"),
                "--out",
                str(stack / "bad"),
                "--depth-range-mm",
                "25",
                "10",
            ]
        )
        == 2
    )
    assert (
        zcam(
            [
                "-q",
                "reconstruct",
                str(stack / "run"),
                "--calibration",
                str(stack / "nope.json"),
                "--out",
                str(stack / "bad"),
            ]
        )
        == 2
    )
    (stack / "taken").mkdir()
    assert reconstruct(stack, "taken") == 2
    err = capsys.readouterr().err
    assert "--depth-range-mm" in err and "nope.json" in err and "already exists" in err
    assert "Traceback" not in err
    assert not (stack / "bad").exists()


def test_a_calibration_for_another_sensor_is_refused(stack, capsys):
    calibration = json.loads((stack / "cal.json").read_text())
    calibration["pixel_pitch_mm"] = 0.1
    (stack / "other.json").write_text(json.dumps(calibration))
    assert (
        zcam(
            [
                "-q",
                "reconstruct",
                str(stack / "run"),
                "--calibration",
                str(stack / "other.json"),
                "--out",
                str(stack / "bad"),
            ]
        )
        == 2
    )
    assert "pixel pitch" in capsys.readouterr().err


@pytest.mark.slow
def test_tol_stops_on_the_relative_objective_change(stack, capsys):
    argv = ("--iters", "500", "--tol", "1e-3", "--scene-margin", "0", "--json")
    assert reconstruct(stack, "tol", *argv) == 0
    printed = json.loads(capsys.readouterr().out)
    assert printed["stop_reason"] == "tolerance" and printed["iterations"] < 500
    objective = json.loads((stack / "tol" / "summary.json").read_text())["history"]["objective"]
    assert abs(objective[-2] - objective[-1]) <= 1e-3 * abs(objective[-1])
    assert printed["timings_s"]["solver_s"] > 0


@pytest.mark.slow
def test_binning_is_a_sensor_of_twice_the_pitch(stack, tmp_path, capsys):
    """--bin 2 against the same scene rendered onto a 24 × 32 sensor of 0.1 mm pixels (FISTA,
    whose fixed steps make the volume a smooth function of the data: SpaRSA's accepted steps
    amplify the renders' rounding to 1.6e-4 in 30 iterations)."""
    argv = ("--bin", "2", "--iters", "30", "--solver", "fista", "--json")
    assert reconstruct(stack, "binned", *argv) == 0
    printed = json.loads(capsys.readouterr().out)
    assert printed["bin"] == 2 and printed["pixel_pitch_mm"] == pytest.approx(2 * PITCH_MM)
    binned, grid = read_model(stack / "binned")
    assert grid.x_tilde_x.step == pytest.approx(2 * PITCH_MM / 10.0)
    gaps = inverse_gaps_mm(5.0, 10.0, 12)
    renderer = Renderer(mask_from_name("mseq-2-5", 0.08), SensorGeometry((24, 32), 2 * PITCH_MM))
    frames = np.stack([renderer.render(Scene(POINTS_MM, np.ones(3)), g) for g in gaps])
    np.savez(
        tmp_path / "coarse.npz",
        frames=frames.astype(np.float32),
        gaps_mm=gaps,
        pixel_pitch_mm=2 * PITCH_MM,
    )
    argv = ["import", tmp_path / "coarse.npz", "--out", tmp_path / "run", "--mask", "mseq-2-5"]
    assert zcam(["-q", *map(str, argv), "--mask-pitch-mm", "0.08"]) == 0
    argv = ["-q", "calibrate", str(tmp_path / "run"), "--ideal", "--out", str(tmp_path / "c.json")]
    assert zcam(argv) == 0
    argv = [
        "-q",
        "reconstruct",
        tmp_path / "run",
        "--calibration",
        tmp_path / "c.json",
        "--out",
        tmp_path / "direct",
        "--depth-range-mm",
        "10",
        "25",
        "--iters",
        "30",
        "--solver",
        "fista",
    ]
    assert zcam([str(a) for a in argv]) == 0
    direct, direct_grid = read_model(tmp_path / "direct")
    assert direct_grid == grid
    assert np.linalg.norm(binned - direct) <= 1e-4 * np.linalg.norm(direct)


def test_an_off_centre_roi_keeps_the_points_in_place(stack, capsys):
    """A window off the sensor's centre: the grid moves to the p̃ range every frame sees."""
    argv = ("--roi", "12", "4", "48", "40", "--iters", "60", "--scene-margin", "0", "--json")
    assert reconstruct(stack, "roi", *argv) == 0
    assert json.loads(capsys.readouterr().out)["roi"] == [12, 4, 48, 40]
    volume, grid = read_model(stack / "roi")
    # Columns 12…59 of 64: the window's centre is 4 px right of the axis, so at gap D it sees
    # p̃ = −p/D from −27.5·Δp/D to 19.5·Δp/D; common to every gap is that range at D_max, 48
    # samples centred on −4·δ. Rows 4…43 of 48 are centred on the axis: 40 samples about 0.
    delta = PITCH_MM / 10.0
    assert grid.x_tilde_x.count == 48 and grid.x_tilde_x.centre == pytest.approx(-4 * delta)
    assert grid.x_tilde_y.count == 40 and abs(grid.x_tilde_y.centre) < 1e-12
    for report in locate_points(volume, grid, POINTS_MM):
        assert report.within(lateral_voxels=1, axial_voxels=1), report


def test_dry_run_prints_the_estimate_and_writes_nothing(stack, capsys):
    argv = ["-q", "reconstruct", str(stack / "run"), "--calibration", str(stack / "cal.json")]
    assert zcam([*argv, "--dry-run", "--depth-range-mm", "10", "25", "--json"]) == 0
    printed = json.loads(capsys.readouterr().out)
    estimate = printed["estimate"]
    # L is next_fast_len of the kernel, N_k = N_i + N_t − 1 per axis, the scene widened by the
    # auto margin ⌊R·(1/D_max + 1/z_max)/δ − (N − 1)/2⌋ a side, R = 31 cells · 0.08 mm / 2.
    reach = 31 * 0.08 / 2 * (1 / 10.0 + 1 / 25.0) / (PITCH_MM / 10.0)
    scene = [8, *(n + 2 * int(np.floor(reach - (n - 1) / 2)) for n in (48, 64))]
    assert estimate["scene_shape"] == scene
    assert estimate["fft_shape"] == [
        scipy.fft.next_fast_len(n + s - 1, real=True)
        for n, s in zip((12, 48, 64), scene, strict=True)
    ]
    assert estimate["peak_bytes"] > 4 * np.prod(scene) and estimate["time_s"] > 0
    depths = ["--depth-range-mm", "10", "25"]
    assert zcam([*argv, "--dry-run", *depths, "--bin", "2", "--scene-margin", "0"]) == 0
    line = capsys.readouterr().out.strip()
    assert "needs" in line and "scene 8×24×32" in line
    assert not any(p.name.startswith("dry") for p in stack.iterdir())
    # The full field: ⌈R·(1/D_min + 1/z_min)/δ⌉ a side.
    assert zcam([*argv, "--dry-run", *depths, "--scene-margin", "full", "--json"]) == 0
    margin = int(np.ceil(31 * 0.08 / 2 * (1 / 5.0 + 1 / 10.0) / (PITCH_MM / 10.0)))
    full = json.loads(capsys.readouterr().out)["estimate"]
    assert full["scene_shape"] == [8, 48 + 2 * margin, 64 + 2 * margin]
    assert full["time_s"] > estimate["time_s"] and full["peak_bytes"] > estimate["peak_bytes"]


def test_an_estimate_beyond_the_free_memory_is_refused_with_a_binning_that_fits(
    stack, capsys, monkeypatch
):
    setup = workflow.prepare(
        stack / "run", stack / "cal.json", ReconOptions(depth_range_mm=(10.0, 25.0))
    )
    free = setup.estimate.peak_bytes - 1
    monkeypatch.setattr(workflow, "available_memory_bytes", lambda: free)
    assert reconstruct(stack, "too-big") == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "free: try --bin 2" in err[0] and err[0].startswith("zcam: needs ")
    assert not (stack / "too-big").exists()


@pytest.mark.slow
def test_a_point_whose_shadow_reaches_the_sensor_only_at_near_gaps(tmp_path):
    """Issue 16: found with the full field, lost without a margin; issue 24: the default
    field leaves it out (its shadow misses the measurement's centre at the far gaps)."""
    point = np.array([[0.42 * 12.0, 0.0, 12.0]])  # x̃ = 0.42, ỹ = 0, z = 12 mm
    gaps = inverse_gaps_mm(5.0, 10.0, 12)
    renderer = Renderer(mask_from_name("mseq-2-5", 0.08), SensorGeometry((48, 64), PITCH_MM))
    frames = np.stack([renderer.render(Scene(point, np.ones(1)), g) for g in gaps])
    # Its shadow (the mask's half-width R scaled to R·(1/D + 1/z) in p̃) overlaps the
    # measurement grid (|p̃_x| ≤ 31.5·δ) at the nearest gap and misses it at the farthest.
    half_grid, radius = 31.5 * PITCH_MM / 10.0, 31 * 0.08 / 2
    assert 0.42 - radius * (1 / 5.0 + 1 / 12.0) < half_grid < 0.42 - radius * (1 / 10 + 1 / 12)
    np.savez(
        tmp_path / "edge.npz",
        frames=frames.astype(np.float32),
        gaps_mm=gaps,
        pixel_pitch_mm=PITCH_MM,
    )
    argv = ["import", tmp_path / "edge.npz", "--out", tmp_path / "run", "--mask", "mseq-2-5"]
    assert zcam(["-q", *map(str, argv), "--mask-pitch-mm", "0.08"]) == 0
    argv = ["-q", "calibrate", str(tmp_path / "run"), "--ideal", "--out", str(tmp_path / "c.json")]
    assert zcam(argv) == 0
    found = {}
    fields = (("full", ["--scene-margin", "full"]), ("no-margin", ["--scene-margin", "0"]))
    for name, extra in fields:
        argv = [
            "-q",
            "reconstruct",
            tmp_path / "run",
            "--calibration",
            tmp_path / "c.json",
            "--out",
            tmp_path / name,
            "--depth-range-mm",
            "10",
            "25",
            "--iters",
            "60",
            *extra,
        ]
        assert zcam([str(a) for a in argv]) == 0
        volume, grid = read_model(tmp_path / name)
        found[name] = locate_points(volume, grid, point)[0]
    # Seen only through the edge of its shadow on a few frames: within 2 voxels laterally.
    assert found["full"].within(lateral_voxels=2, axial_voxels=1), found["full"]
    assert not found["no-margin"].found
    default = workflow.prepare(
        tmp_path / "run", tmp_path / "c.json", ReconOptions(depth_range_mm=(10.0, 25.0))
    )
    assert default.plan.scene.x_tilde_x.stop < 0.42


def test_the_profile_recon_block_supplies_bin_roi_tol_and_margin(stack):
    import dataclasses

    run = open_run(stack / "run")
    recon = run.profile.recon.model_copy(
        update={"bin": 2, "roi": (0, 8, 64, 32), "tol": 1e-4, "scene_margin": 3}
    )
    run = dataclasses.replace(run, profile=run.profile.model_copy(update={"recon": recon}))
    setup = workflow.prepare(run, stack / "cal.json", ReconOptions(depth_range_mm=(10.0, 25.0)))
    assert setup.window.binning == 2 and setup.window.roi_px == (0, 8, 64, 32)
    assert setup.plan.frame_shape == (16, 32) and setup.options.tol == 1e-4
    assert setup.geometry.pixel_pitch_mm == pytest.approx(2 * PITCH_MM)
    assert setup.plan.scene.shape[1:] == (
        setup.plan.measurement.shape[1] + 6,
        setup.plan.measurement.shape[2] + 6,
    )
    explicit = workflow.prepare(
        run, stack / "cal.json", ReconOptions.from_keywords(binning=1, roi_px=None, scene_margin=0)
    )
    assert (
        explicit.window.binning == 1
        and explicit.plan.scene.shape[1:] == (explicit.plan.measurement.shape[1:])
    )


def _hidden_siblings(folder):
    return [p.name for p in folder.parent.iterdir() if p.name.startswith(f".{folder.name}.")]


def test_out_is_checked_before_any_work(stack, tmp_path, capsys, monkeypatch):
    """A missing parent, a file, or an existing folder: exit 2, one line naming --out and the
    path, before the reconstruction is even planned; nothing is written."""

    def no_work(*args, **kwargs):
        raise AssertionError("the reconstruction was planned before --out was checked")

    monkeypatch.setattr(workflow, "prepare", no_work)
    (tmp_path / "a-file").write_text("notes\n")
    (tmp_path / "a-folder").mkdir()
    for out, fragment in (
        (tmp_path / "missing" / "vol", f"the folder {tmp_path / 'missing'} does not exist"),
        (tmp_path / "a-file", "expected a folder, got a file"),
        (tmp_path / "a-folder", "already exists; choose another folder or add --overwrite"),
    ):
        argv = ["-q", "reconstruct", str(stack / "run"), "--calibration", str(stack / "cal.json")]
        assert zcam([*argv, "--out", str(out)]) == 2
        lines = capsys.readouterr().err.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith(f"zcam: --out {out}: "), lines
        assert fragment in lines[0], lines
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a-file", "a-folder"]
    assert (tmp_path / "a-file").read_text() == "notes\n"


@pytest.mark.slow
def test_overwrite_replaces_the_volume_only_once_the_new_one_is_complete(
    stack, tmp_path, capsys, monkeypatch
):
    """A failure or a Ctrl-C while the new volume is being written leaves the old one as it
    was, byte for byte; a completed --overwrite replaces it whole."""
    from zcam.rig.storage import volumes

    out = tmp_path / "vol"
    argv = ["-q", "reconstruct", str(stack / "run"), "--calibration", str(stack / "cal.json")]
    argv += ["--out", str(out), "--depth-range-mm", "10", "25", "--scene-margin", "0", "--bin", "2"]
    assert zcam([*argv, "--iters", "1"]) == 0
    (out / "notes.txt").write_text("old\n")
    before = {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()}

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    def failed(*args, **kwargs):
        raise OSError(28, "No space left on device")

    for broken, code in ((interrupted, 130), (failed, 1)):
        with monkeypatch.context() as patch:
            patch.setattr(volumes, "write_slices", broken)
            assert zcam([*argv, "--iters", "2", "--overwrite"]) == code
        capsys.readouterr()
        assert {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()} == before
        assert json.loads((out / "summary.json").read_text())["iterations"] == 1
        assert _hidden_siblings(out) == []
    assert zcam([*argv, "--iters", "2", "--overwrite"]) == 0
    assert json.loads((out / "summary.json").read_text())["iterations"] == 2
    assert not (out / "notes.txt").exists() and (out / "slices.png").is_file()
    assert _hidden_siblings(out) == []


def test_a_sweep_out_is_checked_before_any_work_and_resume_is_respected(
    stack, tmp_path, capsys, monkeypatch
):
    def no_work(*args, **kwargs):
        raise AssertionError("the sweep started before --out was checked")

    monkeypatch.setattr("zcam.rig.workflows.sweep.run_sweep", no_work)
    argv = ["-q", "reconstruct", str(stack / "run"), "--calibration", str(stack / "cal.json")]
    argv += ["--lambda-rel", "0.001,0.01"]
    (tmp_path / "a-file").write_text("x")
    (tmp_path / "sweep").mkdir()
    for extra, fragment in (
        (["--out", str(tmp_path / "no" / "sweep")], f"--out {tmp_path / 'no' / 'sweep'}: the"),
        (["--out", str(tmp_path / "a-file")], f"--out {tmp_path / 'a-file'}: expected a folder"),
        (["--out", str(tmp_path / "sweep")], f"--out {tmp_path / 'sweep'}: already exists"),
        (["--out", str(tmp_path / "sweep"), "--overwrite"], "--overwrite: only for a single"),
    ):
        assert zcam([*argv, *extra]) == 2
        lines = capsys.readouterr().err.strip().splitlines()
        assert len(lines) == 1 and fragment in lines[0], lines
    monkeypatch.undo()
    # The sweep itself resumes in test_sweep.py; here only that the CLI lets --resume through.
    finished = []
    monkeypatch.setattr(
        "zcam.rig.workflows.sweep.run_sweep",
        lambda *args, **kwargs: finished.append(kwargs["resume"]) or _no_outcome(),
    )
    assert zcam([*argv, "--out", str(tmp_path / "sweep"), "--resume", "--json"]) == 0
    assert finished == [True]


def _no_outcome():
    from zcam.rig.workflows.sweep import SweepOutcome

    return SweepOutcome([], {"tasks": []})


def test_a_calibration_fitted_on_another_mask_is_refused_naming_both(stack, capsys):
    argv = ["-q", "import", str(stack / "stack.npz"), "--out", str(stack / "other-mask")]
    assert zcam([*argv, "--mask", "mseq-2-6", "--mask-pitch-mm", "0.08"]) == 0
    argv = [
        "-q",
        "reconstruct",
        str(stack / "other-mask"),
        "--calibration",
        str(stack / "cal.json"),
    ]
    assert zcam([*argv, "--out", str(stack / "mismatch")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert "mask mseq-2-6 (0.08 mm cells)" in err[0] and "fitted on, mseq-2-5 (0.08 mm" in err[0]
    assert str(stack / "cal.json") in err[0]
    assert not (stack / "mismatch").exists()


def test_gaps_beyond_the_calibrated_range_warn_and_the_summary_records_it(stack, capsys):
    from zcam.calib.record import Calibration, ideal_calibration

    run = open_run(stack / "run")
    full = Calibration.read(stack / "cal.json")
    middle = slice(3, 9)
    part = ideal_calibration(
        run.stage_mm[middle], run.gaps_mm[middle], PITCH_MM, (48, 64), inputs=full.inputs
    )
    part.write(stack / "middle.json")
    fitted = f"{run.gaps_mm[3]:.3f}–{run.gaps_mm[8]:.3f} mm"
    for calibration, out in (("middle.json", "beyond"), ("cal.json", "within")):
        argv = ["reconstruct", str(stack / "run"), "--calibration", str(stack / calibration)]
        argv += ["--out", str(stack / out), "--iters", "1", "--scene-margin", "0"]
        assert zcam([*argv, "--depth-range-mm", "10", "25"]) == 0
        err = capsys.readouterr().err
        summary = json.loads((stack / out / "summary.json").read_text())
        files = ", ".join(sorted(p.name for p in (stack / out).iterdir()))
        assert f"zcam: wrote {stack / out}: {files}" in err.splitlines()
        assert "slices.png" in files
        if out == "within":
            assert summary["warnings"] == [] and "warning" not in err
            continue
        (warning,) = summary["warnings"]
        assert f"reach beyond the {fitted} the calibration" in warning
        assert f"gaps {run.gaps_mm[0]:.3f}–{run.gaps_mm[-1]:.3f} mm" in warning
        assert f"zcam: warning: {warning}" in err.splitlines()


def test_the_fitted_mask_is_checked_by_fingerprint_or_by_the_name_an_older_file_gives(stack):
    import dataclasses

    from zcam.calib.record import Calibration, check_fitted_mask, mask_inputs

    base = Calibration.read(stack / "cal.json")
    mseq8, mseq7 = mask_from_name("mseq-2-8", 0.03), mask_from_name("mseq-2-7", 0.03)
    measured = dataclasses.replace(base, inputs=mask_inputs(mseq8))
    check_fitted_mask(measured, mask_from_name("mseq-2-8", 0.03), "run", "cal.json")
    with pytest.raises(InputError, match=r"^run: mask mseq-2-7 .*cal.json was fitted on, mseq-2-8"):
        check_fitted_mask(measured, mseq7, "run", "cal.json")
    with pytest.raises(InputError, match=r"mseq-2-8 \(0.04 mm cells\) is not .* \(0.03 mm cells\)"):
        check_fitted_mask(measured, mask_from_name("mseq-2-8", 0.04), "run", "cal.json")
    renamed = dataclasses.replace(mseq8, name="mask_cells.tif")
    check_fitted_mask(measured, renamed, "run", "cal.json")  # the same cells, imported as a file
    older = dataclasses.replace(base, inputs={"mask": "mseq-2-8", "mask_pitch_mm": 0.03})
    check_fitted_mask(older, mseq8, "run", "cal.json")
    with pytest.raises(InputError, match=r"mask mseq-2-7 .* fitted on, mseq-2-8"):
        check_fitted_mask(older, mseq7, "run", "cal.json")
    check_fitted_mask(dataclasses.replace(base, inputs={}), mseq7, "run", "cal.json")
