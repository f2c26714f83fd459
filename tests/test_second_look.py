"""The daemon's second look (`trigger.second_look_s`, `decision.second_look_from`) end to end: `handd replay`
of the demo recording with the test model, at a threshold high enough that some of its words are rejected
for their confidence and looked at again."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from daemon_helpers import DEMO_WAV, records, replay, write_config

THRESHOLD, LOOK_FROM, LOOK_S = 0.99, 0.3, 0.3


def _utterances(folder: Path, look_s: float) -> list[dict[str, Any]]:
    folder.mkdir()
    config = write_config(
        folder,
        trigger={"second_look_s": look_s},
        decision={"threshold": THRESHOLD, "second_look_from": LOOK_FROM},
    )
    done = replay(DEMO_WAV, config)
    assert done.returncode == 0, done.stderr
    return [r for r in records(done.stdout) if r.get("event") == "utterance"]


def test_a_near_miss_is_classified_once_more_on_later_audio(tmp_path: Path) -> None:
    looked = _utterances(tmp_path / "on", LOOK_S)
    plain = _utterances(tmp_path / "off", 0.0)
    assert not any(r.get("second_look") for r in plain)
    firsts = [r for r in looked if not r.get("second_look")]
    seconds = [r for r in looked if r.get("second_look")]
    # The first windows are the daemon's windows without the second look, decided the same way.
    assert [(r["speech_start_t"], r["label"], r.get("word")) for r in firsts] == [
        (r["speech_start_t"], r["label"], r.get("word")) for r in plain
    ]
    assert seconds
    for second in seconds:
        first = [r for r in firsts if r["speech_start_t"] == second["speech_start_t"]]
        assert len(first) == 1  # one second look per utterance, after its own first window
        assert first[0]["rejected"] == "below_threshold" and LOOK_FROM <= first[0]["confidence"] < THRESHOLD
        assert abs(second["window_end_t"] - (second["speech_end_t"] + LOOK_S)) < 0.11
        assert second["audio_t"] > first[0]["audio_t"]
    # No second look after an accepted window, nor after one far below the threshold.
    looked_at = {r["speech_start_t"] for r in seconds}
    for first in firsts:
        if first.get("word") or first["confidence"] < LOOK_FROM:
            assert first["speech_start_t"] not in looked_at
    # A word heard only on its second look moves the hand like any other.
    heard_late = [r for r in seconds if r.get("word")]
    assert heard_late and all(r.get("gesture") for r in heard_late)
    assert len([r for r in looked if r.get("word")]) == len([r for r in plain if r.get("word")]) + len(
        heard_late
    )
