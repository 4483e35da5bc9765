"""The simulator's configuration: the [sim] section of config/brace.toml, typed and validated."""

import dataclasses
import math
import tomllib
from dataclasses import field, make_dataclass
from pathlib import Path

from brace_sim import REPO_ROOT

MAX_EXTENDS_DEPTH = 8


def load_document(path: Path, depth: int = 0) -> dict:
    """A brace config file as one table: a top-level `extends` names a base file (relative to this
    one) whose keys this file's override, section by section (services/core/src/config.rs does the
    same for the services)."""
    with open(path, "rb") as f:
        doc = tomllib.load(f)
    base = doc.pop("extends", None)
    if base is None:
        return doc
    if not isinstance(base, str):
        raise ValueError(f"{path}: extends must be a file name (a string)")
    if depth + 1 >= MAX_EXTENDS_DEPTH:
        raise ValueError(f"{path}: extends chains more than {MAX_EXTENDS_DEPTH} files (a loop?)")
    merged = load_document(Path(path).parent / base, depth + 1)
    _merge(merged, doc)
    return merged


def _merge(base: dict, over: dict) -> None:
    for key, value in over.items():
        if isinstance(value, dict) and isinstance(base.get(key), dict):
            _merge(base[key], value)
        else:
            base[key] = value


SHIPPED_CONFIG_PATH = REPO_ROOT / "config" / "brace.toml"


def _shipped_sim_defaults() -> dict:
    """The [sim] defaults: config/brace.toml's, which is the services' declaration of every key
    rendered (services/core/src/config; `brace config --defaults`), so both sides share one source."""
    with open(SHIPPED_CONFIG_PATH, "rb") as f:
        return tomllib.load(f)["sim"]


def _field(value):
    """A dataclass field whose type and default are the shipped value's."""
    if isinstance(value, list):
        return list[float], field(default_factory=lambda v=value: list(v))
    return type(value), field(default=value)


class _SimConfigRules:
    """The simulator's checks on its section (the services check only the keys' types)."""

    def validate(self) -> None:
        def check(name: str, ok: bool, what: str) -> None:
            if not ok:
                raise ValueError(f"[sim] {name} = {getattr(self, name)!r}: {what}")

        check("control_decimation", self.control_decimation in (1, 2, 4, 5, 10), "must be 1, 2, 4, 5 or 10")
        check("lidar_beams", 1 <= self.lidar_beams <= 4096, "must be in 1..4096")
        check("lidar_rate_hz", 0 < self.lidar_rate_hz <= 1000, "must be in (0, 1000]")
        check("lidar_range_min_m", 0 <= self.lidar_range_min_m < self.lidar_range_max_m, "must be below max")
        check("lidar_dropout_fraction", 0 <= self.lidar_dropout_fraction < 1, "must be in [0, 1)")
        for name in ("imu_gyro_bias_rad_s", "imu_accel_bias_m_s2"):
            v = getattr(self, name)
            check(name, len(v) == 3 and all(math.isfinite(x) for x in v), "needs 3 finite numbers")
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if isinstance(v, float):
                check(f.name, math.isfinite(v) and v >= 0, "must be finite and >= 0")
        check("lockstep_timeout_s", self.lockstep_timeout_s > 0, "must be > 0")

    @staticmethod
    def from_table(table: dict) -> "SimConfig":
        names = {f.name: f for f in dataclasses.fields(SimConfig)}
        values = {}
        for key, value in table.items():
            if key not in names:
                raise ValueError(f"[sim] unknown key {key!r}; known keys: {', '.join(sorted(names))}")
            default = getattr(SimConfig(), key)
            if isinstance(default, float) and isinstance(value, int) and not isinstance(value, bool):
                value = float(value)
            if type(value) is not type(default):
                raise ValueError(f"[sim] {key} must be {type(default).__name__}, got {value!r}")
            values[key] = value
        cfg = SimConfig(**values)
        cfg.validate()
        return cfg

    @staticmethod
    def load(path: Path | None) -> "SimConfig":
        if path is None:
            return SimConfig()
        return SimConfig.from_table(load_document(path).get("sim", {}))


# The fields are the shipped [sim] keys, with their types and values as defaults.
SimConfig = make_dataclass(
    "SimConfig", [(name, *_field(value)) for name, value in _shipped_sim_defaults().items()], bases=(_SimConfigRules,)
)
