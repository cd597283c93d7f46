"""Local security (issue 23, DESIGN.md §6's threat model): another local user cannot reach a
port's lock, its control socket, or a sweep's scheduler, and the control socket validates what
it is sent.

The tests with a second local user need root, to create that user (`zcam-second`, a system
user without a home, created here when missing) and to run its code: each of its steps is a
child process started with that user's uid and gid (subprocess `user=`/`group=`), with an
interpreter it may execute (this one, or the system's python3 reading this environment's
site-packages). CI runs as root; elsewhere they are skipped, saying why.
"""

from __future__ import annotations

import json
import os
import pwd
import shutil
import socket
import subprocess
import sys
import sysconfig
import tempfile
import textwrap
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from zcam.config.stage import GrblStage
from zcam.rig.devices import ownership
from zcam.rig.devices import service as service_module
from zcam.rig.devices.grbl import GrblStageDriver
from zcam.rig.devices.ownership import Holder
from zcam.rig.devices.service import OwnedStage, ServiceStage
from zcam.rig.errors import StageError
from zcam.rig.workflows import sweep
from zcam.sim.emulators import grbl_emulator_settings
from zcam.sim.grbl import GrblEmulator

SECOND_USER = "zcam-second"
HANG_S = 60.0
"""How long a test waits for something that must happen at once before calling it a hang
(never a measure of speed: a settle it ends is an hour long)."""


@pytest.fixture(scope="session")
def second_user() -> Iterator[pwd.struct_passwd]:
    """A second local user (made here, and removed again, when missing)."""
    if os.geteuid() != 0:
        pytest.skip("needs root to create and act as a second local user (CI runs as root)")
    if shutil.which("useradd") is None:
        pytest.skip("needs useradd to create a second local user")
    created = False
    try:
        user = pwd.getpwnam(SECOND_USER)
    except KeyError:
        subprocess.run(
            ["useradd", "--system", "--no-create-home", "--shell", "/bin/false", SECOND_USER],
            check=True,
            capture_output=True,
        )
        created = True
        user = pwd.getpwnam(SECOND_USER)
    yield user
    if created:
        subprocess.run(["userdel", SECOND_USER], check=False, capture_output=True)


def _interpreter(user: pwd.struct_passwd, needs: str) -> tuple[str, dict[str, str]]:
    """A Python the user may run that imports `needs`, and its environment."""
    site = sysconfig.get_paths()["purelib"]
    for python, extra in ((sys.executable, {}), ("/usr/bin/python3", {"PYTHONPATH": site})):
        env = {"PATH": "/usr/bin:/bin", "HOME": "/", **extra}
        try:
            probe = subprocess.run(
                [python, "-c", f"import {needs}"],
                user=user.pw_uid,
                group=user.pw_gid,
                extra_groups=[],
                env=env,
                cwd="/",
                capture_output=True,
            )
        except OSError:  # not executable by that user (under a private home folder)
            continue
        if probe.returncode == 0:
            return python, env
    pytest.skip(f"no Python that the second user may run imports {needs}")


def as_user(user: pwd.struct_passwd, code: str, *args: str, needs: str = "os") -> Any:
    """Start `code` as `user` (stdout a pipe, text)."""
    python, env = _interpreter(user, needs)
    return subprocess.Popen(
        [python, "-c", textwrap.dedent(code), *args],
        user=user.pw_uid,
        group=user.pw_gid,
        extra_groups=[],
        env=env,
        cwd="/",
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


@pytest.fixture
def shared_tmp() -> Iterator[Path]:
    """A world-writable sticky folder, as /tmp is, that both users can reach."""
    folder = Path(tempfile.mkdtemp(prefix="zcam-shared-"))
    folder.chmod(0o1777)
    yield folder
    shutil.rmtree(folder, ignore_errors=True)


BENCH = """
[geometry]
gap_at_stage_zero_mm = 2.0

[stage]
kind = "grbl"
port = "{port}"
steps_per_mm = 800.0
soft_limits_mm = [0.0, 15.0]
home_direction = "positive"
home_position_mm = 16.0
max_speed_mm_s = 5.0
accel_mm_s2 = 50.0
"""


def _lock_name(port: str, tmp_path: Path) -> str:
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv(ownership.RUNTIME_ENV, str(tmp_path / "names"))
        return ownership.lock_path(port).name


# --- 1. the runtime folder, the lock and the socket ------------------------------------------


def test_a_runtime_folder_planted_by_another_user_is_refused_and_nothing_is_truncated(
    second_user: pwd.struct_passwd, shared_tmp: Path, tmp_path: Path
) -> None:
    """User B makes /tmp/zcam-<uid of A> first (mode 0777) with a link named like A's lock to
    a file of A's: A's `zcam stage P status` refuses the folder in one line (exit 2) and the
    file keeps its bytes."""
    port = "/dev/ttyZCAMsecurity"
    victim = tmp_path / "precious.txt"
    victim.write_text("twenty-seven bytes of data\n")
    planted = shared_tmp / f"zcam-{os.getuid()}"
    plant = as_user(
        second_user,
        """
        import os, sys
        folder, link, target = sys.argv[1:4]
        os.mkdir(folder)
        os.chmod(folder, 0o777)
        os.symlink(target, os.path.join(folder, link))
        """,
        str(planted),
        _lock_name(port, tmp_path),
        str(victim),
    )
    assert plant.wait() == 0, plant.stderr.read() if plant.stderr else ""
    profile = tmp_path / "bench.toml"
    profile.write_text(BENCH.format(port=port), encoding="utf-8")
    env = {
        k: v for k, v in os.environ.items() if k not in (ownership.RUNTIME_ENV, "XDG_RUNTIME_DIR")
    }
    done = subprocess.run(
        [sys.executable, "-m", "zcam", "stage", str(profile), "status"],
        env=env | {"TMPDIR": str(shared_tmp)},
        capture_output=True,
        text=True,
        timeout=HANG_S,
    )
    assert done.returncode == 2, done.stderr
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and f"belongs to uid {second_user.pw_uid}, not to you" in lines[0]
    assert victim.read_text() == "twenty-seven bytes of data\n"


@pytest.mark.parametrize(
    "make, problem",
    [
        (lambda p: (p.mkdir(), p.chmod(0o777)), "has mode 0777, open to other users"),
        (
            lambda p: (p.with_name("elsewhere").mkdir(mode=0o700), p.symlink_to("elsewhere")),
            "is a symbolic link",
        ),
        (lambda p: p.write_text(""), "is not a folder"),
    ],
)
def test_a_runtime_folder_that_is_not_private_is_refused(
    make: Any, problem: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    folder = tmp_path / "rt"
    make(folder)
    monkeypatch.setenv(ownership.RUNTIME_ENV, str(folder))
    with pytest.raises(
        Exception, match=f"zcam's runtime folder .* {problem}; .* set ZCAM_RUNTIME_DIR"
    ):
        ownership.PortLock("/dev/ttyZCAMx").acquire()


def test_a_lock_file_that_is_a_link_is_refused_not_followed(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    runtime = tmp_path / "rt"
    monkeypatch.setenv(ownership.RUNTIME_ENV, str(runtime))
    victim = tmp_path / "victim"
    victim.write_text("keep me")
    ownership.lock_path("/dev/ttyZCAMy").symlink_to(victim)
    with pytest.raises(Exception, match="a port lock that is a symbolic link"):
        ownership.PortLock("/dev/ttyZCAMy").acquire()
    with pytest.raises(Exception, match="a port lock that is a symbolic link"):
        ownership.holder("/dev/ttyZCAMy")
    assert victim.read_text() == "keep me"


GRBL = GrblStage(
    soft_limits_mm=(0.0, 15.0),
    timeout_margin_s=0.2,
    reply_timeout_s=0.25,
    connect_timeout_s=1.0,
    max_speed_mm_s=30.0,
    accel_mm_s2=300.0,
)


@pytest.fixture
def service(
    shared_tmp: Path, monkeypatch: pytest.MonkeyPatch
) -> Iterator[tuple[OwnedStage, GrblEmulator]]:
    """`zcam stage P serve`'s owner of a GRBL emulator's pty, homed, with its runtime folder
    in a folder that every user may enter (as /tmp)."""
    monkeypatch.setenv(ownership.RUNTIME_ENV, str(shared_tmp / "rt"))
    with GrblEmulator(grbl_emulator_settings(GRBL, time_scale=0.05)) as emulator:
        owned = OwnedStage(GrblStageDriver(GRBL, port=emulator.port), service=True)
        owned.connect()
        try:
            owned.home()
            yield owned, emulator
        finally:
            owned.close()


def test_the_service_refuses_another_users_requests(
    second_user: pwd.struct_passwd,
    service: tuple[OwnedStage, GrblEmulator],
) -> None:
    """Were the socket reachable (its folder and mode opened here on purpose), another user's
    `stop` and `move_to` are refused naming the uid, and the stage does not move."""
    owned, emulator = service
    path = owned.lock.socket
    path.parent.chmod(0o711)
    path.chmod(0o666)
    before_mm = emulator.position_mm()
    intruder = as_user(
        second_user,
        """
        import json, socket, sys
        for request in ({"op": "stop"}, {"op": "move_to", "args": [3.0, 0.0]}):
            sock = socket.socket(socket.AF_UNIX)
            sock.connect(sys.argv[1])
            sock.sendall(json.dumps(request).encode() + b"\\n")
            print(sock.makefile("rb").readline().decode().strip(), flush=True)
        """,
        str(path),
    )
    out, err = intruder.communicate(timeout=HANG_S)
    assert intruder.returncode == 0, err
    replies = [json.loads(line) for line in out.splitlines()]
    assert len(replies) == 2
    for reply in replies:
        assert reply["ok"] is False
        assert f"refused a connection from uid {second_user.pw_uid}" in reply["error"]["detail"]
    assert emulator.position_mm() == before_mm
    assert owned.move_to(2.0) == pytest.approx(2.0, abs=1e-3)  # nothing was stopped


def test_a_client_refuses_a_control_socket_served_by_another_user(
    second_user: pwd.struct_passwd,
    shared_tmp: Path,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """A lock whose record names a socket that another user serves (a fake service that says
    yes to everything) is refused on connecting: no request of ours reaches it."""
    monkeypatch.setenv(ownership.RUNTIME_ENV, str(tmp_path / "rt"))
    sock_path = shared_tmp / "fake.sock"
    settings = GRBL.model_copy(update={"port": "/dev/ttyZCAMfake"})
    fake = as_user(
        second_user,
        """
        import json, os, socket, sys
        path, settings = sys.argv[1], json.loads(sys.argv[2])
        server = socket.socket(socket.AF_UNIX)
        server.bind(path)
        os.chmod(path, 0o777)
        server.listen(1)
        print("ready", flush=True)
        conn, _ = server.accept()
        stream = conn.makefile("rb")
        for line in stream:
            print(line.decode().strip(), flush=True)
            result = {"settings": settings, "name": "fake"} if b"hello" in line else 6.0
            conn.sendall(json.dumps({"ok": True, "result": result, "state": {}}).encode() + b"\\n")
        """,
        str(sock_path),
        json.dumps(settings.model_dump(mode="json")),
    )
    try:
        assert fake.stdout is not None and fake.stdout.readline() == "ready\n"
        owner = Holder(fake.pid, "zcam stage P serve", "", str(sock_path), True)
        stage = ServiceStage(settings, owner)
        with pytest.raises(StageError, match=f"served by uid {second_user.pw_uid}, not by you"):
            stage.connect()
            stage.move_to(6.0)
    finally:
        fake.kill()
        out, _ = fake.communicate()
    assert "move_to" not in out and "hello" not in out


# --- 7. what the control socket is sent ------------------------------------------------------


class _Session:
    """A raw connection to an owner's control socket."""

    def __init__(self, path: Path) -> None:
        self.sock = socket.socket(socket.AF_UNIX)
        self.sock.settimeout(HANG_S)
        self.sock.connect(str(path))
        self.stream = self.sock.makefile("rb")

    def send(self, raw: bytes) -> dict[str, Any]:
        self.sock.sendall(raw)
        line = self.stream.readline()
        assert line, "the owner closed the connection without a reply"
        reply: dict[str, Any] = json.loads(line)
        return reply

    def request(self, op: str, *args: Any) -> dict[str, Any]:
        return self.send(
            json.dumps({"op": op, "args": list(args), "from": "test"}).encode() + b"\n"
        )

    def close(self) -> None:
        self.stream.close()
        self.sock.close()


@pytest.mark.parametrize(
    "args, key",
    [
        ([3.0, -1.0], "settle_s"),
        ([3.0, float("nan")], "settle_s"),
        ([3.0, 1e6], "settle_s"),
        ([3.0, "0.5"], "settle_s"),
        ([float("inf"), 0.0], "target_mm"),
        ([3.0], "expected 2 arguments"),
    ],
)
def test_a_move_request_is_validated_with_the_profiles_types(
    service: tuple[OwnedStage, GrblEmulator], args: list[Any], key: str
) -> None:
    owned, emulator = service
    before_mm = emulator.position_mm()
    session = _Session(owned.lock.socket)
    try:
        reply = session.request("move_to", *args)
        assert reply["ok"] is False and reply["error"]["type"] == "InputError"
        assert key in reply["error"]["detail"]
        assert session.request("position")["ok"]  # the session goes on
    finally:
        session.close()
    assert emulator.position_mm() == before_mm


@pytest.mark.parametrize(
    "request_, detail",
    [
        ({"op": "shutdown"}, "op: unknown 'shutdown'"),
        ({"op": "status", "args": [1]}, "status: takes no arguments"),
        ({"op": "status", "sudo": True}, "sudo"),
        ({"op": 7}, "op"),
    ],
)
def test_an_unknown_or_malformed_request_is_refused(
    service: tuple[OwnedStage, GrblEmulator], request_: dict[str, Any], detail: str
) -> None:
    owned, _ = service
    session = _Session(owned.lock.socket)
    try:
        reply = session.send(json.dumps(request_).encode() + b"\n")
        assert reply["ok"] is False and detail in reply["error"]["detail"]
    finally:
        session.close()


def test_a_request_line_without_end_is_cut_at_the_cap(
    service: tuple[OwnedStage, GrblEmulator],
) -> None:
    """A line with no newline is not buffered without limit: past REQUEST_MAX_BYTES the owner
    answers with a refusal (while the line is still coming) and reads past its end, a cap at
    a time; the session then goes on."""
    owned, _ = service
    session = _Session(owned.lock.socket)
    try:
        block = b"x" * 65536
        for _ in range(64 * service_module.REQUEST_MAX_BYTES // len(block)):  # 64 times the cap
            session.sock.sendall(block)
        reply = json.loads(session.stream.readline())  # sent before the line ended
        assert reply[
            "ok"
        ] is False and f"longer than {service_module.REQUEST_MAX_BYTES} bytes" in str(reply)
        assert session.send(b"\n" + json.dumps({"op": "position"}).encode() + b"\n")["ok"]
    finally:
        session.close()


def test_a_stop_ends_a_settle_and_status_is_answered_meanwhile(
    service: tuple[OwnedStage, GrblEmulator],
) -> None:
    """A move with the longest settle a profile allows (an hour): `status` from another
    session is answered during the settle, and a stop ends it at once with StageStopped."""
    owned, _ = service
    mover = _Session(owned.lock.socket)
    replies: list[dict[str, Any]] = []
    thread = threading.Thread(target=lambda: replies.append(mover.request("move_to", 3.0, 3600.0)))
    thread.start()
    other = _Session(owned.lock.socket)
    try:
        position_mm = None
        while position_mm != pytest.approx(3.0, abs=1e-3):  # each status is answered at once
            status = other.request("status")
            assert status["ok"], status
            position_mm = status["result"]["position_mm"]
        assert thread.is_alive()  # at the target, settling
        assert other.request("stop")["ok"]
        thread.join(HANG_S)
        assert not thread.is_alive(), "the stop did not end the settle"
        assert replies[0]["ok"] is False and replies[0]["error"]["type"] == "StageStopped"
    finally:
        other.close()
        mover.close()


# --- 2. the sweep's dask cluster -------------------------------------------------------------


@pytest.fixture
def sweep_cluster() -> Iterator[Any]:
    distributed = pytest.importorskip("distributed")
    with sweep.local_cluster(distributed, 1) as cluster, distributed.Client(cluster) as client:
        client.wait_for_workers(1)
        yield cluster


def _listening(pid: int) -> list[tuple[str, int]]:
    """The TCP addresses that `pid` and its children listen on."""
    psutil = pytest.importorskip("psutil")
    process = psutil.Process(pid)
    found = []
    for each in (process, *process.children(recursive=True)):
        for conn in each.net_connections(kind="inet"):
            if conn.status == psutil.CONN_LISTEN:
                found.append((conn.laddr.ip, conn.laddr.port))
    return found


def test_the_sweeps_cluster_listens_on_loopback_only_with_no_dashboard(sweep_cluster: Any) -> None:
    listening = _listening(os.getpid())
    assert listening, "the cluster listens nowhere?"
    assert all(ip == "127.0.0.1" for ip, _ in listening), listening
    assert sweep_cluster.scheduler_address.startswith("tls://127.0.0.1:")


def test_another_user_cannot_run_code_on_the_sweeps_cluster(
    second_user: pwd.struct_passwd, sweep_cluster: Any, shared_tmp: Path
) -> None:
    """User B, with distributed's own client, tries the scheduler (Client.run) and every port
    the cluster's processes listen on (a worker's or nanny's `run` handler), over TCP and over
    TLS without the sweep's certificate: none of it runs, so the marker file B's function would
    write never appears."""
    marker = shared_tmp / "ran-as-sweep-user"
    ports = [port for _, port in _listening(os.getpid())]
    attack = as_user(
        second_user,
        """
        import asyncio, sys
        import distributed
        from distributed.core import rpc
        from distributed.protocol.pickle import dumps

        marker, scheduler, ports = sys.argv[1], sys.argv[2], sys.argv[3:]

        def payload():
            import os
            with open(marker, "w") as handle:
                handle.write(str(os.getuid()))

        async def call(address):
            async with rpc(address, timeout=5) as remote:
                return await remote.run(function=dumps(payload))

        for scheme in ("tcp", "tls"):
            address = scheme + "://" + scheduler.split("://", 1)[1]
            try:
                with distributed.Client(address, timeout="5s") as client:
                    client.run(payload)
                print("ran", address, flush=True)
            except Exception as error:
                print("refused", address, type(error).__name__, flush=True)
            for port in ports:
                address = f"{scheme}://127.0.0.1:{port}"
                try:
                    asyncio.run(asyncio.wait_for(call(address), 10))
                    print("ran", address, flush=True)
                except Exception as error:
                    print("refused", address, type(error).__name__, flush=True)
        """,
        str(marker),
        sweep_cluster.scheduler_address,
        *map(str, ports),
        needs="distributed",
    )
    out, err = attack.communicate(timeout=10 * HANG_S)
    assert attack.returncode == 0, err
    tried = out.splitlines()
    assert len(tried) == 2 * (1 + len(ports)), out
    assert not [line for line in tried if line.startswith("ran")], out
    assert not marker.exists()
