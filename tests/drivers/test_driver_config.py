"""drivers/config.py: both shipped lab files parse, profiles map lamps as documented, errors name the key."""

from __future__ import annotations

import tomllib
from pathlib import Path

import pytest

from drivers.config import build_profile, load_lab_config, parse_lab_config
from drivers.errors import ConfigError

CONFIGS = Path(__file__).resolve().parents[2] / "configs"


def test_sim_config_parses() -> None:
    cfg = load_lab_config(CONFIGS / "lab-sim.toml")
    assert cfg.lamp_bank.transport == "tcp" and cfg.lamp_bank.host == "127.0.0.1" and cfg.lamp_bank.port == 0
    assert cfg.lamp_bank.profile.name == "two-32ch" and cfg.digitizer.baudrate == 115200


def test_example_config_parses() -> None:
    cfg = load_lab_config(CONFIGS / "lab-example.toml")
    assert cfg.digitizer.port == "/dev/ttyUSB0" and cfg.digitizer.baudrate == 115200
    assert cfg.lamp_bank.transport == "rtu" and cfg.lamp_bank.serial_port == "/dev/ttyUSB1"
    assert cfg.lamp_bank.endpoint == "rtu /dev/ttyUSB1"
    assert cfg.lamp_bank.profile.units == (1, 2)


def test_two_32ch_and_one_64ch_profiles() -> None:
    two = build_profile("two-32ch", {})
    assert two.mapping[:30] == tuple((1, c) for c in range(30))
    assert two.mapping[30:] == tuple((2, c) for c in range(30))
    assert two.board_coils == 32 and two.units == (1, 2)
    one = build_profile("one-64ch", {})
    assert one.mapping == tuple((1, c) for c in range(60)) and one.board_coils == 64


def test_config_profile_tables_add_profiles() -> None:
    data = {"lamp_bank": {"profile": "ids-5-6", "profiles": {"ids-5-6": {"board_coils": 32, "blocks": [
        {"unit": 5, "first_lamp": 0, "first_coil": 2, "count": 30},
        {"unit": 6, "first_lamp": 30, "first_coil": 0, "count": 30}]}}}}
    profile = parse_lab_config(data).lamp_bank.profile
    assert profile.mapping[0] == (5, 2) and profile.mapping[59] == (6, 29) and profile.units == (5, 6)


def test_with_endpoints() -> None:
    cfg = load_lab_config(CONFIGS / "lab-sim.toml")
    new = cfg.with_endpoints(serial_port="/dev/pts/9", modbus_address=("127.0.0.1", 1502), drop_folder="/tmp/d")
    assert new.digitizer.port == "/dev/pts/9" and new.lamp_bank.port == 1502
    assert str(new.digitizer.drop_folder) == "/tmp/d"
    rtu = cfg.with_endpoints(modbus_serial_port="/dev/pts/4")
    assert rtu.lamp_bank.transport == "rtu" and rtu.lamp_bank.endpoint == "rtu /dev/pts/4"


@pytest.mark.parametrize(
    ("toml", "key"),
    [
        ('[digitizer]\ntimeout = "fast"', "digitizer.timeout"),
        ("[digitizer]\nbogus = 1", "digitizer.bogus"),
        ("[digitizer]\nretries = -1", "digitizer.retries"),
        ("[digitizer]\nverify_images = 1", "digitizer.verify_images"),
        ('[lamp_bank]\ntransport = "udp"', "lamp_bank.transport"),
        ('[lamp_bank]\ntransport = "rtu"', "lamp_bank.serial_port"),
        ("[lamp_bank]\nport = 70000", "lamp_bank.port"),
        ('[lamp_bank]\nprofile = "nine-8ch"', "lamp_bank.profile"),
        ("[lamp_bank]\nretries = true", "lamp_bank.retries"),
        ('[lamp_bank.profiles.two-32ch]\nboard_coils = 32\nblocks = [{ unit = 1, first_lamp = 0, first_coil = 0,'
         ' count = 60 }]', "lamp_bank.profiles.two-32ch.blocks[0]"),
        ('[lamp_bank.profiles.two-32ch]\nboard_coils = 64\nblocks = [{ unit = 1, first_lamp = 0, first_coil = 0,'
         ' count = 59 }]', "lamp_bank.profiles.two-32ch.blocks"),
        ('[lamp_bank.profiles.two-32ch]\nboard_coils = 64\nblocks = [{ unit = 1, first_lamp = 0, first_coil = 0,'
         ' count = 30 }, { unit = 1, first_lamp = 30, first_coil = 29, count = 30 }]',
         "lamp_bank.profiles.two-32ch.blocks[1]"),
    ],
)
def test_errors_name_the_key(toml: str, key: str) -> None:
    with pytest.raises(ConfigError) as err:
        parse_lab_config(tomllib.loads(toml))
    assert err.value.key == key and str(err.value).startswith(f"config {key}:")
    assert "\n" not in str(err.value)


def test_unreadable_file_is_a_config_error(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("[digitizer\n")
    with pytest.raises(ConfigError, match="bad.toml"):
        load_lab_config(bad)


def test_unknown_key_lists_the_valid_keys() -> None:
    with pytest.raises(ConfigError, match=r"^config lamp_bank\.hots: unknown key; valid keys: transport, host, .*"
                                          r"profile, profiles$"):
        parse_lab_config(tomllib.loads('[lamp_bank]\nhots = "127.0.0.1"'))
