"""Calibration report: PNG plots (matplotlib, Agg backend) and a summary, in one folder.

Every figure puts the gap D (mm) on its x axis (the model gap D0 + g·s, where reconstruction
evaluates the models), with the stage reading s on a secondary axis above; titles say what D0 and
g are and give each fitted value with its standard uncertainty (calib.models).

- `scale.png`: the absolute scale M_k with the fitted line M = 1 + (D0 + g·s)/z_s, and the
  residuals M − fit in ppm; flagged frames are marked.
- `drift.png`: the drift (dx, dy) in pixels with the fitted model, and its residuals in pixels.
- `residual_K.png`: for the worst frames (largest fit residual) the frame, the fitted model and
  frame − model side by side, in units of mask transmission, pixel axes.
- `summary.json`: the models' figures (uncertainties included) and the flagged frames.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from zcam.calib.models import ScaleModel
from zcam.calib.record import Calibration, ResidualImage


def _pm(value: float | None, sigma: float | None, digits: int) -> str:
    """`value ± sigma` at `digits` decimals (the value alone without an uncertainty)."""
    if value is None:
        return "—"
    return f"{value:.{digits}f}" if sigma is None else f"{value:.{digits}f} ± {sigma:.{digits}f}"


def scale_title(model: ScaleModel) -> str:
    """Three lines naming D0, g (and z_s) with their values and uncertainties."""
    depth = (
        f"source depth z_s = {_pm(model.source_depth_mm, model.source_depth_sigma_mm, 3)} mm "
        f"({'fitted' if model.depth_fitted else 'given'})"
        if model.source_depth_mm is not None
        else "source at infinity"
    )
    return (
        f"gap D = D0 + g·s:  D0 (gap at stage reading 0) = "
        f"{_pm(model.gap_at_stage_zero_mm, model.gap_at_stage_zero_sigma_mm, 4)} mm,\n"
        f"g (gap per mm of stage) = {_pm(model.gap_per_stage_mm, model.gap_per_stage_sigma, 5)}\n"
        f"{depth};  scale residual RMS {model.residual_rms * 1e6:.1f} ppm"
    )


def _stage_axis(ax: Any, model: ScaleModel) -> None:
    """A secondary x axis on top giving the stage reading s of each gap."""
    top = ax.secondary_xaxis(
        "top",
        functions=(
            lambda d: np.asarray(model.stage_mm_at(d)),
            lambda s: np.asarray(model.gap_mm_at(s)),
        ),
    )
    top.set_xlabel("stage reading s (mm)")


def _save(fig: Any, path: Path) -> None:
    fig.savefig(path, dpi=100)
    plt.close(fig)


def plot_scale(cal: Calibration, path: Path) -> None:
    """Write `scale_figure` to `path`."""
    _save(scale_figure(cal), path)


def plot_drift(cal: Calibration, path: Path) -> None:
    """Write `drift_figure` to `path`."""
    _save(drift_figure(cal), path)


def plot_residual(image: ResidualImage, index: int, cal: Calibration, path: Path) -> None:
    """Write `residual_figure` to `path`."""
    _save(residual_figure(image, index, cal), path)


def scale_figure(cal: Calibration) -> Any:
    """Scale against the gap with the fitted line, and the residuals in ppm."""
    model, usable = cal.scale_model, cal.usable
    gaps = model.gap_mm_at(cal.stage_mm)
    line = np.linspace(gaps.min(), gaps.max(), 200)
    fig, (top, bottom) = plt.subplots(2, 1, figsize=(8, 7), sharex=True, height_ratios=(2, 1))
    top.plot(line, model.scale_at(model.stage_mm_at(line)), "-", color="0.4", label="fit")
    top.plot(gaps[usable], cal.scale[usable], "o", ms=4, label="frames")
    if (~usable).any():
        top.plot(gaps[~usable], cal.scale[~usable], "x", color="red", label="flagged")
    top.set_ylabel("scale M (frame / ideal mask)")
    top.legend()
    _stage_axis(top, model)
    fitted = model.scale_at(cal.stage_mm)
    bottom.plot(gaps[usable], (cal.scale - fitted)[usable] * 1e6, "o", ms=4)
    bottom.axhline(0, color="0.4")
    bottom.set_xlabel("gap D = D0 + g·s (mm)")
    bottom.set_ylabel("residual M − fit (ppm)")
    top.set_title(scale_title(model), fontsize=9)
    fig.tight_layout()
    return fig


def drift_figure(cal: Calibration) -> Any:
    """Drift components against the gap with the model, and their residuals (px)."""
    usable = cal.usable
    gaps = cal.scale_model.gap_mm_at(cal.stage_mm)
    line = np.linspace(gaps.min(), gaps.max(), 400)
    model = cal.drift_px_at(line)
    residual = cal.drift_px - cal.drift_px_at(gaps)
    fig, axes = plt.subplots(
        3, 1, figsize=(8, 7.5), sharex=True, height_ratios=(2, 2, 1.5), squeeze=True
    )
    for axis, (ax, name) in enumerate(zip(axes[:2], ("dx (columns)", "dy (rows)"), strict=True)):
        ax.plot(line, model[:, axis], "-", color="0.4", label="model")
        ax.plot(gaps[usable], cal.drift_px[usable, axis], "o", ms=4, label="frames")
        if (~usable).any():
            ax.plot(gaps[~usable], cal.drift_px[~usable, axis], "x", color="red", label="flagged")
        ax.set_ylabel(f"drift {name} (px)")
    axes[0].legend()
    _stage_axis(axes[0], cal.scale_model)
    for axis, name in enumerate(("dx", "dy")):
        axes[2].plot(gaps[usable], residual[usable, axis], "o", ms=4, label=name)
    axes[2].axhline(0, color="0.4")
    axes[2].legend()
    axes[2].set_ylabel("residual drift − model (px)")
    axes[2].set_xlabel("gap D = D0 + g·s (mm)")
    rms = cal.drift_model.residual_rms_px
    axes[0].set_title(
        f"lateral drift of the mask image against the gap (model in D0 + g·s"
        f"{', with lead-screw term' if cal.drift_model.lead_mm else ''})\n"
        f"residual RMS: dx {rms[0]:.4f} px, dy {rms[1]:.4f} px",
        fontsize=9,
    )
    fig.tight_layout()
    return fig


def residual_figure(image: ResidualImage, index: int, cal: Calibration) -> Any:
    """Frame, model and frame − model side by side (mask-transmission units, pixel axes)."""
    fig, axes = plt.subplots(1, 3, figsize=(13, 4.5), sharex=True, sharey=True)
    low = float(min(image.frame.min(), image.model.min()))
    high = float(max(image.frame.max(), image.model.max())) or 1.0
    limit = float(np.percentile(np.abs(image.residual), 99.5)) or 1.0
    panels = (
        ("frame (gain, offset removed)", image.frame, "gray", low, high),
        ("model: mask at fitted scale and drift", image.model, "gray", low, high),
        ("frame − model", image.residual, "RdBu_r", -limit, limit),
    )
    labels = ("mask transmission", "mask transmission", "frame − model (transmission)")
    for ax, (title, data, cmap, vmin, vmax), label in zip(axes, panels, labels, strict=True):
        shown = ax.imshow(data, cmap=cmap, vmin=vmin, vmax=vmax, interpolation="nearest")
        fig.colorbar(shown, ax=ax, label=label, shrink=0.85)
        ax.set_title(title, fontsize=9)
        ax.set_xlabel("column (px)")
    axes[0].set_ylabel("row (px)")
    fig.suptitle(
        f"frame {index}: gap {cal.gaps_mm[index]:.4f} mm, scale {cal.scale[index]:.6f}, "
        f"drift ({cal.drift_px[index, 0]:.2f}, {cal.drift_px[index, 1]:.2f}) px, "
        f"fit residual RMS {cal.residual[index]:.2e} (transmission)",
        fontsize=10,
    )
    fig.tight_layout()
    return fig


def write_report(
    cal: Calibration, out_dir: str | Path, residuals: dict[int, ResidualImage] | None = None
) -> list[Path]:
    """Write the plots and `summary.json` into `out_dir`; return the files written."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written = [out / "scale.png", out / "drift.png"]
    plot_scale(cal, written[0])
    plot_drift(cal, written[1])
    for index, image in (residuals or {}).items():
        path = out / f"residual_{index}.png"
        plot_residual(image, index, cal, path)
        written.append(path)
    summary = {
        "models": {"scale": cal.scale_model.to_dict(), "drift": cal.drift_model.to_dict()},
        "flagged": {str(k): f for k, f in enumerate(cal.flags) if f},
        "worst_frames": sorted(residuals or {}),
    }
    path = out / "summary.json"
    path.write_text(json.dumps(summary, indent=2) + "\n", encoding="utf-8")
    written.append(path)
    return written
