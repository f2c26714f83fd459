"""The gesture state machine: DESIGN.md's rules as examples, then as Hypothesis state-machine properties."""

from __future__ import annotations

import pytest
from hypothesis import settings as hypothesis_settings
from hypothesis import strategies as st
from hypothesis.stateful import RuleBasedStateMachine, invariant, precondition, rule

from handd.errors import ConfigError
from handd.hand.gestures import DEFAULT_POSES, RELAXED, GestureMachine, GestureSettings
from handd.settings import build

NUMBERS = ["zero", "one", "two", "three", "four", "five"]
WORDS = [*NUMBERS, "on", "off", "unknown", "banana"]
FIST = (1.0, 1.0, 1.0, 1.0, 1.0)


def armed_machine(**kwargs: object) -> GestureMachine:
    machine = GestureMachine(GestureSettings(**kwargs))  # type: ignore[arg-type]
    assert machine.word("on", 0.0).accepted
    return machine


def test_default_table_is_designs() -> None:
    assert DEFAULT_POSES["zero"] == FIST
    assert DEFAULT_POSES["one"] == (1, 0, 1, 1, 1)
    assert DEFAULT_POSES["three"] == (1, 0, 0, 0, 1)
    assert DEFAULT_POSES["five"] == RELAXED


def test_numbers_ignored_until_on_arms() -> None:
    machine = GestureMachine()
    assert machine.state == "disarmed"
    ignored = machine.word("zero", 1.0)
    assert (ignored.pose, ignored.accepted) == (None, False)
    assert "disarmed" in ignored.reason
    armed = machine.word("on", 2.0)
    assert (armed.pose, armed.accepted, armed.state) == (None, True, "armed")
    assert machine.word("two", 3.0).pose == (1, 0, 0, 1, 1)
    assert machine.pose == (1, 0, 0, 1, 1)


def test_off_relaxes_and_disarms_by_default() -> None:
    machine = armed_machine()
    machine.word("zero", 1.0)
    off = machine.word("off", 2.0)
    assert (off.pose, off.state) == (RELAXED, "disarmed")
    assert machine.word("zero", 3.0).pose is None


def test_off_only_relaxes_without_off_disarms() -> None:
    machine = armed_machine(off_disarms=False)
    machine.word("zero", 1.0)
    off = machine.word("off", 2.0)
    assert (off.pose, off.state) == (RELAXED, "armed")
    assert machine.word("zero", 3.0).pose == FIST


def test_stop_latches_until_arm_not_on() -> None:
    machine = armed_machine()
    machine.word("zero", 1.0)
    stop = machine.stop(2.0)
    assert (stop.pose, stop.state) == (RELAXED, "stopped")
    assert machine.word("on", 3.0).accepted is False
    assert machine.word("zero", 3.5).pose is None
    assert machine.state == "stopped"
    assert machine.word("off", 4.0).pose == RELAXED  # off still relaxes, and stays stopped
    assert machine.state == "stopped"
    resumed = machine.arm(5.0)
    assert (resumed.accepted, resumed.state, resumed.pose) == (True, "armed", None)
    assert machine.word("one", 6.0).pose == (1, 0, 1, 1, 1)


def test_override_holds_until_release() -> None:
    machine = armed_machine()
    held = machine.override([0.5, 0.5, 0.5, 0.5, 0.5], 1.0)
    assert (held.accepted, held.state, held.pose) == (True, "override", (0.5,) * 5)
    for word in ("zero", "on", "five"):
        result = machine.word(word, 2.0)
        assert (result.pose, result.accepted) == (None, False)
    assert machine.arm(2.5).accepted is False
    assert machine.disarm(2.6).accepted is False
    assert machine.override("one", 3.0).pose == (1, 0, 1, 1, 1)  # a word from the table replaces it
    released = machine.release(4.0)
    assert (released.pose, released.state) == (RELAXED, "armed")  # back to where it came from
    assert machine.word("zero", 5.0).pose == FIST


def test_off_ends_override() -> None:
    machine = armed_machine()
    machine.override("zero", 1.0)
    off = machine.word("off", 2.0)
    assert (off.pose, off.state) == (RELAXED, "disarmed")
    assert machine.release(3.0).accepted is False


def test_override_refused_while_stopped_or_with_a_bad_pose() -> None:
    machine = GestureMachine()
    machine.stop(0.0)
    refused = machine.override("zero", 1.0)
    assert (refused.accepted, refused.pose) == (False, None)
    assert refused.reason == "override refused: stopped (emergency stop latched: `handctl arm` resumes)"
    assert "`handctl arm` resumes" in machine.disarm(1.5).reason
    faulted = GestureMachine()
    faulted.fault(0.0, "audio stall: no audio for 2.0 s")
    assert faulted.override("zero", 0.5).reason.endswith(
        "it clears itself when the microphone's audio returns"
    )
    faulted.clear_fault(0.6)
    faulted.fault(0.7, "i2c")
    assert faulted.override("zero", 0.8).reason == (
        "override refused: fault (i2c): `handctl clear-fault` once its cause is fixed"
    )
    machine.arm(2.0)
    for bad in ([1.0, 2.0, 0.0, 0.0, 0.0], [0.5] * 4, [float("nan")] * 5, "wave", "off"):
        result = machine.override(bad, 3.0)
        assert result.accepted is False and result.pose is None, bad
        assert "override refused" in result.reason
    assert machine.state == "armed"


def test_fault_holds_until_clear_fault() -> None:
    machine = armed_machine()
    machine.word("zero", 1.0)
    fault = machine.fault(2.0, "i2c")
    assert (fault.pose, fault.state) == (RELAXED, "fault")
    assert machine.status()["fault_reason"] == "i2c"
    for request in (machine.arm, machine.release):
        assert request(3.0).accepted is False
    assert machine.word("on", 3.0).accepted is False
    assert machine.override("zero", 3.0).accepted is False
    cleared = machine.clear_fault(4.0)
    assert (cleared.accepted, cleared.state, cleared.pose) == (True, "disarmed", None)
    assert machine.clear_fault(5.0).accepted is False


def test_stop_during_fault_is_kept_after_clear_fault() -> None:
    machine = armed_machine()
    machine.fault(1.0, "i2c")
    assert machine.stop(2.0).pose == RELAXED
    assert machine.clear_fault(3.0).state == "stopped"


def test_disarm_keeps_the_pose() -> None:
    machine = armed_machine()
    machine.word("zero", 1.0)
    disarmed = machine.disarm(2.0)
    assert (disarmed.pose, disarmed.state) == (None, "disarmed")
    assert machine.pose == FIST


def test_a_word_heard_before_a_state_change_moves_nothing() -> None:
    machine = GestureMachine()
    assert machine.arm(5.0).state == "armed"  # `handctl arm` while a window ending at 4.9 s is classified
    late = machine.word("zero", 4.9)
    assert (late.pose, late.accepted) == (None, False)
    assert "before the change to armed at 5.000 s" in late.reason
    assert machine.word("zero", 5.0).pose == FIST  # a word heard from the arm on applies
    machine.disarm(6.0)
    assert machine.word("on", 5.5).accepted is False  # a stale "on" does not undo the technician's disarm
    assert machine.state == "disarmed"
    machine.arm(7.0)
    off = machine.word("off", 6.5)  # `off` relaxes (and disarms) whenever it was heard: the safe direction
    assert (off.pose, off.state, machine.changed_t) == (RELAXED, "disarmed", 7.0)
    machine.arm(7.5)
    assert machine.override("two", 8.0).accepted and machine.release(9.0).state == "armed"
    assert machine.word("five", 8.5).pose is None  # spoken during the override, which ignored it


def test_start_state_stopped_needs_arm() -> None:
    machine = GestureMachine(GestureSettings(start_state="stopped"))
    assert machine.word("on", 0.0).accepted is False
    assert machine.arm(1.0).state == "armed"


def test_settings_from_yaml_mapping_and_errors() -> None:
    settings = build(GestureSettings, {"poses": {"point": [1, 0, 1, 1, 1]}, "off_disarms": False}, "gestures")
    assert settings.poses["point"] == (1.0, 0.0, 1.0, 1.0, 1.0)
    machine = armed_machine(poses=settings.poses)
    assert machine.word("point", 1.0).pose == (1.0, 0.0, 1.0, 1.0, 1.0)
    with pytest.raises(ConfigError, match=r"gestures\.poses\.zero\[1\]: 1\.5 is above the maximum 1\.0"):
        build(GestureSettings, {"poses": {"zero": [1, 1.5, 1, 1, 1]}}, "gestures")
    with pytest.raises(ConfigError, match=r"gestures\.poses\.zero: must have 5 items"):
        build(GestureSettings, {"poses": {"zero": [1, 1, 1]}}, "gestures")
    with pytest.raises(ConfigError, match=r"gestures\.arm_words: \['zero'\] are also in the pose table"):
        build(GestureSettings, {"arm_words": ["zero"]}, "gestures")
    with pytest.raises(ConfigError, match=r"gestures\.start_state"):
        build(GestureSettings, {"start_state": "override"}, "gestures")


poses = st.one_of(
    st.sampled_from([*NUMBERS, "wave"]),
    st.lists(st.sampled_from([0.0, 0.25, 1.0, 1.5, -0.1]), min_size=4, max_size=6),
)


class GestureRules(RuleBasedStateMachine):
    """Random sequences of words and requests; the hand is whatever the results last applied."""

    def __init__(self) -> None:
        super().__init__()
        self.machine = GestureMachine()
        self.hand = RELAXED
        self.now = 0.0
        self.stop_latched = False  # a stop not yet ended by an accepted arm
        self.fault_latched = False  # a fault not yet ended by clear_fault
        self.override_pose: tuple[float, ...] | None = None

    def apply(self, result_pose: tuple[float, ...] | None) -> None:
        self.now += 0.5
        if result_pose is not None:
            self.hand = result_pose
        if self.machine.state in ("stopped", "fault"):
            assert result_pose in (None, RELAXED), (
                "only the relaxed pose is applied while stopped or in fault"
            )

    @rule(word=st.sampled_from(WORDS))
    def say(self, word: str) -> None:
        before = self.machine.state
        result = self.machine.word(word, self.now)
        self.apply(result.pose)
        if word == "off":
            assert result.pose == RELAXED and result.accepted, "off always relaxes"
            if before == "override":
                assert self.machine.state != "override", "off ends an override"
                self.override_pose = None
        else:
            if before == "override":
                assert result.pose is None and self.machine.state == "override", "override ignores voice"
            if before == "disarmed" and word in NUMBERS:
                assert result.pose is None, "number words never move the hand while disarmed"
            if before == "stopped" and word == "on":
                assert self.machine.state == "stopped", "only arm leaves stopped"

    @rule(pose=poses)
    def override(self, pose: str | list[float]) -> None:
        before = self.machine.state
        result = self.machine.override(pose, self.now)
        self.apply(result.pose)
        if before in ("stopped", "fault"):
            assert not result.accepted and result.reason
        if result.accepted:
            self.override_pose = result.pose

    @rule()
    def release(self) -> None:
        before = self.machine.state
        result = self.machine.release(self.now)
        self.apply(result.pose)
        assert result.accepted == (before == "override")
        if result.accepted:
            assert result.pose == RELAXED
            self.override_pose = None

    @rule(word=st.sampled_from(WORDS))
    def say_late(self, word: str) -> None:
        """A word whose window ended before the last state change, decided only now."""
        before = (self.machine.state, self.machine.changed_t)
        result = self.machine.word(word, self.machine.changed_t - 0.25)
        self.apply(result.pose)
        if word != "off" and self.machine.changed_t > 0.0:
            assert result.pose is None and not result.accepted, "a word from before a change never moves"
            assert (self.machine.state, self.machine.changed_t) == before, "nor changes the state"
        if word == "off":
            assert result.pose == RELAXED, "off always relaxes"
            self.override_pose = None if before[0] == "override" else self.override_pose

    @rule()
    def arm(self) -> None:
        result = self.machine.arm(self.now)
        self.apply(result.pose)
        if result.accepted:
            self.stop_latched = False

    @rule()
    def disarm(self) -> None:
        self.apply(self.machine.disarm(self.now).pose)

    @rule()
    def stop(self) -> None:
        result = self.machine.stop(self.now)
        self.apply(result.pose)
        assert result.pose == RELAXED
        self.stop_latched = True
        self.override_pose = None

    @rule()
    def fault(self) -> None:
        result = self.machine.fault(self.now, "test")
        self.apply(result.pose)
        assert result.pose == RELAXED
        self.fault_latched = True
        self.override_pose = None

    @precondition(lambda self: self.machine.state == "fault")
    @rule()
    def clear_fault(self) -> None:
        result = self.machine.clear_fault(self.now)
        self.apply(result.pose)
        assert result.accepted and result.pose is None
        self.fault_latched = False

    @invariant()
    def latches_hold(self) -> None:
        if self.fault_latched:
            assert self.machine.state == "fault"
        if self.stop_latched:
            assert self.machine.state in ("stopped", "fault")

    @invariant()
    def hand_is_safe(self) -> None:
        assert self.hand == self.machine.pose
        if self.machine.state in ("stopped", "fault"):
            assert self.hand == RELAXED
        if self.machine.state == "override":
            assert self.hand == self.override_pose, "override holds its pose"


GestureRules.TestCase.settings = hypothesis_settings(max_examples=150, stateful_step_count=40, deadline=None)
test_gesture_rules = GestureRules.TestCase
