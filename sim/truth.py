"""The simulated rig's imperfections: the truth a calibration must recover (truth.json).

Mechanics (shared with the controller emulators): the emulator applies the steps-per-mm error
and backlash and reports `carriage_mm()`, the true physical carriage travel from stage zero. The
true gap is then

    D_true = D0_true + sign(gap_per_stage_mm) · carriage_mm

so, ignoring backlash, a stage reading s gives D = D0_true + g·s with
g = sign(gap_per_stage_mm)·(1 + steps_error_rel) (DESIGN.md §4).

Drift, in pixels, is the shift of the image content on the sensor along (columns, rows), see
sim.render: δ(D) = Σ_k c_k·ξ^k + A·sin(2π·s/lead + φ), k = 1..order, with
ξ = (D − drift_reference_gap_mm) / drift_scale_mm (ξ ∈ [−1, 1] over the plan's gap range), so the
smooth part vanishes at the reference gap and peaks at `drift_px` in magnitude. The lead-screw
term follows the screw's turns, so its period `lead_mm` is in stage readings (DESIGN.md §4):
s = carriage/(1 + steps_error_rel) is the stage reading whose steps turn the screw that far, and
the carriage moves lead_mm·(1 + steps_error_rel) per period (`lead_carriage_mm`). Tilt is the
sensor's tangent about each axis: the gap at sensor point p is D + tilt_x·p_x + tilt_y·p_y.
Every value is drawn from the profile's `sim.seed`; zero magnitudes give an ideal rig.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from zcam.config.errors import InputError
from zcam.config.optics import GeometrySettings
from zcam.config.plan import PlanSettings
from zcam.config.sim import TruthSettings

TRUTH_SCHEMA = 2
"""2: `lead_mm` in stage readings. A schema 1 truth.json gave it in carriage travel; reading one
converts it (the same drift)."""


@dataclass(frozen=True)
class Truth:
    """Every imperfection of one simulated rig (lengths in mm, drift in pixels)."""

    gap_at_stage_zero_mm: float
    nominal_gap_at_stage_zero_mm: float
    gap_per_stage_mm: float
    steps_error_rel: float
    backlash_mm: float
    drift_reference_gap_mm: float
    drift_scale_mm: float
    drift_x_coefficients_px: tuple[float, ...]
    drift_y_coefficients_px: tuple[float, ...]
    leadscrew_px: tuple[float, float]
    leadscrew_phase_rad: tuple[float, float]
    lead_mm: float
    tilt: tuple[float, float]
    seed: int

    @property
    def direction(self) -> float:
        """sign(gap_per_stage_mm): +1 when a positive stage move opens the gap."""
        return math.copysign(1.0, self.gap_per_stage_mm)

    @property
    def gain(self) -> float:
        """g of D = D0 + g·s for stage readings s (backlash aside)."""
        return self.direction * (1.0 + self.steps_error_rel)

    def true_gap_mm(self, carriage_mm: float) -> float:
        """True gap for the true carriage travel from stage zero."""
        return self.gap_at_stage_zero_mm + self.direction * carriage_mm

    def carriage_mm(self, gap_mm: float) -> float:
        """True carriage travel that gives a true gap."""
        return (gap_mm - self.gap_at_stage_zero_mm) * self.direction

    @property
    def lead_carriage_mm(self) -> float:
        """Carriage travel per lead-screw period (mm)."""
        return self.lead_mm * (1.0 + self.steps_error_rel)

    def stage_mm(self, gap_mm: float) -> float:
        """The stage reading whose steps bring the carriage to a true gap (backlash aside)."""
        return self.carriage_mm(gap_mm) / (1.0 + self.steps_error_rel)

    def drift_px(self, gap_mm: float) -> tuple[float, float]:
        """Lateral drift (dx, dy) in pixels at a true gap."""
        xi = (gap_mm - self.drift_reference_gap_mm) / self.drift_scale_mm
        angle = 2 * math.pi * self.stage_mm(gap_mm) / self.lead_mm
        drift = []
        for coefficients, amplitude, phase in zip(
            (self.drift_x_coefficients_px, self.drift_y_coefficients_px),
            self.leadscrew_px,
            self.leadscrew_phase_rad,
            strict=True,
        ):
            smooth = sum(c * xi ** (k + 1) for k, c in enumerate(coefficients))
            drift.append(smooth + amplitude * math.sin(angle + phase))
        return (drift[0], drift[1])

    def to_json(self, path: str | Path) -> Path:
        """Write truth.json (a file path, or a folder to write truth.json into)."""
        target = Path(path)
        if target.is_dir():
            target = target / "truth.json"
        record = {
            "schema": TRUTH_SCHEMA,
            **asdict(self),
            "gain": self.gain,
            "lead_carriage_mm": self.lead_carriage_mm,
        }
        target.write_text(json.dumps(record, indent=2) + "\n", encoding="utf-8")
        return target

    @classmethod
    def from_json(cls, path: str | Path) -> Truth:
        """Read a truth.json written by `to_json`."""
        record = json.loads(Path(path).read_text(encoding="utf-8"))
        schema = record.pop("schema", None)
        if schema not in (1, TRUTH_SCHEMA):
            raise InputError(f"{path}: expected a truth.json of schema 1 or {TRUTH_SCHEMA}")
        if schema == 1:
            record["lead_mm"] = record["lead_mm"] / (1.0 + record["steps_error_rel"])
        record.pop("gain", None)
        record.pop("lead_carriage_mm", None)
        tuples = (
            "drift_x_coefficients_px",
            "drift_y_coefficients_px",
            "leadscrew_px",
            "leadscrew_phase_rad",
            "tilt",
        )
        fields: dict[str, Any] = {k: tuple(v) if k in tuples else v for k, v in record.items()}
        try:
            return cls(**fields)
        except TypeError as exc:
            raise InputError(f"{path}: not a truth.json zcam wrote ({exc})") from None


def _smooth_drift(rng: np.random.Generator, peak_px: float, order: int) -> tuple[float, ...]:
    """Polynomial coefficients c_1..c_order whose |Σ c_k ξ^k| peaks at `peak_px` on [−1, 1]."""
    coefficients = rng.standard_normal(order)
    xi = np.linspace(-1, 1, 201)
    values = sum(c * xi ** (k + 1) for k, c in enumerate(coefficients))
    scale = peak_px / np.max(np.abs(values)) if peak_px > 0 else 0.0
    return tuple(float(c * scale) for c in coefficients)


def _pair(values: np.ndarray) -> tuple[float, float]:
    first, second = values
    return float(first), float(second)


def truth_from_settings(
    settings: TruthSettings, geometry: GeometrySettings, plan: PlanSettings, seed: int
) -> Truth:
    """Draw the imperfections of a rig from its magnitudes and seed."""
    rng = np.random.default_rng([seed, 0x7A7])
    gap_offset = settings.gap_error_mm * rng.choice([-1.0, 1.0]) * rng.uniform(0.5, 1.0)
    gaps = plan.gaps_mm if plan.spacing == "explicit" else (plan.gap_near_mm, plan.gap_far_mm)
    near, far = min(gaps), max(gaps)
    tilt_angle = rng.uniform(0, 2 * math.pi)
    return Truth(
        gap_at_stage_zero_mm=geometry.gap_at_stage_zero_mm + float(gap_offset),
        nominal_gap_at_stage_zero_mm=geometry.gap_at_stage_zero_mm,
        gap_per_stage_mm=geometry.gap_per_stage_mm,
        steps_error_rel=settings.steps_error_rel,
        backlash_mm=settings.backlash_mm,
        drift_reference_gap_mm=(near + far) / 2,
        drift_scale_mm=max((far - near) / 2, 1e-3),
        drift_x_coefficients_px=_smooth_drift(rng, settings.drift_px, settings.drift_order),
        drift_y_coefficients_px=_smooth_drift(rng, settings.drift_px, settings.drift_order),
        leadscrew_px=(settings.leadscrew_px, settings.leadscrew_px),
        leadscrew_phase_rad=_pair(rng.uniform(0, 2 * math.pi, 2)),
        lead_mm=settings.lead_mm,
        tilt=(settings.tilt * math.cos(tilt_angle), settings.tilt * math.sin(tilt_angle)),
        seed=seed,
    )


def ideal_truth(geometry: GeometrySettings | None = None) -> Truth:
    """An ideal rig: the nominal geometry, no drift, no error."""
    geometry = geometry or GeometrySettings()
    return truth_from_settings(TruthSettings(), geometry, PlanSettings(), seed=0)
