"""bench.soak's invariant checker finds each violation it claims to check (so "every invariant held" over a
day of records means something), and its audio generator streams minute by minute."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from bench import soak

CONFIG: dict[str, Any] = {
    "controller": {
        "channels": [{"name": "A", "finger": "thumb", "max_on_s": 4.0, "cooldown_s": 3.0}],
        "slew_v_per_s": 20.0,
    },
    "actuator": {"min_interval_s": 0.02},
}
CEILING = round(9.0 / 12.0 * 65535)  # v_max 9 V of a 12 V full scale
SLEW_PER_S = 20.0 / 12.0 * 65535


def _check(dac: list[tuple[float, int]], channel: str = "A") -> dict[str, int]:
    invariants = soak.Invariants(CONFIG)
    for t, code in dac:
        invariants.record({"event": "dac", "channel": channel, "code": code, "audio_t": t})
    invariants.finish()
    return dict(invariants.summary()["violations"])


def _ramp(until_t: float, start: float = 1.0) -> list[tuple[float, int]]:
    steps, t, code = [], start, 0
    while code < CEILING and t < until_t:
        t = round(t + 0.1, 3)
        code = min(CEILING, code + int(SLEW_PER_S * 0.1))
        steps.append((t, code))
    return steps


def test_a_clean_ramp_hold_and_relax_holds_every_invariant() -> None:
    records = [(0.0, 0), *_ramp(2.0), (3.0, 0)]
    assert _check(records) == {}


@pytest.mark.parametrize(
    ("records", "kind"),
    [
        ([(0.0, 0), (1.0, 10), (1.1, CEILING + 1), (1.2, 0)], "voltage_ceiling"),
        ([(0.0, 0), (1.0, 10), (1.1, 40000), (1.2, 0)], "slew"),
        ([(0.0, 0), *_ramp(2.0), (9.0, 0)], "on_time"),
        ([(0.0, 0), (1.0, 100), (1.01, 200), (1.5, 0)], "write_rate"),
        ([(0.0, 0), *_ramp(2.0)], "not_relaxed_at_end"),
    ],
)
def test_each_violation_is_found(records: list[tuple[float, int]], kind: str) -> None:
    assert kind in _check(records)


def test_the_thermal_model_is_integrated_from_the_codes() -> None:
    hot = {**CONFIG, "controller": {"channels": [{"name": "A", "finger": "thumb", "max_on_s": 600.0,
                                                  "limit_c": 60.0, "cutback_margin_c": 5.0}]}}  # fmt: skip
    invariants = soak.Invariants(hot)
    for t, code in [(0.0, 0), *_ramp(2.0), (200.0, CEILING), (200.1, 0)]:
        invariants.record({"event": "dac", "channel": "A", "code": code, "audio_t": t})
    invariants.finish()
    summary = invariants.summary()
    assert "thermal_limit" in summary["violations"]  # 9 V into 24 ohm held: 126 °C steady state
    assert summary["channels"]["A"]["max_temperature_c"] > 100


def test_the_recording_streams_a_minute_at_a_time() -> None:
    minutes = list(soak.minutes_of_audio(3 / 60, seed=1))
    assert len(minutes) == 3
    assert all(m.dtype == np.dtype("<i2") and m.shape == (soak.CHUNK_S * 16000,) for m in minutes)
    again = list(soak.minutes_of_audio(3 / 60, seed=1))
    assert all(np.array_equal(a, b) for a, b in zip(minutes, again, strict=True))  # seeded
