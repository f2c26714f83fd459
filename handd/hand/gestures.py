"""Gestures: accepted words and control requests -> the finger pose to apply, through a safety state machine.

States (DESIGN.md "States and safety rules")::

    disarmed  number words are ignored; `on` (or `arm`) arms
    armed     number words apply their pose from the table
    override  a manual pose (`override`) holds; voice commands other than `off` are ignored until `release`
    stopped   emergency stop: relaxed and latched; only an explicit `arm` request resumes (not the word `on`)
    fault     the hardware failed: relaxed and held until `clear_fault`

Rules that hold in every state:

- `off` relaxes every finger, always. It also disarms (``off_disarms``, the default) and ends an override.
  It cannot leave `stopped` or `fault`: there it relaxes again and the state stays.
- `stop` and `fault` relax, from any state. Nothing but the relaxed pose is applied in `stopped` or `fault`.
- `release` ends an override and relaxes: the manual pose is not left on the fingers once nobody holds it.
- `disarm` keeps the current pose (a grip can be held while the wearer talks freely); `off` relaxes.
- `clear_fault` goes to `disarmed` (or back to `stopped` if a stop was requested during the fault), never
  straight to `armed`: after a hardware fault the wearer re-arms on purpose.
- A word heard before the last state change (its audio time ``now`` precedes it) moves nothing: `off`
  still relaxes, every other word is refused. A window still being classified when `handctl arm`,
  `disarm` or `release` lands, or when "on" arms, belongs to the state it was spoken in, not the new one.

`GestureMachine` is pure and synchronous: every method takes the audio time ``now`` and returns a
`GestureResult`. A refused request has ``accepted=False`` and a ``reason`` the control socket sends back.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from types import MappingProxyType
from typing import Any, Literal

from handd.errors import ConfigError
from handd.settings import setting
from handd.vocabulary import FINGERS, RELAXED, Pose5

State = Literal["disarmed", "armed", "override", "stopped", "fault"]
STATES: tuple[State, ...] = ("disarmed", "armed", "override", "stopped", "fault")
STALL_FAULT = "audio stall"
"""How a fault reason begins when the microphone went silent (`Hand.tick`): it clears itself."""

# DESIGN.md: the digit is the number of extended fingers; order thumb, index, middle, ring, little.
DEFAULT_POSES: Mapping[str, Pose5] = MappingProxyType(
    {
        "zero": (1.0, 1.0, 1.0, 1.0, 1.0),
        "one": (1.0, 0.0, 1.0, 1.0, 1.0),
        "two": (1.0, 0.0, 0.0, 1.0, 1.0),
        "three": (1.0, 0.0, 0.0, 0.0, 1.0),
        "four": (1.0, 0.0, 0.0, 0.0, 0.0),
        "five": (0.0, 0.0, 0.0, 0.0, 0.0),
    }
)


@dataclass(frozen=True)
class GestureSettings:
    """The pose table and which words arm and relax."""

    poses: Mapping[str, Pose5] = setting(
        default_factory=lambda: DEFAULT_POSES,
        doc="word -> [thumb, index, middle, ring, little], each 0 (relaxed) .. 1 (full contraction)",
        min=0.0,
        max=1.0,
    )
    start_state: Literal["disarmed", "armed", "stopped"] = setting(
        "disarmed", "state at start-up; stopped: nothing moves until `handctl arm`"
    )
    off_disarms: bool = setting(True, "`off` relaxes and disarms (false: `off` only relaxes)")
    arm_words: tuple[str, ...] = setting(("on",), "spoken words that arm (from disarmed)")
    off_words: tuple[str, ...] = setting(("off",), "spoken words that relax every finger (and disarm)")

    def check(self, key_path: str) -> None:
        prefix = f"{key_path}." if key_path else ""
        if not self.poses:
            raise ConfigError(f"{prefix}poses", "needs at least one word")
        for word, pose in self.poses.items():
            if len(pose) != len(FINGERS) or not all(math.isfinite(p) and 0.0 <= p <= 1.0 for p in pose):
                raise ConfigError(f"{prefix}poses.{word}", f"{list(pose)} is not five values in 0..1", pose)
        for name, words in (("arm_words", self.arm_words), ("off_words", self.off_words)):
            clash = sorted(set(words) & set(self.poses))
            if clash:
                raise ConfigError(f"{prefix}{name}", f"{clash} are also in the pose table", list(words))
        both = sorted(set(self.arm_words) & set(self.off_words))
        if both:
            raise ConfigError(f"{prefix}off_words", f"{both} are also arm_words", list(self.off_words))


@dataclass(frozen=True)
class GestureResult:
    """What a request did. ``pose``: the pose to apply now (None: leave the hand as it is)."""

    pose: tuple[float, ...] | None
    reason: str
    accepted: bool
    state: State = "disarmed"
    """The state after the request."""


class GestureMachine:
    """The gesture state machine; see the module docstring for the rules."""

    def __init__(self, settings: GestureSettings | None = None) -> None:
        self.settings = settings or GestureSettings()
        self.state: State = self.settings.start_state
        self.pose: tuple[float, ...] = RELAXED
        """The pose last applied (what the fingers are being driven to)."""
        self.fault_reason = ""
        self.changed_t = 0.0
        """Audio time of the last state change."""
        self._resume: State = "disarmed"  # where `release` returns to
        self._stop_pending = False  # `stop` during a fault: `clear_fault` returns to stopped

    # voice
    def word(self, w: str, now: float) -> GestureResult:
        """A word the recognizer accepted."""
        s = self.settings
        if w in s.off_words:
            return self._off(w, now)
        if now < self.changed_t:
            return self._refuse(
                f"{w!r} ignored: heard at {now:.3f} s, "
                f"before the change to {self.state} at {self.changed_t:.3f} s"
            )
        if self.state == "stopped":
            return self._refuse(f"{w!r} ignored: stopped, only `arm` resumes")
        if self.state == "fault":
            return self._refuse(f"{w!r} ignored: fault ({self.fault_reason}), waiting for clear_fault")
        if self.state == "override":
            return self._refuse(f"{w!r} ignored: override holds until release or off")
        if w in s.arm_words:
            if self.state == "armed":
                return self._ok(None, "already armed")
            return self._go("armed", now, None, f"armed by {w!r}")
        if w in s.poses:
            if self.state == "disarmed":
                return self._refuse(
                    f"{w!r} ignored: disarmed, say {s.arm_words[0]!r} to arm"
                    if s.arm_words
                    else f"{w!r} ignored: disarmed"
                )
            return self._ok(tuple(s.poses[w]), f"pose {w}")
        return self._refuse(f"{w!r} is not a command")

    def _off(self, w: str, now: float) -> GestureResult:
        if self.state in ("stopped", "fault"):
            return self._ok(RELAXED, f"relaxed by {w!r}; still {self.state}")
        if self.state == "override":
            target: State = "disarmed" if self.settings.off_disarms else self._resume
            return self._go(target, now, RELAXED, f"override ended by {w!r}; relaxed, {target}")
        if self.settings.off_disarms:
            return self._go("disarmed", now, RELAXED, f"relaxed and disarmed by {w!r}")
        return self._ok(RELAXED, f"relaxed by {w!r}")

    # control requests
    def override(self, pose_or_word: str | Sequence[float], now: float) -> GestureResult:
        """Hold a manual pose (five values in 0..1, or a word from the pose table) until release or off."""
        if self.state in ("stopped", "fault"):
            return self._refuse(f"override refused: {self._latched()}")
        pose = self._manual_pose(pose_or_word)
        if isinstance(pose, str):
            return self._refuse(pose)
        if self.state != "override":
            self._resume = self.state
        return self._go("override", now, pose, f"override {_show_pose(pose_or_word)}")

    def _manual_pose(self, pose_or_word: Any) -> tuple[float, ...] | str:
        if isinstance(pose_or_word, str):
            if pose_or_word not in self.settings.poses:
                return f"override refused: {pose_or_word!r} is not in the pose table"
            return tuple(self.settings.poses[pose_or_word])
        try:
            pose = tuple(float(p) for p in pose_or_word)
        except (TypeError, ValueError):
            return f"override refused: {pose_or_word!r} is neither a pose nor a word"
        if len(pose) != len(FINGERS) or not all(math.isfinite(p) and 0.0 <= p <= 1.0 for p in pose):
            return f"override refused: {list(pose)} is not five values in 0..1"
        return pose

    def release(self, now: float) -> GestureResult:
        """End an override: relax, and return to the state it started from (armed or disarmed)."""
        if self.state != "override":
            return self._refuse(f"release refused: not in override ({self.state})")
        return self._go(self._resume, now, RELAXED, f"released; relaxed, {self._resume}")

    def arm(self, now: float) -> GestureResult:
        """Arm from disarmed, or resume from an emergency stop."""
        if self.state == "armed":
            return self._ok(None, "already armed")
        if self.state == "override":
            return self._refuse("arm refused: override holds until release")
        if self.state == "fault":
            return self._refuse(f"arm refused: fault ({self.fault_reason}), clear it first")
        return self._go("armed", now, None, "armed" if self.state == "disarmed" else "resumed from stop")

    def disarm(self, now: float) -> GestureResult:
        """Ignore number words from now on; the fingers keep their pose (`off` relaxes)."""
        if self.state == "disarmed":
            return self._ok(None, "already disarmed")
        if self.state != "armed":
            return self._refuse(f"disarm refused: {self._latched()}")
        return self._go("disarmed", now, None, "disarmed")

    def _latched(self) -> str:
        """Why a request waits in this state, and what ends the wait, for the person at `handctl`."""
        if self.state == "stopped":
            return "stopped (emergency stop latched: `handctl arm` resumes)"
        if self.state == "fault" and self.fault_reason.startswith(STALL_FAULT):
            return f"fault ({self.fault_reason}): it clears itself when the microphone's audio returns"
        if self.state == "fault":
            return f"fault ({self.fault_reason}): `handctl clear-fault` once its cause is fixed"
        if self.state == "override":
            return "override holds until `handctl release`"
        return self.state

    def stop(self, now: float) -> GestureResult:
        """Emergency stop: relax and latch until `arm`."""
        if self.state == "fault":
            self._stop_pending = True
            return self._ok(RELAXED, "stop latched; still fault")
        return self._go("stopped", now, RELAXED, "emergency stop: relaxed and latched")

    def fault(self, now: float, why: str) -> GestureResult:
        """The hardware failed: relax and hold until `clear_fault`."""
        if self.state == "stopped":
            self._stop_pending = True
        self.fault_reason = why
        return self._go("fault", now, RELAXED, f"fault: {why}")

    def clear_fault(self, now: float) -> GestureResult:
        """Leave `fault` for `disarmed` (or `stopped` if a stop was latched); the hand stays relaxed."""
        if self.state != "fault":
            return self._refuse(f"clear_fault refused: no fault ({self.state})")
        target: State = "stopped" if self._stop_pending else "disarmed"
        self._stop_pending = False
        self.fault_reason = ""
        return self._go(target, now, None, f"fault cleared; {target}")

    def status(self) -> dict[str, Any]:
        """For handctl: the state, the pose applied, and why a fault holds."""
        return {
            "state": self.state,
            "pose": list(self.pose),
            "fault_reason": self.fault_reason,
            "since_t": self.changed_t,
        }

    # helpers
    def _go(self, state: State, now: float, pose: tuple[float, ...] | None, reason: str) -> GestureResult:
        if state != self.state:
            self.state = state
            self.changed_t = max(self.changed_t, now)  # a late `off` does not move the change back in time
        return self._ok(pose, reason)

    def _ok(self, pose: tuple[float, ...] | None, reason: str) -> GestureResult:
        if pose is not None:
            self.pose = pose
        return GestureResult(pose, reason, True, self.state)

    def _refuse(self, reason: str) -> GestureResult:
        return GestureResult(None, reason, False, self.state)


def _show_pose(pose_or_word: Any) -> str:
    return pose_or_word if isinstance(pose_or_word, str) else str([float(p) for p in pose_or_word])
