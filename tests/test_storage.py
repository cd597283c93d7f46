"""Run folders: frames in Zarr v3, the fsync'd journal, run.json, resume and verification."""

from __future__ import annotations

import errno
import hashlib
import json

import numpy as np
import pytest
import zarr

from zcam.config.errors import InputError
from zcam.config.profile import validate_profile
from zcam.rig import errors
from zcam.rig.plan import checked_plan
from zcam.rig.storage.runs import (
    ARRAY_NAMES,
    JOURNAL_NAME,
    RECORD_NAME,
    SCHEMA_VERSION,
    FrameWriter,
    RunWriter,
    frame_sha256,
    open_run,
)

SHAPE = (6, 9)


def _profile(**plan):
    return validate_profile(
        {
            "sensor": {"shape": list(SHAPE)},
            "plan": {"gap_near_mm": 5.0, "gap_far_mm": 8.0, "n_positions": 4, **plan},
            "stage": {"kind": "grbl", "soft_limits_mm": [4.0, 11.0]},
        }
    )


def _frame(seed: int) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 4096, SHAPE, dtype=np.uint16)


def _info(event):
    return {
        "commanded_mm": event.target_mm,
        "approach_mm": event.approach_mm,
        "readback_mm": event.target_mm + 1e-4,
        "exposure_s": event.exposure_s,
        "attempts": 1,
        "failed_attempts": [],
    }


def _write_all(tmp_path, profile, events=None):
    plan = checked_plan(profile)
    writer = RunWriter.create(tmp_path / "run", profile, plan, SHAPE, np.uint16)
    for event in events if events is not None else plan.events:
        writer.write_frame(event, _frame(event.sequence), _info(event))
    writer.end_session("completed")
    writer.close()
    return plan


def test_completed_stacks_frames_and_darks_in_slot_order(tmp_path):
    profile = _profile(n_dark=1)
    plan = _write_all(tmp_path, profile, events=checked_plan(profile).events[:3])
    run = open_run(tmp_path / "run")
    written = {(e.kind, e.index): _frame(e.sequence) for e in plan.events[:3]}
    frames = [written["frame", k] for k in (0, 1)]
    np.testing.assert_array_equal(run.completed(), np.stack(frames))
    np.testing.assert_array_equal(run.completed("dark"), written["dark", 0][None])
    assert run.completed().dtype == np.uint16
    other = tmp_path / "no-darks"
    other.mkdir()
    _write_all(other, _profile())
    assert open_run(other / "run").completed("dark") is None


def test_frames_journal_and_record_round_trip(tmp_path):
    profile = _profile(n_dark=1)
    plan = _write_all(tmp_path, profile)
    run = open_run(tmp_path / "run")
    assert run.profile == profile
    assert run.record["schema_version"] == SCHEMA_VERSION
    assert run.status == "completed"
    for event in plan.events:
        np.testing.assert_array_equal(run.array(event.kind)[event.index], _frame(event.sequence))
    np.testing.assert_allclose(run.gaps_mm, [e.gap_mm for e in plan.frames])
    # The journal's checksum is sha256 of the little-endian frame bytes, computed here directly.
    for entry in run.journal:
        expected = hashlib.sha256(_frame(entry["sequence"]).astype("<u2").tobytes()).hexdigest()
        assert entry["sha256"] == expected
    assert run.verify() == []
    assert run.missing() == []


def test_frames_open_with_plain_zarr_one_chunk_per_frame(tmp_path):
    _write_all(tmp_path, _profile())
    array = zarr.open_array(str(tmp_path / "run" / "frames.zarr" / "0"), mode="r")
    assert (array.shape, array.chunks, array.dtype) == ((4, *SHAPE), (1, *SHAPE), np.uint16)
    np.testing.assert_array_equal(array[2], _frame(2))
    assert sorted(p.name for p in (tmp_path / "run" / "frames.zarr" / "0" / "c").iterdir()) == [
        "0",
        "1",
        "2",
        "3",
    ]


def test_an_existing_folder_is_never_overwritten(tmp_path):
    profile = _profile()
    _write_all(tmp_path, profile)
    before = (tmp_path / "run" / JOURNAL_NAME).read_bytes()
    with pytest.raises(InputError, match="already exists"):
        RunWriter.create(tmp_path / "run", profile, checked_plan(profile), SHAPE, np.uint16)
    assert (tmp_path / "run" / JOURNAL_NAME).read_bytes() == before


def test_a_torn_last_journal_line_is_ignored_and_cut_on_resume(tmp_path):
    profile = _profile()
    plan = _write_all(tmp_path, profile, events=checked_plan(profile).events[:2])
    journal = tmp_path / "run" / JOURNAL_NAME
    with open(journal, "ab") as handle:
        handle.write(b'{"kind":"frame","index":2,"sha')
    run = open_run(tmp_path / "run")
    assert [e["index"] for e in run.journal] == [0, 1]
    assert run.missing() == [("frame", 2), ("frame", 3)]
    writer, retake = RunWriter.resume(tmp_path / "run", profile)
    assert retake == []
    assert journal.read_bytes().endswith(b"\n")
    for event in plan.events[2:]:
        writer.write_frame(event, _frame(event.sequence), _info(event))
    writer.close()
    run = open_run(tmp_path / "run")
    assert [e["index"] for e in run.journal] == [0, 1, 2, 3]
    assert run.verify() == []
    assert len(journal.read_text().splitlines()) == 4


def test_a_corrupted_chunk_is_reported_and_retaken(tmp_path):
    profile = _profile()
    plan = _write_all(tmp_path, profile)
    array = zarr.open_array(str(tmp_path / "run" / "frames.zarr" / "0"), mode="r+")
    array[1] = _frame(99)
    assert open_run(tmp_path / "run").verify() == ["frame 1: checksum mismatch"]
    writer, retake = RunWriter.resume(tmp_path / "run", profile)
    assert retake == [("frame", 1)]
    assert not writer.is_done(plan.frames[1]) and writer.is_done(plan.frames[0])
    writer.write_frame(plan.frames[1], _frame(1), _info(plan.frames[1]))
    writer.close()
    run = open_run(tmp_path / "run")
    assert run.verify() == []
    np.testing.assert_array_equal(run.frames[1], _frame(1))
    assert [e["index"] for e in run.journal] == [0, 1, 2, 3]


def test_resume_refuses_a_different_profile(tmp_path):
    _write_all(tmp_path, _profile())
    with pytest.raises(InputError, match="profile differs"):
        RunWriter.resume(tmp_path / "run", _profile(settle_s=0.2))


def test_a_second_writer_is_refused_while_the_first_holds_the_run(tmp_path):
    profile = _profile()
    writer = RunWriter.create(tmp_path / "run", profile, checked_plan(profile), SHAPE, np.uint16)
    with pytest.raises(InputError, match="another zcam process"):
        RunWriter.resume(tmp_path / "run", profile)
    writer.close()
    RunWriter.resume(tmp_path / "run", profile)[0].close()


def test_run_record_is_replaced_whole(tmp_path):
    profile = _profile()
    writer = RunWriter.create(tmp_path / "run", profile, checked_plan(profile), SHAPE, np.uint16)
    writer.begin_session("start", {"stage": "Grbl 1.1h", "camera": "virtual"})
    record = json.loads((tmp_path / "run" / RECORD_NAME).read_text())
    assert record["status"] == "running"
    assert record["firmware"]["stage"] == "Grbl 1.1h"
    assert [p.name for p in (tmp_path / "run").iterdir() if p.name.endswith(".tmp")] == []
    writer.end_session("interrupted", "stage error")
    record = json.loads((tmp_path / "run" / RECORD_NAME).read_text())
    assert record["sessions"][-1]["outcome"] == "interrupted"
    writer.close()


def test_a_frame_of_the_wrong_shape_is_refused(tmp_path):
    profile = _profile()
    plan = checked_plan(profile)
    writer = RunWriter.create(tmp_path / "run", profile, plan, SHAPE, np.uint16)
    with pytest.raises(
        errors.InvalidFrame, match=r"invalid frame: expected shape \(6, 9\), got \(3, 3\)"
    ):
        writer.write_frame(plan.events[0], np.zeros((3, 3), np.uint16), _info(plan.events[0]))
    assert not (tmp_path / "run" / JOURNAL_NAME).exists()
    writer.close()


def test_ome_tiff_export_carries_pixel_size_and_each_plane_gap(tmp_path):
    import json
    import xml.etree.ElementTree as ET

    import tifffile

    from zcam.rig.storage.ometiff import export_ome_tiff

    profile = _profile()
    plan = _write_all(tmp_path, profile)
    assert export_ome_tiff(tmp_path / "run", tmp_path / "stack.ome.tif") == 4
    with tifffile.TiffFile(tmp_path / "stack.ome.tif") as tif:
        np.testing.assert_array_equal(tif.asarray(), np.stack([_frame(k) for k in range(4)]))
        root = ET.fromstring(tif.ome_metadata)
    ns = {"ome": root.tag.split("}")[0].strip("{")}
    pixels = root.find(".//ome:Pixels", ns)
    assert float(pixels.get("PhysicalSizeX")) == profile.sensor.pixel_pitch_mm
    assert pixels.get("PhysicalSizeXUnit") == "mm"
    planes = pixels.findall("ome:Plane", ns)
    # PositionZ is the stage read-back (Micro-Manager's meaning); the gaps ride in the Description.
    written = json.loads(root.find(".//ome:Image/ome:Description", ns).text)["zcam"]
    np.testing.assert_allclose([float(p.get("PositionZ")) for p in planes], written["stage_mm"])
    np.testing.assert_allclose(written["gaps_mm"], [e.gap_mm for e in plan.frames])
    np.testing.assert_allclose(written["stage_mm"], open_run(tmp_path / "run").readback_mm)


def test_inspect_reports_missing_and_corrupted_frames(tmp_path):
    from zcam.rig.storage.inspect import inspect_run

    profile = _profile()
    _write_all(tmp_path, profile, events=checked_plan(profile).events[:3])
    summary = inspect_run(tmp_path / "run")
    assert summary["frames_done"] == 3
    assert summary["problems"] == ["1 planned frames missing: frame 3 (not taken)"]
    assert summary["max_readback_error_mm"] == pytest.approx(1e-4)
    zarr.open_array(str(tmp_path / "run" / "frames.zarr" / "0"), mode="r+")[0] = _frame(50)
    assert "frame 0: checksum mismatch" in inspect_run(tmp_path / "run")["problems"]


def test_frame_writer_commits_in_order_each_chunk_before_its_line(tmp_path):
    profile = _profile(n_dark=1)
    plan = checked_plan(profile)
    writer = RunWriter.create(tmp_path / "run", profile, plan, SHAPE, np.uint16)
    append = writer._append_journal
    seen = []

    def append_after_checking_the_chunk(entry):
        # Read back from disk, independently of the writer: the chunk is there before its line.
        stored = zarr.open_array(str(tmp_path / "run" / ARRAY_NAMES[entry["kind"]] / "0"), mode="r")
        assert frame_sha256(stored[entry["index"]], np.uint16) == entry["sha256"]
        seen.append(entry["sequence"])
        append(entry)

    writer._append_journal = append_after_checking_the_chunk
    frames = FrameWriter(writer, depth=2)
    for event in plan.events:
        frames.submit(event, _frame(event.sequence), _info(event))
    frames.close()
    frames.close()
    writer.close()
    assert seen == [event.sequence for event in plan.events]
    assert open_run(tmp_path / "run").verify() == []


def test_frame_writer_error_drops_later_frames_and_surfaces(tmp_path):
    profile = _profile()
    plan = checked_plan(profile)
    writer = RunWriter.create(tmp_path / "run", profile, plan, SHAPE, np.uint16)
    write = writer.write_frame

    def full_at_frame_1(event, frame, info):
        if event.index == 1:
            raise OSError(errno.ENOSPC, "No space left on device")
        return write(event, frame, info)

    writer.write_frame = full_at_frame_1
    frames = FrameWriter(writer)
    for event in plan.events[:3]:
        frames.submit(event, _frame(event.sequence), _info(event))
    with pytest.raises(errors.StorageError, match="No space left"):
        frames.flush()
    with pytest.raises(errors.StorageError, match="No space left"):
        frames.submit(plan.events[3], _frame(3), _info(plan.events[3]))
    with pytest.raises(errors.StorageError, match="No space left"):
        frames.close()
    writer.close()
    assert [e["index"] for e in open_run(tmp_path / "run").journal] == [0]


def test_an_all_zero_frame_is_stored_as_a_chunk_file_of_its_raw_bytes(tmp_path):
    # zarr itself skips chunks equal to the fill value; the run writes every chunk.
    profile = _profile()
    plan = checked_plan(profile)
    writer = RunWriter.create(tmp_path / "run", profile, plan, SHAPE, np.uint16)
    event = plan.events[0]
    writer.write_frame(event, np.zeros(SHAPE, np.uint16), _info(event))
    writer.close()
    chunk = tmp_path / "run" / "frames.zarr" / "0" / "c" / "0" / "0" / "0"
    assert chunk.read_bytes() == bytes(2 * SHAPE[0] * SHAPE[1])
    assert open_run(tmp_path / "run").verify() == []


def test_a_run_with_compressed_chunks_still_resumes_through_zarr(tmp_path):
    # Runs written before chunks were stored raw keep zarr's default zstd compressor.
    profile = _profile()
    plan = checked_plan(profile)
    writer = RunWriter.create(tmp_path / "run", profile, plan, SHAPE, np.uint16)
    writer.close()
    zarr.create_array(
        store=str(tmp_path / "run" / "frames.zarr" / "0"),
        shape=(4, *SHAPE),
        chunks=(1, *SHAPE),
        dtype=np.uint16,
        fill_value=0,
        dimension_names=("frame", "y", "x"),
        overwrite=True,
    )
    writer, _ = RunWriter.resume(tmp_path / "run", profile)
    for event in plan.events:
        writer.write_frame(event, _frame(event.sequence), _info(event))
    writer.close()
    run = open_run(tmp_path / "run")
    assert run.frames.compressors and run.verify() == []
    np.testing.assert_array_equal(run.frames[3], _frame(3))


def test_frames_zarr_attributes_carry_pitch_units_gaps_and_stage_readings(tmp_path):
    """napari/dask users read the scale from the array itself: check it with plain zarr, at
    creation (nothing taken yet) and after a session that took some of the frames."""
    profile = _profile()
    plan = checked_plan(profile)
    writer = RunWriter.create(tmp_path / "run", profile, plan, SHAPE, np.uint16)
    attrs = zarr.open_array(str(tmp_path / "run" / "frames.zarr" / "0"), mode="r").attrs.asdict()
    assert attrs["pixel_pitch_mm"] == profile.sensor.pixel_pitch_mm
    assert attrs["scale"] == [1.0, profile.sensor.pixel_pitch_mm, profile.sensor.pixel_pitch_mm]
    assert attrs["units"]["x"] == attrs["units"]["y"] == "mm"
    inverse_gaps_mm = 1.0 / np.linspace(1 / 5.0, 1 / 8.0, 4)  # the default spacing: uniform in 1/D
    steps = profile.stage.steps_per_mm  # the plan visits whole steps (the stage reads the gap)
    np.testing.assert_allclose(attrs["gap_mm"], np.round(inverse_gaps_mm * steps) / steps)
    assert attrs["stage_mm"] == [None] * 4
    taken = [e for e in plan.events if e.index in (0, 2)]
    for event in taken:
        writer.write_frame(event, _frame(event.sequence), _info(event))
    writer.end_session("failed", "stopped")
    writer.close()
    array = zarr.open_array(str(tmp_path / "run" / "frames.zarr" / "0"), mode="r")
    attrs = array.attrs.asdict()
    assert attrs["stage_mm"][1] is None and attrs["stage_mm"][3] is None
    for event in taken:
        assert attrs["readback_mm"][event.index] == pytest.approx(event.target_mm + 1e-4)
        assert attrs["stage_mm"][event.index] == open_run(tmp_path / "run").journal[
            taken.index(event)
        ].get("stage_mm", event.target_mm + 1e-4)
    np.testing.assert_array_equal(array[2], _frame(taken[1].sequence))
    assert open_run(tmp_path / "run").verify() == []
