"""The Zaber driver against the Zaber ASCII emulator over a real pty, and its strict parser.

What every stage driver must do (identify, home, move within limits, refuse out-of-limit moves,
time out, reject garbled replies, report a pulled cable and a stall, stop) is checked for this
driver and the GRBL one in test_stage_contract.py; this module holds what is Zaber's own: the
`get pos` polling and microstep read-back, the warning flags (WR, FS, NI), `allow_unhomed`,
device rejections, resets, replies from the wrong axis, and the reply parser.

Most fault tests run the emulator at time_scale 1e-6, so every move has finished before the
first poll and the command numbering is fixed: connect sends 1-5 (deviceid, version, warnings,
maxspeed, accel), `home` 6-8 (home, one poll, warnings), and each move three lines (the pre-move
`get pos`, `move abs`, one poll). `command_lines` checks that numbering from the emulator's log,
with message ids and checksums taken off (`wire_settings` runs a test with each of them on and
off; `checked_lines` verifies them against the manual's LRC, written here independently).
"""

from __future__ import annotations

import contextlib
import os
import re
import threading

import pytest

from zcam.config.stage import ZaberStage
from zcam.rig.devices.zaber import ZaberReply, ZaberReplyError, ZaberStageDriver, parse_reply
from zcam.rig.errors import StageAlarm, StageDisconnected, StageError, StageRejected, StageTimeout
from zcam.sim.faults import Faults, FaultState
from zcam.sim.zaber import ZaberEmulator, ZaberEmulatorSettings

INSTANT = 1e-6
SETTINGS = ZaberStage(
    soft_limits_mm=(0.0, 15.0), timeout_margin_s=0.2, reply_timeout_s=1.0, poll_interval_s=0.002
)  # a reply is late only when lost: a loaded machine answers within a second
MICROSTEP_MM = 1.0 / SETTINGS.microsteps_per_mm
SECOND_MOVE = 14  # the second move's `move abs` (its pre-move `get pos` is 13)


WIRES = {
    "plain": {},
    "ids": {"message_ids": True},
    "checksums": {"checksums": True},
    "ids+checksums": {"message_ids": True, "checksums": True},
}
_FRAMED = re.compile(r"^([/@#!]\d+ \d)( \d\d)?((?: [^:]*)?)(:[0-9A-F]{2})?$")


def lrc(text: str) -> int:
    """The manual's checksum: the byte sum of the text between marker and colon, negated."""
    return (256 - sum(text.encode("ascii")) % 256) % 256


def checked_lines(data: bytes, ids: bool, checksums: bool) -> list[tuple[int | None, str]]:
    """Each line as (message id, text without id and checksum), asserting both are there
    exactly when asked for, and that each checksum is right."""
    lines = []
    for line in data.decode("ascii").replace("\r", "").split("\n")[:-1]:
        match = _FRAMED.match(line)
        assert match, line
        head, message_id, rest, check = match.groups()
        assert (message_id is not None) == ids, line
        assert (check is not None) == checksums, line
        if check:
            assert int(check[1:], 16) == lrc(line[1 : line.rindex(":")]), line
        lines.append((int(message_id) if message_id else None, head + rest))
    return lines


def command_lines(emulator: ZaberEmulator) -> list[str]:
    """The commands received, without message ids and checksums."""
    return [
        re.sub(r"^(/\d+ \d)(?: \d\d)?(.*?)(?::[0-9A-F]{2})?$", r"\1\2", line)
        for line in emulator.received.decode("ascii").split("\n")[:-1]
    ]


@pytest.fixture(params=list(WIRES), ids=list(WIRES))
def wire_settings(request: pytest.FixtureRequest) -> ZaberStage:
    """SETTINGS with message ids and checksums on or off."""
    return SETTINGS.model_copy(update=WIRES[request.param])


def _emulator(
    faults: Faults | None = None, time_scale: float = INSTANT, **kw: float
) -> ZaberEmulator:
    config = ZaberEmulatorSettings(time_scale=time_scale, microstep_mm=MICROSTEP_MM, **kw)
    return ZaberEmulator(config, faults)


def _homed(emulator: ZaberEmulator, settings: ZaberStage = SETTINGS) -> ZaberStageDriver:
    driver = ZaberStageDriver(settings, port=emulator.port)
    driver.connect()
    driver.home()
    return driver


# --- against the emulator --------------------------------------------------------------------


def test_homing_must_end_at_reading_zero_or_the_stage_stays_unhomed() -> None:
    """A device whose home was configured to read elsewhere contradicts the profile's home
    (reading 0): the driver raises an alarm and refuses moves, instead of trusting it."""
    with _emulator(home_reading_mm=3.0) as emulator:
        stage = ZaberStageDriver(SETTINGS, port=emulator.port)
        stage.connect()
        with pytest.raises(
            StageAlarm, match=r"homing ended at reading 3\.0000 mm, not at the home"
        ):
            stage.home()
        assert stage.needs_homing
        sent = emulator.received
        with pytest.raises(StageError, match="not homed"):
            stage.move_to(5.0)
        assert b"move" not in emulator.received[len(sent) :]
    with _emulator() as emulator:
        assert _homed(emulator).position() == 0.0


def test_moves_poll_get_pos_until_idle_and_read_back_the_device_microsteps(
    wire_settings: ZaberStage,
) -> None:
    with _emulator(time_scale=0.05) as emulator:
        stage = _homed(emulator, wire_settings)
        for target_mm in (5.0, 12.5, 7.25):
            polls_before = command_lines(emulator).count("/1 1 get pos")
            readback_mm = stage.move_to(target_mm)
            polls = command_lines(emulator).count("/1 1 get pos") - polls_before
            assert f"/1 1 move abs {round(target_mm / MICROSTEP_MM)}" in command_lines(emulator)
            assert emulator.position_mm() == pytest.approx(readback_mm, abs=1e-12)
            assert polls > 2  # the pre-move read, then polls while BUSY, then the IDLE one
        stage.close()
        ids, checksums = wire_settings.message_ids, wire_settings.checksums
        sent = checked_lines(emulator.received, ids, checksums)
        replies = checked_lines(emulator.sent, ids, checksums)
        assert len(sent) == len(replies)
        if ids:
            assert [i for i, _ in sent] == [n % 100 for n in range(len(sent))]
            assert [i for i, _ in replies] == [i for i, _ in sent]


def test_not_homed_is_the_wr_flag_and_the_profile_may_allow_unhomed_moves() -> None:
    with _emulator() as emulator, ZaberStageDriver(SETTINGS, port=emulator.port) as stage:
        assert stage.needs_homing and "WR" in stage.warnings
        assert "WR" in emulator.warnings()
    allowed = SETTINGS.model_copy(update={"allow_unhomed": True})
    with _emulator() as emulator, ZaberStageDriver(allowed, port=emulator.port) as stage:
        assert not stage.needs_homing
        assert stage.move_to(5.0) == pytest.approx(5.0, abs=MICROSTEP_MM)
        assert "WR" in emulator.warnings()  # moved without a reference: still not homed


def test_device_rejection_names_the_reason() -> None:
    wide = SETTINGS.model_copy(update={"soft_limits_mm": (0.0, 30.0)})
    with _emulator() as emulator:
        stage = _homed(emulator, wide)
        with pytest.raises(StageRejected, match="rejected: BADDATA") as caught:
            stage.move_to(25.0)
        assert caught.value.reply.startswith("@01 1 RJ")
        stage.close()


def test_reset_is_detected_before_the_next_move_and_refused_until_homed(
    wire_settings: ZaberStage,
) -> None:
    with _emulator(Faults(reset_at=SECOND_MOVE)) as emulator:
        stage = _homed(emulator, wire_settings)
        stage.move_to(5.0)
        with pytest.raises(StageTimeout):
            stage.move_to(6.0)
        assert command_lines(emulator)[SECOND_MOVE - 1].startswith("/1 1 move abs")
        moves = [line for line in command_lines(emulator) if "move abs" in line]
        with pytest.raises(StageDisconnected, match="device reset"):
            stage.move_to(6.0)
        assert [line for line in command_lines(emulator) if "move abs" in line] == moves
        sent = emulator.received
        with pytest.raises(StageDisconnected, match="home\\(\\) first"):
            stage.move_to(6.0)
        assert emulator.received == sent
        stage.home()
        assert stage.move_to(6.0) == pytest.approx(6.0, abs=MICROSTEP_MM)
        stage.close()


def test_stall_sets_fs_and_stop_still_reaches_the_axis(wire_settings: ZaberStage) -> None:
    """`stop` sends without checking flags, so a fault flag cannot keep it from the axis."""
    with _emulator(Faults(stall_on_move=1)) as emulator:
        stage = _homed(emulator, wire_settings)
        with pytest.raises(StageAlarm, match="fault FS"):
            stage.move_to(10.0)
        assert "FS" in emulator.warnings()
        stage.stop()
        assert command_lines(emulator)[-2:] == ["/1 1 stop", "/1 1 get pos"]
        stage.close()


def test_an_interrupted_move_sets_ni() -> None:
    with _emulator(time_scale=0.2) as emulator:
        stage = _homed(emulator)

        def move() -> None:
            with contextlib.suppress(StageError):
                stage.move_to(10.0)

        mover = threading.Thread(target=move)
        mover.start()
        while emulator.position_mm() < 0.05:
            threading.Event().wait(0.005)
        assert "NI" not in emulator.warnings()
        stage.stop()
        mover.join(timeout=5.0)
        assert "NI" in emulator.warnings()
        stage.close()


def test_reply_for_another_axis_is_refused() -> None:
    """A device that answers for the wrong axis cannot be produced by the emulator: a canned
    peer on a real pty replies `@01 2 …` to the first line."""
    master, slave = os.openpty()
    port = os.ttyname(slave)

    def peer() -> None:
        received = b""
        while b"\n" not in received:
            received += os.read(master, 256)
        os.write(master, b"@01 2 OK IDLE -- 50081\r\n")

    thread = threading.Thread(target=peer, daemon=True)
    thread.start()
    stage = ZaberStageDriver(SETTINGS, port=port)
    try:
        with pytest.raises(StageRejected, match="reply from device 1 axis 2, expected 1 0"):
            stage.connect()
    finally:
        stage.close()
        thread.join(timeout=2.0)
        os.close(master)
        os.close(slave)


def _scripted_peer(replies: list[bytes]) -> tuple[str, threading.Thread, list[int]]:
    """A real pty whose far end answers the first command with `replies` (canned bytes)."""
    master, slave = os.openpty()

    def peer() -> None:
        received = b""
        while b"\n" not in received:
            received += os.read(master, 256)
        for reply in replies:
            os.write(master, reply)

    thread = threading.Thread(target=peer, daemon=True)
    thread.start()
    return os.ttyname(slave), thread, [master, slave]


def test_with_message_ids_a_late_reply_to_an_earlier_command_is_skipped() -> None:
    """A late reply cannot be produced by the emulator on demand: a scripted peer answers the
    first command (id 00) with a reply to id 99 first (as a reply to an earlier, timed-out
    command would arrive), then its own."""
    settings = SETTINGS.model_copy(update={"message_ids": True})
    replies = b"@01 1 99 OK IDLE -- 11111\r\n@01 1 00 OK IDLE -- 50081\r\n"
    port, thread, fds = _scripted_peer([replies])
    stage = ZaberStageDriver(settings, port=port)
    try:
        stage.transport.open()
        assert stage.position() == pytest.approx(50081 * MICROSTEP_MM)
    finally:
        stage.close()
        thread.join(timeout=2.0)
        for fd in fds:
            os.close(fd)


@pytest.mark.parametrize(
    "update, reply, refusal",
    [
        ({"message_ids": True}, b"@01 0 OK IDLE -- 50081\r\n", "no message id; expected 00"),
        ({"checksums": True}, b"@01 0 OK IDLE -- 50081\r\n", "no checksum; checksums on"),
        ({}, b"@01 0 OK IDLE -- 50081:00\r\n", "checksum mismatch"),
        ({"checksums": True}, b"@01 0 OK IDLE -- 5008\xb1:BF\r\n", "checksum mismatch"),
    ],
)
def test_a_reply_without_the_asked_id_or_checksum_is_refused(
    update: dict[str, bool], reply: bytes, refusal: str
) -> None:
    """Canned replies on a real pty (the emulator always answers correctly)."""
    port, thread, fds = _scripted_peer([reply])
    stage = ZaberStageDriver(SETTINGS.model_copy(update=update), port=port)
    try:
        with pytest.raises(StageRejected, match=re.escape(refusal)):
            stage.connect()
    finally:
        stage.close()
        thread.join(timeout=2.0)
        for fd in fds:
            os.close(fd)


def test_checksums_catch_a_corrupted_digit_that_plain_replies_let_through() -> None:
    """Command 6 is the first `get pos` after connect; its reply's last digit is altered."""
    plain = Faults(corrupt_reply_to=6, corrupt_byte=-1)
    with _emulator(plain) as emulator, ZaberStageDriver(SETTINGS, port=emulator.port) as stage:
        assert stage.position() == pytest.approx(MICROSTEP_MM)  # wrong by one microstep, unseen
        assert emulator.position_mm() == 0.0
    settings = SETTINGS.model_copy(update={"checksums": True})
    checked = Faults(corrupt_reply_to=6, corrupt_byte=-4)  # the digit before `:CC`
    with _emulator(checked) as emulator, ZaberStageDriver(settings, port=emulator.port) as stage:
        with pytest.raises(StageRejected, match="checksum mismatch"):
            stage.position()
        assert stage.position() == 0.0


# --- strict reply parsing -------------------------------------------------------------------


def test_reply_fields() -> None:
    reply = parse_reply("@02 1 OK BUSY WR 12345")
    assert reply == ZaberReply(2, 1, None, False, True, True, "WR", "12345", reply.line)
    with_id = parse_reply("@01 1 07 OK IDLE -- 0")
    assert (with_id.message_id, with_id.accepted, with_id.data) == (7, True, "0")
    rejected = parse_reply("@01 1 RJ IDLE -- BADDATA")
    assert (rejected.accepted, rejected.data) == (False, "BADDATA")


def test_alerts_and_info_lines_are_asides() -> None:
    assert parse_reply("!01 1 IDLE --") is None
    assert parse_reply("#01 0 Visit www.zaber.com") is None


def test_checksum_is_verified() -> None:
    body = "@01 1 OK IDLE -- 0"
    checksum = -sum(body[1:].encode()) & 0xFF
    assert parse_reply(f"{body}:{checksum:02X}").data == "0"
    with pytest.raises(ZaberReplyError, match="checksum"):
        parse_reply(f"{body}:{(checksum + 1) & 0xFF:02X}")


@pytest.mark.parametrize(
    "line",
    [
        "A01 1 OK IDLE -- 0",
        "@1 1 OK IDLE -- 0",
        "@01 1 OK WAIT -- 0",
        "@01 1 YES IDLE -- 0",
        "@01 1 OK IDLE -- ",
        "@01 1 OK IDLE",
    ],
)
def test_malformed_replies_are_refused(line: str) -> None:
    with pytest.raises(ZaberReplyError):
        parse_reply(line)


# --- what a reading is relative to (issue 22) -----------------------------------------------


def test_the_reference_is_the_devices_own_and_survives_a_new_connection() -> None:
    """A Zaber does not reset when its port opens and keeps its reference (no WR) until it
    loses power: a second connection trusts a homing done by the first."""
    with _emulator() as emulator:
        stage = ZaberStageDriver(SETTINGS, port=emulator.port)
        stage.connect()
        assert stage.reference == "none" and stage.needs_homing
        stage.home()
        assert stage.reference == "homed"
        stage.close()
        with ZaberStageDriver(SETTINGS, port=emulator.port) as again:
            assert again.reference == "homed" and not again.needs_homing
            assert again.move_to(5.0) == pytest.approx(5.0, abs=MICROSTEP_MM)
    allowed = SETTINGS.model_copy(update={"allow_unhomed": True})
    with _emulator() as emulator, ZaberStageDriver(allowed, port=emulator.port) as stage:
        assert stage.reference == "power-up"  # WR, and moves allowed by the profile


def test_a_reset_shown_on_a_motion_command_stops_the_axis_at_once() -> None:
    """The device power-cycles just before the second move's `move abs` arrives and runs it
    without a reference (from its new zero): the WR on its reply stops the axis."""
    with _emulator(time_scale=0.05) as emulator:
        stage = _homed(emulator)
        stage.move_to(5.0)
        move_abs = len(command_lines(emulator)) + 2  # after the next move's `get pos`
        emulator._fault = FaultState(Faults(reset_before=move_abs))  # polls vary: aim it now
        with pytest.raises(StageDisconnected, match="the axis was stopped at once"):
            stage.move_to(12.0)
        assert command_lines(emulator)[move_abs - 1].startswith("/1 1 move abs")
        assert command_lines(emulator)[move_abs] == "/1 1 stop"
        while emulator.moving():  # the stop decelerates the axis to rest
            pass
        assert 5.0 < emulator.carriage_mm() < 5.0 + 12.0  # short of where it was running to
        assert stage.needs_homing and stage.reference == "none"
        stage.close()


def test_a_move_still_busy_past_its_deadline_is_stopped_and_says_so() -> None:
    """A device four times slower than its settings say (time scale 4): the poll deadline
    passes mid-move, and the axis is stopped, decelerating, instead of left running."""
    with _emulator(time_scale=4.0, max_speed_mm_s=5.0, accel_mm_s2=50.0) as emulator:
        slow = SETTINGS.model_copy(update={"allow_unhomed": True, "timeout_margin_s": 1.0})
        stage = ZaberStageDriver(slow, port=emulator.port)
        stage.connect()
        with pytest.raises(StageTimeout, match=r"still BUSY after .* s; stopped it \(stop\) at"):
            stage.move_to(10.0)  # 2.1 s of motion, 8.4 s of wall time
        assert not emulator.moving() and "/1 1 stop" in command_lines(emulator)
        stopped_mm = emulator.position_mm()
        assert 0.0 < stopped_mm < 10.0
        assert stage.position() == pytest.approx(stopped_mm, abs=MICROSTEP_MM)
        stage.close()
