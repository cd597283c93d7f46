"""Calibration pieces against independent references: templates vs the mask's own box means
and finite differences, the model fits vs known coefficients, the record's JSON round trip."""

from __future__ import annotations

import numpy as np
import pytest

from zcam.calib.errors import CalibrationError
from zcam.calib.models import fit_drift, fit_scale, fit_scale_two_depths
from zcam.calib.preprocess import preprocess_stack
from zcam.calib.record import ideal_calibration
from zcam.calib.register import coarse_shift, refine, track
from zcam.calib.template import DiffractionTemplates, Template
from zcam.config.errors import InputError, ZcamError
from zcam.recon.masks import mask_from_name
from zcam.rig.cli import _failure_line
from zcam.rig.errors import ExitCode, RigError, exit_code

MASK = mask_from_name("mseq-2-5", 0.1)


def test_template_equals_the_masks_pixel_means_and_its_derivatives_are_exact():
    shape, pitch, scale, drift = (70, 90), 0.05, 1.083, (2.7, -4.2)
    template = Template.from_mask(MASK, shape, pitch)
    x = (np.arange(shape[1] + 1) - shape[1] / 2 - drift[0]) * pitch / scale
    y = (np.arange(shape[0] + 1) - shape[0] / 2 - drift[1]) * pitch / scale
    # Mean transmission over each mapped pixel, times the pixel's area ratio 1/M².
    expected = MASK.cell_average(x, y) / scale**2
    np.testing.assert_allclose(template.render(scale, drift), expected, atol=1e-12)
    rendered = template.render_with_gradient(scale, drift)
    for name, delta in (("d_scale", (1e-7, 0, 0)), ("d_dx", (0, 1e-6, 0)), ("d_dy", (0, 0, 1e-6))):
        step = max(delta)
        plus = template.render(scale + delta[0], (drift[0] + delta[1], drift[1] + delta[2]))
        minus = template.render(scale - delta[0], (drift[0] - delta[1], drift[1] - delta[2]))
        numeric = (plus - minus) / (2 * step)
        analytic = getattr(rendered, name)
        assert np.max(np.abs(numeric - analytic)) <= 1e-4 * np.max(np.abs(analytic))


def test_a_window_renders_the_same_pixels_and_the_support_window_holds_the_whole_pattern():
    shape, pitch, scale, drift = (70, 90), 0.05, 1.083, (2.7, -4.2)
    template = Template.from_mask(MASK, shape, pitch)
    full = template.render_with_gradient(scale, drift)
    window = (slice(5, 61), slice(17, 80))
    part = template.render_with_gradient(scale, drift, window)
    for name in ("values", "d_scale", "d_dx", "d_dy"):
        np.testing.assert_allclose(getattr(part, name), getattr(full, name)[window], atol=1e-12)
    support = template.support_window(scale, drift)
    outside = np.ones(shape, bool)
    outside[support] = False
    assert outside.any()
    for name in ("values", "d_scale", "d_dx", "d_dy"):
        assert np.all(getattr(full, name)[outside] == 0)
    # The pattern (31 cells of 0.1 mm, ×1.083, over 0.05 mm pixels) spans 67.1 pixels a side.
    assert support[1].stop - support[1].start in (68, 69)


def test_tracking_and_refinement_recover_an_exact_template():
    template = Template.from_mask(MASK, (96, 96), 0.05)
    scale, drift = 1.0612, (3.37, -2.81)
    frame = 0.7 * template.render(scale, drift) + 0.05
    match = track(frame, template, 1.0609, (2.9, -2.2))
    assert match.drift_px == pytest.approx(drift, abs=0.3)
    fit = refine(frame, template, match.scale, match.drift_px)
    assert fit.converged and fit.scale == pytest.approx(scale, rel=1e-9)
    assert fit.drift_px == pytest.approx(drift, abs=1e-6)
    assert (fit.gain, fit.offset) == pytest.approx((0.7, 0.05), abs=1e-9)
    # Started with the pattern wholly off the sensor there is nothing to fit: not converged.
    assert not refine(frame, template, scale, (500.0, 0.0)).converged


def test_darks_showing_the_pattern_are_refused():
    template = Template.from_mask(MASK, (64, 64), 0.05)
    frames = np.stack([100 + 2000 * template.render(1.05 + 0.01 * k, (0, 0)) for k in range(3)])
    dark = np.full((1, 64, 64), 100.0) + np.random.default_rng(0).normal(0, 2, (1, 64, 64))
    assert preprocess_stack(frames, dark).frames.shape == (3, 64, 64)
    with pytest.raises(ValueError, match="darks: expected dark frames"):
        preprocess_stack(frames, frames[:1])


def test_coarse_shift_finds_an_integer_displacement():
    template = Template.from_mask(MASK, (96, 96), 0.05).render(1.05, (0.0, 0.0))
    moved = Template.from_mask(MASK, (96, 96), 0.05).render(1.05, (7.0, -5.0))
    (dx, dy), peak = coarse_shift(moved, template)
    assert (dx, dy) == pytest.approx((7.0, -5.0), abs=0.3)
    assert peak > 0.5


def test_scale_fits_recover_the_gap_mapping_and_the_depth():
    stage = np.linspace(4.0, 9.0, 9)
    d0, gain, depth = 0.4, 0.998, 120.0
    scale = 1 + (d0 + gain * stage) / depth
    usable = np.ones(stage.size, bool)
    model = fit_scale(stage, scale, usable, depth)
    assert (model.gap_at_stage_zero_mm, model.gap_per_stage_mm) == pytest.approx((d0, gain))
    second = 1 + (d0 + gain * stage) / (depth + 40.0)
    joint = fit_scale_two_depths((stage, scale, usable), (stage, second, usable), 100.0, 140.0)
    assert joint.source_depth_mm == pytest.approx(depth, rel=1e-9)
    assert joint.gap_at_stage_zero_mm == pytest.approx(d0, rel=1e-6)


def test_a_physically_impossible_fit_is_a_calibration_failure_not_bad_input():
    # Two stacks whose scales only a source behind the mask explains (exact data of z_s = −60
    # mm, the second 100 mm farther): valid input, an impossible fit, exit 1 and not 2.
    stage, usable = np.linspace(0.0, 5.0, 8), np.ones(8, bool)
    first = 1 + (5.0 + stage) / -60.0
    second = 1 + (5.0 + stage) / 40.0
    with pytest.raises(CalibrationError, match="non-physical depth") as fit:
        fit_scale_two_depths((stage, first, usable), (stage, second, usable), 50.0, 150.0)
    templates = DiffractionTemplates(MASK, 100.0, 5e-4, (40, 40), 0.05)
    with pytest.raises(CalibrationError, match="at or behind the mask") as template:
        templates.for_scale(0.97)
    for error in (fit.value, template.value):
        assert isinstance(error, ZcamError) and not isinstance(error, InputError | RigError)
        assert exit_code(error) is ExitCode.FAILURE
        assert _failure_line(error).startswith("CalibrationError: ")


def test_every_error_zcam_raises_on_purpose_has_one_root():
    import zcam

    assert zcam.ZcamError is ZcamError and zcam.CalibrationError is CalibrationError
    for kind in (zcam.InputError, zcam.RigError, zcam.AcquisitionStopped, CalibrationError):
        assert issubclass(kind, zcam.ZcamError)
    assert issubclass(zcam.InputError, ValueError) and issubclass(zcam.RigError, RuntimeError)
    assert exit_code(InputError("x")) is ExitCode.INPUT


def test_drift_fit_is_robust_and_recovers_the_lead_screw_term():
    stage = np.linspace(4.0, 9.0, 25)
    model = fit_scale(stage, 1 + stage / 100, np.ones(25, bool), 100.0)
    gaps = model.gap_mm_at(stage)
    truth = np.stack(
        [0.5 + 2 * gaps - 0.1 * gaps**2 + 0.3 * np.sin(2 * np.pi * stage / 0.8), -gaps], axis=1
    )
    observed = truth.copy()
    observed[7] += (5.0, -5.0)  # one outlier frame
    usable = np.ones(25, bool)
    drift = fit_drift(gaps, stage, observed, usable, model, degree=2, lead_mm=0.8)
    keep = np.arange(25) != 7
    np.testing.assert_allclose(drift.drift_px_at(gaps)[keep], truth[keep], atol=1e-3)


def test_record_round_trip(tmp_path):
    stage = np.array([1.0, 2.0, 3.0, 4.0])
    cal = ideal_calibration(stage, 5 + stage, 0.01, (20, 30), 100.0, {"run": "x"})
    cal.flags[2] = ["no_psf"]
    cal.write(tmp_path / "calibration.json")
    back = type(cal).read(tmp_path / "calibration.json")
    np.testing.assert_array_equal(back.gaps_mm, cal.gaps_mm)
    np.testing.assert_array_equal(back.scale, 1 + (5 + stage) / 100)
    assert back.flags == cal.flags and back.frame_shape == (20, 30)
    assert back.gap_mm_at(2.5) == pytest.approx(7.5)
    with pytest.raises(ValueError, match="schema_version"):
        data = cal.to_dict() | {"schema_version": 99}
        type(cal).from_dict(data)
