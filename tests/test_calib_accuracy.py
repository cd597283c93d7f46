"""Calibration accuracy against the simulator's truth (issue 5 acceptance).

Stacks are rendered with the simulator's renderer (sim.render: exact pixel means of the mask
scaled about the sensor centre, content shifted by the drift) for an on-axis point source at a
known depth, with a known gap mapping D = D0 + g·s and a known drift (polynomial in the gap plus
a lead-screw term). Noise is drawn here: Poisson shot noise on a full well of 20 000 e⁻ and 5 e⁻
read noise (72 dB dynamic range), 16-bit conversion. Each test prints a table of the results
against the truth and asserts the issue's bounds.
"""

from __future__ import annotations

import numpy as np
import pytest

from zcam.calib.record import PointSourceStack, calibrate
from zcam.config.sim import RenderSettings
from zcam.recon.masks import mask_from_name
from zcam.sim.render import Renderer, SensorGeometry
from zcam.sim.scenes import point_source

SHAPE = (512, 512)
PIXEL_PITCH_MM = 0.02
MASK = mask_from_name("mseq-2-8", 0.03)
DEPTH_MM = 100.0
SECOND_DEPTH_MM = 150.0
D0_MM, GAIN = 0.35, 1.0015  # true gap at stage zero, true gap per stage mm
LEAD_MM = 1.0
FULL_WELL_E, READ_NOISE_E, ADU_PER_E, OFFSET_ADU = 20_000.0, 5.0, 2.0, 100.0
SATURATION_ADU = 65_535


def true_drift_px(gap_mm: np.ndarray, stage_mm: np.ndarray) -> np.ndarray:
    """Truth drift: up to ~20 px, a quadratic in the gap plus a 0.4 px lead-screw term."""
    t = (gap_mm - 7.5) / 2.5
    dx = 12.0 * t + 6.0 * t**2 + 0.4 * np.sin(2 * np.pi * stage_mm / LEAD_MM)
    dy = -8.0 + 10.0 * t**2 + 0.4 * np.cos(2 * np.pi * stage_mm / LEAD_MM)
    return np.stack([dx, dy], axis=1)


class Truth:
    def __init__(self, stage_mm: np.ndarray, depth_mm: float) -> None:
        self.stage_mm = stage_mm
        self.depth_mm = depth_mm
        self.gaps_mm = D0_MM + GAIN * stage_mm
        self.scale = (depth_mm + self.gaps_mm) / depth_mm
        self.drift_px = true_drift_px(self.gaps_mm, stage_mm)


def render_clean(truth: Truth, options: RenderSettings) -> np.ndarray:
    renderer = Renderer(MASK, SensorGeometry(SHAPE, PIXEL_PITCH_MM), options)
    scene = point_source(truth.depth_mm)
    frames = [
        renderer.render(scene, float(gap), tuple(drift))
        for gap, drift in zip(truth.gaps_mm, truth.drift_px, strict=True)
    ]
    return np.array(frames, dtype=np.float64)


def expose(clean: np.ndarray, seed: int, peak_fraction: float = 0.8, level=None) -> np.ndarray:
    """Electrons (open cell at `peak_fraction` of full well), shot + read noise, to ADU.

    `level` is the irradiance of an open cell (default: the 99.9th percentile of `clean`).
    """
    rng = np.random.default_rng(seed)
    level = np.percentile(clean, 99.9) if level is None else level
    electrons = clean / level * peak_fraction * FULL_WELL_E
    noisy = rng.poisson(np.clip(electrons, 0, None)) + rng.normal(0, READ_NOISE_E, clean.shape)
    noisy = np.minimum(noisy, FULL_WELL_E)
    return np.clip(np.round(OFFSET_ADU + ADU_PER_E * noisy), 0, SATURATION_ADU).astype(np.uint16)


def stack_for(truth: Truth, frames: np.ndarray, depth_mm: float) -> PointSourceStack:
    nominal = truth.stage_mm  # the nominal mapping: the stage reads the gap
    return PointSourceStack(frames, truth.stage_mm, nominal, depth_mm, None, SATURATION_ADU)


def report(title: str, truth: Truth, cal) -> dict[str, float]:
    usable = cal.usable
    scale_err = cal.scale[usable] / truth.scale[usable] - 1
    drift_err = cal.drift_px[usable] - truth.drift_px[usable]
    gap_err = cal.gaps_mm / truth.gaps_mm - 1
    figures = {
        "scale rel. RMS": float(np.sqrt(np.mean(scale_err**2))),
        "drift RMS px": float(np.sqrt(np.mean(drift_err**2))),
        "gap max rel.": float(np.max(np.abs(gap_err))),
        "z_s rel.": float(cal.scale_model.source_depth_mm / truth.depth_mm - 1),
        "D0 error mm": float(cal.scale_model.gap_at_stage_zero_mm - D0_MM),
        "g rel.": float(cal.scale_model.gap_per_stage_mm / GAIN - 1),
    }
    print(f"\n{title}: {usable.sum()} of {usable.size} frames used; flags {cal.flags}")
    print(f"{'k':>3} {'scale':>12} {'true':>12} {'dx':>9} {'true':>9} {'dy':>9} {'true':>9}")
    for k in range(usable.size):
        print(
            f"{k:3d} {cal.scale[k]:12.8f} {truth.scale[k]:12.8f} {cal.drift_px[k, 0]:9.4f} "
            f"{truth.drift_px[k, 0]:9.4f} {cal.drift_px[k, 1]:9.4f} {truth.drift_px[k, 1]:9.4f}"
        )
    for name, value in figures.items():
        print(f"  {name:16s} {value: .3e}")
    return figures


@pytest.fixture(scope="module")
def geometric():
    truth = Truth(np.linspace(4.7, 9.6, 16), DEPTH_MM)
    clean = render_clean(truth, RenderSettings(falloff=True))
    return truth, clean


def test_scale_drift_and_gap_with_the_source_depth_given(geometric):
    truth, clean = geometric
    stack = stack_for(truth, expose(clean, seed=1), DEPTH_MM)
    assert np.ptp(truth.scale) / truth.scale.min() >= 0.02
    assert np.max(np.abs(truth.drift_px)) > 15
    cal = calibrate(stack, MASK, PIXEL_PITCH_MM, lead_mm=LEAD_MM)
    figures = report("geometric, z_s given", truth, cal)
    assert cal.usable.all()
    assert figures["scale rel. RMS"] <= 2e-5
    assert figures["drift RMS px"] <= 0.005
    assert figures["gap max rel."] <= 1e-3
    # The models: the drift model reproduces the truth between the frames too.
    gaps = np.linspace(truth.gaps_mm.min(), truth.gaps_mm.max(), 7)
    model_err = cal.drift_px_at(gaps) - true_drift_px(gaps, (gaps - D0_MM) / GAIN)
    assert np.sqrt(np.mean(model_err**2)) <= 0.02
    assert np.allclose(cal.gap_mm_at(truth.stage_mm), truth.gaps_mm, rtol=1e-3)


def test_bad_frames_are_flagged_and_the_models_fit_the_rest(geometric):
    truth, clean = geometric
    frames = expose(clean, seed=2)
    saturated, source_off = 4, 11
    frames[saturated] = expose(clean[saturated : saturated + 1], seed=3, peak_fraction=30.0)[0]
    frames[source_off] = expose(np.zeros_like(clean[:1]), seed=4, level=1.0)[0]
    cal = calibrate(stack_for(truth, frames, DEPTH_MM), MASK, PIXEL_PITCH_MM, lead_mm=LEAD_MM)
    figures = report("bad frames (4 saturated, 11 source off)", truth, cal)
    flagged = {k for k, flags in enumerate(cal.flags) if flags}
    assert flagged == {saturated, source_off}
    assert "saturated" in cal.flags[saturated] and "no_psf" in cal.flags[source_off]
    assert figures["scale rel. RMS"] <= 2e-5 and figures["drift RMS px"] <= 0.005
    # The flagged frames take the models' values for their gaps.
    assert cal.gaps_mm[source_off] == pytest.approx(truth.gaps_mm[source_off], rel=1e-3)


def test_source_depth_from_two_depths(geometric):
    truth, clean = geometric
    second_truth = Truth(np.linspace(4.7, 9.6, 8), SECOND_DEPTH_MM)
    second_clean = render_clean(second_truth, RenderSettings(falloff=True))
    # The depths given are 5 % off; only their difference (50 mm) is known exactly.
    start = 0.95 * DEPTH_MM
    first = stack_for(truth, expose(clean, seed=5), start)
    second = stack_for(second_truth, expose(second_clean, seed=6), start + 50.0)
    cal = calibrate(first, MASK, PIXEL_PITCH_MM, second=second, lead_mm=LEAD_MM)
    figures = report("two source depths (z_s fitted)", truth, cal)
    assert cal.scale_model.depth_fitted
    assert abs(figures["z_s rel."]) <= 5e-3
    assert figures["gap max rel."] <= 1e-3


@pytest.mark.slow
def test_scale_and_drift_with_diffraction_at_550_nm():
    truth = Truth(np.linspace(4.7, 9.6, 6), DEPTH_MM)
    options = RenderSettings(falloff=True, diffraction=True, wavelength_mm=550e-6)
    clean = render_clean(truth, options)
    stack = stack_for(truth, expose(clean, seed=7), DEPTH_MM)
    cal = calibrate(stack, MASK, PIXEL_PITCH_MM, wavelength_mm=550e-6, drift_degree=1)
    figures = report("diffraction at 550 nm", truth, cal)
    assert cal.usable.all()
    assert figures["scale rel. RMS"] <= 2e-4
    assert figures["drift RMS px"] <= 0.02
