"""Nothing escapes its folder, nothing allocates what a header claims, structure errors name
the file and the key (issue 12 §5).

Every input is a real file written here: a run folder whose members are replaced by symbolic
links to copies outside it, a folder of frames whose CSV points outside, TIFF, npz and PNG files
whose headers claim far more than they hold (hand-made, so nothing large is written), a real
deflate bomb, and run records, journals and calibrations with broken structure. Each goes
through the command line (in this process) and must exit 2 with one line on stderr that names
the file (and the key), leaving anything outside the folder untouched.
"""

from __future__ import annotations

import contextlib
import json
import os
import struct
import zipfile
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest

from zcam.calib.record import ideal_calibration
from zcam.config.errors import InputError
from zcam.config.profile import validate_profile
from zcam.rig.cli import main
from zcam.rig.plan import checked_plan
from zcam.rig.storage.runs import JOURNAL_NAME, RECORD_NAME, RunWriter, open_run
from zcam.rig.workflows.acquire import run_acquisition

SHAPE = (6, 9)
GAPS_MM = [5.0, 6.0, 7.0, 8.0]


def _profile():
    return validate_profile(
        {
            "sensor": {"shape": list(SHAPE)},
            "plan": {"gap_near_mm": 5.0, "gap_far_mm": 8.0, "n_positions": 4},
            "stage": {"kind": "grbl", "soft_limits_mm": [4.0, 11.0]},
        }
    )


def _run(path: Path) -> Path:
    profile = _profile()
    plan = checked_plan(profile)
    writer = RunWriter.create(path, profile, plan, SHAPE, np.uint16)
    for event in plan.events:
        frame = np.full(SHAPE, 100 + event.index, np.uint16)
        writer.write_frame(event, frame, {"readback_mm": event.target_mm, "commanded_mm": 0.0})
    writer.end_session("completed")
    writer.close()
    return path


def _refused(capsys, argv: list[str], *fragments: str) -> str:
    code = main([str(a) for a in argv])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2, err
    assert len(err) == 1 and err[0].startswith("zcam: "), err
    for fragment in fragments:
        assert fragment in err[0], err
    return err[0]


# --- symbolic links in a run folder --------------------------------------------------------------

MEMBERS = [
    RECORD_NAME,
    JOURNAL_NAME,
    "truth.json",
    ".lock",
    "frames.zarr/0/c/1/0/0",
    "frames.zarr/0/c/2",
    "frames.zarr/0",
    "frames.zarr",
]


def _link_member(run_dir: Path, member: str, outside: Path) -> Path:
    """Move `member` out of the run (a copy the same as the original) and link it back."""
    inside = run_dir / member
    target = outside / member.replace("/", "_")
    if member == "truth.json":
        target.write_text('{"schema": 1}\n')
    elif member == ".lock":
        target = outside / "created-through-the-lock"
    else:
        os.rename(inside, target)
    inside.unlink(missing_ok=True)
    os.symlink(target, inside)
    return target


def _snapshot(folder: Path) -> dict[str, tuple[int, bytes]]:
    out = {}
    for path in sorted(folder.rglob("*")):
        if path.is_file():
            out[str(path)] = (path.stat().st_mtime_ns, path.read_bytes())
    return out


@pytest.mark.parametrize("member", MEMBERS)
def test_a_run_with_a_linked_member_is_refused_and_nothing_outside_changes(
    tmp_path, capsys, member
):
    run_dir = _run(tmp_path / "run")
    outside = tmp_path / "outside"
    outside.mkdir()
    target = _link_member(run_dir, member, outside)
    before = _snapshot(outside)
    _refused(capsys, ["inspect", run_dir], "symbolic link")
    _refused(capsys, ["export", run_dir, "--ome-tiff", tmp_path / "x.ome.tif"], "symbolic link")
    with pytest.raises(InputError, match="symbolic link"):
        RunWriter.resume(run_dir, _profile())
    opened = []

    @contextlib.contextmanager
    def devices(profile, home):
        opened.append(profile)
        yield None

    with pytest.raises(InputError, match="symbolic link"):
        run_acquisition(_profile(), run_dir, resume=True, devices=devices)
    assert opened == []
    assert _snapshot(outside) == before
    if member == ".lock":
        assert not target.exists()


def test_a_linked_run_folder_itself_is_fine(tmp_path):
    _run(tmp_path / "run")
    os.symlink(tmp_path / "run", tmp_path / "alias")
    assert open_run(tmp_path / "alias").verify() == []


# --- zcam import: a CSV that points outside its folder -------------------------------------------


@pytest.mark.parametrize("how", ["dotdot", "absolute", "link"])
def test_import_refuses_csv_paths_outside_the_source_folder(tmp_path, capsys, how):
    folder = tmp_path / "frames"
    folder.mkdir()
    secret = tmp_path / "secret.png"
    cv2.imwrite(str(secret), np.full(SHAPE, 7, np.uint16))
    outside = {"dotdot": "../secret.png", "absolute": str(secret), "link": "link.png"}[how]
    names = ["f0.png", outside, "f2.png"]
    for k in (0, 2):
        cv2.imwrite(str(folder / f"f{k}.png"), np.full(SHAPE, k, np.uint16))
    if how == "link":
        os.symlink(secret, folder / "link.png")
    (folder / "map.csv").write_text(
        "".join(f"{n},{g}\n" for n, g in zip(names, GAPS_MM, strict=False))
    )
    line = _refused(
        capsys,
        ["import", folder, "--out", tmp_path / "run", "--pixel-pitch-mm", "0.01"],
        "map.csv: line 2",
        "outside the source folder",
    )
    assert names[1] in line
    assert not (tmp_path / "run").exists()


# --- headers that claim more than the memory budget ---------------------------------------------


def _tiff_claiming(path: Path, rows: int, columns: int) -> None:
    """A 150-byte uncompressed 16-bit TIFF whose header claims rows × columns pixels."""
    entries = [
        (256, 4, 1, columns),
        (257, 4, 1, rows),
        (258, 3, 1, 16),
        (259, 3, 1, 1),
        (262, 3, 1, 1),
        (273, 4, 1, 8),
        (277, 3, 1, 1),
        (278, 4, 1, rows),
        (279, 4, 1, 0xFFFFFFFF),
    ]
    ifd = struct.pack("<H", len(entries))
    for tag, kind, count, value in entries:
        ifd += struct.pack("<HHII", tag, kind, count, value)
    path.write_bytes(b"II*\x00" + struct.pack("<I", 8) + ifd + struct.pack("<I", 0))


def _npz_claiming(path: Path, shape: tuple[int, ...]) -> None:
    """An npz whose `frames.npy` header claims `shape` float32 and holds no data."""
    header = np.lib.format.header_data_from_array_1_0(np.zeros((1, 1, 1), np.float32))
    header["shape"] = shape
    member = Path(path).with_suffix(".member")
    with open(member, "wb") as handle:
        np.lib.format.write_array_header_1_0(handle, header)
    with zipfile.ZipFile(path, "w") as archive:
        archive.write(member, "frames.npy")
        archive.writestr("gaps_mm.npy", _npy(np.asarray(GAPS_MM)))
    member.unlink()


def _npy(array: np.ndarray) -> bytes:
    import io

    buffer = io.BytesIO()
    np.save(buffer, array)
    return buffer.getvalue()


def _deflate_bomb(path: Path, n_frames: int) -> None:
    """A real npz of 1000 × 1000 zero frames, deflated to a few hundred KiB."""
    header = np.lib.format.header_data_from_array_1_0(np.zeros((1, 1, 1), np.uint8))
    header["shape"] = (n_frames, 1000, 1000)
    block = bytes(1 << 20)
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED) as archive:
        with archive.open("frames.npy", "w", force_zip64=True) as member:
            np.lib.format.write_array_header_1_0(member, header)
            for _ in range(n_frames * 10**6 // len(block)):
                member.write(block)
            member.write(bytes(n_frames * 10**6 % len(block)))
        archive.writestr("gaps_mm.npy", _npy(np.linspace(5, 8, n_frames)))


def _png_claiming(path: Path, rows: int, columns: int) -> None:
    def chunk(kind: bytes, data: bytes) -> bytes:
        return (
            struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))
        )

    ihdr = struct.pack(">IIBBBBB", columns, rows, 16, 0, 0, 0, 0)
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IEND", b""))


def test_a_tiff_header_claiming_20_gib_is_refused_before_reading(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("ZCAM_MEMORY_BUDGET", "1G")
    _tiff_claiming(tmp_path / "huge.tif", 100_000, 100_000)
    (tmp_path / "g.csv").write_text("5\n")
    _refused(
        capsys,
        [
            "import",
            tmp_path / "huge.tif",
            "--out",
            tmp_path / "run",
            "--gaps-mm",
            tmp_path / "g.csv",
            "--pixel-pitch-mm",
            "0.01",
        ],
        "huge.tif",
        "18.6 GiB",
        "memory budget of 1.0 GiB",
        "ZCAM_MEMORY_BUDGET",
    )


def test_an_npz_header_claiming_4_tib_is_refused_before_reading(tmp_path, capsys):
    # Default budget: half the available memory, far below 4 TiB on any machine.
    _npz_claiming(tmp_path / "huge.npz", (10_000, 10_000, 10_000))
    _refused(
        capsys,
        ["import", tmp_path / "huge.npz", "--out", tmp_path / "run", "--pixel-pitch-mm", "0.01"],
        "huge.npz: frames.npy",
        "3.6 TiB",
    )


@pytest.mark.slow
def test_a_deflate_bomb_is_refused_by_its_inflated_size(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("ZCAM_MEMORY_BUDGET", "64M")
    _deflate_bomb(tmp_path / "bomb.npz", 200)
    assert (tmp_path / "bomb.npz").stat().st_size < 2**20
    _refused(
        capsys,
        ["import", tmp_path / "bomb.npz", "--out", tmp_path / "run", "--pixel-pitch-mm", "0.01"],
        "bomb.npz: frames.npy",
        "190.7 MiB",
    )


def test_a_png_frame_claiming_more_than_the_budget_is_refused(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("ZCAM_MEMORY_BUDGET", "1G")
    folder = tmp_path / "frames"
    folder.mkdir()
    _png_claiming(folder / "f0.png", 100_000, 100_000)
    (folder / "map.csv").write_text("f0.png,5.0\n")
    _refused(
        capsys,
        ["import", folder, "--out", tmp_path / "run", "--pixel-pitch-mm", "0.01"],
        "f0.png",
        "memory budget",
    )


def test_a_bad_budget_setting_names_the_variable(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("ZCAM_MEMORY_BUDGET", "lots")
    _npz_claiming(tmp_path / "s.npz", (2, 3, 3))
    _refused(
        capsys, ["import", tmp_path / "s.npz", "--out", tmp_path / "run"], "ZCAM_MEMORY_BUDGET"
    )


# --- structure errors in run.json, the journal and calibration.json -----------------------------


def _edit_record(run_dir: Path, edit) -> None:
    path = run_dir / RECORD_NAME
    if callable(edit):
        record = json.loads(path.read_text())
        edit(record)
        path.write_text(json.dumps(record))
    else:
        path.write_text(edit)


RECORD_CASES = {
    "nested 100000 deep": ("[" * 100_000 + "]" * 100_000, "nested too deeply"),
    "arrays a list": (lambda r: r.update(arrays=[]), "arrays: expected an object"),
    "events a number": (lambda r: r["plan"].update(events=5), "plan.events: expected a list"),
    "event without index": (
        lambda r: r["plan"]["events"][0].pop("index"),
        "plan.events[0].index: expected a new slot",
    ),
    "shape of floats": (
        lambda r: r["arrays"]["frame"].update(shape=[4.0, 6, 9]),
        "arrays.frame.shape: expected [frames, rows, columns]",
    ),
    "dtype an object": (
        lambda r: r["arrays"]["frame"].update(dtype={"a": 1}),
        "arrays.frame.dtype: expected an integer or float dtype",
    ),
    "status a number": (lambda r: r.update(status=5), "status: expected a string"),
    "sessions of strings": (lambda r: r.update(sessions=["x"]), "sessions[0]: expected an object"),
    "array shape differs": (
        lambda r: r["arrays"]["frame"].update(shape=[4, 6, 10]),
        "zarr.json: expected shape [4, 6, 10]",
    ),
}


@pytest.mark.parametrize("case", list(RECORD_CASES))
def test_a_broken_run_record_names_the_file_and_key(tmp_path, capsys, case):
    edit, fragment = RECORD_CASES[case]
    run_dir = _run(tmp_path / "run")
    _edit_record(run_dir, edit)
    _refused(capsys, ["inspect", run_dir], fragment)


def _journal_line(run_dir: Path, number: int, edit) -> None:
    path = run_dir / JOURNAL_NAME
    lines = path.read_text().splitlines()
    if callable(edit):
        entry = json.loads(lines[number])
        edit(entry)
        lines[number] = json.dumps(entry)
    else:
        lines[number] = edit
    path.write_text("\n".join(lines) + "\n")


JOURNAL_CASES = {
    "index 1e400": (
        lambda e: e.update(index=1e400),
        "line 2: index: expected an integer ≥ 0, got inf",
    ),
    "index beyond the plan": (
        lambda e: e.update(index=99_999),
        "entry 2 (frame 99999): index: expected a planned slot",
    ),
    "kind unknown": (lambda e: e.update(kind="banana"), "line 2: kind: expected 'frame' or 'dark'"),
    "sha256 a number": (lambda e: e.update(sha256=5), "line 2: sha256: expected 64 hex digits"),
    "readback a string": (
        lambda e: e.update(readback_mm="5"),
        "line 2: readback_mm: expected a finite number",
    ),
    "a list, not an object": ("[1, 2]", "line 2: expected a JSON object, got list"),
    "garbage mid-file": ('{"kind": "fra', "line 2: expected a JSON object"),
    "nested 100000 deep": ("[" * 100_000 + "]" * 100_000, "line 2: expected a JSON object"),
}


@pytest.mark.parametrize("case", list(JOURNAL_CASES))
def test_a_broken_journal_names_the_file_line_and_key(tmp_path, capsys, case):
    edit, fragment = JOURNAL_CASES[case]
    run_dir = _run(tmp_path / "run")
    _journal_line(run_dir, 1, edit)
    _refused(capsys, ["inspect", run_dir], f"{JOURNAL_NAME}", fragment)


def _calibration_data() -> dict:
    stage = np.array([5.0, 6.0, 7.0, 8.0])
    return ideal_calibration(stage, stage, 0.0768, SHAPE, 100.0).to_dict()


CALIBRATION_CASES = {
    "nested 100000 deep": ("[" * 100_000 + "]" * 100_000, "nested too deeply"),
    "positions an object": (
        lambda c: c.update(positions={"a": 1}),
        "positions: expected a JSON list",
    ),
    "pixel pitch a string": (
        lambda c: c.update(pixel_pitch_mm="x"),
        "pixel_pitch_mm: expected a finite number",
    ),
    "frame shape a string": (
        lambda c: c.update(frame_shape="ab"),
        "frame_shape: expected a JSON list",
    ),
    "a position without gap": (
        lambda c: c["positions"][2].pop("gap_mm"),
        "positions[2]: gap_mm: missing",
    ),
    "drift degree 10^9": (
        lambda c: c["models"]["drift"].update(degree=10**9),
        "models.drift: degree: 1000000000 has 1000000001 terms",
    ),
    "drift coefficients short": (
        lambda c: c["models"]["drift"].update(degree=1),
        "models.drift: coefficients_px: expected two rows of 2 numbers",
    ),
    "scale model extra key": (
        lambda c: c["models"]["scale"].update(colour="red"),
        "models.scale:",
    ),
}


@pytest.mark.parametrize("case", list(CALIBRATION_CASES))
def test_a_broken_calibration_names_the_file_and_key(tmp_path, capsys, case):
    edit, fragment = CALIBRATION_CASES[case]
    path = tmp_path / "calibration.json"
    data = _calibration_data()
    if callable(edit):
        edit(data)
        path.write_text(json.dumps(data))
    else:
        path.write_text(edit)
    run_dir = _run(tmp_path / "run")
    argv = ["reconstruct", run_dir, "--calibration", path, "--out", tmp_path / "vol"]
    _refused(capsys, argv, "calibration.json", fragment)


def test_a_drift_degree_the_run_cannot_fit_is_refused_before_registration(tmp_path, capsys, mocker):
    run_dir = _run(tmp_path / "run")
    register = mocker.patch("zcam.calib.record.register_stack")
    argv = ["calibrate", run_dir, "--source-depth-mm", "50", "--out", tmp_path / "c.json"]
    _refused(
        capsys,
        [*argv, "--drift-degree", "1000000000"],
        "drift_degree: expected at most 2 for the 4 positions",
    )
    assert not register.called


def test_a_fifo_for_a_run_record_is_refused_not_waited_on(tmp_path, capsys):
    run_dir = _run(tmp_path / "run")
    (run_dir / RECORD_NAME).unlink()
    os.mkfifo(run_dir / RECORD_NAME)
    _refused(capsys, ["inspect", run_dir], "run.json", "expected a plain file")
