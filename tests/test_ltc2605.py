"""LTC2605 framing (byte-exact), the smbus2 bus (no hardware), and the protocol-level fake."""

from __future__ import annotations

import errno
from typing import Any, ClassVar

import pytest
import smbus2

from handd.errors import I2CError
from handd.hand.ltc2605 import (
    ALL,
    GLOBAL_ADDRESS,
    NO_OP,
    POWER_DOWN,
    UPDATE,
    WRITE_INPUT,
    WRITE_INPUT_UPDATE_ALL,
    WRITE_UPDATE,
    FakeLTC2605,
    SMBusI2C,
    decode,
    frame,
)


def test_frames_are_command_channel_then_code_msb_first() -> None:
    assert frame(WRITE_UPDATE, 0, 0xABCD) == bytes([0x30, 0xAB, 0xCD])
    assert frame(WRITE_INPUT, 7, 0x0102) == bytes([0x07, 0x01, 0x02])
    assert frame(WRITE_INPUT_UPDATE_ALL, 4, 65535) == bytes([0x24, 0xFF, 0xFF])
    assert frame(UPDATE, ALL) == bytes([0x1F, 0x00, 0x00])
    assert frame(POWER_DOWN, 2) == bytes([0x42, 0x00, 0x00])
    assert frame(NO_OP, ALL) == bytes([0xFF, 0x00, 0x00])
    assert frame(WRITE_UPDATE, 1, 1) == bytes([0x31, 0x00, 0x01])  # not little-endian like an SMBus word
    assert decode(bytes([0x25, 0x12, 0x34])) == (0x2, 5, 0x1234)


@pytest.mark.parametrize(
    ("command", "channel", "code", "message"),
    [(0x5, 0, 0, "command"), (0x3, 8, 0, "channel"), (0x3, 0, 65536, "code"), (0x3, 0, -1, "code")],
)
def test_frame_refuses_what_the_part_does_not_define(
    command: int, channel: int, code: int, message: str
) -> None:
    with pytest.raises(ValueError, match=message):
        frame(command, channel, code)


def test_smbus_open_failure_is_an_i2c_error_with_errno() -> None:
    with pytest.raises(I2CError, match=r"cannot open /dev/i2c-250") as caught:
        SMBusI2C(250)
    assert caught.value.step == "open"
    assert caught.value.errno == errno.ENOENT


class RecordingSMBus:
    """Stands in for smbus2.SMBus (the library's class, not handd's code); fails like the kernel does."""

    instances: ClassVar[list[RecordingSMBus]] = []

    def __init__(self, bus: int) -> None:
        self.bus = bus
        self.messages: list[tuple[int, bytes]] = []
        self.fail_with: int | None = None
        self.closed = False
        RecordingSMBus.instances.append(self)

    def i2c_rdwr(self, *messages: Any) -> None:
        if self.fail_with is not None:
            raise OSError(self.fail_with, "Remote I/O error")
        self.messages += [(m.addr, bytes(m)) for m in messages]

    def write_word_data(self, *args: Any) -> None:
        raise AssertionError("SMBus word writes are little-endian: never for the LTC2605")

    def close(self) -> None:
        self.closed = True


def test_smbus_writes_one_raw_i2c_message_and_maps_errors(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(smbus2, "SMBus", RecordingSMBus)
    with SMBusI2C(1) as bus:
        word = frame(WRITE_UPDATE, 3, 0x1234)
        bus.write_block(0x41, word[0], word[1:])
        raw = RecordingSMBus.instances[-1]
        assert raw.bus == 1
        assert raw.messages == [(0x41, bytes([0x33, 0x12, 0x34]))]
        raw.fail_with = errno.EREMOTEIO
        with pytest.raises(
            I2CError, match=r"i2c write at 0x41: /dev/i2c-1: Remote I/O error \(errno 121\)"
        ) as e:
            bus.write_block(0x41, word[0], word[1:])
        assert (e.value.step, e.value.address, e.value.errno) == ("write", 0x41, 121)
    assert raw.closed


def fake(records: list[dict[str, Any]] | None = None, **kwargs: Any) -> FakeLTC2605:
    return FakeLTC2605(clock=lambda: 1.5, emit=records.append if records is not None else None, **kwargs)


def send(dac: FakeLTC2605, word: bytes, address: int = 0x41) -> None:
    dac.write_block(address, word[0], word[1:])


def test_write_input_waits_for_an_update() -> None:
    records: list[dict[str, Any]] = []
    dac = fake(records)
    send(dac, frame(WRITE_INPUT, 0, 1000))
    send(dac, frame(WRITE_INPUT, 1, 2000))
    assert dac.input_codes[:2] == [1000, 2000] and dac.outputs == [0] * 8
    assert records == []
    send(dac, frame(UPDATE, 0))
    assert dac.outputs[:2] == [1000, 0]
    assert records == [{"event": "dac", "channel": "A", "code": 1000, "audio_t": 1.5}]


def test_write_input_update_all_latches_every_channel_together() -> None:
    records: list[dict[str, Any]] = []
    dac = fake(records)
    send(dac, frame(WRITE_INPUT, 0, 100))
    send(dac, frame(WRITE_INPUT, 3, 300))
    send(dac, frame(WRITE_INPUT_UPDATE_ALL, 4, 400))
    assert dac.outputs == [100, 0, 0, 300, 400, 0, 0, 0]
    assert [(r["channel"], r["code"]) for r in records] == [("A", 100), ("D", 300), ("E", 400)]
    assert dac.frames == [bytes([0x00, 0, 100]), bytes([0x03, 1, 44]), bytes([0x24, 1, 144])]


def test_write_and_update_all_reports_every_channel() -> None:
    records: list[dict[str, Any]] = []
    dac = fake(records)
    send(dac, frame(WRITE_UPDATE, 2, 5000))
    send(dac, frame(WRITE_UPDATE, ALL, 0))
    assert dac.outputs == [0] * 8
    assert [(r["channel"], r["code"]) for r in records] == [("C", 5000)] + [(c, 0) for c in "ABCDEFGH"]


def test_power_down_grounds_the_output_and_update_powers_it_up() -> None:
    records: list[dict[str, Any]] = []
    dac = fake(records)
    send(dac, frame(WRITE_UPDATE, 1, 7000))
    send(dac, frame(POWER_DOWN, 1))
    assert dac.outputs[1] == 0 and dac.dac_codes[1] == 7000  # registers not disturbed
    assert records[-1] == {"event": "dac", "channel": "B", "code": 0, "audio_t": 1.5, "power_down": True}
    send(dac, frame(UPDATE, 1))
    assert dac.outputs[1] == 7000
    send(dac, frame(NO_OP, ALL))
    assert dac.outputs[1] == 7000


def test_global_address_answers_and_others_nack() -> None:
    dac = fake()
    send(dac, frame(WRITE_UPDATE, 0, 9), address=GLOBAL_ADDRESS)
    assert dac.outputs[0] == 9
    with pytest.raises(I2CError) as caught:
        send(dac, frame(WRITE_UPDATE, 0, 1), address=0x42)
    assert (caught.value.errno, caught.value.address) == (121, 0x42)
    assert dac.outputs[0] == 9


@pytest.mark.parametrize("data", [b"", b"\x00", b"\x00\x00\x00"], ids=["1 byte", "2 bytes", "4 bytes"])
def test_wrong_lengths_nack_and_change_nothing(data: bytes) -> None:
    dac = fake()
    with pytest.raises(I2CError) as caught:
        dac.write_block(0x41, 0x30, data)
    assert caught.value.errno == 121
    assert dac.frames == [] and dac.failed_writes == 1


def test_reserved_command_or_channel_nacks() -> None:
    dac = fake()
    for first in (0x50, 0x38):
        with pytest.raises(I2CError, match="reserved"):
            dac.write_block(0x41, first, b"\x00\x01")
    assert dac.frames == []


def test_fail_next_then_dead_then_revived() -> None:
    dac = fake()
    dac.fail_next(2, errno=errno.EIO)
    for _ in range(2):
        with pytest.raises(I2CError) as caught:
            send(dac, frame(WRITE_UPDATE, 0, 5))
        assert caught.value.errno == errno.EIO
    send(dac, frame(WRITE_UPDATE, 0, 5))
    dac.kill()
    with pytest.raises(I2CError, match="does not answer"):
        send(dac, frame(WRITE_UPDATE, 0, 6))
    assert dac.outputs[0] == 5
    dac.revive()
    send(dac, frame(WRITE_UPDATE, 0, 6))
    assert dac.outputs[0] == 6 and dac.failed_writes == 3


def test_random_failures_are_seeded() -> None:
    def pattern(seed: int) -> list[bool]:
        dac = fake(fail_probability=0.3, seed=seed)
        outcome = []
        for i in range(200):
            try:
                send(dac, frame(WRITE_UPDATE, i % 8, i))
                outcome.append(True)
            except I2CError:
                outcome.append(False)
        return outcome

    first = pattern(7)
    assert first == pattern(7)
    assert first != pattern(8)
    assert 30 < first.count(False) < 90


def test_closed_bus_refuses_writes() -> None:
    dac = fake()
    dac.close()
    with pytest.raises(I2CError, match="closed"):
        send(dac, frame(WRITE_UPDATE, 0, 1))
