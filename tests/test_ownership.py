"""Port ownership (rig.devices.ownership): where lock files and sockets live, how a port is
keyed, and the holder a second opener is told about; real files and real flocks."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from zcam.rig.devices import ownership
from zcam.rig.errors import PortBusy


@pytest.fixture
def runtime(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    folder = tmp_path / "rt"
    monkeypatch.setenv(ownership.RUNTIME_ENV, str(folder))
    return folder


def test_the_runtime_folder_is_zcam_runtime_dir_else_xdg_else_tmp(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv(ownership.RUNTIME_ENV, str(tmp_path / "own"))
    assert ownership.runtime_dir() == tmp_path / "own"
    monkeypatch.delenv(ownership.RUNTIME_ENV)
    monkeypatch.setenv("XDG_RUNTIME_DIR", str(tmp_path / "xdg"))
    assert ownership.runtime_dir() == tmp_path / "xdg" / "zcam"
    assert (tmp_path / "xdg" / "zcam").stat().st_mode & 0o777 == 0o700
    monkeypatch.delenv("XDG_RUNTIME_DIR")
    assert ownership.runtime_dir().name == f"zcam-{os.getuid()}"


def test_a_port_is_keyed_by_its_real_path(runtime: Path, tmp_path: Path) -> None:
    device = tmp_path / "ttyUSB0"
    device.touch()
    alias = tmp_path / "by-id"
    alias.symlink_to(device)
    assert ownership.lock_path(str(alias)) == ownership.lock_path(str(device))
    assert ownership.socket_path(str(alias)) == ownership.socket_path(str(device))


def test_socket_paths_stay_under_the_af_unix_limit(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    deep = tmp_path / ("d" * 60) / ("e" * 60)
    monkeypatch.setenv(ownership.RUNTIME_ENV, str(deep))
    path = ownership.socket_path("/dev/ttyUSB0")
    assert len(os.fsencode(path)) <= ownership.SOCKET_PATH_MAX
    assert path.parent.name == f"zcam-{os.getuid()}"


def test_only_serial_devices_are_owned() -> None:
    assert ownership.is_owned_port("/dev/ttyUSB0")
    assert not ownership.is_owned_port("sim")
    assert not ownership.is_owned_port("loop://")


def test_a_second_owner_is_refused_naming_the_first_and_the_lock_is_free_after(
    runtime: Path,
) -> None:
    first = ownership.PortLock("/dev/ttyZCAM0")
    first.acquire()
    try:
        record = json.loads(ownership.lock_path("/dev/ttyZCAM0").read_text())
        assert record["pid"] == os.getpid() and record["service"] is False
        with pytest.raises(PortBusy) as refused:
            ownership.PortLock("/dev/ttyZCAM0").acquire()
        message = str(refused.value)
        assert message.startswith("stage.port /dev/ttyZCAM0: held by ")
        assert f"(pid {os.getpid()}) since " in message
        assert message.endswith("zcam stage PROFILE stop stops it from here")
        spelled = refused.value.with_profile("rig.toml")
        assert str(spelled).endswith("zcam stage rig.toml stop stops it from here")
    finally:
        first.release()
    assert ownership.holder("/dev/ttyZCAM0") is None
    with ownership.PortLock("/dev/ttyZCAM0"):
        pass


def test_another_process_sees_the_holder_and_takes_over_once_it_is_gone(runtime: Path) -> None:
    code = (
        "import sys, time; from zcam.rig.devices.ownership import PortLock; "
        "lock = PortLock('/dev/ttyZCAM1'); lock.acquire(); print('held', flush=True); "
        "sys.stdin.readline()"
    )
    child = subprocess.Popen(
        [sys.executable, "-c", code, "--fake-arg"],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
        env=os.environ | {ownership.RUNTIME_ENV: str(runtime)},
    )
    assert child.stdout is not None and child.stdout.readline() == "held\n"
    holder = ownership.holder("/dev/ttyZCAM1")
    assert holder is not None and holder.pid == child.pid
    with pytest.raises(PortBusy, match=rf"\(pid {child.pid}\)"):
        ownership.PortLock("/dev/ttyZCAM1").acquire()
    child.kill()
    child.communicate()
    assert ownership.holder("/dev/ttyZCAM1") is None  # its flock died with it
    with ownership.PortLock("/dev/ttyZCAM1"):
        assert ownership.holder("/dev/ttyZCAM1").pid == os.getpid()  # type: ignore[union-attr]


def test_the_command_line_is_shown_as_typed() -> None:
    main = str(Path(ownership.__file__).parents[2] / "__main__.py")
    assert ownership.command_line([main, "acquire", "rig.toml", "--out", "run 1"]) == (
        "zcam acquire rig.toml --out 'run 1'"
    )
    assert ownership.command_line(["/venv/bin/zcam", "stage", "P", "serve"]) == (
        "zcam stage P serve"
    )
