"""`zcam demo --quick` end to end as a subprocess: every output exists and the balls are found.

The quick demo acquires 16 positions on the bundled imperfect simulated rig (gap error, steps
error, backlash, drift), calibrates, and reconstructs with 20 FISTA iterations. The bound: every
one of the five balls is a local maximum within 1.5 voxels of the simulator's truth laterally and
2 voxels in z̃; with an uncalibrated rig the drift alone would move them by 3 px.
"""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

# The whole demo as a subprocess.
pytestmark = [pytest.mark.slow, pytest.mark.e2e]


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo") / "zcam-demo"
    result = subprocess.run(
        [sys.executable, "-m", "zcam", "-q", "demo", "--quick", "--out", str(out)],
        capture_output=True,
        text=True,
        timeout=600,
    )
    return out, result


def test_demo_exits_zero_and_prints_where_the_outputs_are(demo):
    out, result = demo
    assert result.returncode == 0, result.stderr
    assert f"outputs in {out}" in result.stdout
    assert "Traceback" not in result.stderr


def test_every_output_exists(demo):
    out, _ = demo
    for path in (
        "calibration.json",
        "calibration-report/scale.png",
        "calibration-report/drift.png",
        "calibration-run/journal.jsonl",
        "calibration-run/truth.json",
        "scene-run/frames.zarr",
        "volume/volume.zarr/zarr.json",
        "volume/projections.png",
        "volume/summary.json",
        "profiles/calibration.toml",
        "profiles/scene.toml",
        "demo.json",
    ):
        assert (out / path).exists(), path


def test_reconstruction_finds_every_ball_near_the_truth(demo):
    out, _ = demo
    summary = json.loads((out / "demo.json").read_text())
    assert len(summary["balls"]) == 5
    for ball in summary["balls"]:
        dz, dy, dx = ball["offset_voxels"]
        assert ball["found"], ball
        assert abs(dy) <= 1.5 and abs(dx) <= 1.5 and abs(dz) <= 2, ball


def test_the_scene_holds_every_ball_with_the_pad_and_is_smaller_than_auto(demo):
    """The demo reconstructs on the scene its truth needs, and says so; the volume's own grid
    (read back from the folder) holds every ball's edge with the promised voxels to spare."""
    from zcam.recon.evaluate import true_indices
    from zcam.rig.storage.volumes import open_volume

    out, result = demo
    scene = json.loads((out / "demo.json").read_text())["scene"]
    volume = open_volume(out / "volume")
    assert volume.summary["scene_margin"] == scene["margin_voxels"]
    assert list(volume.model_volume.shape) == scene["shape"]
    assert scene["margin_voxels"] < scene["auto_margin_voxels"]
    profile = json.loads((out / "volume" / "summary.json").read_text())
    assert profile["scene_shape"] == scene["shape"]
    balls = np.array([b["centre_mm"] for b in json.loads((out / "demo.json").read_text())["balls"]])
    radius_mm = 0.1
    for sign in (-1, 1):
        edges = balls + sign * np.array([radius_mm, radius_mm, 0.0]) * balls[:, 2:] / (
            balls[:, 2:] - radius_mm
        )
        index = true_indices(edges, volume.scene_grid)[:, 1:]
        room = np.minimum(index, np.array(scene["shape"][1:]) - 1 - index)
        assert room.min() >= scene["pad_voxels"] - 1e-9, room
    assert f"--scene-margin {scene['margin_voxels']}" in result.stdout
    assert f"auto would be up to {scene['auto_margin_voxels']} a side" in result.stdout


def _cyan_pixels(image):
    """Pixels of the truth marks' colour (cyan; the magma colourmap has none)."""
    red, green, blue = image[..., 0], image[..., 1], image[..., 2]
    return int(np.count_nonzero((red < 0.3) & (green > 0.7) & (blue > 0.7)))


def test_the_figures_are_drawn_and_kept_for_the_closing_note(demo, keep_figure):
    """projections.png, slices.png and the calibration report, copied to the test figures
    folder: each decodes at its drawn size, with the truth marked on the volume figures."""
    out, _ = demo
    projections = keep_figure(out / "volume" / "projections.png", "demo-projections.png")
    assert projections.shape[:2] == (528, 1650)  # 15 × 4.8 in at 110 dpi
    slices = keep_figure(out / "volume" / "slices.png", "demo-slices.png")
    assert slices.shape[:2] == (810, 1620)  # the slices and two rows of six slabs, 90 dpi
    # Five circles in each of the three projections; in slices.png, the one ball in each
    # slice through the brightest voxel and each ball once in the gallery of slabs.
    assert _cyan_pixels(projections) > 15 * 20 and _cyan_pixels(slices) > 8 * 15
    report = out / "calibration-report"
    for png in sorted(report.glob("*.png")):
        image = keep_figure(png, f"demo-{png.name}")
        assert image.shape[0] >= 450 and image.shape[1] >= 700, (png.name, image.shape)
    assert {p.name for p in report.glob("*.png")} >= {"scale.png", "drift.png"}
    assert len(list(report.glob("residual_*.png"))) == 3


def test_calibration_recovers_the_simulated_gap_at_stage_zero(demo):
    out, _ = demo
    truth = json.loads((out / "calibration-run" / "truth.json").read_text())
    scale_model = json.loads((out / "calibration.json").read_text())["models"]["scale"]
    assert truth["gap_at_stage_zero_mm"] != truth["nominal_gap_at_stage_zero_mm"]
    assert scale_model["gap_at_stage_zero_mm"] == pytest.approx(
        truth["gap_at_stage_zero_mm"], abs=0.02
    )


def test_psf_kernel_from_the_demo_calibration_runs_and_warns_it_is_undersampled(demo):
    out, _ = demo
    result = subprocess.run(
        [
            sys.executable,
            "-m",
            "zcam",
            "-q",
            "reconstruct",
            str(out / "scene-run"),
            "--calibration",
            str(out / "calibration.json"),
            "--kernel",
            "psf",
            "--iters",
            "5",
            "--out",
            str(out / "psf-volume"),
            "--json",
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert result.returncode == 0, result.stderr
    assert json.loads(result.stdout)["kernel"] == "psf"
    # 0.0768 mm pixels at M ≈ 1.07 sample the 0.03 mm mask cells every ≈ 0.072 mm.
    assert "samples the mask every 0.07" in result.stderr and "coarser than half" in result.stderr


def test_calibrate_refuses_to_replace_an_existing_calibration(demo):
    out, _ = demo
    before = (out / "calibration.json").read_bytes()
    result = subprocess.run(
        [
            sys.executable,
            "-m",
            "zcam",
            "-q",
            "calibrate",
            str(out / "scene-run"),
            "--ideal",
            "--out",
            str(out / "calibration.json"),
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert result.returncode == 2
    assert "already exists" in result.stderr and len(result.stderr.strip().splitlines()) == 1
    assert (out / "calibration.json").read_bytes() == before
