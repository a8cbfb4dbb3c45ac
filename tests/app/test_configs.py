"""The one strict config loader: the shipped files load, a misspelt table or key of each kind (rig, estimation, lab)
is a one-line error naming it (exit 2 through the CLI), a file of the wrong kind is refused by name."""

from __future__ import annotations

import dataclasses
import pickle
import re
from pathlib import Path

import pytest

from app.acquisition.devices import load_lab
from app.acquisition.planning import load_planner_config
from app.cli.main import main
from app.configs import (
    ESTIMATION,
    LAB,
    RIG,
    LabConfigError,
    config_kind,
    load_config,
    read_config,
    rig_for,
)
from app.image_size import ImageSizeError
from app.methods.pipeline import (
    EstimationConfig,
    estimation_config_data,
    estimation_config_from_dict,
    load_estimation_config,
)
from estimation.core.config_table import EstimationConfigError, RigConfigError
from estimation.core.rig import RigConfig, rig_from_dict
from estimation.local import LocalConfigError
from estimation.planning.planner import PlannerConfig

CONFIGS = Path(__file__).resolve().parents[2] / "configs"
SHIPPED = {"rig.toml": RIG, "estimation.toml": ESTIMATION, "lab-sim.toml": LAB, "lab-example.toml": LAB}
LOADERS = {RIG: lambda p: rig_for(p), ESTIMATION: load_estimation_config, LAB: load_lab}
ERRORS = {RIG: RigConfigError, ESTIMATION: EstimationConfigError, LAB: LabConfigError}

# (kind, shipped file, line as shipped, the line misspelt, what the error must name)
MISSPELT_TABLES = [
    (RIG, "rig.toml", "[mesh]", "[meshes]", "unknown table [meshes]"),
    (ESTIMATION, "estimation.toml", "[local]", "[locall]", "unknown table [locall]"),
    (LAB, "lab-sim.toml", "[lamp_bank]", "[lampbank]", "unknown table [lampbank]"),
    (LAB, "lab-example.toml", "[lamp_bank]", "[lampbank]", "unknown table [lampbank]"),
]
MISSPELT_KEYS = [
    (RIG, "rig.toml", "pitch = ", "pich = ", "lamps.pich"),
    (RIG, "rig.toml", "bits = ", "bit = ", "sensor.bit"),
    (ESTIMATION, "estimation.toml", "sigma_grid = ", "sigma_gird = ", "local.sigma_gird"),
    (ESTIMATION, "estimation.toml", "rays_per_patch = ", "rays_per_pach = ", "radiosity.rays_per_pach"),
    (LAB, "lab-sim.toml", "retry_delay = ", "retry_dalay = ", "digitizer.retry_dalay"),
    (LAB, "lab-sim.toml", "black_level = ", "black_lvl = ", "acquisition.black_lvl"),
    (LAB, "lab-sim.toml", "scan_seconds = ", "scan_secs = ", "sim.scan_secs"),
]
VALID_TABLES = {RIG: "[scan], [lamps], [classes], [mesh], [sensor]",
                ESTIMATION: "[planner], [local], [radiosity], [photon]",
                LAB: "[digitizer], [lamp_bank], [sim], [acquisition]"}


def edited(tmp_path: Path, name: str, old: str, new: str) -> Path:
    """A copy of a shipped config with the first line starting with `old` starting with `new` instead."""
    text = (CONFIGS / name).read_text()
    changed = re.sub(rf"^{re.escape(old)}", new, text, count=1, flags=re.M)
    assert changed != text
    path = tmp_path / f"edited-{name}"
    path.write_text(changed)
    return path


def cli_args(kind: str, path: Path, tmp_path: Path) -> list[str]:
    """A command that reads a config of this kind from `path`."""
    out = str(tmp_path / "out")
    return {RIG: ["simulate", "--scene", "sphere", "--rig", str(path), "--out", out],
            ESTIMATION: ["estimate", out, "--config", str(path)],
            LAB: ["scan", "--lab", str(path), "--out", out]}[kind]


@pytest.mark.parametrize("name", list(SHIPPED))
def test_shipped_config_is_told_its_kind_by_its_tables(name):
    assert config_kind(read_config(CONFIGS / name, SHIPPED[name])) == SHIPPED[name]


def test_shipped_configs_load_as_their_defaults():
    assert rig_for(CONFIGS / "rig.toml") == RigConfig()
    assert load_estimation_config(CONFIGS / "estimation.toml") == EstimationConfig()
    assert load_planner_config(CONFIGS / "estimation.toml") == PlannerConfig()
    assert load_lab(CONFIGS / "lab-sim.toml").simulated
    assert not load_lab(CONFIGS / "lab-example.toml").simulated


@pytest.mark.parametrize(("kind", "name", "old", "new", "named"), MISSPELT_TABLES)
def test_misspelt_table_is_a_one_line_error_naming_it_and_the_valid_tables(tmp_path, kind, name, old, new, named):
    path = edited(tmp_path, name, old, new)
    with pytest.raises(ERRORS[kind]) as e:
        LOADERS[kind](path)
    message = str(e.value)
    assert message.startswith(f"{kind} config {path}: {named}; valid tables: {VALID_TABLES[kind]}")
    assert "\n" not in message


@pytest.mark.parametrize(("kind", "name", "old", "new", "named"), MISSPELT_KEYS)
def test_misspelt_key_is_a_one_line_error_naming_it_and_the_valid_keys(tmp_path, kind, name, old, new, named):
    path = edited(tmp_path, name, old, new)
    with pytest.raises(ERRORS[kind]) as e:
        LOADERS[kind](path)
    message = str(e.value)
    assert message.startswith(f"{kind} config {path}: ") and named in message and "valid keys: " in message
    assert "\n" not in message


def test_misspelt_planner_key_is_an_estimation_error_naming_it(tmp_path):
    path = edited(tmp_path, "estimation.toml", "stop_fraction = ", "stop_frac = ")
    with pytest.raises(EstimationConfigError, match=r"unknown key planner\.stop_frac; valid keys: method, "):
        load_planner_config(path)


def test_misspelt_planner_key_stops_an_estimation_run_before_it_starts(tmp_path):
    path = edited(tmp_path, "estimation.toml", "stop_fraction = ", "stop_frac = ")
    with pytest.raises(EstimationConfigError, match=r"unknown key planner\.stop_frac; valid keys: method, "):
        load_estimation_config(path)


@pytest.mark.parametrize(("name", "kind"), [(n, k) for n in SHIPPED for k in (RIG, ESTIMATION, LAB)
                                            if SHIPPED[n] != k])
def test_config_of_the_wrong_kind_is_refused_by_name(name, kind):
    other = SHIPPED[name]
    article = {RIG: "a", ESTIMATION: "an", LAB: "a"}
    with pytest.raises(ERRORS[kind], match=f"it is {article[other]} {other} config, not {article[kind]} {kind} "
                                           "config"):
        LOADERS[kind](CONFIGS / name)


def test_planner_config_of_the_wrong_kind_is_refused_by_name():
    with pytest.raises(EstimationConfigError, match="it is a rig config, not an estimation config"):
        load_planner_config(CONFIGS / "rig.toml")


@pytest.mark.parametrize("kind", [RIG, ESTIMATION, LAB])
def test_missing_config_file_is_an_error_of_its_family_naming_the_file(tmp_path, kind):
    path = tmp_path / "nope.toml"
    with pytest.raises(ERRORS[kind], match=f"{kind} config .*nope.toml: does not exist"):
        LOADERS[kind](path)


def test_malformed_toml_is_an_error_of_its_family_naming_the_file(tmp_path):
    path = tmp_path / "est.toml"
    path.write_text("[local\nwindow = 3\n")
    with pytest.raises(EstimationConfigError, match=r"est\.toml: is not valid TOML") as e:
        load_estimation_config(path)
    assert "\n" not in str(e.value)


def test_key_error_keeps_its_method_type_and_names_the_file(tmp_path):
    path = tmp_path / "est.toml"
    path.write_text("[local]\nwindow = 4\n")
    with pytest.raises(LocalConfigError, match=f"estimation config {re.escape(str(path))}: local.window = 4"):
        load_estimation_config(path)


def test_estimation_dict_of_a_batch_job_is_as_strict_as_the_file():
    with pytest.raises(EstimationConfigError, match=r"unknown table \[locall\]"):
        estimation_config_from_dict({"locall": {"window": 3}})
    with pytest.raises(EstimationConfigError, match="it is a rig config, not an estimation config"):
        estimation_config_from_dict({"scan": {"n_rows": 8}})
    with pytest.raises(LocalConfigError, match="unknown key local.sigma_gird"):
        estimation_config_from_dict({"local": {"sigma_gird": 8}})


def test_estimation_config_data_checks_the_tables(tmp_path):
    path = edited(tmp_path, "estimation.toml", "[photon]", "[photons]")
    with pytest.raises(EstimationConfigError, match=r"unknown table \[photons\]"):
        estimation_config_data(path)


def test_rig_dict_refuses_an_unknown_table():
    with pytest.raises(RigConfigError, match=r"rig config: unknown table \[lamp\]; valid tables: \[scan\]"):
        rig_from_dict({"lamp": {"pitch": 0.05}})


def test_load_config_names_the_file_in_the_builders_error(tmp_path):
    path = tmp_path / "rig.toml"
    path.write_text("[scan]\nn_rows = 1\n")
    with pytest.raises(RigConfigError, match=f"rig config {re.escape(str(path))}: scan.n_rows = 1 is invalid"):
        load_config(path, RIG, rig_from_dict)


@pytest.mark.parametrize("error", [RigConfigError("scan.n_rows = 1 is invalid", "rig.toml"),
                                   LocalConfigError("unknown key local.x"), LabConfigError("x", "lab.toml")])
def test_config_errors_survive_pickling_with_their_type_and_message(error):
    again = pickle.loads(pickle.dumps(error))
    assert type(again) is type(error) and str(again) == str(error)


@pytest.mark.parametrize(("kind", "name", "old", "new", "named"),
                         [MISSPELT_TABLES[0], MISSPELT_KEYS[0], MISSPELT_TABLES[1], MISSPELT_KEYS[2],
                          MISSPELT_TABLES[2], MISSPELT_KEYS[4]])
def test_cli_misspelt_table_or_key_is_one_stderr_line_naming_it_and_exit_2(tmp_path, capsys, kind, name, old, new,
                                                                            named):
    path = edited(tmp_path, name, old, new)
    code = main(cli_args(kind, path, tmp_path))
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1 and named in err and err.startswith(f"refscan: error: {kind} config ")
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("args", [
    ["plan", "--scene", "sphere", "--config", "{rig}"],
    ["estimate", "{out}", "--config", "{rig}"],
    ["simulate", "--scene", "sphere", "--rig", "{estimation}", "--out", "{out}"],
    ["scan", "--lab", "{estimation}", "--out", "{out}"],
    ["gui", "--lab", "{rig}"],
    ["sim-lab", "--config", "{rig}"],
])
def test_cli_config_of_the_wrong_kind_is_one_stderr_line_and_exit_2(tmp_path, capsys, args):
    files = {"rig": CONFIGS / "rig.toml", "estimation": CONFIGS / "estimation.toml", "out": tmp_path / "out"}
    code = main([a.format(**files) for a in args])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1 and "config, not a" in err


def test_cli_gui_with_a_misspelt_lab_table_is_one_stderr_line_and_exit_2(tmp_path, capsys):
    path = edited(tmp_path, "lab-sim.toml", "[lamp_bank]", "[lampbank]")
    code = main(["gui", "--lab", str(path)])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1 and "unknown table [lampbank]" in err


@pytest.mark.parametrize("rows,cols,flag", [(0, 64, "--rows 0"), (64, 0, "--cols 0"), (-1, 64, "--rows -1")])
def test_rig_for_refuses_a_zero_or_negative_size_naming_the_flag(rows, cols, flag):
    with pytest.raises(ImageSizeError, match=flag):
        rig_for(None, rows, cols)


def test_rig_for_refuses_a_size_beyond_the_machines_memory():
    with pytest.raises(ImageSizeError, match="needs about"):
        rig_for(None, 100_000, 100_000)


def test_every_shipped_estimation_knob_is_documented_by_its_comment():
    from app.configs import config_comments, configs_dir
    from app.methods.pipeline import load_estimation_config

    docs = config_comments(configs_dir() / "estimation.toml")
    cfg = load_estimation_config()
    for table in ("local", "radiosity", "photon"):
        for field in dataclasses.fields(getattr(cfg, table)):
            if field.name in docs[table]:
                assert docs[table][field.name], f"[{table}] {field.name} has no comment"
    assert docs["local"]["max_rel_sd_rho_d"].endswith("leaves both not estimable)")   # continued lines joined
