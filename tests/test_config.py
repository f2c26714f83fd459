"""Loading the YAML config: silent acceptance is an error (duplicate keys, unknown words), safety limits have
ceilings, and every error names the file, the key path and, for duplicates, the lines."""

from __future__ import annotations

from pathlib import Path

import pytest

from handd.config import load_config
from handd.errors import ConfigError
from handd.hand.ltc2605 import DEVICE_ADDRESSES, GLOBAL_ADDRESS


def _load(tmp_path: Path, text: str) -> ConfigError:
    path = tmp_path / "handd.yaml"
    path.write_text(text)
    with pytest.raises(ConfigError) as caught:
        load_config(path)
    assert str(path) in str(caught.value)
    return caught.value


def test_a_duplicate_key_names_file_key_and_both_lines(tmp_path: Path) -> None:
    error = _load(tmp_path, "audio:\n  source: wav\n  wav_path: x.wav\n  source: microphone\n")
    assert error.key_path == "audio.source"
    assert "duplicate key at line 4 (first at line 2)" in str(error)
    assert str(error).startswith("audio.source: ")


def test_a_duplicate_section_and_a_duplicate_inside_a_list_are_refused(tmp_path: Path) -> None:
    assert _load(tmp_path, "log: {format: json}\nlog: {format: console}\n").key_path == "log"
    channels = "controller:\n  channels:\n    - {name: A, finger: thumb}\n    - {name: B, name: C}\n"
    assert _load(tmp_path, channels).key_path == "controller.channels[1].name"


def test_anchors_and_aliases_still_load(tmp_path: Path) -> None:
    path = tmp_path / "handd.yaml"
    path.write_text(
        "gestures:\n  poses:\n    zero: &fist [1, 1, 1, 1, 1]\n    grip: *fist\n    five: [0, 0, 0, 0, 0]\n"
    )
    assert load_config(path).gestures.poses["grip"] == (1.0, 1.0, 1.0, 1.0, 1.0)


def test_a_threshold_for_a_word_the_model_does_not_know_is_refused(tmp_path: Path) -> None:
    error = _load(tmp_path, "decision:\n  word_thresholds: {seventeen: 0.5}\n")
    assert error.key_path == "decision.word_thresholds.seventeen"
    assert "'seventeen' is not a word the model knows" in str(error)
    path = tmp_path / "ok.yaml"
    path.write_text("decision:\n  word_thresholds: {'off': 0.5, zero: 0.8}\n")
    assert load_config(path).decision.word_thresholds["off"] == 0.5


def test_a_bare_off_says_to_quote_it(tmp_path: Path) -> None:
    error = _load(tmp_path, "decision:\n  word_thresholds: {off: 0.5}\n")
    assert "quote the word" in str(error)


def test_an_unknown_safety_word_is_refused(tmp_path: Path) -> None:
    assert _load(tmp_path, "decision:\n  safety_words: [of]\n").key_path == "decision.safety_words"


@pytest.mark.parametrize(
    ("key", "value", "words"),
    [
        ("max_on_s", 601, "601 is above the maximum 600.0"),
        ("max_on_s", 1e9, "is above the maximum 600.0"),
        ("cooldown_s", 3601, "3601 is above the maximum 3600.0"),
        ("limit_c", 1100, "1100 is above the maximum 150.0"),
    ],
)
def test_safety_limits_have_ceilings(tmp_path: Path, key: str, value: float, words: str) -> None:
    error = _load(tmp_path, f"controller:\n  channels:\n    - {{name: A, finger: thumb, {key}: {value}}}\n")
    assert error.key_path == f"controller.channels[0].{key}"
    assert words in str(error)


def test_the_global_address_is_never_a_device_address(tmp_path: Path) -> None:
    error = _load(tmp_path, "actuator:\n  address: 0x73\n")
    assert error.key_path == "actuator.address"
    assert "0x73 (115) is the LTC2605 global address" in str(error)


@pytest.mark.parametrize("address", [0x08, 0x14, 0x44, 0x74, 0x77])
def test_addresses_no_strapping_gives_are_refused(tmp_path: Path, address: int) -> None:
    error = _load(tmp_path, f"actuator:\n  address: {address}\n")
    assert "is not an LTC2605 address" in str(error) and "0x40-0x43" in str(error)


def test_the_27_strapped_addresses_load(tmp_path: Path) -> None:
    assert len(DEVICE_ADDRESSES) == 27 and GLOBAL_ADDRESS not in DEVICE_ADDRESSES
    assert {0x10, 0x41, 0x72} <= DEVICE_ADDRESSES
    path = tmp_path / "handd.yaml"
    for address in sorted(DEVICE_ADDRESSES):
        path.write_text(f"actuator:\n  address: {address}\n")
        assert load_config(path).actuator.address == address


def test_the_installed_and_demo_configs_still_load() -> None:
    repo = Path(__file__).resolve().parent.parent
    for name in ("handd.yaml", "demo.yaml"):
        load_config(repo / "etc" / name)
