"""Controller: a finger pose -> one 16-bit DAC code per channel; slew limit, thermal guard, on-time limit.

Pure and synchronous, stepped on audio time: `set_target(pose, now)` when the gestures apply a pose,
`step(now)` every chunk. Per channel:

1. target volts = pose[finger] * v_max (v_max is the software limit, at most the board's full scale);
2. rising drive is slew limited (``slew_v_per_s``); falling drive is immediate: relaxing is always safe, and a
   TCP muscle or SMA wire cannot relax faster than it cools anyway;
3. thermal guard: a first-order estimate of the actuator temperature from the commanded power P = V^2 / R,
   dT/dt = (P * Rth - (T - T_ambient)) / tau, integrated exactly over each step with the power actually held
   since the last one. Inside the margin below ``limit_c`` the allowed power falls linearly to 0 at the limit
   and is capped at the power whose steady state is the limit, so the estimate converges below the limit
   whatever the step interval; below the margin the power is capped so that holding it for
   ``thermal_horizon_s`` cannot cross the limit. A `thermal_cutback` record marks the start of an episode;
   the episode ends once the channel is no longer cut back and has cooled below the margin;
4. on-time: a channel driven (V > 0) continuously for ``max_on_s`` is forced to 0 for ``cooldown_s`` and an
   `ontime_limit` record says so. It never re-contracts on its own: it stays relaxed until the cool-down is
   over and a new pose is set;
5. code = round(V / v_full_scale * 65535); 0 = relaxed.

`step` returns eight codes, index i = DAC channel "ABCDEFGH"[i]; channels not configured (or with no finger)
are always 0.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Literal

from handd.errors import ConfigError
from handd.settings import setting
from handd.vocabulary import FINGERS

ChannelName = Literal["A", "B", "C", "D", "E", "F", "G", "H"]
Finger = Literal["thumb", "index", "middle", "ring", "little", "none"]
CHANNEL_NAMES = "ABCDEFGH"
CODE_MAX = 65535
BOARD_FULL_SCALE_MIN_V = 3.3
BOARD_FULL_SCALE_MAX_V = 15.8
BOARD_MAX_CURRENT_A = 3.0  # DESIGN.md: the power BJT stage drives up to 3 A per channel
# Ceilings on the safety limits, so that no config can make a guard meaningless. 150 °C: nylon 6,6 TCP
# muscles are run below about 150 °C (they soften and lose their training well before the ~260 °C melt).
# 600 s: ten minutes of continuous drive; longer and the on-time limit no longer guards anything the
# thermal model misses. 3600 s: an hour of forced rest is the most any actuator needs.
LIMIT_C_CEILING = 150.0
MAX_ON_S_CEILING = 600.0
COOLDOWN_S_CEILING = 3600.0
Emit = Callable[[dict[str, Any]], None]


@dataclass(frozen=True)
class ChannelSettings:
    """One DAC channel and the actuator on it.

    The defaults describe a twisted-coiled-polymer (silver-coated nylon) finger muscle of about 24 ohm that
    reaches full contraction around 90-100 °C: 9 V gives 0.375 A and 3.4 W, whose steady state (25 °C +
    3.4 W * 30 K/W = 126 °C) is above the limit, so a held fist contracts fast and is then cut back to a
    holding power near 100 °C. Nylon 6,6 softens well above 120 °C; the limit stays under that.
    """

    name: Literal["A", "B", "C", "D", "E", "F", "G", "H"] = setting("A", "DAC channel A..H")
    finger: Literal["thumb", "index", "middle", "ring", "little", "none"] = setting(
        "none", "thumb, index, middle, ring, little, or none (always 0)"
    )
    v_full_scale: float = setting(
        12.0,
        "V at code 65535, set in hardware on the board",
        min=BOARD_FULL_SCALE_MIN_V,
        max=BOARD_FULL_SCALE_MAX_V,
    )
    v_max: float = setting(9.0, "V at full contraction (software limit, <= v_full_scale)", min=0.0, max=15.8)
    resistance_ohm: float = setting(24.0, "actuator electrical resistance, ohm", min=0.1, max=1000.0)
    thermal_resistance_k_per_w: float = setting(30.0, "steady-state K of rise per W", min=0.1, max=1000.0)
    time_constant_s: float = setting(15.0, "thermal time constant, s", min=0.1, max=3600.0)
    limit_c: float = setting(
        110.0,
        "estimated temperature never to exceed, °C (at most 150: a TCP nylon muscle loses its trained twist "
        "long before it melts, and a typo such as 1100 must not switch the guard off)",
        min=-40.0,
        max=LIMIT_C_CEILING,
    )
    cutback_margin_c: float = setting(15.0, "drive is cut back over this band below limit_c, K", min=0.5)
    max_on_s: float = setting(
        120.0,
        "maximum continuous drive before a forced relax, s (at most 600)",
        min=0.1,
        max=MAX_ON_S_CEILING,
    )
    cooldown_s: float = setting(
        30.0, "forced relax after max_on_s, s (at most 3600)", min=0.0, max=COOLDOWN_S_CEILING
    )

    def check(self, key_path: str) -> None:
        prefix = f"{key_path}." if key_path else ""
        if self.v_max > self.v_full_scale:
            raise ConfigError(
                f"{prefix}v_max",
                f"{self.v_max} is above this channel's v_full_scale {self.v_full_scale}",
                self.v_max,
            )
        current_a = self.v_max / self.resistance_ohm
        if current_a > BOARD_MAX_CURRENT_A:
            raise ConfigError(
                f"{prefix}v_max",
                f"{self.v_max} V into {self.resistance_ohm} ohm is {current_a:.2f} A, "
                f"above the board limit {BOARD_MAX_CURRENT_A} A",
                self.v_max,
            )


def _default_channels() -> tuple[ChannelSettings, ...]:
    return tuple(ChannelSettings(name=n, finger=f) for n, f in zip("ABCDE", FINGERS, strict=True))  # type: ignore[arg-type]


@dataclass(frozen=True)
class ControllerSettings:
    """The channels and what is common to them."""

    channels: tuple[ChannelSettings, ...] = setting(
        default_factory=_default_channels,
        doc="one entry per DAC channel in use (default thumb A .. little E)",
    )
    slew_v_per_s: float = setting(20.0, "fastest rise of a channel's drive, V/s", min=0.1, max=1000.0)
    ambient_c: float = setting(
        25.0, "ambient temperature the thermal estimate starts from, °C", min=-40.0, max=80.0
    )
    thermal_horizon_s: float = setting(
        2.0, "longest expected interval between steps; the guard holds for steps up to this long, s", min=0.01
    )

    def check(self, key_path: str) -> None:
        prefix = f"{key_path}." if key_path else ""
        seen_names: set[str] = set()
        seen_fingers: set[str] = set()
        for i, ch in enumerate(self.channels):
            path = f"{prefix}channels[{i}]"
            if ch.name in seen_names:
                raise ConfigError(f"{path}.name", f"channel {ch.name} is configured twice", ch.name)
            seen_names.add(ch.name)
            if ch.finger != "none":
                if ch.finger in seen_fingers:
                    raise ConfigError(f"{path}.finger", f"{ch.finger} is on two channels", ch.finger)
                seen_fingers.add(ch.finger)
            if ch.limit_c - ch.cutback_margin_c <= self.ambient_c:
                raise ConfigError(
                    f"{path}.cutback_margin_c",
                    f"cut-back would start at {ch.limit_c - ch.cutback_margin_c} °C, "
                    f"not above ambient_c {self.ambient_c} °C",
                    ch.cutback_margin_c,
                )


@dataclass
class _Channel:
    settings: ChannelSettings
    index: int  # DAC channel number, 0 = A
    pose_index: int | None  # None: no finger
    temperature_c: float
    target_v: float = 0.0
    slewed_v: float = 0.0
    out_v: float = 0.0
    held_w: float = 0.0  # power held since the last step
    cutback: bool = False
    on_since: float | None = None
    cooldown_until: float | None = None
    wait_for_pose: bool = False  # after an on-time limit: relaxed until a new pose


class Controller:
    """Pose -> per-channel codes; see the module docstring."""

    def __init__(self, settings: ControllerSettings | None = None, emit: Emit | None = None) -> None:
        self.settings = settings or ControllerSettings()
        self._emit: Emit = emit or (lambda record: None)
        self._channels = [
            _Channel(
                settings=ch,
                index=CHANNEL_NAMES.index(ch.name),
                pose_index=FINGERS.index(ch.finger) if ch.finger != "none" else None,
                temperature_c=self.settings.ambient_c,
            )
            for ch in self.settings.channels
        ]
        self._pose: tuple[float, ...] = (0.0,) * len(FINGERS)
        self._last_t: float | None = None
        self._codes: tuple[int, ...] = (0,) * len(CHANNEL_NAMES)

    def set_target(self, pose: Sequence[float], now: float) -> None:
        """The pose to drive to (1 = full contraction); NaN or out-of-range values are clamped, NaN to 0."""
        if len(pose) != len(FINGERS):
            raise ValueError(f"a pose has {len(FINGERS)} values (thumb..little), got {len(pose)}")
        self._pose = tuple(0.0 if not math.isfinite(p) else min(1.0, max(0.0, float(p))) for p in pose)
        for ch in self._channels:
            if ch.pose_index is None:
                continue
            in_cooldown = ch.cooldown_until is not None and now < ch.cooldown_until
            ch.wait_for_pose = in_cooldown  # a pose during the cool-down is not picked up afterwards
            ch.target_v = 0.0 if in_cooldown else self._pose[ch.pose_index] * ch.settings.v_max

    def step(self, now: float) -> tuple[int, ...]:
        """Advance to audio time ``now``; the eight DAC codes (A..H) to write."""
        dt = 0.0 if self._last_t is None else max(0.0, now - self._last_t)
        self._last_t = now if self._last_t is None else max(self._last_t, now)
        codes = [0] * len(CHANNEL_NAMES)
        for ch in self._channels:
            self._integrate(ch, dt)
            self._drive(ch, now, dt)
            codes[ch.index] = self._code(ch)
        self._codes = tuple(codes)
        return self._codes

    def relax_all(self) -> tuple[int, ...]:
        """Every channel to 0 at once (no slew) and every target forgotten; the codes (all 0)."""
        self._pose = (0.0,) * len(FINGERS)
        for ch in self._channels:
            # held_w is kept: the next step still counts the heat of the interval up to this call.
            ch.target_v = ch.slewed_v = ch.out_v = 0.0
            ch.on_since = None
        self._codes = (0,) * len(CHANNEL_NAMES)
        return self._codes

    def thermal(self) -> dict[str, float]:
        """Channel name -> estimated actuator temperature, °C."""
        return {ch.settings.name: ch.temperature_c for ch in self._channels}

    def status(self) -> dict[str, Any]:
        """For handctl: ``codes`` (A..H) and one entry per configured channel."""
        return {
            "codes": list(self._codes),
            "channels": [
                {
                    "channel": ch.settings.name,
                    "finger": ch.settings.finger,
                    "volts": round(ch.out_v, 3),
                    "code": self._codes[ch.index],
                    "temperature_c": round(ch.temperature_c, 2),
                    "limit_c": ch.settings.limit_c,
                    "cutback": ch.cutback,
                    "cooldown": ch.cooldown_until is not None,
                }
                for ch in self._channels
            ],
        }

    # per channel
    def _integrate(self, ch: _Channel, dt: float) -> None:
        s = ch.settings
        steady = self.settings.ambient_c + ch.held_w * s.thermal_resistance_k_per_w
        ch.temperature_c = steady + (ch.temperature_c - steady) * math.exp(-dt / s.time_constant_s)

    def _drive(self, ch: _Channel, now: float, dt: float) -> None:
        s = ch.settings
        if ch.cooldown_until is not None and now >= ch.cooldown_until:
            ch.cooldown_until = None
        if ch.cooldown_until is not None or ch.wait_for_pose:
            ch.target_v = 0.0
        if ch.target_v <= ch.slewed_v:
            ch.slewed_v = ch.target_v
        else:
            ch.slewed_v = min(ch.target_v, ch.slewed_v + self.settings.slew_v_per_s * dt)
        allowed_w = self._allowed_power(ch)
        requested_w = ch.slewed_v**2 / s.resistance_ohm
        limited = requested_w > allowed_w
        ch.out_v = math.sqrt(allowed_w * s.resistance_ohm) if limited else ch.slewed_v
        self._cutback_record(ch, now, limited, requested_w)
        self._ontime(ch, now)
        ch.held_w = ch.out_v**2 / s.resistance_ohm

    def _allowed_power(self, ch: _Channel) -> float:
        s = ch.settings
        ambient = self.settings.ambient_c
        t = ch.temperature_c
        if t >= s.limit_c:
            return 0.0
        # Holding P for h seconds from T reaches steady + (T - steady) * exp(-h / tau) <= limit.
        decay = math.exp(-self.settings.thermal_horizon_s / s.time_constant_s)
        reach_w = ((s.limit_c - t * decay) / (1.0 - decay) - ambient) / s.thermal_resistance_k_per_w
        allowed = max(0.0, reach_w)
        start = s.limit_c - s.cutback_margin_c
        if t > start:
            full_w = s.v_max**2 / s.resistance_ohm
            steady_at_limit_w = (s.limit_c - ambient) / s.thermal_resistance_k_per_w
            allowed = min(allowed, full_w * (s.limit_c - t) / s.cutback_margin_c, steady_at_limit_w)
        return allowed

    def _cutback_record(self, ch: _Channel, now: float, limited: bool, requested_w: float) -> None:
        s = ch.settings
        if limited and not ch.cutback:
            ch.cutback = True
            self._emit(
                {
                    "event": "thermal_cutback",
                    "channel": s.name,
                    "finger": s.finger,
                    "temperature_c": round(ch.temperature_c, 2),
                    "limit_c": s.limit_c,
                    "requested_v": round(ch.slewed_v, 3),
                    "allowed_v": round(ch.out_v, 3),
                    "requested_w": round(requested_w, 3),
                    "audio_t": round(now, 3),
                }
            )
        elif ch.cutback and not limited and ch.temperature_c < s.limit_c - s.cutback_margin_c:
            ch.cutback = False

    def _ontime(self, ch: _Channel, now: float) -> None:
        s = ch.settings
        if ch.out_v <= 0.0:
            ch.on_since = None
            return
        if ch.on_since is None:
            ch.on_since = now
            return
        on_s = now - ch.on_since
        if on_s < s.max_on_s:
            return
        ch.target_v = ch.slewed_v = ch.out_v = 0.0
        ch.on_since = None
        ch.cooldown_until = now + s.cooldown_s
        ch.wait_for_pose = True
        self._emit(
            {
                "event": "ontime_limit",
                "channel": s.name,
                "finger": s.finger,
                "on_s": round(on_s, 3),
                "max_on_s": s.max_on_s,
                "cooldown_s": s.cooldown_s,
                "temperature_c": round(ch.temperature_c, 2),
                "audio_t": round(now, 3),
            }
        )

    def _code(self, ch: _Channel) -> int:
        return max(0, min(CODE_MAX, round(ch.out_v / ch.settings.v_full_scale * CODE_MAX)))
