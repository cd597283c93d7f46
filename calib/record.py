"""The Calibration record (`calibration.json`), and `calibrate`, which makes one from a stack.

A calibration holds, per axial position k (in the stack's frame order): the stage reading
`stage_mm[k]`, the true gap `gaps_mm[k]` (mm), the absolute PSF `scale[k]`, the drift
`drift_px[k]` = (dx, dy) in pixels (the shift of the image content on the sensor along columns
and rows), the fit `residual[k]` (RMS in units of mask transmission) and `flags[k]` (empty for
a frame used in the models). It also holds the smooth models (`calib.models`) with their
coefficients and residual RMS, the sensor's pixel pitch and frame shape, and the inputs. The drift
model's lead-screw period `lead_mm` is in stage readings (DESIGN.md §4), whether given or fitted
(`lead_fitted`, from `lead_given_mm`); `lead_carriage_mm` beside it is the carriage travel per
period, |g|·lead_mm, for reading only.

The gap of an unflagged frame is measured, D_k = z_s·(M_k − 1); a flagged frame takes the
model's D0 + g·s_k. An ideal calibration (`ideal_calibration`) takes the run's gaps as exact
and has no drift.

The inputs name the mask the calibration was fitted on (`mask`, `mask_pitch_mm` and
`mask_sha256`, a fingerprint of its cells); `check_fitted_mask` refuses the calibration for a
run through another mask.

The file is JSON with `schema` = "zcam.calibration" and `schema_version` (2 adds the
lead-screw fields; a version 1 file reads as one whose period, if any, was held fixed: its
`lead_mm` was in stage readings too); a reader refuses a newer version or another schema, and a
file whose structure is not what `to_dict` writes with an InputError naming the file and the key
(a drift degree its coefficients or fitted positions cannot support included).

Run paths. The inputs' `run` and `second_run` (the point-source runs) are stored relative to the
calibration file's own folder (`write`), so the file and its runs can move together and be used
from any working folder; `read` makes them absolute again against that folder. An absolute path
in a file is kept; a relative one that is not found beside the file (a file written before this
rule, relative to the working folder of the time) is kept as written.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from zcam.calib.models import (
    DriftModel,
    LeadFit,
    ScaleModel,
    fit_drift,
    fit_scale,
    fit_scale_two_depths,
)
from zcam.calib.preprocess import preprocess_stack
from zcam.calib.register import StackRegistration, register_frames
from zcam.calib.template import DiffractionTemplates, Template
from zcam.config.arguments import as_path, checked_bool
from zcam.config.errors import InputError
from zcam.config.files import software_version, write_json_atomic
from zcam.config.names import setting
from zcam.recon.masks import Mask

SCHEMA = "zcam.calibration"
SCHEMA_VERSION = 2
MIN_POSITIONS = 3
MAX_FILE_BYTES = 256 * 2**20
"""The largest calibration file read: 10⁵ positions take about 30 MB."""
RUN_PATH_KEYS = ("run", "second_run")
"""The inputs that name run folders, stored relative to the calibration file's folder."""


def mask_sha256(mask: Mask) -> str:
    """A fingerprint of a mask's cells (shape and float64 values), whatever its name."""
    digest = hashlib.sha256(np.asarray(mask.shape, dtype=np.int64).tobytes())
    digest.update(np.ascontiguousarray(mask.cells, dtype=np.float64).tobytes())
    return digest.hexdigest()


def mask_inputs(mask: Mask) -> dict[str, Any]:
    """What a calibration records of the mask it was fitted on: name, pitch, fingerprint."""
    return {"mask": mask.name, "mask_pitch_mm": mask.pitch_mm, "mask_sha256": mask_sha256(mask)}


def check_fitted_mask(calibration: Calibration, mask: Mask, where: str, source: str) -> None:
    """Refuse a calibration fitted on another mask than `mask` (a run's, named `where`).

    The fingerprints decide where the calibration has one; a calibration written before them
    is compared by name (a named mask's, not a file's) and pitch; one that records no mask (an
    ideal calibration made outside `zcam calibrate`) is not checked.
    """
    inputs = calibration.inputs
    name, pitch_mm = inputs.get("mask"), inputs.get("mask_pitch_mm")
    if not isinstance(name, str):
        return
    fingerprint = inputs.get("mask_sha256")
    if isinstance(fingerprint, str):
        same = fingerprint == mask_sha256(mask)
    else:
        same = Path(name).suffix != "" or name == mask.name
    if isinstance(pitch_mm, int | float) and not math.isclose(
        pitch_mm, mask.pitch_mm, rel_tol=1e-9
    ):
        same = False
    if not same:
        raise InputError(
            f"{where}: mask {mask.name} ({mask.pitch_mm} mm cells) is not the mask the "
            f"calibration {source} was fitted on, {name} ({pitch_mm} mm cells); calibrate with a "
            "point-source run through this mask"
        )


def _relative_to(folder: Path, path_text: str) -> str:
    """`path_text` (relative to the working folder, or absolute) relative to `folder`."""
    return os.path.relpath(os.path.abspath(path_text), os.path.abspath(folder))


def _resolved_against(folder: Path, path_text: str) -> str:
    """A stored run path as an absolute path (see the module docstring)."""
    path = Path(path_text)
    if path.is_absolute():
        return path_text
    beside = folder / path
    return os.path.abspath(beside) if beside.exists() or not path.exists() else path_text


@dataclass
class Calibration:
    """A calibration of the rig from a point-source stack: per position k the stage reading
    `stage_mm[k]`, true gap `gaps_mm[k]`, scale, drift (dx, dy) pixels, residual and flags, and
    the smooth models fitted to them (`scale_model`: D = D0 + g·s; `drift_model`), with the
    sensor's pixel pitch and frame shape (see the module docstring).

    Get one with `zcam.calibrate(run, source_depth_mm=...)` from a point-source run,
    `Calibration.read("calibration.json")` from a file, or `ideal_calibration` (exact gaps, no
    drift; `zcam calibrate --ideal`). `write(path)` saves it (run paths relative to the file).

    Main methods: `gap_mm_at(stage_mm)` and `drift_px_at(gap_mm)` evaluate the models where a
    reconstruction needs them; `usable` marks the positions the models were fitted to;
    `to_dict`/`from_dict` are the JSON form.
    """

    stage_mm: np.ndarray
    gaps_mm: np.ndarray
    scale: np.ndarray
    drift_px: np.ndarray
    residual: np.ndarray
    flags: list[list[str]]
    pixel_pitch_mm: float
    frame_shape: tuple[int, int]
    scale_model: ScaleModel
    drift_model: DriftModel
    kind: str = "measured"
    inputs: dict[str, Any] = field(default_factory=dict)
    software_version: str = field(default_factory=software_version)

    @property
    def usable(self) -> np.ndarray:
        """Positions without flags (those the models were fitted to)."""
        return np.array([not f for f in self.flags], dtype=bool)

    def gap_mm_at(self, stage_mm: np.ndarray | float) -> np.ndarray:
        """Gap (mm) at stage readings, from the scale model: D0 + g·s."""
        return self.scale_model.gap_mm_at(stage_mm)

    def drift_px_at(self, gap_mm: np.ndarray | float) -> np.ndarray:
        """Drift (dx, dy) in pixels at gaps (mm), from the drift model: shape (..., 2)."""
        return self.drift_model.drift_px_at(gap_mm)

    def to_dict(self) -> dict[str, Any]:
        return {
            "schema": SCHEMA,
            "schema_version": SCHEMA_VERSION,
            "kind": self.kind,
            "software_version": self.software_version,
            "pixel_pitch_mm": self.pixel_pitch_mm,
            "frame_shape": list(self.frame_shape),
            "positions": [
                {
                    "index": k,
                    "stage_mm": float(self.stage_mm[k]),
                    "gap_mm": float(self.gaps_mm[k]),
                    "scale": _finite_or_none(self.scale[k]),
                    "drift_px": [_finite_or_none(v) for v in self.drift_px[k]],
                    "residual": _finite_or_none(self.residual[k]),
                    "flags": list(self.flags[k]),
                }
                for k in range(len(self.stage_mm))
            ],
            "models": {
                "scale": self.scale_model.to_dict(),
                "drift": self.drift_model.to_dict(),
            },
            "inputs": self.inputs,
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any], source: str = "calibration") -> Calibration:
        """A calibration from its JSON data; InputError naming `source` and the key when the
        structure is not what `to_dict` writes."""
        if data.get("schema") != SCHEMA:
            raise InputError(
                f"{source}: schema: expected {SCHEMA!r}, got {data.get('schema')!r:.60}"
            )
        version = data.get("schema_version")
        if type(version) is not int or version > SCHEMA_VERSION:
            raise InputError(
                f"{source}: schema_version: expected ≤ {SCHEMA_VERSION}, got {version!r:.40}"
            )
        positions = _field(data, "positions", list, source)
        if len(positions) < MIN_POSITIONS:
            raise InputError(
                f"{source}: positions: expected at least {MIN_POSITIONS}, got {len(positions)}"
            )
        for k, position in enumerate(positions):
            where = f"{source}: positions[{k}]"
            _expect(isinstance(position, dict), where, "an object", position)
            for key in ("stage_mm", "gap_mm"):
                _number(_field(position, key, object, where), f"{where}.{key}")
            for key in ("scale", "residual"):
                _number(_field(position, key, object, where), f"{where}.{key}", optional=True)
            drift = _field(position, "drift_px", list, where)
            _expect(len(drift) == 2, f"{where}.drift_px", "[dx, dy]", drift)
            for value in drift:
                _number(value, f"{where}.drift_px", optional=True)
            flags = _field(position, "flags", list, where)
            _expect(all(isinstance(f, str) for f in flags), f"{where}.flags", "strings", flags)
        pitch = _number(_field(data, "pixel_pitch_mm", object, source), f"{source}: pixel_pitch_mm")
        _expect(pitch > 0, f"{source}: pixel_pitch_mm", "a pitch > 0 mm", pitch)
        shape = _field(data, "frame_shape", list, source)
        _expect(
            len(shape) == 2 and all(type(n) is int and n > 0 for n in shape),
            f"{source}: frame_shape",
            "[rows, columns] of positive integers",
            shape,
        )
        models = _field(data, "models", dict, source)
        scale = _field(models, "scale", dict, f"{source}: models")
        drift_model = _field(models, "drift", dict, f"{source}: models")
        for key in ("gap_at_stage_zero_mm", "gap_per_stage_mm", "residual_rms"):
            _number(
                _field(scale, key, object, f"{source}: models.scale"),
                f"{source}: models.scale.{key}",
            )
        for key in (
            "gap_centre_mm",
            "gap_half_range_mm",
            "gap_at_stage_zero_mm",
            "gap_per_stage_mm",
        ):
            where = f"{source}: models.drift"
            _number(_field(drift_model, key, object, where), f"{where}.{key}")
        for key in ("gap_half_range_mm", "gap_per_stage_mm"):
            value = drift_model[key]
            _expect(value != 0, f"{source}: models.drift.{key}", "a non-zero number (mm)", value)
        _expect(
            scale["gap_per_stage_mm"] != 0,
            f"{source}: models.scale.gap_per_stage_mm",
            "a non-zero gain",
            scale["gap_per_stage_mm"],
        )
        inputs = data.get("inputs", {})
        _expect(isinstance(inputs, dict), f"{source}: inputs", "an object", inputs)

        def column(key: str) -> np.ndarray:
            return np.array([_none_to_nan(p[key]) for p in positions], dtype=np.float64)

        drift = np.array(
            [[_none_to_nan(v) for v in p["drift_px"]] for p in positions], dtype=np.float64
        ).reshape(-1, 2)
        try:
            scale_model = ScaleModel.from_dict(scale)
        except (TypeError, ValueError) as exc:
            raise InputError(f"{source}: models.scale: {exc}") from None
        try:
            drift_fit = DriftModel.from_dict(drift_model, source=f"{source}: models.drift")
        except InputError:
            raise
        except (TypeError, ValueError, KeyError) as exc:
            raise InputError(f"{source}: models.drift: malformed ({exc})") from None
        return cls(
            stage_mm=column("stage_mm"),
            gaps_mm=column("gap_mm"),
            scale=column("scale"),
            drift_px=drift,
            residual=column("residual"),
            flags=[list(p["flags"]) for p in positions],
            pixel_pitch_mm=pitch,
            frame_shape=(shape[0], shape[1]),
            scale_model=scale_model,
            drift_model=drift_fit,
            kind=str(data.get("kind", "measured")),
            inputs=inputs,
            software_version=str(data.get("software_version", "unknown")),
        )

    def write(self, path: str | Path, *, overwrite: bool = False) -> Path:
        """Write `calibration.json`, its run paths relative to its folder; return its path.

        An existing file is refused unless `overwrite` (reconstructions may refer to it), and
        so is a path whose folder does not exist; the file appears whole or not at all.
        """
        path = as_path("path", path, "a calibration file name")
        overwrite = checked_bool("overwrite", overwrite)
        if path.is_dir():
            raise InputError(f"{path}: expected a calibration file name, got a folder")
        if path.exists() and not overwrite:
            raise InputError(
                f"{path}: already exists (reconstructions may refer to it); choose another name "
                f"or {setting('overwrite')}"
            )
        if not path.absolute().parent.is_dir():
            raise InputError(f"{path}: the folder {path.absolute().parent} does not exist")
        data = self.to_dict()
        data["inputs"] = {
            key: _relative_to(path.parent, value)
            if key in RUN_PATH_KEYS and isinstance(value, str)
            else value
            for key, value in data["inputs"].items()
        }
        try:
            write_json_atomic(path, data)
        except OSError as exc:
            raise InputError(
                f"{path}: cannot write the calibration ({exc.strerror or exc})"
            ) from None
        return path

    @classmethod
    def read(cls, path: str | Path) -> Calibration:
        """Read a `calibration.json`, refusing another schema or a newer version."""
        path = as_path("path", path, "a calibration file")
        try:
            if path.stat().st_size > MAX_FILE_BYTES:
                raise InputError(
                    f"{path}: {path.stat().st_size} bytes, more than a calibration file holds "
                    f"(at most {MAX_FILE_BYTES})"
                )
            data = json.loads(path.read_text(encoding="utf-8"))
        except FileNotFoundError:
            raise InputError(f"{path}: calibration file not found") from None
        except RecursionError:
            raise InputError(f"{path}: cannot read a calibration (nested too deeply)") from None
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise InputError(f"{path}: cannot read a calibration ({exc})") from None
        if not isinstance(data, dict):
            raise InputError(
                f"{path}: expected a calibration (a JSON object), got {type(data).__name__}"
            )
        calibration = cls.from_dict(data, source=str(path))
        for key in RUN_PATH_KEYS:
            value = calibration.inputs.get(key)
            if isinstance(value, str) and value:
                calibration.inputs[key] = _resolved_against(path.parent, value)
        return calibration


def _expect(ok: bool, where: str, expected: str, value: Any) -> None:
    if not ok:
        raise InputError(f"{where}: expected {expected}, got {json.dumps(value)[:60]}")


def _field(data: dict[str, Any], key: str, kind: type, where: str) -> Any:
    """`data[key]`, which must exist and be a `kind`, or InputError naming `where` and `key`."""
    if key not in data:
        raise InputError(f"{where}: {key}: missing")
    value = data[key]
    _expect(isinstance(value, kind), f"{where}: {key}", f"a JSON {kind.__name__}", value)
    return value


def _number(value: Any, where: str, optional: bool = False) -> float:
    """A finite JSON number (or None when `optional`), else InputError naming `where`."""
    if value is None and optional:
        return math.nan
    ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
    _expect(ok, where, "a finite number" + (" or null" if optional else ""), value)
    return float(value)


def _finite_or_none(value: float) -> float | None:
    return float(value) if math.isfinite(value) else None


def _none_to_nan(value: float | None) -> float:
    return math.nan if value is None else float(value)


@dataclass(frozen=True)
class PointSourceStack:
    """A point-source z-stack: frames (N, H, W), stage readings (N,), nominal gaps (N,) in mm.

    `darks` (n, H, W) when the run has dark frames; `saturation_adu` the sensor's full-scale
    value; `source_depth_mm` the source depth z_s (given, or the start of a two-depth fit).
    """

    frames: np.ndarray
    stage_mm: np.ndarray
    nominal_gaps_mm: np.ndarray
    source_depth_mm: float
    darks: np.ndarray | None = None
    saturation_adu: float | None = None

    def check(self, name: str = "stack") -> None:
        """Raise InputError unless this is a stack of at least three frames with positions."""
        shape = np.shape(self.frames)
        if len(shape) != 3:
            raise InputError(f"{name}: frames: expected a (N, H, W) stack, got shape {shape}")
        if shape[0] < MIN_POSITIONS:
            raise InputError(
                f"{name}: expected at least {MIN_POSITIONS} axial positions, got {shape[0]}"
            )
        for label, values in (("stage_mm", self.stage_mm), ("gaps_mm", self.nominal_gaps_mm)):
            if np.shape(values) != (shape[0],):
                raise InputError(
                    f"{name}: {label}: expected one value per frame ({shape[0]}), got shape "
                    f"{np.shape(values)}"
                )
        if not (self.source_depth_mm > 0 and math.isfinite(self.source_depth_mm)):
            raise InputError(
                f"{name}: source_depth_mm: expected a finite depth > 0, got {self.source_depth_mm}"
            )


def register_stack(
    stack: PointSourceStack,
    mask: Mask,
    pixel_pitch_mm: float,
    wavelength_mm: float | None = None,
    name: str = "stack",
) -> StackRegistration:
    """Preprocess and register every frame; refuse a stack with no single dominant PSF."""
    stack.check(name)
    frames = preprocess_stack(stack.frames, stack.darks, stack.saturation_adu)
    shape = frames.frames.shape[1:]
    geometric = Template.from_mask(mask, shape, pixel_pitch_mm)
    if wavelength_mm is None:

        def template_for(_k: int, scale: float) -> Template:
            return geometric

    else:
        templates = DiffractionTemplates(
            mask, stack.source_depth_mm, wavelength_mm, shape, pixel_pitch_mm
        )

        def template_for(_k: int, scale: float) -> Template:
            return templates.for_scale(scale)

    nominal = 1.0 + np.asarray(stack.nominal_gaps_mm, float) / stack.source_depth_mm
    registration = register_frames(frames, stack.stage_mm, template_for, nominal)
    no_psf = sum("no_psf" in f for f in registration.flags)
    if no_psf > len(registration.flags) / 2:
        raise InputError(
            f"{name}: not a point-source stack: {no_psf} of {len(registration.flags)} frames "
            "show no single dominant PSF matching the mask"
        )
    return registration


def calibrate(
    stack: PointSourceStack,
    mask: Mask,
    pixel_pitch_mm: float,
    *,
    second: PointSourceStack | None = None,
    wavelength_mm: float | None = None,
    drift_degree: int = 2,
    lead_mm: float | None = None,
    lead_fit: LeadFit = LeadFit.REFINE,
    inputs: dict[str, Any] | None = None,
) -> Calibration:
    """Calibrate from one stack (z_s given) or two stacks at two depths (z_s fitted).

    `lead_mm` is the lead-screw period in stage readings, refined or held by `lead_fit`;
    `LeadFit.SEARCH` searches for it (calib.models).
    """
    registration = register_stack(stack, mask, pixel_pitch_mm, wavelength_mm, "stack")
    usable = registration.usable
    if second is None:
        scale_model = fit_scale(stack.stage_mm, registration.scale, usable, stack.source_depth_mm)
    else:
        other = register_stack(second, mask, pixel_pitch_mm, wavelength_mm, "second stack")
        scale_model = fit_scale_two_depths(
            (stack.stage_mm, registration.scale, usable),
            (second.stage_mm, other.scale, other.usable),
            stack.source_depth_mm,
            second.source_depth_mm,
        )
    depth_mm = scale_model.source_depth_mm
    assert depth_mm is not None  # both fits give a finite source depth (None: ideal only)
    measured = depth_mm * (registration.scale - 1.0)
    gaps = np.where(usable, measured, scale_model.gap_mm_at(stack.stage_mm))
    _, rows, cols = np.shape(stack.frames)  # `register_stack` checked an (N, H, W) stack
    drift_model = fit_drift(
        scale_model.gap_mm_at(stack.stage_mm),
        stack.stage_mm,
        registration.drift_px,
        usable,
        scale_model,
        drift_degree,
        lead_mm,
        lead_fit,
    )
    return Calibration(
        stage_mm=np.asarray(stack.stage_mm, dtype=np.float64),
        gaps_mm=gaps,
        scale=registration.scale,
        drift_px=registration.drift_px,
        residual=registration.residual,
        flags=registration.flags,
        pixel_pitch_mm=float(pixel_pitch_mm),
        frame_shape=(int(rows), int(cols)),
        scale_model=scale_model,
        drift_model=drift_model,
        inputs={
            "source_depth_mm": stack.source_depth_mm,
            "second_source_depth_mm": None if second is None else second.source_depth_mm,
            **mask_inputs(mask),
            "wavelength_mm": wavelength_mm,
            "drift_degree": drift_degree,
            "lead_mm": lead_mm,
            "lead_fit": lead_fit.value,
            "n_frames": len(stack.stage_mm),
            "n_darks": 0 if stack.darks is None else len(stack.darks),
            **(inputs or {}),
        },
    )


def ideal_calibration(
    stage_mm: np.ndarray,
    gaps_mm: np.ndarray,
    pixel_pitch_mm: float,
    frame_shape: tuple[int, int],
    source_depth_mm: float | None = None,
    inputs: dict[str, Any] | None = None,
) -> Calibration:
    """The run's gaps taken as exact, no drift; scale (z_s + D)/z_s (1 without a source depth)."""
    stage = np.asarray(stage_mm, dtype=np.float64)
    gaps = np.asarray(gaps_mm, dtype=np.float64)
    if stage.size < MIN_POSITIONS or stage.shape != gaps.shape:
        raise InputError(
            f"ideal calibration: expected at least {MIN_POSITIONS} positions with one gap each, "
            f"got {stage.size} stage readings and {gaps.size} gaps"
        )
    gain, gap0 = np.polyfit(stage, gaps, 1) if np.ptp(stage) > 0 else (1.0, float(gaps[0]))
    depth = math.inf if source_depth_mm is None else float(source_depth_mm)
    scale_model = ScaleModel(
        source_depth_mm=source_depth_mm,
        gap_at_stage_zero_mm=float(gap0),
        gap_per_stage_mm=float(gain),
        residual_rms=0.0,
        n_used=int(stage.size),
    )
    drift_model = DriftModel(
        degree=0,
        gap_centre_mm=float(np.mean(gaps)),
        gap_half_range_mm=float(max(np.ptp(gaps) / 2, 1e-12)),
        coefficients_px=((0.0,), (0.0,)),
        lead_mm=None,
        gap_at_stage_zero_mm=float(gap0),
        gap_per_stage_mm=float(gain),
        residual_rms_px=(0.0, 0.0),
        n_used=int(stage.size),
    )
    return Calibration(
        stage_mm=stage,
        gaps_mm=gaps,
        scale=1.0 + gaps / depth,
        drift_px=np.zeros((stage.size, 2)),
        residual=np.zeros(stage.size),
        flags=[[] for _ in range(stage.size)],
        pixel_pitch_mm=float(pixel_pitch_mm),
        frame_shape=(int(frame_shape[0]), int(frame_shape[1])),
        scale_model=scale_model,
        drift_model=drift_model,
        kind="ideal",
        inputs={"source_depth_mm": source_depth_mm, **(inputs or {})},
    )


@dataclass(frozen=True)
class ResidualImage:
    """One frame against its fitted model, all in mask-transmission units: the frame with the
    fitted gain and offset removed, the model (the template at the frame's scale and drift) and
    their difference, each (H, W) float32."""

    frame: np.ndarray
    model: np.ndarray
    residual: np.ndarray


def residual_images(
    stack: PointSourceStack,
    mask: Mask,
    cal: Calibration,
    count: int = 3,
    wavelength_mm: float | None = None,
) -> dict[int, ResidualImage]:
    """Frame, model and frame − model for the `count` unflagged frames fitted worst."""
    usable = np.flatnonzero(cal.usable)
    worst = usable[np.argsort(cal.residual[usable])[::-1][:count]]
    frames = preprocess_stack(stack.frames[worst], stack.darks, stack.saturation_adu)
    shape = frames.frames.shape[1:]
    images = {}
    for frame, k in zip(frames.frames, worst, strict=True):
        if wavelength_mm is None:
            template = Template.from_mask(mask, shape, cal.pixel_pitch_mm)
        else:
            depth = cal.scale_model.source_depth_mm or stack.source_depth_mm
            templates = DiffractionTemplates(mask, depth, wavelength_mm, shape, cal.pixel_pitch_mm)
            template = templates.for_scale(float(cal.scale[k]))
        model = template.render(float(cal.scale[k]), tuple(cal.drift_px[k]))
        design = np.stack([model.ravel(), np.ones(model.size)], axis=1)
        (gain, offset), *_ = np.linalg.lstsq(design, frame.ravel().astype(float), rcond=None)
        normalized = ((frame - offset) / gain).astype(np.float32)
        model32 = model.astype(np.float32)
        images[int(k)] = ResidualImage(normalized, model32, normalized - model32)
    return images
