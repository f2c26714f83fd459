"""Guided enrollment (issue 15): the session's judgement of takes, and the whole flow end to end.

End to end: `handd run` on a recorded "wearer" (a WAV composed from the felix fixture takes, paced in real
time) and `handctl enroll` as the scripted client: prompts, a clipped take and another word asked again,
the free speech, the enrollment saved under the state directory and active in `handctl status`; the hand
relaxed and disarmed throughout (`arm` refused while enrolling).
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from daemon_helpers import HANDD, env, records, write_config

from handd.listen import enroll_store, wavfile
from handd.listen.enroll_session import EnrollSettings, GuidedSession

DATA = Path(__file__).parent / "data"
LABELS = ("zero", "one", "two", "three", "four", "five", "on", "off", "unknown")


def scores_for(word: str, p: float = 0.9) -> np.ndarray:
    scores = np.full(len(LABELS), (1 - p) / (len(LABELS) - 1), np.float32)
    scores[LABELS.index(word)] = p
    return scores


def speech(level: float = 8000.0, clip: bool = False) -> np.ndarray:
    x = np.zeros(16000)
    x[4000:12000] = level * np.sin(np.arange(8000) * 0.2)
    return np.clip(x * (20 if clip else 1), -32768, 32767)


def feed(
    session: GuidedSession, samples: np.ndarray, heard: str, reason: str = "end"
) -> list[dict[str, Any]]:
    return session.window(samples, reason, 10.25, 10.75, 10.0, 11.0, scores_for(heard), np.ones(4), 11.0)


def test_a_session_judges_each_take_and_moves_on() -> None:
    settings = EnrollSettings(words=("one", "two"), takes=3, min_takes=3, free_speech_s=0.5)
    session = GuidedSession(settings, LABELS)
    first = session.begin(0.0)
    assert first[0]["event"] == "enroll_prompt" and first[0]["word"] == "one"
    verdicts = []
    for samples, heard, reason in [
        (speech(clip=True), "one", "end"),
        (speech(level=300), "one", "end"),
        (speech(), "one", "max_speech"),
        (speech(), "three", "end"),
        (speech(), "unknown", "end"),  # the model does not know the wearer's word: kept
        (speech(), "one", "end"),
        (speech(), "one", "end"),
    ]:
        take = feed(session, samples, heard, reason)[0]
        verdicts.append(take["reason"])
    assert verdicts == ["clipped", "too_quiet", "cut_off", "other_word", "ok", "ok", "ok"]
    assert session.word == "two" and session.taken("one") == 3
    for _ in range(3):
        feed(session, speech(), "two")
    assert session.phase == "free_speech"
    out = feed(session, speech(), "unknown")
    assert out[0]["event"] == "enroll_free_speech" and session.phase == "done"
    assert len(session.free_speech) == 1 and len(session.takes) == 6


def test_a_word_that_never_comes_is_skipped() -> None:
    settings = EnrollSettings(
        words=("one", "two"), takes=3, min_takes=3, attempts_per_take=1, free_speech_s=0
    )
    session = GuidedSession(settings, LABELS)
    session.begin(0.0)
    records_ = [r for _ in range(3) for r in feed(session, speech(clip=True), "one")]
    assert any(r["event"] == "enroll_skipped" and r["word"] == "one" for r in records_)
    assert session.word == "two" and session.skipped == ["one"]


# ------------------------------------------------------------------------------------------ end to end

LEAD_S = 6.0  # silence before the first take: time for the client to connect and start the session


def compose_wearer(path: Path) -> None:
    """The wearer's session as the microphone hears it, in the order the prompts come."""
    rng = np.random.default_rng(0)
    gap = np.zeros(int(0.9 * 16000))
    one, two = (wavfile.read(DATA / f"{w}_felix_3.wav") for w in ("one", "two"))
    three, other = wavfile.read(DATA / "three_felix_3.wav"), wavfile.read(DATA / "unknown_felix_3.wav")
    parts = [np.zeros(int(LEAD_S * 16000))]
    parts += [np.clip(one * 30, -32768, 32767), gap]  # clipped: asked again
    for gain in (1.0, 0.7, 1.3):
        parts += [one * gain, gap]
    parts += [three * 0.5, gap]  # another word while "two" is asked: asked again
    for gain in (1.0, 0.8, 1.2):
        parts += [two * gain, gap]
    parts += [other, gap, np.zeros(60 * 16000)]  # free speech, then quiet while the test looks
    audio = np.concatenate(parts) + rng.normal(scale=3.0, size=sum(len(p) for p in parts))
    wavfile.write(path, audio)


@pytest.fixture
def wearer_daemon() -> Iterator[tuple[subprocess.Popen[str], Path, Path]]:
    folder = Path(tempfile.mkdtemp(prefix="he", dir="/tmp"))
    wav = folder / "wearer.wav"
    compose_wearer(wav)
    state = folder / "state" / "enrollment.json"
    config = write_config(
        folder,
        wav=wav,
        audio={"realtime": True},
        decision={"enrollment": str(state)},
        enroll={"words": ["one", "two"], "takes": 3, "free_speech_s": 0.5},
    )
    socket_path = folder / "c.sock"
    process = subprocess.Popen(
        [*HANDD, "run", "--config", str(config), "--socket", str(socket_path)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env(),
    )
    try:
        deadline = time.monotonic() + 60
        while not socket_path.exists():
            assert process.poll() is None, process.communicate()[1][-3000:]
            assert time.monotonic() < deadline, "handd did not open its socket"
            time.sleep(0.05)
        yield process, socket_path, state
    finally:
        if process.poll() is None:
            process.kill()
            process.wait()
        shutil.rmtree(folder, ignore_errors=True)


def handctl(socket_path: Path, *args: str, timeout: float = 60) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "handd.ops.ctl", "--socket", str(socket_path), "--timeout", "30", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        env=env(),
    )


@pytest.mark.slow
def test_guided_enrollment_through_the_control_socket(
    wearer_daemon: tuple[subprocess.Popen[str], Path, Path],
) -> None:
    process, socket_path, state = wearer_daemon
    client = subprocess.Popen(
        [sys.executable, "-m", "handd.ops.ctl", "--socket", str(socket_path), "--timeout", "30", "enroll"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env(),
    )
    deadline = time.monotonic() + 30
    while "session" not in json.loads(handctl(socket_path, "enroll", "--status", "--json").stdout or "{}"):
        assert time.monotonic() < deadline and client.poll() is None, client.communicate()
        time.sleep(0.2)
    refused = handctl(socket_path, "arm")  # the hand stays disarmed while enrolling
    out, err = client.communicate(timeout=90)
    assert client.returncode == 0, out + err
    assert refused.returncode == 1 and "enrolling" in refused.stderr
    assert out.index('say "one"') < out.index('say "two"') < out.index("talk freely")
    assert "again: clipped" in out and "again: that sounded like another word" in out
    assert "enrollment saved to" in out

    status = json.loads(handctl(socket_path, "status", "--json").stdout)
    assert status["state"] == "disarmed" and status["pose"] == [0.0] * 5
    assert status["enrollment"]["active"] is True and status["enrollment"]["words"] == {"one": 3, "two": 3}
    summary = handctl(socket_path, "enroll", "--status")
    assert summary.returncode == 0 and "enrollment active" in summary.stdout and "one 3" in summary.stdout
    payload = enroll_store.load(state)
    assert payload["voice"]["windows"] >= 7  # six takes and the free speech

    owner = handctl(socket_path, "owner-only", "on")
    assert owner.returncode == 0 and "owner-only: on" in owner.stdout
    reset = handctl(socket_path, "enroll", "--reset")
    assert reset.returncode == 0 and not state.exists()
    assert json.loads(handctl(socket_path, "enroll", "--status", "--json").stdout)["active"] is False
    assert handctl(socket_path, "owner-only", "on").returncode == 1  # no enrollment: refused

    process.terminate()
    stdout, _ = process.communicate(timeout=30)
    recs = records(stdout)
    takes = [r for r in recs if r.get("event") == "enroll_take"]
    assert [r["reason"] for r in takes] == ["clipped", "ok", "ok", "ok", "other_word", "ok", "ok", "ok"]
    done = next(r["audio_t"] for r in recs if r.get("event") == "enroll_done")
    assert not [
        r for r in recs if r.get("event") == "command" and r["audio_t"] <= done
    ]  # takes: not commands
    assert all(not any(r["pose"]) for r in recs if r.get("event") == "gesture")
