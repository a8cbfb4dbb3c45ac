"""The wheel: every package and the default configs inside it, so `pip install .` runs without the checkout."""

from __future__ import annotations

import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = ("rig.toml", "estimation.toml", "lab-sim.toml", "lab-example.toml")


def pyproject() -> dict:
    """The parsed pyproject.toml."""
    return tomllib.loads((ROOT / "pyproject.toml").read_text(encoding="utf-8"))


def test_the_package_list_names_every_package_of_the_tree():
    tree = {".".join(p.parent.relative_to(ROOT).parts) for top in ("app", "drivers", "estimation", "sim", "refscan")
            for p in (ROOT / top).rglob("__init__.py")}
    listed = set(pyproject()["tool"]["setuptools"]["packages"])
    assert listed - {"app.default_configs"} == tree


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("wheel")
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", str(out),
                    str(ROOT)], check=True, capture_output=True, timeout=300)
    (whl,) = out.glob("refscan-*.whl")
    return whl


def test_the_wheel_carries_the_default_configs(wheel):
    names = set(zipfile.ZipFile(wheel).namelist())
    for name in CONFIGS:
        assert f"app/default_configs/{name}" in names
        data = zipfile.ZipFile(wheel).read(f"app/default_configs/{name}")
        assert data == (ROOT / "configs" / name).read_bytes()


def test_the_wheel_carries_every_package_and_the_spot_mesh(wheel):
    names = set(zipfile.ZipFile(wheel).namelist())
    for pkg in pyproject()["tool"]["setuptools"]["packages"]:
        if pkg != "app.default_configs":
            assert pkg.replace(".", "/") + "/__init__.py" in names
    assert "sim/data/spot/spot_triangulated.obj" in names
    assert "refscan/py.typed" in names                      # the public API is typed (PEP 561)
    assert not any(n.startswith("tests/") for n in names)
