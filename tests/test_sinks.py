"""Frame sinks (rig.engine, "Sinks"): what an acquisition emits, and what it leaves on disk.

Acquisitions on the simulated rig (the real GRBL driver over a pty, the virtual camera) into
real run folders, through the Python API (`zcam.acquire(..., sinks=[...])`):

- a sink sees every frame of the session in plan order (darks and frames), each with its
  event's index and gap, read-only, on the frame writer's thread and only once the frame's chunk
  and journal line are on disk (read back from the folder inside the sink, independently of the
  writer); `finished` follows once, with the final status, on the caller's thread;
- the run on disk is byte for byte the run acquired without sinks from the same seed: every
  file of frames.zarr and darks.zarr, the journal's lines but for their three timestamps, and
  run.json but for its times;
- a sink that raises stops the run cleanly: `AcquisitionStopped` naming the sink and its error,
  the sink hears of no later frame, every journalled frame verifies, and a resume completes
  the run with each frame taken once;
- a `finished` that raises leaves a completed run completed; a non-sink is refused naming
  `sinks` before any folder is made.
"""

from __future__ import annotations

import copy
import hashlib
import json
import threading
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import pytest

import zcam
from zcam.config.profile import validate_profile
from zcam.rig.engine import FinishReason, RunState, RunStatus
from zcam.rig.plan import Event, checked_plan

TIMESTAMPS = {"move_started", "captured", "written"}
"""Journal fields that hold wall-clock times (everything else is fixed by the seed)."""


def _profile():
    return validate_profile(
        {
            "sensor": {"shape": [24, 32]},
            "mask": {"kind": "mseq", "order": 5, "pitch_mm": 0.03},
            "plan": {
                "gap_near_mm": 5.0,
                "gap_far_mm": 10.0,
                "n_positions": 6,
                "n_dark": 2,
                "settle_s": 0.0,
            },
            "stage": {
                "kind": "grbl",
                "port": "sim",
                "soft_limits_mm": [4.0, 11.0],
                "reply_timeout_s": 0.3,
            },
            "camera": {"kind": "sim", "frame_timeout_s": 1.0},
            "sim": {
                "seed": 3,
                "time_scale": 0.05,
                "scene": {"kind": "points", "positions_mm": [[0.2, -0.1, 40.0]]},
            },
        }
    )


def _journal_lines(run_dir: Path) -> list[dict[str, Any]]:
    """The journal's complete lines, parsed here rather than by the run reader."""
    data = (run_dir / "journal.jsonl").read_bytes()
    return [json.loads(line) for line in data.split(b"\n") if line]


class Recorder:
    """Keeps what it is told; checks, inside `frame`, that the frame is already on disk."""

    def __init__(self, run_dir: Path, fail_at: int | None = None) -> None:
        self.run_dir = run_dir
        self.fail_at = fail_at
        self.frames: list[tuple[str, int, float, float]] = []
        self.durable: list[bool] = []
        self.threads: set[str] = set()
        self.read_only: list[bool] = []
        self.finished_with: list[tuple[RunStatus, str]] = []

    def frame(self, event: Event, frame: np.ndarray, metadata: Mapping[str, Any]) -> None:
        self.threads.add(threading.current_thread().name)
        self.read_only.append(not frame.flags.writeable)
        self.frames.append((event.kind, event.index, event.gap_mm, metadata["gap_mm"]))
        digest = hashlib.sha256(np.ascontiguousarray(frame, frame.dtype.newbyteorder("<")))
        lines = {(e["kind"], e["index"]): e for e in _journal_lines(self.run_dir)}
        line = lines.get((event.kind, event.index))
        self.durable.append(
            line is not None and line["sha256"] == metadata["sha256"] == digest.hexdigest()
        )
        if event.kind == "frame" and event.index == self.fail_at:
            raise ValueError(f"refused frame {event.index}")

    def finished(self, status: RunStatus) -> None:
        self.finished_with.append((status, threading.current_thread().name))


def _files(run_dir: Path, array: str) -> dict[str, bytes]:
    root = run_dir / array
    return {
        str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()
    }


def _record_without_times(run_dir: Path) -> dict[str, Any]:
    record = copy.deepcopy(json.loads((run_dir / "run.json").read_text(encoding="utf-8")))
    for key in ("created", "updated"):
        record.pop(key)
    for session in record["sessions"]:
        session.pop("started")
        session.pop("ended")
    return record


@pytest.fixture(scope="module")
def plain_run(tmp_path_factory) -> Path:
    run_dir = tmp_path_factory.mktemp("plain") / "run"
    zcam.acquire(_profile(), run_dir, progress=False)
    return run_dir


def test_a_sink_sees_every_frame_in_order_once_it_is_on_disk(tmp_path):
    run_dir = tmp_path / "run"
    sink = Recorder(run_dir)
    zcam.acquire(_profile(), run_dir, progress=False, sinks=[sink])
    events = checked_plan(_profile()).events
    assert [(kind, index) for kind, index, *_ in sink.frames] == [(e.kind, e.index) for e in events]
    assert any(kind == "dark" for kind, *_ in sink.frames)
    assert [gap for _, _, gap, _ in sink.frames] == [e.gap_mm for e in events]
    assert all(gap == line_gap for _, _, gap, line_gap in sink.frames)
    assert all(sink.durable) and all(sink.read_only)
    assert sink.threads == {"zcam-frame-writer"}
    [(status, thread)] = sink.finished_with
    assert status.state is RunState.COMPLETED and status.n_done == len(events)
    assert thread == threading.main_thread().name


def test_the_run_on_disk_is_the_same_with_and_without_sinks(tmp_path, plain_run):
    run_dir = tmp_path / "run"
    zcam.acquire(_profile(), run_dir, progress=False, sinks=[Recorder(run_dir), Recorder(run_dir)])
    for array in ("frames.zarr", "darks.zarr"):
        with_sinks, without = _files(run_dir, array), _files(plain_run, array)
        assert len(without) > 2 and with_sinks.keys() == without.keys()
        assert all(with_sinks[name] == without[name] for name in without), array

    def steady(lines):
        return [{k: v for k, v in line.items() if k not in TIMESTAMPS} for line in lines]

    lines, plain_lines = _journal_lines(run_dir), _journal_lines(plain_run)
    assert lines[0].keys() == plain_lines[0].keys() and TIMESTAMPS <= lines[0].keys()
    assert steady(lines) == steady(plain_lines)
    assert _record_without_times(run_dir) == _record_without_times(plain_run)


def test_a_sink_that_raises_stops_the_run_with_its_frames_kept(tmp_path, plain_run):
    run_dir = tmp_path / "run"
    sink, other = Recorder(run_dir, fail_at=2), Recorder(run_dir)
    with pytest.raises(zcam.AcquisitionStopped) as stopped:
        zcam.acquire(_profile(), run_dir, progress=False, sinks=[sink, other])
    assert stopped.value.reason == "sink error" and not stopped.value.interrupted
    assert "sink Recorder" in str(stopped.value) and "ValueError: refused frame 2" in str(
        stopped.value
    )
    told = [(kind, index) for kind, index, *_ in sink.frames]
    assert told[-1] == ("frame", 2)
    assert [(kind, index) for kind, index, *_ in other.frames] == told[:-1]
    [(status, _)] = sink.finished_with
    assert status.state is RunState.FAILED and status.reason is FinishReason.SINK_ERROR
    run = zcam.open_run(run_dir)
    assert run.status == "interrupted" and run.verify() == []
    journalled = [(e["kind"], e["index"]) for e in run.journal]
    assert set(told) <= set(journalled) and len(journalled) < len(checked_plan(_profile()).events)
    zcam.acquire(_profile(), run_dir, resume=True, progress=False)
    resumed = zcam.open_run(run_dir)
    assert resumed.status == "completed" and resumed.verify() == [] and resumed.missing() == []
    slots = [(e["kind"], e["index"]) for e in resumed.journal]
    assert len(slots) == len(set(slots)) == len(checked_plan(_profile()).events)
    assert [e["gap_mm"] for e in resumed.journal if e["kind"] == "frame"] == sorted(
        e["gap_mm"] for e in _journal_lines(plain_run) if e["kind"] == "frame"
    )


class FailsAtTheEnd(Recorder):
    def finished(self, status: RunStatus) -> None:
        super().finished(status)
        raise RuntimeError("cannot close the viewer")


def test_a_sink_whose_finished_raises_leaves_a_completed_run_completed(tmp_path, caplog):
    run_dir = tmp_path / "run"
    sink = FailsAtTheEnd(run_dir)
    run = zcam.acquire(_profile(), run_dir, progress=False, sinks=[sink])
    assert run.status == "completed" and run.verify() == []
    assert len(sink.finished_with) == 1
    assert "cannot close the viewer" in caplog.text


@pytest.mark.parametrize("sinks", [[object()], "sink", [Recorder], None])
def test_a_sink_without_the_sink_methods_is_refused_before_any_folder(tmp_path, sinks):
    with pytest.raises(zcam.InputError, match=r"^sinks: expected a list of FrameSink"):
        zcam.acquire(_profile(), tmp_path / "run", progress=False, sinks=sinks)
    assert not (tmp_path / "run").exists()
