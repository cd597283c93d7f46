"""The figures of a volume folder: `projections.png` and `slices.png`, in millimetres.

Both show the Cartesian density t on its (z, y, x) axes in mm, on one intensity scale per
figure (0 to `vmax`, default the volume's maximum; a common `vmax` compares volumes), with a
colourbar, and x and y at equal aspect. Where the true points are known
(the demo's simulated scene), they are marked as open circles: in a projection all of them, in
a slice or a slab only those within it (a slice: within `TRUTH_SLICE_VOXELS` voxels of its
plane), so a circle never marks a point the panel cannot show.

- projections.png: maximum-intensity projections along z (x–y), y (x–z) and x (y–z).
- slices.png: the three orthogonal slices through the brightest voxel, then a gallery of
  contiguous depth slabs that together cover every plane, each panel the maximum over its slab
  and titled with the slab's depth range, so every object shows in one panel of the gallery.
- comparison.png (a sweep's folder): the three projections of every volume of the sweep, one
  row each, all on one intensity scale (the largest value of any of them).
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
from pathlib import Path
from typing import Any

import numpy as np

AxesMm = tuple[np.ndarray, np.ndarray, np.ndarray]
GALLERY_DEPTHS = 12
GALLERY_COLUMNS = 6
TRUTH_SLICE_VOXELS = 2.0
"""A true point is marked on a slice when it lies within this many voxels of the slice plane."""
COLOURMAP = "magma"
_VIEWS = {
    # view: (axis collapsed or sliced, horizontal axis, vertical axis)
    "xy": (0, 2, 1),
    "xz": (1, 2, 0),
    "yz": (2, 1, 0),
}
_NAMES = ("z", "y", "x")
MARGINS_IN = (0.75, 1.15, 0.6, 0.8)
"""Left, right (the colourbar's room), bottom and top (the title's) margins of every figure."""
COLOURBAR_LABEL = "density t (a.u.)"


def _edges(values: np.ndarray) -> tuple[float, float]:
    """The outer pixel edges of a uniform axis of pixel centres."""
    half = float(values[1] - values[0]) / 2 if values.size > 1 else 0.5
    return float(values[0]) - half, float(values[-1]) + half


def _extent(axes_mm: AxesMm, horizontal: int, vertical: int) -> tuple[float, float, float, float]:
    return (*_edges(axes_mm[horizontal]), *_edges(axes_mm[vertical]))


def _panel(
    axis: Any,
    image: np.ndarray,
    axes_mm: AxesMm,
    view: str,
    vmax: float,
    truth_mm: np.ndarray | None,
) -> Any:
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
    if truth_mm is not None and len(truth_mm):
        columns = {"x": 0, "y": 1, "z": 2}
        axis.scatter(
            truth_mm[:, columns[_NAMES[horizontal]]],
            truth_mm[:, columns[_NAMES[vertical]]],
            s=60,
            facecolors="none",
            edgecolors="cyan",
            linewidths=1.0,
            label="truth",
        )
    return shown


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


def _colourbar(figure: Any, shown: Any, share: float) -> None:
    """The colourbar in the right margin, `share` of the panels' height, centred on them."""
    width, height = figure.get_size_inches()
    _, _, bottom, top = MARGINS_IN
    panels = 1 - (bottom + top) / height
    axis = figure.add_axes(
        (
            (width - 0.85) / width,
            bottom / height + panels * (1 - share) / 2,
            0.15 / width,
            panels * share,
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


def write_projections(
    path: Path,
    volume: np.ndarray,
    axes_mm: AxesMm,
    title: str,
    *,
    truth_mm: np.ndarray | None = None,
    vmax: float | None = None,
) -> None:
    """Maximum-intensity projections of a (z, y, x) volume, with a colourbar, in one PNG."""
    from matplotlib.figure import Figure

    scale = _scale(volume, vmax)
    figure = Figure(figsize=(15, 4.8))
    grid = _grid(figure, 1, 3, wspace=0.25, hspace=0.0)
    for k, view in enumerate(_VIEWS):
        axis = figure.add_subplot(grid[0, k])
        collapsed = _VIEWS[view][0]
        shown = _panel(axis, volume.max(axis=collapsed), axes_mm, view, scale, truth_mm)
        axis.set_title(f"maximum over {_NAMES[collapsed]}")
    _colourbar(figure, shown, 0.9)
    _title(figure, title)
    figure.savefig(path, dpi=110)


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
    """Orthogonal slices through the brightest voxel, then the maxima of contiguous depth slabs."""
    from matplotlib.figure import Figure

    scale = _scale(volume, vmax)
    peak, slabs = slice_positions(volume, depths)
    rows = 1 + -(-len(slabs) // GALLERY_COLUMNS)
    figure = Figure(figsize=(3.0 * GALLERY_COLUMNS, 3.0 * rows))
    grid = _grid(figure, rows, GALLERY_COLUMNS, wspace=0.3, hspace=0.45)
    for k, view in enumerate(_VIEWS):
        axis = figure.add_subplot(grid[0, 2 * k : 2 * k + 2])
        sliced = _VIEWS[view][0]
        image = np.take(volume, peak[sliced], axis=sliced)
        position = float(axes_mm[sliced][peak[sliced]])
        reach = TRUTH_SLICE_VOXELS * _pitch(axes_mm[sliced])
        near = _truth_within(truth_mm, sliced, position - reach, position + reach)
        shown = _panel(axis, image, axes_mm, view, scale, near)
        axis.set_title(f"{_NAMES[sliced]} = {position:.3f} mm (brightest voxel)")
    half = _pitch(axes_mm[0]) / 2
    for n, slab in enumerate(slabs):
        axis = figure.add_subplot(grid[1 + n // GALLERY_COLUMNS, n % GALLERY_COLUMNS])
        near_mm, far_mm = float(axes_mm[0][slab[0]]), float(axes_mm[0][slab[-1]])
        inside = _truth_within(truth_mm, 0, near_mm - half, far_mm + half)
        _panel(axis, volume[slab[0] : slab[-1] + 1].max(axis=0), axes_mm, "xy", scale, inside)
        label = (
            f"max over z {near_mm:.2f}–{far_mm:.2f} mm"
            if len(slab) > 1
            else f"z = {near_mm:.2f} mm"
        )
        axis.set_title(label, fontsize=9)
    _colourbar(figure, shown, 0.6)
    _title(figure, title)
    figure.savefig(path, dpi=90)


def max_projections(volume: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The maximum-intensity projections of a (z, y, x) volume, in the order of `_VIEWS`."""
    first, second, third = (volume.max(axis=_VIEWS[view][0]) for view in _VIEWS)
    return first, second, third


ComparisonRow = tuple[str, tuple[np.ndarray, np.ndarray, np.ndarray], AxesMm]


def comparison_figure(rows: list[ComparisonRow]) -> Any:
    """One row of projections per (title, `max_projections`, axes in mm), on one scale."""
    from matplotlib.figure import Figure

    scale = max((float(image.max()) for _, images, _ in rows for image in images), default=0.0)
    scale = scale if scale > 0 else 1.0
    figure = Figure(figsize=(15, 0.6 + 3.4 * len(rows)))
    grid = _grid(figure, len(rows), 3, wspace=0.25, hspace=0.35)
    for row, (title, images, axes_mm) in enumerate(rows):
        for k, (view, image) in enumerate(zip(_VIEWS, images, strict=True)):
            axis = figure.add_subplot(grid[row, k])
            shown = _panel(axis, image, axes_mm, view, scale, None)
            axis.set_title(f"{title}: maximum over {_NAMES[_VIEWS[view][0]]}", fontsize=9)
    _colourbar(figure, shown, 0.6)
    _title(figure, "one intensity scale across the sweep")
    return figure


def write_comparison(path: Path, rows: list[ComparisonRow]) -> None:
    """`comparison_figure(rows)` as a PNG."""
    comparison_figure(rows).savefig(path, dpi=90)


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
    figure.savefig(path, dpi=90)
