"""handctl against a live control server with the fake hand of control_helpers, and its display helpers."""

from __future__ import annotations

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
    assert err == "handctl: handd refused: emergency stop is latched: arm first\n"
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
    assert "counters weird [1,2]" in text


def test_format_status_keeps_a_long_label_apart_from_its_value() -> None:
    status = {
        "fault_reason": None,
        "enrollment": {"active": False, "file": None},
        "owner_only_mode": "off",
    }
    lines = ctl.format_status(status, unicode=False).splitlines()
    assert "fault reason -" in lines
    assert "enrollment active false, file null" in lines
    assert "owner only mode off" in lines
