"""Actuator task: the controller's DAC codes -> LTC2605 writes, without ever blocking the recognizer.

- `submit(codes)` stores the latest eight codes (A..H) and returns at once; older unsent codes are dropped
  (latest wins: only the newest pose matters to the hand).
- `run()` writes only channels whose code changed: one write-and-update (0x3) for a single channel; for
  several, write-input (0x0) for each and write-input + update-all (0x2) for the last, so the fingers move
  together; one write-and-update of all channels (0x3 / 0xF) when every channel gets the same code (relax).
  Updates are at least ``min_interval_s`` apart on the injected clock (pipeline audio time, so a replay is
  deterministic). A blocking bus (smbus2) is written through `asyncio.to_thread`; a non-blocking one (the
  fake) on the loop.
- An I2C error leaves the channels it touched "unknown" (rewritten next time) and is retried with
  exponential backoff (wall time: it waits for hardware). After ``fault_after_failures`` consecutive failures
  `on_fault()` is called once and the actuator only tries to write the relaxed codes; the first that goes
  through ends the fault (`on_recover()`), and codes submitted during the fault are dropped, never replayed.
- While a finger is driven and nothing changes, a no-op word (command 0xF) is written every
  ``keepalive_s``: without it a bus that dies under a held pose would go unnoticed (nothing is written on
  an unchanged pose) until the next change, up to ``max_on_s`` later. The no-op changes no register, and a
  failed one counts towards the fault like any write.
- `heartbeat()` is called every loop iteration, at least every ``idle_wake_s``; a loop stuck in a write stops
  calling it, which is what the systemd watchdog is for.
- `start()` relaxes every channel before anything else; the `finally` of `run()` and `relax_and_close()`
  write every channel to 0 (within a deadline, after any write still in flight) and close the bus.

Records: ``i2c_error`` (each failure until the fault, then only counted), ``i2c_fault``, ``i2c_recovered``,
``actuator_closed``.
"""

from __future__ import annotations

import asyncio
import contextlib
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

from handd.errors import ConfigError, I2CError
from handd.hand.ltc2605 import (
    ALL,
    CHANNELS,
    CODE_MAX,
    DEVICE_ADDRESSES,
    GLOBAL_ADDRESS,
    NO_OP,
    WRITE_INPUT,
    WRITE_INPUT_UPDATE_ALL,
    WRITE_UPDATE,
    I2CBus,
    frame,
)
from handd.settings import setting

Emit = Callable[[dict[str, Any]], None]
RELAX_ALL = frame(WRITE_UPDATE, ALL, 0)
KEEPALIVE = frame(NO_OP, 0, 0)
ZEROS: tuple[int, ...] = (0,) * len(CHANNELS)


@dataclass(frozen=True)
class ActuatorSettings:
    """The DAC board on the bus, and how the actuator task treats it."""

    i2c_bus: int = setting(1, "N of /dev/i2c-N", min=0, max=255)
    address: int = setting(0x41, "7-bit address of the LTC2605 (0x41: CA0-CA2 floating)", min=0x08, max=0x77)
    min_interval_s: float = setting(0.02, "shortest audio time between two DAC updates, s", min=0.0, max=10.0)
    retry_backoff_s: float = setting(
        0.05, "wait before the first retry after an I2C error, s", min=0.0, max=10.0
    )
    retry_backoff_max_s: float = setting(1.0, "longest wait between retries (doubling), s", min=0.0, max=60.0)
    fault_after_failures: int = setting(
        5, "consecutive I2C failures that put the hand in fault", min=1, max=1000
    )
    relax_deadline_s: float = setting(
        1.0, "time allowed to relax every channel at shutdown, s", min=0.01, max=30.0
    )
    idle_wake_s: float = setting(
        0.25, "the loop wakes (and heartbeats) at least this often, s", min=0.01, max=10.0
    )
    keepalive_s: float = setting(
        1.0,
        "while a finger is driven and nothing changes, a no-op is written this often, so that a dead bus "
        "under a held pose is found (0: never), s",
        min=0.0,
        max=60.0,
    )

    def check(self, key_path: str) -> None:
        path = f"{key_path}.address" if key_path else "address"
        shown = f"0x{self.address:02x} ({self.address})"
        if self.address == GLOBAL_ADDRESS:
            raise ConfigError(
                path,
                f"{shown} is the LTC2605 global address, which every LTC2605 on the bus answers; "
                f"never a device address (use the one CA0-CA2 select: {_address_ranges()})",
                self.address,
            )
        if self.address not in DEVICE_ADDRESSES:
            raise ConfigError(
                path,
                f"{shown} is not an LTC2605 address; CA0-CA2 select one of {_address_ranges()} "
                "(0x41: all three floating)",
                self.address,
            )


def _address_ranges() -> str:
    return ", ".join(f"0x{high}0-0x{high}{3 if high < 7 else 2}" for high in range(1, 8))


class Actuator:
    """The asyncio actuator task; see the module docstring."""

    def __init__(
        self,
        bus: I2CBus,
        settings: ActuatorSettings | None = None,
        clock: Callable[[], float] = lambda: 0.0,
        emit: Emit | None = None,
        on_fault: Callable[[], None] | None = None,
        heartbeat: Callable[[], None] | None = None,
        *,
        on_recover: Callable[[], None] | None = None,
    ) -> None:
        self._bus = bus
        self.settings = settings or ActuatorSettings()
        self._clock = clock
        self._emit: Emit = emit or (lambda record: None)
        self._on_fault = on_fault or (lambda: None)
        self._heartbeat = heartbeat or (lambda: None)
        self._on_recover = on_recover or (lambda: None)
        self._blocking = bool(getattr(bus, "blocking", True))
        self._pending: tuple[int, ...] = ZEROS
        self._written: list[int | None] = [None] * len(CHANNELS)  # None: unknown, rewrite it
        self._submitted = 0
        self._handled = 0  # submissions the loop has dealt with (written, or held back by the rate limit)
        self._last_update_t: float | None = None
        self._last_write_t: float | None = None  # the last write that went through, keep-alives included
        self._retry_at = 0.0  # loop time before which no write is tried (backoff)
        self._wake = asyncio.Event()
        self._progress = asyncio.Event()
        self._service_lock = asyncio.Lock()  # flush() services itself when run() is not going
        self._bus_lock = threading.Lock()  # one transfer at a time, and none after the final relax
        self._inflight: asyncio.Future[None] | None = None
        self._close_task: asyncio.Future[bool] | None = None
        self._running = False
        self._closing = False
        self._closed = False
        self.faulted = False
        self.writes = 0
        """Frames the bus accepted."""
        self.updates = 0
        """Batches written (one per change of the outputs)."""
        self.i2c_errors = 0
        self.consecutive_failures = 0
        self.keepalives = 0
        """No-op words written under a held pose (see the module docstring)."""

    # the producer side
    def submit(self, codes: Sequence[int]) -> None:
        """The codes to drive (index i = DAC channel A..H; missing channels 0). Never blocks; latest wins."""
        if len(codes) > len(CHANNELS):
            raise ValueError(f"the LTC2605 has {len(CHANNELS)} channels, got {len(codes)} codes")
        for code in codes:
            if not 0 <= code <= CODE_MAX:
                raise ValueError(f"DAC code {code} is not 0..{CODE_MAX}")
        self._pending = tuple(int(c) for c in codes) + (0,) * (len(CHANNELS) - len(codes))
        self._submitted += 1
        self._wake.set()

    async def flush(self) -> bool:
        """Wait until every code submitted so far is written, or held back by the rate limit until a later
        submit. Works with or without `run()` going. False if the actuator is faulted or closing."""
        loop = asyncio.get_running_loop()
        target = self._submitted
        await asyncio.sleep(0)  # let a run() task that was just created start (the fake never yields)
        while self._handled < target:
            if self.faulted or self._closing:
                return False
            if self._running:
                self._progress.clear()
                await self._progress.wait()
                continue
            async with self._service_lock:
                await self._service(loop)
            if self._handled < target:
                await asyncio.sleep(max(0.0, self._retry_at - loop.time()))
        return not self.faulted

    def status(self) -> dict[str, Any]:
        """For handctl: what is on the outputs (None: unknown after an error), and the I2C counters."""
        return {
            "codes": list(self._written),
            "pending": list(self._pending),
            "writes": self.writes,
            "updates": self.updates,
            "i2c_errors": self.i2c_errors,
            "keepalives": self.keepalives,
            "consecutive_failures": self.consecutive_failures,
            "faulted": self.faulted,
            "closed": self._closed,
        }

    # the task
    async def start(self) -> bool:
        """Relax every channel before anything else. False: the bus failed ``fault_after_failures`` times,
        the actuator is in fault and `run()` keeps trying to relax."""
        while True:
            try:
                await self._write([RELAX_ALL], relax=True)
            except _Dropped:
                return False
            except I2CError as error:
                self._failed(error, list(range(len(CHANNELS))))
                if self.faulted:
                    return False
                await asyncio.sleep(self._backoff_s())
            else:
                self._succeeded(ZEROS, list(range(len(CHANNELS))))
                return True

    async def run(self) -> None:
        """Write changes until cancelled or closed; the `finally` relaxes every channel and closes the bus.
        (A task cancelled before it ever ran cannot run its `finally`: the owner still calls
        `relax_and_close()` on the way out.)"""
        self._running = True
        loop = asyncio.get_running_loop()
        try:
            while not self._closing:
                self._heartbeat()
                self._wake.clear()
                async with self._service_lock:
                    await self._service(loop)
                self._progress.set()
                if self._closing:
                    break
                timeout = self.settings.idle_wake_s
                if self._retry_at > loop.time():
                    timeout = min(timeout, self._retry_at - loop.time())
                # asyncio.timeout, not wait_for: on 3.11 wait_for can swallow a cancellation that arrives
                # just as the wait completes, and the task would never stop.
                with contextlib.suppress(TimeoutError):
                    async with asyncio.timeout(timeout):
                        await self._wake.wait()
        finally:
            self._running = False
            self._progress.set()
            await self.relax_and_close()

    async def relax_and_close(self, deadline_s: float | None = None) -> bool:
        """Every channel to 0 (write-and-update all) within ``deadline_s``, then close the bus. Idempotent.
        True if the relax went through."""
        if self._close_task is None:
            self._close_task = asyncio.ensure_future(
                self._relax_and_close(deadline_s or self.settings.relax_deadline_s)
            )
        # Shielded: a second cancellation of the caller must not stop the relax half-way.
        return await asyncio.shield(self._close_task)

    async def _relax_and_close(self, deadline_s: float) -> bool:
        loop = asyncio.get_running_loop()
        deadline = loop.time() + deadline_s
        self._closing = True
        self._wake.set()
        inflight = self._inflight
        if inflight is not None and not inflight.done():
            await asyncio.wait({inflight}, timeout=max(0.0, deadline - loop.time()))
        if inflight is not None and inflight.done() and not inflight.cancelled():
            inflight.exception()  # seen: a failed last write is superseded by the relax below
        relaxed = False
        while True:
            try:
                async with asyncio.timeout_at(max(deadline, loop.time() + 0.001)):
                    await self._write([RELAX_ALL], relax=True)
            except I2CError as error:
                self._failed(error, list(range(len(CHANNELS))), report_fault=False)
                wait_s = self._backoff_s()
                if loop.time() + wait_s >= deadline:
                    break
                await asyncio.sleep(wait_s)
            except TimeoutError:
                break
            else:
                self._succeeded(ZEROS, list(range(len(CHANNELS))))
                relaxed = True
                break
        # A write stuck past the deadline must not block the loop: close without the lock then.
        locked = self._bus_lock.acquire(timeout=max(0.0, deadline - loop.time()))
        self._closed = True
        try:
            self._bus.close()
        except (OSError, I2CError) as error:
            self._emit({"event": "i2c_error", "step": "close", "message": str(error)})
        finally:
            if locked:
                self._bus_lock.release()
        self._emit({"event": "actuator_closed", "relaxed": relaxed, "audio_t": round(self._clock(), 3)})
        return relaxed

    async def _service(self, loop: asyncio.AbstractEventLoop) -> None:
        seen = self._submitted
        if loop.time() < self._retry_at:
            return  # backing off; the loop wakes when it is over
        target = ZEROS if self.faulted else self._pending
        changed = [n for n in range(len(CHANNELS)) if self._written[n] != target[n]]
        now = self._clock()
        if not changed:
            self._handled = seen
            await self._keepalive(now)
            return
        if (
            not self.faulted
            and self._last_update_t is not None
            and now - self._last_update_t < self.settings.min_interval_s
        ):
            self._handled = seen  # held back: a later submit (the clock has moved on) writes it
            return
        try:
            await self._write(_frames(target, changed), relax=self.faulted)
        except _Dropped:
            return
        except I2CError as error:
            self._failed(error, changed)
            return
        self._succeeded(target, changed)
        self._handled = seen

    async def _keepalive(self, now: float) -> None:
        every = self.settings.keepalive_s
        idle_s = now - (self._last_write_t if self._last_write_t is not None else now)
        if self.faulted or not every or idle_s < every or not any(self._written):
            return
        try:
            await self._write([KEEPALIVE], relax=False)
        except _Dropped:
            return
        except I2CError as error:
            self._failed(error, [])
            return
        self._last_write_t = now
        self.keepalives += 1
        self.consecutive_failures = 0
        self._retry_at = 0.0

    # writes and their bookkeeping
    async def _write(self, frames: list[bytes], relax: bool) -> None:
        if not self._blocking:
            self._write_now(frames, relax)
            return
        inflight = asyncio.ensure_future(asyncio.to_thread(self._write_now, frames, relax))
        self._inflight = inflight
        # Shielded: a thread cannot be stopped; on cancellation the final relax waits for it instead.
        await asyncio.shield(inflight)

    def _write_now(self, frames: list[bytes], relax: bool) -> None:
        with self._bus_lock:
            if self._closed or (self._closing and not relax):
                raise _Dropped
            for word in frames:
                self._bus.write_block(self.settings.address, word[0], word[1:])
                self.writes += 1

    def _succeeded(self, codes: Sequence[int], changed: list[int]) -> None:
        for n in changed:
            self._written[n] = codes[n]
        self._last_update_t = self._last_write_t = self._clock()
        self.updates += 1
        if self.faulted:
            self.faulted = False
            self._pending = ZEROS  # codes submitted during the fault are stale: never replay them
            self._emit(
                {"event": "i2c_recovered", "i2c_errors": self.i2c_errors, "audio_t": round(self._clock(), 3)}
            )
            self._on_recover()
        self.consecutive_failures = 0
        self._retry_at = 0.0

    def _failed(self, error: I2CError, changed: list[int], report_fault: bool = True) -> None:
        for n in changed:
            self._written[n] = None  # the input register may hold a half-written value
        self.i2c_errors += 1
        self.consecutive_failures += 1
        loop = asyncio.get_running_loop()
        self._retry_at = loop.time() + self._backoff_s()
        if not self.faulted:
            self._emit(
                {
                    "event": "i2c_error",
                    **error.context(),
                    "consecutive_failures": self.consecutive_failures,
                    "audio_t": round(self._clock(), 3),
                }
            )
        if (
            report_fault
            and not self.faulted
            and self.consecutive_failures >= self.settings.fault_after_failures
        ):
            self.faulted = True
            self._written = [None] * len(CHANNELS)  # relax every channel, not only the ones that failed
            self._emit(
                {
                    "event": "i2c_fault",
                    "consecutive_failures": self.consecutive_failures,
                    "address": self.settings.address,
                    "audio_t": round(self._clock(), 3),
                }
            )
            self._on_fault()

    def _backoff_s(self) -> float:
        s = self.settings
        return float(
            min(s.retry_backoff_max_s, s.retry_backoff_s * 2 ** max(0, self.consecutive_failures - 1))
        )


class _Dropped(Exception):
    """A change not written because the final relax has begun (not a bus failure)."""


def _frames(codes: Sequence[int], changed: list[int]) -> list[bytes]:
    """The fewest frames that latch ``codes`` on the ``changed`` channels together."""
    if len(changed) == 1:
        n = changed[0]
        return [frame(WRITE_UPDATE, n, codes[n])]
    if len(set(codes)) == 1:
        return [frame(WRITE_UPDATE, ALL, codes[0])]
    *first, last = changed
    return [frame(WRITE_INPUT, n, codes[n]) for n in first] + [
        frame(WRITE_INPUT_UPDATE_ALL, last, codes[last])
    ]
