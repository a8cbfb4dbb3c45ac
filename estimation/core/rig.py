"""The scanning rig of RIG.md: validated configuration and vectorised geometry."""

from __future__ import annotations

import dataclasses
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from estimation.core.config_table import ConfigError as ConfigError  # the base of every config error family
from estimation.core.config_table import RigConfigError, check_tables, config_from_table, table_fields

# The smallest image the geometry works on: two rows make one quad row of the grid mesh, three columns the
# smallest closed ring around the axis.
MIN_ROWS, MIN_COLS = 2, 3


@dataclass(frozen=True)
class SensorConfig:
    """The texture camera: linear radiance to recorded value (sim/sensor.py)."""

    gain: float = 1.0
    full_well: float = 100000.0
    read_noise: float = 0.02
    saturation: float = 100.0
    bits: int = 12


@dataclass(frozen=True)
class RigConfig:
    """Rig geometry, lamp grid, class thresholds and sensor, as RIG.md fixes them."""

    n_rows: int = 256
    n_cols: int = 256
    z_min: float = 0.0
    z_max: float = 0.30
    r_cam: float = 1.0
    object_radius: float = 0.15
    grid_rows: int = 5
    grid_cols: int = 12
    pitch: float = 0.05
    r_lamp: float = 0.40
    z_c: float = 0.15
    intensity: float = 1.0
    gains: tuple[float, ...] = ()
    theta_th1_deg: float = 60.0
    theta_th2_deg: float = 20.0
    depth_jump: float = 0.01
    sensor: SensorConfig = field(default_factory=SensorConfig)

    def __post_init__(self) -> None:
        _check(_is_int(self.n_rows) and self.n_rows >= MIN_ROWS, "scan.n_rows", self.n_rows,
               f"an integer >= {MIN_ROWS}")
        _check(_is_int(self.n_cols) and self.n_cols >= MIN_COLS, "scan.n_cols", self.n_cols,
               f"an integer >= {MIN_COLS}")
        _check(self.z_max > self.z_min, "scan.z_max", self.z_max, "greater than scan.z_min")
        _check(self.object_radius > 0, "scan.object_radius", self.object_radius, "positive")
        _check(self.r_lamp > self.object_radius, "lamps.r_lamp", self.r_lamp, "outside scan.object_radius")
        _check(self.r_cam > self.object_radius, "scan.r_cam", self.r_cam, "outside scan.object_radius")
        _check(self.grid_rows >= 1, "lamps.grid_rows", self.grid_rows, "an integer >= 1")
        _check(self.grid_cols >= 1, "lamps.grid_cols", self.grid_cols, "an integer >= 1")
        _check(self.pitch > 0, "lamps.pitch", self.pitch, "positive")
        _check(self.intensity > 0, "lamps.intensity", self.intensity, "positive")
        if self.gains:
            _check(len(self.gains) == self.n_lamps, "lamps.gains", f"{len(self.gains)} values",
                   f"{self.n_lamps} values (lamps.grid_rows*lamps.grid_cols)")
            _check(all(g >= 0 and math.isfinite(g) for g in self.gains), "lamps.gains", "a value",
                   "finite and >= 0")
        _check(0 < self.theta_th2_deg <= self.theta_th1_deg < 90, "classes.theta_th1_deg/theta_th2_deg",
               (self.theta_th1_deg, self.theta_th2_deg), "0 < theta_th2 <= theta_th1 < 90")
        _check(self.depth_jump > 0, "mesh.depth_jump", self.depth_jump, "positive")
        s = self.sensor
        _check(s.gain > 0, "sensor.gain", s.gain, "positive")
        _check(s.full_well > 0, "sensor.full_well", s.full_well, "positive")
        _check(s.read_noise >= 0, "sensor.read_noise", s.read_noise, ">= 0")
        _check(s.saturation > 0, "sensor.saturation", s.saturation, "positive")
        _check(0 <= s.bits <= 32, "sensor.bits", s.bits, "an integer 0..32 (0 = no quantisation)")

    @property
    def n_lamps(self) -> int:
        """Number of candidate lamp positions (60 on the default rig)."""
        return self.grid_rows * self.grid_cols

    @property
    def lamp_gains(self) -> np.ndarray:
        """Per-lamp gain [n_lamps] (all 1 unless configured)."""
        return np.asarray(self.gains if self.gains else [1.0] * self.n_lamps, dtype=np.float64)

    @property
    def theta_th1(self) -> float:
        """theta_th1 in radians (eq. 3)."""
        return math.radians(self.theta_th1_deg)

    @property
    def theta_th2(self) -> float:
        """theta_th2 in radians (eq. 4)."""
        return math.radians(self.theta_th2_deg)

    def with_size(self, n_rows: int | None = None, n_cols: int | None = None) -> RigConfig:
        """The same rig scanning at another resolution; None keeps a side, any other value is checked (0 is an
        error, not the default)."""
        return dataclasses.replace(self, n_rows=self.n_rows if n_rows is None else n_rows,
                                   n_cols=self.n_cols if n_cols is None else n_cols)

    def to_toml_dict(self) -> dict:
        """The rig as the nested tables of configs/rig.toml (round-trips through load)."""
        out: dict = {section: {} for section in _SECTIONS.values()}
        for name, section in _SECTIONS.items():
            value = getattr(self, name)
            if name == "gains":
                if not value:
                    continue
                value = list(value)
            out[section][name] = value
        out["sensor"] = dataclasses.asdict(self.sensor)
        return out


_SECTIONS = {
    "n_rows": "scan", "n_cols": "scan", "z_min": "scan", "z_max": "scan", "r_cam": "scan",
    "object_radius": "scan", "grid_rows": "lamps", "grid_cols": "lamps", "pitch": "lamps",
    "r_lamp": "lamps", "z_c": "lamps", "intensity": "lamps", "gains": "lamps",
    "theta_th1_deg": "classes", "theta_th2_deg": "classes", "depth_jump": "mesh",
}


RIG_TABLES = (*dict.fromkeys(_SECTIONS.values()), "sensor")


def _is_int(value: object) -> bool:
    """True for an integer that is not a bool (numpy integers included)."""
    return isinstance(value, (int, np.integer)) and not isinstance(value, bool)


def _check(ok: bool, key: str, value: object, expected: str) -> None:
    if not ok:
        raise RigConfigError(f"{key} = {value!r} is invalid; expected {expected}")


def rig_from_dict(data: dict) -> RigConfig:
    """Build a validated RigConfig from the nested tables of rig.toml; unknown tables and keys are errors."""
    check_tables(data, RIG_TABLES, RigConfigError)
    kw: dict = {}
    for section in RIG_TABLES[:-1]:
        only = [name for name, table in _SECTIONS.items() if table == section]
        kw.update(table_fields(RigConfig, data.get(section, {}), section, RigConfigError, only=only, finite=True))
    sensor = config_from_table(SensorConfig, data.get("sensor", {}), "sensor", RigConfigError, finite=True)
    return RigConfig(**kw, sensor=sensor)


def load_rig(path: str | Path) -> RigConfig:
    """Read and validate a rig TOML file (configs/rig.toml); the app reads it with app.configs.load_config."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise RigConfigError("does not exist", path) from None
    except tomllib.TOMLDecodeError as e:
        raise RigConfigError(f"is not valid TOML ({' '.join(str(e).split())})", path) from None
    try:
        return rig_from_dict(data)
    except RigConfigError as e:
        raise e.in_file(path) from None


# ---------------------------------------------------------------- geometry (RIG.md "Frame and rotation")

def column_angles(rig: RigConfig) -> np.ndarray:
    """phi_j = 2*pi*j/n_cols, shape [n_cols]."""
    return 2.0 * np.pi * np.arange(rig.n_cols) / rig.n_cols


def row_heights(rig: RigConfig) -> np.ndarray:
    """z_i = z_min + (i + 0.5)*(z_max - z_min)/n_rows, shape [n_rows] (row 0 at the bottom)."""
    return rig.z_min + (np.arange(rig.n_rows) + 0.5) * (rig.z_max - rig.z_min) / rig.n_rows


def rig_frames(rig: RigConfig) -> tuple[np.ndarray, np.ndarray]:
    """Radial e_r and tangential e_t unit vectors per column, each [n_cols, 3]."""
    phi = column_angles(rig)
    zero = np.zeros_like(phi)
    e_r = np.stack([np.cos(phi), np.sin(phi), zero], axis=-1)
    e_t = np.stack([-np.sin(phi), np.cos(phi), zero], axis=-1)
    return e_r, e_t


def camera_rays(rig: RigConfig) -> tuple[np.ndarray, np.ndarray]:
    """Per-pixel orthographic ray origins [n_rows, n_cols, 3] and directions (-e_r) [n_rows, n_cols, 3]."""
    e_r, _ = rig_frames(rig)
    z = row_heights(rig)
    origins = rig.r_cam * e_r[None, :, :] + z[:, None, None] * np.array([0.0, 0.0, 1.0])
    dirs = np.broadcast_to(-e_r[None, :, :], origins.shape).copy()
    return origins, dirs


def view_vectors(rig: RigConfig) -> np.ndarray:
    """View vector V = e_r of every pixel [n_rows, n_cols, 3] (towards the camera)."""
    e_r, _ = rig_frames(rig)
    return np.broadcast_to(e_r[None, :, :], (rig.n_rows, rig.n_cols, 3)).copy()


def lamp_grid_offsets(rig: RigConfig) -> tuple[np.ndarray, np.ndarray]:
    """Lamp p's tangential offset (b - 5.5)*pitch and height z_c + (a - 2)*pitch, each [n_lamps]."""
    p = np.arange(rig.n_lamps)
    a, b = p // rig.grid_cols, p % rig.grid_cols
    t = (b - (rig.grid_cols - 1) / 2.0) * rig.pitch
    z = rig.z_c + (a - (rig.grid_rows - 1) / 2.0) * rig.pitch
    return t, z


def lamp_positions(rig: RigConfig) -> np.ndarray:
    """Position of every lamp at every column's rig angle, [n_lamps, n_cols, 3] (RIG.md, 2.3.2)."""
    e_r, e_t = rig_frames(rig)
    t, z = lamp_grid_offsets(rig)
    pos = rig.r_lamp * e_r[None, :, :] + t[:, None, None] * e_t[None, :, :]
    pos[..., 2] = z[:, None]
    return pos


def pixel_to_xyz(rig: RigConfig, range_image: np.ndarray) -> np.ndarray:
    """Surface points r*e_r + z*e_z from a range image (signed along e_r): [n_rows, n_cols, 3], NaN where missing."""
    e_r, _ = rig_frames(rig)
    z = row_heights(rig)
    r = np.asarray(range_image, dtype=np.float64)
    pts = r[:, :, None] * e_r[None, :, :]
    pts[..., 2] = np.where(np.isfinite(r), z[:, None], np.nan)
    return pts
