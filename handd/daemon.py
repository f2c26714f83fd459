"""The daemon: capture -> trigger -> classifier -> decision -> hand, under one asyncio TaskGroup.

Start-up order (`start_up`, then `Pipeline.run`): make the control socket path this daemon's (`claim_socket`,
a lock held until exit), open the audio source, take the board's bus lock, open the I2C bus and relax every
channel, load and check the model, start the control socket, then tell systemd READY=1. Shutdown order
(SIGTERM, SIGINT, end of a replay, any unhandled error, a stalled actuator loop): stop capture, relax every
channel (deadline), close the bus, close the socket, release the locks, exit. A relax that fails is said
(`Pipeline._relax_at_shutdown`) and the steps after it still run.
Pipeline time is audio time (`AudioClock`), so `handd replay` makes the same decisions as live operation.

Safety time: in live operation (`handd run`; ``Pipeline.live``, the default) the hand's guards (slew,
thermal model, on-time limit, the actuator's rate limit) run on the monotonic clock: a `_guard` task ticks
the hand every `SAFETY_TICK_S` whatever the audio does, and faults it (relaxed) when no audio has come for
``audio.stall_s``, until audio returns (`Hand.audio_stalled`). The systemd watchdog is only fed while that
task ticks. Replay keeps everything on audio time, ticked once per chunk, so its decisions stay the same.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import functools
import os
import re
import signal
import sys
import time
import traceback
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

from handd import logs
from handd.config import DEFAULT_CONFIG, Config, load_config
from handd.errors import (
    AudioError,
    BusLockError,
    ConfigError,
    ControlError,
    HanddError,
    ModelError,
    internal_error,
    noting_step,
)
from handd.hand import i2c_node
from handd.hand.actuator import Actuator
from handd.hand.buslock import RUNTIME_DIR, BusLock, lock_path
from handd.hand.controller import Controller
from handd.hand.facade import Hand
from handd.hand.gestures import GestureMachine
from handd.hand.ltc2605 import (
    ALL,
    DEVICE_ADDRESSES,
    WRITE_UPDATE,
    FakeLTC2605,
    I2CBus,
    SMBusI2C,
    frame,
)
from handd.listen import capture
from handd.listen.capture import AudioSource, PyAudioSource, StallingSource, WavSource
from handd.listen.classifier import Classifier, Prediction
from handd.listen.decision import Accepted, Decider, Rejected
from handd.listen.features import SAMPLE_RATE
from handd.listen.speaker import SpeakerEncoder
from handd.listen.trigger import Trigger, Window
from handd.listen.wearer import Wearer
from handd.ops import unit
from handd.ops.control import ControlServer, check_socket_free, socket_lock_path
from handd.ops.notify import Notifier

RELAX_DEADLINE_S = 1.0
SAFETY_TICK_S = 0.05  # the guards step at 20 Hz on the monotonic clock in live operation
GUARD_STALE_S = 1.0  # the watchdog is not fed once the guard has not ticked for this long
RELAX_LOCK_WAIT_S = 2.0
EXIT_OK, EXIT_ERROR, EXIT_CONFIG = 0, 1, 2
_LOCKED_BOARD = re.compile(r"i2c-(\d+)-0x([0-9a-f]{2})\.lock")  # `buslock.lock_name`'s real-board name


class AudioClock:
    """Stream time from the number of samples seen: the pipeline's only clock."""

    def __init__(self, rate: int = SAMPLE_RATE) -> None:
        self.rate = rate
        self.samples = 0

    def advance(self, samples: int) -> None:
        self.samples += samples

    def now(self) -> float:
        return self.samples / self.rate


class _Shutdown(Exception):
    """Raised inside the task group to end it in order."""


@dataclasses.dataclass
class Pipeline:
    """Everything one daemon run holds; built by `build`, run by `run`."""

    config: Config
    source: AudioSource
    bus: I2CBus
    emit: logs.Emitter
    notifier: Notifier
    socket_path: Path | None
    flush_each_chunk: bool = False
    clock: AudioClock = dataclasses.field(default_factory=AudioClock)
    failure: str | None = None
    """Why the run failed, in one line (for stderr), or None."""
    live: bool = True
    """Live operation: the safety guards on the monotonic clock, the audio stall guard (module docstring).
    Safe by default; a replay (`main_replay`, `handd eval stream`) sets False to stay on audio time."""
    record_scores: bool = False
    """Every ``utterance`` record also carries the classifier's scores (`handd eval stream` re-decides
    offline from them); off in operation, where the top label and confidence are enough."""

    async def run(self) -> int:
        config, emit, clock = self.config, self.emit, self.clock
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for signum in (signal.SIGTERM, signal.SIGINT):
            loop.add_signal_handler(signum, _request_stop, stop, emit, signum)
        hand: Hand | None = None
        started = time.monotonic()

        def safety_now() -> float:
            return time.monotonic() - started

        self._last_audio_wall = self._last_guard_wall = started
        actuator = Actuator(
            self.bus,
            config.actuator,
            clock=safety_now if self.live else clock.now,
            emit=emit,
            on_fault=lambda: hand.fault("i2c") if hand else None,
            heartbeat=self._heartbeat,
        )
        server: ControlServer | None = None
        exit_code = EXIT_OK
        crashed: list[BaseException] = []  # reported as `crash` records already
        try:
            relaxed = await actuator.start()  # every channel relaxed before anything else
            try:
                model = await asyncio.to_thread(_load_model, config, emit)
            except ModelError as error:
                emit({"event": "model_error", **error.context()})
                self.failure = str(error)
                exit_code = EXIT_CONFIG
                return exit_code
            speaker = await asyncio.to_thread(_load_speaker, config, emit)
            await asyncio.to_thread(capture.warm_up)  # before the stall clock, which starts with the pipeline
            wearer = Wearer(config.decision, config.enroll, model, emit, speaker)
            await asyncio.to_thread(wearer.load)
            hand = Hand(
                GestureMachine(config.gestures),
                Controller(config.controller, emit=self._stamped(emit) if self.live else emit),
                actuator,
                clock.now,
                emit,
                model_name=Path(config.model.path).stem,
                watch_queue=config.control.watch_queue,
                safety_clock=safety_now if self.live else None,
            )
            hand.audio_status = self._audio_status
            hand.overruns = lambda: self.source.dropped
            hand.log_counters = lambda: _log_counters(emit)
            emit.add_listener(hand.watchers.publish)
            if not relaxed:  # the board did not answer at start: nothing may move until it does
                hand.fault("i2c: the DAC board did not answer at start-up")
            if self.socket_path is not None:
                server = ControlServer(
                    dataclasses.replace(config.control, socket_path=str(self.socket_path)),
                    Controls(hand, wearer),
                    emit,
                    on_internal_error=lambda error: (
                        hand.fault(f"internal error: {error!r}") if hand else None
                    ),
                )
                try:
                    await server.start()
                except HanddError as error:
                    emit({"event": "crash", **error.context()})
                    self.failure = str(error)
                    server = None
                    exit_code = EXIT_ERROR
                    return exit_code
            emit({"event": "ready", "model": str(config.model.path), "state": hand.gestures.state})
            self.notifier.ready()
            self.notifier.status(f"state {hand.gestures.state}")
            async with asyncio.TaskGroup() as group:
                group.create_task(actuator.run(), name="actuator")
                group.create_task(self._listen(model, wearer, hand, actuator, stop), name="recognizer")
                group.create_task(_stop_on(stop, hand), name="shutdown")
                if self.live:
                    group.create_task(self._guard(hand, safety_now), name="safety")
                if emit.limiter is not None:
                    group.create_task(_flush_summaries(emit), name="log-summaries")
        except* _Shutdown:
            pass
        except* Exception as group_error:
            for failure in group_error.exceptions:
                self._crash(failure, crashed)
            exit_code = EXIT_ERROR
        finally:
            with contextlib.suppress(Exception):  # nothing on the way to the relax may stop it
                self.notifier.stopping()
            with contextlib.suppress(Exception):
                self.source.close()
            if not await self._relax_at_shutdown(hand, actuator, crashed):
                exit_code = exit_code or EXIT_ERROR
            if server is not None:
                await server.close()
            emit.flush_summaries(force=True)
            for signum in (signal.SIGTERM, signal.SIGINT):
                loop.remove_signal_handler(signum)
            emit({"event": "stopped", "exit_code": exit_code, "audio_t": round(clock.now(), 3)})
        return exit_code

    async def _relax_at_shutdown(
        self, hand: Hand | None, actuator: Actuator, crashed: list[BaseException]
    ) -> bool:
        """Shutdown's relax, best effort and reported; True when every channel is at 0 and nothing failed.

        The hand's ``shutdown`` record, then every channel to 0 and the bus closed
        (`Actuator.relax_and_close`, which retries a failing bus until the deadline: the actuator's
        failing-bus path of the whole run).
        Neither step may stop the other or what follows in `run` (the socket's close, the `stopped` record,
        the exit code): an error either raises is a ``crash`` record, as in the run (once: the actuator
        task's own relax raises the same error), and a relax that did not reach the board is a
        ``relax_failed`` record, as `main_relax` says it, and part of the one stderr line (`failure`).
        """
        ok = True
        try:
            if hand is not None and any(hand.pose):
                hand.relax("shutdown")
        except Exception as error:
            self._crash(error, crashed)
            ok = False
        raised: Exception | None = None
        try:
            relaxed = await actuator.relax_and_close(RELAX_DEADLINE_S)
        except Exception as error:
            self._crash(error, crashed)
            relaxed, raised = False, error
        if not relaxed:
            self._relax_failed(actuator, raised)
        return ok and relaxed

    def _relax_failed(self, actuator: Actuator, raised: Exception | None) -> None:
        """The one record and line of a shutdown relax that did not reach the board (docs/RELIABILITY.md, "A
        dead I2C bus": the LTC2605 keeps driving its last codes)."""
        address = actuator.settings.address
        failures = int(actuator.status()["consecutive_failures"])
        if raised is not None:
            why = ""  # the crash record says why (and the line too, when it was the first failure)
        elif failures:
            why = f" ({failures} failed writes in a row)"
        else:
            why = " (a write still unfinished at the relax deadline)"
        message = (
            f"i2c: the shutdown relax did not reach the DAC board at 0x{address:02x}{why}; "
            "the fingers may still be driven"
        )
        self.emit(
            {
                "event": "relax_failed",
                "error": "i2c_error" if raised is None else type(raised).__name__,
                "message": message,
                "address": address,
                "consecutive_failures": failures,
                "audio_t": round(self.clock.now(), 3),
            }
        )
        self.failure = message if self.failure is None else f"{self.failure}; {message}"

    def _crash(self, error: BaseException, crashed: list[BaseException]) -> None:
        """An error nothing handled: one ``crash`` record (with the traceback) per error, however many
        steps it reached, and the run's failure line when it is the first."""
        if any(error is seen for seen in crashed):
            return
        crashed.append(error)
        self.emit({"event": "crash", **_describe(error)})
        if self.failure is None:
            self.failure = str(error) if isinstance(error, HanddError) else internal_error(error)

    async def _listen(
        self, model: Classifier, wearer: Wearer, hand: Hand, actuator: Actuator, stop: asyncio.Event
    ) -> None:
        # The window is as long as the model's feature asks (its sidecar), whatever the model.
        trigger = Trigger(self.config.trigger, window_samples=model.params.window_samples)
        decider = Decider(self.config.decision)
        async for chunk in self.source.frames():
            self.clock.advance(len(chunk))
            self._last_audio_wall = time.monotonic()
            wearer.chunk(chunk, self.clock.now())
            for window in trigger.process(chunk):
                if await self._recognize(window, model, wearer, decider, hand):
                    trigger.look_again(window)
            if wearer.finished:
                await asyncio.to_thread(wearer.finish, self.clock.now())
            if not self.live:  # live: the guard task ticks the hand on the monotonic clock
                hand.tick(self.clock.now())
            if self.flush_each_chunk:
                await actuator.flush()
            if stop.is_set():
                break
        stop.set()

    async def _recognize(
        self, window: Window, model: Classifier, wearer: Wearer, decider: Decider, hand: Hand
    ) -> bool:
        """Classify, decide and act on one window; True when the decision asks for a second look at its
        utterance on more audio (`Decider.wants_second_look`)."""
        started = time.perf_counter()
        prediction, compute_cpu_s = await asyncio.to_thread(_timed_classify, model, window.samples)
        now = window.decided_t  # the audio time the window was complete, not the end of its chunk
        heard = self.clock.now()  # the end of the chunk that completed it: when the daemon could know
        if wearer.window(
            window.samples,
            window.reason,
            (window.speech_start_t, window.speech_end_t),
            (window.start_t, window.end_t),
            prediction,
            now,
        ):
            return False  # a guided enrollment's take: it never reaches the hand
        scores = wearer.adapt(prediction)
        decider.owner_only = wearer.owner_only
        decider.wearer_voice = wearer.has_voice_profile
        voice = None
        if decider.needs_voice(scores):  # owner-only, or between the threshold and the other-voice bar
            voice = await asyncio.to_thread(wearer.voice, prediction, window.samples)
        outcome = decider.decide(scores, now, voice)
        compute_s = time.perf_counter() - started
        hand.counters["utterances"] += 1
        record: dict[str, Any] = {
            "event": "utterance",
            "label": prediction.label,
            "confidence": round(prediction.confidence, 4),
            "speech_start_t": round(window.speech_start_t, 3),
            "speech_end_t": round(window.speech_end_t, 3),
            "window_start_t": round(window.start_t, 3),
            "window_end_t": round(window.end_t, 3),
            "reason": window.reason,
            "audio_t": round(now, 3),
            "chunk_end_t": round(heard, 3),
            "latency_s": round(heard - window.speech_end_t + compute_s, 4),
            "compute_ms": round(compute_s * 1000, 2),
            "compute_cpu_ms": round(compute_cpu_s * 1000, 2),
        }
        if self.record_scores:
            record["scores"] = {label: round(float(p), 4) for label, p in prediction.scores.items()}
        if wearer.active is not None:
            best = max(scores, key=lambda label: scores[label])
            record.update(adapted_label=best, adapted_confidence=round(float(scores[best]), 4))
        if voice is not None:
            record["voice_match"] = round(voice[0], 4)
        look_again = not window.second_look and decider.wants_second_look(scores)
        if window.second_look:
            record["second_look"] = True
        if isinstance(outcome, Accepted):
            result = hand.command(outcome.word, outcome.confidence, now)
            record.update(word=outcome.word, gesture=result.reason, pose=list(hand.pose))
        else:
            hand.counters["rejected"] += 1
            record.update(word=None, rejected=outcome.reason)
            turned_away = _voice_rejection(outcome, voice, wearer.voice_problem, now)
            if turned_away is not None:
                record["heard_word"] = outcome.word
                self.emit(turned_away)
        record["codes"] = list(hand.controller.status().get("codes", []))
        self.emit(record)
        self.notifier.status(f"state {hand.gestures.state}; last {record.get('word') or '-'}")
        return look_again

    async def _guard(self, hand: Hand, safety_now: Callable[[], float]) -> None:
        """Live: step the hand on the monotonic clock, and fault it while no audio arrives (stall_s)."""
        stall_s = self.config.audio.stall_s
        self._last_audio_wall = time.monotonic()  # the stall clock starts when the pipeline does
        while True:
            hand.tick(safety_now())
            wall = time.monotonic()
            self._last_guard_wall = wall
            silent_s = wall - self._last_audio_wall
            if silent_s >= stall_s:
                hand.audio_stalled(silent_s)
            elif hand.stalled_since is not None:
                hand.audio_resumed()
            await asyncio.sleep(SAFETY_TICK_S)

    def _stamped(self, emit: logs.Emitter) -> Callable[[dict[str, Any]], None]:
        """Live: the controller's records carry its safety-clock time as ``safety_t`` and the stream time as
        ``audio_t``, like every other record."""

        def stamped(record: dict[str, Any]) -> None:
            emit({**record, "safety_t": record.get("audio_t"), "audio_t": round(self.clock.now(), 3)})

        return stamped

    def _audio_status(self) -> dict[str, Any]:
        device = getattr(self.source, "status", None)  # the capture device wanted, open and seen
        return {
            **(device() if callable(device) else {}),
            "silent_s": round(time.monotonic() - self._last_audio_wall, 3) if self.live else None,
            "stall_s": self.config.audio.stall_s,
        }

    _last_watchdog = 0.0
    _last_audio_wall = 0.0
    _last_guard_wall = 0.0

    def _heartbeat(self) -> None:
        """Called by the actuator loop: WATCHDOG=1 at a quarter of systemd's timeout (wall time), and in live
        operation only while the guard task ticks (a stuck guard must starve the watchdog)."""
        interval = self.notifier.watchdog_interval_s()
        wall = time.monotonic()
        if self.live and wall - self._last_guard_wall > GUARD_STALE_S:
            return
        if interval is not None and wall - self._last_watchdog >= interval / 4:
            self._last_watchdog = wall
            self.notifier.watchdog()


class Controls:
    """What the control socket drives: the hand, plus the wearer's enrollment and owner-only mode.

    While a guided enrollment runs the hand stays relaxed and disarmed: starting one ends an override and
    disarms, and ``arm`` and ``override`` are refused until it ends (``stop`` always gets through).
    """

    def __init__(self, hand: Hand, wearer: Wearer) -> None:
        self.hand = hand
        self.wearer = wearer

    def status(self) -> dict[str, Any]:
        status = self.hand.status()
        status["enrollment"] = self.wearer.status()
        return status

    def subscribe(self) -> contextlib.AbstractAsyncContextManager[Any]:
        return self.hand.subscribe()

    def request(self, op: str, args: dict[str, Any]) -> dict[str, Any]:
        now = self.hand.clock()
        if op == "owner_only":
            return self.wearer.set_owner_only(bool(args["on"]))
        if op == "enroll":
            action = args.get("action", "status")
            if action == "start":
                self._relax_for_enrollment()
                return self.wearer.start(args, now)
            if action == "cancel":
                return self.wearer.cancel(now)
            if action == "reset":
                return self.wearer.reset()
            return {"enrollment": self.wearer.status()}
        if self.wearer.session is not None and op in ("arm", "override"):
            raise ControlError(
                "refused", "enrolling: the hand stays relaxed and disarmed until the enrollment ends"
            )
        return self.hand.request(op, args)

    def _relax_for_enrollment(self) -> None:
        if self.wearer.session is not None:
            raise ControlError("refused", "an enrollment is already running")
        state = self.hand.gestures.state
        if state == "override":
            self.hand.request("release", {})
            state = self.hand.gestures.state
        if state == "armed":
            self.hand.request("disarm", {})


def _timed_classify(model: Classifier, samples: Any) -> tuple[Prediction, float]:
    """The prediction and the CPU time this thread spent on it (s): on a loaded machine the wall time
    also holds the waits for a core, which the device would not have."""
    started = time.thread_time()
    prediction = model.classify(samples)
    return prediction, time.thread_time() - started


_VOICE_EVENTS = {
    "no_voice_profile": "owner_unverified",
    "not_owner": "not_owner",
    "other_voice": "other_voice",
    "voice_unverified": "voice_unverified",
}
"""The record each voice rejection (owner-only, the other-voice bar) emits, by rejection reason."""


def _voice_rejection(
    outcome: Rejected,
    voice: tuple[float, float] | None,
    voice_problem: Callable[[], str],
    now: float,
) -> dict[str, Any] | None:
    """The record of a window turned away for its voice, or None when its reason is not a voice's: the
    match and the profile's threshold when the voice was measured, the confidence the bar required, and why
    a voice could not be measured."""
    event = _VOICE_EVENTS.get(outcome.reason)
    if event is None:
        return None
    record: dict[str, Any] = {
        "event": event,
        "word": outcome.word,
        "confidence": round(outcome.confidence, 4),
    }
    if outcome.reason in ("not_owner", "other_voice"):
        record.update(voice_match=outcome.voice_match, voice_threshold=voice[1] if voice else None)
    if outcome.reason in ("other_voice", "voice_unverified"):
        record["required"] = outcome.required
    if outcome.reason in ("no_voice_profile", "voice_unverified"):
        record["why"] = voice_problem()
    record["audio_t"] = round(now, 3)
    return record


def _load_speaker(config: Config, emit: logs.Emitter) -> SpeakerEncoder | None:
    """The speaker encoder for owner-only and the other-voice bar, when an enrollment is configured; None
    (recorded) without."""
    path = config.model.speaker_path
    if not config.decision.enrollment or not path:
        return None
    try:
        return SpeakerEncoder.load(path, config.model.threads)
    except ModelError as error:
        emit({"event": "speaker_model_refused", **error.context()})
        return None


def _load_model(config: Config, emit: logs.Emitter) -> Classifier:
    """The model, with its embedding when an enrollment is configured (without it if it has none)."""
    path, threads, xnnpack = config.model.path, config.model.threads, config.model.xnnpack
    if config.decision.enrollment:
        try:
            return Classifier.load(path, threads, xnnpack, embedding=True)
        except ModelError as error:
            if "embedding" not in str(error):
                raise
            emit({"event": "enrollment_refused", **error.context()})
    return Classifier.load(path, threads, xnnpack)


def _log_counters(emit: logs.Emitter) -> dict[str, int]:
    suppressed = emit.limiter.suppressed_total if emit.limiter is not None else 0
    return {"log_errors": emit.log_errors, "records_suppressed": suppressed}


async def _flush_summaries(emit: logs.Emitter) -> None:
    """The flood limiter's summaries go out once their window is over, even if nothing else is logged."""
    interval = emit.limiter.interval_s if emit.limiter is not None else 10.0
    while True:
        await asyncio.sleep(min(1.0, interval / 4))
        emit.flush_summaries()


def _describe(failure: BaseException) -> dict[str, Any]:
    if isinstance(failure, HanddError):
        return failure.context()
    return {
        "error": type(failure).__name__,
        "message": str(failure),
        "traceback": traceback.format_exception(failure)[-4:],
    }


def fatal(prog: str, message: str) -> None:
    """The one stderr line of a fatal error (what `systemctl status` shows). Never raises: stderr may be
    as broken as stdout."""
    text = " ".join(str(message).split())  # one line, whatever the message held
    with contextlib.suppress(OSError, ValueError):
        print(f"{prog}: {text}", file=sys.stderr, flush=True)


def _request_stop(stop: asyncio.Event, emit: logs.Emitter, signum: int) -> None:
    emit({"event": "signal", "signal": signal.Signals(signum).name})
    stop.set()


async def _stop_on(stop: asyncio.Event, hand: Hand) -> None:
    await stop.wait()
    hand.relax("shutdown")  # the record comes first; the actuator's own shutdown then writes the zeros
    raise _Shutdown


def open_bus(config: Config, clock: Callable[[], float], emit: logs.Emitter) -> I2CBus:
    if config.hardware.driver == "simulated":
        return FakeLTC2605(
            address=config.actuator.address,
            clock=clock,
            emit=emit,
            record_path=config.hardware.simulated_record or None,
        )
    bus = SMBusI2C(config.actuator.i2c_bus, config.actuator.address)
    record: dict[str, Any] = {"event": "i2c_open", "device": str(bus.path), "address": f"0x{bus.address:02x}"}
    warning = i2c_node.service_warning(bus.path)
    if warning:
        record["warning"] = warning
    emit(record)
    return bus


def unit_problem(
    config: Config, cgroup_file: Path = Path("/proc/self/cgroup"), dirs: tuple[Path, ...] = unit.UNIT_DIRS
) -> str | None:
    """Under systemd: why the unit's DeviceAllow= will not let the configured /dev/i2c-N open, or None."""
    if config.hardware.driver != "ltc2605" or "INVOCATION_ID" not in os.environ:
        return None
    name = unit.unit_of_this_process(cgroup_file)
    files = unit.unit_files(name, dirs) if name else []
    return unit.i2c_allowance_problem(config.actuator.i2c_bus, files) if files else None


def open_source(config: Config, emit: logs.Emitter) -> AudioSource:
    audio = config.audio
    if audio.source in ("wav", "stalling"):
        wav = WavSource(
            Path(audio.wav_path),
            loop=audio.loop,
            realtime=audio.realtime,
            chunk_samples=audio.capture.chunk_samples,
        )
        if audio.source == "stalling":
            return StallingSource(wav, audio.stall_after_s, audio.stall_for_s, emit)
        return wav
    return PyAudioSource(audio.capture, emit=emit)


def _configure_logs(config: Config | None) -> None:
    choice = config.log.format if config else "auto"
    logs.configure(json_output=None if choice == "auto" else choice == "json")


def main_run(config_path: Path | None, socket_path: Path | None) -> int:
    """`handd run`: the daemon as systemd starts it.

    Every fatal error ends with exactly one line on stderr (`fatal`) and an exit code the `stopped` record
    (when the pipeline started) carries too: 2 for a config, a model or a recording (``audio.source: wav``)
    that cannot be used, 1 for anything else.
    """
    logs.configure()
    emit = logs.Emitter()
    try:
        return _run(config_path, socket_path, emit)
    except Exception as error:  # a bug outside the pipeline: one line here, the details in the record
        emit({"event": "crash", **_describe(error)})
        fatal("handd", internal_error(error))
        return EXIT_ERROR


def _run(config_path: Path | None, socket_path: Path | None, emit: logs.Emitter) -> int:
    try:
        config = load_config(config_path or DEFAULT_CONFIG)
    except ConfigError as error:
        emit({"event": "config_error", **error.context()})
        fatal("handd", str(error))
        return EXIT_CONFIG
    _configure_logs(config)
    problem = unit_problem(config)
    if problem:
        emit(
            {
                "event": "config_error",
                "error": "config_error",
                "key_path": "actuator.i2c_bus",
                "message": problem,
            }
        )
        fatal("handd", problem)
        return EXIT_CONFIG
    emit.limiter = logs.RecordLimiter(
        config.log.routine_interval_s, config.log.routine_burst, config.log.routine_total
    )
    clock = AudioClock()
    path = socket_path or Path(config.control.socket_path)
    with contextlib.ExitStack() as stack:
        try:
            pipeline = stack.enter_context(start_up(config, path, emit, clock, Notifier.from_env()))
        except AudioError as error:  # the recording audio.wav_path names: bad input, as `handd replay` says
            emit({"event": error.code, **error.context()})
            fatal("handd", str(error))
            return EXIT_CONFIG
        except HanddError as error:
            emit({"event": "crash", **error.context()})
            fatal("handd", str(error))
            return EXIT_ERROR
        exit_code = asyncio.run(pipeline.run())
    if pipeline.failure is not None:
        fatal("handd", pipeline.failure)
    _report_log_errors(emit)
    return exit_code


@contextlib.contextmanager
def start_up(
    config: Config,
    socket_path: Path,
    emit: logs.Emitter,
    clock: AudioClock,
    notifier: Notifier,
    *,
    source: AudioSource | None = None,
    bus: I2CBus | None = None,
    live: bool = True,
) -> Iterator[Pipeline]:
    """`handd run`'s start-up, as a context: the `Pipeline`, with the socket, the audio source, the bus and
    their locks held until the context ends.

    In order: claim the control socket (`claim_socket`: a second daemon on this socket stops here, before
    anything), open the audio source (a bad recording fails here, before the bus is touched), take the
    board's bus lock (one daemon per board), open the bus. Each is registered for release the moment it is
    had, so a step that fails, or the end of the context, releases what was had in reverse order: close the
    bus, release the bus lock, close the source, release the socket's lock. The pipeline's own `run` stops
    capture, relaxes every channel and closes the bus and the socket first; the closes here are the same
    idempotent calls, for a context that ends without the pipeline having run (nothing written to the
    board then: the hand is as it was). Each lock outlasts what it guards, the socket's lock everything:
    nobody else may write to the board, or bind the socket, before the final relax and the socket's
    removal. A killed daemon's locks go with it (the kernel drops them).

    ``source``, ``bus``: hostile ones for the fault bench (`bench.faults`), adopted as if opened here (closed
    on the way out); None: from the config, as `handd run` opens them. ``live``: `Pipeline.live`.
    """
    with contextlib.ExitStack() as stack:
        socket_lock = claim_socket(socket_path)
        stack.callback(socket_lock.release)
        emit({"event": "socket_locked", "lock": str(socket_lock.path)})
        opened_source = source if source is not None else open_source(config, emit)
        stack.callback(opened_source.close)
        bus_lock = BusLock.acquire(bus_lock_path(config, socket_path))
        stack.callback(bus_lock.release)
        emit({"event": "bus_locked", "lock": str(bus_lock.path)})
        opened_bus = bus if bus is not None else open_bus(config, clock.now, emit)
        stack.callback(opened_bus.close)
        yield Pipeline(config, opened_source, opened_bus, emit, notifier, socket_path, clock=clock, live=live)


def _report_log_errors(emit: logs.Emitter, prog: str = "handd") -> None:
    """After the relax: say that the log lost records (stdout full or gone), once, on stderr."""
    if emit.log_errors:
        logs.quiet_broken_stdout()
        fatal(prog, f"{emit.log_errors} log records could not be written ({emit.last_log_error})")


def claim_socket(path: Path) -> BusLock:
    """Make the control socket ``path`` this daemon's until the returned lock is released (at exit).

    An exclusive, non-blocking `flock` on ``<socket>.lock`` (`socket_lock_path`) comes first, then
    `check_socket_free`: between daemons the check, the bind and the rename that follow (`ControlServer`)
    become one step. Without the lock two daemons started at the same instant on a free path both saw it
    free, both bound, and the later rename took the path: the other kept running with a socket nobody
    could reach, `handctl stop` included. The lock is `BusLock`'s flock (the hand and ops layers do not
    import each other; the daemon joins them), with the refusal in the socket's words: ``socket_in_use``,
    naming the path and the holder's pid. The check still runs under the lock: a daemon of an older
    version listens without it. The lock file is never removed, for the reason `BusLock.release` gives
    (a daemon that has just opened it would lock a file nobody else sees); under systemd it goes with the
    RuntimeDirectory when the unit stops.
    """
    lock_file = socket_lock_path(path)
    try:
        lock = BusLock.acquire(lock_file)
    except BusLockError as error:
        if error.held:
            raise _socket_held(path, lock_file, error.holder_pid) from None
        reason = error.__cause__.strerror if isinstance(error.__cause__, OSError) else str(error)
        raise ControlError("socket_error", f"cannot lock {path} ({lock_file}): {reason}") from error
    try:
        check_socket_free(path)
    except BaseException:
        lock.release()
        raise
    return lock


def _socket_held(path: Path, lock_file: Path, holder: int | None) -> ControlError:
    """The refusal when another daemon holds the socket's lock: listening already, or still starting."""
    whose = f"pid {holder}, lock {lock_file}" if holder else f"lock {lock_file}"
    try:
        check_socket_free(path)  # only looks: under another daemon's lock, nothing here is removed
    except ControlError as error:
        if error.code == "socket_in_use":
            return ControlError(
                "socket_in_use", f"another daemon is listening on {path} ({whose}); not starting a second one"
            )
    return ControlError(
        "socket_in_use",
        f"another daemon holds {path} and is starting up on it ({whose}); not starting a second one",
    )


def bus_lock_path(config: Config, socket_path: Path | None) -> Path:
    """The lock file of the configured DAC board (see `handd.hand.buslock.lock_path`)."""
    return lock_path(
        config.hardware.lock_dir,
        config.hardware.driver == "simulated",
        config.actuator.i2c_bus,
        config.actuator.address,
        socket_path,
    )


def main_replay(wav: Path, config_path: Path | None, realtime: bool = False) -> int:
    """`handd replay`: the whole pipeline over a recording with the simulated hand; JSON on stdout.

    Every error ends with one line on stderr and a record on stdout, as `main_run`'s do: 2 for a config, a
    recording or a model that cannot be used (each named), 1 for anything else (a board that will not open,
    an error in the run). An error nothing here expected is a ``crash`` record with its traceback and
    ``internal error: Type: message (while <step>)``, the step naming the file it was working on.
    """
    logs.configure(json_output=True)
    emit = logs.Emitter()
    try:
        return _replay(wav, config_path, realtime, emit)
    except Exception as error:  # a bug outside the pipeline: one line here, the details in the record
        emit({"event": "crash", **_describe(error)})
        fatal("handd replay", internal_error(error))
        return EXIT_ERROR


def _replay(wav: Path, config_path: Path | None, realtime: bool, emit: logs.Emitter) -> int:
    with noting_step(f"reading the config {config_path}"):
        try:
            config = load_config(config_path)
        except ConfigError as error:
            emit({"event": "config_error", **error.context()})
            fatal("handd replay", str(error))
            return EXIT_CONFIG
    config = dataclasses.replace(
        config,
        audio=dataclasses.replace(
            config.audio, source="wav", wav_path=str(wav), loop=False, realtime=realtime
        ),
        hardware=dataclasses.replace(config.hardware, driver="simulated"),
    )
    clock = AudioClock()
    record = config.hardware.simulated_record
    with contextlib.ExitStack() as opened:  # as `start_up`: what was opened is closed, in reverse order
        with noting_step(f"opening the recording {wav}"):
            try:
                source = open_source(config, emit)
            except HanddError as error:
                emit({"event": error.code, **error.context()})
                fatal("handd replay", str(error))
                return EXIT_CONFIG
        opened.callback(source.close)
        with noting_step(
            f"opening the simulated board's record {record!r}" if record else "opening the board"
        ):
            try:  # the simulated board's record file (hardware.simulated_record) may not open
                bus = open_bus(config, clock.now, emit)
            except HanddError as error:
                emit({"event": "crash", **error.context()})
                fatal("handd replay", str(error))
                return EXIT_ERROR
        opened.callback(bus.close)
        pipeline = Pipeline(
            config,
            source,
            bus,
            emit,
            Notifier.disabled(),
            None,
            flush_each_chunk=True,
            clock=clock,
            live=False,
        )
        exit_code = asyncio.run(pipeline.run())
    if pipeline.failure is not None:
        fatal("handd replay", pipeline.failure)
    _report_log_errors(emit, "handd replay")
    return exit_code


def main_relax(config_path: Path | None, runtime_dir: Path = RUNTIME_DIR) -> int:
    """`handd relax`: every DAC channel to code 0 at once, without the daemon (systemd's ExecStopPost).

    Closes the gap when the daemon was killed without its own shutdown (SIGKILL by the watchdog, the OOM
    killer): the board would otherwise hold its last codes until the next start relaxes it.
    It takes the board's bus lock first (waiting up to `RELAX_LOCK_WAIT_S` for a dying daemon to let go):
    a board another live daemon drives is left alone, since relaxing it would drop that daemon's grip.
    A lock that cannot even be opened does not stop the relax: this is the last safety net.

    Nor does a config that no longer loads (edited since the daemon started: the daemon runs on the file it
    read at start): the boards whose bus locks the daemon left in ``runtime_dir`` (`lock_name`, the real
    board's lock without ``hardware.lock_dir``) are relaxed instead, each under its lock; the config error is
    still said, in the same one stderr line. Without it a broken config kept the hand powered for good: the
    restarted daemon refuses the same config before it touches the bus.
    """
    logs.configure()
    emit = logs.Emitter()
    try:
        config = load_config(config_path or DEFAULT_CONFIG)
    except ConfigError as error:
        emit({"event": "config_error", **error.context()})
        return _relax_locked_boards(runtime_dir, error, emit)
    try:
        _relax_board(
            bus_lock_path(config, Path(config.control.socket_path)),
            lambda: open_bus(config, lambda: 0.0, emit),
            config.actuator.address,
            emit,
        )
    except HanddError as error:
        emit({"event": "relax_failed", **error.context()})
        fatal("handd relax", str(error))
        return EXIT_ERROR
    emit({"event": "relaxed", "address": config.actuator.address})
    return EXIT_OK


def _relax_board(lock_file: Path, open_board: Callable[[], I2CBus], address: int, emit: logs.Emitter) -> None:
    """One board's channels to 0 under its bus lock (`main_relax`); raises `HanddError` when it could not."""
    lock: BusLock | None = None
    try:
        try:
            lock = BusLock.acquire(lock_file, RELAX_LOCK_WAIT_S)
        except BusLockError as error:
            if error.held:
                raise
            emit({"event": "bus_lock_unavailable", **error.context()})
        bus = open_board()
        try:
            relax = frame(WRITE_UPDATE, ALL, 0)
            bus.write_block(address, relax[0], relax[1:])
        finally:
            bus.close()
    finally:
        if lock is not None:
            lock.release()


def _relax_locked_boards(runtime_dir: Path, problem: ConfigError, emit: logs.Emitter) -> int:
    """`main_relax` without a config: every real board a daemon locked in ``runtime_dir``, relaxed."""
    boards = []
    for lock_file in sorted(runtime_dir.glob("i2c-*.lock")):
        named = _LOCKED_BOARD.fullmatch(lock_file.name)
        if named and int(named[2], 16) in DEVICE_ADDRESSES:
            boards.append((lock_file, int(named[1]), int(named[2], 16)))
    relaxed, failed = [], []
    for lock_file, bus_number, address in boards:
        try:
            _relax_board(lock_file, functools.partial(SMBusI2C, bus_number, address), address, emit)
        except HanddError as error:
            emit({"event": "relax_failed", **error.context()})
            failed.append(f"i2c-{bus_number} 0x{address:02x}: {error}")
            continue
        emit({"event": "relaxed", "bus": bus_number, "address": address, "lock": str(lock_file)})
        relaxed.append(f"/dev/i2c-{bus_number} 0x{address:02x}")
    if not boards:
        fatal("handd relax", f"{problem}; no board's bus lock in {runtime_dir} to relax instead")
        return EXIT_CONFIG
    said = f"{problem}; relaxed the boards the daemon locked instead: {', '.join(relaxed) or 'none'}"
    fatal("handd relax", said + (f"; failed: {'; '.join(failed)}" if failed else ""))
    return EXIT_ERROR if failed else EXIT_OK
