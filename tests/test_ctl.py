"""handctl against a live control server with the fake hand of control_helpers, and its display helpers."""

from __future__ import annotations

import contextlib
import io
import json
import os
import socket
import subprocess
import sys
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from control_helpers import FakeHand, ServerThread, wait_for

from handd.ops import ctl
from handd.ops.control import ControlSettings


@pytest.fixture
def server(sock_dir: Path, hand: FakeHand) -> Iterator[ServerThread]:
    thread = ServerThread(ControlSettings(socket_path=str(sock_dir / "control.sock")), hand)
    yield thread
    thread.stop()


def run(server_or_path: ServerThread | str, *args: str) -> tuple[int, str, str]:
    """handctl in this process: exit code, stdout, stderr."""
    path = server_or_path.path if isinstance(server_or_path, ServerThread) else server_or_path
    out, err = io.StringIO(), io.StringIO()
    saved = sys.stderr
    sys.stderr = err
    try:
        code = ctl.main(["--socket", path, *args], out=out)
    finally:
        sys.stderr = saved
    return code, out.getvalue(), err.getvalue()


def test_status_for_a_person(server: ServerThread, hand: FakeHand) -> None:
    hand.pose = [1.0, 0.0, 0.0, 1.0, 1.0]
    code, out, err = run(server, "status")
    assert code == 0 and err == ""
    assert out.startswith("handd: disarmed   model kws   up 12s")
    for finger, percent in zip(
        ("thumb", "index", "middle", "ring", "little"), (100, 0, 0, 100, 100), strict=True
    ):
        assert any(finger in line and line.rstrip().endswith(f"{percent}%") for line in out.splitlines()), (
            finger
        )
    assert "last     two 93% at 12.3 s" in out
    assert "heard    on 97%" in out
    assert "12.00 V" in out and "65535" in out and "35.0 °C" in out
    assert "counters utterances 3, overruns 0, i2c errors 0" in out


def test_status_json_is_the_daemons_object_on_one_line(server: ServerThread, hand: FakeHand) -> None:
    code, out, _ = run(server, "status", "--json")
    assert code == 0
    assert out.count("\n") == 1
    status = json.loads(out)
    assert status == json.loads(json.dumps(hand.status()))
    assert {"state", "pose", "last_command", "channels"} <= set(status)


def test_override_word_and_numbers_release_stop_arm(server: ServerThread, hand: FakeHand) -> None:
    code, out, _ = run(server, "override", "three")
    assert code == 0 and out.startswith("override: ok, state override, pose thumb=1.0 index=0.0")
    assert run(server, "override", "1,0,0,1,0.5")[0] == 0
    assert hand.requests[-1] == ("override", {"pose": (1.0, 0.0, 0.0, 1.0, 0.5)})
    assert run(server, "release")[0] == 0
    code, out, _ = run(server, "stop")
    assert code == 0 and "latched" in out
    code, out, err = run(server, "override", "two")
    assert code == 1 and out == ""
    assert err == "handctl: handd refused override: emergency stop is latched: arm first\n"
    assert run(server, "arm")[0] == 0
    assert run(server, "disarm")[0] == 0
    assert [op for op, _ in hand.requests] == [
        "override",
        "override",
        "release",
        "stop",
        "override",
        "arm",
        "disarm",
    ]


def test_refused_requests_exit_1_with_the_daemons_reason(server: ServerThread) -> None:
    code, _, err = run(server, "release")
    assert code == 1 and "no override to release" in err
    code, _, err = run(server, "override", "seven")
    assert code == 1 and "'seven' is not in the pose table" in err


@pytest.mark.parametrize("pose", ["1,0,0", "1,0,0,1,7", "1,0,0,1,x", "1,0,0,1,nan", "THREE", "-1,0,0,0,0"])
def test_malformed_pose_is_a_usage_error_without_the_daemon(sock_dir: Path, pose: str) -> None:
    code, _, err = run(str(sock_dir / "nothing-here.sock"), "override", "--", pose)
    assert code == 2 and "POSE" in err


def test_thermal_history_ping(server: ServerThread) -> None:
    code, out, _ = run(server, "thermal")
    assert code == 0 and "thumb" in out and "°C" in out
    code, out, _ = run(server, "history", "-n", "1")
    assert code == 0 and out.strip() == "10.1 s  on 97%"
    assert run(server, "ping")[1] == "pong\n"


def test_daemon_down_exits_3(sock_dir: Path) -> None:
    code, _, err = run(str(sock_dir / "missing.sock"), "status")
    assert code == 3 and "no control socket" in err and "systemctl status handd" in err
    stale = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    stale.bind(str(sock_dir / "stale.sock"))
    stale.close()
    code, _, err = run(str(sock_dir / "stale.sock"), "status")
    assert code == 3 and "nobody is listening" in err


def test_socket_from_environment_and_flag(server: ServerThread, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("HANDD_SOCKET", server.path)
    assert ctl.main(["ping"], out=io.StringIO()) == 0
    monkeypatch.setenv("HANDD_SOCKET", "/nonexistent/control.sock")
    assert ctl.main(["ping"], out=io.StringIO()) == 3
    assert ctl.main(["--socket", server.path, "ping"], out=io.StringIO()) == 0
    # An empty --socket (a script's --socket "$UNSET") is no --socket: an emergency stop must not be turned
    # away over it (DESIGN.md), and the hand it reaches is the one $HANDD_SOCKET or the default names.
    monkeypatch.setenv("HANDD_SOCKET", server.path)
    assert ctl.main(["--socket", "", "stop"], out=io.StringIO()) == 0
    assert server.hand.requests[-1][0] == "stop"


def test_a_reply_that_is_not_the_protocol_exits_5(sock_dir: Path) -> None:
    path = str(sock_dir / "liar.sock")
    listener = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    listener.bind(path)
    listener.listen(1)

    def liar() -> None:
        connection, _ = listener.accept()
        connection.recv(1024)
        connection.sendall(b"HTTP/1.1 200 OK\n")
        connection.close()

    thread = threading.Thread(target=liar, daemon=True)
    thread.start()
    code, _, err = run(path, "status")
    thread.join(timeout=5)
    listener.close()
    assert code == 5 and "not JSON" in err


def test_help_documents_the_exit_codes() -> None:
    out = subprocess.run(
        [sys.executable, "-m", "handd.ops.ctl", "--help"], capture_output=True, text=True, check=True
    ).stdout
    for line in (
        "0  done",
        "1  the daemon refused",
        "3  the daemon is not reachable",
        "4  permission denied",
    ):
        assert line in out


def test_the_installed_entry_point(server: ServerThread) -> None:
    handctl = Path(sys.executable).parent / "handctl"
    if not handctl.exists():
        pytest.skip("handctl entry point not installed in this environment")
    result = subprocess.run(
        [str(handctl), "status", "--json"],
        capture_output=True,
        text=True,
        env={**os.environ, "HANDD_SOCKET": server.path},
    )
    assert result.returncode == 0, result.stderr
    assert json.loads(result.stdout)["state"] == "disarmed"


# ------------------------------------------------------------------------------------------ permission


def _as_nobody(argv: list[str]) -> tuple[int, str]:
    """handctl as uid 65534 (needs root): fork, drop privileges, run main, return its exit code and stderr."""
    read_end, write_end = os.pipe()
    pid = os.fork()
    if pid == 0:  # pragma: no cover - the child
        code = 99
        try:
            os.close(read_end)
            os.setgroups([])
            os.setgid(65534)
            os.setuid(65534)
            err = io.StringIO()
            sys.stderr = err
            code = ctl.main(argv, out=io.StringIO())
            os.write(write_end, err.getvalue().encode())
        finally:
            os._exit(code)
    os.close(write_end)
    with os.fdopen(read_end, "rb") as pipe:
        message = pipe.read().decode()
    _, status = os.waitpid(pid, 0)
    return os.waitstatus_to_exitcode(status), message


@pytest.mark.skipif(os.getuid() != 0, reason="running as another user needs root")
def test_permission_denied_by_file_mode_and_by_the_daemon_exits_4(server: ServerThread) -> None:
    code, err = _as_nobody(["--socket", server.path, "status"])  # mode 0660, group root
    assert code == 4 and "permission denied" in err and "group handd" in err
    os.chmod(server.path, 0o777)  # now the file lets anyone connect: the peer check must refuse
    code, err = _as_nobody(["--socket", server.path, "stop"])
    assert code == 4 and "may not control handd" in err
    assert server.hand.requests == []


# ------------------------------------------------------------------------------------------ watch


class FakeTerminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def _watch_in_thread(path: str, out: io.StringIO, *extra: str) -> tuple[threading.Thread, list[int]]:
    codes: list[int] = []

    def target() -> None:
        codes.append(ctl.main(["--socket", path, "--timeout", "0.2", "watch", *extra], out=out))

    thread = threading.Thread(target=target, daemon=True)
    thread.start()
    return thread, codes


def test_watch_prints_json_lines_when_not_on_a_terminal(sock_dir: Path, hand: FakeHand) -> None:
    server = ServerThread(
        ControlSettings(socket_path=str(sock_dir / "w.sock"), watch_status_interval_s=0), hand
    )
    out = io.StringIO()
    thread, codes = _watch_in_thread(server.path, out)
    assert wait_for(lambda: hand.broadcast.watchers == 1)
    hand.broadcast.publish({"event": "command", "word": "two", "confidence": 0.9, "audio_t": 1.0})
    hand.broadcast.publish({"event": "dac", "channel": "A", "code": 65535, "audio_t": 1.0})
    assert wait_for(lambda: out.getvalue().count("\n") >= 3)
    server.stop()  # the daemon goes away: watch ends, exit 3
    thread.join(timeout=5)
    records = [json.loads(line) for line in out.getvalue().splitlines()]
    assert [r["event"] for r in records] == ["status", "command", "dac"]
    assert records[0]["status"]["state"] == "disarmed"
    assert codes == [3]


def test_watch_on_a_terminal_redraws_a_live_view(sock_dir: Path, hand: FakeHand) -> None:
    server = ServerThread(ControlSettings(socket_path=str(sock_dir / "w.sock")), hand)
    out = FakeTerminal()
    thread, codes = _watch_in_thread(server.path, out)
    assert wait_for(lambda: hand.broadcast.watchers == 1)
    hand.broadcast.publish({"event": "command", "word": "four", "confidence": 0.81, "audio_t": 3.5})
    hand.broadcast.publish({"event": "gesture", "word": "four", "pose": [1, 0, 0, 0, 0], "state": "armed"})
    assert wait_for(lambda: "four 81%" in out.getvalue().rsplit("\x1b[H", 1)[-1])
    server.stop()
    thread.join(timeout=5)
    text = out.getvalue()
    assert text.startswith("\x1b[?25l") and text.endswith("\x1b[?25h\n")  # cursor hidden, then restored
    last = text.rsplit("\x1b[H", 1)[-1]
    assert "handd: armed" in last and "Ctrl-C to leave" in last
    assert "gesture" in last  # in the recent events
    assert codes == [3]


def test_live_view_follows_records() -> None:
    view = ctl.LiveView(unicode=False)
    assert "waiting for handd" in view.render()
    view.update({"event": "status", "status": FakeHand().status()})
    view.update({"event": "gesture", "word": "override", "pose": [1, 0, 0, 1, 1], "state": "override"})
    view.update({"event": "dac", "channel": "B", "code": 1234})
    view.update({"event": "command", "word": "off", "confidence": 0.99, "audio_t": 20.0})
    view.update({"event": "watch_dropped", "dropped": 3, "dropped_total": 3})
    view.update(
        {"event": "utterance", "label": "on", "confidence": 0.13, "word": None, "rejected": "below_threshold"}
    )
    view.update({"event": "utterance", "label": "two", "confidence": 0.91, "word": "two", "audio_t": 21.0})
    text = view.render()
    assert "handd: override" in text
    assert "thumb   ########## 100%" in text and "index   ..........   0%" in text
    assert "1234" in text
    assert "last     off 99% at 20.0 s" in text
    assert "3 records dropped" in text
    assert "heard on 13%, rejected (below_threshold)" in text
    assert "    21.0 heard two 91% -> two" in text


def test_format_status_copes_with_whatever_it_gets() -> None:
    assert ctl.format_status({}).startswith("handd: ?")
    odd: dict[str, Any] = {
        "state": "fault",
        "pose": [1, "x", None, float("nan")],
        "last_command": None,
        "history": ["raw", {"confidence": "high"}],
        "channels": [
            3,
            {"channel": "F", "temperature_c": 79.0, "limit_c": 80.0, "cutback": True, "cooldown": 1},
        ],
        "counters": {"weird": [1, 2]},
        "uptime_s": 90061,
        "actuator": {"writes": 5},
    }
    text = ctl.format_status(odd, unicode=False)
    assert "handd: fault" in text and "up 1d 01h 01m" in text
    assert "cut back, cooldown" in text and "79.0 °C ########" in text
    assert "actuator writes 5" in text
    assert "counters weird 1 2" in text


def test_format_status_keeps_a_long_label_apart_from_its_value() -> None:
    status = {
        "fault_reason": None,
        "enrollment": {"active": False, "file": None},
        "owner_only_mode": "off",
    }
    lines = ctl.format_status(status, unicode=False).splitlines()
    assert "fault reason -" in lines
    assert "enrollment active no, file -" in lines
    assert "owner only mode off" in lines


# ---------------------------------------------------------------------------- what a technician reads
# Found by running handctl against `handd run --config etc/demo.yaml` (session 14).

DEMO_STATUS: dict[str, Any] = {  # the nested parts of the demo daemon's status, as it sent them
    "state": "armed",
    "counters": {
        "utterances": 2,
        "commands": 2,
        "rejected": 0,
        "gestures": 0,
        "overruns": 0,
        "i2c_errors": 0,
        "i2c_writes": 1,
        "log_errors": 0,
        "records_suppressed": 0,
    },
    "actuator": {"codes": [0] * 8, "writes": 1, "keepalives": 0, "faulted": False, "closed": False},
    "audio": {"silent_s": 0.073, "stall_s": 2.0, "stalled": False, "device": None},
    "enrollment": {"active": False, "file": None, "other_voice_threshold": None},
}


def test_nested_values_read_as_words_with_their_units_and_no_pair_split_across_lines() -> None:
    lines = ctl.format_status(DEMO_STATUS, unicode=False).splitlines()
    text = "\n".join(lines)
    # was: 'counters utterances 2, ..., log errors' / '         0, records suppressed 0'
    assert any(line.startswith("counters ") and line.rstrip().endswith(",") for line in lines)
    assert "log errors 0" in text and "records suppressed 0" in text
    # was: 'audio    silent s 0.073, stall s 2.0, stalled false, device null'
    assert "audio    silent 0.073 s, stall 2.0 s, stalled no, device -" in lines
    # was: 'actuator codes [0,0,0,0,0,0,0,0], writes 1, keepalives 0, faulted false, closed false'
    assert "actuator codes 0 0 0 0 0 0 0 0, writes 1, keepalives 0, faulted no, closed no" in lines
    assert "enrollment active no, file -, other voice threshold -" in lines
    assert "null" not in text and "false" not in text and "[" not in text


def test_a_narrow_terminal_gets_lines_that_fit(monkeypatch: pytest.MonkeyPatch) -> None:
    status = {**FakeHand().status(), **DEMO_STATUS}
    status["history"] = [{"word": w, "confidence": 0.99} for w in ("three", "on", "four", "off") * 3]
    view = ctl.LiveView(unicode=False, width=60)
    view.update({"event": "status", "status": status})
    for line in view.render().splitlines():
        assert len(line) <= 60, line
    heard = next(line for line in view.render().splitlines() if line.startswith("heard"))
    assert heard.endswith("(newest last)")  # the oldest words were left out, none cut in half
    for width in range(40, 121):  # format_status alone, before the view cuts anything
        heard = next(
            line for line in ctl.format_status(status, False, width).splitlines() if line.startswith("heard")
        )
        assert len(heard) <= width, (width, heard)
    monkeypatch.setenv("COLUMNS", "60")
    out = FakeTerminal()
    assert ctl._width(out) == 60 and ctl._width(io.StringIO()) == ctl.WIDTH
    wrapped = ctl.format_status(status, False, 60).split("\ncounters ", 1)[1].splitlines()
    assert all(len(line) <= 60 for line in wrapped)  # the key-value lines after the channel table


def test_recent_events_read_as_words() -> None:
    lines = [
        ctl._event_line(record)
        for record in (
            {"event": "command", "word": "off", "confidence": 0.9793, "state": "armed"},
            {"event": "gesture", "word": "release", "pose": [0.0, 0.0, 0.0, 0.0, 0.0], "state": "disarmed"},
            {"event": "control", "op": "clear_fault", "state": "disarmed"},
            {
                "event": "refused",
                "op": "override",
                "reason": "override refused: 'seven' is not in the pose table",
            },
            {"event": "thermal_cutback", "channel": "A", "temperature_c": 101.5, "audio_t": 3.0},
        )
    ]
    assert lines == [
        "command off 98% (armed)",
        "gesture release: pose 0.0 0.0 0.0 0.0 0.0 (disarmed)",
        "handctl clear-fault: now disarmed",
        "refused override: 'seven' is not in the pose table",
        "thermal cutback channel A, temperature 101.5 °C",
    ]


def test_a_refusal_names_the_request_once() -> None:
    # was: 'handd refused: override refused: stopped', 'handd refused (bad_args): history: n = ...'
    with pytest.raises(ctl.CtlError) as caught:
        ctl.check_reply({"ok": False, "error": "refused", "message": "override refused: stopped"}, "override")
    assert str(caught.value) == "handd refused override: stopped" and caught.value.exit_code == 1
    with pytest.raises(ctl.CtlError) as caught:
        ctl.check_reply(
            {"ok": False, "error": "bad_args", "message": "history: n = 0 is outside [1, 100]"}, "history"
        )
    assert str(caught.value) == "handd refused history (bad_args): n = 0 is outside [1, 100]"
    with pytest.raises(ctl.CtlError) as caught:
        ctl.check_reply(
            {"ok": False, "error": "refused", "message": "clear_fault refused: no fault"}, "clear_fault"
        )
    assert str(caught.value) == "handd refused clear-fault: no fault"


@pytest.mark.parametrize(
    ("args", "says"),
    [
        (["history", "-n", "0"], "0 is outside 1..100"),
        (["history", "-n", "101"], "101 is outside 1..100"),
        (["history", "-n", "x"], "'x' is not a whole number"),
        (
            ["--timeout", "0", "status"],
            "0 is outside",
        ),  # was: 'lost the connection ... temporarily unavailable'
        (["--timeout", "-1", "status"], "-1 is outside"),  # was: a ValueError traceback
        (["--timeout", "nan", "status"], "nan is outside"),  # was: a ValueError traceback
        (["enroll", "--takes", "2"], "2 is outside 3..20"),
        (["enroll", "--free-speech", "61"], "61 is outside 0..60"),
        (["override", "-1,0,0,0,0"], "pose[0] = -1.0 is outside [0, 1]"),  # was: 'required: POSE'
        (["enroll", "--words", "one,TWO"], "'TWO' is not a lowercase word"),  # was: refused by handd, exit 1
    ],
)
def test_bad_arguments_are_usage_errors_without_the_daemon(
    sock_dir: Path, args: list[str], says: str, capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(SystemExit) if args[0] != "override" else contextlib.nullcontext():
        code = ctl.main(["--socket", str(sock_dir / "nothing-here.sock"), *args], out=io.StringIO())
        assert code == 2
    err = capsys.readouterr().err
    assert says in err and "Traceback" not in err


def test_bad_arguments_exit_2(sock_dir: Path) -> None:
    result = subprocess.run(
        [
            sys.executable,
            "-m",
            "handd.ops.ctl",
            "--socket",
            str(sock_dir / "x.sock"),
            "--timeout",
            "nan",
            "ping",
        ],
        capture_output=True,
        text=True,
    )
    assert result.returncode == 2 and "Traceback" not in result.stderr


def test_a_path_that_is_not_a_socket_says_so(sock_dir: Path) -> None:
    (sock_dir / "file").write_text("")
    code, _, err = run(str(sock_dir / "file"), "status")
    assert (
        code == 3
        and err
        == f"handctl: {sock_dir / 'file'} is a regular file, not handd's control socket: check --socket\n"
    )
    code, _, err = run(str(sock_dir), "status")
    assert code == 3 and "is a directory" in err


@contextlib.contextmanager
def fake_daemon(path: str, reply: bytes) -> Iterator[None]:
    """A server that answers every connection's first line with ``reply`` (bytes as given), then closes."""
    listener = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    listener.bind(path)
    listener.listen(4)

    def serve() -> None:
        while True:
            try:
                connection, _ = listener.accept()
            except OSError:
                return
            with connection:
                connection.recv(4096)
                with contextlib.suppress(OSError):
                    connection.sendall(reply)

    thread = threading.Thread(target=serve, daemon=True)
    thread.start()
    try:
        yield
    finally:
        listener.shutdown(socket.SHUT_RDWR)
        listener.close()
        thread.join(timeout=5)


def test_history_shows_at_most_n_even_when_the_daemon_sends_more(sock_dir: Path) -> None:
    # handd 0.1's facade sent every entry it kept whatever n was: `handctl history -n 3` printed 7
    entries = [
        {"word": w, "confidence": 0.9, "audio_t": float(i)}
        for i, w in enumerate(["one", "two", "three", "four", "five"])
    ]
    path = str(sock_dir / "d.sock")
    with fake_daemon(path, json.dumps({"ok": True, "history": entries}).encode() + b"\n"):
        code, out, _ = run(path, "history", "-n", "2")
        assert code == 0 and out.splitlines() == ["      3.0 s  four 90%", "      4.0 s  five 90%"]
        code, out, _ = run(path, "history", "-n", "2", "--json")
        assert code == 0 and json.loads(out) == entries[-2:]


@pytest.mark.parametrize(
    ("args", "reply", "says"),
    [
        (["status"], b"x" * (3 << 20), "without a line end"),  # was: waited, then exit 3
        (["status"], b'{"ok": true, "status": ' + b"[" * 100000 + b"]" * 100000 + b"}\n", "not JSON"),
        (["history"], b'{"ok": true}\n', "no history list"),  # was: 'null', exit 0
        (["thermal"], b'{"ok": true, "channels": 3}\n', "no channels list"),  # was: '{"channels":3}', exit 0
        (["enroll", "--status"], b'{"ok": true}\n', "no enrollment object"),  # was: 'null', exit 0
    ],
)
def test_a_daemon_that_replies_garbage_gets_one_line_and_exit_5(
    sock_dir: Path, args: list[str], reply: bytes, says: str
) -> None:
    path = str(sock_dir / "g.sock")
    with fake_daemon(path, reply):
        code, out, err = run(path, "--timeout", "2", *args)
    assert code == 5 and out == ""
    assert err.startswith("handctl: ") and err.count("\n") == 1 and says in err


class Replayed:
    """A watch connection that hands out the given records, as `_follow_enrollment` reads them."""

    def __init__(self, records: list[dict[str, Any]]) -> None:
        self.records = iter(records)

    def receive(self) -> dict[str, Any] | None:
        return next(self.records)


def test_a_guided_enrollment_reads_as_words() -> None:
    out = io.StringIO()
    records = [
        {"event": "enroll_prompt", "word": "one", "take": 1, "takes": 3},
        {"event": "enroll_level", "level_dbfs": -30.0},
        {"event": "enroll_take", "word": "one", "accepted": False, "reason": "clipped", "level_dbfs": -0.1,
         "heard": "one", "confidence": 0.97},
        {"event": "enroll_take", "word": "one", "accepted": True, "reason": "ok", "level_dbfs": -12.3,
         "heard": "one", "confidence": 0.99},
        {"event": "enroll_skipped", "word": "three"},
        {"event": "enroll_prompt", "word": None, "free_speech_s": 5.0},
        {"event": "enroll_free_speech", "seconds": 2.5, "needed": 5.0},
        {"event": "enroll_done", "file": "/var/lib/handd/enrollment.npz", "words": {"one": 3, "two": 3},
         "skipped": ["three"]},
    ]  # fmt: skip
    assert ctl._follow_enrollment(Replayed(records), out) == 0  # type: ignore[arg-type]
    assert out.getvalue().splitlines() == [
        'say "one"  (take 1 of 3)',
        "  again: clipped: speak a little further from the microphone (heard one 97%, peak -0.1 dBFS)",
        "  ok (heard one 99%, peak -12.3 dBFS)",
        "  three: too few good takes; it keeps the general model",
        "now talk freely for 5 seconds (anything but the command words)",
        "  free speech 2.5 of 5 s",  # was: '  2.5 of 5.0 s'
        # was: 'enrollment saved to /var/lib/handd/enrollment.npz: {"one":3,"two":3}'
        "enrollment saved to /var/lib/handd/enrollment.npz: takes one 3, two 3; three kept the general model",
    ]


def test_enroll_status_lines_up_its_values() -> None:
    text = ctl.format_enrollment(
        {
            "active": True,
            "model": "whisper",
            "created": "2026-12-21T12:00:00Z",
            "words": {"one": 3, "two": 5},
            "voice_profile": True,
            "voice_encoder": "ge2e",
            "owner_only": "off",
            "other_voice": "on: 0.99 below which a command must be in the wearer's voice",
            "file": "/var/lib/handd/enrollment.npz",
        }
    )
    lines = text.splitlines()
    assert lines[0] == "enrollment active for model whisper, made 2026-12-21T12:00:00Z"
    assert lines[1:] == [
        "takes        one 3, two 5",
        "voice        profile (ge2e)",
        "owner-only   off",  # was: 'owner-only off' beside 'takes    one 3, two 5'
        "other voices on: 0.99 below which a command must be in the wearer's voice",
        "file         /var/lib/handd/enrollment.npz",
    ]


def test_guided_enrollment_copes_with_odd_records() -> None:
    out = io.StringIO()
    records = [
        {"event": "enroll_prompt", "word": None, "free_speech_s": "x"},  # was: a ValueError traceback
        {"event": "enroll_take", "accepted": False, "confidence": "x", "level_dbfs": None, "heard": None},
        {"event": "enroll_free_speech", "seconds": "a"},
        {"event": "enroll_done", "file": "/e.json", "words": [1], "skipped": "x"},
    ]
    assert ctl._follow_enrollment(Replayed(records), out) == 0  # type: ignore[arg-type]
    assert out.getvalue().splitlines() == [
        "now talk freely for 0 seconds (anything but the command words)",
        "  again: not accepted (heard - 0%, peak -)",
        "enrollment saved to /e.json: takes 1",
    ]


def test_the_live_view_keeps_each_channels_code_and_volts_together() -> None:
    # seen in handctl watch on the demo: 'A  thumb  0   9.00 V' (the code from a dac record, the volts from
    # the snapshot before it) beside 'actuator codes 49151 49151 ...'
    view = ctl.LiveView(unicode=False)
    status = FakeHand().status()
    status["channels"] = [
        {"channel": "A", "finger": "thumb", "volts": 9.0, "code": 49151, "temperature_c": 60.0},
        {"channel": "B", "finger": "index", "volts": 0.0, "code": 0, "temperature_c": 25.0},
    ]
    status["actuator"] = {"codes": [49151, 0, 0, 0, 0, 0, 0, 0]}
    view.update({"event": "status", "status": status})
    view.update({"event": "dac", "channel": "A", "code": 0})
    view.update({"event": "dac", "channel": "B", "code": 32768})
    lines = view.render().splitlines()
    assert any(line.startswith("A        thumb        0   0.00 V") for line in lines), lines
    assert any(line.startswith("B        index    32768        -") for line in lines), lines  # scale unknown
    assert "actuator codes 0 32768 0 0 0 0 0 0" in lines
    view.update({"event": "dac", "channel": "A", "code": 32768})
    assert any(line.startswith("A        thumb    32768   6.00 V") for line in view.render().splitlines())


def test_the_live_views_recent_list_leaves_out_who_asked() -> None:
    view = ctl.LiveView(unicode=False)
    view.update({"event": "status", "status": FakeHand().status()})
    view.update({"event": "control_request", "peer_pid": 1, "peer_uid": 0, "op": "override", "ok": False})
    view.update({"event": "refused", "op": "override", "reason": "override refused: stopped", "audio_t": 4.0})
    view.update({"event": "control_watch", "peer_pid": 2, "peer_uid": 0, "watching": True})
    recent = view.render().split("\nrecent\n", 1)[1].splitlines()
    assert recent[0] == "       4.0 refused override: stopped" and "control request" not in "\n".join(recent)


def test_the_audio_line_shows_the_whole_device_list_and_error() -> None:
    # the capture's status with a microphone (listen/capture.py): the candidates were cut at 40 characters
    audio = {
        "device": "USB PnP Sound Device: Audio (hw:2,0)",
        "wanted": "USB",
        "candidates": [
            "0: 'NVIDIA Jetson Orin NX APE: - (hw:1,0)'",
            "2: 'USB PnP Sound Device: Audio (hw:2,0)'",
        ],
        "retries": 3,
        "last_error": "[Errno -9985] Device unavailable",
        "silent_s": 0.01,
    }
    text = ctl.format_status({"audio": audio}, unicode=False)
    assert (
        "candidates 0: 'NVIDIA Jetson Orin NX APE: - (hw:1,0)'; 2: 'USB PnP Sound Device: Audio (hw:2,0)',"
        in text
    )
    assert "last error [Errno -9985] Device unavailable" in text and "..." not in text
    assert "device -," in ctl.format_status({"audio": {**audio, "device": None}}, unicode=False)
