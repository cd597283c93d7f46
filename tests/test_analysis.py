"""Resolution analysis at the paper's size (Hua et al. 2023, Fig. 3/4) and its building blocks.

The paper-size kernels come from a reference built here: cell averages of m(α/σ) with exact box
integrals in α (`Mask.box_integrals`) and 4-node Gauss–Legendre in σ, independent of
recon/kernel.py. Each mask's analysis runs once per module.
"""

import json
import subprocess
import sys

import numpy as np
import pytest
import scipy.ndimage

from zcam.recon import analysis
from zcam.recon.grids import Axis, KernelGrid, MeasurementGrid, SceneGrid
from zcam.recon.masks import Mask, mask_from_name

PAPER_MASKS = {"pinhole": None, "stereo": None, "mseq-2-4": 0.1, "mseq-2-8": None}


def reference_kernel(mask: Mask, grid: KernelGrid, nodes: int = 4) -> np.ndarray:
    unit, weights = np.polynomial.legendre.leggauss(nodes)
    area = grid.alpha_y.step * grid.alpha_x.step
    out = np.zeros(grid.shape, np.float32)
    for j, (lo, hi) in enumerate(zip(grid.sigma.edges[:-1], grid.sigma.edges[1:], strict=True)):
        for x, w in zip(unit, weights, strict=True):
            sigma = 0.5 * (lo + hi) + 0.5 * (hi - lo) * x
            boxes = mask.box_integrals(grid.alpha_x.edges / sigma, grid.alpha_y.edges / sigma)
            out[j] += (0.5 * w * sigma**2 / area) * boxes
    return out


@pytest.fixture(scope="module")
def paper_grid():
    measurement = MeasurementGrid.from_stack(5.0, 10.0, 64, 0.0768, (114, 171))
    scene = SceneGrid.for_measurement(measurement, 5.0, 10.0)
    return KernelGrid.for_grids(measurement, scene)


@pytest.fixture(scope="module")
def paper(paper_grid):
    results = {}
    for name, pitch in PAPER_MASKS.items():
        mask = mask_from_name(name, pitch)
        results[name] = analysis.analyze_kernel(
            mask, paper_grid, reference_kernel(mask, paper_grid)
        )
    return results


@pytest.mark.slow
@pytest.mark.parametrize("name", PAPER_MASKS)
def test_butterfly_holds_and_the_radon_slice_matches(paper, name):
    numbers = paper[name].numbers
    assert paper[name].grid.shape == (127, 227, 341)
    assert numbers["butterfly"]["energy_fraction"] >= 0.95
    assert numbers["radon"]["correlation_band_limited"] >= 0.8


ASYMPTOTIC = ["pinhole", "stereo", "mseq-2-4"]


@pytest.mark.slow
@pytest.mark.parametrize("name", ASYMPTOTIC)
def test_tail_slopes_of_the_continuous_kernel_match_the_theory(paper, name):
    # Fit ranges lie where cells and r_ℓ's corner deltas are resolved (recon.analysis.analysis_band);
    # the remaining offset towards 0 (≈ +0.15) is the 1/ln(ρ) correction of square cell edges.
    numbers = paper[name].numbers
    assert numbers["regime"] in ("asymptotic", "capped")
    assert numbers["analysis_sigma_mm"][1] == pytest.approx(
        -0.2 + 1 / 1260
    )  # the stack σ upper edge
    assert abs(numbers["lateral_slope"]["value"] + 2) <= 0.25
    assert abs(numbers["axial_slope"]["value"] + 1) <= 0.25


@pytest.mark.slow
def test_mseq_2_8_is_in_the_random_phase_regime(paper):
    # r_ℓ of mseq-2-8 has 16639 corner deltas over 2·R_c ≈ 10.9 mm (1532 per mm). Band-passed to
    # ν ∈ ρ·[0.2, 1.2] they add with random signs until ρΣ ≫ 1532 mm⁻¹, so ∫|r_ℓ ∗ h_ρ| ds grows as
    # √(ρΣ) and MTF(ρ) ∝ ρ^(−3/2); ρ⁻² needs ρ ≥ 20·1532/Σ and a reach ρ_hi·R_c ≈ 1.3e6, 330× the
    # budget (REACH_BUDGET). The analysis says so instead of fitting a range it cannot reach.
    mask = mask_from_name("mseq-2-8")
    band = paper["mseq-2-8"].band
    assert band.regime == "intermediate"
    need = analysis.RESOLVE * analysis.corner_density_per_mm(mask) / band.span_mm
    reach = analysis.LATERAL_RATIO * need * analysis.corner_radius_mm(mask)
    assert reach > 300 * analysis.REACH_BUDGET
    assert abs(paper["mseq-2-8"].numbers["lateral_slope"]["value"] + 1.5) <= 0.25


@pytest.mark.slow
def test_continuous_lateral_mtf_matches_the_fft_of_the_sampled_kernel(paper):
    # Same σ window (Hann over the stack's σ samples): the Fourier-slice evaluation and the FFT of
    # the reference kernel agree over ρ ∈ [ρ_Nyq/8, ρ_Nyq/3] (≤ 6 % measured; 12 % at ρ_Nyq/2, where
    # the hard-edged kernel aliases), once the α cell average (sinc) is
    # divided out of the FFT side. Stereo: its kernel lies well inside the α grid.
    result = paper["stereo"]
    spectrum, sigma = result.spectrum, result.grid.sigma
    band = analysis.AnalysisBand(sigma.start, sigma.stop, (1.0, 2.0), (1.0, 2.0), "asymptotic")
    rho = np.geomspace(spectrum.rho_nyquist / 8, spectrum.rho_nyquist / 3, 5)
    continuous = analysis.continuous_lateral_mtf(result.mask, band, rho)
    step = result.grid.alpha_x.step
    fy, fx = np.meshgrid(spectrum.f_y, spectrum.f_x, indexing="ij")
    box = np.abs(np.sinc(fy * step) * np.sinc(fx * step))
    corrected = analysis.Spectrum(
        (spectrum.magnitude / box[None]).astype(np.float32),
        spectrum.f_z_mm,
        spectrum.f_y,
        spectrum.f_x,
        spectrum.full_x_length,
    )
    grid_rho, grid_mtf = analysis.lateral_mtf(corrected)
    sampled = np.interp(rho, grid_rho, grid_mtf)
    ratio = (sampled / sampled[0]) / (continuous / continuous[0])
    assert np.max(np.abs(ratio - 1)) < 0.08


def test_slope_fit_recovers_a_synthetic_power_law():
    f_z = np.fft.fftshift(np.fft.fftfreq(32, 0.01))
    f_y = np.fft.fftshift(np.fft.fftfreq(64, 0.01))
    f_x = np.fft.rfftfreq(64, 0.01)
    rho = np.hypot(f_y[:, None], f_x[None, :])
    magnitude = (np.exp(-np.abs(f_z))[:, None, None] / (1 + rho**2)[None]).astype(np.float32)
    spectrum = analysis.Spectrum(magnitude, f_z, f_y, f_x, 64)
    frequency, mtf = analysis.lateral_mtf(spectrum)
    fit = analysis.fit_tail_slope(frequency, mtf, 10.0, 30.0)
    assert fit.slope == pytest.approx(-2.0, abs=0.03)


def test_exact_laplacian_radon_matches_rotated_projections():
    mask = Mask(np.array([[1, 0, 1], [1, 1, 0], [0, 1, 1]], float), 0.1)
    psi = analysis.default_angles(12)
    smoothing = 0.02
    s_axis, exact = analysis.laplacian_radon(mask, psi, smoothing, step_mm=0.005)
    image, _ = analysis.mask_laplacian(mask, 0.005, smoothing)
    for row, angle in enumerate(psi):
        # Projection along the direction ⟂ e_ψ: rotate so e_ψ becomes the column axis, sum rows.
        rotated = scipy.ndimage.rotate(image, np.degrees(angle), reshape=False, order=1)
        projection = rotated.sum(axis=0) * 0.005
        s = (np.arange(image.shape[1]) - (image.shape[1] - 1) / 2) * 0.005
        reference = np.interp(s_axis.values, s, projection, left=0, right=0)
        assert analysis.correlation(exact[row], reference) > 0.98


def test_butterfly_fraction_counts_energy_outside_the_cone():
    f_z = np.linspace(-50, 50, 101)
    f_y = np.linspace(-10, 10, 41)[:-1]
    f_x = np.linspace(0, 10, 21)
    magnitude = np.zeros((101, 40, 21), np.float32)
    magnitude[50 + 30, 20, 10] = 1.0  # f_z = 30 at ρ = 5: inside only if R_m ≥ (30 − 1)/5.5
    magnitude[50 + 10, 20, 10] = 1.0  # f_z = 10 at ρ = 5: inside for R_m = 2
    spectrum = analysis.Spectrum(magnitude, f_z, f_y, f_x, 40)
    assert analysis.butterfly_fraction(spectrum, 2.0) == pytest.approx(0.5)
    assert analysis.butterfly_fraction(spectrum, 6.0) == pytest.approx(1.0)


def test_coverage_single_frame_is_bounded_by_one_plane_in_n():
    measurement = MeasurementGrid.from_stack(5.0, 10.0, 8, 0.0768, (20, 30))
    scene = SceneGrid.for_measurement(measurement, 5.0, 10.0)
    grid = KernelGrid.for_grids(measurement, scene)
    kernel = reference_kernel(mask_from_name("stereo"), grid, nodes=2)
    sets = analysis.frame_sets(8, 3)
    cover = analysis.spectrum_coverage(kernel, scene.shape[0], sets, 1e-3, lateral_stride=1)
    n_t = scene.shape[0]
    assert 0 < cover["single"] <= 1 / n_t
    assert cover["single"] <= cover["evenly_3"] <= 3 / n_t
    assert cover["evenly_3"] <= cover["full"] <= 1
    with pytest.raises(ValueError, match="planes: expected"):
        analysis.frame_sets(8, 9)


def test_axis_helpers_reject_bad_input():
    with pytest.raises(ValueError, match="fit range"):
        analysis.fit_tail_slope(np.arange(5.0), np.ones(5), 3.0, 1.0)
    with pytest.raises(ValueError, match="kernel: expected shape"):
        grid = KernelGrid(Axis(-0.4, 0.1, 3), Axis.centred(0.1, 4), Axis.centred(0.1, 4))
        analysis.kernel_spectrum(np.zeros((2, 2, 2), np.float32), grid)


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    """analyze() of two masks on a small stack, run in an empty working folder: (results,
    progress lines, the folder's contents afterwards)."""
    folder = tmp_path_factory.mktemp("cwd")
    measurement = MeasurementGrid.from_stack(5.0, 10.0, 12, 0.0768, (24, 32))
    scene = SceneGrid.for_measurement(measurement, 5.0, 10.0)
    messages = []
    with pytest.MonkeyPatch.context() as patch:
        patch.chdir(folder)
        results = analysis.analyze(
            ["stereo", mask_from_name("pinhole")],
            measurement=measurement,
            scene=scene,
            planes=3,
            cache_dir=False,
            progress=messages.append,
        )
    return results, messages, list(folder.iterdir())


@pytest.mark.slow
def test_analyze_computes_without_writing_and_write_matches_the_summary(small, tmp_path):
    results, messages, left = small
    assert left == []  # nothing written, not even a kernel cache
    assert [m.split(":")[0] for m in messages] == ["stereo", "pinhole"]
    assert list(results.results) == ["stereo", "pinhole"]
    assert isinstance(results.results["stereo"], analysis.MaskAnalysis)
    summary = results.summary
    assert summary["grid"] == {
        "measurement": [12, 24, 32],
        "scene": list(results.scene.shape),
        "kernel": [23, 47, 63],
    }
    stereo = summary["masks"]["stereo"]
    # The per-mask numbers are analyze_kernel's plus the closed-form bounds and the coverage.
    assert stereo["butterfly"] == results.results["stereo"].numbers["butterfly"]
    assert stereo["bounds"]["delta_p"]["value"] == pytest.approx(0.0768 / 10.0)
    assert stereo["coverage"]["fractions"] == results.coverage["stereo"]
    assert stereo["coverage"]["gaps_mm"]["full"] == pytest.approx(results.measurement.gaps_mm)
    out = results.write(tmp_path / "new" / "out")
    assert json.loads((out / "analysis.json").read_text()) == summary
    figures = ["coverage.png", *(f"{m}_fig{n}.png" for m in ("stereo", "pinhole") for n in (3, 4))]
    assert sorted(p.name for p in out.iterdir()) == sorted(["analysis.json", *figures])
    for name in figures:
        assert (out / name).read_bytes()[:4] == b"\x89PNG"


def test_analyze_takes_keywords_only_and_names_the_argument_it_refuses():
    measurement = MeasurementGrid.from_stack(5.0, 10.0, 4, 0.0768, (8, 8))
    with pytest.raises(TypeError):
        analysis.analyze(["pinhole"], measurement)
    with pytest.raises(ValueError, match="planes: expected 1 ≤ K ≤ 4"):
        analysis.analyze("pinhole", measurement=measurement, planes=5)
    with pytest.raises(ValueError, match="noise_floor"):
        analysis.analyze("pinhole", measurement=measurement, noise_floor=1.0)
    with pytest.raises(ValueError, match="'pinhole' given 2 times"):
        analysis.analyze(["pinhole", "pinhole"], measurement=measurement)
    with pytest.raises(ValueError, match="mask 'pinhole@abc'"):
        analysis.analyze("pinhole@abc", measurement=measurement)


@pytest.mark.slow
def test_write_removes_a_folder_it_created_when_a_figure_fails(small, tmp_path, mocker):
    results, _, _ = small
    mocker.patch("zcam.recon.analysis.figures.figure_4", side_effect=KeyboardInterrupt)
    with pytest.raises(KeyboardInterrupt):
        results.write(tmp_path / "new" / "out")
    assert not (tmp_path / "new" / "out").exists()
    (tmp_path / "kept").mkdir()
    with pytest.raises(KeyboardInterrupt):
        results.write(tmp_path / "kept")
    assert (tmp_path / "kept").is_dir()


def test_parse_mask_names_the_mask_by_its_text():
    mask = analysis.parse_mask("mseq-2-4@0.1")
    assert (mask.name, mask.pitch_mm, mask.shape) == ("mseq-2-4@0.1", 0.1, (15, 15))
    assert analysis.parse_mask("stereo").name == "stereo"
    for text in ("stereo@0", "stereo@nan", "stereo@x"):
        with pytest.raises(ValueError, match=f"mask {text!r}"):
            analysis.parse_mask(text)


def test_importing_the_analysis_and_its_figures_does_not_import_matplotlib():
    code = (
        "import sys\nimport zcam.recon.analysis, zcam.recon.analysis.figures\n"
        "print('matplotlib' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"
