"""`handd eval stream --thresholds`: one replay re-decided at several thresholds is, threshold by threshold,
the replay at that threshold (second looks, refractory time and all), on a short stream of the fixture clips
over a babble of them; and what it refuses rather than give figures it cannot stand behind."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml
from daemon_helpers import MODEL
from hypothesis import given, settings
from hypothesis import strategies as st

from handd.config import Config
from handd.learn import data, stream_eval
from handd.listen import wavfile
from handd.listen.classifier import LABELS
from handd.listen.decision import Decider, DecisionSettings

FIXTURES = Path(__file__).resolve().parent / "data"
SAME = ("recall", "recall_per_word", "substitutions", "unknown_accepted", "triggers_in_noise",
        "false_movements", "false_movements_per_hour", "windows")  # fmt: skip


def _fixture_clips() -> list[data.Clip]:
    """The labelled fixtures (``two_fsdd_2.wav``: "two" from FSDD), each take its own speaker."""
    clips = []
    for path in sorted(FIXTURES.glob("*.wav")):
        label, *source = path.stem.split("_")
        if label in LABELS:
            clips.append(data.Clip(path, label, label, source[0], path.stem, "test"))
    return clips


def _babble(folder: Path, clips: list[data.Clip]) -> list[Path]:
    """A bed of the same words said over one another: windows on noise, near misses, wrong words."""
    rng = np.random.default_rng(0)
    bed = rng.standard_normal(20 * 16000) * 200
    for _ in range(40):
        word = wavfile.read(clips[int(rng.integers(len(clips)))].path)
        at = int(rng.integers(0, bed.size - word.size))
        bed[at : at + word.size] += word * rng.uniform(0.3, 1.0)
    path = folder / "babble.wav"
    wavfile.write(path, bed)
    return [path]


def _config(threshold: float) -> Config:
    base = Config()
    return dataclasses.replace(
        base,
        model=dataclasses.replace(base.model, path=str(MODEL)),
        trigger=dataclasses.replace(base.trigger, second_look_s=0.3),
        decision=dataclasses.replace(base.decision, threshold=threshold, second_look_from=0.3),
    )


def _records(folder: Path) -> list[dict[str, Any]]:
    return [json.loads(line) for line in (folder / "records.jsonl").read_text().splitlines()]


def test_one_replay_re_decided_at_a_threshold_is_the_replay_at_that_threshold(tmp_path: Path) -> None:
    clips = _fixture_clips()
    noise = _babble(tmp_path, clips)
    spec = stream_eval.StreamSpec(minutes=2.0, seed=1, snr_db=(10.0, 30.0))
    metrics = stream_eval.evaluate(_config(0.7), clips, noise, spec, tmp_path / "curve", [0.9, 0.5, 0.2])
    curve = {point["threshold"]: point for point in metrics["thresholds"]}
    assert list(curve) == [0.2, 0.5, 0.7, 0.9], "in order, the config's own threshold included"
    assert {k: metrics[k] for k in SAME} == {k: curve[0.7][k] for k in SAME}, "the headline is the config's"
    assert curve[0.5]["recall"] > curve[0.9]["recall"] and curve[0.5]["false_movements"] > 0
    assert curve[0.2]["second_looks"], "below second_look_from (0.3) a window with unknown on top looks again"
    heard_late = 0
    for threshold, point in curve.items():
        real = stream_eval.evaluate(_config(threshold), clips, noise, spec, tmp_path / f"at-{threshold}")
        assert {k: point[k] for k in SAME} == {k: real[k] for k in SAME}, threshold
        windows = [r for r in _records(tmp_path / f"at-{threshold}") if r.get("event") == "utterance"]
        assert point["second_looks"] == sum(bool(w.get("second_look")) for w in windows), threshold
        heard_late += sum(bool(w.get("second_look") and w.get("word")) for w in windows)
    assert heard_late, "some word was accepted on its second look"
    assert metrics["recorded_at_threshold"] == 1.0 and metrics["decision"]["threshold"] == 0.7
    recorded = [r for r in _records(tmp_path / "curve") if r.get("event") == "utterance"]
    assert sum(bool(r.get("second_look")) for r in recorded) > curve[0.9]["second_looks"], (
        "records.jsonl is the replay at 1.0: more second looks than any threshold asks for"
    )
    table = stream_eval.curve_markdown(metrics)
    assert table.count("\n") == 5 and "\n| 0.7 (config) | " in table


def test_without_thresholds_nothing_is_re_decided(tmp_path: Path) -> None:
    clips = _fixture_clips()
    spec = stream_eval.StreamSpec(minutes=0.5, seed=1)
    metrics = stream_eval.evaluate(_config(0.7), clips, _babble(tmp_path, clips), spec, tmp_path / "run")
    assert "thresholds" not in metrics and "recorded_at_threshold" not in metrics
    commands = [r for r in _records(tmp_path / "run") if r.get("event") == "command"]
    assert commands and metrics["recall"], "replayed at the config's threshold, which accepts words"


@pytest.mark.parametrize(
    ("decision", "thresholds", "says"),
    [
        ({"second_look_from": 0.5}, [-0.1, 0.4, 0.8], "-0.1 outside [0, 1)"),
        ({"second_look_from": 0.5}, [1.0], "1 outside [0, 1)"),
        ({"second_look_from": None}, [float("nan")], "nan outside [0, 1)"),
        ({"threshold": 1.0}, [0.8], "1 outside [0, 1) (decision.threshold is always in the curve)"),
        ({"word_thresholds": {"off": 0.5}}, [0.8], "cannot keep decision.word_thresholds {'off': 0.5}"),
        ({"owner_only": True}, [0.8], "without the voice, and owner_only is on"),
    ],
)
def test_a_curve_that_would_not_be_exact_is_refused(
    decision: dict[str, Any], thresholds: list[float], says: str
) -> None:
    settings = DecisionSettings(**decision)
    assert says in (stream_eval.curve_refusal(settings, thresholds) or "")
    config = dataclasses.replace(_config(0.7), decision=settings)
    with pytest.raises(ValueError, match="--thresholds"):
        stream_eval.evaluate(config, [], [], stream_eval.StreamSpec(), Path("unused"), thresholds)


def test_a_threshold_below_second_look_from_is_not_refused() -> None:
    assert stream_eval.curve_refusal(DecisionSettings(second_look_from=0.5), [0.0, 0.2, 0.49]) is None


@settings(max_examples=300, deadline=None)
@given(
    weights=st.lists(st.floats(0.0, 1.0), min_size=len(LABELS), max_size=len(LABELS)),
    threshold=st.floats(0.0, 0.999),
    second_look_from=st.floats(0.0, 1.0),
    margin=st.sampled_from([0.0, 0.1, 0.3]),
)
def test_every_second_look_a_threshold_asks_for_the_recording_at_1_asks_for_too(
    weights: list[float], threshold: float, second_look_from: float, margin: float
) -> None:
    """Why the curve is exact at any threshold below 1, ``second_look_from`` or not: below it a window
    rejected under its threshold asks for no second look, but one rejected as ``unknown`` or for the margin
    with its best command at ``second_look_from`` still does, and so does the replay at 1.0."""
    total = sum(weights) or 1.0
    scores = {label: round(w / total, 4) for label, w in zip(LABELS, weights, strict=True)}
    looks: list[bool] = []
    for at in (threshold, stream_eval.RECORDING_THRESHOLD):
        decider = Decider(DecisionSettings(threshold=at, second_look_from=second_look_from, margin=margin))
        decider.decide(scores, 1.0)
        looks.append(decider.wants_second_look(scores))
    assert looks[1] or not looks[0], scores


def test_an_enrollment_is_refused_only_when_its_file_exists(tmp_path: Path) -> None:
    enrollment = tmp_path / "enrollment.json"
    missing = DecisionSettings(enrollment=str(enrollment))  # no file: no enrollment, as in the daemon
    assert stream_eval.curve_refusal(missing, [0.8]) is None
    enrollment.write_text("{}")
    assert "enrollment.json exists" in (stream_eval.curve_refusal(missing, [0.8]) or "")
    assert stream_eval.curve_thresholds(missing, []) == [], "no --thresholds: no curve"
    assert stream_eval.curve_refusal(DecisionSettings(owner_only=True), []) is None, "and nothing refused"


def test_main_refuses_in_one_line_before_reading_the_clips(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    config = tmp_path / "handd.yaml"
    config.write_text(yaml.safe_dump({"decision": {"threshold": 0.85, "word_thresholds": {"zero": 0.9}}}))
    status = stream_eval.main(tmp_path / "no-such-folder", config, 1.0, "val", 0, tmp_path / "out",
                              thresholds=[0.8])  # fmt: skip
    err = capsys.readouterr().err
    assert status == 2 and err.count("\n") == 1 and err.startswith("handd eval stream: --thresholds")
    assert not (tmp_path / "out").exists()


def test_the_thresholds_flag_reaches_main(monkeypatch: pytest.MonkeyPatch) -> None:
    from handd import cli

    seen: list[dict[str, Any]] = []
    monkeypatch.setattr(stream_eval, "main", lambda *args, **kwargs: seen.append(kwargs) or 0)
    assert cli.main(["eval", "stream", "speech", "--thresholds", "0.8", "0.85", "0.9"]) == 0
    assert seen[-1]["thresholds"] == [0.8, 0.85, 0.9]
    assert cli.main(["eval", "stream", "speech"]) == 0
    assert not seen[-1]["thresholds"]
    with pytest.raises(SystemExit):
        cli.main(["eval", "stream", "speech", "--thresholds", "high"])


def test_a_second_look_the_recording_does_not_hold_is_counted_not_invented() -> None:
    """A window rejected at 0.9 with its best command at 0.8 asks for its second look: re-decided from
    records that hold it, that look decides; from records that do not, it is counted as missing (the row
    is then not exact, and `main` says so) and nothing is accepted in its place."""
    from handd.hand.gestures import GestureSettings

    first = {"event": "utterance", "speech_start_t": 1.0, "speech_end_t": 1.4, "audio_t": 1.5,
             "scores": {**dict.fromkeys(LABELS, 0.0), "one": 0.8, "unknown": 0.2}}  # fmt: skip
    second = {**first, "audio_t": 1.8, "second_look": True,
              "scores": {**dict.fromkeys(LABELS, 0.0), "one": 0.95, "unknown": 0.05}}  # fmt: skip
    decision = DecisionSettings(threshold=0.9, second_look_from=0.5)
    gestures = GestureSettings(start_state="armed", off_disarms=False)
    records, looks, missing = stream_eval.redecide([first, second], decision, gestures)
    assert (looks, missing) == (1, 0)
    assert [(r["event"], r.get("word")) for r in records if r["event"] == "command"] == [("command", "one")]
    records, looks, missing = stream_eval.redecide([first], decision, gestures)
    assert (looks, missing) == (0, 1)
    assert not [r for r in records if r["event"] in ("command", "gesture")]
