"""summary.json names its run and calibration relative to the volume folder (DESIGN.md §5), so a
volume moved with its inputs still finds them, from any working folder."""

from __future__ import annotations

import json
import os
import shutil

import numpy as np

from zcam.recon.grids import inverse_gaps_mm
from zcam.recon.masks import mask_from_name
from zcam.rig.cli import main as zcam
from zcam.rig.storage.volumes import open_volume
from zcam.sim.render import Renderer, SensorGeometry
from zcam.sim.scenes import Scene

PITCH_MM = 0.05


def _inputs(folder):
    """An imported run of one point (`inputs/run`) and its ideal calibration (`inputs/cal.json`)."""
    folder.mkdir()
    gaps = inverse_gaps_mm(5.0, 10.0, 6)
    renderer = Renderer(mask_from_name("mseq-2-5", 0.08), SensorGeometry((24, 32), PITCH_MM))
    point = Scene(np.array([[0.1, 0.0, 15.0]]), np.ones(1))
    frames = np.stack([renderer.render(point, g) for g in gaps]).astype(np.float32)
    np.savez(folder / "stack.npz", frames=frames, gaps_mm=gaps, pixel_pitch_mm=PITCH_MM)
    argv = ["-q", "import", str(folder / "stack.npz"), "--out", str(folder / "run")]
    assert zcam([*argv, "--mask", "mseq-2-5", "--mask-pitch-mm", "0.08"]) == 0
    argv = ["-q", "calibrate", str(folder / "run"), "--ideal", "--out", str(folder / "cal.json")]
    assert zcam(argv) == 0


def test_summary_paths_are_relative_to_the_volume_and_read_back_absolute(tmp_path, monkeypatch):
    project = tmp_path / "project"
    project.mkdir()
    _inputs(project / "inputs")
    work = project / "work"
    work.mkdir()
    monkeypatch.chdir(work)
    argv = ["-q", "reconstruct", "../inputs/run", "--calibration", "../inputs/cal.json"]
    argv += ["--out", "../volumes/vol", "--iters", "2", "--scene-margin", "0"]
    (project / "volumes").mkdir()
    assert zcam([*argv, "--depth-range-mm", "10", "25"]) == 0
    written = json.loads((project / "volumes" / "vol" / "summary.json").read_text())
    assert written["schema_version"] == 2
    assert (written["run"], written["calibration"]) == ("../../inputs/run", "../../inputs/cal.json")
    # The project moves; read from a working folder that has nothing to do with it.
    moved = tmp_path / "elsewhere" / "project"
    shutil.move(project, moved)
    monkeypatch.chdir(tmp_path)
    summary = open_volume(moved / "volumes" / "vol").summary
    assert summary["run"] == os.path.abspath(moved / "inputs" / "run")
    assert summary["calibration"] == os.path.abspath(moved / "inputs" / "cal.json")
    assert os.path.isdir(summary["run"]) and os.path.isfile(summary["calibration"])


def test_a_version_1_summary_relative_to_the_working_folder_still_resolves(tmp_path, monkeypatch):
    _inputs(tmp_path / "inputs")
    monkeypatch.chdir(tmp_path)
    argv = ["-q", "reconstruct", "inputs/run", "--calibration", "inputs/cal.json", "--out", "vol"]
    assert zcam([*argv, "--iters", "1", "--scene-margin", "0", "--depth-range-mm", "10", "25"]) == 0
    path = tmp_path / "vol" / "summary.json"
    old = {**json.loads(path.read_text()), "schema_version": 1, "run": "inputs/run"}
    path.write_text(json.dumps(old))
    assert open_volume("vol").summary["run"] == "inputs/run"
