"""Smooth models of a calibration (DESIGN.md §4), fitted to the per-frame results.

Scale. A point source on the axis at depth z_s, sensor at gap D = D0 + g·s (s the stage reading
in mm) gives the absolute scale M = 1 + (D0 + g·s)/z_s, linear in s. A straight-line fit
M ≈ α + β·s gives D0 = (α − 1)·z_s and g = β·z_s when z_s is known. Scale alone cannot fix an
absolute length (D0, g and z_s can all be multiplied by one factor), so with two source depths
the *difference* of the depths is taken as known (the source moved by a measured distance) and
z_s, D0 and g are fitted jointly; the depths given only start that fit.

Drift. Each drift component (pixels) is a polynomial of low degree in the gap, on the
normalized variable t = (D − centre)/half_range, optionally plus a periodic lead-screw term
a·sin(2π s/lead) + b·cos(2π s/lead). The gap is the scale model's D0 + g·s of each frame (the
gap reconstruction evaluates the model at), not the frame's own noisier measured gap.

The lead-screw period `lead_mm` is in stage readings: the stage reading per turn of the screw
(the controller's steps per turn over its steps per mm), whatever the steps-per-mm error; the
carriage moves |g|·lead_mm per turn (DESIGN.md §4). `LeadFit` says what the fit does with it:
REFINE (the default) fits it within ±`LEAD_BRACKET_REL` of the period given, so that a period
quoted as carriage travel per turn, which differs by the steps-per-mm error, fits too; HOLD
keeps the period given; SEARCH, with none given, searches between 1.5 periods over the stage
span and twice the widest stage step. With no period given and no search there is no periodic
term. Fitting minimizes the weighted residual of the linear fit at each period (variable
projection): a scan, then a bounded one-dimensional refinement, in `LEAD_PASSES` passes whose
weights are the robust fit's at the previous best period (the first, the polynomial's alone), so
that an outlying frame cannot choose the period. A fitted term that does not lower the residual
significantly (an F test) is dropped, the given period kept if any, with a warning.

Every fit is robust: iteratively reweighted least squares with Huber weights at `HUBER_K`
robust standard deviations.

Uncertainties. The scale fit gives each fitted parameter a standard uncertainty from its
least-squares covariance, σ²·(JᵀJ)⁻¹ with σ² = RSS/(n − p) (p parameters): for the straight
line with z_s known, σ(D0) = z_s·σ(α) and σ(g) = z_s·σ(β); for two depths, the covariance of
(z_s, D0, g) at the solution. They are None where nothing was fitted (an ideal calibration) or
too few frames leave no degree of freedom; calibrations written before they existed read as None.
"""

from __future__ import annotations

import enum
import math
import warnings
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import scipy.optimize

from zcam.calib.errors import CalibrationError
from zcam.config.errors import InputError

HUBER_K = 1.5
IRLS_ITERATIONS = 20
LEAD_BRACKET_REL = 0.1
"""A given lead-screw period is refined within ±10 % (`LeadFit.REFINE`)."""
LEAD_SCAN_OVERSAMPLING = 8
"""Scan steps of the lead-screw frequency per 1/span of the stage readings."""
LEAD_PASSES = 3
"""Scans of the period, each weighted by the robust fit at the previous one's best."""
LEAD_SIGNIFICANCE_F = 10.0
"""The F statistic a fitted lead-screw term must reach to be kept."""


class LeadFit(enum.Enum):
    """What the drift fit does with the lead-screw period (module docstring)."""

    REFINE = "refine"
    HOLD = "hold"
    SEARCH = "search"


def _at_least(name: str, usable: np.ndarray, count: int) -> None:
    if int(np.count_nonzero(usable)) < count:
        raise InputError(
            f"{name}: expected at least {count} usable (unflagged) positions, got "
            f"{int(np.count_nonzero(usable))}"
        )


@dataclass(frozen=True)
class ScaleModel:
    """M(s) = 1 + (D0 + g·s)/z_s; the gap D(s) = D0 + g·s (mm). z_s None: source at infinity."""

    source_depth_mm: float | None
    gap_at_stage_zero_mm: float
    gap_per_stage_mm: float
    residual_rms: float
    n_used: int
    depth_fitted: bool = False
    second_source_depth_mm: float | None = None
    gap_at_stage_zero_sigma_mm: float | None = None
    gap_per_stage_sigma: float | None = None
    source_depth_sigma_mm: float | None = None

    def scale_at(self, stage_mm: np.ndarray | float, depth_mm: float | None = None) -> np.ndarray:
        """Scale at stage readings `stage_mm`, for the source at `depth_mm` (default z_s)."""
        depth = self.source_depth_mm if depth_mm is None else depth_mm
        gap = np.asarray(self.gap_mm_at(stage_mm))
        return np.ones_like(gap) if depth is None else 1.0 + gap / depth

    def gap_mm_at(self, stage_mm: np.ndarray | float) -> np.ndarray:
        """Gap D (mm) at stage readings `stage_mm`."""
        return self.gap_at_stage_zero_mm + self.gap_per_stage_mm * np.asarray(stage_mm, float)

    def stage_mm_at(self, gap_mm: np.ndarray | float) -> np.ndarray:
        """Stage reading that gives the gap `gap_mm`."""
        return (np.asarray(gap_mm, float) - self.gap_at_stage_zero_mm) / self.gap_per_stage_mm

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> ScaleModel:
        return cls(**data)


def fit_scale(
    stage_mm: np.ndarray, scale: np.ndarray, usable: np.ndarray, source_depth_mm: float
) -> ScaleModel:
    """Line fit of M against s with z_s known."""
    if not (source_depth_mm > 0 and math.isfinite(source_depth_mm)):
        raise InputError(f"source_depth_mm: expected a finite depth > 0, got {source_depth_mm}")
    _at_least("scale fit", usable, 3)
    s, m = np.asarray(stage_mm, float)[usable], np.asarray(scale, float)[usable]
    slope, intercept = np.polyfit(s, m, 1)
    residual = m - (intercept + slope * s)
    sigma_intercept, sigma_slope = _standard_errors(np.stack([np.ones_like(s), s], 1), residual)
    return ScaleModel(
        source_depth_mm=float(source_depth_mm),
        gap_at_stage_zero_mm=float((intercept - 1.0) * source_depth_mm),
        gap_per_stage_mm=float(slope * source_depth_mm),
        residual_rms=float(np.sqrt(np.mean(residual**2))),
        n_used=int(s.size),
        gap_at_stage_zero_sigma_mm=_times(sigma_intercept, source_depth_mm),
        gap_per_stage_sigma=_times(sigma_slope, source_depth_mm),
    )


def _standard_errors(jacobian: np.ndarray, residual: np.ndarray) -> list[float | None]:
    """Standard uncertainty of each parameter of a least-squares fit, from σ²·(JᵀJ)⁻¹ with
    σ² = RSS/(n − p); None for all when n ≤ p or JᵀJ is singular."""
    n, p = jacobian.shape
    if n <= p:
        return [None] * p
    variance = float(residual @ residual) / (n - p)
    try:
        covariance = variance * np.linalg.inv(jacobian.T @ jacobian)
    except np.linalg.LinAlgError:
        return [None] * p
    diagonal = np.diag(covariance)
    return [float(math.sqrt(v)) if v >= 0 and math.isfinite(v) else None for v in diagonal]


def _times(sigma: float | None, factor: float) -> float | None:
    return None if sigma is None else sigma * abs(factor)


def fit_scale_two_depths(
    first: tuple[np.ndarray, np.ndarray, np.ndarray],
    second: tuple[np.ndarray, np.ndarray, np.ndarray],
    depth_mm: float,
    second_depth_mm: float,
) -> ScaleModel:
    """Joint fit of z_s, D0 and g from two stacks (stage_mm, scale, usable) at two depths.

    z2 − z1 = `second_depth_mm` − `depth_mm` is held fixed; z1 is fitted from `depth_mm`.
    """
    separation = second_depth_mm - depth_mm
    if not (depth_mm > 0 and second_depth_mm > 0 and separation != 0):
        raise InputError(
            f"second_depth_mm: expected two different positive depths, got {depth_mm} and "
            f"{second_depth_mm}"
        )
    s1, m1, u1 = (np.asarray(a) for a in first)
    s2, m2, u2 = (np.asarray(a) for a in second)
    _at_least("scale fit (first depth)", u1, 2)
    _at_least("scale fit (second depth)", u2, 2)
    s1, m1, s2, m2 = s1[u1], m1[u1], s2[u2], m2[u2]
    start = fit_scale(np.r_[s1, s2], np.r_[m1, m2], np.ones(s1.size + s2.size, bool), depth_mm)

    def residuals(params: np.ndarray) -> np.ndarray:
        z1, gap0, gain = params
        return np.r_[
            m1 - 1 - (gap0 + gain * s1) / z1, m2 - 1 - (gap0 + gain * s2) / (z1 + separation)
        ]

    guess = np.array([depth_mm, start.gap_at_stage_zero_mm, start.gap_per_stage_mm])
    solution = scipy.optimize.least_squares(residuals, guess, x_scale="jac", xtol=1e-15)
    z1, gap0, gain = solution.x
    sigma_z1, sigma_gap0, sigma_gain = _standard_errors(solution.jac, solution.fun)
    if not (z1 > 0 and z1 + separation > 0):
        raise CalibrationError(
            f"source depths: the two-depth fit gave a non-physical depth ({z1:.4g} mm); check "
            "that the two stacks were taken at the depths given"
        )
    return ScaleModel(
        source_depth_mm=float(z1),
        gap_at_stage_zero_mm=float(gap0),
        gap_per_stage_mm=float(gain),
        residual_rms=float(np.sqrt(np.mean(solution.fun**2))),
        n_used=int(s1.size + s2.size),
        depth_fitted=True,
        second_source_depth_mm=float(z1 + separation),
        gap_at_stage_zero_sigma_mm=sigma_gap0,
        gap_per_stage_sigma=sigma_gain,
        source_depth_sigma_mm=sigma_z1,
    )


@dataclass(frozen=True)
class DriftModel:
    """δ(D) per axis: Σ c_j·t^j + [a·sin(2πs/lead) + b·cos(2πs/lead)], t = (D − centre)/half.

    `coefficients_px` holds (dx, dy) rows of [c_0 … c_degree (, a, b)]; s = (D − D0)/g uses the
    gap mapping stored with the model. `lead_mm` is in stage readings (module docstring);
    `lead_fitted` says whether it was fitted, from `lead_given_mm` when one was given.
    """

    degree: int
    gap_centre_mm: float
    gap_half_range_mm: float
    coefficients_px: tuple[tuple[float, ...], tuple[float, ...]]
    lead_mm: float | None
    gap_at_stage_zero_mm: float
    gap_per_stage_mm: float
    residual_rms_px: tuple[float, float]
    n_used: int
    lead_fitted: bool = False
    lead_given_mm: float | None = None

    @property
    def lead_carriage_mm(self) -> float | None:
        """The carriage travel per lead-screw period, |g|·lead_mm (mm)."""
        return None if self.lead_mm is None else self.lead_mm * abs(self.gap_per_stage_mm)

    def _design(self, gap_mm: np.ndarray) -> np.ndarray:
        stage_mm = (gap_mm - self.gap_at_stage_zero_mm) / self.gap_per_stage_mm
        polynomial = _polynomial(gap_mm, self.degree, self.gap_centre_mm, self.gap_half_range_mm)
        return _with_lead(polynomial, stage_mm, self.lead_mm)

    def drift_px_at(self, gap_mm: np.ndarray | float) -> np.ndarray:
        """Drift (dx, dy) in pixels at gaps `gap_mm`: shape (..., 2)."""
        gap = np.asarray(gap_mm, dtype=np.float64)
        design = self._design(gap.ravel())
        values = design @ np.asarray(self.coefficients_px, dtype=np.float64).T
        return values.reshape(*gap.shape, 2)

    def to_dict(self) -> dict[str, Any]:
        data = asdict(self)
        data["coefficients_px"] = [list(c) for c in self.coefficients_px]
        data["residual_rms_px"] = list(self.residual_rms_px)
        data["lead_carriage_mm"] = self.lead_carriage_mm
        return data

    @classmethod
    def from_dict(cls, data: dict[str, Any], source: str = "drift model") -> DriftModel:
        """The model stored by `to_dict`; refuses a degree its coefficients or its number of
        fitted positions cannot support (InputError naming `source` and the key)."""
        values = dict(data)
        values.pop("lead_carriage_mm", None)
        degree, lead_mm, n_used = data.get("degree"), data.get("lead_mm"), data.get("n_used")
        if type(degree) is not int or degree < 0:
            raise InputError(f"{source}: degree: expected an integer ≥ 0, got {degree!r:.40}")
        if type(n_used) is not int or n_used < 1:
            raise InputError(f"{source}: n_used: expected an integer ≥ 1, got {n_used!r:.40}")
        terms = degree + 1 + (2 if lead_mm is not None else 0)
        if terms >= n_used:
            raise InputError(
                f"{source}: degree: {degree} has {terms} terms, more than the {n_used} fitted "
                "positions can determine"
            )
        rows = data.get("coefficients_px")
        if not (isinstance(rows, list) and len(rows) == 2) or any(
            not isinstance(row, list) or len(row) != terms for row in rows
        ):
            raise InputError(
                f"{source}: coefficients_px: expected two rows of {terms} numbers (degree "
                f"{degree}{', lead-screw term' if lead_mm is not None else ''})"
            )
        values["coefficients_px"] = tuple(tuple(map(float, c)) for c in rows)
        values["residual_rms_px"] = tuple(data["residual_rms_px"])
        return cls(**values)


def _polynomial(gap_mm: np.ndarray, degree: int, centre: float, half: float) -> np.ndarray:
    t = (np.asarray(gap_mm, float) - centre) / half
    return np.stack([t**j for j in range(degree + 1)], axis=-1)


def _with_lead(polynomial: np.ndarray, stage_mm: np.ndarray, lead_mm: float | None) -> np.ndarray:
    if lead_mm is None:
        return polynomial
    angle = 2 * np.pi * np.asarray(stage_mm, float) / lead_mm
    return np.concatenate([polynomial, np.sin(angle)[:, None], np.cos(angle)[:, None]], axis=1)


def _huber_fit(design: np.ndarray, values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Huber IRLS coefficients and the final weights."""
    weights = np.ones(values.size)
    coefficients = np.linalg.lstsq(design, values, rcond=None)[0]
    for _ in range(IRLS_ITERATIONS):
        residual = values - design @ coefficients
        spread = 1.4826 * np.median(np.abs(residual - np.median(residual)))
        if spread <= 0:
            break
        limit = HUBER_K * spread
        weights = np.minimum(1.0, limit / np.maximum(np.abs(residual), 1e-300))
        root = np.sqrt(weights)
        coefficients = np.linalg.lstsq(design * root[:, None], values * root, rcond=None)[0]
    return coefficients, weights


def _huber_weights(design: np.ndarray, drift: np.ndarray) -> np.ndarray:
    """The Huber weights (N, 2) of each axis's robust fit."""
    return np.stack([_huber_fit(design, drift[:, a])[1] for a in range(drift.shape[1])], axis=1)


def _weighted_rss(design: np.ndarray, drift: np.ndarray, weights: np.ndarray) -> float:
    """Σ over both axes of the weighted residual sum of squares of the linear fit."""
    total = 0.0
    for axis in range(drift.shape[1]):
        root = np.sqrt(weights[:, axis])
        solution = np.linalg.lstsq(design * root[:, None], drift[:, axis] * root, rcond=None)
        total += float(np.sum((root * (drift[:, axis] - design @ solution[0])) ** 2))
    return total


def _best_frequency(
    polynomial: np.ndarray,
    stage_mm: np.ndarray,
    drift: np.ndarray,
    weights: np.ndarray,
    bounds: tuple[float, float],
    step: float,
) -> float:
    """The lead-screw frequency (1/mm of stage reading) of least residual within `bounds`:
    a scan at `step`, refined between the neighbours of the best scanned value."""

    def cost(frequency: float) -> float:
        return _weighted_rss(_with_lead(polynomial, stage_mm, 1 / frequency), drift, weights)

    low, high = bounds
    scan = np.linspace(low, high, max(9, math.ceil((high - low) / step) + 1))
    best = int(np.argmin([cost(f) for f in scan]))
    refined = scipy.optimize.minimize_scalar(
        cost,
        bounds=(scan[max(best - 1, 0)], scan[min(best + 1, scan.size - 1)]),
        method="bounded",
        options={"xatol": 1e-10 * high},
    )
    return float(refined.x)


def _fit_lead(
    polynomial: np.ndarray, stage_mm: np.ndarray, drift: np.ndarray, given_mm: float | None
) -> tuple[float | None, bool]:
    """The lead-screw period (stage readings, mm) that fits best and True, or the given one
    (None when none was given) and False when no periodic term is significant (module doc)."""
    span = float(np.ptp(stage_mm))
    widest = float(np.max(np.diff(np.sort(stage_mm)), initial=0.0))
    if given_mm is None:
        bounds = (1.5 / span, 1 / (2 * widest)) if widest > 0 else (1.0, 0.0)
        if not bounds[0] < bounds[1]:
            raise InputError(
                f"lead_mm: the stage readings (span {span:.4g} mm, widest step {widest:.4g} mm) "
                "cannot resolve a lead-screw period; give the period"
            )
    else:
        bounds = (1 / (given_mm * (1 + LEAD_BRACKET_REL)), (1 + LEAD_BRACKET_REL) / given_mm)
    step = 1 / (LEAD_SCAN_OVERSAMPLING * span)
    weights = _huber_weights(polynomial, drift)
    frequency = bounds[0]
    for _ in range(LEAD_PASSES):
        frequency = _best_frequency(polynomial, stage_mm, drift, weights, bounds, step)
        weights = _huber_weights(_with_lead(polynomial, stage_mm, 1 / frequency), drift)
    with_term = _weighted_rss(_with_lead(polynomial, stage_mm, 1 / frequency), drift, weights)
    without = _weighted_rss(polynomial, drift, weights)
    extra = 2 * drift.shape[1] + 1  # sine and cosine per axis, and the period
    dof = drift.size - drift.shape[1] * polynomial.shape[1] - extra
    significance = (without - with_term) / extra / max(with_term / dof, 1e-300)
    keeping = "keeping the given period" if given_mm is not None else "no lead-screw term"
    if not significance >= LEAD_SIGNIFICANCE_F:
        warnings.warn(
            f"lead_mm: no significant periodic drift found (F = {significance:.3g} < "
            f"{LEAD_SIGNIFICANCE_F:g}); {keeping}",
            stacklevel=3,
        )
        return given_mm, False
    edge = min(frequency - bounds[0], bounds[1] - frequency) < 1e-6 * frequency
    if edge:
        warnings.warn(
            f"lead_mm: the fitted period {1 / frequency:.6g} mm lies at the edge of the range "
            f"searched ({1 / bounds[1]:.6g}–{1 / bounds[0]:.6g} mm); the true one may lie beyond",
            stacklevel=3,
        )
    return 1 / frequency, True


def fit_drift(
    gap_mm: np.ndarray,
    stage_mm: np.ndarray,
    drift_px: np.ndarray,
    usable: np.ndarray,
    scale_model: ScaleModel,
    degree: int = 2,
    lead_mm: float | None = None,
    lead_fit: LeadFit = LeadFit.REFINE,
) -> DriftModel:
    """Robust polynomial (+ optional lead-screw term) fit of drift (N, 2) against gap (N,).

    `lead_mm` is the lead-screw period in stage readings, refined or held by `lead_fit`; with
    none, `LeadFit.SEARCH` searches for it (module docstring).
    """
    if degree < 0:
        raise InputError(f"drift degree: expected ≥ 0, got {degree}")
    if lead_mm is not None and not (lead_mm > 0 and math.isfinite(lead_mm)):
        raise InputError(f"lead_mm: expected a lead-screw period > 0, got {lead_mm}")
    if lead_fit is LeadFit.SEARCH and lead_mm is not None:
        raise InputError("lead_mm: a search for the period takes none (give it to refine it)")
    fitting = lead_fit is LeadFit.SEARCH or (lead_fit is LeadFit.REFINE and lead_mm is not None)
    periodic = lead_mm is not None or fitting
    n_terms = degree + 1 + (2 if periodic else 0) + (1 if fitting else 0)
    _at_least("drift fit", usable, n_terms + 1)
    gap = np.asarray(gap_mm, float)[usable]
    stage = np.asarray(stage_mm, float)[usable]
    drift = np.asarray(drift_px, float)[usable]
    centre = float((gap.max() + gap.min()) / 2)
    half = float(max((gap.max() - gap.min()) / 2, 1e-12))
    polynomial = _polynomial(gap, degree, centre, half)
    lead, fitted = _fit_lead(polynomial, stage, drift, lead_mm) if fitting else (lead_mm, False)
    design = _with_lead(polynomial, stage, lead)
    coefficients = [_huber_fit(design, drift[:, axis])[0] for axis in range(2)]
    residual = drift - np.stack([design @ c for c in coefficients], axis=1)
    rms = np.sqrt(np.mean(residual**2, axis=0))
    return DriftModel(
        degree=degree,
        gap_centre_mm=centre,
        gap_half_range_mm=half,
        coefficients_px=(tuple(map(float, coefficients[0])), tuple(map(float, coefficients[1]))),
        lead_mm=lead,
        gap_at_stage_zero_mm=scale_model.gap_at_stage_zero_mm,
        gap_per_stage_mm=scale_model.gap_per_stage_mm,
        residual_rms_px=(float(rms[0]), float(rms[1])),
        n_used=int(gap.size),
        lead_fitted=fitted,
        lead_given_mm=lead_mm,
    )
