"""The [cluster] table of a lab TOML: which Dask scheduler `refscan reestimate` uses and the lab's TLS certificates.

Mutual TLS is Dask's authentication: the scheduler (started with --tls-ca-file/--tls-cert/--tls-key) accepts
only peers whose certificate the lab's CA signed, and refscan checks the scheduler's certificate against the same
CA. The three files are given together or not at all; relative paths are read from the lab file's folder. The
command line's --scheduler, --tls-ca, --tls-cert and --tls-key override the table (docs/reestimate.md).
"""

from __future__ import annotations

from dataclasses import dataclass, fields, replace
from pathlib import Path
from typing import Any

from app.configs import LAB, LabConfigError, load_config
from drivers.config import table_fields
from drivers.errors import ConfigError

SECTION = "cluster"
TLS_FIELDS = ("tls_ca_file", "tls_cert", "tls_key")


@dataclass(frozen=True)
class ClusterConfig:
    """A Dask scheduler address ("" = none configured) and the CA, client certificate and key for mutual TLS."""

    scheduler: str = ""
    tls_ca_file: str = ""
    tls_cert: str = ""
    tls_key: str = ""
    connect_timeout: float = 20.0     # s to reach the scheduler before giving up

    def __post_init__(self) -> None:
        given = [name for name in TLS_FIELDS if getattr(self, name)]
        if given and len(given) != len(TLS_FIELDS):
            missing = [name for name in TLS_FIELDS if name not in given]
            raise ConfigError(f"{SECTION}.{missing[0]}", "missing: the CA, certificate and key (--tls-ca, --tls-cert, "
                                                         f"--tls-key) are given together; only {', '.join(given)} "
                                                         "given")
        if not self.connect_timeout > 0:
            raise ConfigError(f"{SECTION}.connect_timeout", f"must be > 0, got {self.connect_timeout}")

    @property
    def tls(self) -> bool:
        """True when the certificates for mutual TLS are configured."""
        return bool(self.tls_ca_file)

    def overridden(self, **values: str | None) -> ClusterConfig:
        """The config with the command line's non-empty values (same field names) in place of the table's."""
        known = {f.name for f in fields(self)}
        return replace(self, **{k: v for k, v in values.items() if k in known and v})


def parse_cluster_config(table: Any, base: Path | None = None) -> ClusterConfig:
    """Validate a [cluster] table (known keys, strings and numbers where they belong); relative certificate paths
    are taken from `base` (the lab file's folder)."""
    if not isinstance(table, dict):
        raise ConfigError(SECTION, "must be a table")
    values = table_fields(ClusterConfig, table, SECTION)
    for name in TLS_FIELDS:
        if values.get(name) and base is not None:
            values[name] = str((base / Path(values[name]).expanduser()).resolve())
    return ClusterConfig(**values)


def load_cluster_config(path: str | Path) -> ClusterConfig:
    """[cluster] of a lab TOML file (missing table = no scheduler, no TLS); errors are one-line LabConfigErrors
    naming the file and the key."""
    path = Path(path).expanduser().resolve()

    def build(data: dict[str, Any]) -> ClusterConfig:
        try:
            return parse_cluster_config(data.get(SECTION, {}), path.parent)
        except ConfigError as exc:
            raise LabConfigError(" ".join(str(exc).removeprefix("config ").split())) from exc

    return load_config(path, LAB, build)
