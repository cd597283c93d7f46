"""What the page shows of one frame: statistics, the point source, and the preview it paints.

Conventions. A frame is (rows, columns) of raw values (the camera's integer dtype, or float32
for an averaged run frame). Pixel coordinates are (x, y) = (column, row), 0 at the centre of
the first pixel; millimetres are measured from the sensor's centre, ((W − 1)/2, (H − 1)/2) px,
times the pixel pitch, x along the columns and y along the rows. The sensor's full scale is
2^bit_depth − 1; a pixel at or above it is saturated (as the run journal counts them).

- `frame_stats`: min, mean, max, the saturated count and a histogram over the whole range
  0 … 2^bit_depth − 1 (at most `HISTOGRAM_BINS` bins, each 2^bit_depth / bins values wide: one
  value per bin up to 10 bits), all from one `bincount` of the frame.
- `point_source`: the background is the median of the frame's border (`BORDER_FRACTION` of the
  shorter side, at least 2 px: the shadow of a point source centred on the sensor leaves it
  dark); the centroid and second moments are those of (frame − background), from the frame's
  row and column sums, without clipping (so noise averages out instead of biasing them). The
  width is the RMS radius sqrt(σx² + σy²); the peak is the brightest pixel.
- `preview`: the frame averaged over `factor` × `factor` blocks (OpenCV's area resize, to the
  nearest integer for an integer frame), mapped linearly from [low, high] to 0 … 255 (rounded),
  and a bit per preview pixel that is set where any pixel of its block is saturated.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import cv2
import numpy as np

HISTOGRAM_BINS = 1024
BORDER_FRACTION = 1 / 32


@dataclass(frozen=True)
class FrameStats:
    """One frame's figures, in ADU (raw values)."""

    min_adu: float
    mean_adu: float
    max_adu: float
    saturated_px: int
    full_scale_adu: int
    histogram: np.ndarray
    """Counts per bin, bin k holding values [k·bin_adu, (k + 1)·bin_adu)."""
    bin_adu: int

    def to_json(self) -> dict[str, Any]:
        return {
            "min_adu": self.min_adu,
            "mean_adu": self.mean_adu,
            "max_adu": self.max_adu,
            "saturated_px": self.saturated_px,
            "full_scale_adu": self.full_scale_adu,
            "bin_adu": self.bin_adu,
            "histogram": self.histogram.tolist(),
        }


def _integer_values(frame: np.ndarray, full_scale: int) -> np.ndarray:
    """The frame as non-negative integers for `bincount` (a float frame rounded and clipped)."""
    if frame.dtype.kind == "u":
        return frame.ravel()
    return np.clip(np.rint(frame), 0, full_scale).astype(np.uint32).ravel()


def frame_stats(frame: np.ndarray, bit_depth: int) -> FrameStats:
    """Min, mean, max, saturated pixels and the full-depth histogram of a frame."""
    full_scale = 2**bit_depth - 1
    counts = np.bincount(_integer_values(frame, full_scale), minlength=full_scale + 1)
    n_bins = min(full_scale + 1, HISTOGRAM_BINS)
    bin_adu = (full_scale + 1) // n_bins
    histogram = counts[: full_scale + 1].reshape(n_bins, bin_adu).sum(axis=1)
    histogram[-1] += counts[full_scale + 1 :].sum()
    saturated = int(counts[full_scale:].sum())
    if frame.dtype.kind == "u":
        occupied = np.flatnonzero(counts)
        low, high = float(occupied[0]), float(occupied[-1])
        mean = float(np.dot(np.arange(counts.size, dtype=np.float64), counts) / frame.size)
    else:
        low, high, mean = float(frame.min()), float(frame.max()), float(frame.mean())
    return FrameStats(low, mean, high, saturated, full_scale, histogram, bin_adu)


@dataclass(frozen=True)
class PointSource:
    """The point source's image: centroid, second-moment width, peak and background."""

    x_px: float
    y_px: float
    x_mm: float
    y_mm: float
    sigma_x_px: float
    sigma_y_px: float
    width_px: float
    """RMS radius, sqrt(σx² + σy²)."""
    width_mm: float
    peak_adu: float
    peak_x_px: int
    peak_y_px: int
    background_adu: float

    @property
    def peak_over_background(self) -> float | None:
        return self.peak_adu / self.background_adu if self.background_adu > 0 else None

    def to_json(self) -> dict[str, Any]:
        return asdict(self) | {"peak_over_background": self.peak_over_background}


def border_background(frame: np.ndarray) -> float:
    """The median of the frame's border, `BORDER_FRACTION` of its shorter side wide (≥ 2 px)."""
    rows, cols = frame.shape
    width = max(2, int(min(rows, cols) * BORDER_FRACTION))
    if 2 * width >= min(rows, cols):
        return float(np.median(frame))
    border = np.concatenate(
        [
            frame[:width].ravel(),
            frame[-width:].ravel(),
            frame[width:-width, :width].ravel(),
            frame[width:-width, -width:].ravel(),
        ]
    )
    return float(np.median(border))


def _moments(sums: np.ndarray) -> tuple[float, float] | None:
    """(mean, variance) of the index weighted by `sums`, or None without positive weight."""
    total = float(sums.sum())
    if not total > 0:
        return None
    index = np.arange(sums.size, dtype=np.float64)
    mean = float(np.dot(index, sums) / total)
    variance = float(np.dot((index - mean) ** 2, sums) / total)
    return mean, max(variance, 0.0)


def point_source(frame: np.ndarray, pixel_pitch_mm: float) -> PointSource | None:
    """The point source of a frame (see the module docstring); None for a frame with no
    light above its background."""
    rows, cols = frame.shape
    background = border_background(frame)
    column_sums = frame.sum(axis=0, dtype=np.float64) - background * rows
    row_sums = frame.sum(axis=1, dtype=np.float64) - background * cols
    along_x, along_y = _moments(column_sums), _moments(row_sums)
    if along_x is None or along_y is None:
        return None
    (x_px, var_x), (y_px, var_y) = along_x, along_y
    peak = int(np.argmax(frame))
    peak_y, peak_x = divmod(peak, cols)
    width_px = float(np.sqrt(var_x + var_y))
    return PointSource(
        x_px=x_px,
        y_px=y_px,
        x_mm=(x_px - (cols - 1) / 2) * pixel_pitch_mm,
        y_mm=(y_px - (rows - 1) / 2) * pixel_pitch_mm,
        sigma_x_px=float(np.sqrt(var_x)),
        sigma_y_px=float(np.sqrt(var_y)),
        width_px=width_px,
        width_mm=width_px * pixel_pitch_mm,
        peak_adu=float(frame.flat[peak]),
        peak_x_px=peak_x,
        peak_y_px=peak_y,
        background_adu=background,
    )


def preview_factor(shape: tuple[int, int], max_rows: int, max_cols: int) -> int:
    """The smallest whole binning factor that fits a frame of `shape` into the view."""
    rows, cols = shape
    return max(1, -(-rows // max(1, max_rows)), -(-cols // max(1, max_cols)))


@dataclass(frozen=True)
class Preview:
    """What the page paints: 8-bit gray levels and the saturation bits, row by row."""

    gray: np.ndarray
    """(rows, columns) uint8."""
    saturated_bits: bytes
    """One bit per preview pixel, row-major, most significant bit first (`np.packbits`)."""
    factor: int
    low_adu: float
    high_adu: float


def _to_gray(binned: np.ndarray, low_adu: float, high_adu: float) -> np.ndarray:
    scale = 255.0 / max(high_adu - low_adu, 1e-6)
    if binned.dtype.kind == "u":
        levels = np.arange(int(np.iinfo(binned.dtype).max) + 1, dtype=np.float32)
        lut = np.clip(np.rint((levels - low_adu) * scale), 0, 255).astype(np.uint8)
        return lut[binned]
    gray = np.rint((binned - np.float32(low_adu)) * np.float32(scale))
    return np.clip(gray, 0, 255).astype(np.uint8)


def preview(
    frame: np.ndarray,
    factor: int,
    low_adu: float,
    high_adu: float,
    full_scale_adu: int,
    any_saturated: bool = True,
) -> Preview:
    """The frame binned by `factor` and mapped from [low, high] to 8 bits, with its saturation
    bits (a frame cropped to whole blocks). `any_saturated` False (the frame's statistics say
    so) skips the search for saturated pixels."""
    rows, cols = frame.shape[0] // factor, frame.shape[1] // factor
    whole = frame[: rows * factor, : cols * factor]
    if whole.dtype.kind == "f":
        whole = whole.astype(np.float32, copy=False)
    if factor == 1:
        binned = whole
    else:
        binned = cv2.resize(whole, (cols, rows), interpolation=cv2.INTER_AREA)
    gray = _to_gray(binned, low_adu, high_adu)
    if any_saturated:
        saturated = (whole >= full_scale_adu).reshape(rows, factor, cols, factor).any(axis=(1, 3))
    else:
        saturated = np.zeros((rows, cols), dtype=bool)
    return Preview(gray, np.packbits(saturated).tobytes(), factor, low_adu, high_adu)
