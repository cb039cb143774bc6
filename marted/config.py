"""Configuration: pydantic models loaded from one explicit TOML file.

Every key carries its unit; unknown keys are errors; ranges are checked on load. A bad file
raises :class:`ConfigError` listing every bad field in one message. Each subsystem owns one
section (``[attitude]``, ``[planning]``, ...); the simulator and fault injection live in
``[sim]`` of the same file. The sections live in :mod:`marted.config_sections`,
:mod:`marted.config_algorithms` and :mod:`marted.config_sim`; this module loads and checks them.
"""

from __future__ import annotations

import math
import tomllib
from pathlib import Path
from typing import Any

from pydantic import ValidationError

from marted.config_algorithms import AttitudeConfig as AttitudeConfig
from marted.config_algorithms import BudgetMs as BudgetMs
from marted.config_algorithms import LocalizationConfig as LocalizationConfig
from marted.config_algorithms import MissionConfig as MissionConfig
from marted.config_algorithms import PerceptionConfig as PerceptionConfig
from marted.config_algorithms import PeriodMs as PeriodMs
from marted.config_algorithms import PlanningConfig as PlanningConfig
from marted.config_algorithms import SassConfig as SassConfig
from marted.config_algorithms import TasksConfig as TasksConfig
from marted.config_sections import ArenaConfig as ArenaConfig
from marted.config_sections import ArenaM as ArenaM
from marted.config_sections import BackendsConfig as BackendsConfig
from marted.config_sections import Box as Box
from marted.config_sections import CanConfig as CanConfig
from marted.config_sections import Frac as Frac
from marted.config_sections import GimbalConfig as GimbalConfig
from marted.config_sections import ImuConfig as ImuConfig
from marted.config_sections import LidarConfig as LidarConfig
from marted.config_sections import LiveConfig as LiveConfig
from marted.config_sections import LoggingConfig as LoggingConfig
from marted.config_sections import NonNeg as NonNeg
from marted.config_sections import Opening as Opening
from marted.config_sections import OperatorConfig as OperatorConfig
from marted.config_sections import PathsConfig as PathsConfig
from marted.config_sections import Pos as Pos
from marted.config_sections import RecordingConfig as RecordingConfig
from marted.config_sections import RoverConfig as RoverConfig
from marted.config_sections import Section as Section
from marted.config_sections import ServoChannel as ServoChannel
from marted.config_sim import Seed as Seed
from marted.config_sim import SimConfig as SimConfig
from marted.config_sim import SimDriveConfig as SimDriveConfig
from marted.config_sim import SimDustConfig as SimDustConfig
from marted.config_sim import SimFaultsConfig as SimFaultsConfig
from marted.config_sim import SimImuConfig as SimImuConfig
from marted.config_sim import SimLidarConfig as SimLidarConfig
from marted.config_sim import SimStartConfig as SimStartConfig
from marted.config_sim import SimTerrainConfig as SimTerrainConfig


class ConfigError(Exception):
    """A config file that cannot be used; ``str()`` lists every problem, one per line."""

    def __init__(self, path: str, problems: list[str]) -> None:
        self.path = path
        self.problems = problems
        super().__init__(f"{path}: {len(problems)} problem(s)\n" + "\n".join(f"  {p}" for p in problems))

    def __reduce__(self) -> tuple[type[ConfigError], tuple[str, list[str]]]:
        # Rebuilt from its fields, not from the message (a worker process may send one back).
        return (type(self), (self.path, self.problems))


class Config(Section):
    arena: ArenaConfig = ArenaConfig()
    rover: RoverConfig = RoverConfig()
    backends: BackendsConfig = BackendsConfig()
    imu: ImuConfig = ImuConfig()
    gimbal: GimbalConfig = GimbalConfig()
    lidar: LidarConfig = LidarConfig()
    can: CanConfig = CanConfig()
    tasks: TasksConfig = TasksConfig()
    attitude: AttitudeConfig = AttitudeConfig()
    sass: SassConfig = SassConfig()
    localization: LocalizationConfig = LocalizationConfig()
    perception: PerceptionConfig = PerceptionConfig()
    planning: PlanningConfig = PlanningConfig()
    mission: MissionConfig = MissionConfig()
    sim: SimConfig = SimConfig()
    paths: PathsConfig = PathsConfig()
    logging: LoggingConfig = LoggingConfig()
    recording: RecordingConfig = RecordingConfig()
    live: LiveConfig = LiveConfig()
    operator: OperatorConfig = OperatorConfig()

    def with_updates(self, **sections: dict[str, Any]) -> Config:
        """A copy with some keys of some sections replaced, validated like a file."""
        data = self.model_dump(mode="python")
        for name, values in sections.items():
            _merge(data.setdefault(name, {}), values)
        keys = ", ".join(_dotted(sections))
        return parse(data, f"override of {keys}" if keys else "<updates>")


def _dotted(values: dict[str, Any], prefix: str = "") -> list[str]:
    out: list[str] = []
    for key, value in values.items():
        name = f"{prefix}{key}"
        out.extend(_dotted(value, name + ".") if isinstance(value, dict) and value else [name])
    return out


def _merge(into: dict[str, Any], values: dict[str, Any]) -> None:
    for key, value in values.items():
        if isinstance(value, dict) and isinstance(into.get(key), dict):
            _merge(into[key], value)
        else:
            into[key] = value


def _format_errors(err: ValidationError) -> list[str]:
    problems = []
    for e in err.errors():
        where = ".".join(str(p) for p in e["loc"]) or "(top level)"
        if e["type"] == "extra_forbidden":
            problems.append(f"{where}: unknown key")
            continue
        got = e.get("input")
        shown = "" if isinstance(got, dict | list) else f" (got {got!r})"
        problems.append(f"{where}: {e['msg']}{shown}")
    return problems


def _check_finite(data: Any, where: str, problems: list[str]) -> None:
    if isinstance(data, dict):
        for k, v in data.items():
            _check_finite(v, f"{where}.{k}" if where else str(k), problems)
    elif isinstance(data, list | tuple):
        for i, v in enumerate(data):
            _check_finite(v, f"{where}.{i}", problems)
    elif isinstance(data, float) and not math.isfinite(data):
        problems.append(f"{where}: must be a finite number (got {data!r})")


def parse(data: dict[str, Any], source: str) -> Config:
    """Validate a parsed TOML document; raise :class:`ConfigError` with every problem."""
    problems: list[str] = []
    _check_finite(data, "", problems)
    try:
        config = Config.model_validate(data)
    except ValidationError as err:
        problems.extend(_format_errors(err))
    if problems:
        raise ConfigError(source, problems)
    return config


MAX_CONFIG_BYTES = 1 << 20


def load(path: str | Path) -> Config:
    """Load and validate a TOML config file (UTF-8, a regular file of at most 1 MiB)."""
    p = Path(path)
    try:
        if not p.is_file():
            raise ConfigError(str(p), [f"cannot read file: {'not a regular file' if p.exists() else 'no such file'}"])
        with p.open("rb") as f:
            raw = f.read(MAX_CONFIG_BYTES + 1)
    except OSError as err:
        raise ConfigError(str(p), [f"cannot read file: {err.strerror or err}"]) from err
    if len(raw) > MAX_CONFIG_BYTES:
        raise ConfigError(str(p), [f"larger than {MAX_CONFIG_BYTES} bytes (not a config file?)"])
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as err:
        line = raw[:err.start].count(b"\n") + 1
        raise ConfigError(str(p), [f"not UTF-8 text (byte 0x{raw[err.start]:02x} on line {line}; "
                                   "save the file as UTF-8)"]) from err
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(str(p), [f"not valid TOML: {err}"]) from err
    except RecursionError as err:
        raise ConfigError(str(p), ["not valid TOML: nested too deeply"]) from err
    return parse(data, str(p))


def state_path(config: Config, relative: str) -> Path:
    """A path under the state directory (absolute paths pass through)."""
    p = Path(relative)
    return p if p.is_absolute() else Path(config.paths.state_dir) / p
