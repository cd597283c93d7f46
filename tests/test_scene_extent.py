"""The scene's lateral extent (DESIGN.md §3 "Scene extent"), checked against the simulator.

The default field ("auto") holds every point whose shadow covers the measurement's centre at
every gap and depth; "full" holds every point whose shadow reaches the measurement at some gap.
Both rules are checked here by rendering a point at the field's edge, and one just beyond it,
with the physical renderer (`zcam.sim.render`, the Cartesian forward model, which knows nothing
of the reparameterized grids) on a sensor row twenty times finer than the rig's pixels, and
measuring where its shadow ends.
"""

from __future__ import annotations

import numpy as np
import pytest

from zcam.config.recon import ReconSettings
from zcam.recon.grids import inverse_gaps_mm
from zcam.recon.masks import mask_from_name
from zcam.recon.reconstruct import StackGeometry, plan_problem
from zcam.sim.render import Renderer, SensorGeometry
from zcam.sim.scenes import Scene

PITCH_MM = 0.05
SENSOR = (48, 64)
DEPTHS_MM = (10.0, 25.0)
FINE = 20
"""Sub-pixels of the rendering row per rig pixel."""


@pytest.fixture(scope="module")
def mask():
    return mask_from_name("mseq-2-5", 0.08)


def _plan(mask, margin):
    geometry = StackGeometry.ideal(inverse_gaps_mm(5.0, 10.0, 12), PITCH_MM)
    return plan_problem(
        geometry,
        SENSOR,
        mask,
        depth_near_mm=DEPTHS_MM[0],
        depth_far_mm=DEPTHS_MM[1],
        scene_margin=margin,
    )


def _shadow_span_mm(mask, x_tilde, depth_mm, gap_mm):
    """(first, last) sensor position p (mm, along x) lit by a point at x̃, y = 0, rendered on
    a row of pixels `FINE` times finer than the rig's, wide enough for the whole shadow."""
    columns = FINE * 4 * SENSOR[1]
    renderer = Renderer(mask, SensorGeometry((1, columns), PITCH_MM / FINE))
    point = np.array([[x_tilde * depth_mm, 0.0, depth_mm]])
    row = renderer.render(Scene(point, np.ones(1)), gap_mm)[0]
    lit = np.nonzero(row > 1e-6 * row.max())[0]
    centres_mm = (np.arange(columns) - (columns - 1) / 2) * PITCH_MM / FINE
    return float(centres_mm[lit[0]]), float(centres_mm[lit[-1]])


def test_the_default_field_is_auto():
    assert ReconSettings().scene_margin == "auto"


def test_an_auto_field_edge_point_lights_the_measurement_centre_at_the_far_gap(mask):
    """The outermost scene column of "auto": at the farthest gap and depth (its smallest
    shadow) the shadow still reaches the sensor's centre; two voxels farther out it does not."""
    plan = _plan(mask, "auto")
    measurement, scene = plan.measurement, plan.scene
    assert scene.shape[2] > measurement.shape[2]  # this geometry widens the scene
    edge = scene.x_tilde_x.stop - measurement.p_tilde_x.centre
    pitch = measurement.p_tilde_x.step
    far_gap, far_depth = float(measurement.gaps_mm.max()), DEPTHS_MM[1]
    # The point at x̃ > 0 casts its shadow to p < 0 (the image is inverted): its near edge is
    # its largest p.
    _, reach_mm = _shadow_span_mm(mask, edge, far_depth, far_gap)
    assert reach_mm >= -PITCH_MM / FINE, reach_mm
    _, beyond_mm = _shadow_span_mm(mask, edge + 2 * pitch, far_depth, far_gap)
    assert beyond_mm < -PITCH_MM / 2, beyond_mm


def test_a_full_field_edge_point_reaches_the_measurement_only_at_the_near_gap(mask):
    """The outermost scene column of "full": at the nearest gap and depth its shadow ends
    within a voxel of the measurement's outermost sample; at the farthest gap it misses the
    measurement altogether."""
    plan = _plan(mask, "full")
    measurement, scene = plan.measurement, plan.scene
    edge, last, pitch = scene.x_tilde_x.stop, measurement.p_tilde_x.stop, scene.x_tilde_x.step
    near_gap, far_gap = float(measurement.gaps_mm.min()), float(measurement.gaps_mm.max())
    _, reach_mm = _shadow_span_mm(mask, edge, DEPTHS_MM[0], near_gap)
    # In p̃ = −p/D the shadow's near edge is −reach/D; the measurement ends at `last`.
    assert abs(-reach_mm / near_gap - last) <= pitch + PITCH_MM / FINE / near_gap, reach_mm
    _, far_reach_mm = _shadow_span_mm(mask, edge, DEPTHS_MM[0], far_gap)
    assert -far_reach_mm / far_gap > last + pitch, far_reach_mm


def test_the_fields_nest_between_the_measurement_and_full(mask):
    shapes = {margin: _plan(mask, margin).scene.shape for margin in (0, "auto", "full")}
    assert shapes[0][1:] == SENSOR
    assert all(a < b for a, b in zip(shapes[0][1:], shapes["auto"][1:], strict=True))
    assert all(a < b for a, b in zip(shapes["auto"][1:], shapes["full"][1:], strict=True))


def test_the_help_offers_the_full_field_with_its_cost(capsys):
    from zcam.rig.cli import main as zcam

    with pytest.raises(SystemExit):
        zcam(["reconstruct", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "--scene-margin auto|full|N" in text
    assert "full: every point whose shadow falls on the sensor at some gap" in text
    assert "508×569, about 6×" in text
