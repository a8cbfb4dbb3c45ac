"""The drivers' own configuration: validated dataclasses read from the lab TOML ([digitizer], [lamp_bank])."""

from __future__ import annotations

import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any

from drivers.errors import ConfigError


def builtin_profiles() -> dict[str, dict[str, Any]]:
    """Relay-board profiles shipped as data (a fresh copy); config tables may add or replace them."""
    return {
        "two-32ch": {
            "board_coils": 32,
            "blocks": [
                {"unit": 1, "first_lamp": 0, "first_coil": 0, "count": 30},
                {"unit": 2, "first_lamp": 30, "first_coil": 0, "count": 30},
            ],
        },
        "one-64ch": {
            "board_coils": 64,
            "blocks": [{"unit": 1, "first_lamp": 0, "first_coil": 0, "count": 60}],
        },
    }


DEFAULT_PROFILE = "two-32ch"
N_LAMPS = 60


@dataclass(frozen=True)
class RelayProfile:
    """Lamp -> (unit id, coil) for one relay-board arrangement."""

    name: str
    board_coils: int
    mapping: tuple[tuple[int, int], ...]

    @property
    def units(self) -> tuple[int, ...]:
        """Unit ids in first-use order."""
        return tuple(dict.fromkeys(unit for unit, _ in self.mapping))

    def lamps_of(self, unit: int) -> list[tuple[int, int]]:
        """(lamp, coil) pairs on one unit, by coil."""
        return sorted(((lamp, coil) for lamp, (u, coil) in enumerate(self.mapping) if u == unit), key=lambda p: p[1])


@dataclass(frozen=True)
class DigitizerConfig:
    """Serial digitizer settings (port is a device path or a pyserial URL)."""

    port: str = ""
    baudrate: int = 115200
    timeout: float = 1.0
    retries: int = 2
    retry_delay: float = 0.2
    home_timeout: float = 30.0
    scan_timeout: float = 120.0
    progress_timeout: float = 10.0
    drop_folder: Path = Path("drop")
    image_timeout: float = 10.0
    image_settle: float = 0.1
    verify_images: bool = True
    name: str = "digitizer"


@dataclass(frozen=True)
class LampBankConfig:
    """Modbus relay board settings (TCP or RTU) and lamp-safety limits."""

    transport: str = "tcp"
    host: str = "127.0.0.1"
    port: int = 502
    serial_port: str = ""
    baudrate: int = 19200
    parity: str = "N"
    bytesize: int = 8
    stopbits: int = 1
    timeout: float = 0.5
    retries: int = 2
    inter_frame_delay: float = 0.005
    max_on_time: float = 60.0
    n_lamps: int = N_LAMPS
    profile: RelayProfile = field(default_factory=lambda: build_profile(DEFAULT_PROFILE, {}, N_LAMPS))
    name: str = "lamp bank"

    @property
    def endpoint(self) -> str:
        """Human-readable bus address: `tcp host:port` or `rtu <serial port>`."""
        return f"tcp {self.host}:{self.port}" if self.transport == "tcp" else f"rtu {self.serial_port}"


@dataclass(frozen=True)
class LabConfig:
    """Both devices of one lab."""

    digitizer: DigitizerConfig
    lamp_bank: LampBankConfig

    def with_endpoints(
        self,
        serial_port: str | None = None,
        modbus_address: tuple[str, int] | None = None,
        modbus_serial_port: str | None = None,
        drop_folder: Path | str | None = None,
    ) -> LabConfig:
        """Copy with run-time endpoints filled in (e.g. those a SimLab picked)."""
        dig, bank = self.digitizer, self.lamp_bank
        if serial_port is not None:
            dig = replace(dig, port=serial_port)
        if drop_folder is not None:
            dig = replace(dig, drop_folder=Path(drop_folder))
        if modbus_address is not None:
            bank = replace(bank, transport="tcp", host=modbus_address[0], port=int(modbus_address[1]))
        if modbus_serial_port is not None:
            bank = replace(bank, transport="rtu", serial_port=modbus_serial_port)
        return LabConfig(dig, bank)


def load_lab_config(path: str | Path) -> LabConfig:
    """Read and validate the [digitizer] and [lamp_bank] tables of a lab TOML file."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise ConfigError(str(path), f"cannot read: {exc}") from exc
    return parse_lab_config(data)


def parse_lab_config(data: Mapping[str, Any]) -> LabConfig:
    """Validate an already-parsed lab TOML document."""
    return LabConfig(
        parse_digitizer(_table(data, "digitizer", "digitizer")),
        parse_lamp_bank(_table(data, "lamp_bank", "lamp_bank")),
    )


def parse_digitizer(table: Mapping[str, Any]) -> DigitizerConfig:
    """Validate a [digitizer] table."""
    values = table_fields(DigitizerConfig, table, "digitizer")
    cfg = DigitizerConfig(**values)
    _positive(cfg, "digitizer", ("baudrate", "timeout", "home_timeout", "scan_timeout", "progress_timeout"))
    _non_negative(cfg, "digitizer", ("retries", "retry_delay", "image_timeout", "image_settle"))
    return cfg


def parse_lamp_bank(table: Mapping[str, Any]) -> LampBankConfig:
    """Validate a [lamp_bank] table (profiles included)."""
    table = dict(table)
    profiles = table.pop("profiles", {})
    if not isinstance(profiles, Mapping):
        raise ConfigError("lamp_bank.profiles", "must be a table of profile tables")
    profile_name = table.pop("profile", DEFAULT_PROFILE)
    if not isinstance(profile_name, str):
        raise ConfigError("lamp_bank.profile", f"expected a profile name, got {profile_name!r}")
    values = table_fields(LampBankConfig, table, "lamp_bank", skip=("profile",),
                          others=("profile", "profiles"))
    n_lamps = values.get("n_lamps", N_LAMPS)
    values["profile"] = build_profile(profile_name, profiles, n_lamps)
    cfg = LampBankConfig(**values)
    if cfg.transport not in ("tcp", "rtu"):
        raise ConfigError("lamp_bank.transport", f"expected 'tcp' or 'rtu', got {cfg.transport!r}")
    if cfg.transport == "rtu" and not cfg.serial_port:
        raise ConfigError("lamp_bank.serial_port", "required when transport = 'rtu'")
    if cfg.parity not in ("N", "E", "O"):
        raise ConfigError("lamp_bank.parity", f"expected 'N', 'E' or 'O', got {cfg.parity!r}")
    if not 0 <= cfg.port <= 65535:
        raise ConfigError("lamp_bank.port", f"expected 0..65535, got {cfg.port}")
    _positive(cfg, "lamp_bank", ("baudrate", "timeout", "n_lamps"))
    _non_negative(cfg, "lamp_bank", ("retries", "inter_frame_delay", "max_on_time"))
    return cfg


def build_profile(name: str, extra: Mapping[str, Any], n_lamps: int = N_LAMPS) -> RelayProfile:
    """Build the named profile from config tables (or the built-ins) and check it covers every lamp once."""
    key = f"lamp_bank.profiles.{name}"
    builtin = builtin_profiles()
    spec = extra.get(name, builtin.get(name))
    if spec is None:
        known = sorted(set(builtin) | set(extra))
        raise ConfigError("lamp_bank.profile", f"unknown profile {name!r} (known: {', '.join(known)})")
    if not isinstance(spec, Mapping):
        raise ConfigError(key, "must be a table")
    unknown = set(spec) - {"board_coils", "blocks"}
    if unknown:
        raise ConfigError(f"{key}.{sorted(unknown)[0]}", "unknown key; valid keys: board_coils, blocks")
    board_coils = _int(spec.get("board_coils"), f"{key}.board_coils")
    if not 1 <= board_coils <= 2000:
        raise ConfigError(f"{key}.board_coils", f"expected 1..2000, got {board_coils}")
    blocks = spec.get("blocks")
    if not isinstance(blocks, (list, tuple)) or not blocks:
        raise ConfigError(f"{key}.blocks", "expected a non-empty list of {unit, first_lamp, first_coil, count}")
    mapping: dict[int, tuple[int, int]] = {}
    used: set[tuple[int, int]] = set()
    for i, block in enumerate(blocks):
        bkey = f"{key}.blocks[{i}]"
        if not isinstance(block, Mapping) or set(block) != {"unit", "first_lamp", "first_coil", "count"}:
            raise ConfigError(bkey, "expected exactly the keys unit, first_lamp, first_coil, count")
        unit, lamp0, coil0, count = (
            _int(block[k], f"{bkey}.{k}") for k in ("unit", "first_lamp", "first_coil", "count")
        )
        if not 1 <= unit <= 247:
            raise ConfigError(f"{bkey}.unit", f"expected a Modbus unit id 1..247, got {unit}")
        if count < 1 or coil0 < 0 or coil0 + count > board_coils:
            raise ConfigError(bkey, f"coils {coil0}..{coil0 + count - 1} do not fit a {board_coils}-coil board")
        for k in range(count):
            lamp, where = lamp0 + k, (unit, coil0 + k)
            if lamp in mapping or not 0 <= lamp < n_lamps:
                raise ConfigError(bkey, f"lamp {lamp} is out of 0..{n_lamps - 1} or mapped twice")
            if where in used:
                raise ConfigError(bkey, f"unit {unit} coil {coil0 + k} is mapped twice")
            mapping[lamp] = where
            used.add(where)
    if len(mapping) != n_lamps:
        missing = sorted(set(range(n_lamps)) - set(mapping))
        raise ConfigError(f"{key}.blocks", f"lamps {missing[:5]}... have no coil")
    return RelayProfile(name, board_coils, tuple(mapping[lamp] for lamp in range(n_lamps)))


def _table(data: Mapping[str, Any], name: str, key: str) -> Mapping[str, Any]:
    """A sub-table (missing = empty)."""
    table = data.get(name, {})
    if not isinstance(table, Mapping):
        raise ConfigError(key, "must be a table")
    return table


def table_fields(
    cls: type, table: Mapping[str, Any], section: str, *, skip: tuple[str, ...] = (), others: tuple[str, ...] = ()
) -> dict[str, Any]:
    """Check keys and types of a TOML table against a dataclass (the lab configs' one checker); return constructor
    kwargs. Unknown keys are errors naming section.key and listing the valid keys (the fields not skipped, and
    `others`, read by the caller); wrong types name the key."""
    types = {f.name: f.type for f in fields(cls) if f.name not in skip}
    out: dict[str, Any] = {}
    for key, value in table.items():
        if key not in types:
            raise ConfigError(f"{section}.{key}", f"unknown key; valid keys: {', '.join([*types, *others])}")
        out[key] = _coerce(value, types[key], f"{section}.{key}")
    return out


def _coerce(value: Any, type_name: Any, key: str) -> Any:
    """Check one value against a dataclass field type (annotations are strings here)."""
    name = type_name if isinstance(type_name, str) else getattr(type_name, "__name__", str(type_name))
    if name == "bool":
        if not isinstance(value, bool):
            raise ConfigError(key, f"expected true or false, got {value!r}")
        return value
    if name == "int":
        return _int(value, key)
    if name == "float":
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(key, f"expected a number, got {value!r}")
        return float(value)
    if name == "str":
        if not isinstance(value, str):
            raise ConfigError(key, f"expected a string, got {value!r}")
        return value
    if name == "Path":
        if not isinstance(value, str):
            raise ConfigError(key, f"expected a path string, got {value!r}")
        return Path(value).expanduser()
    raise ConfigError(key, f"unsupported field type {name}")  # pragma: no cover


def _int(value: Any, key: str) -> int:
    """An integer (not a bool)."""
    if isinstance(value, bool) or not isinstance(value, int):
        raise ConfigError(key, f"expected an integer, got {value!r}")
    return value


def _positive(cfg: Any, section: str, names: tuple[str, ...]) -> None:
    """Each named field > 0."""
    for name in names:
        if getattr(cfg, name) <= 0:
            raise ConfigError(f"{section}.{name}", f"must be > 0, got {getattr(cfg, name)}")


def _non_negative(cfg: Any, section: str, names: tuple[str, ...]) -> None:
    """Each named field >= 0."""
    for name in names:
        if getattr(cfg, name) < 0:
            raise ConfigError(f"{section}.{name}", f"must be >= 0, got {getattr(cfg, name)}")
