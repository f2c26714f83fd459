"""The configuration: one YAML file -> one frozen `Config`, validated at load.

Each stage owns its settings dataclass; this module composes them. Unknown keys are refused and every error
names the key path, the bad value and what is allowed. Relative paths are relative to the config file.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import yaml

from handd.errors import ConfigError
from handd.hand.actuator import ActuatorSettings
from handd.hand.controller import ControllerSettings
from handd.hand.gestures import GestureSettings
from handd.listen.capture import CaptureSettings
from handd.listen.classifier import DEFAULT_MODEL
from handd.listen.decision import DecisionSettings
from handd.listen.enroll_session import EnrollSettings
from handd.listen.speaker import DEFAULT_SPEAKER_MODEL
from handd.listen.trigger import TriggerSettings
from handd.ops.control import ControlSettings
from handd.settings import build, setting

DEFAULT_CONFIG = Path("/etc/handd/handd.yaml")


@dataclass(frozen=True)
class AudioConfig:
    """Where the audio comes from."""

    source: Literal["microphone", "wav"] = setting("microphone", "microphone (PyAudio) or wav (a recording)")
    wav_path: str = setting("", "the recording for source: wav (relative to this file)")
    loop: bool = setting(False, "source: wav starts again at its end")
    realtime: bool = setting(True, "source: wav is paced in real time (false: as fast as possible)")
    capture: CaptureSettings = setting(default_factory=CaptureSettings, doc="microphone settings")

    def check(self, key_path: str) -> None:
        if self.source == "wav" and not self.wav_path:
            raise ConfigError(f"{key_path}.wav_path", "is required when source is wav")


@dataclass(frozen=True)
class ModelConfig:
    """The keyword model."""

    path: str = setting(str(DEFAULT_MODEL), "the .tflite file; its .json sidecar must sit beside it")
    threads: int = setting(1, "TFLite interpreter threads", min=1, max=8)
    xnnpack: bool = setting(
        True,
        "use the XNNPACK delegate (3x faster for the shipped kws int8 model, slower for paper: see bench)",
    )
    speaker_path: str = setting(
        str(DEFAULT_SPEAKER_MODEL),
        "the speaker encoder owner-only matches voices with (GE2E from resemblyzer, converted to TFLite; "
        "its .json beside it); empty: the keyword model's own embedding (much weaker, docs/ENROLL.md)",
    )


@dataclass(frozen=True)
class HardwareConfig:
    """The actuator board."""

    driver: Literal["ltc2605", "simulated"] = setting(
        "ltc2605", "ltc2605 (smbus2 on /dev/i2c-N) or simulated (the in-package fake LTC2605)"
    )
    lock_dir: str = setting(
        "",
        "folder of the bus lock i2c-<bus>-0x<address>.lock (one daemon per DAC board); empty: /run/handd "
        "for ltc2605, the control socket's folder for simulated",
    )


@dataclass(frozen=True)
class LogConfig:
    format: Literal["auto", "json", "console"] = setting("auto", "auto: JSON unless stdout is a TTY")


@dataclass(frozen=True)
class Config:
    audio: AudioConfig = setting(default_factory=AudioConfig)
    model: ModelConfig = setting(default_factory=ModelConfig)
    trigger: TriggerSettings = setting(default_factory=TriggerSettings)
    decision: DecisionSettings = setting(default_factory=DecisionSettings)
    enroll: EnrollSettings = setting(default_factory=EnrollSettings)
    gestures: GestureSettings = setting(default_factory=GestureSettings)
    controller: ControllerSettings = setting(default_factory=ControllerSettings)
    hardware: HardwareConfig = setting(default_factory=HardwareConfig)
    actuator: ActuatorSettings = setting(default_factory=ActuatorSettings)
    control: ControlSettings = setting(default_factory=ControlSettings)
    log: LogConfig = setting(default_factory=LogConfig)


def load_config(path: str | Path | None) -> Config:
    """The config at ``path`` (None: built-in defaults), paths made absolute, fully validated."""
    if path is None:
        return Config()
    p = Path(path)
    try:
        text = p.read_text()
    except OSError as error:
        raise ConfigError("", f"cannot read config file {p}: {error.strerror}") from error
    try:
        _refuse_duplicate_keys(yaml.compose(text, Loader=yaml.SafeLoader), "", set())
        data = yaml.safe_load(text)
    except yaml.YAMLError as error:
        mark = getattr(error, "problem_mark", None)
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark else ""
        raise ConfigError("", f"{p}: malformed YAML{where}: {getattr(error, 'problem', error)}") from error
    except ConfigError as error:
        raise ConfigError(error.key_path, f"{error.message} (in {p})", error.value) from error
    try:
        config = build(Config, data)
    except ConfigError as error:
        raise ConfigError(error.key_path, f"{error.message} (in {p})", error.value) from error
    return _resolve_paths(config, p.resolve().parent)


def _refuse_duplicate_keys(node: yaml.Node | None, key_path: str, seen: set[int]) -> None:
    """A key given twice in one mapping is an error (PyYAML would keep the last one silently).

    Walks the composed node tree, so the error has the key path and both lines; ``seen`` stops an alias
    that refers back to its own anchor from looping.
    """
    if node is None or id(node) in seen:
        return
    seen.add(id(node))
    if isinstance(node, yaml.MappingNode):
        first_line: dict[str, int] = {}
        for key_node, value_node in node.value:
            key = str(key_node.value) if isinstance(key_node, yaml.ScalarNode) else "(complex key)"
            path = f"{key_path}.{key}" if key_path else key
            line = key_node.start_mark.line + 1
            if key in first_line and key != "<<":
                raise ConfigError(
                    path, f"duplicate key at line {line} (first at line {first_line[key]}); give it once", key
                )
            first_line.setdefault(key, line)
            _refuse_duplicate_keys(value_node, path, seen)
    elif isinstance(node, yaml.SequenceNode):
        for index, item in enumerate(node.value):
            _refuse_duplicate_keys(item, f"{key_path}[{index}]", seen)


def _resolve_paths(config: Config, base: Path) -> Config:
    def absolute(value: str) -> str:
        return str(base / value) if value and not Path(value).is_absolute() else value

    audio = dataclasses.replace(config.audio, wav_path=absolute(config.audio.wav_path))
    model = dataclasses.replace(
        config.model, path=absolute(config.model.path), speaker_path=absolute(config.model.speaker_path)
    )
    decision = dataclasses.replace(config.decision, enrollment=absolute(config.decision.enrollment))
    hardware = dataclasses.replace(config.hardware, lock_dir=absolute(config.hardware.lock_dir))
    return dataclasses.replace(config, audio=audio, model=model, decision=decision, hardware=hardware)
