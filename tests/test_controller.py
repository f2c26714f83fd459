"""The controller: pose -> codes, slew limit, thermal guard (a long fist stays cool), on-time limit."""

from __future__ import annotations

import dataclasses
from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from handd.errors import ConfigError
from handd.hand.controller import ChannelSettings, Controller, ControllerSettings
from handd.settings import build

FIST = (1.0,) * 5
RELAXED = (0.0,) * 5
CHUNK_S = 0.064  # a typical pipeline step (1024 samples at 16 kHz)


def code_for(volts: float, full_scale: float = 12.0) -> int:
    return round(volts / full_scale * 65535)


def controller(records: list[dict[str, Any]] | None = None, **channel: Any) -> Controller:
    base = ControllerSettings()
    channels = tuple(dataclasses.replace(ch, **channel) for ch in base.channels)
    sink = records.append if records is not None else None
    return Controller(dataclasses.replace(base, channels=channels), emit=sink)


def run(ctrl: Controller, start: float, seconds: float, dt: float = CHUNK_S) -> list[tuple[int, ...]]:
    steps = round(seconds / dt)
    return [ctrl.step(start + i * dt) for i in range(1, steps + 1)]


def test_pose_maps_to_channels_a_to_e_at_v_max() -> None:
    ctrl = controller()
    ctrl.step(0.0)
    ctrl.set_target((1.0, 0.5, 0.0, 0.25, 1.0), 0.0)
    codes = run(ctrl, 0.0, 2.0)[-1]  # 2 s: past the 0.45 s slew, well before any cut-back
    assert codes == (code_for(9.0), code_for(4.5), 0, code_for(2.25), code_for(9.0), 0, 0, 0)
    assert code_for(9.0) == 49151
    status = ctrl.status()
    assert status["codes"] == list(codes)
    assert [c["channel"] for c in status["channels"]] == list("ABCDE")
    assert [c["finger"] for c in status["channels"]] == ["thumb", "index", "middle", "ring", "little"]
    assert status["channels"][1]["volts"] == pytest.approx(4.5, abs=1e-3)


def test_custom_mapping_full_scale_and_unused_channel() -> None:
    channels = (
        ChannelSettings(name="H", finger="thumb", v_full_scale=15.8, v_max=15.8, resistance_ohm=20.0),
        ChannelSettings(name="A", finger="none"),
    )
    ctrl = Controller(ControllerSettings(channels=channels))
    ctrl.step(0.0)
    ctrl.set_target(FIST, 0.0)
    codes = run(ctrl, 0.0, 1.0)[-1]
    assert codes == (0, 0, 0, 0, 0, 0, 0, 65535)


def test_rise_is_slew_limited_and_relaxing_is_immediate() -> None:
    ctrl = controller()
    ctrl.step(0.0)
    ctrl.set_target(FIST, 0.0)
    previous = 0.0
    for i in range(1, 12):
        ctrl.step(i * 0.05)
        volts = ctrl.status()["channels"][0]["volts"]
        assert volts - previous <= 20.0 * 0.05 + 1e-6
        previous = volts
    assert ctrl.status()["channels"][0]["volts"] == pytest.approx(9.0)  # 0.45 s at 20 V/s
    ctrl.set_target(RELAXED, 0.6)
    assert ctrl.step(0.61) == (0,) * 8


def test_nan_and_out_of_range_pose_values_are_clamped() -> None:
    ctrl = controller()
    ctrl.step(0.0)
    ctrl.set_target((float("nan"), 2.0, -1.0, 0.0, 0.0), 0.0)
    codes = run(ctrl, 0.0, 1.0)[-1]
    assert codes[:3] == (0, code_for(9.0), 0)
    with pytest.raises(ValueError, match="5 values"):
        ctrl.set_target((1.0, 1.0), 1.0)


def test_steady_temperature_matches_the_first_order_model() -> None:
    ctrl = controller(v_max=3.0, max_on_s=10_000.0)  # 3 V into 24 ohm: 0.375 W, 11.25 K above ambient
    ctrl.step(0.0)
    ctrl.set_target(FIST, 0.0)
    run(ctrl, 0.0, 300.0, dt=0.5)  # 20 time constants
    assert ctrl.thermal()["A"] == pytest.approx(25.0 + 0.375 * 30.0, abs=0.01)


def test_ten_minute_fist_never_exceeds_the_limit() -> None:
    records: list[dict[str, Any]] = []
    ctrl = controller(records, max_on_s=10_000.0)
    ctrl.step(0.0)
    ctrl.set_target(FIST, 0.0)
    hottest = 0.0
    t = 0.0
    for _ in range(round(600 / CHUNK_S)):
        t += CHUNK_S
        ctrl.step(t)
        hottest = max(hottest, *ctrl.thermal().values())
    assert 95.0 < hottest < 105.0  # into the 95-110 °C margin (the guard held it, not a weak drive), and it
    # settles there, well clear of the limit, instead of creeping up to it
    cutbacks = [r for r in records if r["event"] == "thermal_cutback"]
    assert sorted(r["channel"] for r in cutbacks) == list("ABCDE")  # once per channel, not every step
    assert all(r["allowed_v"] < r["requested_v"] and r["limit_c"] == 110.0 for r in cutbacks)
    assert all(c["cutback"] for c in ctrl.status()["channels"])
    assert ctrl.status()["codes"][0] > 0  # still holding the fist, at reduced drive


@settings(max_examples=40, deadline=None)
@given(steps=st.lists(st.floats(min_value=0.001, max_value=2.0), min_size=50, max_size=400))
def test_irregular_steps_never_exceed_the_limit(steps: list[float]) -> None:
    ctrl = controller(max_on_s=10_000.0, v_max=10.0, thermal_resistance_k_per_w=60.0)  # 250 °C steady state
    ctrl.step(0.0)
    ctrl.set_target(FIST, 0.0)
    t = 0.0
    for dt in steps:
        t += dt
        ctrl.step(t)
        assert max(ctrl.thermal().values()) <= 110.0 + 1e-9


def test_a_new_cutback_episode_after_cooling_is_reported_again() -> None:
    records: list[dict[str, Any]] = []
    ctrl = controller(records, max_on_s=10_000.0)
    ctrl.step(0.0)
    ctrl.set_target(FIST, 0.0)
    run(ctrl, 0.0, 120.0)
    ctrl.set_target(RELAXED, 120.0)
    run(ctrl, 120.0, 120.0)
    assert max(ctrl.thermal().values()) < 30.0
    ctrl.set_target(FIST, 240.0)
    run(ctrl, 240.0, 120.0)
    assert sum(r["event"] == "thermal_cutback" and r["channel"] == "A" for r in records) == 2


def test_ontime_limit_forces_a_cooldown_and_never_recontracts_on_its_own() -> None:
    records: list[dict[str, Any]] = []
    ctrl = controller(records, max_on_s=10.0, cooldown_s=5.0)
    ctrl.step(0.0)
    ctrl.set_target(FIST, 0.0)
    codes = run(ctrl, 0.0, 9.9, dt=0.1)
    assert codes[-1][0] > 0
    assert ctrl.step(10.2) == (0,) * 8
    limits = [r for r in records if r["event"] == "ontime_limit"]
    assert sorted(r["channel"] for r in limits) == list("ABCDE")
    assert limits[0]["on_s"] >= 10.0 and limits[0]["cooldown_s"] == 5.0
    assert all(c["cooldown"] for c in ctrl.status()["channels"])
    ctrl.set_target(FIST, 12.0)  # during the cool-down: not driven, and not picked up afterwards
    assert all(c == (0,) * 8 for c in run(ctrl, 10.2, 10.0, dt=0.1))
    ctrl.set_target(FIST, 20.3)  # after it: a new pose drives again
    assert run(ctrl, 20.2, 1.0, dt=0.1)[-1][0] == code_for(9.0)


def test_relax_all_is_immediate_and_forgets_the_target() -> None:
    ctrl = controller()
    ctrl.step(0.0)
    ctrl.set_target(FIST, 0.0)
    run(ctrl, 0.0, 1.0)
    assert ctrl.relax_all() == (0,) * 8
    assert ctrl.status()["codes"] == [0] * 8
    assert ctrl.step(1.1) == (0,) * 8
    assert ctrl.thermal()["A"] > 25.0  # it was heated, and the estimate keeps that


def test_settings_checks_name_the_key_path() -> None:
    ok = build(
        ControllerSettings, {"channels": [{"name": "C", "finger": "index", "v_max": 5.0}]}, "controller"
    )
    assert ok.channels[0].v_full_scale == 12.0
    bad = [
        (
            {"channels": [{"v_full_scale": 10.0, "v_max": 12.0}]},
            r"controller\.channels\[0\]\.v_max: 12\.0 is above",
        ),
        (
            {"channels": [{"v_full_scale": 16.0}]},
            r"channels\[0\]\.v_full_scale: 16\.0 is above the maximum 15\.8",
        ),
        ({"channels": [{"v_full_scale": 3.0}]}, r"v_full_scale: 3\.0 is below the minimum 3\.3"),
        ({"channels": [{"name": "A"}, {"name": "A"}]}, r"channels\[1\]\.name: channel A is configured twice"),
        (
            {"channels": [{"name": "A", "finger": "ring"}, {"name": "B", "finger": "ring"}]},
            r"channels\[1\]\.finger: ring is on two channels",
        ),
        ({"channels": [{"name": "I"}]}, r"channels\[0\]\.name"),
        (
            {"channels": [{"resistance_ohm": 2.0}]},
            r"v_max: 9\.0 V into 2\.0 ohm is 4\.50 A, above the board limit",
        ),
        ({"channels": [{"limit_c": 30.0}]}, r"cutback_margin_c: cut-back would start at 15\.0"),
    ]
    for data, message in bad:
        with pytest.raises(ConfigError, match=message):
            build(ControllerSettings, data, "controller")
