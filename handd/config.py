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
from handd.listen.features import SAMPLE_RATE
from handd.listen.speaker import DEFAULT_SPEAKER_MODEL
from handd.listen.trigger import TriggerSettings
from handd.ops.control import ControlSettings
from handd.settings import build, setting

DEFAULT_CONFIG = Path("/etc/handd/handd.yaml")


@dataclass(frozen=True)
class AudioConfig:
    """Where the audio comes from."""

    source: Literal["microphone", "wav", "stalling"] = setting(
        "microphone",
        "microphone (PyAudio), wav (a recording), or stalling (the recording, stopping for stall_for_s "
        "after stall_after_s of audio: fault injection for tests)",
    )
    wav_path: str = setting("", "the recording for source: wav or stalling (relative to this file)")
    loop: bool = setting(False, "source: wav starts again at its end")
    realtime: bool = setting(True, "source: wav is paced in real time (false: as fast as possible)")
    capture: CaptureSettings = setting(default_factory=CaptureSettings, doc="microphone settings")
    stall_s: float = setting(
        2.0,
        "live operation: no audio for this long (wall clock) relaxes the hand and reports a fault until "
        "audio returns, s",
        min=0.2,
        max=30.0,
    )
    stall_after_s: float = setting(1.0, "source: stalling: audio before the stall, s", min=0.0, max=86_400.0)
    stall_for_s: float = setting(
        0.0,
        "source: stalling: wall-clock length of the stall, s (0: until the daemon stops)",
        min=0.0,
        max=86_400.0,
    )

    def check(self, key_path: str) -> None:
        if self.source in ("wav", "stalling") and not self.wav_path:
            raise ConfigError(f"{key_path}.wav_path", f"is required when source is {self.source}")
        chunk_s = self.capture.chunk_samples / SAMPLE_RATE
        if self.stall_s < 2 * chunk_s:
            raise ConfigError(
                f"{key_path}.stall_s",
                f"{self.stall_s} is shorter than two chunks of audio ({2 * chunk_s:.2f} s): it would fault "
                "between ordinary chunks",
                self.stall_s,
            )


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
    simulated_record: str = setting(
        "", "simulated: also append every latched DAC value to this file (JSON lines; for tests)"
    )


@dataclass(frozen=True)
class LogConfig:
    """The records on stdout (journald), and the flood limit on routine per-request records."""

    format: Literal["auto", "json", "console"] = setting("auto", "auto: JSON unless stdout is a TTY")
    routine_interval_s: float = setting(
        10.0,
        "window of the routine-record limit; one records_suppressed summary per window, s",
        min=0.5,
        max=3600.0,
    )
    routine_burst: int = setting(
        20,
        "routine records (control requests, per user and op) written in full per window",
        min=1,
        max=100_000,
    )
    routine_total: int = setting(
        100, "routine records of all kinds written in full per window", min=1, max=1_000_000
    )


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
    except UnicodeDecodeError as error:  # a binary file, or one saved in another encoding
        raise ConfigError("", f"cannot read config file {p}: not UTF-8 text (byte {error.start})") from error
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
    hardware = dataclasses.replace(
        config.hardware,
        lock_dir=absolute(config.hardware.lock_dir),
        simulated_record=absolute(config.hardware.simulated_record),
    )
    return dataclasses.replace(config, audio=audio, model=model, decision=decision, hardware=hardware)
