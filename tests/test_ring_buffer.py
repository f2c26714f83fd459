"""Ring buffer: wraparound, chunks bigger than the ring, absolute indexing, against a plain list model."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from handd.listen.ring_buffer import RingBuffer


def test_read_last_across_the_wrap() -> None:
    ring = RingBuffer(5)
    ring.write(np.array([1, 2, 3]))
    ring.write(np.array([4, 5, 6, 7]))  # wraps: holds 3..7
    assert ring.total_written == 7
    assert ring.oldest_index == 2
    assert len(ring) == 5
    assert ring.read_last(5).tolist() == [3, 4, 5, 6, 7]
    assert ring.read_last(2).tolist() == [6, 7]
    assert ring.read_last(0).tolist() == []


def test_a_chunk_bigger_than_the_ring_keeps_its_tail() -> None:
    ring = RingBuffer(4)
    ring.write(np.array([1, 2]))
    ring.write(np.arange(10, 21))
    assert ring.read_last(4).tolist() == [17, 18, 19, 20]
    ring.write(np.array([99]))
    assert ring.read_last(4).tolist() == [18, 19, 20, 99]
    assert ring.read_range(ring.total_written - 4, ring.total_written).tolist() == [18, 19, 20, 99]


def test_read_range_by_absolute_index() -> None:
    ring = RingBuffer(6, dtype=np.int16)
    ring.write(np.arange(100, dtype=np.int16))
    assert ring.read_range(95, 98).tolist() == [95, 96, 97]
    assert ring.read_range(94, 100).tolist() == [94, 95, 96, 97, 98, 99]
    assert ring.read_range(97, 97).tolist() == []
    assert ring.read_range(95, 98).dtype == np.int16


def test_reads_are_copies() -> None:
    ring = RingBuffer(4)
    ring.write(np.array([1.0, 2.0]))
    got = ring.read_last(2)
    got[0] = 42.0
    assert ring.read_last(2).tolist() == [1.0, 2.0]


@pytest.mark.parametrize(
    ("start", "end", "match"),
    [(93, 96, "not held"), (96, 101, "not held"), (98, 96, "ends before")],
)
def test_read_range_outside_what_is_held_is_refused(start: int, end: int, match: str) -> None:
    ring = RingBuffer(6)
    ring.write(np.arange(100.0))
    with pytest.raises(ValueError, match=match):
        ring.read_range(start, end)


def test_bad_arguments_are_refused() -> None:
    with pytest.raises(ValueError, match="capacity must be positive"):
        RingBuffer(0)
    ring = RingBuffer(3)
    ring.write(np.array([1.0, 2.0]))
    with pytest.raises(ValueError, match="the ring holds 2"):
        ring.read_last(3)
    with pytest.raises(ValueError, match="1-D"):
        ring.write(np.zeros((2, 2)))


@settings(max_examples=300, deadline=None)
@given(
    capacity=st.integers(min_value=1, max_value=40),
    chunks=st.lists(st.integers(min_value=0, max_value=90), max_size=25),
    data=st.data(),
)
def test_matches_a_list_model(capacity: int, chunks: list[int], data: st.DataObject) -> None:
    ring = RingBuffer(capacity, dtype=np.int64)
    model: list[int] = []
    for size in chunks:
        chunk = np.arange(len(model), len(model) + size, dtype=np.int64) * 7 % 1000
        ring.write(chunk)
        model.extend(chunk.tolist())
        held = min(len(model), capacity)
        assert ring.total_written == len(model)
        assert len(ring) == held
        assert ring.read_last(held).tolist() == model[len(model) - held :]
        n = data.draw(st.integers(min_value=0, max_value=held))
        assert ring.read_last(n).tolist() == model[len(model) - n :]
        start = data.draw(st.integers(min_value=len(model) - held, max_value=len(model)))
        end = data.draw(st.integers(min_value=start, max_value=len(model)))
        assert ring.read_range(start, end).tolist() == model[start:end]
