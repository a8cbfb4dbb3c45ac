"""The lab a scan runs in: a lab TOML read and checked, the simulated lab started in-process, the devices connected.

A lab TOML with a `[sim]` table and an empty `[digitizer] port` is a simulated lab: the app starts
sim.lab.SimLab in this process (render hooks from app/acquisition/turntable.py) and hands its run-time endpoints to the
drivers. Any other lab TOML (configs/lab-example.toml) names real ports, and the drivers open those.
"""

from __future__ import annotations

import contextlib
import logging
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from app.acquisition.config import AcquisitionConfig, parse_acquisition_config
from app.acquisition.errors import Interrupted, device_errors
from app.acquisition.turntable import SimTurntable
from app.configs import LAB, LabConfigError, load_config
from drivers.closing import ClosesOnExit
from drivers.config import LabConfig, parse_lab_config
from drivers.digitizer import Digitizer, Identity
from drivers.errors import DeviceError
from drivers.lamp_bank import LampBank
from drivers.lamp_readback import LampReadback
from sim.lab import SimLab, SimLabConfig, parse_sim_config
from sim.lab import main as sim_lab_main

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class LabSpec:
    """A checked lab TOML: the drivers' side, the acquisition limits, and the simulator's side if simulated."""

    path: Path
    devices: LabConfig
    acquisition: AcquisitionConfig
    sim: SimLabConfig | None

    @property
    def simulated(self) -> bool:
        """True when the app runs the lab itself."""
        return self.sim is not None


def load_lab(path: str | Path) -> LabSpec:
    """Read and check every table of a lab TOML (app.configs.load_config); errors are one line naming the file and
    the table or key (LabConfigError)."""
    path = Path(path).expanduser().resolve()
    return load_config(path, LAB, lambda data: lab_spec(path, data))


def lab_spec(path: Path, data: Mapping[str, Any]) -> LabSpec:
    """The LabSpec of a parsed lab TOML; the drivers' and the simulator's errors become LabConfigError."""
    try:
        devices = parse_lab_config(data)
        acquisition = parse_acquisition_config(data.get("acquisition", {}))
        sim = parse_sim_config(data) if _is_simulated(data) else None
    except ValueError as exc:   # drivers.errors.ConfigError, sim.lab.LabConfigError
        raise LabConfigError(" ".join(str(exc).removeprefix("config ").split())) from exc
    return LabSpec(path, devices, acquisition, sim)


def _is_simulated(data: Mapping[str, Any]) -> bool:
    """A [sim] table and no digitizer port: the app starts the simulated lab."""
    digitizer = data.get("digitizer", {})
    return "sim" in data and isinstance(digitizer, Mapping) and not digitizer.get("port")


@contextlib.contextmanager
def open_lab(spec: LabSpec, turntable: SimTurntable | None, **sim_overrides: Any) -> Iterator[LabConfig]:
    """The driver configuration to connect with; for a simulated lab, SimLab runs for the duration."""
    if spec.sim is None:
        yield spec.devices
        return
    if turntable is None:
        raise ValueError(f"lab {spec.path} is simulated: a scene must be on its turntable")
    sim = replace(spec.sim, **sim_overrides) if sim_overrides else spec.sim
    with SimLab(sim, turntable.range_image, turntable.texture) as lab:
        yield spec.devices.with_endpoints(**lab.endpoints())


class LabDevices(ClosesOnExit):
    """The connected digitizer and lamp bank; closing (also on every error) switches every lamp off."""

    device = "lab"   # its name in the log

    def __init__(self, digitizer: Digitizer, lamp_bank: LampBank, identity: Identity) -> None:
        self.digitizer, self.lamp_bank, self.identity = digitizer, lamp_bank, identity

    @classmethod
    def connect(cls, config: LabConfig) -> LabDevices:
        """Open the digitizer (identify, leave a stale scan or fault, home) and the lamp bank (all off, verified).

        On any failure the lamp bank is switched off and read back all the same (also when the digitizer failed
        first); a DeviceError or Interrupted leaving here carries that read-back as `lamps`.
        """
        digitizer = Digitizer(config.digitizer)
        bank = LampBank(config.lamp_bank)
        try:
            identity = digitizer.identify()
            _recover(digitizer)
            bank.connect()
            digitizer.home()
        except BaseException as exc:
            lamps = _lamps_after_failed_connect(bank)
            if isinstance(exc, (DeviceError, Interrupted)) and exc.lamps is None:
                exc.lamps = lamps
            digitizer.close()
            raise
        return cls(digitizer, bank, identity)

    @property
    def lamps(self) -> LampReadback | None:
        """The lamp bank's last final read-back (after close(), the one close made)."""
        return self.lamp_bank.readback

    def describe(self) -> dict[str, str]:
        """Device names and identity for the session log."""
        i = self.identity
        return {"digitizer": self.digitizer.device, "identity": f"{i.vendor},{i.model},{i.serial},{i.firmware}",
                "lamp_bank": self.lamp_bank.device}

    def close(self) -> None:
        """All lamps off and read back, both links closed; the digitizer is closed even if the bank fails. A lamp
        still on (or a bank that could not be read) is an AcquisitionError carrying the read-back."""
        try:
            with device_errors("close"):
                self.lamp_bank.close()
        finally:
            self.digitizer.close()


def _lamps_after_failed_connect(bank: LampBank) -> LampReadback:
    """The read-back of a bank whose lab failed to connect: the one its own connect made, or a fresh shut-off."""
    if bank.connected:
        with contextlib.suppress(DeviceError):
            bank.close()
        return bank.readback or LampReadback.unknown(bank.device, "no read-back was made")
    if bank.readback is not None:
        return bank.readback
    lamps = bank.shut_off()
    bank.close()
    return lamps


def connect_devices(config: LabConfig) -> LabDevices:
    """LabDevices.connect with a device failure raised as AcquisitionError (`device: connect: step: detail`)."""
    with device_errors("connect"):
        return LabDevices.connect(config)


def _recover(digitizer: Digitizer) -> None:
    """Leave what a crashed run may have left: abort a running scan, clear a fault."""
    status = digitizer.status()
    if status.state == "BUSY":
        log.warning("%s: scan %s still running from an earlier run; aborting it", digitizer.device, status.scan_id)
        digitizer.abort()
    elif status.state == "ERROR":
        log.warning("%s: device in fault state %s; clearing it", digitizer.device, status.code)
        digitizer.clear()


def run_sim_lab(spec: LabSpec, turntable: SimTurntable) -> int:
    """`refscan sim-lab`: serve the simulated lab with this turntable until Ctrl-C (sim.lab.main prints endpoints)."""
    if spec.sim is None:
        raise ValueError(f"lab {spec.path} has no [sim] table (or names a digitizer port): not a simulated lab")
    return sim_lab_main(["--config", str(spec.path)], turntable.range_image, turntable.texture)
