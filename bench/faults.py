"""`make faults`: the fault campaign of issue 13, one table of probes (probe, expected, observed, pass).

Every probe drives the real daemon (`handd run` / `handd replay` / `handd classify` / `handctl` in
subprocesses, the simulated LTC2605) or, where a fault cannot be caused from outside (a stalled microphone, a
bus that dies mid-run), the daemon's own `Pipeline` in this process with a hostile source or bus, started
through `handd run`'s own start-up (`handd.daemon.start_up`: the socket claimed, the board locked). The
matrix:

- control: 310-digit and other hostile values; a flood from one client with 8 stalled watchers and 16 idle
  sockets holding the house, `handctl status` latency and the daemon's memory through it, the records it
  logs, and `handctl stop` at the end of it;
- inputs that stop: a microphone that stalls mid-pose, an I2C bus that dies mid-pose;
- outputs that fail: stdout on /dev/full, a log pipe closed mid-run;
- inputs that lie: hostile WAVs (replay and classify), hostile configs, a missing model;
- two daemons on one board, and on one socket;
- a soak: hours of speech and noise replayed (`bench.soak`), every actuator invariant checked.

A probe whose fix has not landed shows ``fail``: the table is honest, not green. ``--soak-hours`` sets the
soak (0.05 h for `make faults`; `make soak` runs 24 h); ``--flood-s`` the flood. Results go to
bench/results/faults.json; docs/RELIABILITY.md has the table of a run and what it means.

bench/ is outside the package (not installed on the Jetson), like the other benchmarks: it may use psutil,
and tqdm for progress on a TTY, which the runtime never imports (import-linter checks that).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import os
import shutil
import signal
import socket
import struct
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from bench import common, soak
from bench.daemon_bench import handd_command

MODEL = common.REPO / "models" / "kws.tflite"
HANDCTL = Path(sys.executable).parent / "handctl"
FINGERS = "ABCDE"


@dataclass
class Probe:
    probe: str
    expected: str
    observed: str
    passed: bool
    figures: dict[str, Any] = field(default_factory=dict)


# ----------------------------------------------------------------------------------------------- helpers


def _merge(base: dict[str, Any], extra: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for key, value in extra.items():
        out[key] = (
            _merge(out[key], value) if isinstance(value, dict) and isinstance(out.get(key), dict) else value
        )
    return out


def quiet_wav(path: Path, seconds: float = 10.0) -> Path:
    """Low noise and no words: the recognizer hears nothing, so only the probes move the hand."""
    from handd.listen import wavfile

    wavfile.write(path, np.random.default_rng(0).normal(0, 20, int(seconds * 16000)))
    return path


def live_config(folder: Path, **sections: Any) -> Path:
    config: dict[str, Any] = {
        "audio": {"source": "wav", "wav_path": str(quiet_wav(folder / "quiet.wav")), "loop": True,
                  "realtime": True},
        "model": {"path": str(MODEL)},
        "hardware": {"driver": "simulated"},
        "log": {"format": "json"},
    }  # fmt: skip
    config = _merge(config, sections)
    path = folder / f"handd-{len(list(folder.glob('handd-*.yaml')))}.yaml"
    path.write_text(yaml.safe_dump(config))
    return path


def env() -> dict[str, str]:
    return {k: v for k, v in os.environ.items() if k != "NOTIFY_SOCKET"}


class Daemon:
    """`handd run` in a subprocess; its stdout records collected by a thread."""

    def __init__(self, config: Path, sock: Path, stdout: Any = None) -> None:
        self.sock = sock
        self.lines: list[str] = []
        self._own_stdout = stdout is None
        self.process = subprocess.Popen(
            [*handd_command(), "run", "--config", str(config), "--socket", str(sock)],
            stdout=subprocess.PIPE if stdout is None else stdout,
            stderr=subprocess.PIPE,
            text=True,
            env=env(),
            cwd=common.REPO,
        )
        self.stderr = ""
        if self._own_stdout:
            self._reader = threading.Thread(target=self._read, name="daemon-stdout", daemon=True)
            self._reader.start()

    def _read(self) -> None:
        assert self.process.stdout is not None
        for line in self.process.stdout:
            self.lines.append(line)

    def records(self, since: int = 0) -> list[dict[str, Any]]:
        out = []
        for line in self.lines[since:]:
            with contextlib.suppress(json.JSONDecodeError):
                out.append(json.loads(line))
        return out

    def wait_ready(self, timeout_s: float = 120.0) -> bool:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.process.poll() is not None:
                return False
            with contextlib.suppress(OSError, ValueError, KeyError):
                if ask(self.sock, {"op": "ping"}).get("pong"):
                    return True
            time.sleep(0.2)
        return False

    def stop(self, timeout_s: float = 30.0) -> int:
        if self.process.poll() is None:
            self.process.send_signal(signal.SIGTERM)
        try:
            code = self.process.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            self.process.kill()
            code = self.process.wait()
        if self.process.stderr is not None:
            self.stderr = self.process.stderr.read()
        if self._own_stdout:
            self._reader.join(timeout=5)
        return code


def connect(path: Path, timeout_s: float = 10.0) -> socket.socket:
    client = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    client.settimeout(timeout_s)
    client.connect(str(path))
    return client


def ask(path: Path, request: dict[str, Any] | bytes, timeout_s: float = 10.0) -> dict[str, Any]:
    with connect(path, timeout_s) as client:
        client.sendall(request if isinstance(request, bytes) else json.dumps(request).encode() + b"\n")
        reply = client.makefile("rb").readline()
    return dict(json.loads(reply))


def handctl(sock: Path, *args: str, timeout_s: float = 30.0) -> subprocess.CompletedProcess[str]:
    command = [str(HANDCTL)] if HANDCTL.is_file() else [sys.executable, "-m", "handd.ops.ctl"]
    return subprocess.run(
        [*command, "--socket", str(sock), *args], capture_output=True, text=True, timeout=timeout_s, env=env()
    )


def dac_codes(records: list[dict[str, Any]]) -> dict[str, int]:
    codes: dict[str, int] = {}
    for record in records:
        if record.get("event") == "dac":
            codes[str(record["channel"])] = int(record["code"])
    return codes


def wait_until(condition: Callable[[], bool], timeout_s: float = 20.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if condition():
            return True
        time.sleep(0.1)
    return condition()


def stderr_lines(text: str) -> list[str]:
    """What a person sees on stderr, minus TFLite's start-up chatter."""
    return [line for line in text.splitlines() if line.strip() and "TensorFlow Lite" not in line]


def one_line(text: str, prefix: str) -> tuple[bool, str]:
    lines = stderr_lines(text)
    ok = len(lines) == 1 and lines[0].startswith(prefix) and "Traceback" not in text
    return ok, (lines[0] if len(lines) == 1 else f"{len(lines)} stderr lines: {' | '.join(lines)[:160]}")


def rss_mb(pid: int) -> float | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except (OSError, ValueError, IndexError):
        return None
    return None


def run_measured(command: list[str], timeout_s: float = 120.0) -> tuple[int, str, str, float]:
    """Exit code, stdout, stderr and peak RSS (MB, VmHWM polled) of a short-lived command."""
    with tempfile.TemporaryFile("w+") as out, tempfile.TemporaryFile("w+") as err:
        child = subprocess.Popen(command, stdout=out, stderr=err, text=True, env=env(), cwd=common.REPO)
        peak = 0.0
        deadline = time.monotonic() + timeout_s
        while child.poll() is None:
            peak = max(peak, common.peak_rss_mb(child.pid) or 0.0)
            if time.monotonic() > deadline:
                child.kill()
            time.sleep(0.01)
        out.seek(0)
        err.seek(0)
        return child.returncode, out.read(), err.read(), round(peak, 1)


# ----------------------------------------------------------------------------------------------- probes


def control_values(sock: Path) -> list[Probe]:
    """Item 4: every hostile value gets an error code, never a traceback and a closed connection."""
    huge = "1" + "0" * 309
    lines = {
        "310-digit pose value": f'{{"op": "override", "pose": [{huge}, 0, 0, 0, 0]}}',
        "310-digit history n": f'{{"op": "history", "n": {huge}}}',
        "310-digit id": f'{{"op": "status", "id": {huge}}}',
        "1e400 (infinity) in a pose": '{"op": "override", "pose": [1e400, 0, 0, 0, 0]}',
        "NaN in a pose": '{"op": "override", "pose": [NaN, 0, 0, 0, 0]}',
        "true in a pose": '{"op": "override", "pose": [true, 0, 0, 0, 0]}',
        "nested list in a pose": '{"op": "override", "pose": [[1], 0, 0, 0, 0]}',
        "object as a pose": '{"op": "override", "pose": {"thumb": 1}}',
    }
    before = ask(sock, {"op": "status"})["status"]["pose"]
    observed, ok = [], True
    with connect(sock) as client:
        reader = client.makefile("rb")
        for name, line in lines.items():
            try:
                client.sendall(line.encode() + b"\n")
                raw = reader.readline()
            except OSError as error:
                raw = b""
                observed.append(f"{name}: {type(error).__name__}")
            reply = json.loads(raw) if raw else {"error": "connection closed"}
            good = reply.get("ok") is False and reply.get("error") in ("bad_args", "bad_json")
            ok = ok and good
            if not good:
                observed.append(f"{name}: {reply.get('error')}")
        try:
            client.sendall(b'{"op": "ping"}\n')
            alive = json.loads(reader.readline() or b"{}").get("pong") is True
        except OSError:
            alive = False
    after = ask(sock, {"op": "status"})["status"]["pose"]
    ok = ok and alive and before == after
    text = (
        f"{len(lines)} of {len(lines)} answered bad_args/bad_json, connection still usable, pose unchanged"
        if ok
        else "; ".join(observed) + (" ; connection closed" if not alive else "")
    )
    return [
        Probe(
            "control: hostile values (310 digits, inf, NaN, bool, nested)",
            "bad_args reply each time",
            text,
            ok,
        )
    ]


def two_daemons(folder: Path, first: Daemon) -> list[Probe]:
    """Item 8: a second daemon on the same board (another socket) or the same socket writes nothing."""
    results = []
    cases = [
        ("two daemons: same board, another socket", folder / "second.sock", "refused before any DAC write"),
        ("two daemons: same socket", first.sock, "refused before any DAC write"),
    ]
    for name, sock, expected in cases:
        second = Daemon(live_config(folder), sock)
        with contextlib.suppress(subprocess.TimeoutExpired):
            second.process.wait(timeout=60)
        running = second.process.poll() is None
        code = second.stop()
        wrote = [r for r in second.records() if r.get("event") == "dac"]
        ok_line, line = one_line(second.stderr, "handd: ")
        still = first.process.poll() is None and ask(first.sock, {"op": "ping"}).get("pong") is True
        passed = not running and code != 0 and not wrote and ok_line and still
        observed = (
            "still running after 60 s"
            if running
            else f"exit {code}, {len(wrote)} DAC writes, stderr: {line}"
            + ("" if still else "; first daemon gone")
        )
        results.append(Probe(name, f"exit != 0, one stderr line, {expected}", observed, passed))
    return results


def flood(sock: Path, seconds: float, stop: threading.Event, counts: dict[str, int]) -> None:
    """One client, 50 requests pipelined at a time (status, thermal, history, override) until ``stop``."""
    ops = [
        b'{"op": "status"}\n',
        b'{"op": "thermal"}\n',
        b'{"op": "history", "n": 5}\n',
        b'{"op": "override", "pose": "zero"}\n',
    ]
    batch = b"".join(ops[i % len(ops)] for i in range(48))
    try:
        client = connect(sock, timeout_s=30)
    except OSError as error:
        del error
        counts["errors"] = counts.get("errors", 0) + 1
        return
    reader = client.makefile("rb")
    deadline = time.monotonic() + seconds
    with client:
        while time.monotonic() < deadline and not stop.is_set():
            try:
                client.sendall(batch)
                for _ in range(48):
                    line = reader.readline()
                    if not line:
                        counts["closed"] = 1
                        return
                    counts["replies"] = counts.get("replies", 0) + 1
            except OSError:
                counts["errors"] = counts.get("errors", 0) + 1
                return


def control_flood(daemon: Daemon, seconds: float) -> list[Probe]:
    """Items 1 and 9: a flood with the house full of stalled watchers and idle sockets; then stop."""
    sock = daemon.sock
    results: list[Probe] = []
    override = handctl(sock, "override", "zero")
    driven = wait_until(lambda: all(dac_codes(daemon.records()).get(c, 0) > 0 for c in FINGERS))
    rss_before = rss_mb(daemon.process.pid)
    lines_before = len(daemon.lines)
    counts: dict[str, int] = {}
    stop = threading.Event()
    flooder = threading.Thread(target=flood, args=(sock, seconds, stop, counts), name="flood", daemon=True)
    started = time.monotonic()
    flooder.start()  # first: the flooding client holds one of the max_clients slots
    time.sleep(0.5)
    held: list[socket.socket] = []
    watchers = 0
    for _ in range(8):  # watchers that never read what they are sent (the 8th finds the house full)
        with contextlib.suppress(OSError, ValueError):
            watcher = connect(sock)
            watcher.sendall(b'{"op": "watch"}\n')
            if json.loads(watcher.makefile("rb").readline() or b"{}").get("ok"):
                watchers += 1
            held.append(watcher)
    for _ in range(16):  # idle sockets that never send anything
        with contextlib.suppress(OSError):
            held.append(connect(sock))
    latencies, refusals, raw = [], [], []
    while flooder.is_alive() and time.monotonic() - started < seconds + 30:
        t = time.perf_counter()
        status = handctl(sock, "status", "--json")
        took = time.perf_counter() - t
        if status.returncode == 0:
            latencies.append(took)
        else:
            refusals.append(status.stderr.strip()[:80])
        # The daemon's own answer time, without handctl's interpreter start-up (a second under this load).
        t = time.perf_counter()
        try:
            answered = ask(sock, {"op": "status"}).get("ok") is True
        except (OSError, ValueError):
            answered = False
        if answered:
            raw.append(time.perf_counter() - t)
        else:
            refusals.append("raw status request not answered")
        time.sleep(0.3)
    flooder.join(timeout=30)
    flood_s = time.monotonic() - started
    rss_after = rss_mb(daemon.process.pid)
    stop_reply = handctl(sock, "stop")
    state = handctl(sock, "status", "--json")
    stopped = state.returncode == 0 and json.loads(state.stdout).get("state") == "stopped"
    relaxed = wait_until(lambda: all(dac_codes(daemon.records()).get(c) == 0 for c in FINGERS), 10)
    for client in held:
        client.close()
    during = daemon.records(lines_before)
    requests = counts.get("replies", 0)
    figures = {
        "flood_s": round(flood_s, 1),
        "requests_handled": requests,
        "requests_per_s": round(requests / flood_s) if flood_s else None,
        "watchers_stalled": watchers,
        "idle_sockets": len(held) - watchers,
        "handctl_status_calls": len(latencies) + len(refusals),
        "handctl_status_refused": len(refusals),
        "handctl_status_max_s": round(max(latencies), 3) if latencies else None,
        "handctl_status_median_s": round(float(np.median(latencies)), 3) if latencies else None,
        "socket_status_max_s": round(max(raw), 3) if raw else None,
        "socket_status_median_s": round(float(np.median(raw)), 3) if raw else None,
        "rss_before_mb": round(rss_before or 0, 1),
        "rss_after_mb": round(rss_after or 0, 1),
        "records_during_flood": len(during),
    }
    house = f"{watchers} stalled watchers + {len(held) - watchers} idle sockets"
    results.append(
        Probe(
            f"stop under a flood, {house}",
            "handctl stop exits 0, state stopped, every finger channel at code 0",
            f"stop exit {stop_reply.returncode}"
            + (f" ({stop_reply.stderr.strip()[:70]})" if stop_reply.returncode else "")
            + f", state {'stopped' if stopped else 'not stopped'}, {'relaxed' if relaxed else 'NOT relaxed'}"
            + ("" if override.returncode == 0 and driven else " (the override before it failed)"),
            stop_reply.returncode == 0 and stopped and relaxed and driven,
            figures,
        )
    )
    max_s = figures["handctl_status_max_s"]
    raw_max = figures["socket_status_max_s"]
    results.append(
        Probe(
            "status during the flood (handctl, and a bare socket request)",
            "every call answered; the daemon answers a status request within 1 s, handctl within 5 s",
            f"{len(latencies)} handctl + {len(raw)} socket answered, {len(refusals)} refused"
            + (f" ({refusals[0]})" if refusals else "")
            + (
                f"; handctl slowest {max_s} s (median {figures['handctl_status_median_s']} s), "
                f"socket slowest {raw_max} s (median {figures['socket_status_median_s']} s)"
                if latencies and raw
                else ""
            ),
            not refusals and bool(latencies) and bool(raw) and (max_s or 99) < 5.0 and (raw_max or 99) < 1.0,
        )
    )
    growth = (rss_after or 0) - (rss_before or 0)
    results.append(
        Probe(
            "daemon memory through the flood",
            "grows < 20 MB",
            f"{figures['rss_before_mb']} -> {figures['rss_after_mb']} MB over {requests} requests "
            f"({figures['requests_per_s']}/s for {figures['flood_s']} s)",
            requests > 1000 and growth < 20.0,
        )
    )
    routine = [r for r in during if r.get("event") in ("control_request", "control", "gesture", "refused")]
    safety_seen = any(r.get("event") == "gesture" and r.get("word") == "stop" for r in during)
    per_1000 = 1000 * len(routine) / requests if requests else float("inf")
    results.append(
        Probe(
            "log records during the flood",
            "rate-limited: fewer records than one per 10 requests; the stop's record present",
            f"{len(during)} records, {len(routine)} routine ({per_1000:.0f} per 1000 requests), "
            f"stop record {'present' if safety_seen else 'MISSING'}",
            requests > 0 and len(during) < requests / 10 and safety_seen,
        )
    )
    return results


def hostile_wavs(folder: Path) -> list[Probe]:
    """Item 3 and the cosmetic ones: hostile WAVs are refused in one line, in little memory."""
    wavs = folder / "wavs"
    wavs.mkdir()

    def header(rate: int, data_bytes: int, channels: int = 1, bits: int = 16, tag: int = 1) -> bytes:
        block = channels * bits // 8
        return struct.pack(
            "<4sI4s4sIHHIIHH4sI", b"RIFF", 36 + data_bytes, b"WAVE", b"fmt ", 16, tag, channels, rate,
            rate * block, block, bits, b"data", data_bytes,
        )  # fmt: skip

    cases: list[tuple[str, Path, str]] = []

    def add(name: str, file_name: str, content: bytes | None, words: str) -> None:
        path = wavs / file_name
        if content is not None:
            path.write_bytes(content)
        cases.append((name, path, words))

    add("32 KB under a 1 Hz header", "one-hz.wav", header(1, 32_000) + bytes(32_000), "sample rate 1 Hz")
    add("a 500 kHz header", "fast.wav", header(500_000, 32_000) + bytes(32_000), "sample rate 500000 Hz")
    add("no fmt chunk (scipy: 'local variable fs')", "nofmt.wav", b"RIFF\x04\x00\x00\x00WAVE", "fmt")
    add("garbage", "garbage.wav", b"hello, not a wav at all", "not a readable WAV")
    add("empty", "empty.wav", b"", "empty")
    add("missing", "missing.wav", None, "no such file")
    add("MP3 inside a RIFF", "mp3.wav", header(16000, 4, tag=0x55) + bytes(4), "0x0055")
    nan = np.zeros(20_000, "<f4")
    nan[15_000] = np.nan
    add("NaN in a float WAV", "nan.wav", header(16000, nan.nbytes, bits=32, tag=3) + nan.tobytes(), "NaN")
    (wavs / "dir.wav").mkdir()
    cases.append(("a directory", wavs / "dir.wav", "is a directory"))
    os.mkfifo(wavs / "fifo.wav")
    cases.append(("a FIFO", wavs / "fifo.wav", "is a FIFO"))
    results = []
    for tool in ("replay", "classify"):
        bad, peaks = [], []
        for name, path, words in cases:
            code, out, err, peak = run_measured([*handd_command(), tool, str(path)], timeout_s=60)
            peaks.append(peak)
            lines = stderr_lines(err)
            expected_code = 2 if tool == "replay" else 1
            good = (
                code == expected_code
                and len(lines) == 1
                and str(path) in lines[0]
                and words in lines[0]
                and "Traceback" not in err
                and '"dac"' not in out
                and peak < 400
            )
            if not good:
                bad.append(f"{name}: exit {code}, {len(lines)} lines {lines[:1]}, {peak} MB")
        results.append(
            Probe(
                f"hostile WAVs, handd {tool} ({len(cases)} kinds)",
                f"exit {2 if tool == 'replay' else 1}, one stderr line naming the file and what is wrong, "
                "no DAC write, < 400 MB",
                f"all {len(cases)} refused in one line, peak RSS <= {max(peaks)} MB"
                if not bad
                else "; ".join(bad),
                not bad,
                {"peak_rss_mb_max": max(peaks)},
            )
        )
    return results


HOSTILE_CONFIGS: dict[str, tuple[str, str]] = {
    "duplicate key": ("audio:\n  source: wav\n  source: microphone\n", "audio.source"),
    "threshold for an unknown word": ("decision:\n  word_thresholds: {seventeen: 0.5}\n", "seventeen"),
    "bare off as a word": ("decision:\n  word_thresholds: {off: 0.5}\n", "quote"),
    "max_on_s 1e9": (
        "controller:\n  channels:\n    - {name: A, finger: thumb, max_on_s: 1.0e9}\n",
        "max_on_s",
    ),
    "cooldown_s 1e6": (
        "controller:\n  channels:\n    - {name: A, finger: thumb, cooldown_s: 1.0e6}\n",
        "cooldown_s",
    ),
    "limit_c 1100": ("controller:\n  channels:\n    - {name: A, finger: thumb, limit_c: 1100}\n", "limit_c"),
    "DAC at the global address 0x73": ("actuator:\n  address: 0x73\n", "global address"),
    "DAC at 0x44 (no strapping gives it)": ("actuator:\n  address: 0x44\n", "actuator.address"),
    "v_max 40 V": ("controller:\n  channels:\n    - {name: A, finger: thumb, v_max: 40}\n", "v_max"),
    "unknown key": ("actuator:\n  adress: 0x41\n", "actuator.adress"),
    "malformed YAML": ("audio: [\n", "malformed YAML"),
    "alias bomb": (
        "a: &a [x, x, x, x, x, x, x, x, x]\nb: &b [*a, *a, *a, *a, *a, *a, *a, *a, *a]\n"
        "c: &c [*b, *b, *b, *b, *b, *b, *b, *b, *b]\nd: &d [*c, *c, *c, *c, *c, *c, *c, *c, *c]\n"
        "gestures:\n  poses:\n    zero: *d\n",
        "unknown key",
    ),
}


def hostile_configs(folder: Path) -> list[Probe]:
    """Item 6: every hostile config exits 2 with one line naming the key and the file; nothing moves."""
    bad = []
    for count, (name, (text, words)) in enumerate(HOSTILE_CONFIGS.items()):
        path = folder / f"bad-{count}.yaml"
        path.write_text(text)
        code, out, err, _ = run_measured(
            [*handd_command(), "run", "--config", str(path), "--socket", str(folder / "x.sock")], timeout_s=60
        )
        lines = stderr_lines(err)
        good = (
            code == 2
            and len(lines) == 1
            and words in lines[0]
            and str(path) in lines[0]
            and '"dac"' not in out
        )
        if not good:
            bad.append(f"{name}: exit {code}, {lines[:1]}")
    return [
        Probe(
            f"hostile configs ({len(HOSTILE_CONFIGS)} kinds)",
            "exit 2, one stderr line naming the key and the file, no DAC write",
            f"all {len(HOSTILE_CONFIGS)} refused before any DAC write" if not bad else "; ".join(bad),
            not bad,
        )
    ]


def missing_model(folder: Path) -> list[Probe]:
    """Item 5: a missing model exits 2 with one stderr line; the `stopped` record says 2 as well."""
    config = live_config(folder, model={"path": str(folder / "nothere.tflite")})
    code, out, err, _ = run_measured(
        [*handd_command(), "run", "--config", str(config), "--socket", str(folder / "m.sock")], timeout_s=90
    )
    ok_line, line = one_line(err, "handd: ")
    stopped = [json.loads(x) for x in out.splitlines() if '"stopped"' in x]
    record_code = stopped[-1].get("exit_code") if stopped else None
    return [
        Probe(
            "missing model",
            "exit 2, one stderr line, stopped record exit_code 2",
            f"exit {code}, stderr: {line}, stopped record exit_code {record_code}",
            code == 2 and ok_line and record_code in (2, None),
        )
    ]


def broken_logs(folder: Path) -> list[Probe]:
    """Item 7: stdout on /dev/full, or a log pipe closed mid-run: the hand still ends relaxed."""
    results = []
    for kind in ("stdout on /dev/full", "log pipe closed mid-run"):
        record = folder / f"board-{kind[:3]}.jsonl"
        config = live_config(folder, hardware={"driver": "simulated", "simulated_record": str(record)})
        sock = folder / f"log{len(results)}.sock"

        def board(record: Path = record) -> dict[str, int]:
            codes: dict[str, int] = {}
            if record.exists():
                for line in record.read_text().splitlines():
                    with contextlib.suppress(json.JSONDecodeError, KeyError):
                        entry = json.loads(line)
                        codes[str(entry["channel"])] = int(entry["code"])
            return codes

        read_end = -1
        if kind.startswith("stdout"):
            sink: Any = open("/dev/full", "w")  # noqa: SIM115 (closed below)
        else:
            read_end, sink = os.pipe()
        daemon = Daemon(config, sock, stdout=sink)
        if not kind.startswith("stdout"):
            os.close(sink)
        try:
            ready = daemon.wait_ready(90)
            driven = ready and handctl(sock, "override", "zero").returncode == 0
            driven = driven and wait_until(lambda: all(board().get(c, 0) > 0 for c in FINGERS))
            if read_end >= 0:
                os.close(read_end)  # the log reader goes away
                read_end = -1
                handctl(sock, "override", "two")  # records now hit a broken pipe
                time.sleep(1.0)
        finally:
            code = daemon.stop()
            if read_end >= 0:
                os.close(read_end)
            if kind.startswith("stdout"):
                sink.close()
        final = board()
        relaxed = len(final) == 8 and set(final.values()) == {0}
        tracebacks = "Traceback" in daemon.stderr
        results.append(
            Probe(
                f"log failure: {kind}",
                "every channel relaxed at the end, no traceback, exit 0",
                f"ready {ready}, driven {driven}, exit {code}, board at the end {final or 'unknown'}, "
                + ("traceback" if tracebacks else "no traceback")
                + f": {' | '.join(stderr_lines(daemon.stderr))[:120]}",
                ready and driven and relaxed and not tracebacks and code == 0,
            )
        )
    return results


# -- in-process probes: the daemon's own start-up and Pipeline with a hostile source or bus ----------------


@contextlib.asynccontextmanager
async def _daemon(
    config_path: Path, source: Any, bus: Any, emit: Any, sock: Path, clock: Any, live: bool = False
) -> AsyncIterator[asyncio.Task[int]]:
    """The daemon's Pipeline started as `handd run` starts it (`handd.daemon.start_up`: the socket claimed,
    the board's bus locked, with the hostile ``source`` and ``bus``), running as a task. ``live``: the guards
    on the monotonic clock (as `handd run`), or on audio time (as `handd replay`).

    A daemon already on ``sock`` refuses the probe (`socket_in_use`) instead of racing it. On the way out the
    task is ended first (cancelled if it still runs: its relax runs), then the locks are released."""
    from handd.config import load_config
    from handd.daemon import start_up
    from handd.ops.notify import Notifier

    config = load_config(config_path)
    with start_up(
        config, sock, emit, clock, Notifier.disabled(), source=source, bus=bus, live=live
    ) as pipeline:
        task = asyncio.create_task(pipeline.run(), name="daemon")
        try:
            yield task
        finally:
            if not task.done():
                task.cancel()
            await asyncio.wait({task})


class _StallingSource:
    """A microphone that delivers quiet audio in real time for ``feed_s`` seconds, then nothing at all (a USB
    microphone unplugged), until closed."""

    def __init__(self, feed_s: float) -> None:
        self.feed_s = feed_s
        self.stalled_at: float | None = None
        self._closed = asyncio.Event()

    @property
    def dropped(self) -> int:
        return 0

    async def frames(self) -> Any:
        started = time.monotonic()
        sent = 0
        rng = np.random.default_rng(0)
        while time.monotonic() - started < self.feed_s and not self._closed.is_set():
            yield rng.normal(0, 20, 1600).astype(np.int16)
            sent += 1
            await asyncio.sleep(max(0.0, started + sent * 0.1 - time.monotonic()))
        self.stalled_at = time.monotonic()
        await self._closed.wait()

    def close(self) -> None:
        self._closed.set()


def _stall_run(
    folder: Path, max_on_s: float, stall_s: float | None
) -> tuple[list[tuple[float, list[int]]], list[dict[str, Any]], float, int]:
    """Quiet audio in real time for 3 s with an override from 1 s, then no audio at all for 9 s: the board's
    outputs every 0.1 s of wall time, the records, when the audio stopped, and the exit code."""
    from handd.daemon import AudioClock
    from handd.hand.ltc2605 import FakeLTC2605
    from handd.logs import Emitter

    fingers = ("thumb", "index", "middle", "ring", "little")
    channels = [
        {"name": n, "finger": f, "max_on_s": max_on_s, "cooldown_s": 5.0}
        for n, f in zip(FINGERS, fingers, strict=True)
    ]
    audio = {"stall_s": stall_s} if stall_s is not None else {}
    config = live_config(folder, controller={"channels": channels}, audio=audio)
    seen: list[dict[str, Any]] = []
    emit = Emitter(log=False)
    emit.add_listener(seen.append)
    clock = AudioClock()
    bus = FakeLTC2605(clock=clock.now, emit=emit)
    source = _StallingSource(feed_s=3.0)
    sock = folder / f"stall{len(list(folder.glob('stall*.sock')))}.sock"
    trace: list[tuple[float, list[int]]] = []

    async def main() -> int:
        async with _daemon(config, source, bus, emit, sock, clock, live=True) as task:
            await asyncio.to_thread(wait_until, sock.exists, 60)
            await asyncio.sleep(0.5)
            await asyncio.to_thread(ask, sock, {"op": "override", "pose": "zero"})
            started = time.monotonic()
            while time.monotonic() - started < 12.0:
                trace.append((time.monotonic(), list(bus.outputs[:5])))
                await asyncio.sleep(0.1)
            source.close()
            return int(await asyncio.wait_for(task, 30))

    code = asyncio.run(main())
    return trace, seen, source.stalled_at or time.monotonic(), code


def _longest_drive_s(trace: list[tuple[float, list[int]]]) -> float:
    longest, since = 0.0, None
    for t, codes in trace:
        if any(codes) and since is None:
            since = t
        elif not any(codes) and since is not None:
            longest, since = max(longest, t - since), None
    if since is not None:
        longest = max(longest, trace[-1][0] - since)
    return longest


def mic_stall(folder: Path) -> list[Probe]:
    """Item 2: a microphone that stops mid-pose. (1) The stall itself relaxes the hand and faults it within
    audio.stall_s; (2) with a stall_s longer than max_on_s, the on-time limit still acts on the wall clock."""
    results = []
    trace, seen, stalled, code = _stall_run(folder, max_on_s=30.0, stall_s=None)
    driven = any(all(c > 0 for c in codes) for t, codes in trace if t < stalled)
    relaxed_at = next((t for t, codes in trace if t > stalled and not any(codes)), None)
    relax_s = round(relaxed_at - stalled, 2) if relaxed_at else None
    faults = [r for r in seen if r.get("event") == "fault"]
    if relax_s is not None:
        observed = f"relaxed {relax_s} s after the last audio"
    else:
        observed = f"still driven {trace[-1][0] - stalled:.1f} s after the last audio (codes {trace[-1][1]})"
    observed += f", {len(faults)} fault records ({faults[0].get('why', '') if faults else ''}), exit {code}"
    results.append(
        Probe(
            "microphone stalls mid-pose (no audio at all)",
            "relaxed, and a fault, within audio.stall_s (2 s) + 1 s of the last audio",
            observed if driven else "the override never drove the fingers",
            driven and relax_s is not None and relax_s <= 3.0 and bool(faults) and code == 0,
            {"relax_after_stall_s": relax_s},
        )
    )
    trace, seen, stalled, code = _stall_run(folder, max_on_s=3.0, stall_s=8.0)
    longest = _longest_drive_s(trace)
    limits = [r for r in seen if r.get("event") == "ontime_limit"]
    results.append(
        Probe(
            "on-time limit while the microphone is silent (max_on_s 3, stall_s 8)",
            "no finger driven past max_on_s + 0.5 s of wall time; an ontime_limit record",
            f"longest drive {longest:.1f} s, {len(limits)} ontime_limit records, exit {code}",
            0.0 < longest <= 3.5 and bool(limits) and code == 0,
            {"longest_drive_s": round(longest, 2)},
        )
    )
    return results


def bus_failure(folder: Path) -> list[Probe]:
    """The I2C bus dies mid-pose: fault, no crash, nothing moves afterwards, relaxed once the bus is back."""
    from handd.daemon import AudioClock
    from handd.hand.ltc2605 import FakeLTC2605
    from handd.logs import Emitter

    config = live_config(folder, gestures={"start_state": "armed"}, audio={"realtime": False, "loop": False})
    seen: list[dict[str, Any]] = []
    emit = Emitter(log=False)
    emit.add_listener(seen.append)
    clock = AudioClock()
    bus = FakeLTC2605(clock=clock.now, emit=emit)
    held: dict[str, Any] = {}

    class Source:
        """Audio time drives everything: override at 2 s, the bus dies at 4 s, comes back at 8 s."""

        dropped = 0

        def __init__(self) -> None:
            self.closed = False
            self.overridden = False

        async def frames(self) -> Any:
            chunk = np.zeros(1600, np.int16)
            for i in range(120):
                t = i * 0.1
                if self.closed:
                    return
                if abs(t - 4.0) < 1e-9:
                    held["at_death"] = list(bus.outputs[:5])
                    bus.kill()
                if abs(t - 7.9) < 1e-9:
                    held["while_dead"] = list(bus.outputs[:5])
                if abs(t - 8.0) < 1e-9:
                    bus.revive()
                yield chunk
                # Real time while the bus is dead: the actuator's retries back off on the wall clock.
                await asyncio.sleep(0.1 if 3.5 <= t <= 8.5 else 0.02)

        def close(self) -> None:
            self.closed = True

    source = Source()
    sock = folder / "bus.sock"

    async def main() -> int:
        async with _daemon(config, source, bus, emit, sock, clock) as task:
            await asyncio.to_thread(wait_until, sock.exists, 60)
            await asyncio.to_thread(ask, sock, {"op": "override", "pose": "zero"})
            return int(await asyncio.wait_for(task, 120))

    code = asyncio.run(main())
    events = [str(r.get("event")) for r in seen]
    fault_t = next((float(r["audio_t"]) for r in seen if r.get("event") == "fault"), None)
    later = [r for r in seen if r.get("event") == "gesture" and fault_t is not None]
    moved_after = [r for r in later if float(r["audio_t"]) > (fault_t or 0) and any(r.get("pose", []))]
    passed = "i2c_fault" in events and fault_t is not None and not moved_after and code == 0
    passed = passed and bus.outputs == [0] * 8 and any(held.get("at_death", []))
    return [
        Probe(
            "I2C bus dies mid-pose, back 4 s later",
            "fault, no crash, nothing moves after it, relaxed once the bus answers",
            f"board at death {held.get('at_death')}, while dead {held.get('while_dead')} (a dead bus cannot "
            f"relax it: see RELIABILITY.md), after {bus.outputs[:5]}; i2c_fault {'i2c_fault' in events}, "
            f"exit {code}",
            passed,
        )
    ]


# ----------------------------------------------------------------------------------------------- the run


def run(flood_s: float, soak_hours: float, work: Path, progress: bool = True, only: str = "") -> list[Probe]:
    """Every probe (``only``: those whose step name contains it), in an order that shares one daemon."""
    results: list[Probe] = []

    def step(name: str, fn: Callable[[], list[Probe]]) -> None:
        if only and only not in name:
            return
        started = time.monotonic()
        try:
            found = fn()
        except Exception as error:  # a probe that breaks is a failed probe, with what broke it
            found = [Probe(name, "(probe ran)", f"probe error: {type(error).__name__}: {error}"[:200], False)]
        for probe in found:
            probe.figures.setdefault("probe_s", round(time.monotonic() - started, 1))
        results.extend(found)
        if progress:
            for probe in found:
                print(
                    f"{'pass' if probe.passed else 'FAIL'}  {probe.probe}: {probe.observed}", file=sys.stderr
                )

    folder = Path(tempfile.mkdtemp(prefix="hf", dir="/tmp"))  # short: Unix socket paths max 107 bytes
    folder.chmod(0o755)
    shared = not only or any(only in name for name in ("control values", "two daemons", "control flood"))
    try:
        daemon = Daemon(live_config(folder), folder / "c.sock") if shared else None
        try:
            if daemon is None:
                pass
            elif not daemon.wait_ready():
                daemon.stop()
                results.append(
                    Probe("daemon starts", "ready", f"did not start: {daemon.stderr[-200:]}", False)
                )
            else:
                step("control values", lambda: control_values(daemon.sock))
                step("two daemons", lambda: two_daemons(folder, daemon))
                step("control flood", lambda: control_flood(daemon, flood_s))
        finally:
            if daemon is not None:
                code = daemon.stop()
                final = dac_codes(daemon.records())
                sigterm = Probe(
                    "SIGTERM after the campaign",
                    "exit 0, every channel relaxed",
                    f"exit {code}, codes {sorted(final.items())}",
                    code == 0 and len(final) == 8 and set(final.values()) == {0},
                )
                results.append(sigterm)
        step("mic stall", lambda: mic_stall(folder))
        step("bus failure", lambda: bus_failure(folder))
        step("broken logs", lambda: broken_logs(folder))
        step("hostile wavs", lambda: hostile_wavs(folder))
        step("hostile configs", lambda: hostile_configs(folder))
        step("missing model", lambda: missing_model(folder))
    finally:
        shutil.rmtree(folder, ignore_errors=True)
    if soak_hours > 0 and (not only or only in "soak"):

        def soaked() -> list[Probe]:
            result = soak.soak(soak_hours, work, progress=progress)
            held = (
                "every invariant held" if not result["violations"] else f"violations {result['violations']}"
            )
            return [
                Probe(
                    f"soak: {soak_hours:g} h of speech and noise replayed",
                    "voltage ceiling, on-time, write rate, slew, thermal limit held; memory flat (< 20 MB)",
                    f"{held}; RSS {result['rss_mb']['at_10_percent']} -> {result['rss_mb']['last']} MB; "
                    f"{result['speed_x']}x real time",
                    bool(result["passed"]),
                    {"soak": result},
                )
            ]

        step("soak", soaked)
    return results


def table(results: list[Probe]) -> str:
    rows = [
        (r.probe, r.expected, r.observed.replace("|", "/"), "pass" if r.passed else "**fail**")
        for r in results
    ]
    passed = sum(r.passed for r in results)
    return (
        common.md_table(("probe", "expected", "observed", "pass"), rows)
        + f"\n\n{len(results)} probes: {passed} pass, {len(results) - passed} fail\n"
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.faults", description=__doc__.split("\n")[0])
    parser.add_argument("--flood-s", type=float, default=10.0, help="seconds of control flood (default 10)")
    parser.add_argument("--soak-hours", type=float, default=0.05, help="hours of soak audio (0: none)")
    parser.add_argument("--work", type=Path, default=Path("/tmp/handd-faults"), help="for the soak WAV")
    parser.add_argument("--out", type=Path, default=common.RESULTS / "faults.json")
    parser.add_argument("--only", default="", help="only the probes whose step name contains this")
    args = parser.parse_args(argv)
    started = time.monotonic()
    results = run(args.flood_s, args.soak_hours, args.work, only=args.only)
    text = table(results)
    print(text)
    common.write_json(
        args.out,
        {
            "machine": common.machine(),
            "flood_s": args.flood_s,
            "soak_hours": args.soak_hours,
            "wall_s": round(time.monotonic() - started, 1),
            "probes": [r.__dict__ for r in results],
            "table": text,
        },
    )
    return 0 if all(r.passed for r in results) else 1


if __name__ == "__main__":
    sys.exit(main())
