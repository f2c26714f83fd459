"""A fixed-size numpy ring holding the last N samples of a stream, addressed by absolute sample index.

Sample ``i`` of the stream is the ``i``-th sample ever written (0-based), so a reader that knows when
something happened in audio time (``t * 16000``) can fetch exactly those samples back while they are
still held. Nothing is allocated after construction.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import numpy.typing as npt


class RingBuffer:
    """The last ``capacity_samples`` samples written, of one dtype."""

    def __init__(self, capacity_samples: int, dtype: npt.DTypeLike = np.float64) -> None:
        if capacity_samples <= 0:
            raise ValueError(f"ring buffer capacity must be positive, got {capacity_samples}")
        self._data: npt.NDArray[Any] = np.zeros(capacity_samples, dtype=dtype)
        self._total = 0

    @property
    def capacity(self) -> int:
        """How many samples the ring holds at most."""
        return int(self._data.shape[0])

    @property
    def total_written(self) -> int:
        """Samples written since construction: the absolute index one past the newest sample."""
        return self._total

    @property
    def oldest_index(self) -> int:
        """Absolute index of the oldest sample still held."""
        return max(0, self._total - self.capacity)

    def __len__(self) -> int:
        """Samples currently held."""
        return min(self._total, self.capacity)

    def write(self, chunk: npt.NDArray[Any]) -> None:
        """Append ``chunk`` (1-D, any length; only its last ``capacity`` samples can be kept)."""
        samples = np.asarray(chunk)
        if samples.ndim != 1:
            raise ValueError(f"ring buffer takes 1-D chunks, got shape {samples.shape}")
        n = samples.shape[0]
        if n == 0:
            return
        capacity = self.capacity
        if n >= capacity:
            # Only the tail survives; place it where a sample-by-sample write would have left it.
            tail_start = self._total + n - capacity
            self._data[np.arange(tail_start, tail_start + capacity) % capacity] = samples[n - capacity :]
        else:
            start = self._total % capacity
            first = min(n, capacity - start)
            self._data[start : start + first] = samples[:first]
            self._data[: n - first] = samples[first:]
        self._total += n

    def read_last(self, n: int) -> npt.NDArray[Any]:
        """A copy of the newest ``n`` samples (oldest first); ``n`` may not exceed what is held."""
        if n < 0 or n > len(self):
            raise ValueError(f"cannot read the last {n} samples: the ring holds {len(self)}")
        return self.read_range(self._total - n, self._total)

    def read_range(self, start_sample: int, end_sample: int) -> npt.NDArray[Any]:
        """A copy of absolute samples ``[start_sample, end_sample)``, which must still be held."""
        if end_sample < start_sample:
            raise ValueError(f"range [{start_sample}, {end_sample}) ends before it starts")
        if start_sample < self.oldest_index or end_sample > self._total:
            raise ValueError(
                f"samples [{start_sample}, {end_sample}) are not held: "
                f"the ring holds [{self.oldest_index}, {self._total})"
            )
        capacity = self.capacity
        n = end_sample - start_sample
        begin = start_sample % capacity
        if begin + n <= capacity:
            return self._data[begin : begin + n].copy()
        return np.concatenate((self._data[begin:], self._data[: begin + n - capacity]))
