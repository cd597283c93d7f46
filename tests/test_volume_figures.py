"""What the volume figures show (rig/storage/volume_figures.py), checked on the drawn pixels and
the artists: the region holding signal with the full extent stated, every ball visible in the
depth gallery, the truth named, nothing clipped at the figure's edges, dim sweep rows noted.

The volumes are made here: a wide, empty field with two balls of very different brightness at
known positions, so what each panel should show is known without zcam's numerics.
"""

from __future__ import annotations

import numpy as np
import pytest
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.text import Text

from zcam.rig.storage.volume_figures import (
    COLOURBAR_LABEL,
    GALLERY_DPI,
    PROJECTIONS_DPI,
    TRUTH_LABEL,
    comparison_figure,
    max_projections,
    projections_figure,
    slices_figure,
)

SHAPE = (24, 161, 201)
AXES_MM = (
    np.linspace(5.0, 10.0, SHAPE[0]),
    np.linspace(-20.0, 20.0, SHAPE[1]),
    np.linspace(-25.0, 25.0, SHAPE[2]),
)
BRIGHT_MM = np.array([-1.0, 1.5, 5.5])  # (x, y, z): a bright ball at a near depth
DIM_MM = np.array([2.0, -1.0, 9.5])  # a ball 2 % as bright, far away
DIM_SHARE = 0.02
PEAK = 5e4
"""The README example's densities reach this: five-digit colourbar ticks."""
TRUTH_MM = np.stack([BRIGHT_MM, DIM_MM])


def _index(point_mm):
    x, y, z = point_mm
    return tuple(int(np.argmin(np.abs(AXES_MM[k] - v))) for k, v in ((0, z), (1, y), (2, x)))


@pytest.fixture(scope="module")
def volume():
    out = np.zeros(SHAPE, dtype=np.float32)
    for point, value in ((BRIGHT_MM, PEAK), (DIM_MM, DIM_SHARE * PEAK)):
        z, y, x = _index(point)
        out[z - 1 : z + 2, y - 1 : y + 2, x - 1 : x + 2] = value
    return out


def _drawn(figure, dpi):
    """The figure drawn at `dpi`: its RGBA pixels (rows from the top) and its size in pixels."""
    figure.set_dpi(dpi)
    canvas = FigureCanvasAgg(figure)
    canvas.draw()
    return np.asarray(canvas.buffer_rgba())[..., :3] / 255.0, canvas.get_renderer()


def _pixel(axis, image, x_mm, y_mm):
    """The RGB the axes drew at data point (x_mm, y_mm)."""
    column, row = axis.transData.transform((x_mm, y_mm))
    return image[round(image.shape[0] - row), round(column)]


def _texts(figure):
    return [t for t in figure.findobj(Text) if t.get_visible() and t.get_text().strip()]


def _nothing_clipped(figure, renderer):
    """Every axes as drawn (tick labels, axis labels, titles; the colourbar's label) and every
    figure-level text and legend lies inside the figure."""
    width, height = figure.canvas.get_width_height()
    artists = [*figure.axes, *figure.texts, *figure.legends]
    for artist in artists:
        box = artist.get_tightbbox(renderer) if hasattr(artist, "get_tightbbox") else None
        box = box if box is not None else artist.get_window_extent(renderer)
        name = artist.get_text() if isinstance(artist, Text) else type(artist).__name__
        assert box.x0 >= -1 and box.y0 >= -1, (name, box)
        assert box.x1 <= width + 1 and box.y1 <= height + 1, (name, box, width, height)


def test_projections_show_the_region_with_signal_and_state_the_whole_extent(volume):
    figure = projections_figure(volume, AXES_MM, "t", truth_mm=TRUTH_MM)
    image, renderer = _drawn(figure, PROJECTIONS_DPI)
    xy = figure.axes[0]
    left, right = xy.get_xlim()
    bottom, top = xy.get_ylim()
    # Both balls (x −1…2, y −1…1.5) with room, and far less than the 50 × 40 mm field.
    assert -25.0 < left < -1.0 and 2.0 < right < 25.0 and right - left < 12.0
    assert -20.0 < bottom < -1.0 and 1.5 < top < 20.0
    texts = " ".join(t.get_text() for t in _texts(figure))
    assert "whole volume: x -25.1…25.1, y -20.1…20.1" in texts
    assert COLOURBAR_LABEL in texts and TRUTH_LABEL in texts
    # The bright ball is drawn bright where it is, and a circle marks it (the cyan ring).
    assert _pixel(xy, image, *BRIGHT_MM[:2]).mean() > 0.6
    _nothing_clipped(figure, renderer)


def test_the_gallery_shows_the_dim_ball_on_its_own_slabs_scale(volume):
    figure = slices_figure(volume, AXES_MM, "t", truth_mm=TRUTH_MM)
    image, renderer = _drawn(figure, GALLERY_DPI)
    gallery = figure.axes[3 : 3 + 12]
    depth = AXES_MM[0][_index(DIM_MM)[0]]
    titles = [axis.get_title() for axis in gallery]
    (slab,) = [
        axis
        for axis, title in zip(gallery, titles, strict=True)
        if float(title.split()[1].split("–")[0]) <= depth <= float(title.split()[1].split("–")[-1])
    ]
    assert slab.images[0].get_clim() == (0.0, pytest.approx(DIM_SHARE * PEAK))
    assert "peak 2 %" in slab.get_title()
    # Drawn at the top of the colourmap (magma's light end), not black as on one scale.
    assert _pixel(slab, image, *DIM_MM[:2]).mean() > 0.6
    texts = " ".join(t.get_text() for t in _texts(figure))
    assert "its own peak" in texts and TRUTH_LABEL in texts
    _nothing_clipped(figure, renderer)


def test_no_truth_no_legend(volume):
    figure = projections_figure(volume, AXES_MM, "t")
    assert TRUTH_LABEL not in " ".join(t.get_text() for t in _texts(figure))


def test_a_dim_comparison_row_says_it_looks_black_and_marks_the_truth(volume):
    rows = [
        ("fista", max_projections(volume), AXES_MM, TRUTH_MM),
        ("tikhonov", max_projections(volume * 0.01), AXES_MM, TRUTH_MM),
    ]
    figure = comparison_figure(rows)
    _, renderer = _drawn(figure, GALLERY_DPI)
    first, dim = figure.axes[0], figure.axes[3]
    assert "peak 100 %" in first.get_title() and "black at this scale" not in first.get_title()
    assert "peak 1 %, black at this scale" in dim.get_title()
    assert dim.images[0].get_clim() == first.images[0].get_clim()
    assert all(len(axis.collections) == 1 for axis in figure.axes[:6])  # the truth circles
    texts = " ".join(t.get_text() for t in _texts(figure))
    assert "looks black here" in texts and TRUTH_LABEL in texts
    _nothing_clipped(figure, renderer)


def test_a_simulated_runs_balls_are_its_truth_and_a_bench_run_has_none():
    import tomllib

    from zcam.config.camera import OpenCVCamera
    from zcam.config.profile import PROFILE_DIR, load_profile
    from zcam.rig.workflows.reconstruct import simulated_truth_mm

    bundled = tomllib.loads((PROFILE_DIR / "sim.toml").read_text(encoding="utf-8"))
    expected = np.asarray(bundled["sim"]["scene"]["centres_mm"])
    sim = load_profile("sim")
    np.testing.assert_array_equal(simulated_truth_mm(sim), expected)
    # Frames from a real camera are not renders of the profile's [sim.scene].
    bench = sim.model_copy(update={"camera": OpenCVCamera(source="frames/%03d.png")})
    assert simulated_truth_mm(bench) is None


def test_the_truth_travels_with_the_volume_folder(volume, tmp_path):
    from zcam.recon.grids import Axis, SceneGrid
    from zcam.rig.storage.volumes import Reconstruction, open_volume

    grid = SceneGrid(*(Axis(0.0, 0.1, n) for n in SHAPE))
    Reconstruction(volume, AXES_MM, volume, grid, {"title": "t"}, truth_mm=TRUTH_MM).write(
        tmp_path / "vol"
    )
    np.testing.assert_array_equal(open_volume(tmp_path / "vol").truth_mm, TRUTH_MM)
    Reconstruction(volume, AXES_MM, volume, grid, {"title": "t"}).write(tmp_path / "none")
    assert open_volume(tmp_path / "none").truth_mm is None
