"""The GUI's connection to a lab: app.acquisition.devices held open between operations (no Qt).

The lab's devices are reached only through app.acquisition: every failure of theirs arrives here as an
AcquisitionError naming the device and the step.
"""

from __future__ import annotations

import contextlib
import threading
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from app.acquisition.devices import LabDevices, LabSpec, connect_devices, load_lab, open_lab
from app.acquisition.errors import LampReadback, device_errors
from app.acquisition.scan import RENDER_DEFAULTS
from app.acquisition.simulate import SimOptions
from app.acquisition.turntable import SimTurntable
from app.session.store import Session
from estimation.core.rig import RigConfig


@dataclass(frozen=True)
class DeviceRow:
    """One line of the devices table."""

    name: str
    identity: str
    endpoint: str
    state: str


class LazyTurntable:
    """The simulated turntable: a scene is chosen at connect; the rig (and recorded scene) when a session opens."""

    def __init__(self, scene: str, options: SimOptions) -> None:
        self.scene, self.options = scene, options
        self._table: SimTurntable | None = None
        self._lock = threading.Lock()

    def use(self, rig: RigConfig, scene: str | None = None, options: SimOptions | None = None) -> None:
        """Render this scene on this rig from now on (the renderer is rebuilt only when something changed)."""
        with self._lock:
            self.scene, self.options = scene or self.scene, options or self.options
            t = self._table
            if t is None or t.rig != rig or t.scene != self.scene or t.options != self.options:
                self._table = SimTurntable(self.scene, rig, self.options)

    def _current(self) -> SimTurntable:
        """The turntable in use, or an error the digitizer reports as a frame-grabber fault."""
        with self._lock:
            if self._table is None:
                raise RuntimeError("no session is open, so the simulated turntable has no rig")
            return self._table

    def range_image(self) -> np.ndarray:
        """Range hook of the simulated digitizer."""
        return self._current().range_image()

    def texture(self, lamps: frozenset[int]) -> np.ndarray:
        """Texture hook of the simulated digitizer."""
        return self._current().texture(lamps)

    def truth(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Ground truth of the scene on the current rig."""
        return self._current().truth()


def session_options(session: Session) -> SimOptions:
    """How a simulated session is rendered: its [render] table and seed, else refscan scan's defaults."""
    render = {**RENDER_DEFAULTS, **{k: v for k, v in session.manifest.get("render", {}).items()
                                    if k in RENDER_DEFAULTS}}
    return SimOptions(seed=session.seed or 0, **render)


class LabLink:
    """A connected lab: the devices (and the simulated lab, if this process runs it) until close()."""

    def __init__(self, spec: LabSpec, devices: LabDevices, stack: contextlib.ExitStack,
                 turntable: LazyTurntable | None) -> None:
        self.spec, self.devices, self.turntable = spec, devices, turntable
        self._stack = stack

    @classmethod
    def connect(cls, lab_path: str | Path, scene: str = "duck", options: SimOptions | None = None,
                rig: RigConfig | None = None) -> LabLink:
        """Read the lab TOML, start its simulated lab if it is one, connect both devices (all lamps off)."""
        spec = load_lab(lab_path)
        defaults = SimOptions(**{**RENDER_DEFAULTS, "range_noise": spec.sim.range_noise if spec.sim else 0.0})
        turntable = LazyTurntable(scene, options or defaults) if spec.simulated else None
        stack = contextlib.ExitStack()
        try:
            if turntable is not None and rig is not None:
                turntable.use(rig)
            config = stack.enter_context(open_lab(spec, turntable))
            devices = connect_devices(config)
            stack.callback(devices.close)
        except BaseException:
            stack.close()
            raise
        return cls(spec, devices, stack, turntable)

    @property
    def simulated(self) -> bool:
        """True when this process runs the simulated lab."""
        return self.spec.simulated

    def use_session(self, session: Session) -> None:
        """Point the simulated turntable at a session: its rig, its recorded scene and render options."""
        if self.turntable is not None:
            self.turntable.use(session.rig, session.scene, session_options(session))

    def render_table(self) -> dict:
        """The simulated digitizer's render options, as refscan scan records them ([render], capture meta)."""
        o = self.turntable.options if self.turntable is not None else SimOptions()
        return o.render_table()

    def lamps_on(self) -> list[int]:
        """Lamps the relay board reports on (read back over the bus)."""
        with device_errors("read back the lamps"):
            return [p for p, on in enumerate(self.devices.lamp_bank.read_states()) if on]

    def all_off(self) -> LampReadback:
        """Every lamp off and every coil read back (one fresh connection if the link dropped); never raises."""
        return self.devices.lamp_bank.shut_off()

    def rows(self) -> list[DeviceRow]:
        """Identity and live state of each device (queries both over their links)."""
        dig, bank, ident = self.devices.digitizer, self.devices.lamp_bank, self.devices.identity
        with device_errors("device status"):
            st = dig.status()
        state = {"IDLE": f"idle (last scan {st.last_id})", "BUSY": f"busy: {st.kind} scan {st.scan_id} {st.percent}%",
                 "ERROR": f"fault {st.code}"}.get(st.state, st.state)
        on = self.lamps_on()
        rows = [
            DeviceRow("digitizer", f"{ident.vendor} {ident.model} s/n {ident.serial} fw {ident.firmware}",
                      dig.config.port, state),
            DeviceRow("lamp bank", f"profile {bank.profile.name}, {bank.n_lamps} lamps",
                      bank.config.endpoint, "all lamps off" if not on else f"lamps on: {', '.join(map(str, on))}"),
        ]
        if self.simulated:
            scene = self.turntable.scene if self.turntable else "-"
            rows.append(DeviceRow("simulated lab", f"scene {scene} on the turntable", str(self.spec.path),
                                  "running in this process"))
        return rows

    def close(self) -> LampReadback | None:
        """All lamps off and read back, links closed, the simulated lab stopped; the final read-back (an
        AcquisitionError carrying it if a lamp still reads on or the bank could not be read)."""
        with device_errors("disconnect"):
            self._stack.close()
        return self.devices.lamps
