"""A run folder that `zcam acquire` is writing, followed frame by frame (a frame source).

The follower polls the folder (DESIGN.md §5): it waits for run.json to appear (a new run is
renamed into place whole), then reads journal.jsonl again at each poll and takes every line it
has not seen, in order, a line cut off at the end being left for the next poll. A journal line
is written only once its frame's chunk is on disk, so each new line's chunk is read then
(beneath the run folder, without following links) and checked against the line's sha256
before it is handed to the sink; a frame that does not verify is listed, not shown. Darks
are followed like frames.

Progress is the number of planned slots with a line over the plan's events; the time left is
the pace of this session's frames (from their `written` times) times the slots left, once two
frames of the session are in. The run's status is its record's, except that "running" with no
process holding the run's lock means it was stopped without saying so ("interrupted", as
`Run.status` says). Following goes on while a process holds the run's lock (from the moment the
run is created, status "created", through a resume that has not yet said "running") and ends
at the first poll that finds the lock free and no new line: every line was written before the
lock was let go.
"""

from __future__ import annotations

import datetime
import hashlib
import logging
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from zcam.config.errors import InputError
from zcam.rig.live.feed import FrameSink, LiveFrame, RunFrame
from zcam.rig.storage.folder import Folder, lock_held
from zcam.rig.storage.runs import (
    JOURNAL_NAME,
    array_parts,
    chunk_parts,
    parse_journal,
    read_record,
)

log = logging.getLogger(__name__)

POLL_S = 0.1


def _epoch_s(iso: str) -> float | None:
    try:
        return datetime.datetime.fromisoformat(iso).timestamp()
    except (TypeError, ValueError):
        return None


class RunFollower:
    """Follows the run folder `path` in a thread of its own, handing each frame to `sink`."""

    def __init__(self, path: Path, sink: FrameSink, on_change: Callable[[], None]) -> None:
        self.path = Path(path)
        self.sink = sink
        self.on_change = on_change
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._record: dict[str, Any] | None = None
        self._seen = 0
        self._slots: set[tuple[str, int]] = set()
        self._shown: list[dict[str, Any]] = []
        self._problems: list[str] = []
        self._status = "waiting"
        self._note = f"waiting for {self.path} to appear"
        self._session_written: list[float] = []

    def start(self) -> None:
        self._thread = threading.Thread(target=self._loop, name="zcam-live-follow", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=10.0)

    @property
    def following(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def progress(self) -> dict[str, Any]:
        """What the page shows of the run: status, progress, time left, the frames shown."""
        with self._lock:
            n_total = len(self._record["plan"]["events"]) if self._record else None
            n_done = len(self._slots)
            eta_s = None
            written = self._session_written
            if self._status == "running" and n_total is not None and len(written) >= 2:
                pace_s = (written[-1] - written[0]) / (len(written) - 1)
                eta_s = pace_s * (n_total - n_done)
            return {
                "path": str(self.path),
                "status": self._status,
                "note": self._note,
                "following": self.following,
                "n_done": n_done,
                "n_total": n_total,
                "eta_s": eta_s,
                "frames": list(self._shown),
                "problems": list(self._problems),
            }

    def _loop(self) -> None:
        while not self._stop.is_set():
            try:
                ended = self._poll()
            except InputError as exc:
                self._set(status="unreadable", note=str(exc))
                return
            except OSError as exc:
                self._set(note=f"{self.path}: {exc.strerror or exc}")
                ended = False
            if ended:
                return
            self._stop.wait(POLL_S)

    def _set(
        self, *, status: str | None = None, note: str | None = None, news: bool = False
    ) -> None:
        """Update the status and note; tell the pages when anything changed."""
        with self._lock:
            before = (self._status, self._note)
            self._status = self._status if status is None else status
            self._note = self._note if note is None else note
            changed = news or (self._status, self._note) != before
        if changed:
            self.on_change()

    def _poll(self) -> bool:
        """Read what is new; True once the run has ended and everything is read."""
        if not (self.path / "run.json").exists():
            return False
        writing = lock_held(self.path)  # first: once it is free, every line is on disk
        record = read_record(self.path)
        status = str(record.get("status", "unknown"))
        if status == "running" and not writing:
            status = "interrupted"
        with self._lock:
            self._record = record
        with Folder(self.path) as folder:
            try:
                data = folder.read((JOURNAL_NAME,))
            except FileNotFoundError:
                data = b""
            entries, _torn = parse_journal(data, self.path / JOURNAL_NAME)
            new = entries[self._seen :]
            for entry in new:
                self._show(folder, record, entry)
            self._seen = len(entries)
        session_s = _epoch_s((record.get("sessions") or [{}])[-1].get("started", ""))
        with self._lock:
            self._session_written = [
                float(e["written"])
                for e in entries
                if session_s is not None and float(e.get("written", 0.0)) >= session_s
            ]
        note = f"{len(self._slots)} of {len(record['plan']['events'])} frames"
        self._set(status=status, note=note, news=bool(new))
        return not writing and not new

    def _show(self, folder: Folder, record: dict[str, Any], entry: dict[str, Any]) -> None:
        kind, index = entry["kind"], int(entry["index"])
        layout = record["arrays"].get(kind)
        problem = None
        if layout is None:
            problem = f"{kind} {index}: the record has no {kind} array"
        else:
            shape = tuple(layout["shape"][1:])
            dtype = np.dtype(layout["dtype"]).newbyteorder("<")
            try:
                data = folder.read(chunk_parts(array_parts(record, kind), index, len(shape)))
            except FileNotFoundError:
                data = b""
            if len(data) != int(np.prod(shape)) * dtype.itemsize:
                problem = f"{kind} {index}: chunk of {len(data)} bytes, expected a whole frame"
            elif hashlib.sha256(data).hexdigest() != entry["sha256"]:
                problem = f"{kind} {index}: checksum mismatch"
        if problem is not None:
            with self._lock:
                self._problems.append(problem)
            return
        pixels = np.frombuffer(data, dtype=dtype).reshape(shape)
        with self._lock:
            self._slots.add((kind, index))
            self._shown.append(
                {
                    "kind": kind,
                    "index": index,
                    "sequence": entry.get("sequence"),
                    "gap_mm": entry.get("gap_mm"),
                    "stage_mm": entry.get("stage_mm"),
                }
            )
        self.sink(
            LiveFrame(
                pixels,
                float(entry.get("captured", entry.get("written", 0.0))),
                exposure_s=entry.get("exposure_s"),
                stage_mm=entry.get("stage_mm", entry.get("readback_mm")),
                gap_mm=entry.get("gap_mm"),
                run=RunFrame(kind, index, int(entry.get("sequence", -1))),
            )
        )
