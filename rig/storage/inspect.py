"""What a run folder holds: its status, frame counts, positions and problems (`zcam inspect`).

Problems are the frames that cannot be used: a journal line whose chunk is missing ("missing
chunk"), cut short or does not match its checksum, a journal whose last line was cut off, and
the planned frames never taken, once the run is no longer acquiring (a run whose record says
"running" while no process holds it was killed: it is reported interrupted, and its missing
frames count, and a session that never recorded its end reads "interrupted" too). Saturated
pixels are reported per frame, as a note rather than a problem.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from zcam.rig.storage.runs import JOURNAL_NAME, Damage, describe_damage, open_run


def inspect_run(run_dir: str | Path) -> dict[str, Any]:
    """Status, frame counts, positions, saturation and problems of a run."""
    run = open_run(run_dir)
    problems = run.verify()
    if run.journal_torn:
        problems.append(
            f"{JOURNAL_NAME}: the last line is cut off (a frame being committed when the run "
            "stopped; --resume takes it again)"
        )
    status = run.status
    missing = run.missing()
    if missing and status != "running":
        listed = describe_damage([Damage(kind, index, "not taken") for kind, index in missing])
        problems.append(f"{len(missing)} planned frames missing: {listed}")
    entries = run.frame_entries
    errors_mm = [abs(e["readback_mm"] - e["commanded_mm"]) for e in entries if "commanded_mm" in e]
    return {
        "path": str(run_dir),
        "status": status,
        "recorded_status": run.recorded_status,
        "created": run.record["created"],
        "updated": run.record["updated"],
        "firmware": run.record.get("firmware", {}),
        "frames_done": len(entries),
        "darks_done": len(run.journal) - len(entries),
        "events_planned": len(run.record["plan"]["events"]),
        "gap_range_mm": [float(run.gaps_mm.min()), float(run.gaps_mm.max())] if entries else None,
        "max_readback_error_mm": float(max(errors_mm)) if errors_mm else None,
        "retried_frames": sum(1 for e in run.journal if e.get("attempts", 1) > 1),
        "saturated_frames": {str(k): n for k, n in run.saturated().items()},
        "sessions": _sessions(run.record.get("sessions", []), status),
        "problems": problems,
    }


def _sessions(sessions: list[dict[str, Any]], status: str) -> list[str]:
    """`kind: outcome` per session; one without an outcome is running only while the run is."""
    last = len(sessions) - 1
    return [
        f"{session.get('kind', '?')}: "
        + str(
            session.get("outcome")
            or ("running" if k == last and status == "running" else "interrupted")
        )
        for k, session in enumerate(sessions)
    ]
