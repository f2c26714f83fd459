"""The hand as the daemon and the control socket see it: gestures -> controller -> actuator, plus status.

`Hand` owns no I/O of its own: voice commands and control requests arrive as calls on the event loop,
`tick(now)` steps the controller and hands the codes to the actuator task.

Two clocks. ``clock`` is the pipeline's audio clock: the state machine and the records' ``audio_t`` use
it. ``safety_clock`` (live operation: the monotonic clock) drives the controller (slew, thermal model,
on-time limit), so that those guards advance whether or not audio arrives; the daemon ticks the hand on it.
Without a ``safety_clock`` (replay) the controller runs on the time each call passes, audio time, exactly
as before, so a replay makes the same decisions byte for byte.

Audio stall (live): `audio_stalled` faults the hand (relaxed, state ``fault``) unless it is in fault for
another reason already; `audio_resumed` clears a stall fault, and only a stall fault, to ``disarmed`` (or
``stopped`` if a stop was latched during it), never to ``armed``: the hand stays relaxed and the wearer says
"on" (or `handctl arm`) on purpose. A hand that re-armed and re-applied its pose on its own when a
microphone came back would be a movement nobody asked for.
"""

from __future__ import annotations

import collections
import contextlib
import time
from collections.abc import Callable
from typing import Any

from handd.errors import ControlError
from handd.hand.actuator import Actuator
from handd.hand.controller import Controller
from handd.hand.gestures import STALL_FAULT, GestureMachine, GestureResult
from handd.logs import Record
from handd.pubsub import Broadcast, Subscription

Clock = Callable[[], float]

HISTORY = 10
"""Words in the status object's ``history`` (the newest)."""
HISTORY_KEPT = 100
"""Words kept for the ``history`` request (`handctl history -n N`, N up to the protocol's
`handd.ops.control.HISTORY_MAX`)."""


class Hand:
    """Joins the gesture state machine, the controller and the actuator; implements `HandControl`."""

    def __init__(
        self,
        gestures: GestureMachine,
        controller: Controller,
        actuator: Actuator,
        clock: Clock,
        emit: Callable[[Record], None],
        model_name: str = "",
        watch_queue: int = 256,
        safety_clock: Clock | None = None,
    ) -> None:
        self.gestures = gestures
        self.controller = controller
        self.actuator = actuator
        self.clock = clock
        self.safety_clock = safety_clock
        self.stalled_since: float | None = None
        """Safety-clock time the audio stall began (None: audio is flowing)."""
        self.audio_status: Callable[[], dict[str, Any]] = dict
        """The daemon's view of the audio: the capture device wanted, open and seen, and how long it has
        been silent (`handctl status` shows it as ``audio``, with ``stalled``)."""
        self.emit = emit
        self.model_name = model_name
        self.started_wall = time.monotonic()
        self.pose: tuple[float, ...] = (0.0,) * 5
        self.last_command: dict[str, Any] | None = None
        self.history: collections.deque[dict[str, Any]] = collections.deque(maxlen=HISTORY_KEPT)
        self.counters = {"utterances": 0, "commands": 0, "rejected": 0, "gestures": 0}
        self.overruns: Callable[[], int] = lambda: 0
        self.log_counters: Callable[[], dict[str, int]] = dict
        """Extra counters for `status` from the daemon's log (``log_errors``, ``records_suppressed``)."""
        self.watchers = Broadcast(watch_queue)
        """Every record the daemon emits reaches `handctl watch` through this (a listener of the emitter)."""

    # voice
    def command(self, word: str, confidence: float, audio_t: float) -> GestureResult:
        """An accepted word: the `command` record, then whatever the state machine does with it."""
        self.counters["commands"] += 1
        self.last_command = {"word": word, "confidence": round(confidence, 4), "audio_t": round(audio_t, 3)}
        self.history.append(dict(self.last_command))
        state_before = self.gestures.state
        self.emit({"event": "command", **self.last_command, "state": state_before})
        result = self.gestures.word(word, audio_t)
        self._apply(result, word, audio_t)
        return result

    def _apply(self, result: GestureResult, source: str, now: float) -> None:
        if result.pose is None:
            return
        self.pose = tuple(float(p) for p in result.pose)
        self.controller.set_target(self.pose, self._safety_now(now))
        self.counters["gestures"] += 1
        self.emit(
            {
                "event": "gesture",
                "word": source,
                "pose": list(self.pose),
                "audio_t": round(now, 3),
                "state": self.gestures.state,
                "reason": result.reason,
            }
        )

    def _safety_now(self, now: float) -> float:
        return now if self.safety_clock is None else self.safety_clock()

    def tick(self, now: float) -> None:
        """Step the controller to ``now`` (the safety clock's time in live operation, audio time in replay)
        and hand its codes to the actuator task."""
        self.actuator.submit(self.controller.step(now))

    def fault(self, why: str) -> None:
        """The bus failed (or the audio stalled): relax, and hold in `fault` until cleared."""
        now = self.clock()
        result = self.gestures.fault(now, why)
        self._apply(result, "fault", now)
        self.emit({"event": "fault", "why": why, "audio_t": round(now, 3)})

    def audio_stalled(self, silent_s: float) -> None:
        """No audio for ``silent_s`` (at least ``audio.stall_s``): relax and fault (module docstring).
        Called on every safety tick while the stall lasts: a fault cleared by hand meanwhile comes back."""
        if self.stalled_since is None:
            self.stalled_since = self._safety_now(self.clock())
            self.emit(
                {
                    "event": "audio_stall",
                    "silent_s": round(silent_s, 3),
                    "state": self.gestures.state,
                    "audio_t": round(self.clock(), 3),
                }
            )
        if self.gestures.state != "fault":
            self.fault(f"{STALL_FAULT}: no audio for {silent_s:.1f} s")

    def audio_resumed(self) -> None:
        """Audio flows again: clear the stall fault (to disarmed, or stopped), never another fault."""
        if self.stalled_since is None:
            return
        stalled_s = self._safety_now(self.clock()) - self.stalled_since
        self.stalled_since = None
        now = self.clock()
        cleared = self.gestures.state == "fault" and self.gestures.fault_reason.startswith(STALL_FAULT)
        if cleared:
            self._apply(self.gestures.clear_fault(now), "audio_resumed", now)
        self.emit(
            {
                "event": "audio_resumed",
                "stalled_s": round(stalled_s, 3),
                "fault_cleared": cleared,
                "state": self.gestures.state,
                "audio_t": round(now, 3),
            }
        )

    def relax(self, source: str) -> None:
        """Shutdown: the controller to zero at once (no slew), recorded as a gesture."""
        now = self.clock()
        self.pose = (0.0,) * 5
        self.controller.relax_all()
        self.emit({"event": "gesture", "word": source, "pose": list(self.pose), "audio_t": round(now, 3)})

    # control socket
    def subscribe(self) -> contextlib.AbstractAsyncContextManager[Subscription]:
        return self.watchers.subscribe()

    def status(self) -> dict[str, Any]:
        controller = self.controller.status()
        actuator = self.actuator.status()
        return {
            "state": self.gestures.state,
            "fault_reason": self.gestures.fault_reason or None,
            "pose": list(self.pose),
            "last_command": self.last_command,
            "history": list(self.history)[-HISTORY:],
            "channels": controller.get("channels", []),
            "counters": {
                **self.counters,
                "overruns": self.overruns(),
                "i2c_errors": actuator.get("i2c_errors", 0),
                "i2c_writes": actuator.get("writes", 0),
                **self.log_counters(),
            },
            "actuator": actuator,
            "audio": {**self.audio_status(), "stalled": self.stalled_since is not None},
            "audio_t": round(self.clock(), 3),
            "uptime_s": round(time.monotonic() - self.started_wall, 1),
            "model": self.model_name,
        }

    def request(self, op: str, args: dict[str, Any]) -> dict[str, Any]:
        now = self.clock()
        if op == "status":
            return self.status()
        if op == "thermal":
            return {"channels": self.controller.status().get("channels", [])}
        if op == "history":  # the last n, oldest first (`handctl history -n N`)
            return {"history": list(self.history)[-int(args.get("n", HISTORY)) :]}
        if op == "override":
            pose: Any = args.get("pose")  # the state machine validates it (and refuses None)
            result = self.gestures.override(pose, now)
        elif op == "release":
            result = self.gestures.release(now)
        elif op == "arm":
            result = self.gestures.arm(now)
        elif op == "disarm":
            result = self.gestures.disarm(now)
        elif op == "stop":
            result = self.gestures.stop(now)
        elif op == "clear_fault":
            result = self.gestures.clear_fault(now)
        else:
            raise ControlError("unknown_op", f"unknown request {op!r}")
        if not result.accepted:
            self.emit({"event": "refused", "op": op, "reason": result.reason, "state": self.gestures.state})
            raise ControlError("refused", result.reason)
        self._apply(result, op, now)
        self.emit({"event": "control", "op": op, "state": self.gestures.state, "audio_t": round(now, 3)})
        return {"state": self.gestures.state, "pose": list(self.pose)}
