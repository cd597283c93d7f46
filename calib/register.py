"""Registration of point-source frames: per-frame PSF scale M and drift (dx, dy) in pixels.

Conventions are those of `calib.template`: a frame is a·T(M, dx, dy) + b, with T the template
(the mask, or its diffraction pattern, scaled by M about the sensor centre and displaced by the
drift; dx along columns, dy along rows, in pixels), a a gain and b an offset.

Per frame, in stage order:

1. Coarse shift: windowed (Hann), mean-subtracted cross-correlation of the frame with the
   template; the peak, refined by a parabola through its neighbours, gives the drift and its
   normalized height the match quality. Plain phase correlation whitens the spectrum and is
   biased on blurred PSFs, so it is not used. The first frame searches a grid of trial scales
   over the whole frame (its spectrum computed once). Later frames are tracked (`track`): the
   template is rendered at the predicted scale (the trend of the previous fits) and drift (the
   previous fit's) on a centred crop of at most `TRACK_CROP_PX` a side, and the correlation
   peak corrects the drift; no clear peak there falls back to the full-frame search.
2. Sub-pixel refinement: Gauss–Newton least squares of the frame against a·T(M, dx, dy) + b over
   the valid pixels the pattern covers (its support at the start, grown by
   `WINDOW_MARGIN_PX`), with the exact template derivatives and Levenberg damping; a and b are
   solved exactly at every step. Each render costs one 6×6 product of (T, ∂T/∂M, ∂T/∂dx,
   ∂T/∂dy, 1, frame) with itself, in float64 (the gradient is a difference of large sums), and a
   step below the tolerances ends the iteration without another render. A frame that does not
   converge within `MAX_ITERATIONS` is flagged.
3. Neighbours: consecutive frames are also registered against each other with
   `cv2.findTransformECC` (MOTION_AFFINE) on frames pre-blurred here (gaussFiltSize = 1). The
   relative scale is √det A about the sensor centre; ECC sees a centred crop of at most
   `ECC_CROP_PX` pixels a side and stops at `ECC_EPSILON` or `ECC_MAX_ITERATIONS` (the check
   needs ~1e-3, not the absolute fit's precision: it agrees with the absolute fits to ~3e-4 on
   the benchmark stack). A frame whose absolute result disagrees with both of its neighbour
   links is flagged, as is a pair where ECC fails (`StsNoConv`).

Flags (strings, in `FrameFlag`): `saturated`, `no_psf`, `no_convergence`, `residual_outlier`,
`neighbour_mismatch`. A flagged frame keeps its numbers but is left out of the model fits.
"""

from __future__ import annotations

import functools
import itertools
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from enum import StrEnum

import cv2
import numpy as np
import scipy.fft
import scipy.ndimage

from zcam.calib.preprocess import Preprocessed
from zcam.calib.template import Rendered, Template, Window

MAX_ITERATIONS = 40
SCALE_TOLERANCE = 1e-9
DRIFT_TOLERANCE_PX = 1e-5
MIN_PEAK = 0.2
MAX_SATURATED_FRACTION = 1e-3
RESIDUAL_OUTLIER_FACTOR = 4.0
NEIGHBOUR_SCALE_TOLERANCE = 2e-3
NEIGHBOUR_DRIFT_TOLERANCE_PX = 0.5
ECC_BLUR_SIGMA_PX = 1.0
ECC_CROP_PX = 160
ECC_MAX_ITERATIONS = 30
ECC_EPSILON = 1e-5
TRACK_CROP_PX = 256
WINDOW_MARGIN_PX = 4


class FrameFlag(StrEnum):
    """Why a frame is left out of the model fits."""

    SATURATED = "saturated"
    NO_PSF = "no_psf"
    NO_CONVERGENCE = "no_convergence"
    RESIDUAL_OUTLIER = "residual_outlier"
    NEIGHBOUR_MISMATCH = "neighbour_mismatch"


@dataclass(frozen=True)
class CoarseMatch:
    """Result of the cross-correlation search: scale, drift (dx, dy) px, normalized peak."""

    scale: float
    drift_px: tuple[float, float]
    peak: float


@dataclass(frozen=True)
class FrameFit:
    """Least-squares fit of one frame.

    `residual` is the RMS of frame − model over the valid pixels divided by the gain (so it is
    in units of mask transmission); `iterations` counts Gauss–Newton steps.
    """

    scale: float
    drift_px: tuple[float, float]
    gain: float
    offset: float
    residual: float
    iterations: int
    converged: bool


@dataclass
class StackRegistration:
    """Per-frame results of a stack, in frame order."""

    scale: np.ndarray
    drift_px: np.ndarray
    residual: np.ndarray
    peak: np.ndarray
    flags: list[list[str]]
    gain: np.ndarray
    offset: np.ndarray
    neighbour_ratio: np.ndarray
    neighbour_ok: np.ndarray
    fits: list[FrameFit] = field(default_factory=list)

    @property
    def usable(self) -> np.ndarray:
        """Frames without flags."""
        return np.array([not f for f in self.flags], dtype=bool)


@functools.cache
def _hann(shape: tuple[int, int]) -> np.ndarray:
    window = np.outer(np.hanning(shape[0]), np.hanning(shape[1])).astype(np.float32)
    window.flags.writeable = False
    return window


def _parabola_offset(minus: float, centre: float, plus: float) -> float:
    denominator = minus - 2 * centre + plus
    return 0.0 if denominator == 0 else 0.5 * (minus - plus) / denominator


class Correlator:
    """A frame prepared once for windowed, mean-subtracted cross-correlation with templates.

    The frame is weighted by a Hann window (and `valid`), its weighted mean removed, and its
    spectrum kept (float32 / complex64), so each template costs one forward and one inverse FFT.
    """

    def __init__(self, frame: np.ndarray, valid: np.ndarray | None = None) -> None:
        window = _hann(frame.shape)
        weight = window if valid is None else window * valid
        frame = np.asarray(frame, dtype=np.float32)
        f = (frame - np.sum(frame * weight) / np.sum(weight)) * weight
        self.shape = frame.shape
        self._spectrum = scipy.fft.rfft2(f)
        self._norm = float(np.linalg.norm(f))

    def correlate(self, template: np.ndarray) -> np.ndarray:
        """Normalized circular cross-correlation (H, W), zero lag at [0, 0].

        Entry (r, c) measures how well the template displaced by (c, r) pixels (wrapped)
        matches.
        """
        window = _hann(self.shape)
        template = np.asarray(template, dtype=np.float32)
        t = (template - np.sum(template * window) / np.sum(window)) * window
        spectrum = self._spectrum * np.conj(scipy.fft.rfft2(t))
        correlation = scipy.fft.irfft2(spectrum, s=self.shape)
        return correlation / max(self._norm * float(np.linalg.norm(t)), np.finfo(np.float32).tiny)

    def shift(self, template: np.ndarray) -> tuple[tuple[float, float], float]:
        """Drift (dx, dy) px of the frame relative to `template`, and the normalized peak."""
        correlation = self.correlate(template)
        rows, cols = correlation.shape
        r, c = np.unravel_index(int(np.argmax(correlation)), correlation.shape)
        peak = float(correlation[r, c])
        dy = _parabola_offset(correlation[r - 1, c], peak, correlation[(r + 1) % rows, c])
        dx = _parabola_offset(correlation[r, c - 1], peak, correlation[r, (c + 1) % cols])
        wrap_r = r - rows if r > rows // 2 else r
        wrap_c = c - cols if c > cols // 2 else c
        return (wrap_c + dx, wrap_r + dy), peak


def coarse_shift(
    frame: np.ndarray, template: np.ndarray, valid: np.ndarray | None = None
) -> tuple[tuple[float, float], float]:
    """Drift (dx, dy) px of `frame` relative to `template`, and the normalized peak height."""
    return Correlator(frame, valid).shift(template)


def coarse_match(
    frame: np.ndarray, template: Template, scales: np.ndarray, valid: np.ndarray | None = None
) -> CoarseMatch:
    """The trial scale whose template correlates best with `frame`, with its drift."""
    correlator = Correlator(frame, valid)
    best = CoarseMatch(float(scales[0]), (0.0, 0.0), -math.inf)
    for scale in scales:
        drift, peak = correlator.shift(template.render(float(scale), (0.0, 0.0)))
        if peak > best.peak:
            best = CoarseMatch(float(scale), drift, peak)
    return best


def _centred_window(shape: tuple[int, int], size_px: int) -> Window:
    rows, cols = shape
    top, left = max((rows - size_px) // 2, 0), max((cols - size_px) // 2, 0)
    return slice(top, rows - top), slice(left, cols - left)


def track(
    frame: np.ndarray,
    template: Template,
    scale: float,
    drift_px: tuple[float, float],
    valid: np.ndarray | None = None,
) -> CoarseMatch:
    """Coarse drift of `frame` near a predicted (`scale`, `drift_px`).

    The template is rendered at the prediction on a centred crop of at most `TRACK_CROP_PX`
    a side, and the crop of the frame is correlated with it: the peak is the correction to the
    predicted drift. Falls back to the full-frame search when the crop finds no clear peak.
    """
    window = _centred_window(frame.shape, TRACK_CROP_PX)
    crop_valid = None if valid is None else valid[window]
    correction, peak = Correlator(frame[window], crop_valid).shift(
        template.render(scale, drift_px, window)
    )
    if peak < MIN_PEAK:
        return coarse_match(frame, template, np.array([scale]), valid)
    return CoarseMatch(scale, (drift_px[0] + correction[0], drift_px[1] + correction[1]), peak)


@dataclass(frozen=True)
class _Normal:
    """What one Gauss–Newton step needs from one render, at gain and offset solved exactly.

    Parameters are (gain a, offset b, M, dx, dy); `normal` is JᵀJ and `gradient` Jᵀr for the
    residual r = frame − a·T − b over the valid pixels of the window, `cost` = |r|².
    """

    gain: float
    offset: float
    cost: float
    count: float
    normal: np.ndarray
    gradient: np.ndarray

    # Rows of the product matrix: T, ∂T/∂M, ∂T/∂dx, ∂T/∂dy, 1 (valid), frame.
    _ORDER = (0, 4, 1, 2, 3)

    @classmethod
    def from_products(cls, products: np.ndarray) -> _Normal:
        """From the 6×6 inner products of (T, ∂T/∂M, ∂T/∂dx, ∂T/∂dy, 1, frame)."""
        g = products
        gain, offset = np.linalg.solve([[g[0, 0], g[0, 4]], [g[0, 4], g[4, 4]]], g[[0, 4], 5])
        cost = (
            g[5, 5]
            - 2 * gain * g[0, 5]
            - 2 * offset * g[4, 5]
            + gain**2 * g[0, 0]
            + 2 * gain * offset * g[0, 4]
            + offset**2 * g[4, 4]
        )
        order = list(cls._ORDER)
        factor = np.array([1.0, 1.0, gain, gain, gain])
        normal = g[np.ix_(order, order)] * np.outer(factor, factor)
        gradient = factor * (g[order, 5] - gain * g[order, 0] - offset * g[order, 4])
        return cls(float(gain), float(offset), max(float(cost), 0.0), g[4, 4], normal, gradient)

    def step(self, damping: float) -> np.ndarray:
        """Levenberg-damped step in (M, dx, dy)."""
        damped = self.normal + damping * np.diag(np.diag(self.normal))
        return np.linalg.solve(damped, self.gradient)[2:]


class _WindowProducts:
    """The frame on a window, ready to be multiplied with renders of the template there.

    One matrix product per render gives every inner product the step needs (float64: the
    gradient comes from differences of large sums).
    """

    def __init__(self, frame: np.ndarray, valid: np.ndarray | None) -> None:
        self.weight = None if valid is None or valid.all() else valid.ravel().astype(np.float64)
        self.rows = np.empty((6, frame.size))
        self.rows[4] = 1.0 if self.weight is None else self.weight
        self.rows[5] = frame.ravel()
        if self.weight is not None:
            self.rows[5] *= self.weight

    def normal(self, rendered: Rendered) -> _Normal:
        images = (rendered.values, rendered.d_scale, rendered.d_dx, rendered.d_dy)
        for row, image in zip(self.rows, images, strict=False):
            row.reshape(image.shape)[...] = image
        if self.weight is not None:
            self.rows[:4] *= self.weight
        return _Normal.from_products(self.rows @ self.rows.T)


def _gauss_newton(
    evaluate: Callable[[np.ndarray], _Normal], params: np.ndarray, max_iterations: int
) -> tuple[np.ndarray, _Normal, int, bool]:
    """Levenberg-damped Gauss–Newton from `params`: (params, last accepted state, steps, done)."""
    current = evaluate(params)
    damping, iteration = 1e-6, 0
    for iteration in range(1, max_iterations + 1):
        step = current.step(damping)
        if abs(step[0]) < SCALE_TOLERANCE * params[0] and np.max(np.abs(step[1:])) < (
            DRIFT_TOLERANCE_PX
        ):
            return params + step, current, iteration, True
        trial = evaluate(params + step)
        if trial.cost <= current.cost:
            params, current = params + step, trial
            damping = max(damping / 10, 1e-9)
        else:
            damping *= 10
            if damping > 1e6:
                break
    return params, current, iteration, False


def refine(
    frame: np.ndarray,
    template: Template,
    scale: float,
    drift_px: tuple[float, float],
    valid: np.ndarray | None = None,
    max_iterations: int = MAX_ITERATIONS,
) -> FrameFit:
    """Least-squares scale and drift of `frame` against `template`, from a starting point.

    The fit uses the pixels the pattern covers at the start, grown by `WINDOW_MARGIN_PX`
    (elsewhere the template and its derivatives vanish). A step below the tolerances ends the
    iteration and is taken without another render.
    """
    window = template.support_window(scale, drift_px, WINDOW_MARGIN_PX)
    products = _WindowProducts(
        np.asarray(frame[window], dtype=np.float64), None if valid is None else valid[window]
    )
    params = np.array([scale, drift_px[0], drift_px[1]], dtype=np.float64)

    def evaluate(p: np.ndarray) -> _Normal:
        return products.normal(template.render_with_gradient(p[0], (p[1], p[2]), window))

    try:
        params, current, iteration, converged = _gauss_newton(evaluate, params, max_iterations)
    except np.linalg.LinAlgError:  # a degenerate window: no pattern left to fit
        return FrameFit(scale, (drift_px[0], drift_px[1]), 0.0, 0.0, math.inf, 0, False)
    gain = current.gain
    rms = math.sqrt(current.cost / current.count) / abs(gain) if gain else math.inf
    return FrameFit(
        float(params[0]),
        (float(params[1]), float(params[2])),
        gain,
        current.offset,
        rms,
        iteration,
        converged and gain > 0,
    )


def _blurred(frame: np.ndarray) -> np.ndarray:
    centred = frame.astype(np.float32) - float(np.mean(frame))
    return scipy.ndimage.gaussian_filter(centred, ECC_BLUR_SIGMA_PX, mode="constant")


def register_pair(
    reference: np.ndarray,
    moving: np.ndarray,
    ratio_guess: float,
    drift_reference_px: tuple[float, float],
    drift_moving_px: tuple[float, float],
) -> tuple[float, tuple[float, float]] | None:
    """ECC affine registration of `moving` against `reference`; None when ECC does not converge.

    Returns the relative scale √det A = M_moving / M_reference and the drift difference
    d_moving − ratio·d_reference (px) read from the warp about the sensor centre.
    """
    rows, cols = reference.shape
    centre = np.array([(cols - 1) / 2, (rows - 1) / 2])
    # ECC runs on a centred crop; frame pixel x is x − origin in the crop, so a frame warp
    # x' = A·x + t reads t_crop = t + A·origin − origin there.
    top, left = max((rows - ECC_CROP_PX) // 2, 0), max((cols - ECC_CROP_PX) // 2, 0)
    crop = (slice(top, rows - top), slice(left, cols - left))
    origin = np.array([left, top], dtype=np.float64)
    expected = np.array(drift_moving_px) - ratio_guess * np.array(drift_reference_px)
    warp = np.zeros((2, 3), np.float32)
    warp[:, :2] = ratio_guess * np.eye(2)
    warp[:, 2] = (centre - origin) * (1 - ratio_guess) + expected
    criteria = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, ECC_MAX_ITERATIONS, ECC_EPSILON)
    try:
        # OpenCV takes inputMask None with gaussFiltSize; its stubs accept None only without it.
        _, warp = cv2.findTransformECC(  # type: ignore[call-overload]
            _blurred(reference[crop]),
            _blurred(moving[crop]),
            warp,
            cv2.MOTION_AFFINE,
            criteria,
            None,
            1,
        )
    except cv2.error as exc:
        if "StsNoConv" in str(exc) or "converge" in str(exc).lower():
            return None
        raise
    linear_part = warp[:, :2].astype(np.float64)
    ratio = math.sqrt(abs(np.linalg.det(linear_part)))
    translation = warp[:, 2].astype(np.float64) + origin - linear_part @ origin
    shift = translation - centre + linear_part @ centre
    return ratio, (float(shift[0]), float(shift[1]))


TemplateFor = Callable[[int, float], Template]
"""Template for frame k at an estimated scale (a diffraction-aware template depends on it)."""


def _trial_scales(centre: float, half_width: float, step: float) -> np.ndarray:
    count = max(1, round(half_width / step))
    return centre + step * np.arange(-count, count + 1)


def _first_guess(
    frames: Preprocessed,
    order: np.ndarray,
    template_for: TemplateFor,
    nominal: np.ndarray,
    search_rel: float,
) -> CoarseMatch:
    k = int(order[0])
    template = template_for(k, float(nominal[k]))
    broad = coarse_match(
        frames.frames[k],
        template,
        _trial_scales(nominal[k], search_rel * nominal[k], 2e-3),
        frames.valid[k],
    )
    fine = _trial_scales(broad.scale, 2e-3, 5e-4)
    return coarse_match(frames.frames[k], template, fine, frames.valid[k])


def _predicted_scale(
    stage_mm: np.ndarray, done: list[int], scales: dict[int, float], k: int, nominal: np.ndarray
) -> float:
    if len(done) >= 2:
        a, b = done[-2], done[-1]
        if stage_mm[b] != stage_mm[a]:
            slope = (scales[b] - scales[a]) / (stage_mm[b] - stage_mm[a])
            return scales[b] + slope * (stage_mm[k] - stage_mm[b])
    if done:
        return scales[done[-1]] * nominal[k] / nominal[done[-1]]
    return float(nominal[k])


def fit_frame(
    frame: np.ndarray,
    template: Template,
    scale: float,
    drift_px: tuple[float, float],
    valid: np.ndarray | None = None,
) -> tuple[CoarseMatch, FrameFit | None]:
    """One frame from a predicted scale and drift: `track`, then `refine` (None: no PSF)."""
    match = track(frame, template, scale, drift_px, valid)
    if match.peak < MIN_PEAK:
        return match, None
    return match, refine(frame, template, match.scale, match.drift_px, valid)


def register_frames(
    frames: Preprocessed,
    stage_mm: np.ndarray,
    template_for: TemplateFor,
    nominal_scale: np.ndarray,
    search_rel: float = 0.03,
) -> StackRegistration:
    """Absolute registration of every frame, then neighbour checks and flags.

    `nominal_scale` (N,) is the scale expected from the nominal geometry; the first frame (in
    stage order) is searched within ±`search_rel` of it, the others start from the trend.
    """
    n = len(frames.frames)
    stage_mm = np.asarray(stage_mm, dtype=np.float64)
    nominal = np.asarray(nominal_scale, dtype=np.float64)
    order = np.argsort(stage_mm, kind="stable")
    flags: list[list[str]] = [[] for _ in range(n)]
    fits: dict[int, FrameFit] = {}
    peaks = np.zeros(n)
    good_scales: dict[int, float] = {}
    good: list[int] = []
    first = _first_guess(frames, order, template_for, nominal, search_rel)
    last_drift = first.drift_px
    for k in map(int, order):
        frame, valid = frames.frames[k], frames.valid[k]
        if frames.saturated_fraction[k] > MAX_SATURATED_FRACTION:
            flags[k].append(FrameFlag.SATURATED)
        if good:
            guess = _predicted_scale(stage_mm, good, good_scales, k, nominal)
        else:
            guess = first.scale * nominal[k] / nominal[int(order[0])]
        template = template_for(k, guess)
        fit: FrameFit | None
        if k == int(order[0]):
            match, fit = first, refine(frame, template, first.scale, first.drift_px, valid)
        else:
            match, fit = fit_frame(frame, template, guess, last_drift, valid)
        peaks[k] = match.peak
        if fit is None:
            flags[k].append(FrameFlag.NO_PSF)
            fits[k] = FrameFit(match.scale, match.drift_px, 0.0, 0.0, math.inf, 0, False)
            continue
        template_refit = template_for(k, fit.scale)
        if template_refit is not template:
            fit = refine(frame, template_refit, fit.scale, fit.drift_px, valid)
        fits[k] = fit
        if not fit.converged:
            flags[k].append(FrameFlag.NO_CONVERGENCE)
        elif not flags[k]:
            good.append(k)
            good_scales[k] = fit.scale
            last_drift = fit.drift_px
    _flag_residual_outliers(fits, flags)
    ratio, link_ok = _neighbour_links(frames, order, fits, flags)
    return StackRegistration(
        scale=np.array([fits[k].scale for k in range(n)]),
        drift_px=np.array([fits[k].drift_px for k in range(n)]),
        residual=np.array([fits[k].residual for k in range(n)]),
        peak=peaks,
        flags=[[str(f) for f in fl] for fl in flags],
        gain=np.array([fits[k].gain for k in range(n)]),
        offset=np.array([fits[k].offset for k in range(n)]),
        neighbour_ratio=ratio,
        neighbour_ok=link_ok,
        fits=[fits[k] for k in range(n)],
    )


def _flag_residual_outliers(fits: dict[int, FrameFit], flags: list[list[str]]) -> None:
    clean = [k for k, f in fits.items() if not flags[k]]
    if len(clean) < 3:
        return
    typical = float(np.median([fits[k].residual for k in clean]))
    for k in clean:
        if fits[k].residual > RESIDUAL_OUTLIER_FACTOR * typical:
            flags[k].append(FrameFlag.RESIDUAL_OUTLIER)


def _neighbour_links(
    frames: Preprocessed,
    order: np.ndarray,
    fits: dict[int, FrameFit],
    flags: list[list[str]],
) -> tuple[np.ndarray, np.ndarray]:
    """ECC between consecutive unflagged frames (stage order); flag frames both links reject.

    Returns, per link between order[i] and order[i+1], the ECC scale ratio (NaN where not
    measured) and whether it agreed with the absolute fits.
    """
    candidates = [int(k) for k in order if not flags[int(k)]]
    ratio = np.full(len(order) - 1, np.nan)
    agree = np.ones(len(order) - 1, dtype=bool)
    position = {int(k): i for i, k in enumerate(order)}
    link_ok: dict[int, list[bool]] = {k: [] for k in candidates}
    for a, b in itertools.pairwise(candidates):
        expected = fits[b].scale / fits[a].scale
        result = register_pair(
            frames.frames[a], frames.frames[b], expected, fits[a].drift_px, fits[b].drift_px
        )
        slot = position[a]
        if result is None:
            ok = False
        else:
            ratio[slot] = result[0]
            drift_diff = np.array(fits[b].drift_px) - expected * np.array(fits[a].drift_px)
            ok = (
                abs(result[0] / expected - 1) < NEIGHBOUR_SCALE_TOLERANCE
                and float(np.max(np.abs(np.array(result[1]) - drift_diff)))
                < NEIGHBOUR_DRIFT_TOLERANCE_PX
            )
        agree[slot] = ok
        link_ok[a].append(ok)
        link_ok[b].append(ok)
    for k, links in link_ok.items():
        if links and not any(links):
            flags[k].append(FrameFlag.NEIGHBOUR_MISMATCH)
    return ratio, agree
