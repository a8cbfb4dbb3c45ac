"""Rig configuration and geometry against RIG.md."""

from pathlib import Path

import numpy as np
import pytest

from estimation.core.rig import (
    ConfigError,
    RigConfig,
    camera_rays,
    column_angles,
    lamp_positions,
    load_rig,
    rig_from_dict,
    row_heights,
    view_vectors,
)

CONFIG = Path(__file__).resolve().parents[3] / "configs" / "rig.toml"


def test_default_config_file_equals_dataclass_defaults():
    assert load_rig(CONFIG) == RigConfig()


def test_config_round_trips_through_toml_dict():
    rig = RigConfig(gains=tuple(np.linspace(0.5, 1.5, 60)))
    assert rig_from_dict(rig.to_toml_dict()) == rig


def test_lamp_positions_follow_rig_md_formula():
    rig = RigConfig(n_rows=8, n_cols=16)
    pos = lamp_positions(rig)
    assert pos.shape == (60, 16, 3)
    for p, j in [(0, 0), (17, 3), (59, 15), (30, 8)]:
        a, b = divmod(p, 12)
        phi = 2 * np.pi * j / 16
        e_r = np.array([np.cos(phi), np.sin(phi), 0])
        e_t = np.array([-np.sin(phi), np.cos(phi), 0])
        want = 0.40 * e_r + (b - 5.5) * 0.05 * e_t + (0.15 + (a - 2) * 0.05) * np.array([0, 0, 1])
        np.testing.assert_allclose(pos[p, j], want, atol=1e-15)


def test_camera_rays_are_orthographic_towards_the_axis():
    rig = RigConfig(n_rows=4, n_cols=8)
    o, d = camera_rays(rig)
    assert o.shape == d.shape == (4, 8, 3)
    np.testing.assert_allclose(row_heights(rig), [0.0375, 0.1125, 0.1875, 0.2625])
    phi = column_angles(rig)
    np.testing.assert_allclose(o[2, 3], [np.cos(phi[3]), np.sin(phi[3]), 0.1875])
    np.testing.assert_allclose(d[2, 3], [-np.cos(phi[3]), -np.sin(phi[3]), 0.0])
    np.testing.assert_allclose(view_vectors(rig), -d)


@pytest.mark.parametrize("section,key,value,named", [
    ("lamps", "pitch", -0.05, "lamps.pitch"),
    ("scan", "n_rows", "many", "scan.n_rows"),
    ("scan", "z_max", -1.0, "scan.z_max"),
    ("classes", "theta_th2_deg", 70.0, "classes.theta_th1_deg/theta_th2_deg"),
    ("lamps", "gains", [1.0, 2.0], "lamps.gains"),
    ("sensor", "bits", 99, "sensor.bits"),
    ("lamps", "colour", 3, "lamps.colour"),
])
def test_bad_value_error_names_the_key(tmp_path, section, key, value, named):
    data = RigConfig().to_toml_dict()
    data[section][key] = value
    text = ""
    for sec, table in data.items():
        text += f"[{sec}]\n" + "".join(f"{k} = {v!r}\n".replace("'", '"') for k, v in table.items())
    path = tmp_path / "rig.toml"
    path.write_text(text)
    with pytest.raises(ConfigError, match=named.replace(".", r"\.").replace("/", "/")):
        load_rig(path)


def test_malformed_toml_is_a_config_error(tmp_path):
    path = tmp_path / "rig.toml"
    path.write_text("[scan\nn_rows = 3")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_rig(path)


def test_with_size_none_keeps_the_rig_size():
    assert RigConfig().with_size(None, 64) == RigConfig(n_cols=64)


@pytest.mark.parametrize("rows,cols,named", [(0, 64, "scan.n_rows"), (64, 0, "scan.n_cols"), (-4, 64, "scan.n_rows")])
def test_with_size_zero_or_negative_is_an_error_not_the_default(rows, cols, named):
    with pytest.raises(ConfigError, match=named.replace(".", r"\.")):
        RigConfig().with_size(rows, cols)
