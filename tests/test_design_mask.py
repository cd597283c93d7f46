"""Mask design (issue 29): the cost on the band, its gradient, the search, the outputs, the CLI.

The spectrum of `recon.analysis.design_cost` is checked against `recon.analysis.kernel_spectrum`
of `recon.kernel.cell_averages` (an independent path: box integrals and a 3D FFT), the gradient
against central finite differences and the incremental update of a move against a full
recomputation, both in double precision. The search's constraints, its resumption (a real
`zcam design-mask` interrupted by SIGINT at a progress line) and the outputs (the PNG read back
by `recon.masks`, the SVG's rectangles, the snippet as a profile, the kernel, the analysis and
the renderer on the designed mask) run on a small rig. The paper-size design (Fig. 5 geometry,
the fast separable mode, seeded) runs once per module.
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest
import scipy.fft

from zcam.recon import analysis, kernel, mask_design
from zcam.recon.analysis import design_cost
from zcam.recon.grids import KernelGrid, MeasurementGrid, SceneGrid
from zcam.recon.masks import Mask, mask_from_settings, read_mask_image
from zcam.rig.workflows import design_mask as workflow

SMALL = {
    "pixel_pitch_mm": 0.3,
    "sensor_shape": (12, 16),
    "n_positions": 8,
    "pitch_mm": 0.12,
    "cells": (15, 17),
}
"""A small rig and mask: kernel grid 15 × 23 × 31, mask 1.8 × 2.04 mm."""


@pytest.fixture(scope="module")
def small_grid() -> KernelGrid:
    measurement = MeasurementGrid.from_stack(5.0, 10.0, 8, 0.3, (12, 16))
    scene = SceneGrid.for_measurement(measurement, 5.0, 10.0)
    return KernelGrid.for_grids(measurement, scene)


def shifted(half: np.ndarray) -> np.ndarray:
    return np.abs(scipy.fft.fftshift(half, axes=(0, 1)))


@pytest.mark.parametrize("path", ["pairs", "cells"])
def test_spectrum_equals_the_analysis_spectrum_of_the_kernel(small_grid, path):
    rng = np.random.default_rng(1)
    s, t = rng.choice([-1.0, 1.0], 15), rng.choice([-1.0, 1.0], 17)
    cells = (1 + np.outer(s, t)) / 2
    model = design_cost.SpectrumModel(small_grid, (15, 17), 0.12, precision="double")
    if path == "pairs":
        half = 0.5 * model.pairs([(np.ones(15), np.ones(17)), (s, t)])
    else:
        half = model.cells(cells)
    reference = analysis.kernel_spectrum(
        kernel.cell_averages(Mask(cells, 0.12), small_grid, falloff=False), small_grid
    ).magnitude
    assert np.max(np.abs(shifted(half) - reference)) <= 1e-5 * reference.max()


def test_band_is_the_butterfly_of_the_extent_counted_over_the_full_spectrum(small_grid):
    band = design_cost.Band.for_grid(small_grid, (0.9, 1.02))
    lengths = design_cost.fft_lengths(small_grid)
    f_z = scipy.fft.fftfreq(lengths[0], small_grid.sigma.step)
    f_y = scipy.fft.fftfreq(lengths[1], small_grid.alpha_y.step)
    f_x = scipy.fft.fftfreq(lengths[2], small_grid.alpha_x.step)
    fz, fy, fx = np.meshgrid(f_z, f_y, f_x, indexing="ij")
    rho, psi = np.hypot(fy, fx), np.arctan2(fy, fx)
    support = 1.02 * np.abs(np.cos(psi)) + 0.9 * np.abs(np.sin(psi))  # h(ψ), a along x
    inside = (np.abs(fz) <= support * rho + 1e-9) & (rho <= band.rho_max + 1e-9)
    assert band.count == inside.sum()
    assert band.rho_max == pytest.approx(1 / (2 * small_grid.alpha_x.step))
    bz, by, bx = band.coordinates()
    assert np.all(np.abs(bz) <= 1.02 * np.abs(bx) + 0.9 * np.abs(by) + 1e-9)


def test_noise_of_a_scene_and_its_refusals():
    noise = design_cost.Noise.for_scene(60.0, 100, 10_000, kernel_level=2.0)
    assert noise.sigma2 == pytest.approx((100 * 2.0 * 1e-3) ** 2)
    assert noise.power == pytest.approx(0.01)
    assert noise.knee == pytest.approx(0.2 / 0.1)
    with pytest.raises(ValueError, match="lit_voxels"):
        design_cost.Noise.for_scene(60.0, 20_000, 10_000, 1.0)


def small_task(grid: KernelGrid, structure: str, **limits) -> mask_design.SearchTask:
    model = design_cost.SpectrumModel(grid, (15, 17), 0.12, precision="double", nodes=2)
    band = design_cost.Band.for_grid(grid, (0.9, 1.02))
    design = (
        mask_design.SeparableDesign if structure == "separable" else mask_design.GeneralDesign
    )(model, band)
    probe = design.band_values(design.binarize(design.initial(np.random.default_rng(0), "random")))
    noise = design_cost.Noise(float(np.median(np.abs(probe)) ** 2), 1.0)  # the knee mid-band
    settings = {
        "open_area": (0.3, 0.7),
        "feature": 1,
        "binary": True,
        "iterations": 20,
        "moves": 10,
    }
    settings.update(limits)
    return mask_design.SearchTask(
        design,
        design_cost.WienerCost(band, noise),
        start_point=lambda k: design.initial(np.random.default_rng([4, k]), "random"),
        starts=2,
        **settings,
    )


@pytest.mark.parametrize("structure", ["separable", "general"])
def test_gradient_matches_central_differences(small_grid, structure):
    task = small_task(small_grid, structure)
    design = task.design
    rng = np.random.default_rng(2)
    lo, hi = design.bounds
    x = lo + (hi - lo) * rng.uniform(0.1, 0.9, design.size)
    cost, weights = task.cost(design.band_values(x))
    gradient = design.gradient(x, weights)
    direction = rng.standard_normal(design.size)
    step = 1e-4 * (hi - lo)
    plus = task.cost(design.band_values(x + step * direction))[0]
    minus = task.cost(design.band_values(x - step * direction))[0]
    finite = (plus - minus) / (2 * step)
    assert gradient @ direction == pytest.approx(finite, rel=1e-6)
    for index in (0, design.size // 2, design.size - 1):
        unit = np.zeros(design.size)
        unit[index] = step
        one = (
            task.cost(design.band_values(x + unit))[0] - task.cost(design.band_values(x - unit))[0]
        ) / (2 * step)
        assert gradient[index] == pytest.approx(one, rel=1e-6, abs=1e-9 * abs(cost))


@pytest.mark.parametrize(
    ("structure", "size"), [("separable", 1), ("separable", 3), ("general", 1), ("general", 2)]
)
def test_incremental_move_matches_a_full_recomputation(small_grid, structure, size):
    task = small_task(small_grid, structure)
    design = task.design
    x = design.binarize(design.initial(np.random.default_rng(3), "random"))
    values = design.band_values(x)
    gradient = design.gradient(x, task.cost(values)[1])
    for move in design.ranked_moves(x, gradient, size)[:3]:
        updated = task.cost(values + design.delta(x, move))[0]
        full = task.cost(design.band_values(design.flipped(x, move)))[0]
        assert updated == pytest.approx(full, rel=1e-6)
        assert full != pytest.approx(task.cost(values)[0], rel=1e-6)  # the move did change it


def test_search_keeps_the_smallest_feature_and_the_open_area(small_grid):
    task = small_task(small_grid, "separable", open_area=(0.45, 0.55), feature=2)
    state = mask_design.search(task, mask_design.start_state(task))
    s, t = task.design.split(state.x)
    for sequence in (s, t):
        assert set(np.unique(sequence)) <= {-1.0, 1.0}
        lengths = np.diff(np.flatnonzero(np.diff(np.concatenate([[0], sequence, [0]])) != 0))
        assert lengths.min() >= 2, sequence
    assert 0.45 <= task.design.open_area(state.x)[0] <= 0.55
    assert state.cost == pytest.approx(task.cost(task.design.band_values(state.x))[0], rel=1e-9)
    phases = [entry["phase"] for entry in state.history]
    assert phases[0] == "gradient" and "moves" in phases
    assert state.cost < state.history[1]["cost"]
    evaluations = [entry["evaluations"] for entry in state.history]
    assert evaluations == sorted(evaluations)


def test_general_search_keeps_blocks_of_the_smallest_feature(small_grid):
    task = small_task(small_grid, "general", feature=2, iterations=10, moves=5)
    state = mask_design.search(task, mask_design.start_state(task))
    cells = task.design.cells(state.x)
    assert mask_design._regular(cells, 2)
    assert 0.3 <= cells.mean() <= 0.7


def test_settings_refuse_what_cannot_be_fabricated(tmp_path):
    for options, message in (
        ({"min_feature_mm": 0.045}, "min_feature_mm: expected a whole number of cells of 0.12 mm"),
        ({"open_area": (0.6, 0.4)}, r"open_area: expected \[min, max\] with min < max"),
        ({"cells": (15, 0)}, r"cells\[1\]: expected"),
        ({"gap_near_mm": 12.0}, r"rig\.gap_near_mm: expected less than gap_far_mm"),
        ({"start": "mseq"}, "start mseq: expected 2\\^N − 1 cells per side"),
    ):
        with pytest.raises(ValueError, match=message):
            workflow.design_mask(tmp_path / "out", **{**SMALL, **options})
        assert not (tmp_path / "out").exists()


SMALL_ARGV = [
    *("--pixel-pitch-mm", "0.3", "--sensor", "12,16", "--positions", "8"),
    *("--pitch-mm", "0.12", "--cells", "15,17", "--starts", "3", "--iterations", "20"),
    *("--moves", "8"),
]


def zcam(*argv: str, **kwargs) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "zcam", *argv], capture_output=True, text=True, timeout=600, **kwargs
    )


@pytest.fixture(scope="module")
def small_design(tmp_path_factory) -> Path:
    """`zcam design-mask` of the small rig, uninterrupted."""
    out = tmp_path_factory.mktemp("design") / "whole"
    result = zcam("design-mask", *SMALL_ARGV, "--out", str(out))
    assert result.returncode == 0, result.stderr
    return out


def read_report(folder: Path) -> dict:
    return json.loads((folder / "report.json").read_text())


def test_design_interrupted_at_a_progress_line_resumes_to_the_same_mask(small_design, tmp_path):
    out = tmp_path / "cut"
    process = subprocess.Popen(
        [sys.executable, "-m", "zcam", "design-mask", *SMALL_ARGV, "--out", str(out)],
        stderr=subprocess.PIPE,
        stdout=subprocess.DEVNULL,
        text=True,
    )
    for line in process.stderr:
        if "start 2/3" in line:
            process.send_signal(signal.SIGINT)
            break
    process.stderr.read()
    assert process.wait(timeout=120) == 130
    assert not out.exists()
    assert (tmp_path / ".cut.design" / "checkpoint.npz").is_file()
    refused = zcam("design-mask", *SMALL_ARGV, "--out", str(out))
    assert refused.returncode == 2 and "--resume continues it" in refused.stderr
    other = zcam("design-mask", *SMALL_ARGV, "--seed", "5", "--out", str(out), "--resume")
    assert other.returncode == 2 and "other settings (seed)" in other.stderr
    resumed = zcam("design-mask", *SMALL_ARGV, "--out", str(out), "--resume")
    assert resumed.returncode == 0, resumed.stderr
    assert np.array_equal(np.load(out / "cells.npy"), np.load(small_design / "cells.npy"))
    whole, cut = read_report(small_design)["search"], read_report(out)["search"]
    strip = [{k: v for k, v in entry.items() if k != "seconds"} for entry in whole["history"]]
    assert [{k: v for k, v in e.items() if k != "seconds"} for e in cut["history"]] == strip
    assert not (tmp_path / ".cut.design").exists()


def test_outputs_agree_with_each_other_and_with_an_independent_cost(small_design):
    cells = np.load(small_design / "cells.npy")
    report = read_report(small_design)
    assert cells.shape == (15, 17) and set(np.unique(cells)) <= {0.0, 1.0}
    assert 0.4 <= cells.mean() <= 0.6
    assert np.array_equal(read_mask_image(small_design / "cells.png"), cells)
    # The cost of report.json, recomputed from recon.kernel and the analysis spectrum.
    grid = KernelGrid.for_grids(
        MeasurementGrid.from_stack(5.0, 10.0, 8, 0.3, (12, 16)),
        SceneGrid.for_measurement(
            MeasurementGrid.from_stack(5.0, 10.0, 8, 0.3, (12, 16)), 5.0, 10.0
        ),
    )
    spectrum = analysis.kernel_spectrum(
        kernel.cell_averages(Mask(cells, 0.12), grid, falloff=False), grid
    )
    fz = np.abs(spectrum.f_z_mm)[:, None, None]
    reach = 1.02 * np.abs(spectrum.f_x)[None, None, :] + 0.9 * np.abs(spectrum.f_y)[None, :, None]
    inside = (fz <= reach + 1e-9) & (spectrum.rho[None] <= spectrum.f_x[-1] + 1e-9)
    about = report["cost"]
    magnitude2 = spectrum.magnitude.astype(np.float64) ** 2
    terms = spectrum.column_weights / (
        magnitude2 / about["noise_sigma2"] + 1 / about["signal_power"]
    )
    assert report["design"]["cost"] == pytest.approx(terms[inside].sum(), rel=1e-5)
    assert report["design"]["worst_case_abs_k"] == pytest.approx(
        np.sqrt(magnitude2[inside].min()), rel=1e-4
    )
    comparison = report["comparison"]
    assert {"pinhole", "stereo", "mseq-2-8", "mura-101", "mura-13@0.12"} <= set(comparison)
    assert f"random-{cells.mean():.2f}" in comparison
    assert comparison["mseq-2-8"]["relative_to_mseq_2_8"] == 1.0
    search = report["search"]
    for start in range(3):
        steps = [
            e["step"] for e in search["history"] if e["phase"] == "gradient" and e["start"] == start
        ]
        assert steps == list(range(steps[0], steps[0] + len(steps))) and steps[-1] <= 20
    assert search["evaluations"] >= len(search["history"])


def test_svg_redraws_the_cells_at_physical_size(small_design):
    cells = np.load(small_design / "cells.npy")
    root = ET.parse(small_design / "mask.svg").getroot()
    assert (root.get("width"), root.get("height")) == ("2.04mm", "1.8mm")
    redrawn = np.zeros_like(cells)
    rects = root.findall("{http://www.w3.org/2000/svg}rect")[1:]  # after the white background
    for rect in rects:
        x, y, w, h = (float(rect.get(key)) for key in ("x", "y", "width", "height"))
        row = 15 - 1 - round(y / 0.12)  # y up: cell row 0 at the bottom
        redrawn[row, round(x / 0.12) : round((x + w) / 0.12)] = 1.0
        assert h == pytest.approx(0.12)
    assert np.array_equal(redrawn, cells)
    assert sum(float(r.get("width")) * float(r.get("height")) for r in rects) == pytest.approx(
        cells.sum() * 0.12**2
    )


def test_the_designed_mask_works_as_a_mask_everywhere(small_design, keep_figure):
    from zcam.config.profile import load_profile
    from zcam.config.sim import RenderSettings
    from zcam.sim.render import Renderer, SensorGeometry
    from zcam.sim.scenes import Scene

    cells = np.load(small_design / "cells.npy")
    profile = load_profile(small_design / "mask.toml")  # the snippet is a profile of its own
    mask = mask_from_settings(profile.mask)
    assert mask.pitch_mm == 0.12 and np.array_equal(mask.cells, cells)
    assert kernel.separable_terms(mask).rank == 2  # the kernel's fast path
    measurement = MeasurementGrid.from_stack(5.0, 10.0, 8, 0.3, (12, 16))
    result = analysis.analyze(
        profile=small_design / "mask.toml", measurement=measurement, cache_dir=False
    )
    assert result.results[mask.name].numbers["butterfly"]["energy_fraction"] >= 0.95
    # The renderer: a point on the axis casts the mask scaled by (z + D)/z, a pixel's mean being
    # the mask's mean over the pixel mapped onto the mask, over (z + D)².
    sensor = SensorGeometry((24, 24), 0.05)
    depth, gap = 20.0, 5.0
    frame = Renderer(mask, sensor, RenderSettings()).render(
        Scene(np.array([[0, 0, depth]]), np.ones(1)), gap
    )
    shrink = depth / (depth + gap)
    edges = (np.arange(25) - 12) * 0.05 * shrink
    expected = mask.cell_average(edges, edges) / (depth + gap) ** 2
    assert np.allclose(frame, expected, rtol=1e-6, atol=1e-9 * expected.max())
    for name in ("cost.png", "spectrum.png", "mtf.png"):
        keep_figure(small_design / name, f"design-mask-{name}")


def test_command_line_refuses_bad_input_in_one_line(tmp_path):
    for argv, words in (
        (["--open-area", "0.7,0.3"], "open_area: expected [min, max] with min < max"),
        (["--cells", "15,x"], "argument --cells: expected two numbers"),
        (["--min-feature-mm", "0.05"], "min_feature_mm: expected a whole number of cells"),
    ):
        result = zcam("design-mask", *SMALL_ARGV, *argv, "--out", str(tmp_path / "out"))
        assert result.returncode == 2, result.stderr
        assert words in result.stderr and len(result.stderr.strip().splitlines()) == 1, (
            result.stderr
        )
        assert not (tmp_path / "out").exists()
    (tmp_path / "file").write_text("x")
    result = zcam("design-mask", *SMALL_ARGV, "--out", str(tmp_path / "file"))
    assert result.returncode == 2 and "expected a folder, got a file" in result.stderr


# The Fig. 5 geometry: 64 gaps 5–10 mm, 114 × 171 pixels of 0.0768 mm, 255 × 255 cells of
# 0.03 mm (mseq-2-8's extent), open area 40–60 %: the settings' defaults. The suite runs the
# fast separable design with seed 0 and 4 of the default 8 starts (its 4th start reaches
# 0.73 × mseq-2-8's cost; benchmarks/design_mask.py runs the default design).
FIG5_STARTS = 4
CENTRES_MM = np.linspace([-2.0, 2.0, 5.0], [4.0, -4.0, 10.0], 5)


@pytest.fixture(scope="module")
def fig5_design(tmp_path_factory) -> workflow.MaskDesign:
    out = tmp_path_factory.mktemp("fig5") / "design"
    return workflow.design_mask(out, starts=FIG5_STARTS, moves=10)


@pytest.mark.slow
def test_fig5_design_costs_a_quarter_less_than_mseq_2_8_and_less_than_every_library_mask(
    fig5_design,
):
    report = fig5_design.report
    design, comparison = report["design"], report["comparison"]
    assert report["settings"]["cells"] == [255, 255] and report["settings"]["pitch_mm"] == 0.03
    assert 0.4 <= design["open_area"] <= 0.6
    assert design["cost"] <= 0.75 * comparison["mseq-2-8"]["cost"]
    for name, entry in comparison.items():
        assert design["cost"] < entry["cost"], name
    assert design["worst_case_abs_k"] >= comparison["mseq-2-8"]["worst_case_abs_k"]
    assert {"pinhole", "stereo", "mseq-2-8", "mura-101", "mura-241@0.03"} <= set(comparison)


@pytest.mark.slow
def test_fig5_design_localizes_every_ball_as_mseq_2_8_does(fig5_design):
    from zcam.config.profile import load_profile
    from zcam.config.sim import RenderSettings
    from zcam.recon.evaluate import locate_points
    from zcam.recon.grids import inverse_gaps_mm
    from zcam.recon.reconstruct import StackGeometry, build_problem, solve_problem
    from zcam.sim.render import Renderer, SensorGeometry
    from zcam.sim.scenes import spheres

    mask = mask_from_settings(load_profile(fig5_design.folder / "mask.toml").mask)
    gaps = inverse_gaps_mm(5.0, 10.0, 64)
    renderer = Renderer(mask, SensorGeometry((114, 171), 0.0768), RenderSettings())
    frames = np.stack([renderer.render(spheres(CENTRES_MM, 0.2, lattice_mm=0.04), g) for g in gaps])
    sigma = frames.max() / 10 ** (71.95 / 20)
    frames += np.random.default_rng(0).normal(0.0, sigma, frames.shape)
    problem = build_problem(
        frames.astype(np.float32),
        StackGeometry.ideal(gaps, 0.0768),
        mask,
        depth_near_mm=5.0,
        depth_far_mm=10.0,
        scene_margin=0,
    )
    volume = solve_problem(problem, solver="fista", lambda_rel=0.003, iterations=50).volume
    for k, report in enumerate(locate_points(volume, problem.scene, CENTRES_MM)):
        assert report.within(lateral_voxels=1, axial_voxels=2), (k, report)


@pytest.mark.slow
@pytest.mark.e2e
def test_zcam_demo_runs_with_the_designed_mask(fig5_design, tmp_path):
    out = tmp_path / "demo"
    result = zcam(
        "-q", "demo", "--quick", "--mask", str(fig5_design.folder / "mask.toml"), "--out", str(out)
    )
    assert result.returncode == 0, result.stderr
    summary = json.loads((out / "demo.json").read_text())
    assert summary["mask"] == "cells.png"
    scene = (out / "profiles" / "scene.toml").read_text()
    assert 'kind = "file"' in scene and str(fig5_design.folder / "cells.png") in scene
    for ball in summary["balls"]:
        dz, dy, dx = ball["offset_voxels"]
        assert ball["found"] and abs(dy) <= 1.5 and abs(dx) <= 1.5 and abs(dz) <= 2, ball


def test_demo_refuses_a_mask_it_cannot_use_before_any_work(tmp_path):
    (tmp_path / "notes.txt").write_text("not an image")
    for argv, words in (
        (["--mask", str(tmp_path / "absent.png")], "--mask"),
        (["--mask", str(tmp_path / "notes.txt")], "cannot read as an image"),
        (["--mask-pitch-mm", "0.03"], "--mask-pitch-mm: expected --mask FILE with it"),
    ):
        result = zcam("demo", "--quick", *argv, "--out", str(tmp_path / "demo"))
        assert result.returncode == 2 and words in result.stderr, result.stderr
        assert len(result.stderr.strip().splitlines()) == 1
        assert not (tmp_path / "demo").exists()


def test_a_grey_general_design_through_the_api(tmp_path):
    result = workflow.design_mask(
        tmp_path / "grey", **SMALL, structure="general", levels="grey", starts=1, iterations=10
    )
    cells = result.cells
    assert cells.shape == (15, 17) and 0 <= cells.min() and cells.max() <= 1
    assert not np.all((cells == 0) | (cells == 1))  # grey: no binarization
    assert np.allclose(
        read_mask_image(tmp_path / "grey" / "cells.png"), cells / cells.max(), atol=1e-4
    )
    search = result.report["search"]
    assert search["moves"] == 0 and result.report["design"]["cost"] < search["start_cost"]
