"""Robustness (issue 23, items 3, 5, 6 and 8): nothing is written through a hard link, nothing
hangs on a FIFO, bad input is exit 2 naming the key, and the smaller holes: staging folders of
killed starts, sessions killed outright, read-only file systems, control characters in names,
a garbage truth.json, the memory an npz import takes, and a simulated gap error beyond the
safe gap.

Real files, real processes: hard links made by `cp -al`, FIFOs made by os.mkfifo, a read-only
tmpfs in a private mount namespace (skipped where `unshare -rm` is not permitted), peak memory
read from the kernel's accounting of a child process (`ru_maxrss`).
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import signal
import struct
import subprocess
import sys
import textwrap
import zlib
from pathlib import Path

import numpy as np
import pytest

from zcam.config.profile import validate_profile
from zcam.rig.cli import main
from zcam.rig.plan import checked_plan
from zcam.rig.storage.inspect import inspect_run
from zcam.rig.storage.runs import JOURNAL_NAME, RunWriter, open_run

HANG_S = 120.0
"""A child that has not ended by then is stuck (a hang detector, not a measure of speed)."""
SHAPE = (6, 9)
MASK = ["--mask", "mseq-2-5", "--mask-pitch-mm", "0.08"]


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
    return {"commanded_mm": event.target_mm, "readback_mm": event.target_mm, "attempts": 1}


def _files(folder: Path) -> dict[str, str]:
    return {
        str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(folder.rglob("*"))
        if p.is_file()
    }


def _zcam(*argv: object, **kwargs) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "zcam", "-q", *map(str, argv)],
        capture_output=True,
        text=True,
        timeout=HANG_S,
        **kwargs,
    )


def _npz(path: Path, n: int = 4, shape: tuple[int, int] = (16, 20)) -> Path:
    frames = np.random.default_rng(1).random((n, *shape)).astype(np.float32)
    np.savez(path, frames=frames, gaps_mm=np.linspace(5.0, 8.0, n), pixel_pitch_mm=0.05)
    return path


@pytest.fixture
def run(tmp_path: Path) -> Path:
    """A small imported run."""
    source = str(_npz(tmp_path / "s.npz"))
    assert main(["-q", "import", source, "--out", str(tmp_path / "run"), *MASK]) == 0
    return tmp_path / "run"


# --- 3. hard links ---------------------------------------------------------------------------


def test_resuming_a_hard_linked_snapshot_leaves_the_original_as_it_was(tmp_path: Path) -> None:
    """`cp -al pA snap` links every file of both; resuming snap (a torn last line cut, a
    damaged chunk retaken, the missing frames written, the record and attributes replaced)
    changes none of pA's bytes, and pA still reads as it did."""
    profile = _profile()
    plan = checked_plan(profile)
    original = tmp_path / "pA"
    writer = RunWriter.create(original, profile, plan, SHAPE, np.uint16)
    writer.begin_session("start", {})
    for event in plan.events[:2]:
        writer.write_frame(event, _frame(event.sequence), _info(event))
    writer.end_session("interrupted")
    writer.close()
    with open(original / JOURNAL_NAME, "ab") as handle:
        handle.write(b'{"kind":"frame","index":2,"sha')  # a torn last line
    subprocess.run(["cp", "-al", str(original), str(tmp_path / "snap")], check=True)
    assert os.stat(original / JOURNAL_NAME).st_nlink == 2
    before = _files(original)
    missing_before = open_run(original).missing()

    writer, _ = RunWriter.resume(tmp_path / "snap", profile)
    writer.begin_session("resume", {})
    for event in plan.events[2:]:
        writer.write_frame(event, _frame(event.sequence), _info(event))
    writer.write_frame(plan.events[0], _frame(plan.events[0].sequence), _info(plan.events[0]))
    writer.end_session("completed")
    writer.close()

    assert _files(original) == before
    assert open_run(original).missing() == missing_before
    snap = open_run(tmp_path / "snap")
    assert snap.verify() == [] and snap.missing() == []


# --- 5. FIFOs --------------------------------------------------------------------------------


def test_a_camera_source_that_is_a_fifo_is_refused_not_opened(tmp_path: Path) -> None:
    fifo = tmp_path / "camera"
    os.mkfifo(fifo)
    code = f"""
        from zcam.config.camera import OpenCVCamera
        from zcam.rig.devices.opencv_camera import OpenCVCameraDriver
        from zcam.rig.errors import CameraError
        try:
            OpenCVCameraDriver(OpenCVCamera(source={str(fifo)!r}, backend="any")).open()
        except CameraError as error:
            print(error)
        """
    done = subprocess.run(
        [sys.executable, "-c", textwrap.dedent(code)],
        capture_output=True,
        text=True,
        timeout=HANG_S,
    )
    assert done.returncode == 0, done.stderr
    assert "is a FIFO or socket, not a camera or file" in done.stdout


def test_an_import_folder_holding_a_fifo_is_refused_in_one_line(tmp_path: Path) -> None:
    folder = tmp_path / "frames"
    folder.mkdir()
    (folder / "gaps.csv").write_text("file,gap_mm\na.png,5.0\nb.png,6.0\n")
    import cv2

    cv2.imwrite(str(folder / "a.png"), np.zeros((8, 8), np.uint16))
    os.mkfifo(folder / "b.png")
    done = _zcam("import", folder, "--out", tmp_path / "run", "--pixel-pitch-mm", "0.05")
    lines = done.stderr.strip().splitlines()
    assert done.returncode == 2 and len(lines) == 1, done.stderr
    assert "b.png" in lines[0] and not (tmp_path / "run").exists()


# --- 6. bad input is exit 2 naming the key ---------------------------------------------------

SIM = """
[geometry]
gap_at_stage_zero_mm = 2.0
[stage]
kind = "grbl"
port = "{port}"
soft_limits_mm = [0.5, 9.0]
[sim]
time_scale = 0.02
"""


def _png_bomb(path: Path, side: int) -> Path:
    """A valid 8-bit grey PNG of side × side zeros, a few hundred KB on disk."""
    squeeze = zlib.compressobj(9)
    row = b"\0" * (side + 1)
    body = b"".join(squeeze.compress(row) for _ in range(side)) + squeeze.flush()

    def chunk(kind: bytes, data: bytes) -> bytes:
        return (
            struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))
        )

    header = struct.pack(">IIBBBBB", side, side, 8, 0, 0, 0, 0)
    path.write_bytes(
        b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", header) + chunk(b"IDAT", body) + chunk(b"IEND", b"")
    )
    return path


def _tiff_claiming(path: Path, side: int) -> Path:
    """A TIFF whose one page claims side × side 8-bit pixels and holds none of them."""
    tags = [(256, 4, side), (257, 4, side), (258, 3, 8), (259, 3, 1), (262, 3, 1)]
    tags += [(273, 4, 8), (277, 3, 1), (278, 4, side), (279, 4, 0xFFFFFFFF)]
    ifd = struct.pack("<H", len(tags))
    ifd += b"".join(struct.pack("<HHII", tag, kind, 1, value) for tag, kind, value in tags)
    path.write_bytes(b"II*\0" + struct.pack("<I", 16) + b"\0" * 8 + ifd + b"\0\0\0\0")
    return path


@pytest.mark.parametrize(
    "extra, key",
    [
        ("[plan]\ngap_far_mm = 1e308\n", "plan.gap_far_mm"),
        ("[mask]\nkind = 'mseq'\npitch_mm = 1e-300\n", "mask.pitch_mm"),
        ("[sensor]\npixel_pitch_mm = 1e300\n", "sensor.pixel_pitch_mm"),
        ("[sim.truth]\ngap_error_mm = 0.6\n", "sim.truth.gap_error_mm"),
    ],
)
def test_non_physical_values_are_refused_naming_the_key(
    tmp_path: Path, extra: str, key: str
) -> None:
    profile = tmp_path / "rig.toml"
    profile.write_text(SIM.format(port="sim") + extra, encoding="utf-8")
    done = _zcam("config", "check", profile)
    lines = done.stderr.strip().splitlines()
    assert done.returncode == 2 and len(lines) == 1, done.stderr
    assert key in lines[0], lines[0]


def test_a_port_with_a_nul_byte_is_refused_naming_the_key(tmp_path: Path) -> None:
    profile = tmp_path / "rig.toml"
    profile.write_text(SIM.format(port="/dev/tty\\u0000USB0"), encoding="utf-8")
    done = _zcam("config", "check", profile)
    assert done.returncode == 2 and "stage.port" in done.stderr, done.stderr
    assert "control characters" in done.stderr


@pytest.mark.parametrize("kind", ["png bomb", "tiff claim"])
def test_config_check_reads_and_sizes_a_mask_file_as_acquire_would(
    tmp_path: Path, kind: str
) -> None:
    image = (
        _png_bomb(tmp_path / "mask.png", 12_000)
        if kind == "png bomb"
        else _tiff_claiming(tmp_path / "mask.tif", 80_000)
    )
    profile = tmp_path / "rig.toml"
    mask = f"[mask]\nkind = 'file'\npitch_mm = 0.03\npath = '{image.name}'\n"
    profile.write_text(SIM.format(port="sim") + mask, encoding="utf-8")
    done = _zcam("config", "check", profile)
    lines = done.stderr.strip().splitlines()
    assert done.returncode == 2 and len(lines) == 1, done.stderr
    assert "mask.path" in lines[0] and "more than 100000000" in lines[0], lines[0]


def test_a_png_bomb_given_to_import_mask_cells_is_refused(tmp_path: Path) -> None:
    bomb = _png_bomb(tmp_path / "cells.png", 12_000)
    done = _zcam(
        "import", _npz(tmp_path / "s.npz"), "--out", tmp_path / "run",
        "--mask-cells", bomb, "--mask-pitch-mm", "0.03",
    )  # fmt: skip
    lines = done.stderr.strip().splitlines()
    assert done.returncode == 2 and len(lines) == 1, done.stderr
    assert "more than 100000000" in lines[0] and not (tmp_path / "run").exists()


def test_a_calibration_with_a_zero_gap_range_is_refused_naming_the_key(
    run: Path, tmp_path: Path
) -> None:
    good = tmp_path / "cal.json"
    assert main(["-q", "calibrate", str(run), "--ideal", "--out", str(good)]) == 0
    data = json.loads(good.read_text())
    data["models"]["drift"]["gap_half_range_mm"] = 0
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps(data))
    done = _zcam("reconstruct", run, "--calibration", bad, "--dry-run")
    lines = done.stderr.strip().splitlines()
    assert done.returncode == 2 and len(lines) == 1, done.stderr
    assert "models.drift.gap_half_range_mm" in lines[0]


# --- 8. the smaller holes --------------------------------------------------------------------


def test_a_staging_folder_left_by_a_killed_start_is_removed_at_the_next_start(
    tmp_path: Path,
) -> None:
    """A start SIGKILLed between making its hidden `.run.new-…` folder and renaming it leaves
    the folder; the next start for that run removes it before it does anything else."""
    code = f"""
        import os, signal
        from pathlib import Path
        from zcam.rig.storage.folder import Folder
        from zcam.rig.storage.runs import _make_staging
        staging = _make_staging(Path({str(tmp_path / "run")!r}))
        Folder(staging).lock()
        os.kill(os.getpid(), signal.SIGKILL)
        """
    killed = subprocess.run([sys.executable, "-c", textwrap.dedent(code)], timeout=HANG_S)
    assert killed.returncode == -signal.SIGKILL
    assert len(list(tmp_path.glob(".run.new-*"))) == 1
    from zcam.rig.storage.runs import check_new_run_folder

    check_new_run_folder(tmp_path / "run")
    assert list(tmp_path.glob(".run.*")) == []


def test_a_session_killed_outright_reads_as_interrupted(tmp_path: Path) -> None:
    profile = _profile()
    plan = checked_plan(profile)
    writer = RunWriter.create(tmp_path / "run", profile, plan, SHAPE, np.uint16)
    writer.begin_session("start", {})
    writer.write_frame(plan.events[0], _frame(0), _info(plan.events[0]))
    assert inspect_run(tmp_path / "run")["sessions"] == ["start: running"]  # it holds the run
    writer.close()  # what a SIGKILL leaves: no session end, the lock free
    assert inspect_run(tmp_path / "run")["sessions"] == ["start: interrupted"]


def test_control_characters_in_a_run_name_are_escaped_in_the_output(tmp_path: Path) -> None:
    name = "run\x1b[2J\rstatus: completed\nproblems: 0"
    done = _zcam("import", _npz(tmp_path / "s.npz"), "--out", tmp_path / name, *MASK)
    assert done.returncode == 0, done.stderr
    shown = _zcam("inspect", tmp_path / name)
    assert shown.returncode == 0, shown.stderr
    assert "\x1b" not in shown.stdout and "\r" not in shown.stdout
    assert "run\\x1b[2J\\rstatus: completed\\nproblems: 0" in shown.stdout
    assert [line for line in shown.stdout.splitlines() if line.startswith("problems:")] == [
        "problems: 0"
    ]
    missing = _zcam("inspect", tmp_path / (name + "-missing"))
    assert missing.returncode == 2 and "\x1b" not in missing.stderr and "\r" not in missing.stderr
    assert all(line.startswith("zcam: ") for line in missing.stderr.splitlines())


@pytest.mark.parametrize(
    "truth",
    [b"not json", b"[1, 2]", b'{"schema": 2, "gap_at_stage_zero_mm": "far"}', b'{"schema": 9}'],
)
def test_a_garbage_truth_json_is_refused_by_every_reader(
    run: Path, tmp_path: Path, truth: bytes
) -> None:
    calibration = tmp_path / "cal.json"
    assert main(["-q", "calibrate", str(run), "--ideal", "--out", str(calibration)]) == 0
    (run / "truth.json").write_bytes(truth)
    for argv in (
        ("inspect", run),
        ("export", run, "--ome-tiff", tmp_path / "out.ome.tif"),
        ("reconstruct", run, "--calibration", calibration, "--dry-run"),
    ):
        done = _zcam(*argv)
        lines = done.stderr.strip().splitlines()
        assert done.returncode == 2 and len(lines) == 1, (argv, done.stderr)
        assert "truth.json" in lines[0], (argv, lines[0])


def _peak_rss_bytes(code: str) -> int:
    """The peak resident memory of a process running `code`: it runs as the only child of a
    fresh wrapper, which reports its children's ru_maxrss (Linux: KiB)."""
    wrapper = (
        "import resource, subprocess, sys; subprocess.run(sys.argv[1:], check=True); "
        "print(resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss)"
    )
    done = subprocess.run(
        [sys.executable, "-c", wrapper, sys.executable, "-c", code],
        capture_output=True,
        text=True,
        timeout=10 * HANG_S,
    )
    assert done.returncode == 0, done.stderr
    return int(done.stdout.split()[-1]) * 1024


@pytest.mark.slow
def test_an_npz_import_streams_its_frames(tmp_path: Path) -> None:
    """A 384 MiB npz of float64 frames (stored float32) is imported holding less than a
    quarter of it in memory above what a 1-frame import of the same shape holds: the frames
    are memory-mapped and written one at a time, not loaded, converted and reordered whole.
    (Measured as children, the bigger one second: ru_maxrss of the children is a maximum.)"""
    small, big = tmp_path / "small.npz", tmp_path / "big.npz"
    shape = (512, 512)
    np.savez(small, frames=np.zeros((2, *shape)), gaps_mm=[6.0, 5.0], pixel_pitch_mm=0.05)
    n = 192  # 192 frames of 2 MiB, in decreasing gaps (so reversed) and float64 (so converted)
    with open(big, "wb") as handle:
        np.savez(
            handle,
            frames=np.ones((n, *shape)),
            gaps_mm=np.linspace(8.0, 5.0, n),
            pixel_pitch_mm=0.05,
        )
    size = big.stat().st_size
    template = (
        "from zcam.rig.cli import main; "
        f"assert main(['-q', 'import', {{!r}}, '--out', {{!r}}, *{MASK!r}]) == 0"
    )
    baseline = _peak_rss_bytes(template.format(str(small), str(tmp_path / "small-run")))
    peak = _peak_rss_bytes(template.format(str(big), str(tmp_path / "big-run")))
    assert peak - baseline < size / 4, (peak - baseline, size)
    assert open_run(tmp_path / "big-run").verify() == []


# --- read-only file systems ------------------------------------------------------------------


def _namespace_available() -> bool:
    if shutil.which("unshare") is None:
        return False
    probe = subprocess.run(
        ["unshare", "-rm", "sh", "-c", "mount -t tmpfs -o size=64k tmpfs /mnt 2>/dev/null"],
        capture_output=True,
    )
    return probe.returncode == 0


@pytest.mark.skipif(
    not _namespace_available(), reason="unshare -rm / mount tmpfs not permitted here"
)
def test_writing_onto_a_read_only_file_system_is_one_line_before_the_work(
    run: Path, tmp_path: Path
) -> None:
    """calibrate, reconstruct, export and import onto a read-only tmpfs: each refuses in one
    line naming its output and the file system's word for it, exit 2, before any work (as
    acquire does), never a raw `[Errno 30]`."""
    calibration = tmp_path / "cal.json"
    assert main(["-q", "calibrate", str(run), "--ideal", "--out", str(calibration)]) == 0
    source = _npz(tmp_path / "s2.npz")
    fs, keep = tmp_path / "fs", tmp_path / "keep"
    fs.mkdir()
    keep.mkdir()
    commands = {
        "calibrate": f"calibrate {run} --ideal --out $FS/cal.json",
        "reconstruct": f"reconstruct {run} --calibration {calibration} --out $FS/vol",
        "export": f"export {run} --ome-tiff $FS/run.ome.tif",
        "import": f"import {source} --out $FS/run {' '.join(MASK)}",
    }
    script = 'mount -t tmpfs -o size=256k tmpfs "$FS" && mount -o remount,ro "$FS" || exit 9\n'
    for name, argv in commands.items():
        script += (
            f'"$PYTHON" -m zcam -q {argv} 2>"$KEEP/{name}.err"; echo $? > "$KEEP/{name}.code"\n'
        )
    env = {**os.environ, "FS": str(fs), "KEEP": str(keep), "PYTHON": sys.executable}
    done = subprocess.run(
        ["unshare", "-rm", "sh", "-c", script],
        env=env,
        capture_output=True,
        text=True,
        timeout=10 * HANG_S,
    )
    assert done.returncode == 0, done.stderr
    for name in commands:
        err = (keep / f"{name}.err").read_text().strip().splitlines()
        assert int((keep / f"{name}.code").read_text()) == 2, (name, err)
        assert len(err) == 1 and "Read-only file system" in err[0], (name, err)
        assert "Errno" not in err[0], (name, err)
