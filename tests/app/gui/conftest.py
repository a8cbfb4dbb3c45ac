"""GUI tests run offscreen; helpers: a quick lab TOML, the main window, waiting until the GUI is idle."""

from __future__ import annotations

import os
import tomllib
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

from app.session.store import toml_dumps

os.environ.setdefault("QT_QPA_PLATFORM", "offscreen")   # before pytest-qt makes the QApplication

CONFIGS = Path(__file__).resolve().parents[3] / "configs"
QUICK_SIM = {"scan_seconds": 0.05, "progress_steps": 2, "home_seconds": 0.01}
QUICK_DIGITIZER = {"timeout": 0.3, "retries": 2, "retry_delay": 0.02, "progress_timeout": 1.0, "scan_timeout": 10.0,
                   "image_timeout": 2.0, "image_settle": 0.0, "home_timeout": 2.0}
QUICK_BANK = {"timeout": 0.3, "retries": 2, "inter_frame_delay": 0.001}
SIZE = 32


def lab_data(sim: dict | None = None, faults: dict | None = None) -> dict:
    """lab-sim.toml parsed, with quick turns and timeouts, [sim] overrides and fault tables."""
    data = tomllib.loads((CONFIGS / "lab-sim.toml").read_text())
    data["lamp_bank"].pop("profiles", None)       # the built-in profiles of the same names
    data["digitizer"].update(QUICK_DIGITIZER)
    data["lamp_bank"].update(QUICK_BANK)
    data["sim"].update({**QUICK_SIM, **(sim or {})})
    for device, table in (faults or {}).items():
        data["sim"]["faults"][device].update(table)
    return data


@pytest.fixture(autouse=True)
def own_settings(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Path]:
    """The GUI's remembered sessions and labs (QSettings) in a fresh folder per test, never the user's."""
    from PySide6.QtCore import QSettings

    folder = tmp_path_factory.mktemp("settings")
    QSettings.setPath(QSettings.Format.IniFormat, QSettings.Scope.UserScope, str(folder))
    yield folder


@pytest.fixture
def make_lab(tmp_path: Path) -> Callable[..., Path]:
    """Write a quick simulated-lab TOML: make_lab(sim={...}, faults={"digitizer": {...}})."""
    def make(name: str = "lab.toml", **kw: dict) -> Path:
        path = tmp_path / name
        data = lab_data(**kw)
        data["digitizer"]["drop_folder"] = str(tmp_path / f"drop-{path.stem}")
        path.write_text(toml_dumps(data))
        return path
    return make


@pytest.fixture
def make_window(qtbot) -> Iterator[Callable[..., object]]:
    """Build a MainWindow on a lab TOML, shown offscreen; closed (all lamps off) after the test."""
    from app.gui.main_window import MainWindow

    made = []

    def make(lab: Path | str | None = None) -> MainWindow:
        w = MainWindow(str(lab) if lab else None)
        qtbot.addWidget(w)
        w.show()
        made.append(w)
        return w

    yield make
    for w in made:
        w.close()


@pytest.fixture
def idle(qtbot) -> Callable[..., None]:
    """Wait until a window runs no task (timeout in seconds)."""
    def wait(window, timeout: float = 60.0) -> None:
        qtbot.waitUntil(lambda: not window.controller.runner.running(), timeout=int(timeout * 1000))
    return wait


@pytest.fixture
def external_lab(tmp_path: Path) -> Iterator[tuple[object, Path]]:
    """A simulated lab the test runs itself (slow turns), and a lab TOML naming its ports: real hardware to the GUI."""
    from app.acquisition.simulate import SimOptions
    from app.acquisition.turntable import SimTurntable
    from app.configs import rig_for
    from sim.lab import SimLab, parse_sim_config

    data = lab_data(sim={"scan_seconds": 0.3, "progress_steps": 3})
    data["digitizer"]["drop_folder"] = str(tmp_path / "drop-external")
    table = SimTurntable("duck", rig_for(None, SIZE, SIZE), SimOptions(spp=4, bounces=1))
    with SimLab(parse_sim_config(data), table.range_image, table.texture) as lab:
        real = lab_data()
        del real["sim"]
        real["digitizer"].update(port=lab.serial_port, drop_folder=str(lab.drop_folder))
        real["lamp_bank"]["port"] = lab.modbus_address[1]
        path = tmp_path / "lab-external.toml"
        path.write_text(toml_dumps(real))
        yield lab, path


@pytest.fixture(scope="module")
def estimated_session(tmp_path_factory) -> Path:
    """A recorded 32 x 32 duck session, planned, captured and estimated with method I (shared by a module)."""
    from app.acquisition.planning import load_planner_config, plan_range, scene_range
    from app.acquisition.simulate import SimOptions, simulate_session
    from app.configs import rig_for
    from app.methods.pipeline import estimate_session, load_estimation_config

    rig = rig_for(None, SIZE, SIZE)
    lamps = plan_range(scene_range("duck", rig), rig, load_planner_config()).report["selected"]
    s = simulate_session(tmp_path_factory.mktemp("gui") / "duck", "duck", lamps, rig,
                         SimOptions(spp=2, bounces=1, seed=4))
    estimate_session(s, ["local"], load_estimation_config())
    return s.path
