"""The control socket: request parsing (pure, fuzzed), peer checks, and a live server with a fake hand.

The live server runs on its own event loop in a thread (`ServerThread`), the clients are plain blocking
sockets in the test thread, as `handctl` is. `FakeHand` records every request that reaches it, so the
garbage tests can assert that nothing but valid requests ever touched the hand.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
import os
import shutil
import signal
import socket
import stat
import subprocess
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from control_helpers import FINGERS, POSES, Client, FakeHand, ServerThread, wait_for
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from live_helpers import Daemon, ask, error_lines, live_config

from handd.daemon import claim_socket
from handd.errors import BusLockError, ConfigError, ControlError
from handd.hand.buslock import BusLock
from handd.ops import control
from handd.ops.control import (
    ERROR_CODES,
    HAND_OPS,
    OPS,
    ControlSettings,
    Peer,
    Request,
    parse_request,
    peer_allowed,
    socket_lock_path,
)
from handd.pubsub import Broadcast
from handd.settings import build


@pytest.fixture
def server(sock_dir: Path, hand: FakeHand) -> Iterator[ServerThread]:
    thread = ServerThread(
        ControlSettings(socket_path=str(sock_dir / "control.sock"), max_line_bytes=256), hand
    )
    yield thread
    thread.stop()


# ------------------------------------------------------------------------------------------ parse_request


@pytest.mark.parametrize(
    ("line", "expected"),
    [
        (b'{"op": "status"}', Request("status", {})),
        (b'{"op": "ping", "id": 7}', Request("ping", {}, 7)),
        (b'{"op": "override", "pose": "three", "id": "a"}', Request("override", {"pose": "three"}, "a")),
        (b'{"op":"override","pose":[1,0,0,1,1]}', Request("override", {"pose": (1.0, 0.0, 0.0, 1.0, 1.0)})),
        (
            b'{"op":"override","pose":[0.5,0,1e-3,1.0,0]}',
            Request("override", {"pose": (0.5, 0, 0.001, 1, 0)}),
        ),
        (b'{"op": "history"}', Request("history", {"n": 10})),
        (b'{"op": "history", "n": 3}', Request("history", {"n": 3})),
        (b' {"op": "stop"} \r', Request("stop", {})),
    ],
)
def test_parse_request_accepts(line: bytes, expected: Request) -> None:
    assert parse_request(line) == expected


@pytest.mark.parametrize(
    ("line", "code"),
    [
        (b"", "bad_json"),
        (b"{", "bad_json"),
        (b'{"op": "status"} {"op": "stop"}', "bad_json"),
        (b'{"op": "override", "pose": [NaN, 0, 0, 0, 0]}', "bad_json"),
        (b'{"op": "override", "pose": [Infinity, 0, 0, 0, 0]}', "bad_json"),
        (b"\xff\xfe{}", "not_utf8"),
        (b'{"op": "st\xc3"}', "not_utf8"),
        (b"[]", "not_an_object"),
        (b'"stop"', "not_an_object"),
        (b"null", "not_an_object"),
        (b"{}", "missing_op"),
        (b'{"op": "launch"}', "unknown_op"),
        (b'{"op": 3}', "unknown_op"),
        (b'{"op": ["stop"]}', "unknown_op"),
        (b'{"op": "STOP"}', "unknown_op"),
        (b'{"op": "stop", "force": true}', "bad_args"),
        (b'{"op": "override"}', "bad_args"),
        (b'{"op": "override", "pose": [1, 0, 0, 1]}', "bad_args"),
        (b'{"op": "override", "pose": [1, 0, 0, 1, 1, 1]}', "bad_args"),
        (b'{"op": "override", "pose": [1, 0, 0, 1, 1.5]}', "bad_args"),
        (b'{"op": "override", "pose": [1, 0, 0, 1, -0.1]}', "bad_args"),
        (b'{"op": "override", "pose": [1, 0, 0, 1, 1e400]}', "bad_args"),
        (b'{"op": "override", "pose": [true, 0, 0, 1, 1]}', "bad_args"),
        (b'{"op": "override", "pose": ["1", 0, 0, 1, 1]}', "bad_args"),
        (b'{"op": "override", "pose": {"thumb": 1}}', "bad_args"),
        (b'{"op": "override", "pose": 1}', "bad_args"),
        (b'{"op": "override", "pose": "THREE"}', "bad_args"),
        (b'{"op": "override", "pose": "three; rm -rf /"}', "bad_args"),
        (b'{"op": "override", "pose": ""}', "bad_args"),
        (b'{"op": "history", "n": 0}', "bad_args"),
        (b'{"op": "history", "n": 2.5}', "bad_args"),
        (b'{"op": "history", "n": true}', "bad_args"),
        (b'{"op": "status", "id": [1]}', "bad_args"),
        (b'{"op": "status", "id": true}', "bad_args"),
        (b'{"op": "status", "id": "' + b"x" * 65 + b'"}', "bad_args"),
        (b'{"op": "status", "pad": "' + b"x" * 5000 + b'"}', "line_too_long"),
        (b"[" * 100_000, "line_too_long"),
    ],
)
def test_parse_request_refuses_with_a_code(line: bytes, code: str) -> None:
    with pytest.raises(ControlError) as caught:
        parse_request(line)
    assert caught.value.code == code
    assert code in ERROR_CODES
    assert str(caught.value)


def test_deep_nesting_is_bad_json_not_a_crash() -> None:
    with pytest.raises(ControlError) as caught:
        parse_request(b"[" * 3000 + b"]" * 3000, max_line_bytes=10_000)
    assert caught.value.code in ("bad_json", "not_an_object")


def _check_parsed(request: Request) -> None:
    assert request.op in OPS
    assert request.id is None or isinstance(request.id, str | int)
    if request.op == "override":
        pose = request.args["pose"]
        if isinstance(pose, tuple):
            assert len(pose) == 5
            assert all(isinstance(p, float) and math.isfinite(p) and 0.0 <= p <= 1.0 for p in pose)
        else:
            assert isinstance(pose, str) and pose.isascii() and len(pose) <= 32
    elif request.op == "history":
        assert set(request.args) == {"n"} and 1 <= request.args["n"] <= 100
    elif request.op == "enroll":
        assert request.args["action"] in ("status", "start", "cancel", "reset")
        assert set(request.args) <= {"action", "words", "takes", "free_speech_s"}
    elif request.op == "owner_only":
        assert isinstance(request.args["on"], bool)
    else:
        assert request.args == {}


@settings(max_examples=400, deadline=None)
@given(st.binary(max_size=600))
def test_fuzz_parse_request_random_bytes(line: bytes) -> None:
    try:
        request = parse_request(line, max_line_bytes=512)
    except ControlError as error:
        assert error.code in ERROR_CODES
        return
    _check_parsed(request)


json_values = st.recursive(
    st.none()
    | st.booleans()
    | st.integers()
    | st.integers(min_value=10**300, max_value=10**320)  # beyond float range
    | st.floats(allow_nan=False)
    | st.text(max_size=8),
    lambda inner: st.lists(inner, max_size=6) | st.dictionaries(st.text(max_size=5), inner, max_size=4),
    max_leaves=12,
)


@settings(max_examples=400, deadline=None)
@given(
    st.sampled_from((*OPS, "launch", "")),
    st.dictionaries(st.sampled_from(("pose", "n", "id", "force", "op2")), json_values, max_size=3),
)
def test_fuzz_parse_request_structured(op: str, extra: dict[str, Any]) -> None:
    line = json.dumps({"op": op, **extra}).encode()
    try:
        request = parse_request(line)
    except ControlError as error:
        assert error.code in ERROR_CODES
        return
    _check_parsed(request)
    assert request.op == op


# ------------------------------------------------------------------------------------------ settings


def test_settings_build_from_yaml_mapping() -> None:
    built = build(ControlSettings, {"socket_mode": 0o640, "allowed_gids": [1001]}, "control")
    assert built.socket_mode == 0o640 and built.allowed_gids == (1001,)
    with pytest.raises(ConfigError, match=r"control\.socket_mode.*others"):
        build(ControlSettings, {"socket_mode": 0o666}, "control")
    with pytest.raises(ConfigError, match=r"control\.max_line_bytes"):
        build(ControlSettings, {"max_line_bytes": 1}, "control")
    with pytest.raises(ConfigError, match=r"control\.allowed_uids"):
        build(ControlSettings, {"allowed_uids": [-1]}, "control")


# ------------------------------------------------------------------------------------------ peers


@pytest.mark.parametrize(
    ("peer", "allowed_uids", "allowed_gids", "expected"),
    [
        (Peer(1, 0, 0), (), (), True),  # root
        (Peer(1, 990, 990), (), (), True),  # handd itself
        (Peer(1, 1000, 990), (), (), True),  # primary group handd
        (Peer(1, 1000, 1000, (1000, 990)), (), (), True),  # supplementary group handd
        (Peer(1, 1000, 1000, (1000, 27)), (), (), False),  # a stranger
        (Peer(1, 1000, 1000), (1000,), (), True),
        (Peer(1, 1001, 1001, (1001, 4)), (1000,), (4,), True),
        (Peer(1, 1001, 1001, (1001, 5)), (1000,), (4,), False),
        (Peer(1, 65534, 65534), (), (), False),
    ],
)
def test_peer_allowed(
    peer: Peer, allowed_uids: tuple[int, ...], allowed_gids: tuple[int, ...], expected: bool
) -> None:
    control = ControlSettings(allowed_uids=allowed_uids, allowed_gids=allowed_gids)
    assert peer_allowed(peer, control, own_uid=990, own_gid=990) is expected


# ------------------------------------------------------------------------------------------ live server


def test_socket_file_has_the_configured_mode(server: ServerThread) -> None:
    info = os.stat(server.path)
    assert stat.S_ISSOCK(info.st_mode)
    assert stat.S_IMODE(info.st_mode) == 0o660
    assert server.events("control_listening")[0]["path"] == server.path
    assert [p.name for p in Path(server.path).parent.iterdir()] == ["control.sock"]


def test_status_ping_and_ids(server: ServerThread, hand: FakeHand) -> None:
    client = Client(server.path)
    status = client.ask({"op": "status", "id": "s1"})
    assert status["ok"] is True and status["id"] == "s1"
    assert status["status"]["state"] == "disarmed"
    assert len(status["status"]["channels"]) == 5
    assert client.ask({"op": "ping", "id": 2}) == {"ok": True, "id": 2, "pong": True}
    assert hand.requests == []
    client.close()


def test_override_release_stop_latches_arm(server: ServerThread, hand: FakeHand) -> None:
    client = Client(server.path)
    reply = client.ask({"op": "override", "pose": [1, 0, 0, 1, 1]})
    assert reply == {"ok": True, "state": "override", "pose": [1.0, 0.0, 0.0, 1.0, 1.0]}
    assert client.ask({"op": "override", "pose": "three"})["pose"] == POSES["three"]
    assert client.ask({"op": "release"})["state"] == "armed"
    assert client.ask({"op": "stop"})["state"] == "stopped"
    refused = client.ask({"op": "override", "pose": "two", "id": 9})
    assert refused == {
        "ok": False,
        "id": 9,
        "error": "refused",
        "message": "emergency stop is latched: arm first",
    }
    assert client.ask({"op": "arm"})["state"] == "armed"
    assert client.ask({"op": "override", "pose": "two"})["state"] == "override"
    assert [op for op, _ in hand.requests] == [
        "override",
        "override",
        "release",
        "stop",
        "override",
        "arm",
        "override",
    ]
    assert hand.requests[0][1] == {"pose": (1.0, 0.0, 0.0, 1.0, 1.0)}
    logged = server.events("control_request")
    assert [r["op"] for r in logged] == [op for op, _ in hand.requests]
    assert logged[4]["ok"] is False and logged[4]["error"] == "refused"
    assert logged[0]["pose"] == [1.0, 0.0, 0.0, 1.0, 1.0]
    assert logged[0]["peer_uid"] == os.getuid()
    client.close()


def test_thermal_and_history(server: ServerThread) -> None:
    client = Client(server.path)
    thermal = client.ask({"op": "thermal"})
    assert [c["finger"] for c in thermal["channels"]] == list(FINGERS)
    assert client.ask({"op": "history", "n": 1})["history"][0]["word"] == "on"
    client.close()


def test_garbage_gets_error_replies_and_the_connection_stays_usable(
    server: ServerThread, hand: FakeHand
) -> None:
    client = Client(server.path)
    garbage = [
        (b"this is not json\n", "bad_json"),
        (b"\xff\xfe\xfd\n", "not_utf8"),
        (b"[1, 2, 3]\n", "not_an_object"),
        (b'{"op": "self_destruct"}\n', "unknown_op"),
        (b'{"op": "override", "pose": [1, 0, 0, 1, 2]}\n', "bad_args"),
        (b'{"op": "override", "pose": [1, 0, 0]}\n', "bad_args"),
        (b'{"op": "override", "pose": "X y" }\n', "bad_args"),
        (b'{"op": "arm", "now": true}\n', "bad_args"),
    ]
    for line, code in garbage:
        reply = client.ask(line)
        assert reply["ok"] is False and reply["error"] == code, line
        assert reply["message"]
    client.send(b"\n   \n")  # blank lines are ignored, not answered
    assert client.ask({"op": "ping"})["pong"] is True
    assert hand.requests == []
    assert [r["error"] for r in server.events("control_bad_request")] == [code for _, code in garbage]
    client.close()


def test_a_huge_line_is_refused_and_the_connection_closed(server: ServerThread, hand: FakeHand) -> None:
    client = Client(server.path)
    with contextlib.suppress(BrokenPipeError, ConnectionResetError):
        client.send(b'{"op": "stop", "pad": "' + b"x" * 100_000)  # no newline, ever
    reply = client.recv()
    assert reply is not None and reply["error"] == "line_too_long"
    assert client.recv() is None  # closed
    client.close()
    assert hand.requests == []
    assert server.events("control_bad_request")[-1]["error"] == "line_too_long"
    again = Client(server.path)
    assert again.ask({"op": "ping"})["ok"] is True
    again.close()


def test_a_client_leaving_mid_request_executes_nothing(server: ServerThread, hand: FakeHand) -> None:
    client = Client(server.path)
    client.send(b'{"op": "stop"')  # no newline: the request never completed
    client.close()
    assert wait_for(lambda: bool(server.events("control_incomplete")))
    assert hand.requests == []
    assert Client(server.path).ask({"op": "status"})["status"]["state"] == "disarmed"


def test_several_clients_at_once(server: ServerThread, hand: FakeHand) -> None:
    clients = [Client(server.path) for _ in range(4)]
    watcher = Client(server.path)
    watcher.ask({"op": "watch"})
    for i, client in enumerate(clients):
        client.send({"op": "ping", "id": i})
    for i, client in reversed(list(enumerate(clients))):  # each connection got its own reply
        assert client.recv() == {"ok": True, "id": i, "pong": True}
    assert clients[0].ask({"op": "override", "pose": "four"})["state"] == "override"
    assert clients[3].ask({"op": "status"})["status"]["state"] == "override"
    for client in (*clients, watcher):
        client.close()


def test_replies_arrive_in_order_per_connection(server: ServerThread) -> None:
    client = Client(server.path)
    client.send(b"".join(json.dumps({"op": "ping", "id": i}).encode() + b"\n" for i in range(20)))
    assert [client.recv()["id"] for _ in range(20)] == list(range(20))  # type: ignore[index]
    client.close()


def test_too_many_clients_are_turned_away(sock_dir: Path, hand: FakeHand) -> None:
    thread = ServerThread(ControlSettings(socket_path=str(sock_dir / "c.sock"), max_clients=2), hand)
    try:
        first, second = Client(thread.path), Client(thread.path)
        assert first.ask({"op": "ping"})["ok"] and second.ask({"op": "ping"})["ok"]
        third = Client(thread.path)
        # The server may answer and close before the request is written: the reply is still there to read.
        with contextlib.suppress(BrokenPipeError, ConnectionResetError):
            third.send({"op": "override", "pose": "four"})
        reply = third.recv()
        assert reply is not None and reply["error"] == "too_many_clients"
        assert third.recv() is None
        assert hand.requests == []
        first.close()
        assert wait_for(lambda: thread.server.connections == 1)
        fourth = Client(thread.path)
        assert fourth.ask({"op": "ping"})["ok"]
        for client in (second, third, fourth):
            client.close()
    finally:
        thread.stop()


def test_stop_and_status_get_through_any_number_of_watchers_and_idle_sockets(
    sock_dir: Path, hand: FakeHand
) -> None:
    settings = ControlSettings(socket_path=str(sock_dir / "c.sock"), max_clients=3, max_waiting=4)
    thread = ServerThread(settings, hand)
    held: list[Client] = []
    try:
        hand.state, hand.pose = "override", [1.0] * 5
        for _ in range(settings.max_clients):
            watcher = Client(thread.path)
            assert watcher.ask({"op": "watch"})["ok"]
            held.append(watcher)
        held.extend(Client(thread.path) for _ in range(3 * settings.max_waiting))  # idle: never send
        assert wait_for(lambda: thread.server.connections == settings.max_clients)
        for _ in range(3):  # repeatedly, and each on a fresh connection, as `handctl stop` does
            stop = Client(thread.path)
            reply = stop.ask({"op": "stop", "id": 1})
            assert reply["ok"] and reply["id"] == 1 and reply["state"] == "stopped"
            assert stop.recv() is None  # one request beyond the limit, then closed
            stop.close()
            look = Client(thread.path)
            assert look.ask({"op": "status"})["status"]["state"] == "stopped"
            look.close()
        assert hand.requests.count(("stop", {})) == 3 and hand.pose == [0.0] * 5
        busy = Client(thread.path)
        with contextlib.suppress(BrokenPipeError, ConnectionResetError):
            busy.send({"op": "arm"})
        reply = busy.recv()
        assert reply is not None and reply["error"] == "too_many_clients"  # only stop/status/ping
        busy.close()
        assert ("arm", {}) not in hand.requests
        assert thread.events("control_evicted")  # the oldest idle sockets were closed
        assert len(thread.server._waiting) <= settings.max_waiting
    finally:
        for client in held:
            client.close()
        thread.stop()


def test_an_idle_socket_is_closed_for_a_newcomer_oldest_first(sock_dir: Path, hand: FakeHand) -> None:
    settings = ControlSettings(socket_path=str(sock_dir / "c.sock"), max_waiting=2)
    thread = ServerThread(settings, hand)
    try:
        first, second = Client(thread.path), Client(thread.path)
        assert wait_for(lambda: len(thread.server._waiting) == 2)
        third = Client(thread.path)
        reply = first.recv()  # the oldest is told why, then closed
        assert reply is not None and reply["error"] == "too_many_clients"
        assert first.recv() is None
        assert second.ask({"op": "ping"})["ok"] and third.ask({"op": "ping"})["ok"]
        for client in (first, second, third):
            client.close()
    finally:
        thread.stop()


def test_internal_error_in_the_hand_is_answered_recorded_and_reported(
    server: ServerThread, hand: FakeHand
) -> None:
    hand.fail_with = RuntimeError("controller exploded")
    client = Client(server.path)
    reply = client.ask({"op": "arm"})
    assert reply["ok"] is False and reply["error"] == "internal_error" and "exploded" in reply["message"]
    assert isinstance(server.internal_errors[0], RuntimeError)
    assert server.events("control_internal_error")[0]["op"] == "arm"
    hand.fail_with = None
    assert client.ask({"op": "arm"})["state"] == "armed"
    client.close()


def test_a_broken_subscribe_is_an_internal_error(server: ServerThread, hand: FakeHand) -> None:
    def broken() -> Any:
        raise AttributeError("no watchers here")

    hand.subscribe = broken  # type: ignore[method-assign]
    client = Client(server.path)
    reply = client.ask({"op": "watch", "id": 1})
    assert reply == {
        "ok": False,
        "id": 1,
        "error": "internal_error",
        "message": "AttributeError: no watchers here",
    }
    assert isinstance(server.internal_errors[0], AttributeError)
    assert Client(server.path).ask({"op": "ping"})["ok"]


def test_non_finite_and_numpy_values_in_status_still_make_json(server: ServerThread, hand: FakeHand) -> None:
    np = pytest.importorskip("numpy")
    hand.extra_status = {"temp": float("nan"), "codes": np.arange(3, dtype=np.int64), "gain": np.float32(0.5)}
    status = Client(server.path).ask({"op": "status"})["status"]
    assert status["temp"] is None and status["codes"] == [0, 1, 2] and status["gain"] == 0.5


# ------------------------------------------------------------------------------------------ watch


def test_watch_streams_a_snapshot_then_records_until_the_client_leaves(
    server: ServerThread, hand: FakeHand
) -> None:
    client = Client(server.path)
    assert client.ask({"op": "watch", "id": "w"}) == {"ok": True, "id": "w"}
    snapshot = client.recv()
    assert (
        snapshot is not None and snapshot["event"] == "status" and snapshot["status"]["state"] == "disarmed"
    )
    assert wait_for(lambda: hand.broadcast.watchers == 1)
    for i in range(5):
        hand.broadcast.publish({"event": "dac", "channel": "A", "code": i})  # from this (non-loop) thread
    seen = []
    while len(seen) < 5:
        record = client.recv()
        assert record is not None
        if record["event"] == "dac":
            seen.append(record["code"])
    assert seen == [0, 1, 2, 3, 4]
    client.send({"op": "stop"})  # ignored while watching
    client.close()
    assert wait_for(lambda: hand.broadcast.watchers == 0)
    assert hand.requests == []
    assert [r["watching"] for r in server.events("control_watch")] == [True, False]


def test_watch_sends_periodic_snapshots(sock_dir: Path, hand: FakeHand) -> None:
    settings_ = ControlSettings(socket_path=str(sock_dir / "c.sock"), watch_status_interval_s=0.05)
    thread = ServerThread(settings_, hand)
    try:
        client = Client(thread.path)
        client.ask({"op": "watch"})
        events = [client.recv() for _ in range(3)]
        assert all(e is not None and e["event"] == "status" for e in events)
        client.close()
    finally:
        thread.stop()


def test_subscription_drops_oldest_and_says_how_many() -> None:
    async def scenario() -> list[dict[str, Any]]:
        broadcast = Broadcast(size=4)
        async with broadcast.subscribe() as subscription:
            for i in range(10):
                broadcast.publish({"event": "x", "i": i})
            got = [await subscription.get() for _ in range(5)]
            assert subscription.dropped == 6
            broadcast.publish({"event": "x", "i": 10})
            got.append(await subscription.get())
        assert broadcast.watchers == 0
        broadcast.publish({"event": "x", "i": 11})  # nobody listening: nothing kept
        return got

    got = asyncio.run(scenario())
    assert got[0] == {"event": "watch_dropped", "dropped": 6, "dropped_total": 6}
    assert [r["i"] for r in got[1:]] == [6, 7, 8, 9, 10]


# ------------------------------------------------------------------------------------------ socket file


def test_stale_socket_is_replaced_live_one_refused_file_kept(sock_dir: Path, hand: FakeHand) -> None:
    path = sock_dir / "c.sock"
    stale = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    stale.bind(str(path))
    stale.close()  # the file stays, nobody listens: what a killed daemon leaves
    first = ServerThread(ControlSettings(socket_path=str(path)), hand)
    try:
        assert Client(str(path)).ask({"op": "ping"})["ok"]
        with pytest.raises(ControlError) as caught:
            ServerThread(ControlSettings(socket_path=str(path)), hand)
        assert caught.value.code == "socket_in_use"
    finally:
        first.stop()
    assert not path.exists()  # close removed it
    path.write_text("not a socket")
    with pytest.raises(ControlError) as caught:
        ServerThread(ControlSettings(socket_path=str(path)), hand)
    assert caught.value.code == "socket_error"
    assert path.read_text() == "not a socket"


def test_a_daemon_too_busy_to_take_a_connection_keeps_its_socket(
    sock_dir: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A listener whose backlog is full (its loop stalled under load) is a live daemon, not a dead one's
    file: `check_socket_free` refuses to take it over (it did, on a loaded CI machine, and left the first
    daemon running with nobody able to reach it). A file nobody listens on is still stale."""
    monkeypatch.setattr(control, "SOCKET_PROBE_S", 0.2)
    path = sock_dir / "busy.sock"
    busy = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    busy.bind(str(path))
    busy.listen(0)  # never accepts: the backlog fills at once
    waiting = []
    try:
        while True:  # fill the backlog until a connection would have to wait
            client = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
            client.setblocking(False)
            waiting.append(client)
            try:
                client.connect(str(path))
            except BlockingIOError:
                break
            assert len(waiting) < 100
        with pytest.raises(ControlError, match="queue of connections is full") as caught:
            control.check_socket_free(path)
        assert caught.value.code == "socket_in_use"
        assert path.exists()
    finally:
        for client in waiting:
            client.close()
        busy.close()
    assert control.check_socket_free(path) is False  # closed: now it is a dead daemon's file


def test_unusable_socket_paths_are_control_errors(sock_dir: Path, hand: FakeHand) -> None:
    blocker = sock_dir / "file"
    blocker.write_text("")
    for path, words in ((blocker / "c.sock", "cannot prepare"), (sock_dir / ("x" * 120), "longer than")):
        with pytest.raises(ControlError, match=words) as caught:
            ServerThread(ControlSettings(socket_path=str(path)), hand)
        assert caught.value.code == "socket_error"


# ------------------------------------------------------------------------------ one daemon per socket
# The daemon owns its socket path from before the stale check until it exits: an exclusive flock on
# `<socket>.lock` (`daemon.claim_socket`). Before it, two daemons started at the same instant on a free path
# both saw it free, both bound and renamed, and the later rename took the path: the other kept running with
# a socket nobody could reach, `handctl stop` included. The tests make that race deterministic by holding
# the lock at the point the first daemon has checked and not yet bound.


def test_two_start_ups_racing_on_a_free_path_one_gets_it_and_its_socket_answers(
    sock_dir: Path, hand: FakeHand
) -> None:
    path = sock_dir / "c.sock"
    first = claim_socket(path)  # the first daemon: the path checked free, its socket not bound yet
    try:
        with pytest.raises(ControlError) as caught:
            claim_socket(path)  # the second, at the same instant: the path is still free
        assert caught.value.code == "socket_in_use"
        message = str(caught.value)
        assert f"another daemon holds {path}" in message and f"pid {os.getpid()}" in message
        assert not path.exists()  # the loser bound nothing
        winner = ServerThread(ControlSettings(socket_path=str(path)), hand)  # the first binds, renames
        try:
            assert Client(str(path)).ask({"op": "ping"})["ok"]
            with pytest.raises(ControlError, match="another daemon is listening on") as caught:
                claim_socket(path)
            assert caught.value.code == "socket_in_use"
            assert Client(str(path)).ask({"op": "stop"})["state"] == "stopped"  # the stop gets through
        finally:
            winner.stop()
    finally:
        first.release()
    assert socket_lock_path(path).exists()  # left in place (see `claim_socket`), and free again:
    claim_socket(path).release()


def test_a_daemon_of_an_older_version_without_the_lock_is_still_refused(sock_dir: Path) -> None:
    path = sock_dir / "c.sock"
    older = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    older.bind(str(path))
    older.listen(1)
    try:
        with pytest.raises(ControlError, match=f"another daemon is listening on {path}$") as caught:
            claim_socket(path)
        assert caught.value.code == "socket_in_use"
        BusLock.acquire(socket_lock_path(path)).release()  # the refusal let go of the lock
    finally:
        older.close()
    claim_socket(path).release()  # nobody listens: a dead daemon's file, replaced


def test_a_socket_lock_that_cannot_be_opened_is_a_socket_error(sock_dir: Path) -> None:
    blocker = sock_dir / "file"
    blocker.write_text("")
    with pytest.raises(ControlError, match="cannot lock") as caught:
        claim_socket(blocker / "c.sock")
    assert caught.value.code == "socket_error"


@pytest.mark.slow
def test_a_daemon_racing_for_a_claimed_socket_refuses_in_one_line_and_never_touches_the_hand(
    sock_dir: Path, hand: FakeHand
) -> None:
    """The real `handd run` as the second daemon: this test holds the path's lock (the first daemon between
    its check and its rename). On the old code the daemon saw a free path and took it."""
    path = sock_dir / "c.sock"
    held = BusLock.acquire(socket_lock_path(path))
    try:
        second = Daemon(live_config(sock_dir), path)
        try:
            second.process.wait(timeout=60)
        except subprocess.TimeoutExpired:
            second.stop()
            pytest.fail(
                f"the second daemon started on {path}, claimed by another: {second.err.text()[-500:]}"
            )
        second.out.join()
        second.err.join()
        assert second.process.returncode == 1
        lines = error_lines(second.err.text())
        assert len(lines) == 1 and lines[0].startswith("handd: "), lines
        assert f"another daemon holds {path}" in lines[0] and f"pid {os.getpid()}" in lines[0]
        events = [r["event"] for r in second.out.records()]
        assert "crash" in events and not {"bus_locked", "dac", "ready"} & set(events), events
        assert not (sock_dir / "simulated-i2c-1-0x41.lock").exists()  # its board's lock never even opened
        assert not path.exists()
        winner = ServerThread(ControlSettings(socket_path=str(path)), hand)
        try:
            assert Client(str(path)).ask({"op": "ping"})["ok"]
        finally:
            winner.stop()
    finally:
        held.release()


@pytest.mark.slow
def test_a_killed_daemons_socket_lock_goes_with_it_and_the_next_daemon_starts(sock_dir: Path) -> None:
    path = sock_dir / "c.sock"
    lock_file = socket_lock_path(path)
    config = live_config(sock_dir)
    first = Daemon(config, path)
    try:
        first.wait_ready()
        with pytest.raises(BusLockError) as caught:  # held for as long as the daemon lives
            BusLock.acquire(lock_file)
        assert caught.value.held and caught.value.holder_pid == first.process.pid
    finally:
        first.kill()  # SIGKILL: no shutdown of its own
    assert first.process.returncode == -signal.SIGKILL
    assert path.exists() and lock_file.exists()  # what it leaves: a socket nobody listens on, the lock
    second = Daemon(config, path)
    try:
        second.wait_ready()
        assert ask(path, {"op": "ping"})["pong"] is True
        with pytest.raises(BusLockError) as caught:
            BusLock.acquire(lock_file)
        assert caught.value.holder_pid == second.process.pid
    finally:
        assert second.stop() == 0
    events = [r["event"] for r in second.out.records()]
    assert events.index("socket_locked") < events.index("bus_locked") < events.index("dac")
    assert not path.exists() and lock_file.exists()  # the socket removed at exit, the lock file kept
    BusLock.acquire(lock_file).release()  # and let go


def test_close_ends_open_connections(sock_dir: Path, hand: FakeHand) -> None:
    thread = ServerThread(ControlSettings(socket_path=str(sock_dir / "c.sock")), hand)
    watcher, idle = Client(thread.path), Client(thread.path)
    watcher.ask({"op": "watch"})
    thread.stop()
    for client in (watcher, idle):
        while (line := client.file.readline()) != b"":
            assert json.loads(line)["event"] == "status"
        client.close()


# ------------------------------------------------------------------------------------------ peers, live


def _as_user(uid: int, gid: int, groups: list[int], path: str, request: bytes) -> bytes:
    """Connect as another user (needs root): fork, drop privileges, send, return what came back."""
    read_end, write_end = os.pipe()
    pid = os.fork()
    if pid == 0:  # pragma: no cover - the child
        try:
            os.close(read_end)
            os.setgroups(groups)
            os.setgid(gid)
            os.setuid(uid)
            with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as sock:
                sock.settimeout(5)
                sock.connect(path)
                with contextlib.suppress(BrokenPipeError):  # a refused peer may be closed on before it sends
                    sock.sendall(request)
                data = sock.makefile("rb").readline()
            os.write(write_end, data)
        except BaseException as error:
            os.write(write_end, json.dumps({"child_error": repr(error)}).encode())
        finally:
            os._exit(0)
    os.close(write_end)
    with os.fdopen(read_end, "rb") as pipe:
        data = pipe.read()
    os.waitpid(pid, 0)
    return data


@pytest.fixture
def open_dir() -> Iterator[Path]:
    if os.getuid() != 0:
        pytest.skip("connecting as another user needs root")
    path = Path(tempfile.mkdtemp(prefix="hc", dir="/tmp"))
    path.chmod(0o755)
    yield path
    shutil.rmtree(path, ignore_errors=True)


def test_a_peer_not_allowed_is_refused_and_logged(open_dir: Path, hand: FakeHand) -> None:
    # The file mode would keep strangers out anyway; open it up so the credential check is what refuses.
    control = ControlSettings(socket_path=str(open_dir / "c.sock"), socket_mode=0o660)
    thread = ServerThread(control, hand)
    try:
        os.chmod(thread.path, 0o777)
        reply = json.loads(_as_user(65534, 65534, [], thread.path, b'{"op": "stop"}\n'))
        assert reply["ok"] is False and reply["error"] == "permission_denied"
        refused = thread.events("control_refused")
        assert refused and refused[0]["peer_uid"] == 65534
        assert hand.requests == []
    finally:
        thread.stop()


def test_allowed_uid_and_supplementary_gid_get_in(open_dir: Path, hand: FakeHand) -> None:
    control = ControlSettings(
        socket_path=str(open_dir / "c.sock"), allowed_uids=(65534,), allowed_gids=(4242,)
    )
    thread = ServerThread(control, hand)
    try:
        os.chmod(thread.path, 0o777)
        by_uid = json.loads(_as_user(65534, 65534, [], thread.path, b'{"op": "ping"}\n'))
        assert by_uid.get("ok") is True, by_uid
        by_group = json.loads(_as_user(12345, 12345, [12345, 4242], thread.path, b'{"op": "ping"}\n'))
        assert by_group.get("ok") is True, by_group
        stranger = json.loads(_as_user(12345, 12345, [12345], thread.path, b'{"op": "ping"}\n'))
        assert stranger["error"] == "permission_denied"
    finally:
        thread.stop()


# ------------------------------------------------------------------------------------------ live fuzz


garbage_lines = st.one_of(
    st.binary(max_size=300),
    st.builds(lambda v: json.dumps(v).encode(), json_values),
    st.builds(
        lambda op, extra: json.dumps({"op": op, **extra}).encode(),
        st.sampled_from((*OPS, "launch")),
        st.dictionaries(st.sampled_from(("pose", "n", "id", "x")), json_values, max_size=2),
    ),
)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(lines=st.lists(garbage_lines, min_size=1, max_size=5))
def test_fuzz_live_server(server: ServerThread, hand: FakeHand, lines: list[bytes]) -> None:
    limit = server.settings.max_line_bytes
    hand.requests.clear()
    hand.state, hand.pose = "disarmed", [0.0] * 5
    expected: list[str] = []
    client = Client(server.path)
    try:
        for raw in lines:
            line = raw.replace(b"\n", b" ")
            try:
                request = parse_request(line, limit)
            except ControlError:
                request = None
            if request is not None and request.op == "watch":
                continue  # a stream, not a request: covered by the watch tests
            with contextlib.suppress(BrokenPipeError, ConnectionResetError):
                client.send(line + b"\n")
            if not line.strip():
                continue
            reply = client.recv()
            assert reply is not None, line
            assert isinstance(reply["ok"], bool)
            if request is None:
                assert reply["ok"] is False and reply["error"] in ERROR_CODES
                if len(line) > limit:
                    break  # the server closed this connection after line_too_long
            elif request.op in HAND_OPS:
                expected.append(request.op)
    finally:
        client.close()
    assert [op for op, _ in hand.requests] == expected
    assert Client(server.path).ask({"op": "ping"})["pong"] is True


# ------------------------------------------------------------------------------------------ hostile values

HUGE = 10**309  # 310 digits: float() of it raises OverflowError
HOSTILE_VALUES: list[Any] = [
    HUGE,
    -HUGE,
    2**64,
    1e308 * 10,  # json.dumps writes Infinity: bad_json
    float("nan"),
    True,
    None,
    [0.5],
    [[0, 0, 0, 0, 0]],
    {"a": 1},
    "1",
]


@pytest.mark.parametrize("value", HOSTILE_VALUES, ids=lambda v: repr(v)[:12])
@pytest.mark.parametrize("where", ["pose_item", "pose", "n", "id"])
def test_every_control_value_is_refused_with_a_code_never_a_traceback(where: str, value: Any) -> None:
    request: dict[str, Any]
    if where == "pose_item":
        request = {"op": "override", "pose": [value, 0, 0, 0, 0]}
    elif where == "pose":
        request = {"op": "override", "pose": value}
    elif where == "n":
        request = {"op": "history", "n": value}
    else:
        request = {"op": "status", "id": value}
    line = json.dumps(request).encode()
    try:
        parsed = parse_request(line)
    except ControlError as error:
        assert error.code in ("bad_args", "bad_json"), error
        assert len(str(error)) < 200  # a 310-digit number is not echoed back whole
        return
    # Only a string id, or no id at all, survives.
    assert where == "id" and value in ("1", None), parsed


def test_a_310_digit_pose_gets_bad_args_and_the_connection_stays_usable(
    sock_dir: Path, hand: FakeHand
) -> None:
    server = ServerThread(ControlSettings(socket_path=str(sock_dir / "control.sock")), hand)
    client = Client(server.path)
    line = b'{"op": "override", "pose": [1' + b"0" * 309 + b', 0, 0, 0, 0], "id": 1}\n'
    reply = client.ask(line)
    assert reply["ok"] is False and reply["error"] == "bad_args" and reply["message"]
    assert client.ask({"op": "ping"})["pong"] is True
    assert hand.requests == []
    assert server.events("control_bad_request")[-1]["error"] == "bad_args"
    client.close()
    server.stop()


@pytest.mark.parametrize("path", ["", ".", "/run/handd/.."])
def test_a_socket_path_that_names_no_file_is_refused_in_one_line(path: str) -> None:
    # `handd run --socket ""` was 'handd: internal error: ValueError: PosixPath('.') has an empty name'
    with pytest.raises(ControlError) as refused:
        claim_socket(Path(path))
    assert refused.value.code == "socket_error" and "names no file" in str(refused.value)


def test_a_directory_as_the_socket_path_is_refused_and_leaves_no_lock(tmp_path: Path) -> None:
    folder = tmp_path / "run"
    folder.mkdir()
    with pytest.raises(ControlError) as refused:
        claim_socket(Path(f"{folder}/"))
    assert refused.value.code == "socket_error" and "is a directory" in str(refused.value)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run"]  # was: run.lock beside it
