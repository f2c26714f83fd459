"""Owner-only without a usable voice profile fails closed (issue 15): through the control socket.

`handd run` with ``decision.owner_only: true`` and no enrollment, on a recorded "two" then "three" paced in
real time. The daemon says once why owner-only cannot judge; `handctl owner-only on` is refused with that
reason; the "two" is rejected with a record saying why (no command, the hand does not move); after
`handctl owner-only off` (a deliberate act) the "three" is a command again.

The other-voice bar (owner-only off, `decision.other_voice_threshold`), through the real pipeline
(`handd replay`) with an enrollment of felix made by `handd enroll` (tests/data/*_felix_3.wav): another
speaker's "one" and "four" at 0.93-0.98 are rejected (``other_voice``) with the voice match in the record,
another speaker's "five" at 1.0 passes without the speaker encoder, felix's own "one" passes; without the
speaker encoder every word under the bar is rejected (``voice_unverified``).
"""

from __future__ import annotations

import dataclasses
import json
import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from daemon_helpers import HANDD, MODEL, env, records, replay, write_config

from handd.errors import ControlError
from handd.listen import wavfile
from handd.listen.decision import DecisionSettings
from handd.listen.enroll_session import EnrollSettings
from handd.listen.enrollment import fit
from handd.listen.wearer import Wearer
from handd.ops.ctl import format_enrollment

DATA = Path(__file__).parent / "data"
LEAD_S = 3.0
GAP_S = 6.0


def handctl(socket_path: Path, *args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "handd.ops.ctl", "--socket", str(socket_path), "--timeout", "30", *args],
        capture_output=True,
        text=True,
        timeout=60,
        env=env(),
    )


def status(socket_path: Path) -> dict[str, Any]:
    result = handctl(socket_path, "status", "--json")
    assert result.returncode == 0, result.stderr
    reply: dict[str, Any] = json.loads(result.stdout)
    return reply


def wait_for(what: Callable[[], bool], timeout_s: float, process: subprocess.Popen[str]) -> None:
    deadline = time.monotonic() + timeout_s
    while not what():
        assert process.poll() is None, process.communicate()[1][-3000:]
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.1)


@pytest.mark.slow
def test_owner_only_without_a_voice_profile_rejects_every_command() -> None:
    folder = Path(tempfile.mkdtemp(prefix="ho", dir="/tmp"))
    try:
        two, three = (wavfile.read(DATA / f"{w}_felix_3.wav") for w in ("two", "three"))
        silence = np.zeros(int(GAP_S * 16000))
        wav = folder / "two-then-three.wav"
        wavfile.write(
            wav, np.concatenate([np.zeros(int(LEAD_S * 16000)), two, silence, three, np.zeros(30 * 16000)])
        )
        config = write_config(
            folder, wav=wav, audio={"realtime": True}, decision={"owner_only": True, "enrollment": ""}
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
            wait_for(socket_path.exists, 60, process)
            refused = handctl(socket_path, "owner-only", "on")
            assert refused.returncode == 1
            assert "voice profile" in refused.stderr and "rejects every command" in refused.stderr
            enrollment = status(socket_path)["enrollment"]
            assert enrollment["owner_only"].startswith("on, rejecting every command")
            assert enrollment["other_voice_threshold"] is None  # no enrollment: no other-voice bar
            assert enrollment["other_voice"] == "off (no enrollment with a voice profile)"

            wait_for(lambda: status(socket_path)["counters"]["utterances"] >= 1, 30, process)
            time.sleep(1.5)  # any further window of the same "two"
            assert status(socket_path)["last_command"] is None
            off = handctl(socket_path, "owner-only", "off")
            assert off.returncode == 0 and "owner-only: off" in off.stdout
            wait_for(lambda: (status(socket_path)["last_command"] or {}).get("word") == "three", 30, process)
            process.terminate()
            stdout, _ = process.communicate(timeout=30)
        finally:
            if process.poll() is None:
                process.kill()
                process.wait()
        recs = records(stdout)
        closed = [r for r in recs if r.get("event") == "owner_only_unavailable"]
        assert len(closed) == 1 and "decision.enrollment" in closed[0]["why"]
        assert [r["word"] for r in recs if r.get("event") == "command"] == ["three"]
        unverified = [r for r in recs if r.get("event") == "owner_unverified"]
        assert unverified and {r["word"] for r in unverified} == {"two"}
        assert any(
            r.get("event") == "utterance"
            and r.get("rejected") == "no_voice_profile"
            and r["heard_word"] == "two"
            for r in recs
        )
    finally:
        shutil.rmtree(folder, ignore_errors=True)


SPEAKERS = ("one_sc2gap_1", "five_sc2gap_1", "one_felix_3", "four_fsdd_2")
"""Another speaker's "one" (0.98 here), another's "five" (1.0), the wearer's "one" (0.996), another's
"four" (0.93): adapted confidences with the felix enrollment and the kws model."""


@pytest.fixture(scope="module")
def felix(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """felix's enrollment (`handd enroll`, the daemon tests' model) and a recording of `SPEAKERS`."""
    folder = tmp_path_factory.mktemp("felix")
    out = folder / "enrollment.json"
    takes = [str(p) for p in sorted(DATA.glob("*_felix_3.wav"))]
    result = subprocess.run(
        [*HANDD, "enroll", *takes, "--out", str(out), "--model", str(MODEL)],
        capture_output=True,
        text=True,
        timeout=300,
        env=env(),
    )
    assert result.returncode == 0, result.stderr
    gap = np.zeros(int(2.5 * 16000))
    parts = [gap]
    for name in SPEAKERS:
        parts += [wavfile.read(DATA / f"{name}.wav"), gap]
    wav = folder / "voices.wav"
    wavfile.write(wav, np.concatenate(parts))
    return out, wav


def outcomes(recs: list[dict[str, Any]]) -> list[tuple[str, str | None]]:
    """Each utterance that heard a command: (the word heard, why it was rejected or None)."""
    return [
        (r.get("word") or r.get("heard_word"), r.get("rejected"))
        for r in recs
        if r.get("event") == "utterance" and (r.get("word") or r.get("heard_word"))
    ]


@pytest.mark.slow
def test_another_voice_needs_the_bar_and_the_wearers_does_not(
    felix: tuple[Path, Path], tmp_path: Path
) -> None:
    enrollment, wav = felix
    config = write_config(tmp_path, wav=wav, decision={"enrollment": str(enrollment)})
    result = replay(wav, config)
    assert result.returncode == 0, result.stderr[-2000:]
    recs = records(result.stdout)
    assert outcomes(recs) == [("one", "other_voice"), ("five", None), ("one", None), ("four", "other_voice")]
    assert [r["word"] for r in recs if r.get("event") == "command"] == ["five", "one"]
    refused = [r for r in recs if r.get("event") == "other_voice"]
    assert [r["word"] for r in refused] == ["one", "four"]
    for record in refused:
        assert record["voice_match"] < record["voice_threshold"] and record["required"] == 0.99
        assert 0.7 <= record["confidence"] < 0.99
    rejected = [r for r in recs if r.get("event") == "utterance" and r.get("rejected") == "other_voice"]
    assert [r["voice_match"] for r in rejected] == [r["voice_match"] for r in refused]
    accepted = [r for r in recs if r.get("event") == "utterance" and r.get("word")]
    assert all("voice_match" not in r for r in accepted)  # at or above 0.99: the encoder is not run

    strict = write_config(
        tmp_path, wav=wav, decision={"enrollment": str(enrollment), "other_voice_threshold": 0.999}
    )
    recs = records(replay(wav, strict).stdout)
    assert outcomes(recs) == [("one", "other_voice"), ("five", None), ("one", None), ("four", "other_voice")]
    wearer = [r for r in recs if r.get("event") == "utterance" and r.get("word") == "one"]
    assert wearer and wearer[0]["adapted_confidence"] < 0.999  # under the bar: its voice was measured
    assert wearer[0]["voice_match"] >= refused[0]["voice_threshold"]  # and it is the wearer's

    off = write_config(
        tmp_path, wav=wav, decision={"enrollment": str(enrollment), "other_voice_threshold": None}
    )
    recs = records(replay(wav, off).stdout)
    assert outcomes(recs) == [("one", None), ("five", None), ("one", None), ("four", None)]  # as before
    assert not any("voice_match" in r for r in recs if r.get("event") == "utterance")


@pytest.mark.slow
def test_without_the_speaker_encoder_a_word_under_the_bar_is_rejected(
    felix: tuple[Path, Path], tmp_path: Path
) -> None:
    enrollment, wav = felix
    config = write_config(
        tmp_path,
        wav=wav,
        decision={"enrollment": str(enrollment)},
        model={"speaker_path": str(tmp_path / "no-such-encoder.tflite")},
    )
    result = replay(wav, config)
    assert result.returncode == 0, result.stderr[-2000:]
    recs = records(result.stdout)
    said = [r for r in recs if r.get("event") == "other_voice_unverified"]
    assert len(said) == 1 and "not loaded" in said[0]["why"]
    assert outcomes(recs) == [
        ("one", "voice_unverified"),
        ("five", None),
        ("one", None),
        ("four", "voice_unverified"),
    ]
    unverified = [r for r in recs if r.get("event") == "voice_unverified"]
    assert [r["word"] for r in unverified] == ["one", "four"]
    assert all(r["required"] == 0.99 and "not loaded" in r["why"] for r in unverified)


class NoModel:
    """Just enough of a `Classifier` for `Wearer.status`."""

    has_embedding = False
    labels = ("zero", "one", "two", "three", "four", "five", "on", "off", "unknown")


def test_the_status_says_whether_the_bar_is_in_force() -> None:
    rng = np.random.default_rng(0)
    with_voice = fit(
        {"two": list(rng.normal(size=(3, 8)).astype(np.float32))},
        labels=NoModel.labels,
        model_sha256="f" * 64,
        voice_windows=list(rng.normal(size=(6, 8)).astype(np.float32)),
        voice_encoder="model",
    )
    without_voice = fit(
        {"two": list(rng.normal(size=(3, 8)).astype(np.float32))},
        labels=NoModel.labels,
        model_sha256="f" * 64,
    )

    def wearer(**decision: Any) -> Wearer:
        settings = DecisionSettings(enrollment="/nonexistent/e.json", **decision)
        return Wearer(settings, EnrollSettings(), NoModel(), lambda record: None)  # type: ignore[arg-type]

    on = wearer()
    on.active = with_voice
    assert on.other_voice_on and on.status()["other_voice_threshold"] == 0.99
    assert on.status()["other_voice"] == "on: 0.99 for voices not the wearer's"
    assert "other voices on: 0.99" in format_enrollment(on.status())
    on.owner_only = True
    assert (
        on.status()["other_voice_threshold"] is None
        and on.status()["other_voice"] == "off (owner-only is on)"
    )
    none = wearer()
    assert none.status()["other_voice"] == "off (no enrollment with a voice profile)"
    none.active = without_voice
    assert none.status()["other_voice_threshold"] is None
    unset = wearer(other_voice_threshold=None)
    unset.active = with_voice
    assert unset.status()["other_voice"] == "off (decision.other_voice_threshold)"
    assert unset.status()["other_voice_threshold"] is None
    blind = wearer()
    blind.active = dataclasses.replace(
        with_voice,
        voice=dataclasses.replace(with_voice.voice, encoder="ge2e:x"),  # type: ignore[arg-type]
    )
    assert blind.status()["other_voice"].startswith("on: 0.99 for every voice, none can be measured")
    assert blind.status()["other_voice_threshold"] == 0.99


def test_owner_only_without_an_enrollment_file_says_what_comes_first() -> None:
    seen: list[dict[str, Any]] = []
    unconfigured = Wearer(DecisionSettings(), EnrollSettings(), NoModel(), seen.append)  # type: ignore[arg-type]
    with pytest.raises(ControlError) as refused:
        unconfigured.set_owner_only(True)
    assert str(refused.value) == (
        "owner-only needs an active enrollment with a voice profile, and no enrollment is configured "
        "(decision.enrollment): set decision.enrollment, restart handd, then handctl enroll"
    )  # was: '... a voice profile (no enrollment is configured (decision.enrollment)): handctl enroll'
    unconfigured.reset()
    assert seen[-1] == {"event": "enrollment_reset", "file": None, "removed": False}  # was: "file": "None"
