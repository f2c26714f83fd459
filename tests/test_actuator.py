"""The actuator task against the fake LTC2605: start-up relax, write-on-change, batching, rate limit,
I2C faults, and every way out leaving all channels at 0."""

from __future__ import annotations

import asyncio
import threading
import time
from collections.abc import Awaitable, Callable
from dataclasses import replace
from typing import Any, TypeVar

import pytest

from handd.errors import I2CError
from handd.hand.actuator import Actuator, ActuatorSettings
from handd.hand.ltc2605 import FakeLTC2605, decode

FAST = ActuatorSettings(
    retry_backoff_s=0.001, retry_backoff_max_s=0.004, idle_wake_s=0.01, fault_after_failures=4
)
T = TypeVar("T")
GUARD_S = 10.0  # only a hang guard: no test depends on how long anything takes


class Clock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


class Rig:
    def __init__(
        self, settings: ActuatorSettings = FAST, write_delay_s: float | None = None, **fake: Any
    ) -> None:
        self.clock = Clock()
        self.records: list[dict[str, Any]] = []
        self.dac = FakeLTC2605(clock=self.clock, emit=self.records.append, **fake)
        self.slow = SlowBus(self.dac, write_delay_s) if write_delay_s is not None else None
        self.faults = 0
        self.beats = 0
        self.faulted = asyncio.Event()
        self.actuator = Actuator(
            self.slow or self.dac,
            settings,
            clock=self.clock,
            emit=self.records.append,
            on_fault=self._on_fault,
            heartbeat=self._beat,
        )

    def _on_fault(self) -> None:
        self.faults += 1
        self.faulted.set()

    def _beat(self) -> None:
        self.beats += 1

    def events(self, name: str) -> list[dict[str, Any]]:
        return [r for r in self.records if r["event"] == name]

    def commands(self) -> list[tuple[int, int, int]]:
        return [decode(word) for word in self.dac.frames]


class SlowBus:
    """A blocking bus (written from a thread, like smbus2) in front of the fake part."""

    blocking = True

    def __init__(self, dac: FakeLTC2605, delay_s: float) -> None:
        self.dac = dac
        self.delay_s = delay_s
        self.threads: set[str] = set()
        self.writing = threading.Event()

    def write_block(self, address: int, command: int, data: bytes) -> None:
        self.threads.add(threading.current_thread().name)
        self.writing.set()
        time.sleep(self.delay_s)
        self.dac.write_block(address, command, data)

    def close(self) -> None:
        self.dac.close()


async def cancel(task: asyncio.Task[None]) -> None:
    """Cancel the actuator task and check that it really stopped (a swallowed cancellation hangs it)."""
    task.cancel()
    done, _ = await asyncio.wait({task}, timeout=GUARD_S)
    assert task in done, "the actuator task did not stop when cancelled"
    assert task.cancelled()


async def guarded(body: Awaitable[T]) -> T:
    async with asyncio.timeout(GUARD_S):
        return await body


def running(rig: Rig, body: Callable[[asyncio.Task[None]], Awaitable[None]]) -> None:
    async def main() -> None:
        assert await rig.actuator.start()
        task = asyncio.create_task(rig.actuator.run(), name="actuator")
        try:
            async with asyncio.timeout(GUARD_S):
                await body(task)
        finally:
            await cancel(task)

    asyncio.run(main())


FIST = (49151, 49151, 49151, 49151, 49151, 0, 0, 0)


def test_start_relaxes_every_channel_first() -> None:
    rig = Rig()
    rig.dac.input_codes = [123] * 8
    rig.dac.dac_codes = [123] * 8  # whatever the part held before the daemon started
    asyncio.run(rig.actuator.start())
    assert rig.dac.frames == [bytes([0x3F, 0, 0])]
    assert [(r["channel"], r["code"]) for r in rig.events("dac")] == [(c, 0) for c in "ABCDEFGH"]
    assert rig.dac.outputs == [0] * 8


def test_writes_only_changes_and_batches_them() -> None:
    rig = Rig(ActuatorSettings(min_interval_s=0.0, idle_wake_s=0.01))

    async def body(task: asyncio.Task[None]) -> None:
        act = rig.actuator
        act.submit(FIST)
        assert await act.flush()
        fist_frames = rig.commands()[1:]
        assert fist_frames == [(0x0, n, 49151) for n in range(4)] + [(0x2, 4, 49151)]
        assert rig.dac.outputs == list(FIST)
        act.submit(FIST)  # the same codes again: nothing to write
        assert await act.flush()
        assert len(rig.dac.frames) == 6
        act.submit((49151, 0, 49151, 49151, 49151))  # one channel: write-and-update, missing channels 0
        assert await act.flush()
        assert rig.commands()[-1] == (0x3, 1, 0)
        act.submit((0,) * 8)  # everything to the same code: one all-channel frame
        assert await act.flush()
        assert rig.commands()[-1] == (0x3, 0xF, 0)
        assert rig.dac.outputs == [0] * 8
        assert act.status()["codes"] == [0] * 8
        assert act.status()["updates"] == 4  # start + three changes

    running(rig, body)
    assert rig.beats > 0


def test_rate_limit_on_the_injected_clock_latest_wins() -> None:
    rig = Rig(ActuatorSettings(min_interval_s=0.02, idle_wake_s=0.01))

    async def body(task: asyncio.Task[None]) -> None:
        act = rig.actuator
        rig.clock.t = 1.0
        act.submit((100,))
        assert await act.flush()
        assert rig.dac.outputs[0] == 100
        for t, code in ((1.005, 200), (1.010, 300), (1.015, 400)):  # all inside 20 ms of audio time
            rig.clock.t = t
            act.submit((code,))
            assert await act.flush()
            assert rig.dac.outputs[0] == 100
        rig.clock.t = 1.021
        act.submit((400,))
        assert await act.flush()
        assert rig.dac.outputs[0] == 400
        latched = [r["code"] for r in rig.events("dac") if r["channel"] == "A"]
        assert latched == [0, 100, 400]  # 200 and 300 were superseded before they could be sent
        assert [r["audio_t"] for r in rig.events("dac") if r["channel"] == "A"][-1] == 1.021

    running(rig, body)


def test_random_errors_are_retried_then_a_dead_bus_faults_and_recovers_relaxed() -> None:
    rig = Rig(
        ActuatorSettings(
            min_interval_s=0.0, retry_backoff_s=0.001, retry_backoff_max_s=0.004, fault_after_failures=50
        ),
        fail_probability=0.3,
        seed=3,
    )

    async def body(task: asyncio.Task[None]) -> None:
        act = rig.actuator
        for step in range(1, 41):  # a ramp, the way the slew limit sends it
            rig.clock.t = step * 0.064
            codes = tuple(min(49151, step * 1500) for _ in range(5))
            act.submit(codes)
            assert await act.flush()
            assert rig.dac.outputs[:5] == list(codes)
        assert act.i2c_errors > 0 and not act.faulted and rig.faults == 0
        assert len(rig.events("i2c_error")) == act.i2c_errors
        assert rig.events("i2c_error")[0]["errno"] == 121

        # the bus dies mid-gesture
        rig.dac.fail_probability = 0.0
        rig.dac.kill()
        act.submit((0, 0, 0, 0, 0))
        await rig.faulted.wait()
        assert act.faulted and act.status()["faulted"] and rig.faults == 1
        assert len(rig.events("i2c_fault")) == 1
        assert not task.done()  # no crash
        act.submit(FIST)  # submitted during the fault: must never be replayed
        assert await act.flush() is False
        errors_while_dead = act.i2c_errors
        while act.i2c_errors < errors_while_dead + 5:  # it keeps probing, quietly
            await asyncio.sleep(0.005)
        assert rig.faults == 1

        rig.dac.revive()
        while act.faulted:
            await asyncio.sleep(0.005)
        assert rig.dac.outputs == [0] * 8
        assert rig.dac.frames[-1] == bytes([0x3F, 0, 0])
        assert len(rig.events("i2c_recovered")) == 1
        for _ in range(5):
            await asyncio.sleep(0.01)
        assert rig.dac.outputs == [0] * 8  # the stale fist stayed dropped
        rig.clock.t += 1.0
        act.submit((1000,))  # a new command after the recovery is written
        assert await act.flush()
        assert rig.dac.outputs[0] == 1000

    running(rig, body)


def test_dead_bus_at_start_faults_without_raising_and_run_relaxes_on_return() -> None:
    rig = Rig()
    rig.dac.kill()

    async def main() -> None:
        assert await rig.actuator.start() is False
        assert rig.faults == 1 and rig.actuator.faulted
        task = asyncio.create_task(rig.actuator.run())
        rig.dac.revive()
        while rig.actuator.faulted:
            await asyncio.sleep(0.005)
        assert rig.dac.frames == [bytes([0x3F, 0, 0])]
        await cancel(task)

    asyncio.run(guarded(main()))


@pytest.mark.parametrize("threaded", [False, True], ids=["fake on the loop", "blocking bus in a thread"])
def test_cancellation_mid_gesture_leaves_every_channel_at_zero(threaded: bool) -> None:
    rig = Rig(
        ActuatorSettings(min_interval_s=0.0, idle_wake_s=0.01), write_delay_s=0.002 if threaded else None
    )

    async def main() -> None:
        act = rig.actuator
        await act.start()
        task = asyncio.create_task(act.run())
        act.submit(FIST)
        assert await act.flush()
        assert rig.dac.outputs == list(FIST)
        if rig.slow is not None:
            rig.slow.writing.clear()
        act.submit((60000,) * 5)  # a new pose, cancelled while (for the threaded bus) its write is in flight
        await asyncio.sleep(0)
        while rig.slow is not None and not rig.slow.writing.is_set():
            await asyncio.sleep(0.001)
        await cancel(task)
        assert await act.relax_and_close(0.5)  # the daemon's own call afterwards: already done, still True

    asyncio.run(guarded(main()))
    assert rig.dac.outputs == [0] * 8
    assert decode(rig.dac.frames[-1]) == (0x3, 0xF, 0)
    assert rig.actuator.status()["closed"]
    assert any(r["event"] == "actuator_closed" and r["relaxed"] for r in rig.records)
    with pytest.raises(I2CError, match="closed"):
        rig.dac.write_block(0x41, 0x30, b"\x00\x01")  # the bus was closed
    if rig.slow is not None:
        assert rig.slow.threads and threading.main_thread().name not in rig.slow.threads
        codes = [decode(word)[2] for word in rig.dac.frames]
        assert 60000 in codes  # the write in flight at the cancel went out, and the relax came after it


def test_relax_and_close_gives_up_at_its_deadline_on_a_dead_bus() -> None:
    rig = Rig()

    async def main() -> bool:
        await rig.actuator.start()
        rig.actuator.submit(FIST)
        rig.dac.kill()
        return await rig.actuator.relax_and_close(0.05)

    assert asyncio.run(guarded(main())) is False
    assert rig.actuator.status()["closed"]
    assert any(r["event"] == "actuator_closed" and not r["relaxed"] for r in rig.records)


def test_submit_refuses_bad_codes() -> None:
    act = Actuator(FakeLTC2605())
    with pytest.raises(ValueError, match="65536"):
        act.submit((65536,))
    with pytest.raises(ValueError, match="8 channels"):
        act.submit((0,) * 9)


def test_settings_ranges() -> None:
    from handd.errors import ConfigError
    from handd.settings import build

    assert build(ActuatorSettings, {"address": 0x10}).address == 0x10
    with pytest.raises(ConfigError, match=r"actuator\.address: 128 is above the maximum 119"):
        build(ActuatorSettings, {"address": 128}, "actuator")
    with pytest.raises(ConfigError, match=r"actuator\.fault_after_failures: 0 is below the minimum 1"):
        build(ActuatorSettings, {"fault_after_failures": 0}, "actuator")


class BreakingBus:
    """The fake part behind a bus that breaks after a given number of transfers, until healed."""

    blocking = False

    def __init__(self, dac: FakeLTC2605) -> None:
        self.dac = dac
        self.calls = 0
        self.break_at: int | None = None

    def write_block(self, address: int, command: int, data: bytes) -> None:
        self.calls += 1
        if self.break_at is not None and self.calls >= self.break_at:
            raise I2CError("write", address, 121, "broken")
        self.dac.write_block(address, command, data)

    def close(self) -> None:
        self.dac.close()


def test_a_batch_broken_half_way_never_latches_its_stale_half_later() -> None:
    dac = FakeLTC2605()
    bus = BreakingBus(dac)
    settings = ActuatorSettings(min_interval_s=0.0, retry_backoff_s=0.001, retry_backoff_max_s=0.002,
                                fault_after_failures=1000, idle_wake_s=0.01)  # fmt: skip
    act = Actuator(bus, settings)

    async def main() -> None:
        await act.start()
        task = asyncio.create_task(act.run())
        bus.break_at = bus.calls + 2  # A's write-input goes through, B's write-input + update-all fails
        act.submit((100, 200))
        while act.i2c_errors == 0:
            await asyncio.sleep(0.001)
        assert dac.input_codes[0] == 100 and dac.outputs[:2] == [0, 0]
        act.submit((0, 300))  # A back to what its output shows; its input register still holds 100
        bus.break_at = None
        assert await act.flush()
        act.submit((0, 300, 5, 6))  # an update-all must not latch the stale 100 onto A
        assert await act.flush()
        assert dac.outputs == [0, 300, 5, 6, 0, 0, 0, 0]
        await cancel(task)

    asyncio.run(guarded(main()))


def test_a_bus_that_dies_under_a_held_pose_is_found_by_the_keepalive() -> None:
    # Before the keep-alive nothing was written while the pose held, so a dead bus went unnoticed until the
    # next change (up to max_on_s later): no fault, the fingers driven, handctl status saying all is well.
    rig = Rig()

    async def body(task: asyncio.Task[None]) -> None:
        act = rig.actuator
        act.submit((40000, 40000))
        assert await act.flush()
        for step in range(1, 7):  # 1.5 s of a held pose on a live bus: a no-op, and nothing else changes
            rig.clock.t = step * 0.25
            act.submit((40000, 40000))
            await asyncio.sleep(0.005)
        assert [c for c in rig.commands() if c[0] == 0xF] and act.keepalives >= 1
        assert rig.dac.outputs == [40000, 40000] + [0] * 6
        rig.dac.kill()  # the pose holds; nothing new is submitted
        for step in range(7, 200):
            rig.clock.t = step * 0.25  # the injected clock runs on; keepalive_s is 1 s
            act.submit((40000, 40000))
            await asyncio.sleep(0.005)
            if rig.faults:
                break
        assert rig.faults == 1 and act.faulted
        assert rig.events("i2c_fault")
        rig.dac.revive()
        while act.faulted:
            await asyncio.sleep(0.005)
        assert rig.dac.outputs == [0] * 8

    running(rig, body)


def test_no_keepalive_while_relaxed_or_when_off() -> None:
    for settings, pose in ((FAST, (0,)), (replace(FAST, keepalive_s=0.0), (40000,))):
        rig = Rig(settings)

        async def body(task: asyncio.Task[None], rig: Rig = rig, pose: tuple[int, ...] = pose) -> None:
            for step in range(12):
                rig.clock.t = step * 0.5
                rig.actuator.submit(pose)
                assert await rig.actuator.flush()
                await asyncio.sleep(0.002)

        running(rig, body)
        assert not [c for c in rig.commands() if c[0] == 0xF]
