"""The physical renderer: the Cartesian forward model of DESIGN.md §3 on a pixelated sensor.

    i(p, D) = ∫∫∫ t(x, z) · m(u) / (z + D)² dx dz,      u = (z·p + D·x) / (z + D)

Geometry: mask in the plane z = 0, scene at depth z > 0, sensor a gap D behind, lengths in mm.
Sensor pixel (row i, column j) of an (H, W) sensor of pitch Δp is centred at
p = ((j − (W−1)/2)·Δp, (i − (H−1)/2)·Δp), columns along +x, rows along +y. A pixel's value is
the MEAN irradiance over its area. Lateral drift δ = (δx, δy) in pixels shifts the image
content: the drifted frame is the ideal frame moved by +δ pixels (the sensor moved by −δ·Δp).

Point sources (points, balls, clouds) are exact: with s = z0/(z0 + D) the pixel rectangle maps
to the mask rectangle u = s·p + (1 − s)·x0 of area s²·Δp², so the pixel mean of m(u) is the
mask's integral over the mapped rectangle divided by that area. m is piecewise constant and the
rectangle separable, so that mean is A_y · m · A_xᵀ, where row i of A_y holds the fractions of
pixel row i's mapped interval that fall in each cell row (a few taps), A_x likewise for columns.
Points of one depth share s, so a depth layer is rendered at once, in two sparse products
(C loops, float64): for each distinct y0 (b) the column taps of its points are pooled into
B_b = Σ w_p·A_x(x0_p), equal cells summed (a ball's chord of lattice points spans a few cells
more than one point), then V_b = m · B_bᵀ, and the frame gains Σ_b A_y(b) · V_b. The roles of x
and y swap where that costs fewer operations. A layer touches only the pixels its mask shadow
covers and the mask cells those pixels see, and is split into pieces of a bounded number of
points so that its taps stay small. With obliquity each point is done alone and weighted per
pixel.

On a tilted sensor the gap at pixel centre p is D(p) = D + tan_x·p_x + tan_y·p_y, so s varies
per pixel: a pixel maps to the rectangle whose column edges are mapped with s at the pixel's own
row and whose row edges with s at its own column (the pixel-by-pixel integral; the quadrilateral
it really maps to differs by a skew of order tan·Δp). That is not separable, so the sensor is
cut into n × n tiles and, in each, the layer is the separable block with the column taps at the
tile's middle row and the row taps at its middle column (s per edge), to first order in each
row's and column's own magnification: a second set of column taps, for the row a quarter of
the tile off the middle, is pooled and contracted with the first, each row mixing the two by its
offset; a second set of row taps likewise adds each column's change. The products run in
float32. The first order is exact but where a mapped edge crosses a mask cell's edge between
the middle and a pixel's row or column; n is the fewest tiles that keep that shift under
`TILT_SHIFT_CELLS` of a cell, at most `tilt_slices`. Fall-off is applied as A²/((A + a)²(A + b)²)
for A + a + b = z0 + D(p) (a, b: the column and row parts), within 2ab/A² of 1/(z0 + D(p))²:
under 1e-6 at tilts of a few 1e-3.

A fronto-parallel textured plane at depth z is a 2D convolution: with q = −D·x/z,
i(p) = (z/D)² / (z + D)² ∫ t(−z·q/D) · m(s·(p − q)) dq. Both factors are cell-averaged exactly
on a grid `plane_supersample` times finer than the pixels, convolved by FFT and averaged back
onto the pixels. A tilted plane is cut into `tilt_slices` depth bands, each rendered at its mean
depth. Sensor tilt applies to point sources; planes use the gap at the sensor centre.

Options (config.sim.RenderSettings): fall-off 1/(z + D)²; obliquity cos⁴θ (for points the
angle of the ray from the point to the pixel centre, for planes the ray from the pixel centre to
the mask centre); diffraction (sim.diffraction: |U|² of the propagated mask replaces m); and
occlusion between planes: the mask is split into `occlusion_tiles`² sub-apertures and each
plane or point seen through a tile is attenuated by the nearer planes (opaque rectangles)
crossed on the ray from the tile's centre.
"""

from __future__ import annotations

import functools
import itertools
import math
from dataclasses import dataclass, field

import numpy as np
import scipy.fft
import scipy.sparse

from zcam.config.errors import InputError
from zcam.config.optics import SensorSettings
from zcam.config.sim import RenderSettings
from zcam.recon.masks import Mask
from zcam.sim.diffraction import diffracted_intensity, effective_distance_mm
from zcam.sim.scenes import Scene, TexturedPlane

_DIFFRACTION_BIN = math.log(1.005)
_CHUNK_ELEMENTS = 1 << 22
TILT_SHIFT_CELLS = 0.25
"""A tilted sensor's tiles keep the first-order mapping shift under this fraction of a cell."""


@dataclass(frozen=True)
class SensorGeometry:
    """An (H, W) sensor of square pixels of `pitch_mm`."""

    shape: tuple[int, int]
    pitch_mm: float

    @classmethod
    def from_settings(cls, settings: SensorSettings) -> SensorGeometry:
        return cls(settings.shape, settings.pixel_pitch_mm)

    def pixel_edges_mm(
        self, drift_px: tuple[float, float] = (0.0, 0.0)
    ) -> tuple[np.ndarray, np.ndarray]:
        """Physical pixel edges (x: W + 1 values, y: H + 1 values) for a drift in pixels."""
        rows, cols = self.shape
        x = (np.arange(cols + 1) - cols / 2 - drift_px[0]) * self.pitch_mm
        y = (np.arange(rows + 1) - rows / 2 - drift_px[1]) * self.pitch_mm
        return x, y


class Cumulative:
    """F(x, y) = ∫∫_{x'<x, y'<y} c for a piecewise-constant array of cells centred on the axis."""

    def __init__(
        self,
        cells: np.ndarray,
        pitch_mm: float | tuple[float, float],
        centre_mm: tuple[float, float] = (0.0, 0.0),
    ) -> None:
        pitch_x, pitch_y = pitch_mm if isinstance(pitch_mm, tuple) else (pitch_mm, pitch_mm)
        self.pitch_x, self.pitch_y = float(pitch_x), float(pitch_y)
        self.cells = np.asarray(cells, dtype=np.float64)
        self.shape = cells.shape
        self.centre_mm = centre_mm
        table = np.zeros((cells.shape[0] + 1, cells.shape[1] + 1))
        table[1:, 1:] = self.cells.cumsum(0).cumsum(1)
        self.table = table * self.pitch_x * self.pitch_y

    @property
    def half_extent_mm(self) -> tuple[float, float]:
        """Half-size of the cell array along (x, y)."""
        return (self.shape[1] * self.pitch_x / 2, self.shape[0] * self.pitch_y / 2)

    def _index(
        self, coord_mm: np.ndarray, pitch: float, n_cells: int, centre: float
    ) -> tuple[np.ndarray, np.ndarray]:
        position = np.clip((np.asarray(coord_mm) - centre) / pitch + n_cells / 2, 0, n_cells)
        left = np.minimum(np.floor(position).astype(np.int64), n_cells - 1)
        return left, position - left

    def tensor(self, x_mm: np.ndarray, y_mm: np.ndarray) -> np.ndarray:
        """F on the tensor grid of `y_mm` × `x_mm`, shape (len(y), len(x))."""
        iy, fy = self._index(y_mm, self.pitch_y, self.shape[0], self.centre_mm[1])
        ix, fx = self._index(x_mm, self.pitch_x, self.shape[1], self.centre_mm[0])
        rows = self.table[iy] * (1 - fy)[:, None] + self.table[iy + 1] * fy[:, None]
        return rows[:, ix] * (1 - fx) + rows[:, ix + 1] * fx

    def box_means(self, x_edges_mm: np.ndarray, y_edges_mm: np.ndarray) -> np.ndarray:
        """Mean over each rectangle between consecutive edges (either orientation)."""
        box = np.diff(np.diff(self.tensor(x_edges_mm, y_edges_mm), axis=0), axis=1)
        return box / np.outer(np.diff(y_edges_mm), np.diff(x_edges_mm))


@dataclass(frozen=True, eq=False)
class Aperture:
    """The (possibly diffracted) mask, or one tile of it, with the tile's centre (x, y) in mm."""

    cumulative: Cumulative
    centre_mm: tuple[float, float]

    @functools.cached_property
    def axes(self) -> tuple[CellAxis, CellAxis]:
        """The (x, y) cell axes, each with the span of cells that are not zero."""
        cum = self.cumulative
        rows, cols = cum.shape
        open_cols = np.flatnonzero(cum.cells.any(axis=0))
        open_rows = np.flatnonzero(cum.cells.any(axis=1))
        if open_cols.size == 0:
            open_cols = open_rows = np.zeros(1, dtype=np.int64)
        x = CellAxis(cols, cum.pitch_x, cum.centre_mm[0], int(open_cols[0]), int(open_cols[-1]) + 1)
        y = CellAxis(rows, cum.pitch_y, cum.centre_mm[1], int(open_rows[0]), int(open_rows[-1]) + 1)
        return x, y


@dataclass(frozen=True)
class CellAxis:
    """One axis of a cell array: `n_cells` of `pitch_mm` centred at `centre_mm`; cells
    [open_start, open_stop) hold every non-zero value."""

    n_cells: int
    pitch_mm: float
    centre_mm: float
    open_start: int
    open_stop: int

    def open_span_mm(self) -> tuple[float, float]:
        """Physical extent (mm) of the cells that are not zero."""
        origin = self.centre_mm - self.n_cells / 2 * self.pitch_mm
        return origin + self.open_start * self.pitch_mm, origin + self.open_stop * self.pitch_mm


@dataclass(frozen=True)
class Taps:
    """The cells a pixel's mapped interval overlaps, per offset x0 (or y0) and pixel: cell
    `start + index[k, i, t]` with weight[k, i, t] = the fraction of the interval inside it."""

    index: np.ndarray
    weight: np.ndarray
    start: int
    stop: int

    @property
    def n_taps(self) -> int:
        return self.index.shape[-1]

    def pooled(
        self,
        which: np.ndarray,
        block: np.ndarray,
        coef: np.ndarray,
        lowest: np.ndarray,
        dtype: type = np.float64,
    ) -> scipy.sparse.csr_matrix:
        """Rows (block, pixel): Σ over k in block[k] of coef[k]·(taps of offset which[k]).

        Equal cells are summed: row (b, i) holds the run of cells from the first cell of offset
        lowest[b] at pixel i, which no offset of block b undercuts (first cells grow with the
        offset, and lowest[b] is the least offset in b).
        """
        n_blocks = len(lowest)
        n_pixels, n_cells = self.index.shape[1], self.stop - self.start
        base = self.index[lowest, :, 0]
        offset = self.index[which] - base[block][:, :, None]
        span = int(offset.max()) + 1
        rows = block[:, None] * n_pixels + np.arange(n_pixels)
        runs = np.bincount(
            (rows[:, :, None] * span + offset).ravel(),
            weights=(self.weight[which] * coef[:, None, None]).ravel(),
            minlength=n_blocks * n_pixels * span,
        )
        cells = base.reshape(-1, 1) + np.arange(span, dtype=np.int32)
        return _csr(runs.reshape(-1, span), cells, n_cells, dtype)

    def stacked(
        self,
        which: np.ndarray,
        block: np.ndarray,
        coef: np.ndarray,
        n_blocks: int,
        dtype: type = np.float64,
        pixel_scale: np.ndarray | None = None,
    ) -> scipy.sparse.csr_matrix:
        """Σ_k coef[k]·(taps of offset which[k]) in column block block[k]: (pixels,
        blocks·cells); `pixel_scale` (k, pixel) multiplies each k's taps per pixel."""
        n_cells = self.stop - self.start
        index = self.index[which] + (block * n_cells).astype(np.int32)[:, None, None]
        weight = self.weight[which] * coef[:, None, None]
        if pixel_scale is not None:
            weight *= pixel_scale[:, :, None]
        n_pixels = index.shape[1]
        return _csr(
            weight.transpose(1, 0, 2).reshape(n_pixels, -1),
            index.transpose(1, 0, 2).reshape(n_pixels, -1),
            n_blocks * n_cells,
            dtype,
        )


def _csr(
    values: np.ndarray, columns: np.ndarray, n_columns: int, dtype: type = np.float64
) -> scipy.sparse.csr_matrix:
    """The sparse matrix with row r holding values[r, k] at columns[r, k], zeros left out."""
    keep = values != 0
    indptr = np.zeros(len(values) + 1, dtype=np.int32)
    np.cumsum(keep.sum(axis=1), out=indptr[1:])
    data = values[keep].astype(dtype, copy=False)
    return scipy.sparse.csr_matrix((data, columns[keep], indptr), shape=(len(values), n_columns))


@dataclass(frozen=True)
class Offsets:
    """The distinct values of one coordinate (mm, ascending) among a layer's points; point k
    has values[of[k]]; `order` lists the points by offset; lowest[v] is the least index of the
    other coordinate among the points with offset v."""

    values: np.ndarray
    of: np.ndarray
    order: np.ndarray
    lowest: np.ndarray


@dataclass(frozen=True)
class Layer:
    """Point sources at one depth: their indices into the scene's lit points and offsets."""

    depth_mm: float
    points: np.ndarray
    x: Offsets
    y: Offsets

    @classmethod
    def of_points(
        cls, depth_mm: float, points: np.ndarray, x_mm: np.ndarray, y_mm: np.ndarray
    ) -> Layer:
        x_values, x_of = np.unique(x_mm, return_inverse=True)
        y_values, y_of = np.unique(y_mm, return_inverse=True)
        return cls(depth_mm, points, _offsets(x_values, x_of, y_of), _offsets(y_values, y_of, x_of))


def _offsets(values: np.ndarray, of: np.ndarray, other_of: np.ndarray) -> Offsets:
    order = np.argsort(of, kind="stable")
    starts = np.searchsorted(of[order], np.arange(len(values)))
    return Offsets(values, of, order, np.minimum.reduceat(other_of[order], starts))


def _layers(positions_mm: np.ndarray, max_points: int) -> list[Layer]:
    """The points grouped by depth (exact equality: one depth, one magnification s), in pieces
    of at most `max_points` consecutive points in (y, x) order."""
    order = np.lexsort((positions_mm[:, 0], positions_mm[:, 1], positions_mm[:, 2]))
    depths = positions_mm[order, 2]
    cuts = np.flatnonzero(np.diff(depths)) + 1
    layers: list[Layer] = []
    if len(order) == 0:
        return layers
    for same_depth in np.split(order, cuts):
        for points in np.array_split(same_depth, -(-len(same_depth) // max_points)):
            x_mm, y_mm, z_mm = positions_mm[points].T
            layers.append(Layer.of_points(float(z_mm[0]), points, x_mm, y_mm))
    return layers


@dataclass
class Renderer:
    """Renders scenes for one mask, sensor and set of options; caches what frames share."""

    mask: Mask
    sensor: SensorGeometry
    options: RenderSettings = field(default_factory=RenderSettings)
    _apertures: dict = field(default_factory=dict, init=False, repr=False)
    _scene_layers: tuple[Scene, list[Layer]] | None = field(default=None, init=False, repr=False)

    def render(
        self,
        scene: Scene,
        gap_mm: float,
        drift_px: tuple[float, float] = (0.0, 0.0),
        tilt: tuple[float, float] = (0.0, 0.0),
    ) -> np.ndarray:
        """Noiseless frame (H, W) float32 of mean irradiance, sensor at `gap_mm` (mm)."""
        if not (gap_mm > 0 and math.isfinite(gap_mm)):
            raise InputError(f"gap_mm: expected a finite gap > 0, got {gap_mm}")
        x_edges, y_edges = self.sensor.pixel_edges_mm(drift_px)
        frame = np.zeros(self.sensor.shape, dtype=np.float64)
        if tilt != (0.0, 0.0):
            corners = _tilt_gap_mm(gap_mm, tilt, x_edges[[0, -1, 0, -1]], y_edges[[0, 0, -1, -1]])
            if not np.all(corners > 0):
                raise InputError(
                    f"tilt: the tilted sensor reaches the mask (gap {corners.min():.4g} mm at a "
                    "corner)"
                )
        occluders = scene.planes if self.options.occlusion else ()
        lit = scene.weights != 0
        positions, weights = scene.positions_mm[lit], scene.weights[lit]
        if self._scene_layers is None or self._scene_layers[0] is not scene:
            max_points = max(1, _CHUNK_ELEMENTS // (4 * max(self.sensor.shape)))
            self._scene_layers = (scene, _layers(positions, max_points))
        for layer in self._scene_layers[1]:
            if tilt == (0.0, 0.0):
                self._add_layer(frame, layer, weights, gap_mm, x_edges, y_edges, occluders)
            else:
                self._add_tilted_layer(
                    frame, layer, weights, gap_mm, x_edges, y_edges, tilt, occluders
                )
        for plane in scene.planes:
            self._add_plane(frame, plane, gap_mm, x_edges, y_edges, occluders)
        return frame.astype(np.float32)

    def apertures(self, depth_mm: float, gap_mm: float) -> list[Aperture]:
        """The mask as seen from `depth_mm` (diffracted if asked), split into occlusion tiles."""
        cells, pitch, key = self.mask.cells, self.mask.pitch_mm, None
        if self.options.diffraction:
            distance = effective_distance_mm(depth_mm, gap_mm)
            key = round(math.log(distance) / _DIFFRACTION_BIN)
        tiles = self.options.occlusion_tiles if self.options.occlusion else 1
        if (key, tiles) not in self._apertures:
            if key is not None:
                cells, pitch = diffracted_intensity(
                    cells,
                    pitch,
                    self.options.wavelength_mm,
                    math.exp(key * _DIFFRACTION_BIN),
                    self.options.diffraction_oversample,
                )
            if len(self._apertures) > 64:
                self._apertures.clear()
            self._apertures[(key, tiles)] = _tiled(cells, pitch, tiles)
        return self._apertures[(key, tiles)]

    def _add_layer(
        self,
        frame: np.ndarray,
        layer: Layer,
        weights: np.ndarray,
        gap_mm: float,
        x_edges: np.ndarray,
        y_edges: np.ndarray,
        occluders: tuple[TexturedPlane, ...],
    ) -> None:
        """The point sources of one depth on a flat sensor, through each aperture."""
        z0 = layer.depth_mm
        s = z0 / (z0 + gap_mm)
        x0, y0 = layer.x.values[layer.x.of], layer.y.values[layer.y.of]
        for aperture in self.apertures(z0, gap_mm):
            coef = weights[layer.points] * _visibility(occluders, aperture.centre_mm, x0, y0, z0)
            if self.options.falloff:
                coef = coef / (z0 + gap_mm) ** 2
            if not np.any(coef):
                continue
            if not self.options.obliquity:
                _add_block(frame, _layer_block(aperture, s, layer, coef, x_edges, y_edges))
                continue
            for k in np.flatnonzero(coef):
                alone = Layer.of_points(z0, layer.points[k : k + 1], x0[k : k + 1], y0[k : k + 1])
                found = _layer_block(aperture, s, alone, coef[k : k + 1], x_edges, y_edges)
                if found is not None:
                    rows, cols, block = found
                    xc = (
                        x_edges[cols.start : cols.stop] + x_edges[cols.start + 1 : cols.stop + 1]
                    ) / 2
                    yc = (
                        y_edges[rows.start : rows.stop] + y_edges[rows.start + 1 : rows.stop + 1]
                    ) / 2
                    lateral = (xc[None, :] - x0[k]) ** 2 + (yc[:, None] - y0[k]) ** 2
                    block *= _cos4(lateral, z0 + gap_mm)
                    _add_block(frame, found)

    def _add_tilted_layer(
        self,
        frame: np.ndarray,
        layer: Layer,
        weights: np.ndarray,
        gap_mm: float,
        x_edges: np.ndarray,
        y_edges: np.ndarray,
        tilt: tuple[float, float],
        occluders: tuple[TexturedPlane, ...],
    ) -> None:
        """The point sources of one depth on a tilted sensor, tile by tile (module doc)."""
        z0 = layer.depth_mm
        x0, y0 = layer.x.values[layer.x.of], layer.y.values[layer.y.of]
        for aperture in self.apertures(z0, gap_mm):
            coef = weights[layer.points] * _visibility(occluders, aperture.centre_mm, x0, y0, z0)
            if not np.any(coef):
                continue
            parts = [(layer, coef)]
            if self.options.obliquity:
                parts = [
                    (
                        Layer.of_points(z0, layer.points[k : k + 1], x0[k : k + 1], y0[k : k + 1]),
                        coef[k : k + 1],
                    )
                    for k in np.flatnonzero(coef)
                ]
            for part, part_coef in parts:
                for tile in _tilt_tiles(
                    aperture, part, gap_mm, tilt, x_edges, y_edges, self.options
                ):
                    found = _tilted_block(
                        aperture,
                        part,
                        part_coef,
                        gap_mm,
                        tilt,
                        x_edges,
                        y_edges,
                        tile,
                        self.options.falloff,
                    )
                    if found is None:
                        continue
                    rows, cols, block = found
                    if self.options.obliquity:
                        xc = (
                            x_edges[cols.start : cols.stop]
                            + x_edges[cols.start + 1 : cols.stop + 1]
                        ) / 2
                        yc = (
                            y_edges[rows.start : rows.stop]
                            + y_edges[rows.start + 1 : rows.stop + 1]
                        ) / 2
                        axial = z0 + _tilt_gap_mm(gap_mm, tilt, xc[None, :], yc[:, None])
                        lateral = (xc[None, :] - part.x.values[0]) ** 2 + (
                            yc[:, None] - part.y.values[0]
                        ) ** 2
                        block = block * _cos4(lateral, axial)
                    frame[rows, cols] += block

    def _add_plane(
        self,
        frame: np.ndarray,
        plane: TexturedPlane,
        gap_mm: float,
        x_edges: np.ndarray,
        y_edges: np.ndarray,
        occluders: tuple[TexturedPlane, ...],
    ) -> None:
        n_slices = self.options.tilt_slices if plane.tilt != (0.0, 0.0) else 1
        near, far = plane.depth_range_mm
        bounds = np.linspace(near, far, n_slices + 1)
        texture = Cumulative(plane.texture, plane.texel_mm, plane.centre_mm)
        step = self.sensor.pitch_mm / self.options.plane_supersample
        fine = np.zeros(
            (
                frame.shape[0] * self.options.plane_supersample,
                frame.shape[1] * self.options.plane_supersample,
            )
        )
        others = tuple(o for o in occluders if o is not plane)
        for band in range(n_slices):
            depth = (bounds[band] + bounds[band + 1]) / 2
            last = band == n_slices - 1
            for aperture in self.apertures(depth, gap_mm):
                image = _plane_band(
                    plane,
                    texture,
                    aperture,
                    depth,
                    (bounds[band], bounds[band + 1], last),
                    gap_mm,
                    x_edges[0],
                    y_edges[0],
                    step,
                    fine.shape,
                    others,
                )
                fine += image / (depth + gap_mm) ** 2 if self.options.falloff else image
        s = self.options.plane_supersample
        pixels = fine.reshape(frame.shape[0], s, frame.shape[1], s).mean(axis=(1, 3))
        if self.options.obliquity:
            xc = (x_edges[:-1] + x_edges[1:]) / 2
            yc = (y_edges[:-1] + y_edges[1:]) / 2
            pixels *= _cos4(xc[None, :] ** 2 + yc[:, None] ** 2, gap_mm)
        frame += pixels


def _tiled(cells: np.ndarray, pitch_mm: float, tiles: int) -> list[Aperture]:
    """The cells as one aperture, or split into tiles × tiles blocks (zero elsewhere)."""
    if tiles == 1:
        return [Aperture(Cumulative(cells, pitch_mm), (0.0, 0.0))]
    rows, cols = cells.shape
    row_cuts = np.linspace(0, rows, tiles + 1).round().astype(int)
    col_cuts = np.linspace(0, cols, tiles + 1).round().astype(int)
    apertures = []
    for r0, r1 in itertools.pairwise(row_cuts):
        for c0, c1 in itertools.pairwise(col_cuts):
            if r1 <= r0 or c1 <= c0:
                continue
            part = np.zeros_like(cells)
            part[r0:r1, c0:c1] = cells[r0:r1, c0:c1]
            centre = (((c0 + c1) / 2 - cols / 2) * pitch_mm, ((r0 + r1) / 2 - rows / 2) * pitch_mm)
            apertures.append(Aperture(Cumulative(part, pitch_mm), centre))
    return apertures


def _cos4(lateral_sq_mm2: np.ndarray, axial_mm: np.ndarray | float) -> np.ndarray:
    return (axial_mm**2 / (axial_mm**2 + lateral_sq_mm2)) ** 2


def _visibility(
    occluders: tuple[TexturedPlane, ...],
    centre_mm: tuple[float, float],
    x_mm: np.ndarray | float,
    y_mm: np.ndarray | float,
    z_mm: np.ndarray | float,
) -> np.ndarray | float:
    """Fraction of light from (x, y, z) through the tile centre not blocked by nearer planes."""
    visible: np.ndarray | float = 1.0
    for plane in occluders:
        fraction = plane.depth_mm / z_mm
        cross_x = centre_mm[0] + (x_mm - centre_mm[0]) * fraction
        cross_y = centre_mm[1] + (y_mm - centre_mm[1]) * fraction
        blocked = plane.covers(cross_x, cross_y) & (np.asarray(z_mm) > plane.depth_mm)
        visible = visible * (1.0 - blocked)
    return visible


def _add_block(frame: np.ndarray, found: tuple[slice, slice, np.ndarray] | None) -> None:
    if found is not None:
        rows, cols, block = found
        frame[rows, cols] += block


def _pixel_span(
    edges: np.ndarray, s: float | np.ndarray, offsets: np.ndarray, axis: CellAxis, pad: int = 0
) -> slice | None:
    """Pixels whose mapped interval s·p + (1 − s)·x0 meets the open cells for some x0 (s for
    every edge, or one for all), widened by `pad` pixels each side."""
    low_mm, high_mm = axis.open_span_mm()
    if np.ndim(s) == 0:
        first = int(np.searchsorted(edges, (low_mm - (1 - s) * offsets.max()) / s, "right")) - 1
        stop = int(np.searchsorted(edges, (high_mm - (1 - s) * offsets.min()) / s, "left"))
    else:
        first = int(np.searchsorted(s * edges + (1 - s) * offsets.max(), low_mm, "right")) - 1
        stop = int(np.searchsorted(s * edges + (1 - s) * offsets.min(), high_mm, "left"))
    first, stop = max(first - pad, 0), min(stop + pad, len(edges) - 1)
    return slice(first, stop) if stop > first else None


def _taps(
    edges: np.ndarray, s: float | np.ndarray, offsets: np.ndarray, axis: CellAxis
) -> Taps | None:
    """For each offset and pixel between `edges`, the open cells its mapped interval overlaps."""
    position = (s * edges[None, :] + (1 - s) * offsets[:, None] - axis.centre_mm) / axis.pitch_mm
    position += axis.n_cells / 2
    low, high = position[:, :-1], position[:, 1:]
    first = np.floor(low).astype(np.int64)
    n_taps = max(int((np.ceil(high) - first).max()), 1)
    cells = first[..., None] + np.arange(n_taps)
    start = max(int(first.min()), axis.open_start)
    stop = min(int(cells.max()) + 1, axis.open_stop)
    if stop <= start:
        return None
    overlap = np.minimum(high[..., None], cells + 1) - np.maximum(low[..., None], cells)
    weight = np.clip(overlap, 0.0, None) / (high - low)[..., None]
    inside = (cells >= start) & (cells < stop)
    index = (np.clip(cells, start, stop - 1) - start).astype(np.int32)
    return Taps(index, np.where(inside, weight, 0.0), start, stop)


def _layer_block(
    aperture: Aperture,
    s: float,
    layer: Layer,
    coef: np.ndarray,
    x_edges: np.ndarray,
    y_edges: np.ndarray,
) -> tuple[slice, slice, np.ndarray] | None:
    """Rows, columns and values of Σ_p coef_p · A_y(y0_p) · m · A_x(x0_p)ᵀ over a layer."""
    axis_x, axis_y = aperture.axes
    cols = _pixel_span(x_edges, s, layer.x.values, axis_x)
    rows = _pixel_span(y_edges, s, layer.y.values, axis_y)
    if cols is None or rows is None:
        return None
    taps_x = _taps(x_edges[cols.start : cols.stop + 1], s, layer.x.values, axis_x)
    taps_y = _taps(y_edges[rows.start : rows.stop + 1], s, layer.y.values, axis_y)
    if taps_x is None or taps_y is None:
        return None
    cells = aperture.cumulative.cells
    if _cost(taps_x, taps_y) <= _cost(taps_y, taps_x):
        return rows, cols, _separable(cells, taps_x, taps_y, layer.x, layer.y, coef)
    return rows, cols, _separable(cells.T, taps_y, taps_x, layer.y, layer.x, coef).T


def _cost(first: Taps, then: Taps) -> int:
    """Multiply-adds of `_separable` pooling the `first` taps per offset of `then` (lower bound)."""
    n_then, height, n_taps = then.index.shape
    width = first.index.shape[1]
    return n_then * width * (first.n_taps * (then.stop - then.start) + height * n_taps)


def _separable(
    cells: np.ndarray,
    taps_x: Taps,
    taps_y: Taps,
    x: Offsets,
    y: Offsets,
    coef: np.ndarray,
) -> np.ndarray:
    """Σ_p coef_p · A_y(y.of[p]) · cells · A_x(x.of[p])ᵀ (see module doc).

    For each row offset b the column taps of its points are pooled, B_b = Σ coef_p·A_x(x.of[p])
    (equal cells summed), so V_b = cells · B_bᵀ is one sparse product, and Σ_b A_y(b) · V_b
    another. Row offsets go in chunks that bound the memory of V.
    """
    n_y = len(y.values)
    width = taps_x.index.shape[1]
    depth = taps_y.stop - taps_y.start
    window = np.ascontiguousarray(cells[taps_y.start : taps_y.stop, taps_x.start : taps_x.stop].T)
    sorted_y = y.of[y.order]
    per_chunk = max(1, _CHUNK_ELEMENTS // (width * depth))
    points_per_chunk = max(1, _CHUNK_ELEMENTS // (width * taps_x.n_taps))

    def chunk(b0: int) -> np.ndarray:
        b1 = min(b0 + per_chunk, n_y)
        first, stop = np.searchsorted(sorted_y, [b0, b1])
        groups = np.array_split(y.order[first:stop], -(-(stop - first) // points_per_chunk))
        lowest = y.lowest[b0:b1]
        spread = functools.reduce(
            np.add,
            (
                taps_x.pooled(x.of[chosen], y.of[chosen] - b0, coef[chosen], lowest) @ window
                for chosen in groups
            ),
        )
        by_depth = spread.reshape(b1 - b0, width, depth).transpose(0, 2, 1).reshape(-1, width)
        units = np.arange(b0, b1)
        return taps_y.stacked(units, units - b0, np.ones(b1 - b0), b1 - b0) @ by_depth

    return functools.reduce(np.add, (chunk(b0) for b0 in range(0, n_y, per_chunk)))


def _separable_varied(
    cells: np.ndarray,
    taps_first: Taps,
    taps_last: Taps,
    first: Offsets,
    last: Offsets,
    coef: np.ndarray,
    mix_last: np.ndarray | None,
    scale_first: np.ndarray | None,
) -> np.ndarray:
    """`_separable` in float32, to first order in taps that vary across the other axis.

    With `mix_last`, offsets len(first.values) onwards of `taps_first` hold varied taps, and
    last-axis pixel i takes (1 − mix_last[i])·(the block with the taps) + mix_last[i]·(the block
    with the varied ones): both are pooled together (blocks b + n for block b) and contracted
    in one product. With `scale_first`, `taps_last` holds varied taps likewise, and first-axis
    pixel j adds scale_first[j]·(the block with them − the block without).
    """
    n_first, n_last = len(first.values), len(last.values)
    width = taps_first.index.shape[1]
    depth = taps_last.stop - taps_last.start
    window = cells[taps_last.start : taps_last.stop, taps_first.start : taps_first.stop]
    window = window.T.astype(np.float32)
    sorted_last = last.of[last.order]
    copies = 1 if mix_last is None else 2
    per_chunk = max(1, _CHUNK_ELEMENTS // (copies * width * depth))
    points_per_chunk = max(1, _CHUNK_ELEMENTS // (copies * width * taps_first.n_taps))

    def chunk(b0: int) -> np.ndarray:
        b1 = min(b0 + per_chunk, n_last)
        n_blocks = b1 - b0
        start, stop = np.searchsorted(sorted_last, [b0, b1])
        groups = np.array_split(last.order[start:stop], -(-(stop - start) // points_per_chunk))
        lowest = np.concatenate([last.lowest[b0:b1] + n_first * k for k in range(copies)])

        def pooled(chosen: np.ndarray) -> scipy.sparse.csr_matrix:
            which = np.concatenate([first.of[chosen] + n_first * k for k in range(copies)])
            block = np.concatenate([last.of[chosen] - b0 + n_blocks * k for k in range(copies)])
            coefs = np.tile(coef[chosen], copies)
            return taps_first.pooled(which, block, coefs, lowest, np.float32)

        spread = functools.reduce(np.add, (pooled(chosen) @ window for chosen in groups))
        by_depth = (
            spread.reshape(copies * n_blocks, width, depth)
            .transpose(0, 2, 1)
            .reshape(copies * n_blocks * depth, width)
        )
        units = np.arange(b0, b1)
        which, block = np.tile(units, copies), np.arange(copies * n_blocks)
        mix = None
        if mix_last is not None:
            mix = np.repeat(np.stack([1 - mix_last, mix_last]), n_blocks, axis=0)
        taps = taps_last.stacked(which, block, np.ones(block.size), block.size, np.float32, mix)
        values = taps @ by_depth
        if scale_first is not None:
            varied = np.concatenate([units + n_last, units])
            sign = np.repeat([1.0, -1.0], n_blocks)
            change = taps_last.stacked(varied, np.tile(units - b0, 2), sign, n_blocks, np.float32)
            difference = change @ by_depth[: n_blocks * depth]
            difference *= scale_first[None, :]
            values += difference
        return values

    return functools.reduce(np.add, (chunk(b0) for b0 in range(0, n_last, per_chunk)))


def _tilt_gap_mm(
    gap_mm: float, tilt: tuple[float, float], x_mm: np.ndarray | float, y_mm: np.ndarray | float
) -> np.ndarray:
    """The gap D + tan_x·p_x + tan_y·p_y of a tilted sensor at (x, y) on it (an array where x
    or y is one)."""
    return np.add(gap_mm + tilt[0] * x_mm, tilt[1] * y_mm)


def _tilt_tiles(
    aperture: Aperture,
    layer: Layer,
    gap_mm: float,
    tilt: tuple[float, float],
    x_edges: np.ndarray,
    y_edges: np.ndarray,
    options: RenderSettings,
) -> list[tuple[slice, slice]]:
    """The sensor cut into n × n tiles (rows, columns), n the fewest that keep the mapping shift
    expanded to first order within each tile under TILT_SHIFT_CELLS of a mask cell, at most
    `tilt_slices` (module doc)."""
    z0 = layer.depth_mm
    gaps = _tilt_gap_mm(gap_mm, tilt, x_edges[[0, -1, 0, -1]], y_edges[[0, 0, -1, -1]])
    s_high = z0 / (z0 + max(float(gaps.min()), 1e-12))
    reach_x = np.abs(x_edges[[0, -1]]).max() + np.abs(layer.x.values).max()
    reach_y = np.abs(y_edges[[0, -1]]).max() + np.abs(layer.y.values).max()
    half_x, half_y = (x_edges[-1] - x_edges[0]) / 2, (y_edges[-1] - y_edges[0]) / 2
    shift_mm = (
        s_high**2 / z0 * max(abs(tilt[1]) * half_y * reach_x, abs(tilt[0]) * half_x * reach_y)
    )
    cell_mm = min(axis.pitch_mm for axis in aperture.axes)
    n = min(options.tilt_slices, max(1, math.ceil(shift_mm / (TILT_SHIFT_CELLS * cell_mm))))
    rows = np.linspace(0, len(y_edges) - 1, n + 1).round().astype(int)
    cols = np.linspace(0, len(x_edges) - 1, n + 1).round().astype(int)
    return [
        (slice(r0, r1), slice(c0, c1))
        for r0, r1 in itertools.pairwise(rows)
        for c0, c1 in itertools.pairwise(cols)
        if r1 > r0 and c1 > c0
    ]


def _tilted_block(
    aperture: Aperture,
    layer: Layer,
    coef: np.ndarray,
    gap_mm: float,
    tilt: tuple[float, float],
    x_edges: np.ndarray,
    y_edges: np.ndarray,
    tile: tuple[slice, slice],
    falloff: bool,
) -> tuple[slice, slice, np.ndarray] | None:
    """Rows, columns and values of Σ_p coef_p · (pixel mean of m) [· 1/(z0 + D(p))²] on one
    tile of a tilted sensor: the separable block at the tile's middle row and column, to first
    order in each row's and column's own magnification (module doc)."""
    rows, cols = tile
    z0 = layer.depth_mm
    xe, ye = x_edges[cols.start : cols.stop + 1], y_edges[rows.start : rows.stop + 1]
    x_mid, y_mid = (xe[0] + xe[-1]) / 2, (ye[0] + ye[-1]) / 2
    s_x = z0 / (z0 + _tilt_gap_mm(gap_mm, tilt, xe, y_mid))
    s_y = z0 / (z0 + _tilt_gap_mm(gap_mm, tilt, x_mid, ye))
    axis_x, axis_y = aperture.axes
    span_x = _pixel_span(xe, s_x, layer.x.values, axis_x, pad=2)
    span_y = _pixel_span(ye, s_y, layer.y.values, axis_y, pad=2)
    if span_x is None or span_y is None:
        return None
    xe, s_x = xe[span_x.start : span_x.stop + 1], s_x[span_x.start : span_x.stop + 1]
    ye, s_y = ye[span_y.start : span_y.stop + 1], s_y[span_y.start : span_y.stop + 1]
    # Each row's magnification along x is s at its own y, each column's along y s at its own x:
    # the varied taps are those of the row (column) `step` off the middle.
    along_y, along_x = (ye[:-1] + ye[1:]) / 2 - y_mid, (xe[:-1] + xe[1:]) / 2 - x_mid
    step_y, step_x = (ye[-1] - ye[0]) / 4, (xe[-1] - xe[0]) / 4
    varied_sx = z0 / (z0 + _tilt_gap_mm(gap_mm, tilt, xe, y_mid + step_y)) if tilt[1] else None
    varied_sy = z0 / (z0 + _tilt_gap_mm(gap_mm, tilt, x_mid + step_x, ye)) if tilt[0] else None
    # Fall-off (A + a_j + b_i)^-2 as A²·(A + a_j)^-2·(A + b_i)^-2: off by ~2·a·b/A², < 1e-6.
    axial = z0 + _tilt_gap_mm(gap_mm, tilt, x_mid, y_mid)
    col_falloff = axial / (axial + tilt[0] * along_x) ** 2 if falloff else None
    row_falloff = axial / (axial + tilt[1] * along_y) ** 2 if falloff else None
    taps_x = _varied_taps(xe, s_x, varied_sx, layer.x.values, axis_x, col_falloff)
    taps_y = _varied_taps(ye, s_y, varied_sy, layer.y.values, axis_y, row_falloff)
    if taps_x is None or taps_y is None:
        return None
    cells = aperture.cumulative.cells
    mix_y = None if varied_sx is None else along_y / step_y
    mix_x = None if varied_sy is None else along_x / step_x
    if _cost(taps_x, taps_y) <= _cost(taps_y, taps_x):
        values = _separable_varied(cells, taps_x, taps_y, layer.x, layer.y, coef, mix_y, mix_x)
    else:
        values = _separable_varied(cells.T, taps_y, taps_x, layer.y, layer.x, coef, mix_x, mix_y).T
    return (
        slice(rows.start + span_y.start, rows.start + span_y.stop),
        slice(cols.start + span_x.start, cols.start + span_x.stop),
        values,
    )


def _varied_taps(
    edges: np.ndarray,
    s: np.ndarray,
    varied_s: np.ndarray | None,
    offsets: np.ndarray,
    axis: CellAxis,
    pixel_scale: np.ndarray | None,
) -> Taps | None:
    """`_taps` with s per edge, each pixel's weights times `pixel_scale`; with `varied_s`,
    offsets len(offsets) onwards repeat the offsets with the varied s (one set of cells)."""
    if varied_s is not None:
        s = np.repeat(np.stack([s, varied_s]), len(offsets), axis=0)
        offsets = np.tile(offsets, 2)
    taps = _taps(edges, s, offsets, axis)
    if taps is None or pixel_scale is None:
        return taps
    return Taps(taps.index, taps.weight * pixel_scale[None, :, None], taps.start, taps.stop)


def _plane_band(
    plane: TexturedPlane,
    texture: Cumulative,
    aperture: Aperture,
    depth_mm: float,
    band: tuple[float, float, bool],
    gap_mm: float,
    x0_mm: float,
    y0_mm: float,
    step_mm: float,
    fine_shape: tuple[int, int],
    occluders: tuple[TexturedPlane, ...],
) -> np.ndarray:
    """Fine-grid irradiance of one depth band of a plane through one aperture (see module doc)."""
    s = depth_mm / (depth_mm + gap_mm)
    half_x, half_y = aperture.cumulative.half_extent_mm
    reach_x = math.ceil(half_x / (s * step_mm)) + 1
    reach_y = math.ceil(half_y / (s * step_mm)) + 1
    kx = (np.arange(-reach_x, reach_x + 2) - 0.5) * step_mm
    ky = (np.arange(-reach_y, reach_y + 2) - 0.5) * step_mm
    kernel = aperture.cumulative.box_means(s * kx, s * ky)
    qx = x0_mm + (np.arange(-reach_x, fine_shape[1] + reach_x + 1)) * step_mm
    qy = y0_mm + (np.arange(-reach_y, fine_shape[0] + reach_y + 1)) * step_mm
    magnify = -depth_mm / gap_mm
    values = texture.box_means(magnify * qx, magnify * qy)
    cx, cy = magnify * (qx[:-1] + qx[1:]) / 2, magnify * (qy[:-1] + qy[1:]) / 2
    grid_x, grid_y = np.meshgrid(cx, cy)
    if plane.tilt != (0.0, 0.0):
        local = plane.depth_at(grid_x, grid_y)
        low, high, last = band
        values = values * ((local >= low) & ((local < high) | last))
    if occluders:
        values = values * _visibility(occluders, aperture.centre_mm, grid_x, grid_y, depth_mm)
    if not np.any(values):
        return np.zeros(fine_shape)
    image = _valid_convolution(values.astype(np.float32), kernel.astype(np.float32))
    scale = (depth_mm / gap_mm) ** 2 * step_mm**2
    return image * scale


def render_frame(
    scene: Scene,
    mask: Mask,
    sensor: SensorGeometry,
    gap_mm: float,
    options: RenderSettings | None = None,
    drift_px: tuple[float, float] = (0.0, 0.0),
    tilt: tuple[float, float] = (0.0, 0.0),
) -> np.ndarray:
    """One noiseless frame (H, W) float32; build a `Renderer` to reuse caches across frames."""
    return Renderer(mask, sensor, options or RenderSettings()).render(scene, gap_mm, drift_px, tilt)


def _valid_convolution(image: np.ndarray, kernel: np.ndarray) -> np.ndarray:
    """'valid' part of the linear convolution, by real FFTs of a fast length (float32)."""
    shape = [
        scipy.fft.next_fast_len(a + b - 1, real=True)
        for a, b in zip(image.shape, kernel.shape, strict=True)
    ]
    spectrum = scipy.fft.rfft2(image, shape, workers=-1) * scipy.fft.rfft2(
        kernel, shape, workers=-1
    )
    full = scipy.fft.irfft2(spectrum, shape, workers=-1)
    rows, cols = (a - b + 1 for a, b in zip(image.shape, kernel.shape, strict=True))
    return full[
        kernel.shape[0] - 1 : kernel.shape[0] - 1 + rows,
        kernel.shape[1] - 1 : kernel.shape[1] - 1 + cols,
    ]
