"""Damaged frames are never used silently (issue 15 §1): every reader of a run verifies what it
reads, refuses with one line naming the frames, or with --allow-damaged skips them and records
that in its output; `inspect` names a missing chunk as missing and exits 3.

Runs are written here with `RunWriter` (random 12-bit frames), then damaged on disk the way a
user or a crash damages them: a chunk file deleted, a bit flipped, a chunk cut short, the
journal's last line cut off. What is exported, reconstructed or calibrated is compared with the
frames written here.
"""

from __future__ import annotations

import json
import xml.etree.ElementTree as ET

import numpy as np
import pytest
import tifffile

import zcam
from zcam.calib.record import Calibration, ideal_calibration
from zcam.config.profile import validate_profile
from zcam.rig import errors
from zcam.rig.cli import main
from zcam.rig.plan import checked_plan
from zcam.rig.storage.runs import JOURNAL_NAME, RunWriter, open_run

SHAPE = (24, 32)
N = 6
DAMAGED = 3


def _profile():
    return validate_profile(
        {
            "sensor": {"shape": list(SHAPE), "pixel_pitch_mm": 0.02},
            "mask": {"kind": "mseq", "order": 5, "pitch_mm": 0.03},
            "plan": {"gap_near_mm": 5.0, "gap_far_mm": 10.0, "n_positions": N, "n_dark": 1},
            "stage": {"kind": "grbl", "soft_limits_mm": [4.0, 11.0]},
            "recon": {"depth_near_mm": 20.0, "depth_far_mm": 60.0, "iterations": 1},
        }
    )


def _frame(index: int) -> np.ndarray:
    return np.random.default_rng(index).integers(100, 4000, SHAPE, dtype=np.uint16)


def _write_run(path):
    profile = _profile()
    plan = checked_plan(profile)
    writer = RunWriter.create(path, profile, plan, SHAPE, np.uint16)
    for event in plan.events:
        frame = _frame(event.index) if event.kind == "frame" else np.full(SHAPE, 60, np.uint16)
        info = {"readback_mm": event.target_mm, "commanded_mm": event.target_mm}
        writer.write_frame(event, frame, info)
    writer.end_session("completed")
    writer.close()
    return plan


def _chunk(run_dir, index=DAMAGED):
    return run_dir / "frames.zarr" / "0" / "c" / str(index) / "0" / "0"


def _delete(run_dir):
    _chunk(run_dir).unlink()


def _flip(run_dir):
    data = bytearray(_chunk(run_dir).read_bytes())
    data[100] ^= 0x04
    _chunk(run_dir).write_bytes(bytes(data))


def _truncate(run_dir):
    _chunk(run_dir).write_bytes(_chunk(run_dir).read_bytes()[:-250])


def _cut_last_line(run_dir):
    # The last journal line is frame N - 1's (darks come first): cut it off mid-line.
    journal = run_dir / JOURNAL_NAME
    data = journal.read_bytes()
    journal.write_bytes(data[: data.rindex(b"\n", 0, -1) + 60])


DAMAGE = {
    "deleted chunk": (_delete, DAMAGED, "missing chunk"),
    "flipped bit": (_flip, DAMAGED, "checksum mismatch"),
    "truncated chunk": (_truncate, DAMAGED, "truncated chunk"),
    "cut-off last journal line": (_cut_last_line, N - 1, "no journal line"),
}


def _damaged(tmp_path, kind):
    damage, index, reason = DAMAGE[kind]
    run_dir = tmp_path / "run"
    _write_run(run_dir)
    damage(run_dir)
    return run_dir, index, reason


@pytest.fixture(params=list(DAMAGE))
def damaged(request, tmp_path):
    return _damaged(tmp_path, request.param)


def _one_line(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("zcam: "), err
    return err[0]


def test_export_refuses_a_damaged_run_naming_the_frame(damaged, tmp_path, capsys):
    run_dir, index, reason = damaged
    out = tmp_path / "stack.ome.tif"
    assert main(["export", str(run_dir), "--ome-tiff", str(out)]) == errors.ExitCode.INPUT
    line = _one_line(capsys)
    assert f"frame {index} ({reason}" in line and "--allow-damaged" in line, line
    assert not out.exists()


def test_export_with_allow_damaged_skips_the_frame_and_says_so(damaged, tmp_path, capsys):
    run_dir, index, reason = damaged
    out = tmp_path / "stack.ome.tif"
    assert main(["export", str(run_dir), "--ome-tiff", str(out), "--allow-damaged"]) == 0
    assert "skipping 1 frames" in capsys.readouterr().err
    kept = [k for k in range(N) if k != index]
    with tifffile.TiffFile(out) as tif:
        np.testing.assert_array_equal(tif.asarray(), np.stack([_frame(k) for k in kept]))
        root = ET.fromstring(tif.ome_metadata)
    ns = {"ome": root.tag.split("}")[0].strip("{")}
    written = json.loads(root.find(".//ome:Image/ome:Description", ns).text)["zcam"]
    planned = [e.gap_mm for e in checked_plan(_profile()).frames]
    np.testing.assert_allclose(written["gaps_mm"], [planned[k] for k in kept])
    [skipped] = written["skipped_frames"]
    assert (skipped["kind"], skipped["index"]) == ("frame", index)
    assert skipped["reason"].startswith(reason)


def test_inspect_names_the_damage_and_exits_3(damaged, capsys):
    run_dir, index, reason = damaged
    assert main(["inspect", "--json", str(run_dir)]) == 3
    problems = json.loads(capsys.readouterr().out)["problems"]
    if reason == "no journal line":
        assert any("last line is cut off" in p for p in problems), problems
        assert any(f"frame {index} (not taken)" in p for p in problems), problems
    else:
        assert problems == [f"frame {index}: {reason}" + problems[0].split(reason, 1)[1]]
    if reason == "missing chunk":
        assert "checksum mismatch" not in problems[0] and "missing" in problems[0]


def test_an_intact_run_inspects_with_exit_0(tmp_path):
    _write_run(tmp_path / "run")
    assert main(["inspect", str(tmp_path / "run")]) == 0


@pytest.mark.parametrize("kind", ["deleted chunk", "cut-off last journal line"])
def test_reconstruct_refuses_or_skips_the_damaged_frame(tmp_path, capsys, kind):
    # The verification is the one `export` goes through (all kinds above); this is its wiring.
    run_dir, index, reason = _damaged(tmp_path, kind)
    run = open_run(run_dir)
    with pytest.raises(errors.DamagedRun, match=rf"frame {index} \({reason}"):
        zcam.reconstruct(run, _calibration(), solver="tikhonov", progress=False)
    with pytest.warns(UserWarning, match="skipping 1 frames"):
        result = zcam.reconstruct(
            run_dir, _calibration(), solver="tikhonov", progress=False, allow_damaged=True
        )
    [skipped] = result.summary["skipped_frames"]
    assert skipped["index"] == index and skipped["reason"].startswith(reason)
    # Through the command line too: the flag exists and the refusal is one line, exit 2.
    calibration = tmp_path / "calibration.json"
    _calibration().write(calibration)
    argv = ["-q", "reconstruct", str(run_dir), "--calibration", str(calibration)]
    assert main([*argv, "--out", str(tmp_path / "vol")]) == 2
    assert f"frame {index} ({reason}" in _one_line(capsys)
    assert main([*argv, "--out", str(tmp_path / "vol"), "--allow-damaged"]) == 0
    summary = json.loads((tmp_path / "vol" / "summary.json").read_text())
    assert [s["index"] for s in summary["skipped_frames"]] == [index]


def _calibration() -> Calibration:
    frames = checked_plan(_profile()).frames
    stage = np.array([e.target_mm for e in frames])
    return ideal_calibration(stage, np.array([e.gap_mm for e in frames]), 0.02, SHAPE)


@pytest.mark.parametrize("kind", ["flipped bit", "truncated chunk"])
def test_calibrate_refuses_or_skips_the_damaged_frame(tmp_path, capsys, kind):
    run_dir, index, reason = _damaged(tmp_path, kind)
    out = tmp_path / "calibration.json"
    argv = ["calibrate", str(run_dir), "--ideal", "--source-depth-mm", "40", "--out", str(out)]
    assert main(argv) == 2
    assert f"frame {index} ({reason}" in _one_line(capsys)
    assert not out.exists()
    assert main([*argv, "--allow-damaged"]) == 0
    calibration = Calibration.read(out)
    assert len(calibration.stage_mm) == N - 1
    assert [s["index"] for s in calibration.inputs["skipped_frames"]] == [index]
