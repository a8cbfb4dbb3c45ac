"""Which Dask schedulers `refscan reestimate` may connect to, and with what security.

A Dask scheduler runs whatever any connected client submits, on its workers and on itself, and can send a
connected client data that Dask unpickles (docs/reestimate.md). So refscan connects only
- over tls:// with the lab's CA, client certificate and key (mutual TLS: only holders of a certificate signed by the
  lab's CA can connect, and the scheduler must prove it holds one too), or
- over tcp:// to a scheduler on this machine (every address the host resolves to is loopback), which trusts every
  local user who can reach the port.
Anything else is refused with a one-line ClusterAccessError before a connection is tried.
"""

from __future__ import annotations

import ipaddress
import socket
from dataclasses import dataclass
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

from app.quality.cluster_config import ClusterConfig

SCHEMES = ("tcp", "tls")
FLAGS = {"tls_ca_file": "--tls-ca", "tls_cert": "--tls-cert", "tls_key": "--tls-key"}


class ClusterAccessError(ValueError):
    """A scheduler refscan will not connect to as asked (its address, the TLS settings); one line."""


@dataclass(frozen=True)
class ClusterAccess:
    """A scheduler address refscan may connect to, with the config it connects with."""

    address: str
    config: ClusterConfig
    loopback: bool

    def security(self) -> Any:
        """The distributed.Security to connect with: mutual TLS with the lab's files, or none (loopback tcp)."""
        from distributed import Security  # lazy: Dask (distributed) only when a cluster is asked for

        if not self.config.tls:
            return Security(require_encryption=False)
        return Security(require_encryption=True, tls_ca_file=self.config.tls_ca_file,
                        tls_client_cert=self.config.tls_cert, tls_client_key=self.config.tls_key)


def cluster_access(address: str, config: ClusterConfig) -> ClusterAccess:
    """The checked access to the scheduler at `address` (tcp://HOST:PORT or tls://HOST:PORT) under `config`."""
    scheme, host = split_address(address)
    if scheme == "tls" and not config.tls:
        raise ClusterAccessError(f"scheduler {address}: tls:// needs the lab's CA, client certificate and key "
                                 "(--tls-ca, --tls-cert, --tls-key, or [cluster] in the --lab TOML)")
    if scheme == "tcp" and config.tls:
        raise ClusterAccessError(f"scheduler {address}: TLS certificates are configured, so connect with "
                                 "tls://HOST:PORT (the scheduler started with --protocol tls)")
    if config.tls:
        for name, flag in FLAGS.items():
            check_readable(getattr(config, name), f"{flag} (cluster.{name})")
        return ClusterAccess(address, config, loopback=is_loopback(host))
    if not is_loopback(host):
        raise ClusterAccessError(f"refusing scheduler {address}: {host} is not a loopback address and no TLS is "
                                 "configured (an unauthenticated Dask scheduler runs anyone's code; use tls:// with "
                                 "--tls-ca, --tls-cert, --tls-key, or a scheduler on 127.0.0.1; docs/reestimate.md)")
    return ClusterAccess(address, config, loopback=True)


def split_address(address: str) -> tuple[str, str]:
    """(scheme, host) of tcp://HOST:PORT or tls://HOST:PORT; anything else is a ClusterAccessError."""
    parts = urlsplit(address)
    try:
        _ = parts.port                  # a malformed port raises here
    except ValueError:
        raise ClusterAccessError(f"scheduler {address!r}: the port is not a number") from None
    if parts.scheme not in SCHEMES or not parts.hostname or parts.path not in ("", "/"):
        raise ClusterAccessError(f"scheduler {address!r}: expected tcp://HOST:PORT or tls://HOST:PORT")
    return parts.scheme, parts.hostname


def is_loopback(host: str) -> bool:
    """True when every address `host` resolves to is a loopback address (127.0.0.0/8, ::1)."""
    try:
        infos = socket.getaddrinfo(host, None, proto=socket.IPPROTO_TCP)
    except (socket.gaierror, UnicodeError):
        return False
    addresses = {info[4][0].split("%")[0] for info in infos}
    return bool(addresses) and all(ipaddress.ip_address(a).is_loopback for a in addresses)


def check_readable(path: str, what: str) -> None:
    """The file exists and can be read (else a ClusterAccessError naming it)."""
    p = Path(path)
    if not p.is_file():
        raise ClusterAccessError(f"{what} {path}: no such file")
    try:
        p.read_bytes()
    except OSError as exc:
        raise ClusterAccessError(f"{what} {path}: cannot be read ({exc.strerror})") from None
