"""The hand's two clocks and its audio stall fault (issue 13 item 2), on fake clocks: fast and exact."""

from __future__ import annotations

from typing import Any

import pytest

from handd.config import AudioConfig
from handd.errors import ConfigError
from handd.hand.actuator import Actuator
from handd.hand.controller import ChannelSettings, Controller, ControllerSettings
from handd.hand.facade import Hand
from handd.hand.gestures import GestureMachine, GestureSettings
from handd.hand.ltc2605 import FakeLTC2605
from handd.listen.capture import CaptureSettings
from handd.settings import build


class _Clock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def _hand(start_state: str = "armed", max_on_s: float = 120.0) -> tuple[Hand, _Clock, _Clock, list[Any]]:
    audio, safety = _Clock(), _Clock()
    seen: list[dict[str, Any]] = []
    channels = (ChannelSettings(name="A", finger="thumb", max_on_s=max_on_s, cooldown_s=10.0),)
    controller = Controller(ControllerSettings(channels=channels), emit=seen.append)
    actuator = Actuator(FakeLTC2605(), clock=safety)
    gestures = GestureMachine(GestureSettings(start_state=start_state))  # type: ignore[arg-type]
    hand = Hand(gestures, controller, actuator, audio, seen.append, safety_clock=safety)
    return hand, audio, safety, seen


def test_the_guards_advance_on_the_safety_clock_while_audio_time_stands_still() -> None:
    hand, audio, safety, seen = _hand(max_on_s=3.0)
    audio.t = 5.0
    hand.command("zero", 0.9, 5.0)
    for step in range(1, 81):  # 4 s of safety ticks at 50 ms; audio time stays at 5.0
        safety.t = step * 0.05
        hand.tick(safety.t)
    ontime = [r for r in seen if r["event"] == "ontime_limit"]
    assert len(ontime) == 1 and ontime[0]["on_s"] == pytest.approx(3.0, abs=0.06)
    assert ontime[0]["audio_t"] == pytest.approx(3.1, abs=0.11)  # the controller's time: the safety clock
    assert hand.controller.thermal()["A"] > 30.0  # it heated while it was driven


def test_a_stall_faults_and_relaxes_and_audio_clears_it_to_disarmed() -> None:
    hand, _, _, seen = _hand()
    hand.command("zero", 0.9, 1.0)
    assert hand.pose == (1.0,) * 5
    hand.audio_stalled(2.0)
    assert hand.gestures.state == "fault" and hand.pose == (0.0,) * 5
    assert hand.status()["fault_reason"].startswith("audio stall") and hand.status()["audio"]["stalled"]
    hand.audio_stalled(2.05)  # every tick while it lasts: no second fault record
    assert [r["event"] for r in seen].count("fault") == 1
    hand.audio_resumed()
    assert hand.gestures.state == "disarmed" and hand.pose == (0.0,) * 5  # re-arming is the wearer's
    assert seen[-1]["event"] == "audio_resumed" and seen[-1]["fault_cleared"]
    assert not hand.status()["audio"]["stalled"]


def test_a_stop_during_a_stall_stays_latched_when_audio_returns() -> None:
    hand, *_ = _hand()
    hand.audio_stalled(2.0)
    hand.request("stop", {})
    hand.audio_resumed()
    assert hand.gestures.state == "stopped"


def test_audio_returning_never_clears_an_i2c_fault() -> None:
    hand, *_ = _hand()
    hand.fault("i2c")
    hand.audio_stalled(2.0)
    hand.audio_resumed()
    assert hand.gestures.state == "fault" and hand.gestures.fault_reason == "i2c"


def test_a_stall_fault_cleared_by_hand_comes_back_while_the_stall_lasts() -> None:
    hand, *_ = _hand()
    hand.audio_stalled(2.0)
    hand.request("clear_fault", {})
    assert hand.gestures.state == "disarmed"
    hand.audio_stalled(2.1)
    assert hand.gestures.state == "fault"


def test_without_a_safety_clock_the_controller_runs_on_the_time_it_is_given() -> None:
    audio = _Clock()
    seen: list[dict[str, Any]] = []
    controller = Controller(emit=seen.append)
    hand = Hand(GestureMachine(GestureSettings(start_state="armed")), controller, Actuator(FakeLTC2605()),
                audio, seen.append)  # fmt: skip
    hand.command("zero", 0.9, 1.0)
    hand.tick(1.0)
    hand.tick(1.2)  # 0.2 s of slew at 20 V/s = 4 V of 12 V full scale
    assert controller.status()["codes"][0] == round(4.0 / 12.0 * 65535)


@pytest.mark.parametrize(
    ("values", "words"),
    [
        ({"stall_s": 0.1}, "below the minimum"),
        ({"stall_s": 31}, "above the maximum"),
        ({"stall_s": 0.5, "capture": {"chunk_samples": 8000}}, "shorter than two chunks"),
        ({"source": "stalling"}, "wav_path: is required when source is stalling"),
    ],
)
def test_audio_stall_settings_are_range_checked(values: dict[str, Any], words: str) -> None:
    with pytest.raises(ConfigError) as caught:
        build(AudioConfig, values, "audio")
    assert words in str(caught.value) and "audio." in str(caught.value)


def test_the_default_stall_is_two_seconds() -> None:
    assert AudioConfig().stall_s == 2.0 and CaptureSettings().chunk_samples == 1600


def test_history_gives_the_last_n_words() -> None:
    hand, audio, _, _ = _hand()
    for t, word in enumerate(("one", "two", "three", "four"), start=1):
        audio.t = float(t)
        hand.command(word, 0.9, float(t))
    assert [e["word"] for e in hand.request("history", {"n": 2})["history"]] == ["three", "four"]
    assert len(hand.request("history", {"n": 10})["history"]) == 4


def test_history_keeps_as_many_words_as_the_protocol_may_ask_for() -> None:
    from handd.hand import facade
    from handd.ops.control import HISTORY_MAX

    assert facade.HISTORY_KEPT == HISTORY_MAX  # `handctl history -n 100` is allowed: it must get 100
    hand, audio, _, _ = _hand()
    for t in range(1, 131):
        audio.t = float(t)
        hand.command("one" if t % 2 else "two", 0.9, float(t))
    assert len(hand.request("history", {"n": HISTORY_MAX})["history"]) == HISTORY_MAX
    assert len(hand.status()["history"]) == facade.HISTORY  # the status object stays small
