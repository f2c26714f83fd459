"""`handd eval stream` scoring: hits, substitutions, accepted unknowns, noise triggers, false movements,
latency, and the 95 % intervals that say how much a short stream can show."""

from __future__ import annotations

import pytest

from handd.learn import stream_eval
from handd.learn.stream_eval import Utterance


def utterance(label: str, start: float, end: float) -> Utterance:
    return Utterance(label, label, f"{label}.wav", "s1", start, start, end, end + 0.05, 20.0)


def command(word: str, t: float) -> dict[str, object]:
    return {"event": "command", "word": word, "audio_t": t}


def gesture(word: str, t: float) -> dict[str, object]:
    return {"event": "gesture", "word": word, "audio_t": t}


def test_score_counts_each_outcome_once() -> None:
    said = [
        utterance("two", 1.0, 1.4),  # heard right, moves
        utterance("four", 5.0, 5.4),  # heard as "five": substitution and a false movement
        utterance("unknown", 9.0, 9.4),  # accepted as "one": a false movement
        utterance("on", 13.0, 13.3),  # missed
    ]
    records = [
        command("two", 1.5), gesture("two", 1.5),
        command("five", 5.5), gesture("five", 5.5),
        command("one", 9.5), gesture("one", 9.5),
        command("three", 20.0), gesture("three", 20.0),  # nothing was said: a trigger in noise
        {"event": "utterance", "audio_t": 1.5, "compute_ms": 2.0},
    ]  # fmt: skip
    metrics = stream_eval.score(said, records, duration_s=3600.0)
    assert metrics["command_utterances"] == 3 and metrics["other_utterances"] == 1
    assert metrics["recall"] == pytest.approx(1 / 3, abs=1e-4)
    assert metrics["recall_per_word"]["two"] == 1.0 and metrics["recall_per_word"]["on"] == 0.0
    assert (metrics["substitutions"], metrics["unknown_accepted"], metrics["triggers_in_noise"]) == (1, 1, 1)
    assert metrics["false_movements"] == 3 and metrics["false_movements_per_hour"] == 3.0
    assert metrics["latency_p50_ms"] == pytest.approx(102.0)  # 0.1 s after the speech end + 2 ms compute
    low, high = metrics["recall_ci95"]
    assert low < 1 / 3 < high


def test_wilson_interval_matches_the_textbook_values() -> None:
    # 97 of 120: the Wilson 95 % interval is 0.729 to 0.869.
    low, high = stream_eval._wilson(97, 120)  # type: ignore[misc]
    assert low == pytest.approx(0.729, abs=0.002) and high == pytest.approx(0.869, abs=0.002)
    assert stream_eval._wilson(0, 0) is None
    assert stream_eval._wilson(120, 120)[1] == pytest.approx(1.0)  # type: ignore[index]


def test_poisson_interval_shows_what_a_short_stream_cannot_rule_out() -> None:
    # No false movement in 10 minutes is still consistent with 22 per hour.
    low, high = stream_eval._poisson_interval(0)
    assert low == 0.0 and high == pytest.approx(3.689, abs=0.001)
    metrics = stream_eval.score([utterance("two", 1.0, 1.4)], [command("two", 1.5)], duration_s=600.0)
    assert metrics["false_movements_per_hour_ci95"] == [0.0, pytest.approx(22.13, abs=0.01)]
    low, high = stream_eval._poisson_interval(14)
    assert low == pytest.approx(7.65, abs=0.01) and high == pytest.approx(23.49, abs=0.01)


def test_markdown_shows_the_intervals() -> None:
    metrics = stream_eval.score([utterance("two", 1.0, 1.4)], [command("two", 1.5)], duration_s=600.0)
    metrics |= {"replay_speed_x": 100.0, "snr_db": [5.0, 30.0], "speakers": 1}
    text = stream_eval.markdown(metrics)
    assert "| command recall | 100.0 % (95 % interval 20.6 % to 100.0 %) |" in text
    assert "| false movements per hour | 0.0 (95 % interval 0.0 to 22.13) |" in text
