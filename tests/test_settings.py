"""The settings builder: defaults, nesting, ranges, unknown keys, and errors that name the key path."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import pytest

from handd.errors import ConfigError
from handd.settings import build, setting


@dataclass(frozen=True)
class Channel:
    name: Literal["A", "B", "C"] = setting("A", "DAC channel")
    v_max: float = setting(5.0, "volts", min=0.0, max=15.8)


@dataclass(frozen=True)
class Board:
    address: int = setting(0x41, "7-bit address", min=0x08, max=0x77)
    enabled: bool = setting(True, "on")
    label: str | None = setting(None, "optional name")
    channels: tuple[Channel, ...] = setting(default_factory=lambda: (Channel(),), doc="channels")
    pose: tuple[float, float] = setting((0.0, 1.0), "a pair")

    def check(self, key_path: str) -> None:
        names = [c.name for c in self.channels]
        if len(set(names)) != len(names):
            raise ConfigError(f"{key_path}.channels", f"names repeat: {names}")


def test_defaults_when_empty_or_none() -> None:
    assert build(Board, None) == Board()
    assert build(Board, {}) == Board()


def test_nested_values_are_built() -> None:
    board = build(Board, {"address": 0x42, "channels": [{"name": "B", "v_max": 12}], "label": "left"})
    assert board.address == 0x42 and board.label == "left"
    assert board.channels == (Channel("B", 12.0),)
    assert isinstance(board.channels[0].v_max, float)


@pytest.mark.parametrize(
    ("data", "path", "words"),
    [
        ({"channels": [{"v_max": 40.0}]}, "board.channels[0].v_max", "above the maximum 15.8"),
        ({"channels": [{"name": "Z"}]}, "board.channels[0].name", "not one of"),
        ({"adress": 1}, "board.adress", "unknown key"),
        ({"address": "0x41"}, "board.address", "must be a number"),
        ({"address": 65.5}, "board.address", "whole number"),
        ({"enabled": "yes"}, "board.enabled", "true or false"),
        ({"channels": {"name": "A"}}, "board.channels", "must be a list"),
        ({"pose": [1.0]}, "board.pose", "2 items"),
        ({"pose": [1.0, float("nan")]}, "board.pose[1]", "finite"),
        ({"channels": [{"name": "A"}, {"name": "A"}]}, "board.channels", "names repeat"),
        ([1, 2], "board", "must be a mapping"),
    ],
)
def test_errors_name_the_key_path_and_what_is_allowed(data: object, path: str, words: str) -> None:
    with pytest.raises(ConfigError) as error:
        build(Board, data, "board")
    assert error.value.key_path == path
    assert words in str(error.value)
    assert str(error.value).startswith(path)


def test_settings_are_frozen() -> None:
    board = build(Board, {})
    with pytest.raises(AttributeError):
        board.address = 3  # type: ignore[misc]
