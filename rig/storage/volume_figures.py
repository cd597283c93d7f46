"""The figures of a volume folder: `projections.png` and `slices.png`, in millimetres.

Both show the Cartesian density t on its (z, y, x) axes in mm, with a colourbar, and x and y at
equal aspect. Where the true points are known (a simulated scene), they are marked as open cyan
circles, named in a legend ("true position"): in a projection all of them, in a slice or a slab
only those within it (a slice: within `TRUTH_SLICE_VOXELS` voxels of its plane), so a circle
never marks a point the panel cannot show.

Region shown. A volume's field can be far wider than what is in it (`--scene-margin full`
reaches 40 mm across for balls within 9 mm), so the panels show the lateral region that holds
signal (`signal_region`): the box around every pixel of the x–y projection at or above
`SIGNAL_FRACTION` of its peak and every true point, widened by `SIGNAL_PAD` of its size a side
(at least `SIGNAL_PAD_MIN_MM`), within the volume; all depths. A line under the title states the
region shown and the volume's full extent.

- projections.png: maximum-intensity projections along z (x–y), y (x–z) and x (y–z), on one
  scale, 0 to `vmax` (default the volume's maximum; a common `vmax` compares volumes).
- slices.png: the three orthogonal slices through the brightest voxel on that scale (the
  colourbar's), then a gallery of contiguous depth slabs that together cover every plane, each
  panel the maximum over its slab on its own scale, 0 to the slab's peak, which its title
  gives as a percentage of the colourbar's top: a slab of dim balls shows them as clearly as
  the slab of the brightest (one scale for all, the near slabs' denser balls left the rest
  black), and the percentage says how dim they are.
- comparison.png (a sweep's folder): the three projections of every volume of the sweep, one
  row each, all on one intensity scale (the largest value of any of them); each row's title
  gives its peak as a percentage of that scale, and a note says that a row of a few per cent
  looks black on it (Tikhonov's solution is smooth, spread over many voxels, and at a large λ
  shrunk towards zero: its peak can be a few per cent of FISTA's sparse one), and that its own
  projections.png shows it on its own scale.
- lambda.png (a volume whose λ was chosen, `lambda_rel = "auto"`): the curve the rule chose
  from, on log axes: the misfit ‖A t − i‖² along the λ path with the discrepancy target, or
  GCV, and the chosen λ (`recon.regularization_choice`).

Their layouts are fixed in inches (`MARGINS_IN`, the colourbar in the right margin): matplotlib's
constrained layout measured every tick label before drawing, which took two thirds of the time
of the figures (1.6 s of a volume's 2.1 s at the paper's size, 3.3 s of a sweep's comparison).
matplotlib is imported only when a figure is drawn, and never changes the caller's backend.
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

AxesMm = tuple[np.ndarray, np.ndarray, np.ndarray]
Region = tuple[slice, slice]
"""(rows, columns): the lateral part of a volume a figure shows."""
GALLERY_DEPTHS = 12
GALLERY_COLUMNS = 6
TRUTH_SLICE_VOXELS = 2.0
"""A true point is marked on a slice when it lies within this many voxels of the slice plane."""
COLOURMAP = "magma"
PROJECTIONS_DPI = 110
GALLERY_DPI = 90
"""The resolution of slices.png and comparison.png."""
_VIEWS = {
    # view: (axis collapsed or sliced, horizontal axis, vertical axis)
    "xy": (0, 2, 1),
    "xz": (1, 2, 0),
    "yz": (2, 1, 0),
}
_NAMES = ("z", "y", "x")
MARGINS_IN = (0.75, 1.5, 0.6, 0.95)
"""Left, right (the colourbar's room, its ticks and label), bottom and top (the title's and the
note's) margins of every figure."""
COLOURBAR_LABEL = "density t (a.u.)"
COLOURBAR_FROM_RIGHT_IN = 1.3
"""Where the colourbar starts, from the figure's right edge: its ticks and label fit after it."""
SIGNAL_FRACTION = 0.05
SIGNAL_PAD = 0.15
SIGNAL_PAD_MIN_MM = 0.5
DIM_ROW_FRACTION = 0.1
"""A comparison row whose peak is under this fraction of the common scale looks black."""
TRUTH_LABEL = "true position"
TRUTH_STYLE = {"s": 60, "facecolors": "none", "edgecolors": "cyan", "linewidths": 1.0}


def _edges(values: np.ndarray) -> tuple[float, float]:
    """The outer pixel edges of a uniform axis of pixel centres."""
    half = float(values[1] - values[0]) / 2 if values.size > 1 else 0.5
    return float(values[0]) - half, float(values[-1]) + half


def _extent(axes_mm: AxesMm, horizontal: int, vertical: int) -> tuple[float, float, float, float]:
    return (*_edges(axes_mm[horizontal]), *_edges(axes_mm[vertical]))


def _span(
    axis_mm: np.ndarray, values: np.ndarray, truth: np.ndarray | None, pad_min_mm: float
) -> slice:
    """The index range along one axis that holds `values` (indices) and the `truth`
    coordinates (mm), widened by `SIGNAL_PAD` of its size a side (at least `pad_min_mm`)."""
    points = [axis_mm[values.min()], axis_mm[values.max()]] if values.size else []
    if truth is not None and truth.size:
        points += [float(truth.min()), float(truth.max())]
    if not points:
        return slice(0, axis_mm.size)
    low, high = min(points), max(points)
    pad = max(SIGNAL_PAD * (high - low), pad_min_mm)
    first = int(np.searchsorted(axis_mm, low - pad, side="left"))
    last = int(np.searchsorted(axis_mm, high + pad, side="right"))
    return slice(max(first - 1, 0), min(last + 1, axis_mm.size))


def signal_region(
    projection_xy: np.ndarray, axes_mm: AxesMm, truth_mm: np.ndarray | None = None
) -> Region:
    """The (rows, columns) of the x–y projection that hold its signal: every pixel at or above
    `SIGNAL_FRACTION` of its peak and every true point, widened (see the module docstring)."""
    peak = float(projection_xy.max()) if projection_xy.size else 0.0
    rows, cols = np.nonzero(projection_xy >= SIGNAL_FRACTION * peak) if peak > 0 else ([], [])
    truth_y = None if truth_mm is None else truth_mm[:, 1]
    truth_x = None if truth_mm is None else truth_mm[:, 0]
    return (
        _span(axes_mm[1], np.asarray(rows, dtype=int), truth_y, SIGNAL_PAD_MIN_MM),
        _span(axes_mm[2], np.asarray(cols, dtype=int), truth_x, SIGNAL_PAD_MIN_MM),
    )


def _crop(volume: np.ndarray, axes_mm: AxesMm, region: Region) -> tuple[np.ndarray, AxesMm]:
    rows, cols = region
    return volume[:, rows, cols], (axes_mm[0], axes_mm[1][rows], axes_mm[2][cols])


def _range_text(values: np.ndarray) -> str:
    low, high = _edges(values)
    return f"{low:.1f}…{high:.1f}"


def _region_note(full_mm: AxesMm, shown_mm: AxesMm) -> str:
    """The line under the title: the region shown and the volume's full extent."""
    full = (
        f"x {_range_text(full_mm[2])}, y {_range_text(full_mm[1])}, z {_range_text(full_mm[0])} mm"
    )
    if all(a.size == b.size for a, b in zip(full_mm, shown_mm, strict=True)):
        return f"the whole volume: {full}"
    return (
        f"shown: x {_range_text(shown_mm[2])}, y {_range_text(shown_mm[1])} mm, the signal "
        f"(≥ {SIGNAL_FRACTION:.0%} of the peak), of the whole volume: {full}"
    )


def _percent(fraction: float) -> str:
    """A fraction as a percentage: whole numbers from 10 %, two significant digits below."""
    value = 100 * fraction
    return f"{value:.0f} %" if value >= 10 else f"{value:.2g} %"


def _note(figure: Any, text: str) -> None:
    """A line (or two) under the title, in the top margin."""
    figure.text(
        0.5, 1 - 0.36 / figure.get_size_inches()[1], text, ha="center", va="top", fontsize=8.5
    )


def _truth_legend(figure: Any, marks: Any) -> None:
    """The legend of the truth circles, at the top right, when a panel drew some."""
    if marks is not None:
        figure.legend(
            [marks],
            [TRUTH_LABEL],
            loc="upper right",
            bbox_to_anchor=(1 - 0.1 / figure.get_size_inches()[0], 1.0),
            fontsize=9,
            frameon=False,
        )


def _panel(
    axis: Any,
    image: np.ndarray,
    axes_mm: AxesMm,
    view: str,
    vmax: float,
    truth_mm: np.ndarray | None,
) -> tuple[Any, Any]:
    """Draw one panel; return its image and its truth circles (None when it has none)."""
    _, horizontal, vertical = _VIEWS[view]
    shown = axis.imshow(
        image,
        extent=_extent(axes_mm, horizontal, vertical),
        origin="lower",
        aspect="equal" if view == "xy" else "auto",
        cmap=COLOURMAP,
        vmin=0.0,
        vmax=vmax,
        interpolation="nearest",
    )
    if view != "xy":
        axis.invert_yaxis()  # depth grows downwards, away from the mask
    axis.set_xlabel(f"{_NAMES[horizontal]} (mm)")
    axis.set_ylabel(f"{_NAMES[vertical]} (mm)")
    marks = None
    if truth_mm is not None and len(truth_mm):
        columns = {"x": 0, "y": 1, "z": 2}
        marks = axis.scatter(
            truth_mm[:, columns[_NAMES[horizontal]]],
            truth_mm[:, columns[_NAMES[vertical]]],
            label=TRUTH_LABEL,
            **TRUTH_STYLE,
        )
    return shown, marks


def _grid(figure: Any, rows: int, columns: int, *, wspace: float, hspace: float) -> Any:
    """A rows × columns GridSpec inside `MARGINS_IN`; spaces as fractions of a panel's size."""
    width, height = figure.get_size_inches()
    left, right, bottom, top = MARGINS_IN
    return figure.add_gridspec(
        rows,
        columns,
        left=left / width,
        right=1 - right / width,
        bottom=bottom / height,
        top=1 - top / height,
        wspace=wspace,
        hspace=hspace,
    )


def _colourbar(figure: Any, shown: Any, share: float, beside: Any | None = None) -> None:
    """The colourbar in the right margin: `share` of the height of the panel `beside` (a row's
    axes), or of all the panels, centred on it."""
    width, height = figure.get_size_inches()
    _, _, bottom, top = MARGINS_IN
    if beside is None:
        low, span = bottom / height, 1 - (bottom + top) / height
    else:
        box = beside.get_position()
        low, span = box.y0, box.height
    axis = figure.add_axes(
        (
            (width - COLOURBAR_FROM_RIGHT_IN) / width,
            low + span * (1 - share) / 2,
            0.15 / width,
            span * share,
        )
    )
    figure.colorbar(shown, cax=axis, label=COLOURBAR_LABEL)


def _title(figure: Any, title: str) -> None:
    """The figure's title, a fixed distance below its top edge (inside `MARGINS_IN`)."""
    figure.suptitle(title, y=1 - 0.15 / figure.get_size_inches()[1], va="top")


def _scale(volume: np.ndarray, vmax: float | None) -> float:
    peak = float(np.max(volume)) if volume.size else 0.0
    return vmax if vmax is not None else (peak if peak > 0 else 1.0)


def slice_positions(volume: np.ndarray, depths: int) -> tuple[tuple[int, ...], list[range]]:
    """The brightest voxel's (z, y, x) index, and up to `depths` contiguous slabs of z planes
    that cover every plane once, in order, their sizes differing by at most one."""
    peak = tuple(int(i) for i in np.unravel_index(int(np.argmax(volume)), volume.shape))
    count = min(depths, volume.shape[0])
    bounds = np.linspace(0, volume.shape[0], count + 1).round().astype(int)
    return peak, [range(int(a), int(b)) for a, b in itertools.pairwise(bounds)]


def _truth_within(
    truth_mm: np.ndarray | None, axis: int, low_mm: float, high_mm: float
) -> np.ndarray | None:
    """The true points whose coordinate along volume axis `axis` (0 z, 1 y, 2 x) lies in
    [low_mm, high_mm]."""
    if truth_mm is None:
        return None
    coordinate = truth_mm[:, 2 - axis]
    return truth_mm[(coordinate >= low_mm) & (coordinate <= high_mm)]


def _pitch(values: np.ndarray) -> float:
    return float(values[1] - values[0]) if values.size > 1 else 0.0


def _shown(
    volume: np.ndarray, axes_mm: AxesMm, truth_mm: np.ndarray | None
) -> tuple[np.ndarray, np.ndarray, AxesMm, Region, str]:
    """The part of the volume a figure shows (`signal_region`), its x–y projection, its axes,
    its region, and the note that says so."""
    projection_xy = volume.max(axis=0)
    region = signal_region(projection_xy, axes_mm, truth_mm)
    shown, shown_mm = _crop(volume, axes_mm, region)
    return shown, projection_xy[region], shown_mm, region, _region_note(axes_mm, shown_mm)


def projections_figure(
    volume: np.ndarray,
    axes_mm: AxesMm,
    title: str,
    *,
    truth_mm: np.ndarray | None = None,
    vmax: float | None = None,
) -> Any:
    """Maximum-intensity projections of a (z, y, x) volume over the region holding signal,
    with a colourbar (the figure of `write_projections`)."""
    from matplotlib.figure import Figure

    scale = _scale(volume, vmax)
    shown, projection_xy, shown_mm, _, note = _shown(volume, axes_mm, truth_mm)
    figure = Figure(figsize=(15, 4.8))
    grid = _grid(figure, 1, 3, wspace=0.25, hspace=0.0)
    legend = None
    for k, view in enumerate(_VIEWS):
        axis = figure.add_subplot(grid[0, k])
        collapsed = _VIEWS[view][0]
        projection = projection_xy if view == "xy" else shown.max(axis=collapsed)
        image, marks = _panel(axis, projection, shown_mm, view, scale, truth_mm)
        legend = legend or marks
        axis.set_title(f"maximum over {_NAMES[collapsed]}")
    _colourbar(figure, image, 0.9)
    _title(figure, title)
    _note(figure, note)
    _truth_legend(figure, legend)
    return figure


def write_projections(
    path: Path,
    volume: np.ndarray,
    axes_mm: AxesMm,
    title: str,
    *,
    truth_mm: np.ndarray | None = None,
    vmax: float | None = None,
) -> None:
    """`projections_figure` as a PNG."""
    projections_figure(volume, axes_mm, title, truth_mm=truth_mm, vmax=vmax).savefig(
        path, dpi=PROJECTIONS_DPI
    )


def slices_figure(
    volume: np.ndarray,
    axes_mm: AxesMm,
    title: str,
    *,
    truth_mm: np.ndarray | None = None,
    vmax: float | None = None,
    depths: int = GALLERY_DEPTHS,
) -> Any:
    """Orthogonal slices through the brightest voxel, then the maxima of contiguous depth
    slabs, each on its own scale (see the module docstring), over the region holding signal
    (the figure of `write_slices`)."""
    from matplotlib.figure import Figure

    scale = _scale(volume, vmax)
    peak, slabs = slice_positions(volume, depths)
    shown, _, shown_mm, region, note = _shown(volume, axes_mm, truth_mm)
    # The brightest voxel is in the region (its column of the x–y projection is the peak).
    local = (peak[0], peak[1] - region[0].start, peak[2] - region[1].start)
    rows = 1 + -(-len(slabs) // GALLERY_COLUMNS)
    figure = Figure(figsize=(3.0 * GALLERY_COLUMNS, 3.0 * rows))
    grid = _grid(figure, rows, GALLERY_COLUMNS, wspace=0.3, hspace=0.45)
    legend = None
    for k, view in enumerate(_VIEWS):
        axis = figure.add_subplot(grid[0, 2 * k : 2 * k + 2])
        sliced = _VIEWS[view][0]
        image = np.take(shown, local[sliced], axis=sliced)
        position = float(axes_mm[sliced][peak[sliced]])
        reach = TRUTH_SLICE_VOXELS * _pitch(axes_mm[sliced])
        near = _truth_within(truth_mm, sliced, position - reach, position + reach)
        shown_image, marks = _panel(axis, image, shown_mm, view, scale, near)
        legend = legend or marks
        top_row = axis
        axis.set_title(f"{_NAMES[sliced]} = {position:.3f} mm (brightest voxel)")
    half = _pitch(axes_mm[0]) / 2
    for n, slab in enumerate(slabs):
        axis = figure.add_subplot(grid[1 + n // GALLERY_COLUMNS, n % GALLERY_COLUMNS])
        near_mm, far_mm = float(axes_mm[0][slab[0]]), float(axes_mm[0][slab[-1]])
        inside = _truth_within(truth_mm, 0, near_mm - half, far_mm + half)
        image = shown[slab[0] : slab[-1] + 1].max(axis=0)
        slab_peak = float(image.max())
        _, marks = _panel(
            axis, image, shown_mm, "xy", slab_peak if slab_peak > 0 else scale, inside
        )
        legend = legend or marks
        # The gallery's panels share their axes: the labels and tick labels go on its left
        # column and on the last panel of each column.
        if n % GALLERY_COLUMNS:
            axis.set_ylabel("")
            axis.tick_params(labelleft=False)
        if n + GALLERY_COLUMNS < len(slabs):
            axis.set_xlabel("")
            axis.tick_params(labelbottom=False)
        depths_text = (
            f"z {near_mm:.2f}–{far_mm:.2f} mm" if len(slab) > 1 else f"z = {near_mm:.2f} mm"
        )
        axis.set_title(f"{depths_text}, peak {_percent(slab_peak / scale)}", fontsize=9)
    _colourbar(figure, shown_image, 1.0, beside=top_row)
    _title(figure, title)
    _note(
        figure,
        f"{note}\nbelow: each depth slab's maximum, 0 to its own peak (% of the colourbar's top)",
    )
    _truth_legend(figure, legend)
    return figure


def write_slices(
    path: Path,
    volume: np.ndarray,
    axes_mm: AxesMm,
    title: str,
    *,
    truth_mm: np.ndarray | None = None,
    vmax: float | None = None,
    depths: int = GALLERY_DEPTHS,
) -> None:
    """`slices_figure` as a PNG."""
    figure = slices_figure(volume, axes_mm, title, truth_mm=truth_mm, vmax=vmax, depths=depths)
    figure.savefig(path, dpi=GALLERY_DPI)


def max_projections(volume: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The maximum-intensity projections of a (z, y, x) volume, in the order of `_VIEWS`."""
    first, second, third = (volume.max(axis=_VIEWS[view][0]) for view in _VIEWS)
    return first, second, third


Projections = tuple[np.ndarray, np.ndarray, np.ndarray]
ComparisonRow = tuple[str, Projections, AxesMm] | tuple[str, Projections, AxesMm, np.ndarray | None]
"""(title, `max_projections`, axes in mm[, true points (K, 3) as (x, y, z) mm])."""


def _axes_key(axes_mm: AxesMm) -> tuple[tuple[int, float, float], ...]:
    return tuple((a.size, float(a[0]), float(a[-1])) for a in axes_mm)


def _comparison_regions(rows: Sequence[ComparisonRow]) -> list[Region]:
    """Each row's `signal_region`, the union over the rows on the same axes (a sweep of one
    run's settings), so that they show the same field."""
    regions = []
    for _, images, axes_mm, *truth in rows:
        regions.append(signal_region(images[0], axes_mm, truth[0] if truth else None))
    union: dict[tuple[tuple[int, float, float], ...], Region] = {}
    for row, region in zip(rows, regions, strict=True):
        key = _axes_key(row[2])
        if key in union:
            old = union[key]
            region = (
                slice(min(old[0].start, region[0].start), max(old[0].stop, region[0].stop)),
                slice(min(old[1].start, region[1].start), max(old[1].stop, region[1].stop)),
            )
        union[key] = region
    return [union[_axes_key(row[2])] for row in rows]


def comparison_figure(rows: Sequence[ComparisonRow]) -> Any:
    """One row of projections per `ComparisonRow`, on one scale, over the region holding
    signal; each row's title gives its peak as a percentage of the scale."""
    from matplotlib.figure import Figure

    peaks = [max(float(image.max()) for image in row[1]) for row in rows]
    scale = max(peaks, default=0.0)
    scale = scale if scale > 0 else 1.0
    figure = Figure(figsize=(15, 0.9 + 3.4 * len(rows)))
    grid = _grid(figure, len(rows), 3, wspace=0.25, hspace=0.35)
    legend, notes = None, set()
    regions = _comparison_regions(rows)
    for row, ((title, images, axes_mm, *truth), region, peak) in enumerate(
        zip(rows, regions, peaks, strict=True)
    ):
        ys, xs = region
        cropped = (images[0][ys, xs], images[1][:, xs], images[2][:, ys])
        shown_mm = (axes_mm[0], axes_mm[1][ys], axes_mm[2][xs])
        notes.add(_region_note(axes_mm, shown_mm))
        share = f"peak {_percent(peak / scale)}"
        if peak < DIM_ROW_FRACTION * scale:
            share += ", black at this scale"
        for k, (view, image) in enumerate(zip(_VIEWS, cropped, strict=True)):
            axis = figure.add_subplot(grid[row, k])
            shown, marks = _panel(axis, image, shown_mm, view, scale, truth[0] if truth else None)
            legend = legend or marks
            label = f"{title} ({share}): " if k == 0 else ""
            axis.set_title(f"{label}maximum over {_NAMES[_VIEWS[view][0]]}", fontsize=9)
    _colourbar(figure, shown, 0.6)
    _title(figure, "one intensity scale across the sweep")
    region_text = notes.pop() if len(notes) == 1 else "each row the region holding its signal"
    _note(
        figure,
        "0 to the largest value of any volume; each row's peak is a % of it, and a row of a few %"
        f" looks black here (its own projections.png has its own scale)\n{region_text}",
    )
    _truth_legend(figure, legend)
    return figure


def write_comparison(path: Path, rows: Sequence[ComparisonRow]) -> None:
    """`comparison_figure(rows)` as a PNG."""
    comparison_figure(rows).savefig(path, dpi=GALLERY_DPI)


def write_lambda_choice(path: Path, choice: dict[str, Any], title: str) -> None:
    """The λ rule's curve (a summary's `lambda_choice`) as a PNG: misfit and target, or GCV."""
    from matplotlib.figure import Figure

    curve = choice["curve"]
    lambdas = curve["lambda_rel"]
    figure = Figure(figsize=(6.4, 4.4))
    axis = figure.add_subplot(_grid(figure, 1, 1, wspace=0.0, hspace=0.0)[0, 0])
    if choice["rule"] == "gcv":
        axis.loglog(lambdas, curve["gcv"], "o-", label="GCV = m·ρ/(m − df)²")
        axis.set_ylabel("GCV")
    else:
        axis.loglog(lambdas, curve["residual_sq"], "o-", label="misfit ρ = ‖A t − i‖²")
        axis.axhline(choice["target_sq"], color="C1", ls="--", label="target τ²δ²")
        if choice.get("noise_energy"):
            axis.axhline(choice["noise_energy"], color="C2", ls=":", label="noise energy")
        axis.set_ylabel("misfit ρ")
    axis.axvline(choice["lambda_rel"], color="C3", label=f"chosen λ_rel {choice['lambda_rel']:.3g}")
    axis.set_xlabel("λ_rel")
    axis.legend(fontsize=8)
    _title(figure, f"{title}: λ by {choice['rule']}")
    figure.savefig(path, dpi=GALLERY_DPI)
